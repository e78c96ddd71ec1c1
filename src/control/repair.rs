//! Plan repair (docs/model.md, "Plan repair"): the re-plan of a feedback decision when
//! `replan` is `repair`. Instead of searching again from scratch after every observation,
//! the decision keeps the rest of the last plan, re-simulates it from the believed surface
//! with the current estimate, keeps the cuts that are still safe and still gain, and
//! searches again only where the observation departed from the prediction: a small tree (or
//! a few nonlinear iterations) rooted at the believed surface, the kept cuts following its
//! cuts as a tail (graph search: also one appended after the kept cuts, the cheaper plan
//! wins). It plans in full only when the repaired plan keeps clearly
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
    /// A full plan after every observation (the paper's loop). The default: on the plant of
    /// tests/sensor_heights.rs (seeds 1-4) graph-search repair now ends at or below full's
    /// MSE, but nonlinear repair still ends at about 1.6 times full's (docs/model.md 5.7).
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
/// 200), from the believed surface. (20 ended at 1.76x full's MSE on the plant of
/// tests/sensor_heights.rs, seeds 1-4; 60 at 1.58x, as 200 did: the solve has converged.)
pub const LOCAL_NLP_ITER: usize = 60;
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
///
/// The local search is rooted at the believed surface, not at the state the kept cuts
/// reach. Rooted there (appending its cuts after the kept ones), the answered cut was
/// always the front of an older plan, planned against an older state and a wider box and
/// weakened by the checks to near the threshold: on the plant of tests/sensor_heights.rs
/// (seed 2, points) the first repaired cut, a 6.6 W cut tilted 0.35 rad from the first
/// plan, left the top of the angled crater's right wall (x ~ 1.93) steep and uncut, the
/// weak stale cuts answered after it never reached it, and from cut ~21 no plan that keeps
/// the objective could remove it: 3.3 % remaining (MSE 5.1e-3) against full's 1.8 %.
fn repair(r: &Replanning) -> Option<RoundPlan> {
    let lambda = r.job.planner.horizon().lambda;
    let cost_now = metrics::cost(r.problem, r.now, lambda);
    let mut kept = checked(r, &r.state.plan, r.now);
    let promised = r.state.predicted_cost;
    let departed = (kept.cost - promised).abs() > DEPARTED_REL * promised.abs().max(1e-12);
    if departed && !r.steer.cancelled() {
        // Two small searches: one rooted where the kept cuts end (its cuts appended, the
        // answered cut the kept plan's front), one re-rooted at the believed surface (the
        // kept cuts following its cuts as a tail, the answered cut one a search from the
        // observed state chose). The lower predicted cost wins, the re-rooted one on a tie.
        // The nonlinear planner searches re-rooted only: its appended plans won on cost and
        // then stalled (sensor_heights plant, seeds 1-4: MSE 1.1e-2 with both, 5.1e-3
        // re-rooted only, full 3.3e-3), and its solve from the observed state is fast.
        let rerooted = local_search(r, r.now);
        let mut all = rerooted.cuts.clone();
        all.extend_from_slice(&kept.cuts);
        let ahead = checked(r, &all, r.now);
        let mut work = rerooted.work;
        let best = if matches!(r.spec, PlannerSpec::GraphSearch(_)) {
            let appended = local_search(r, &kept.state);
            let mut all = kept.cuts.clone();
            all.extend_from_slice(&appended.cuts);
            let behind = checked(r, &all, r.now);
            work += appended.work;
            if behind.cost < ahead.cost {
                behind
            } else {
                ahead
            }
        } else {
            ahead
        };
        if best.cost < kept.cost {
            kept = best;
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

/// The local search of a repair, rooted at `from` (the believed surface): the job's planner
/// with a small tree ([`LOCAL_K_F`]) or a few outer iterations ([`LOCAL_NLP_ITER`]). Its
/// first cut is the answered one unless [`checked`] drops it; [`checked`] keeps every cut
/// safe whichever it is.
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
    let planned = on_planning_floor(r, now, cuts);
    let safe = feedback::safe_batch(
        r.problem,
        now,
        &planned,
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

/// The pseudo-constraint the job's planner keeps every cut of its plans on (docs/model.md
/// 5.4): the graph search's (default 1, the objective), the nonlinear planner's (default
/// 0, the floor itself).
fn planning_pseudo(spec: &PlannerSpec) -> f64 {
    match spec {
        PlannerSpec::GraphSearch(g) => g
            .pseudo_constraint
            .unwrap_or(crate::planner::graph::DEFAULT_PSEUDO_CONSTRAINT),
        PlannerSpec::NonlinearOpt(n) => n.pseudo_constraint.unwrap_or(0.0),
    }
}

/// `cuts` from `now`, each kept only where, fired with the planning tissue, it moves no
/// point below the planner's planning floor ([`planning_pseudo`]), as every node of the
/// planner's own tree is kept; a cut that would is weakened by bisection on its power
/// ([`feedback::SAFE_POWER_STEPS`] halvings) or left out where even that ablates nothing.
///
/// Without it a repaired plan could promise a cost by overcutting the objective that the
/// planner, which never plans below it, cannot reach from there. (Measured on the plant of
/// tests/sensor_heights.rs with cuts appended at the end: heights, seed 4, MSE 3.8e-2 to
/// 1.1e-3; seed 2 unchanged, see [`repair`].) With a planning floor of the floor itself
/// (pseudo 0, the nonlinear default) the worst-corner check of [`feedback::safe_batch`] is
/// the stronger one and this keeps every cut.
fn on_planning_floor(r: &Replanning, now: &Surface, cuts: &[Cut]) -> Vec<Cut> {
    let pseudo = planning_pseudo(r.spec);
    if pseudo <= 0.0 {
        return cuts.to_vec();
    }
    let p = r.problem;
    let (tissue, laser) = (&p.tissue, &p.laser);
    let fired = |s: &Surface, c: &Cut| {
        let mut next = s.clone();
        next.apply(c, tissue, laser);
        let keeps = s
            .points
            .iter()
            .zip(&next.points)
            .all(|(b, a)| a.z >= b.z || a.z >= p.planning_floor(a.x, a.y, pseudo) - LEAD_TOL);
        keeps.then_some(next)
    };
    let threshold = tissue.phi / laser.dt;
    feedback::keep_or_weaken(now, cuts, threshold, usize::MAX, fired)
}
