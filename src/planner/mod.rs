//! The planners (SPEC.md 5.1-5.2). Each plans one *round*: from a given state, a sequence of
//! cuts and the state the nominal model predicts after them. The receding-horizon loop in
//! [`crate::control`] calls rounds repeatedly. Planners are synchronous, take a cancel flag
//! and report progress through a callback; they know nothing of HTTP or threads beyond rayon.

pub mod graph;
pub mod nonlinear;

use std::sync::atomic::{AtomicBool, Ordering};

use serde::{Deserialize, Serialize};

use crate::metrics::DEFAULT_LAMBDA;
use crate::model::problem::{PowerLevels, ValidationError};
use crate::model::{Cut, Problem, Surface};

pub use graph::GraphParams;
pub use nonlinear::NlpParams;

/// Progress of a plan, reported after every batch of expansions / solver iteration.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Receding-horizon round (1-based).
    pub round: usize,
    /// Nodes expanded (graph search) or solver iterations (nonlinear opt) so far, all rounds.
    pub nodes_expanded: u64,
    /// Lowest C* found so far.
    pub best_cost: f64,
    /// Cuts in the plan so far.
    pub cuts: usize,
}

/// How a caller steers a running plan: a cancel flag polled between batches, and a sink
/// for progress. `run` returns the best plan found so far once the flag is set.
pub struct Steering<'a> {
    pub cancel: &'a AtomicBool,
    pub progress: &'a (dyn Fn(&Progress) + Sync),
}

impl<'a> Steering<'a> {
    pub fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
}

/// A steering that never cancels and drops progress.
pub fn unsteered<R>(f: impl FnOnce(&Steering) -> R) -> R {
    let flag = AtomicBool::new(false);
    let sink = |_: &Progress| {};
    f(&Steering {
        cancel: &flag,
        progress: &sink,
    })
}

/// What one planning round returns.
#[derive(Debug, Clone)]
pub struct RoundPlan {
    /// Cuts in execution order.
    pub cuts: Vec<Cut>,
    /// The state the nominal model predicts after the cuts.
    pub state: Surface,
    /// C* of that state.
    pub cost: f64,
    /// Nodes expanded (graph search) or solver iterations (nonlinear opt) in this round.
    pub work: u64,
}

/// The planner of a job: `{"kind": "graph-search" | "nonlinear-opt", ...parameters}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum PlannerSpec {
    GraphSearch(GraphParams),
    NonlinearOpt(NlpParams),
}

impl Default for PlannerSpec {
    fn default() -> Self {
        PlannerSpec::GraphSearch(GraphParams::default())
    }
}

/// Receding-horizon settings common to both planners, resolved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Horizon {
    /// Overcut weight of C*.
    pub lambda: f64,
    /// Stop once a round improves C* by less than eps_c * (initial C*).
    pub eps_c: f64,
    /// Cut budget of the whole plan.
    pub max_cuts: usize,
    /// Round budget of the whole plan.
    pub max_rounds: usize,
}

pub const DEFAULT_EPS_C: f64 = 1e-3;
pub const DEFAULT_MAX_CUTS: usize = 10_000;
pub const DEFAULT_MAX_ROUNDS: usize = 500;

impl PlannerSpec {
    pub fn kind(&self) -> &'static str {
        match self {
            PlannerSpec::GraphSearch(_) => "graph-search",
            PlannerSpec::NonlinearOpt(_) => "nonlinear-opt",
        }
    }

    /// The horizon settings of either kind, with defaults.
    pub fn horizon(&self) -> Horizon {
        let (lambda, eps_c, max_cuts, max_rounds) = match self {
            PlannerSpec::GraphSearch(p) => (p.lambda, p.eps_c, p.max_cuts, p.max_rounds),
            PlannerSpec::NonlinearOpt(p) => (p.lambda, p.eps_c, p.max_cuts, p.max_rounds),
        };
        Horizon {
            lambda: lambda.unwrap_or(DEFAULT_LAMBDA),
            eps_c: eps_c.unwrap_or(DEFAULT_EPS_C),
            max_cuts: max_cuts.unwrap_or(DEFAULT_MAX_CUTS),
            max_rounds: max_rounds.unwrap_or(DEFAULT_MAX_ROUNDS),
        }
    }

    /// Checks every parameter against `problem`; field names are prefixed `planner.`.
    pub fn validate(&self, problem: &Problem) -> Result<(), ValidationError> {
        let mut errs = Vec::new();
        let h = self.horizon();
        if !h.lambda.is_finite() || h.lambda < 1.0 {
            errs.push((
                "lambda",
                format!("must be a finite number >= 1, got {}", h.lambda),
            ));
        }
        if !h.eps_c.is_finite() || h.eps_c < 0.0 {
            errs.push((
                "eps_c",
                format!("must be a finite number >= 0, got {}", h.eps_c),
            ));
        }
        if h.max_cuts == 0 {
            errs.push(("max_cuts", "must be >= 1".to_string()));
        }
        if h.max_rounds == 0 {
            errs.push(("max_rounds", "must be >= 1".to_string()));
        }
        let mut e = ValidationError {
            errors: errs
                .into_iter()
                .map(|(f, m)| crate::model::FieldError {
                    field: f.into(),
                    message: m,
                })
                .collect(),
        };
        let more = match self {
            PlannerSpec::GraphSearch(p) => p.validate(problem),
            PlannerSpec::NonlinearOpt(p) => p.validate(problem),
        };
        if let Err(m) = more {
            e.errors.extend(m.errors);
        }
        if e.errors.is_empty() {
            Ok(())
        } else {
            Err(e.prefixed("planner"))
        }
    }

    /// Plans one round from `state` with the nominal model of `problem`. `seed` and `round`
    /// together fix every random draw.
    pub fn plan_round(
        &self,
        problem: &Problem,
        state: &Surface,
        seed: u64,
        round: usize,
        steer: &Steering,
        done_so_far: Progress,
    ) -> RoundPlan {
        let lambda = self.horizon().lambda;
        match self {
            PlannerSpec::GraphSearch(p) => match p.debulker(lambda) {
                None => {
                    graph::plan_round(problem, state, p, lambda, seed, round, steer, done_so_far)
                }
                Some(np) => {
                    // SPEC.md 5.4's hybrid: the nonlinear planner debulks, the search
                    // finishes from the state it predicts; the round is both plans in turn.
                    let bulk =
                        nonlinear::plan_round(problem, state, &np, lambda, steer, done_so_far);
                    let after = Progress {
                        nodes_expanded: done_so_far.nodes_expanded + bulk.work,
                        cuts: done_so_far.cuts + bulk.cuts.len(),
                        best_cost: bulk.cost.min(done_so_far.best_cost),
                        ..done_so_far
                    };
                    // The search's first cut leads the round only when the debulk cut nothing.
                    let (from, finisher) = if bulk.cuts.is_empty() {
                        (state, p.clone())
                    } else {
                        let mut q = p.clone();
                        q.lead_robust = Some(0.0);
                        (&bulk.state, q)
                    };
                    let finish = graph::plan_round(
                        problem, from, &finisher, lambda, seed, round, steer, after,
                    );
                    let mut cuts = bulk.cuts;
                    cuts.extend(finish.cuts);
                    RoundPlan {
                        cuts,
                        state: finish.state,
                        cost: finish.cost,
                        work: bulk.work + finish.work,
                    }
                }
            },
            PlannerSpec::NonlinearOpt(p) => {
                nonlinear::plan_round(problem, state, p, lambda, steer, done_so_far)
            }
        }
    }
}

/// Checks an uncertainty u of the tissue box (`lead_robust`, `robust`, both planners):
/// beta and phi may lie down to (1 - u) of nominal, u in [0, 0.5).
pub(crate) fn check_uncertainty(field: &str, u: f64, bad: &mut impl FnMut(&str, String)) {
    if !u.is_finite() || !(0.0..0.5).contains(&u) {
        bad(field, format!("must lie in [0, 0.5), got {u}"));
    }
}

/// Resolves a power-level override against the problem's laser.
pub fn resolve_levels(problem: &Problem, levels: &Option<PowerLevels>) -> Vec<f64> {
    match levels {
        None => problem.laser.power_levels.clone(),
        Some(l) => l.resolve(
            problem.tissue.phi,
            problem.laser.dt,
            problem.laser.max_power,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::problem::from_value;
    use serde_json::json;

    #[test]
    fn planner_spec_parses_by_kind_and_refuses_unknown_fields() {
        let g: PlannerSpec = from_value(json!({"kind": "graph-search", "k_f": 10})).unwrap();
        assert!(matches!(
            g,
            PlannerSpec::GraphSearch(GraphParams { k_f: Some(10), .. })
        ));
        let n: PlannerSpec = from_value(json!({"kind": "nonlinear-opt", "max_cuts": 5})).unwrap();
        assert_eq!(n.horizon().max_cuts, 5);
        let e = from_value::<PlannerSpec>(json!({"kind": "graph-search", "kf": 10})).unwrap_err();
        assert!(e.to_string().contains("kf"), "{e}");
        assert!(from_value::<PlannerSpec>(json!({"kind": "magic"})).is_err());
    }
}
