//! Batch decisions of the feedback controller (docs/model.md 5.5, "Observing every n
//! cuts"): a feed-forward round from the belief, its cuts kept only where they are safe for
//! the box's low corner.

use super::{budget_stop, planning, progress_at, worth_cutting, Decision, FeedbackState, Next};
use crate::control::repair::{self, Replan, Replanning};
use crate::control::tunnel;
use crate::control::{StopReason, ValidJob};
use crate::metrics;
use crate::model::{Cut, Problem, Surface, Tissue};
use crate::planner::policy::{self, Execution};
use crate::planner::{robust, PlannerSpec, RoundPlan, Steering};

/// What a batch decision plans with: [`planning`]'s problem (the estimate, the floor raised
/// for the noise) and planner (its first cut safe for the box), and the box's low corner
/// that every executed cut of the batch must keep the floor for ([`safe_batch`]): the box
/// is the estimate's credible box, or without identification the lead box (`lead_robust`,
/// default 5 %), or the request's `robust` box where wider. The planner is not made robust
/// itself: a robust search replays each node's whole path on every point (its cost grows
/// with the path times the grid, prohibitive on a 3-D grid), while the check of the plan
/// afterwards costs one pass per cut.
pub(super) fn batch_planning(
    job: &ValidJob,
    state: &FeedbackState,
) -> (Problem, PlannerSpec, Tissue) {
    let (problem, spec) = planning(job, state);
    // With identification, `planning` set the credible box's own corner.
    let worst = match (problem.lead_corner, spec.robust()) {
        (Some(corner), None) => corner,
        (Some(corner), Some(r)) => {
            let ff = problem.tissue.low_corner(r);
            Tissue {
                beta: corner.beta.min(ff.beta),
                phi: corner.phi.min(ff.phi),
            }
        }
        (None, r) => {
            let set = match &job.planner {
                PlannerSpec::GraphSearch(g) => g.lead_robust,
                PlannerSpec::NonlinearOpt(n) => n.lead_robust,
            };
            let u = policy::lead_robust(set, Execution::FirstCutOnly);
            problem.tissue.low_corner(r.map_or(u, |r| r.max(u)))
        }
    };
    (problem, spec, worst)
}

/// The cuts of `plan`, in order, that the batch executes: each one kept only if, fired on
/// the low corner's state after the cuts kept before it (from `now`), it moves no point
/// that respected the floor below it, nor one that did not deeper
/// ([`robust::respects`]). A cut that would is fired at the highest power that does not
/// (bisection, [`SAFE_POWER_STEPS`] halvings), or left out where even that ablates
/// nothing; then the next one is tried. Dropping the cut would leave a hole in a plan of
/// superposed cuts, while a slightly weaker one keeps most of what it removes. At most
/// `n` cuts. Depth grows as beta and phi shrink, so a batch safe on the low corner is safe
/// for every tissue of the box. With `tunnels` (the belief is read from heights) a cut must
/// also dig no tunnel on the low corner's state ([`crate::control::tunnel`]): a sensor
/// would never see the points it pushed under the surface.
pub fn safe_batch(
    problem: &Problem,
    now: &Surface,
    plan: &[Cut],
    worst: &Tissue,
    n: usize,
    tunnels: bool,
) -> Vec<Cut> {
    let fired = |shadow: &Surface, c: &Cut| {
        let mut next = shadow.clone();
        next.apply(c, worst, &problem.laser);
        let safe = robust::respects(problem, shadow, &next)
            && !(tunnels && tunnel::digs(problem, shadow, &next));
        safe.then_some(next)
    };
    // Below this power the low corner ablates nothing.
    let threshold = worst.phi / problem.laser.dt;
    keep_or_weaken(now, plan, threshold, n, fired)
}

/// `cuts` in order from `now`, at most `n`: each kept where `fired` accepts it on the state
/// the cuts kept before it reach (`fired` returns the state after it), else fired at the
/// highest power it accepts (bisection between `threshold` and the cut's power,
/// [`SAFE_POWER_STEPS`] halvings), else left out. The one rule of [`safe_batch`] and of a
/// repair's planning-floor check.
pub fn keep_or_weaken(
    now: &Surface,
    cuts: &[Cut],
    threshold: f64,
    n: usize,
    fired: impl Fn(&Surface, &Cut) -> Option<Surface>,
) -> Vec<Cut> {
    let mut shadow = now.clone();
    let mut kept = Vec::new();
    for c in cuts {
        if kept.len() >= n {
            break;
        }
        if let Some(next) = fired(&shadow, c) {
            shadow = next;
            kept.push(*c);
            continue;
        }
        let (mut lo, mut hi) = (threshold, c.power);
        let mut best = None;
        for _ in 0..SAFE_POWER_STEPS {
            let mid = 0.5 * (lo + hi);
            let weaker = Cut { power: mid, ..*c };
            match fired(&shadow, &weaker) {
                Some(next) => {
                    best = Some((weaker, next));
                    lo = mid;
                }
                None => hi = mid,
            }
        }
        if let Some((weaker, next)) = best {
            shadow = next;
            kept.push(weaker);
        }
    }
    kept
}

/// Halvings of the power range when [`safe_batch`] weakens a cut.
pub const SAFE_POWER_STEPS: usize = 8;

/// A decision that executes up to `want` cuts before the next observation (docs/model.md
/// 5.5, "Observing every n cuts"): one planning round as feed-forward plans it (every cut
/// of it executed: the hybrid debulk by default), from the belief's surface, its first cut
/// safe for the box. The batch is the plan's first `want` cuts that [`safe_batch`] keeps
/// on the box's low corner (fewer where the cut budget ends), whatever the planner did.
/// `max_rounds` counts decisions here, not cuts.
pub(super) fn decide_batch(
    job: &ValidJob,
    state: &FeedbackState,
    now: &Surface,
    steer: &Steering,
    want: usize,
) -> (Decision, bool, Vec<Cut>) {
    let h = job.planner.horizon();
    let cost_now = metrics::cost(&job.problem, now, h.lambda);
    let done = |r: StopReason, work: u64| Decision {
        next: Next::Done(r),
        work,
        predicted_cost: cost_now,
        plan: Vec::new(),
        replanned: None,
    };
    if let Some(r) = budget_stop(job, state, steer, state.rounds) {
        return (done(r, 0), false, Vec::new());
    }
    let n = want.min(h.max_cuts - state.cuts_done);
    let progress = progress_at(state, cost_now);
    let (problem, spec, worst) = batch_planning(job, state);
    let (full, how) = repair::replan(&Replanning {
        job,
        state,
        problem: &problem,
        spec: &spec,
        worst: &worst,
        now,
        steer,
        progress,
        exec: Execution::AllCuts,
    });
    let (batch, r) = plan_batch(&problem, now, &full, n, job, steer);
    if steer.cancel_requested() {
        return (done(StopReason::Cancelled, r.work), true, Vec::new());
    }
    // A batch decision is a feed-forward plan: it also ends the controller as one ends,
    // once what it gains is below eps_c of the initial C* (without this, 3-D batches go
    // on adding hundreds of cuts for gains of a few parts in 10^4 until the cut budget).
    if batch.is_empty()
        || !worth_cutting(job, state, now, &r)
        || cost_now - r.cost < h.eps_c * state.initial_cost
    {
        let why = if steer.deadline_passed() {
            StopReason::Deadline
        } else {
            StopReason::Converged
        };
        return (done(why, r.work), true, Vec::new());
    }
    let d = Decision {
        next: Next::Cut(batch[0]),
        work: r.work,
        predicted_cost: r.cost,
        plan: rest_of(job, &full.cuts, batch.len()),
        replanned: Some(how),
    };
    (d, true, batch)
}

/// A batch decision's plan: the first `n` cuts of the decision's plan `full` (one
/// feed-forward round from `now` on the planning problem, or its repair, every cut kept
/// safe on the low corner by [`safe_batch`]). Returns the batch and, as a round, its cuts,
/// the state they reach, its cost and the round's work. (A second round from the state the
/// kept cuts reach ended worse on tumor-3d: 2.59 % remaining.)
fn plan_batch(
    problem: &Problem,
    now: &Surface,
    full: &RoundPlan,
    n: usize,
    job: &ValidJob,
    steer: &Steering,
) -> (Vec<Cut>, RoundPlan) {
    let lambda = job.planner.horizon().lambda;
    let mut out = RoundPlan {
        cuts: Vec::new(),
        state: now.clone(),
        cost: metrics::cost(problem, now, lambda),
        work: full.work,
    };
    if steer.cancelled() {
        return (Vec::new(), out);
    }
    out.cuts = full.cuts[..n.min(full.cuts.len())].to_vec();
    out.state
        .apply_all(&out.cuts, &problem.tissue, &problem.laser);
    out.cost = metrics::cost(problem, &out.state, lambda);
    tracing::debug!(
        planned = full.cuts.len(),
        planned_cost = full.cost,
        kept = out.cuts.len(),
        cost = out.cost,
        "batch round"
    );
    (out.cuts.clone(), out)
}

/// What a repair keeps of a decision's plan `cuts` once its first `answered` cuts are
/// answered: the rest under `replan: repair`, nothing under `full`.
pub(super) fn rest_of(job: &ValidJob, cuts: &[Cut], answered: usize) -> Vec<Cut> {
    match job.replan {
        Replan::Repair => cuts.get(answered..).unwrap_or_default().to_vec(),
        Replan::Full => Vec::new(),
    }
}
