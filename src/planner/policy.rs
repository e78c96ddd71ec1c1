//! Where mode defaults are decided: a request's [`PlannerSpec`] and the way its plans are
//! executed become one planner with concrete parameters. The planners themselves never
//! default `lead_robust` or `debulk`; they take the values decided here.
//!
//! Two parameters depend on how much of a plan runs before the next re-plan:
//! - `lead_robust` (both planners) makes a plan's first cut alone safe for a tissue box. It
//!   matters only where a plan's first cut alone runs before re-planning, so it defaults
//!   to the paper's 5 % mismatch there and to 0 where every planned cut runs anyway.
//! - `debulk` (graph search): where every cut runs, the nonlinear planner debulks first
//!   (the hybrid plans are better and faster, see README's measured table), unless the
//!   nonlinear planner would refuse the problem (`max_pairs`); where only the first cut
//!   runs, the search alone, whose first cut does more than the debulk's small safe one.

use super::graph::{Debulk, GraphParams, GraphSearch};
use super::hybrid::{self, Hybrid};
use super::nonlinear::NonlinearOpt;
use super::{Planner, PlannerSpec};
use crate::model::Problem;

/// How much of each planned round is executed before the next round is planned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Execution {
    /// Every planned cut runs (feed-forward plans).
    AllCuts,
    /// Only a plan's first cut runs before re-planning (feedback, sessions).
    FirstCutOnly,
}

/// `lead_robust` where only a plan's first cut runs and the request sets none: the paper's
/// 5 % mismatch of beta and phi.
pub const FIRST_CUT_LEAD_ROBUST: f64 = 0.05;

/// The lead box's uncertainty `exec` plans with: the request's, else the mode's default.
pub fn lead_robust(set: Option<f64>, exec: Execution) -> f64 {
    set.unwrap_or(match exec {
        Execution::AllCuts => 0.0,
        Execution::FirstCutOnly => FIRST_CUT_LEAD_ROBUST,
    })
}

/// The widest lead box any execution may plan with. Validation sizes the problem for it
/// (the nonlinear planner's pairs reach as far as the lead box's crater), so that a job
/// valid in one mode is valid in every other.
pub fn widest_lead_robust(set: Option<f64>) -> f64 {
    lead_robust(set, Execution::AllCuts).max(lead_robust(set, Execution::FirstCutOnly))
}

/// Whether a graph search debulks with the nonlinear planner first, given its resolved
/// lambda and lead box.
pub fn debulk(
    params: &GraphParams,
    problem: &Problem,
    lambda: f64,
    lead: f64,
    exec: Execution,
) -> Debulk {
    params.debulk.unwrap_or(match exec {
        Execution::FirstCutOnly => Debulk::None,
        Execution::AllCuts => {
            let nlp = hybrid::debulk_params(params, lambda, Some(lead));
            if nlp.validate(problem).is_ok() {
                Debulk::NonlinearOpt
            } else {
                Debulk::None
            }
        }
    })
}

/// The planner of `spec` for `problem` when its plans are executed as `exec`: every mode
/// default decided, once per job (or per feedback decision).
pub fn resolve(spec: &PlannerSpec, problem: &Problem, exec: Execution) -> Box<dyn Planner> {
    let lambda = spec.horizon().lambda;
    match spec {
        PlannerSpec::GraphSearch(g) => {
            let lead = lead_robust(g.lead_robust, exec);
            let search = GraphSearch::new(g.clone(), lambda, lead);
            match debulk(g, problem, lambda, lead, exec) {
                Debulk::None => Box::new(search),
                Debulk::NonlinearOpt => Box::new(Hybrid::new(search)),
            }
        }
        PlannerSpec::NonlinearOpt(n) => Box::new(NonlinearOpt::new(
            n,
            lambda,
            lead_robust(n.lead_robust, exec),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 10^4 points under a beam as wide as the grid: 10^8 beam-point pairs.
    fn too_many_pairs() -> Problem {
        let x: Vec<f64> = (0..10_000).map(|i| i as f64 * 0.01).collect();
        let spec = serde_json::json!({"grid": {"x": x}, "objective": vec![-1.0; 10_000],
            "tissue": {"beta": 2.995, "phi": 1.939}, "laser": {"w": 1000.0}});
        crate::model::problem::from_value::<crate::model::ProblemSpec>(spec)
            .unwrap()
            .validate()
            .unwrap()
    }

    #[test]
    fn the_lead_box_defaults_by_execution_and_yields_to_the_request() {
        assert_eq!(lead_robust(None, Execution::AllCuts), 0.0);
        assert_eq!(
            lead_robust(None, Execution::FirstCutOnly),
            FIRST_CUT_LEAD_ROBUST
        );
        for exec in [Execution::AllCuts, Execution::FirstCutOnly] {
            assert_eq!(lead_robust(Some(0.2), exec), 0.2);
        }
        assert_eq!(widest_lead_robust(None), FIRST_CUT_LEAD_ROBUST);
        assert_eq!(widest_lead_robust(Some(0.0)), 0.0);
    }

    #[test]
    fn the_search_debulks_only_where_every_cut_runs_and_the_debulk_can() {
        let p = crate::scenario::problem("two-cut")
            .unwrap()
            .validate()
            .unwrap();
        let g = GraphParams::default();
        assert_eq!(
            debulk(&g, &p, 2.0, 0.0, Execution::AllCuts),
            Debulk::NonlinearOpt
        );
        assert_eq!(
            debulk(&g, &p, 2.0, 0.05, Execution::FirstCutOnly),
            Debulk::None
        );
        // The nonlinear planner would refuse this problem: the search alone.
        let big = too_many_pairs();
        assert_eq!(debulk(&g, &big, 2.0, 0.0, Execution::AllCuts), Debulk::None);
        let set = GraphParams {
            debulk: Some(Debulk::NonlinearOpt),
            ..GraphParams::default()
        };
        assert_eq!(
            debulk(&set, &p, 2.0, 0.05, Execution::FirstCutOnly),
            Debulk::NonlinearOpt
        );
    }
}
