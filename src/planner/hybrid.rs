//! docs/model.md 5.4's hybrid: each round the nonlinear planner debulks with vertical cuts, then
//! the graph search finishes from the state the debulk predicts, with angled ones. The
//! round is both plans in turn. It is what `{"kind": "graph-search", "debulk":
//! "nonlinear-opt"}` runs.

use super::graph::{GraphParams, GraphSearch, DEFAULT_PSEUDO_CONSTRAINT};
use super::nonlinear::{NlpParams, NonlinearOpt};
use super::{robust, Planner, Progress, RoundPlan, Steering};
use crate::metrics::DEFAULT_LAMBDA;
use crate::model::{FieldError, Problem, Surface};

/// Starting guesses the debulk runs: the first ("locally uniform") only. The search
/// finishes whatever the debulk leaves, so a second start buys nothing there: measured on
/// tumor-3d and the 2-D scenarios, the plans with one start end at equal or lower MSE
/// (two-cut 1.42e-5 against 1.77e-5, tumor-3d remaining 1.997 % against 2.002 %), and the
/// debulk's time and peak memory (two Clarabel workspaces) roughly halve.
pub const DEBULK_STARTS: usize = 1;
/// The debulk's stopping tolerance (the planner alone: 1e-6): its last, tiny improvements
/// are what the search's cuts supersede.
pub const DEBULK_TOL: f64 = 1e-5;

/// The nonlinear planner's parameters when it debulks for a search with `params`: the
/// search's lambda, pseudo-constraint and lead box, one start ([`DEBULK_STARTS`]) and a
/// looser tolerance ([`DEBULK_TOL`]), every other setting at its default.
pub fn debulk_params(params: &GraphParams, lambda: f64, lead_robust: Option<f64>) -> NlpParams {
    NlpParams {
        lambda: Some(lambda),
        starts: Some(DEBULK_STARTS),
        tol: Some(DEBULK_TOL),
        pseudo_constraint: Some(
            params
                .pseudo_constraint
                .unwrap_or(DEFAULT_PSEUDO_CONSTRAINT),
        ),
        lead_robust,
        robust: params.robust,
        ..NlpParams::default()
    }
}

/// Why a search that asks for `debulk: nonlinear-opt` cannot have it on `problem` (the
/// nonlinear planner would refuse it), under the field `debulk`.
pub fn debulk_errors(params: &GraphParams, problem: &Problem) -> Vec<FieldError> {
    if params.debulk != Some(super::graph::Debulk::NonlinearOpt) {
        return Vec::new();
    }
    match debulk_params(params, DEFAULT_LAMBDA, params.lead_robust).validate(problem) {
        Ok(()) => Vec::new(),
        Err(e) => e
            .errors
            .into_iter()
            .map(|f| FieldError {
                field: "debulk".into(),
                message: format!("the nonlinear planner cannot debulk: {}", f.message),
            })
            .collect(),
    }
}

/// The nonlinear planner, then the graph search, every round.
pub struct Hybrid {
    debulk: NonlinearOpt,
    finish: GraphSearch,
}

impl Hybrid {
    /// The hybrid that `search` finishes: the debulk takes the search's lambda,
    /// pseudo-constraint and lead box.
    pub fn new(search: GraphSearch) -> Self {
        let lambda = search.lambda();
        let lead = search.lead_robust();
        let nlp = debulk_params(search.params(), lambda, Some(lead));
        Hybrid {
            debulk: NonlinearOpt::new(&nlp, lambda, lead),
            finish: search,
        }
    }
}

impl Planner for Hybrid {
    fn plan_round(
        &self,
        problem: &Problem,
        state: &Surface,
        seed: u64,
        round: usize,
        steer: &Steering,
        done_so_far: Progress,
    ) -> RoundPlan {
        self.plan_round_shadowed(problem, state, state, seed, round, steer, done_so_far)
    }

    /// The debulk plans robustly on its own (`robust` passed on) from the nominal state;
    /// what of it the low corner's state allows ([`robust::safe_prefix`]) is kept, and the
    /// search finishes from both states after it.
    fn plan_round_shadowed(
        &self,
        problem: &Problem,
        state: &Surface,
        shadow: &Surface,
        seed: u64,
        round: usize,
        steer: &Steering,
        done_so_far: Progress,
    ) -> RoundPlan {
        let mut bulk = self
            .debulk
            .plan_round(problem, state, seed, round, steer, done_so_far);
        let mut shadow = shadow.clone();
        if let Some(u) = self.finish.params().robust() {
            let (k, after) =
                robust::safe_prefix(problem, &shadow, &bulk.cuts, &problem.tissue.low_corner(u));
            if k < bulk.cuts.len() {
                bulk.cuts.truncate(k);
                bulk.state = state.clone();
                bulk.state
                    .apply_all(&bulk.cuts, &problem.tissue, &problem.laser);
                bulk.cost = crate::metrics::cost(problem, &bulk.state, self.finish.lambda());
            }
            shadow = after;
        }
        let after = Progress {
            nodes_expanded: done_so_far.nodes_expanded + bulk.work,
            cuts: done_so_far.cuts + bulk.cuts.len(),
            best_cost: bulk.cost.min(done_so_far.best_cost),
            ..done_so_far
        };
        // The search's first cut leads the round only when the debulk cut nothing; after a
        // debulk, the debulk's first cut is the one the lead box guards.
        let finish = if bulk.cuts.is_empty() {
            self.finish
                .plan_round_shadowed(problem, state, &shadow, seed, round, steer, after)
        } else {
            self.finish.with_lead_robust(0.0).plan_round_shadowed(
                problem,
                &bulk.state,
                &shadow,
                seed,
                round,
                steer,
                after,
            )
        };
        let mut cuts = bulk.cuts;
        cuts.extend(finish.cuts);
        RoundPlan {
            cuts,
            state: finish.state,
            cost: finish.cost,
            work: bulk.work + finish.work,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_debulk_inherits_the_search_and_runs_one_start_at_its_own_tolerance() {
        let params = GraphParams {
            pseudo_constraint: Some(0.5),
            robust: Some(0.1),
            ..GraphParams::default()
        };
        let nlp = debulk_params(&params, 3.0, Some(0.05));
        assert_eq!(nlp.lambda, Some(3.0));
        assert_eq!(nlp.pseudo_constraint, Some(0.5));
        assert_eq!(nlp.robust, Some(0.1));
        assert_eq!(nlp.lead_robust, Some(0.05));
        assert_eq!(nlp.starts, Some(DEBULK_STARTS));
        assert_eq!(nlp.tol, Some(DEBULK_TOL));
        // The defaults of a search debulk the tumour: the nonlinear planner accepts them.
        let tumour = crate::scenario::problem("tumor-3d")
            .unwrap()
            .validate()
            .unwrap();
        assert!(debulk_params(&GraphParams::default(), DEFAULT_LAMBDA, None)
            .validate(&tumour)
            .is_ok());
    }
}
