//! Plan repair (docs/model.md, "Plan repair"): the re-plan of a feedback decision when
//! `replan` is `repair`. Instead of searching again from scratch after every observation,
//! the decision keeps the rest of the last plan, re-simulates it from the believed surface
//! with the current estimate, keeps the cuts that are still safe and still gain, and
//! searches again only where the observation departed from the prediction: a small tree (or
//! a few nonlinear iterations) rooted at the state the kept cuts reach, where the error left
//! is what the departure left. It plans in full only when the repaired plan keeps clearly
//! less of the gain the last plan promised. Every cut a decision answers, repaired or not,
//! is checked on the credible box's deepest corner ([`feedback::safe_batch`]).
//!
//! Like the rest of the step, a repair is a pure function of the stored state, the job and
//! the step number: a restarted session repairs the same way.

use serde::{Deserialize, Serialize};

use super::feedback::{self, FeedbackState};
use super::ValidJob;
use crate::metrics;
use crate::model::{Cut, Problem, Surface, Tissue};
use crate::planner::policy::{self, Execution};
use crate::planner::{GraphParams, NlpParams, PlannerSpec, Progress, RoundPlan, Steering};

/// How a feedback decision re-plans: `control.replan`, a session's `replan`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Replan {
    /// A full plan after every observation (the paper's loop). The default: under repair,
    /// graph-search sessions on two-cut can steer into states that no plan can finish
    /// (seed 2 of tests/sensor_heights.rs ends at 3.3 % remaining against 0.2 % in full).
    #[default]
    Full,
    /// Repair the rest of the last plan; plan in full only when the repair falls short, would
    /// end the session, or its answered cut fails the full plan's lead check.
    Repair,
}

/// Tree size of the local search of a graph-search repair: a few thousand expansions, tens
/// of milliseconds in 2-D, against the full plan's 1e5.
pub const LOCAL_K_F: usize = 1_500;
/// Outer iterations of the local nonlinear solve of a repair (the full plan's default is
/// 200), from the repaired state: the kept cuts are the warm start.
pub const LOCAL_NLP_ITER: usize = 20;
/// A repaired plan is clearly worse, and the decision plans in full, when it keeps less than
/// this fraction of the gain that the last plan still promised from the observed state.
pub const FALLBACK_GAIN: f64 = 0.5;
/// The repaired plan's cost departs from the last plan's prediction once they differ by
/// more than this, relative to the prediction (rounding only below it).
pub const DEPARTED_REL: f64 = 1e-9;
/// Offset of a local search's round number, so that its draws never repeat a full plan's.
const LOCAL_ROUND: usize = 1 << 24;

/// Everything a re-plan reads.
pub(super) struct Replanning<'a> {
    pub job: &'a ValidJob,
    pub state: &'a FeedbackState,
    /// The planning problem (estimated tissue, floor raised for the noise).
    pub problem: &'a Problem,
    pub spec: &'a PlannerSpec,
    /// The deepest-cutting tissue every answered cut must keep the floor for.
    pub worst: &'a Tissue,
    /// The believed surface the decision plans from.
    pub now: &'a Surface,
    pub steer: &'a Steering<'a>,
    pub progress: Progress,
    /// How the planner's rounds are executed (a single cut, or every cut of a batch).
    pub exec: Execution,
}

/// A decision's plan: every cut safe on the worst corner, in order, the state and cost the
/// planning tissue predicts after them, the work spent, and how it was planned.
pub(super) fn replan(r: &Replanning) -> (RoundPlan, Replan) {
    if r.job.replan == Replan::Repair && !r.state.plan.is_empty() {
        // A repair that would end the session (nothing left worth a cut) is not trusted to
        // say so: only a full plan decides that the work is done.
        let usable = |p: &RoundPlan| {
            !p.cuts.is_empty()
                && feedback::worth_cutting(r.job, r.state, r.now, p)
                && lead_safe(r, p)
        };
        if let Some(p) = repair(r).filter(usable) {
            return (p, Replan::Repair);
        }
    }
    (full(r), Replan::Full)
}

/// Whether the repaired plan's first cut, the one answered, passes what a full plan's first
/// cut passes in its planner: fired alone on the believed surface with the lead box's low
/// corner, no point goes below the floor, nor, where the planner keeps its lead cut on the
/// planning floor (identifying graph search, docs/model.md 5.5), below that floor. A repair
/// built from an older plan's cuts planned against an older, wider box has no such check of
/// its own; one that fails it is planned in full.
fn lead_safe(r: &Replanning, p: &RoundPlan) -> bool {
    let Some(cut) = p.cuts.first() else {
        return true;
    };
    let corner = r.problem.lead_corner.unwrap_or(*r.worst);
    let pseudo = match r.spec {
        PlannerSpec::GraphSearch(g) if g.lead_on_planning_floor => g
            .pseudo_constraint
            .unwrap_or(crate::planner::graph::DEFAULT_PSEUDO_CONSTRAINT),
        _ => 0.0,
    };
    let mut after = r.now.clone();
    after.apply(cut, &corner, &r.problem.laser);
    let prob = r.problem;
    let below = |q: &nalgebra::Point3<f64>| {
        prob.violates(q.x, q.y, q.z)
            || (pseudo > 0.0 && q.z < prob.planning_floor(q.x, q.y, pseudo) - LEAD_TOL)
    };
    r.now
        .points
        .iter()
        .zip(&after.points)
        .all(|(b, a)| below(b) || !below(a))
}

/// How far below the planning floor a repaired lead cut may leave a point, mm (rounding).
const LEAD_TOL: f64 = 1e-9;

/// A full round of the job's planner from the believed surface, its cuts kept only as
/// [`feedback::safe_batch`] keeps them on the worst corner (the planner's lead box already
/// keeps the first one safe; the check holds whatever the planner did).
fn full(r: &Replanning) -> RoundPlan {
    let planner = policy::resolve(r.spec, r.problem, r.exec);
    let round = r.state.cuts_done + 1;
    let p = planner.plan_round(r.problem, r.now, r.job.seed, round, r.steer, r.progress);
    let cuts = feedback::safe_batch(
        r.problem,
        r.now,
        &p.cuts,
        r.worst,
        usize::MAX,
        r.state.belief.sensed,
    );
    if cuts == p.cuts {
        return p;
    }
    let lambda = r.job.planner.horizon().lambda;
    let mut state = r.now.clone();
    state.apply_all(&cuts, &r.problem.tissue, &r.problem.laser);
    RoundPlan {
        cost: metrics::cost(r.problem, &state, lambda),
        cuts,
        state,
        work: p.work,
    }
}

/// The repaired plan, or None when it is clearly worse than the last plan promised.
fn repair(r: &Replanning) -> Option<RoundPlan> {
    let lambda = r.job.planner.horizon().lambda;
    let cost_now = metrics::cost(r.problem, r.now, lambda);
    let mut kept = checked(r, &r.state.plan, r.now);
    let promised = r.state.predicted_cost;
    let departed = (kept.cost - promised).abs() > DEPARTED_REL * promised.abs().max(1e-12);
    if departed && !r.steer.cancelled() {
        let local = local_search(r, &kept.state);
        let mut all = kept.cuts.clone();
        all.extend_from_slice(&local.cuts);
        let work = local.work;
        let joined = checked(r, &all, r.now);
        if joined.cost < kept.cost {
            kept = joined;
        }
        kept.work = work;
    }
    let promised_gain = cost_now - promised;
    let gain = cost_now - kept.cost;
    if promised_gain > 0.0 && gain < FALLBACK_GAIN * promised_gain {
        tracing::debug!(gain, promised_gain, "repair falls short: full plan");
        return None;
    }
    Some(kept)
}

/// The local search of a repair, rooted at `from` (the state the kept cuts reach): the
/// job's planner with a small tree ([`LOCAL_K_F`]) or a few outer iterations
/// ([`LOCAL_NLP_ITER`]). Its first cut is only the answered one where nothing was kept,
/// and [`checked`] keeps every cut safe whichever it is.
fn local_search(r: &Replanning, from: &Surface) -> RoundPlan {
    let spec = local_spec(r.spec);
    let planner = policy::resolve(&spec, r.problem, Execution::FirstCutOnly);
    let round = LOCAL_ROUND + r.state.cuts_done + 1;
    planner.plan_round(r.problem, from, r.job.seed, round, r.steer, r.progress)
}

/// The planner of a local search: the job's, with the small budget (a request's smaller
/// budget is kept).
pub fn local_spec(spec: &PlannerSpec) -> PlannerSpec {
    match spec {
        PlannerSpec::GraphSearch(g) => PlannerSpec::GraphSearch(GraphParams {
            k_f: Some(g.k_f.map_or(LOCAL_K_F, |k| k.min(LOCAL_K_F))),
            ..g.clone()
        }),
        PlannerSpec::NonlinearOpt(n) => PlannerSpec::NonlinearOpt(NlpParams {
            max_iter: Some(n.max_iter.map_or(LOCAL_NLP_ITER, |k| k.min(LOCAL_NLP_ITER))),
            ..n.clone()
        }),
    }
}

/// `cuts` from `now`, each kept (or weakened) only where it keeps the floor on the worst
/// corner ([`feedback::safe_batch`]) and left out where it removes nothing on the planning
/// tissue (a cut at the threshold answered first would end the session), then cut back to
/// the prefix that ends lowest on the planning tissue: cuts after that point only lose.
/// (The last lowest point, so that a plan that still holds is kept whole.)
fn checked(r: &Replanning, cuts: &[Cut], now: &Surface) -> RoundPlan {
    let lambda = r.job.planner.horizon().lambda;
    let (tissue, laser) = (&r.problem.tissue, &r.problem.laser);
    let safe = feedback::safe_batch(
        r.problem,
        now,
        cuts,
        r.worst,
        usize::MAX,
        r.state.belief.sensed,
    );
    let mut kept = Vec::with_capacity(safe.len());
    let mut s = now.clone();
    let (mut n, mut cost) = (0, metrics::cost(r.problem, &s, lambda));
    let mut moved = s.clone();
    for c in &safe {
        moved.apply(c, tissue, laser);
        let removes = moved
            .points
            .iter()
            .zip(&s.points)
            .any(|(a, b)| (a - b).norm() > feedback::MIN_REMOVED_DEPTH);
        if !removes {
            moved.points.clone_from(&s.points);
            continue;
        }
        s.points.clone_from(&moved.points);
        kept.push(*c);
        let c = metrics::cost(r.problem, &s, lambda);
        if c <= cost {
            (n, cost) = (kept.len(), c);
        }
    }
    let whole = n == kept.len();
    kept.truncate(n);
    let state = if whole {
        s
    } else {
        let mut s = now.clone();
        s.apply_all(&kept, tissue, laser);
        s
    };
    RoundPlan {
        cuts: kept,
        state,
        cost,
        work: 0,
    }
}
