//! Nonlinear optimisation planner (docs/model.md 5.1, paper II-B).
//!
//! # Problem
//! One vertical cut per location, the locations being the current state's points
//! (x_i, y_i). Power E_i in [0, E_max]; E_i dt <= phi is no cut. The depth at point j is
//!
//! ```text
//! D_j(E) = (1/beta) sum_i max(0, E_i dt g(r_ij) - phi),   g(r) = exp(-2 (r/w)^(2P))
//! ```
//!
//! and the planner solves `min_E |D(E) - D_d|^2  s.t.  D(E) <= D_c,  0 <= E <= E_max` with
//! `D_d = z - z_d` and `D_c = z - z_c` at every point (no row where there is no floor).
//!
//! # Sparsity
//! `g(r) E_max dt <= phi` beyond `r_max = crater_radius(E_max dt, phi, w, P)`, so every
//! location only touches the points within `r_max`, found with the bucket grid of
//! [`crate::model::spatial`]; nothing is ever n x n (`setup`). Locations none of whose
//! neighbours lies above the objective are dropped (a cut there can only add overcut), and
//! so are locations that cannot cut at all. Memory is O(pairs), and validation refuses a
//! problem whose beam would cover more than `max_pairs`.
//!
//! # Algorithm: trust-region sequential QP, Clarabel sub-problems
//! Each pair term `max(0, a E_i - phi)` is convex and piecewise linear in E_i, so D is
//! convex, the feasible set `{E : D(E) <= D_c}` is convex, and within one activation
//! pattern D is affine and |D - D_d|^2 an exact quadratic. At an iterate E^k, with a box
//! trust region |E - E^k|_inf <= Delta, the sub-problem is a sparse convex QP that
//! Clarabel (interior point) solves (`subproblem`; the loop around it is `solve`):
//! - objective: the Gauss-Newton model |D(E^k) + J d - D_d|^2 + mu |d|^2, J the right
//!   derivative of D (pairs active or exactly at their threshold). It is exact as long as
//!   the step keeps the activation pattern; the trust region handles the rest.
//! - constraint: *exact* over the whole trust region through the epigraph of each pair's
//!   term (`t_p >= 0, t_p >= (a (E_i + d_i) - phi) / beta, sum_p t_p <= D_c_j`). Pairs
//!   active across the region enter linearly, pairs inactive across it drop out, and so do
//!   rows that the region cannot push to their cap: the QP stays small.
//! - the step is checked on the true model: a row left above its cap by the solver's
//!   tolerance is repaired by shrinking only the power increases around it (D is monotone
//!   in every power, so no other row gets deeper); then the actual / predicted decrease
//!   ratio accepts or rejects the step and resizes Delta.
//! - E = 0 is stationary (the gradient vanishes below threshold): before each sub-problem
//!   every cut that is off at a point still above the objective is *parked* at its
//!   threshold phi / dt (where it removes nothing, so neither the objective nor
//!   feasibility changes), so that the model sees the slope of switching it on.
//!
//! A structured dense interior point (`ipm`) solves the 2-D sub-problems with ~3.5x
//! fewer instructions per round (the lifted terms eliminated in closed form, one small
//! Cholesky per Newton step); Clarabel takes the large (3-D) ones and any the dense one
//! fails on (`subproblem::DENSE_QP`). Its steps match Clarabel's to tolerance, but the
//! rounds end in slightly different local minima (golden plans' MSE moved both ways).
//!
//! Every iterate is feasible, so a cancelled run returns the best iterate it has.
//! Deterministic starting guesses run in parallel (`starts`, default 2 of 5, module
//! `starts`): a "locally uniform" guess that inverts the depth of a uniform neighbourhood,
//! then shallow active cuts at 1.2, 1.05, 1.5 phi / dt where the point lies above the
//! objective (as in the scipy peer), then the uniform guess at 0.7 of the depth. A guess is made feasible by scaling
//! it as a whole, or locally around the offending rows when that would halve it. The best
//! result wins, ties going to the earlier start, so the plan does not depend on the thread
//! count.
//!
//! Alternatives tried: a secant model that anticipates activations over the trust region,
//! a softplus continuation of the threshold (graduated non-convexity), a roughness penalty
//! continuation and greedy matching-pursuit starts all reached equal or worse local minima,
//! and took longer; parking is what lets the exact model reach the peer's minima or better.
//!
//! # Safety
//! The returned plan is re-simulated with the forward model ([`Surface::apply`]) and
//! checked point by point: a point that did not violate the floor must not violate it, and
//! a point that already did (a plant overcut seen in feedback) must not move deeper. The
//! planner caps such points' depth at 0 (as bounds on the powers around them) and, should
//! the re-simulation still disagree, scales every power down until it passes (D is
//! monotone in every E_i and E = 0 moves nothing). A plan that does not lower C* is
//! returned as no cuts.
//!
//! # Model mismatch
//! - Cut order: descending power, except that the first cut is the biggest one that,
//!   fired alone on the current state, respects the floor for every tissue in the box
//!   beta, phi in [(1-u) nominal, nominal], u = `lead_robust` (decided by
//!   [`crate::planner::policy`]: the paper's 5 % mismatch where only the first cut runs,
//!   0 where every cut does). Feedback executes only that cut before re-planning, so with
//!   a plant in the box it never violates the floor. When no cut qualifies, the biggest one
//!   that can is lowered until it does and the rest is re-optimised around it (`lead`).
//!   When no cut can be made safe alone, the round offers no cuts (feedback then stops, or
//!   the hybrid's graph search leads with a safe cut of its own).
//! - `robust: u` makes the whole round's plan safe for every tissue in the box (the
//!   constraint model uses the low corner; the feasible set stays convex), at the price
//!   of a more conservative plan. Each round plans from the *nominal* prediction; the
//!   feed-forward loop carries the low corner's own state over rounds and keeps only the
//!   prefix of a round's plan that leaves it above the floor ([`crate::planner::robust`]),
//!   so the guarantee holds for the whole open-loop plan.
//! - `pseudo_constraint: f` plans against the floor raised towards the objective, as in
//!   graph search ([`Problem::planning_floor`]). Unlike the search, a problem without a
//!   constraint has no cap rows at all, even at f = 1: the objective is only the target.

#[doc(hidden)]
pub mod bench;
mod ipm;
mod lead;
pub mod params;
mod setup;
mod solve;
mod starts;
mod subproblem;

use rayon::prelude::*;

pub use params::{
    NlpParams, Settings, DEFAULT_MAX_ITER, DEFAULT_MAX_PAIRS, DEFAULT_STARTS, DEFAULT_TOL,
    START_COUNT,
};

use super::{Planner, Progress, RoundPlan, Steering};
use crate::metrics;
use crate::model::{Problem, Surface};
use lead::Lead;
use setup::Setup;
use solve::{solve_from, Shared};

/// The nonlinear planner with every setting resolved, the lead box decided by
/// [`crate::planner::policy`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NonlinearOpt {
    settings: Settings,
}

impl NonlinearOpt {
    /// `params.lambda` and `params.lead_robust` are not read: `lambda` and `lead_robust`
    /// are the values decided for the job.
    pub fn new(params: &NlpParams, lambda: f64, lead_robust: f64) -> Self {
        NonlinearOpt {
            settings: Settings::new(params, lambda, lead_robust),
        }
    }
}

impl Planner for NonlinearOpt {
    /// Vertical cuts, one per location (the state's points), powers in [0, E_max], in
    /// descending power after the lead cut. Never returns a plan whose predicted state
    /// violates the constraint, nor one that moves an already violating point deeper;
    /// returns no cuts (and the state unchanged) when nothing lowers C*. No random draws:
    /// `seed` and `round` are not used.
    fn plan_round(
        &self,
        problem: &Problem,
        state: &Surface,
        _seed: u64,
        _round: usize,
        steer: &Steering,
        done_so_far: Progress,
    ) -> RoundPlan {
        plan_round(problem, state, &self.settings, steer, done_so_far)
    }
}

fn plan_round(
    problem: &Problem,
    state: &Surface,
    cfg: &Settings,
    steer: &Steering,
    done: Progress,
) -> RoundPlan {
    let c_now = metrics::cost(problem, state, cfg.lambda);
    let empty = |work: u64| RoundPlan {
        cuts: Vec::new(),
        state: state.clone(),
        cost: c_now,
        work,
    };
    if state.is_empty() || steer.cancelled() {
        return empty(0);
    }
    let s = setup::setup(problem, state, cfg);
    if s.nvar() == 0 {
        return empty(0);
    }
    let shared = Shared::new(steer, done, c_now);
    let mut e = best_start(&s, cfg, &shared);
    let mut lead = None;
    if cfg.lead_robust > 0.0 && !steer.cancelled() {
        lead = Lead::new(problem, state, &s, cfg.lead_robust).choose(&mut e, cfg, &shared);
    }
    let work = shared.iterations();
    if cfg.lead_robust > 0.0 && lead.is_none() && !steer.cancel_requested() {
        // No cut is safe alone for the lead box (every one left would cut into the floor on
        // some plant in it): offer none rather than a first cut that may violate. A deadline
        // is no excuse either: a session step past its limit still executes its cut.
        return empty(work);
    }
    let order = lead::order(&s, &e, lead);
    let Some(cuts) = lead::safe_cuts(problem, state, &s, &e, &order, cfg.robust) else {
        return empty(work);
    };
    let next = lead::simulate(problem, state, &cuts, &problem.tissue);
    let cost = metrics::cost(problem, &next, cfg.lambda);
    if cuts.is_empty() || cost >= c_now {
        return empty(work);
    }
    RoundPlan {
        cuts,
        state: next,
        cost,
        work,
    }
}

/// Runs the starts in parallel and keeps the best powers, ties going to the earlier start
/// (so the plan does not depend on the thread count).
fn best_start(s: &Setup, cfg: &Settings, shared: &Shared) -> Vec<f64> {
    let results: Vec<(Vec<f64>, f64)> = (0..cfg.starts)
        .into_par_iter()
        .map(|i| solve_from(s, starts::start(s, i), cfg.max_iter, cfg.tol, shared))
        .collect();
    let mut best = 0;
    for (i, r) in results.iter().enumerate() {
        if r.1 < results[best].1 {
            best = i;
        }
    }
    results
        .into_iter()
        .nth(best)
        .map(|r| r.0)
        .unwrap_or_default()
}

/// Bisection on [lo, hi] for the edge of a predicate that holds at `lo`: `steps` halvings,
/// each keeping the half whose ends disagree. Returns the final (lo, hi); `ok(lo)` holds
/// whenever it held at the start.
fn bisect(mut lo: f64, mut hi: f64, steps: usize, mut ok: impl FnMut(f64) -> bool) -> (f64, f64) {
    for _ in 0..steps {
        let mid = 0.5 * (lo + hi);
        if ok(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (lo, hi)
}

#[cfg(test)]
mod tests {
    use super::setup::setup;
    use super::starts::start;
    use super::subproblem::qp_step;
    use super::*;
    use crate::model::Cut;

    fn two_cut() -> Problem {
        crate::scenario::problem("two-cut")
            .unwrap()
            .validate()
            .unwrap()
    }

    #[test]
    fn the_sparse_model_matches_the_forward_model() {
        let p = two_cut();
        let state = p.initial_surface();
        let s = setup(&p, &state, &Settings::new(&NlpParams::default(), 2.0, 0.05));
        assert!(s.nvar() > 0 && s.nvar() < state.len());
        // Deterministic spread of powers, some below threshold.
        let e: Vec<f64> = (0..s.nvar())
            .map(|k| (k as f64 * 0.37).sin().abs() * p.laser.max_power)
            .collect();
        let dep = s.depth(&e);
        let cuts: Vec<Cut> = (0..s.nvar())
            .filter(|&k| s.is_cut(e[k]))
            .map(|k| Cut::vertical(s.xy[s.loc[k]].0, s.xy[s.loc[k]].1, e[k]))
            .collect();
        let mut next = state.clone();
        next.apply_all(&cuts, &p.tissue, &p.laser);
        for (j, (a, b)) in state.points.iter().zip(&next.points).enumerate() {
            assert!(((a.z - b.z) - dep[j]).abs() < 1e-12, "point {j}");
        }
    }

    #[test]
    fn a_sub_problem_step_is_feasible_after_repair() {
        let p = two_cut();
        let state = p.initial_surface();
        let s = setup(&p, &state, &Settings::new(&NlpParams::default(), 2.0, 0.05));
        let (e, cdep) = s.feasible_start(start(&s, 0));
        assert!(s.feasible(&cdep));
        let dep = s.depth(&e);
        let step = qp_step(&s, &e, &dep, &cdep, 0.25 * s.emax).ok().unwrap();
        let target: Vec<f64> = (0..s.nvar())
            .map(|k| (e[k] + step.d[k]).clamp(0.0, s.ub[k]))
            .collect();
        let (e2, cdep2) = s.repair(&e, target);
        assert!(s.feasible(&cdep2));
        assert!(s.objective(&s.depth(&e2)) < s.objective(&dep));
    }
}
