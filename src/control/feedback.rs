//! The feedback controller (docs/model.md, "Receding horizon"): after each executed cut,
//! take the measurement, update what the controller believes, re-plan from there and choose
//! the next cut.
//!
//! [`step`] is the one place this happens. The receding-horizon loop ([`run`]) and the
//! service's feedback sessions both call it, so a job and a session give the same cuts for
//! the same job, plant and seed. A step is a pure function of its inputs: the re-plan's
//! random draws are fixed by the seed and the step number, so a session can be stored,
//! restarted and resumed with the same answers. Everything a step needs between two cuts is
//! in [`FeedbackState`], which serialises, so the service can store it as it is.

use serde::{Deserialize, Serialize};

pub use super::belief::Belief;
use super::identify::{
    Estimate, EstimateAt, EstimateReport, Estimator, Identification, Range, BOX_SDS,
};
pub use super::sensor::Observation;
use batch::{batch_planning, decide_batch, rest_of};
pub use batch::{keep_or_weaken, safe_batch, SAFE_POWER_STEPS};

mod batch;
mod observe;
use super::model_check::{ModelCheck, ModelCheckReport};
use super::{Observe, MAX_OBSERVE_EVERY};
use crate::model::Problem;
use crate::planner::PlannerSpec;
use observe::update_belief;

/// The widest lead box a decision plans with (the planners take u below 0.5).
const MAX_LEAD_U: f64 = 0.45;
use super::repair::{self, Replan, Replanning};
use super::{Plant, StopReason, ValidJob};
use crate::metrics;
use crate::model::{Cut, Surface};
use crate::planner::policy::Execution;
use crate::planner::{Progress, RoundPlan, Steering};

/// A feedback controller between two cuts: everything the next decision needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeedbackState {
    pub cuts_done: usize,
    /// C* of the problem's initial surface: the convergence test is relative to it.
    pub initial_cost: f64,
    /// Planner work over all decisions so far.
    pub work: u64,
    /// Decisions that ran the planner (a decision stopped by a budget does not).
    #[serde(default)]
    pub rounds: usize,
    pub belief: Belief,
    /// The cut to execute next; None once done.
    pub next_cut: Option<Cut>,
    /// With `observe_every` above 1: the batch to execute before the next observation, in
    /// order (`next_cut` is its first); empty when one cut is observed at a time.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub next_cuts: Vec<Cut>,
    /// Why the controller is done; None while it goes on.
    pub reason: Option<StopReason>,
    /// C* the nominal model predicts if the whole last re-plan were executed.
    pub predicted_cost: f64,
    /// With `replan: repair`: the rest of the last plan after the cuts answered, which the
    /// next decision repairs ([`super::repair`]); empty under `full`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub plan: Vec<Cut>,
    /// How the last decision re-planned; None before any re-plan or where a budget stopped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replanned: Option<Replan>,
    /// Whether the model explains the observations so far (docs/model.md 5.6).
    #[serde(default)]
    pub model_check: ModelCheck,
}

/// What to do next.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Next {
    Cut(Cut),
    Done(StopReason),
}

/// One decision.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub next: Next,
    /// Planner work spent on this decision (nodes expanded or solver iterations).
    pub work: u64,
    /// C* the nominal model predicts if the whole re-plan were executed.
    pub predicted_cost: f64,
    /// The rest of the plan after the cuts answered (kept for a repair).
    pub plan: Vec<Cut>,
    /// How this decision re-planned; None where it did not plan.
    pub replanned: Option<Replan>,
}

impl FeedbackState {
    /// Whether there is no next cut.
    pub fn is_done(&self) -> bool {
        self.next_cut.is_none()
    }

    /// The cuts to execute before the next observation: the batch, else `next_cut` alone
    /// (empty once done).
    pub fn pending(&self) -> Vec<Cut> {
        if self.next_cuts.is_empty() {
            self.next_cut.into_iter().collect()
        } else {
            self.next_cuts.clone()
        }
    }

    /// The tissue estimate the last decision planned with and its credible box; None
    /// without identification.
    pub fn estimate(&self) -> Option<EstimateReport> {
        let est = self.belief.estimator.as_ref()?;
        let mut r = EstimateReport::from(&est.estimate());
        r.model_check = Some(self.model_check());
        Some(r)
    }

    /// The model check after the last observation.
    pub fn model_check(&self) -> ModelCheckReport {
        self.model_check.report()
    }

    fn apply(&mut self, d: &Decision, planned: bool) {
        self.work += d.work;
        self.rounds += usize::from(planned);
        self.predicted_cost = d.predicted_cost;
        self.plan = d.plan.clone();
        self.replanned = d.replanned;
        match d.next {
            Next::Cut(c) => {
                self.next_cut = Some(c);
                self.reason = None;
            }
            Next::Done(r) => {
                self.next_cut = None;
                self.reason = Some(r);
            }
        }
    }
}

/// The first decision, from the problem's initial surface.
pub fn begin(job: &ValidJob, steer: &Steering) -> (FeedbackState, Decision) {
    let p = &job.problem;
    let start = p.initial_surface();
    let c0 = metrics::cost(p, &start, job.planner.horizon().lambda);
    let mut state = FeedbackState {
        cuts_done: 0,
        initial_cost: c0,
        work: 0,
        rounds: 0,
        belief: Belief::of(&start),
        next_cut: None,
        next_cuts: Vec::new(),
        reason: None,
        predicted_cost: c0,
        plan: Vec::new(),
        replanned: None,
        model_check: ModelCheck::default(),
    };
    if let Some(id) = &job.identify {
        state.belief.estimator =
            Some(Estimator::new(p.tissue, id.uncertainty, id.noise_sd).with_shapes(&p.laser));
    }
    let (d, planned, batch) = decide_observing(job, &state, &start, steer);
    state.apply(&d, planned);
    state.next_cuts = batch;
    (state, d)
}

/// The surface the estimator's next rows difference against, and its sd relative to the
/// sensor's: the last raw measurement (each of the sensor's sd), or, before the first, the
/// surface the cuts were fired on (known exactly, or as uncertain as the belief says).
pub(super) fn fired_on(est: &Estimator, before: &Belief) -> (Surface, f64) {
    let sd = est.estimate().noise_sd;
    let believed = before.surface();
    match est.last_measured(&believed) {
        Some(s) => (s, 1.0),
        None if sd > 0.0 => (believed, before.mean_var().sqrt() / sd),
        None => (believed, 0.0),
    }
}

/// The problem and planner a decision plans with. Without identification, the job's. With
/// it: the estimated tissue for the cost, the floor raised by three sds of the belief's
/// heights (the noise), and a lead box wide enough to hold the estimate's credible box (the
/// lead box is (1 - u) of the estimate, so u covers the deeper of the box's two low edges).
fn planning(job: &ValidJob, state: &FeedbackState) -> (Problem, PlannerSpec) {
    let belief = &state.belief;
    let Some(est) = &belief.estimator else {
        return (job.problem.clone(), job.planner.clone());
    };
    let e = est.estimate().in_box();
    let mut p = job.problem.clone();
    // The crater shape in use, its spot widened to the credible set's widest.
    p.laser = est.safety_laser(&job.problem.laser);
    p.tissue = e.tissue();
    p.lead_corner = Some(e.bounds.deepest());
    relevel(&mut p, &job.problem, e.bounds.phi.lo);
    // On a mismatch the floor is raised by the residual the model does not explain too.
    let check = &state.model_check;
    let unexplained = if check.mismatch() {
        BOX_SDS * check.unexplained_sd()
    } else {
        0.0
    };
    let margin = BOX_SDS * belief.max_sd() + unexplained;
    if margin > 0.0 {
        if let Some(c) = &mut p.constraint {
            c.values.iter_mut().for_each(|z| *z += margin);
        }
    }
    let mut spec = job
        .planner
        .with_lead_robust_at_least(conservative_u(&e, check));
    if let PlannerSpec::GraphSearch(g) = &mut spec {
        g.lead_on_planning_floor = true;
    }
    (p, spec)
}

/// How much a mismatch widens the lead box (relative u), beside the estimate's own box.
pub const MISMATCH_WIDEN: f64 = 0.1;

/// [`box_u`], widened by [`MISMATCH_WIDEN`] while the model check says mismatch: the
/// planner then keeps the first cut safe for a deeper-cutting tissue, so it cuts less.
fn conservative_u(e: &Estimate, check: &ModelCheck) -> f64 {
    let u = box_u(e);
    if check.mismatch() {
        (u + MISMATCH_WIDEN).min(MAX_LEAD_U)
    } else {
        u
    }
}

/// The graph search's power levels for a tissue whose threshold may be as low as `phi_lo`:
/// where the job's levels are the default count spread from the nominal threshold to
/// E_max (docs/model.md 5.2), they are spread from `phi_lo` instead, so that the search can
/// still fire shallow cuts on a tissue that ablates at a lower threshold than nominal
/// (levels from the nominal phi cut at least (phi - phi_lo) / beta deep). Levels the
/// request lists are kept as they are.
fn relevel(p: &mut Problem, nominal: &Problem, phi_lo: f64) {
    let l = &nominal.laser;
    let n = l.power_levels.len();
    let default = crate::model::Laser::default_levels(nominal.tissue.phi, l.dt, l.max_power, n);
    if n > 1 && l.power_levels == default && phi_lo > 0.0 && phi_lo / l.dt < l.max_power {
        p.laser.power_levels = crate::model::Laser::default_levels(phi_lo, l.dt, l.max_power, n);
    }
}

/// The pending `next_cut` was executed and `observed` measured (the points, or heights on
/// the grid): update the belief, re-plan and choose the next cut. A state that is done
/// answers done again and plans nothing.
pub fn step(
    job: &ValidJob,
    state: &FeedbackState,
    observed: impl Into<Observation>,
    steer: &Steering,
) -> (FeedbackState, Decision) {
    let observed = observed.into();
    if state.is_done() {
        let d = Decision {
            next: Next::Done(state.reason.unwrap_or(StopReason::Converged)),
            work: 0,
            predicted_cost: state.predicted_cost,
            plan: Vec::new(),
            replanned: None,
        };
        return (state.clone(), d);
    }
    let mut next = state.clone();
    let batch = state.pending();
    next.cuts_done += batch.len().max(1);
    let fired: Vec<Cut> = if batch.len() > 1 {
        batch
    } else {
        state.next_cut.into_iter().collect()
    };
    if !fired.is_empty() {
        let (belief, inn) = update_belief(job, &state.belief, &fired, &observed);
        next.belief = belief;
        next.model_check.record(inn);
        let rejected = next
            .belief
            .estimator
            .as_ref()
            .is_some_and(|e| e.shape_rejected());
        next.model_check.record_shape(rejected);
        if let Some(est) = &mut next.belief.estimator {
            est.check = Some(next.model_check.clone());
        }
    }
    let now = next.belief.surface();
    let (d, planned, batch) = decide_observing(job, &next, &now, steer);
    next.apply(&d, planned);
    next.next_cuts = batch;
    (next, d)
}

/// Why a decision stops before it plans, if it does: cancelled, or a budget spent. `rounds`
/// is what the round budget counts (one-cut decisions: the cuts done; batches: the rounds).
fn budget_stop(
    job: &ValidJob,
    state: &FeedbackState,
    steer: &Steering,
    rounds: usize,
) -> Option<StopReason> {
    let h = job.planner.horizon();
    if steer.cancelled() {
        Some(StopReason::stopped(steer))
    } else if state.cuts_done >= h.max_cuts {
        Some(StopReason::MaxCuts)
    } else if rounds >= h.max_rounds {
        Some(StopReason::MaxRounds)
    } else {
        None
    }
}

/// The progress a decision starts from (its round is the next one).
fn progress_at(state: &FeedbackState, cost_now: f64) -> Progress {
    Progress {
        round: state.rounds + 1,
        nodes_expanded: state.work,
        best_cost: cost_now,
        cuts: state.cuts_done,
    }
}

/// Plans from `now` (the belief's surface) and returns the plan's first cut, or done when a
/// budget is spent, the plan is cancelled, or the best plan's gain is too small to act on
/// ([`worth_cutting`]). Round `cuts_done + 1` fixes the random draws. The flag says whether
/// the planner ran.
fn decide(
    job: &ValidJob,
    state: &FeedbackState,
    now: &Surface,
    steer: &Steering,
) -> (Decision, bool) {
    let h = job.planner.horizon();
    let cost_now = metrics::cost(&job.problem, now, h.lambda);
    let done = |r: StopReason, work: u64| Decision {
        next: Next::Done(r),
        work,
        predicted_cost: cost_now,
        plan: Vec::new(),
        replanned: None,
    };
    // One round per executed cut: the round budget counts the cuts.
    if let Some(r) = budget_stop(job, state, steer, state.cuts_done) {
        return (done(r, 0), false);
    }
    let progress = progress_at(state, cost_now);
    let (problem, spec, worst) = batch_planning(job, state);
    let (r, how) = repair::replan(&Replanning {
        job,
        state,
        problem: &problem,
        spec: &spec,
        worst: &worst,
        now,
        steer,
        progress,
        exec: Execution::FirstCutOnly,
    });
    if steer.cancel_requested() {
        return (done(StopReason::Cancelled, r.work), true);
    }
    if r.cuts.is_empty() || !worth_cutting(job, state, now, &r) {
        // A re-plan cut short by the deadline that found nothing worth a cut has not
        // converged: it ran out of time.
        let why = if steer.deadline_passed() {
            StopReason::Deadline
        } else {
            StopReason::Converged
        };
        return (done(why, r.work), true);
    }
    // Past the deadline too, the first cut of the best plan found so far is worth executing:
    // a session step answers with it, and a job stops at its next decision.
    let cut = excite(job, &state.belief, &problem, now, r.cuts[0]);
    // Read from heights, a cut must not push tissue under the visible surface below the
    // objective, where the sensor would never see it (docs/model.md, "The sensor").
    let cut = if state.belief.sensed {
        let worst = problem.lead_corner.unwrap_or(problem.tissue);
        match super::tunnel::guard(&problem, now, cut, &worst) {
            Some(c) => c,
            None => return (done(StopReason::Converged, r.work), true),
        }
    } else {
        cut
    };
    // Identifying, a nonlinear plan whose lead cut removes nothing from the believed
    // surface with the estimated tissue gains nothing expected, whatever the rest of the
    // plan promises: the lead cut, lowered until it is safe for the lead box, can sit at
    // the estimate's threshold, and the re-plan from the unchanged state (deterministic)
    // would fire it again and again to the budget. (The graph search's re-plan draws
    // afresh each round, and its lowest levels, spread from the box's low threshold, can
    // remove nothing on the estimate while the next round finds work: it goes on.)
    if state.belief.estimator.is_some()
        && matches!(spec, PlannerSpec::NonlinearOpt(_))
        && !removes_material(now, &cut, &problem)
    {
        return (done(StopReason::Converged, r.work), true);
    }
    let d = Decision {
        next: Next::Cut(cut),
        work: r.work,
        predicted_cost: r.cost,
        plan: rest_of(job, &r.cuts, 1),
        replanned: Some(how),
    };
    (d, true)
}

/// A cut that moves no point farther than this (mm) removes nothing: a nanometre, far
/// below any sensor's resolution (a lead cut lowered to just above the threshold moves
/// points by about 1e-9 of its depth scale).
pub const MIN_REMOVED_DEPTH: f64 = 1e-6;

/// Whether `cut`, fired on `now` with the planning problem's tissue, moves any point by
/// more than [`MIN_REMOVED_DEPTH`].
fn removes_material(now: &Surface, cut: &Cut, problem: &Problem) -> bool {
    let mut s = now.clone();
    s.apply(cut, &problem.tissue, &problem.laser);
    s.points
        .iter()
        .zip(&now.points)
        .any(|(a, b)| (a - b).norm() > MIN_REMOVED_DEPTH)
}

/// Halvings of the power range when [`excite`] strengthens a cut.
pub const EXCITE_POWER_STEPS: usize = 10;

/// The cut to execute in place of the plan's first cut `cut` while the estimate is
/// uncertain (docs/model.md 5.5, "Excitation"): the same cut at the highest power up to
/// E_max with which, fired on `now` with the deepest tissue of the planning box (the
/// lead box's low corner, deeper than every tissue of the credible box), every point the
/// stronger cut moves deeper than the planned one ends at or above the objective raised
/// by the noise margin, and above the planning problem's floor (raised by it already). Points it moves no deeper than the
/// plan does keep the plan's safety. No tissue of the box can therefore overcut with it,
/// and a stronger cut's rows span a wider range of delivered energy E g(d), which is what
/// separates 1/beta from phi/beta when the plan's cuts are all near threshold. `cut` as
/// it is without identification, with `excite` 0, or once beta's and phi's relative sds
/// are at most `excite`. A pure function of its inputs, as the decision must be.
fn excite(job: &ValidJob, belief: &Belief, problem: &Problem, now: &Surface, cut: Cut) -> Cut {
    let (Some(id), Some(est)) = (&job.identify, &belief.estimator) else {
        return cut;
    };
    let e = est.estimate().in_box();
    let rel =
        (e.beta_sd / e.beta.max(f64::MIN_POSITIVE)).max(e.phi_sd / e.phi.max(f64::MIN_POSITIVE));
    let top = problem.laser.max_power;
    // Without noise (a noiseless sensor is held at the estimator's floor sd) any two rows
    // at different energies pin theta exactly: nothing to spread the regressor for.
    let noiseless = e.noise_sd <= super::identify::MIN_NOISE_SD;
    if id.excite <= 0.0 || noiseless || rel <= id.excite || cut.power >= top {
        return cut;
    }
    let worst = problem.lead_tissue(box_u(&e));
    let margin = BOX_SDS * belief.max_sd();
    let fire = |power: f64| {
        let mut s = now.clone();
        s.apply(&Cut { power, ..cut }, &worst, &problem.laser);
        s
    };
    let planned = fire(cut.power);
    let ok = |power: f64| {
        let s = fire(power);
        s.points.iter().zip(&planned.points).all(|(a, b)| {
            a.z >= b.z
                || a.z
                    >= Problem::floor_between(
                        problem.zc(a.x, a.y),
                        problem.zd(a.x, a.y) + margin,
                        1.0,
                    )
        })
    };
    if ok(top) {
        return Cut { power: top, ..cut };
    }
    let (mut lo, mut hi) = (cut.power, top);
    for _ in 0..EXCITE_POWER_STEPS {
        let mid = 0.5 * (lo + hi);
        if ok(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Cut { power: lo, ..cut }
}

/// Whether the re-plan `r` from `now` (the belief's surface) is worth executing its first
/// cut.
///
/// Without identification: the paper's rule, the plan gains at least eps_c of the initial
/// C*. With it (docs/model.md 5.5): the plan, whose every cut the planner kept safe, must
/// gain more than the belief's noise alone could show ([`noise_gain`]); eps_c applies only
/// where the request sets it. What stops the cutting is that the gain left can no longer
/// be told from noise, not a fixed fraction of the initial cost. The executed cut's own
/// gain is not required to clear the bound: while the credible box is wide the safe first
/// cut is small, yet it is what narrows the box for the cuts after it.
pub fn worth_cutting(job: &ValidJob, state: &FeedbackState, now: &Surface, r: &RoundPlan) -> bool {
    let lambda = job.planner.horizon().lambda;
    let cost_now = metrics::cost(&job.problem, now, lambda);
    let gain = cost_now - r.cost;
    if state.belief.estimator.is_none() {
        return gain >= job.planner.horizon().eps_c * state.initial_cost;
    }
    let set = match &job.planner {
        PlannerSpec::GraphSearch(g) => g.eps_c,
        PlannerSpec::NonlinearOpt(n) => n.eps_c,
    };
    gain > noise_gain(&state.belief) && set.is_none_or(|e| gain >= e * state.initial_cost)
}

/// The largest C* gain that a re-plan could show on a surface that is already at the
/// objective, from the belief's height uncertainty alone, at 3 sd (docs/model.md 5.5).
///
/// There the errors the controller sees are e_i ~ N(0, v_i), v_i the belief's variance of
/// point i. A plan cannot cut below the objective to gain (overcut only costs), so the most
/// it can gain is removing the positive errors: G = sum max(0, e_i)^2, with mean
/// sum v_i / 2 and variance sum 5 v_i^2 / 4 (E max(0, e)^4 = 3 v^2 / 2). The threshold is
/// mean + 3 sd; for n points all of variance sigma^2, sigma^2 (n / 2 + 3 sqrt(5 n / 4)).
/// An exactly known surface (variance 0) gives 0: any gain is real.
pub fn noise_gain(belief: &Belief) -> f64 {
    let (s1, s2) = (0..belief.surface.len()).fold((0.0, 0.0), |(a, b), i| {
        let v = belief.var_at(i);
        (a + v, b + v * v)
    });
    s1 / 2.0 + BOX_SDS * (1.25 * s2).sqrt()
}

/// [`Observe::Settled`]: the estimate has settled once each side of its credible box lies
/// within this fraction of the estimate (the 3 % after 5 cuts).
pub const SETTLED_REL: f64 = 0.03;
/// [`Observe::Settled`]: single cuts before batches, whether or not the estimate settled
/// (a batch is safe for whatever box the estimate has; a narrow one only makes it bolder).
pub const SETTLE_MAX_CUTS: usize = 5;

/// Cuts the schedule asks the next decision to execute before observing (before budgets).
pub fn scheduled_batch(job: &ValidJob, state: &FeedbackState) -> usize {
    match job.observe {
        Observe::Every(n) => n.max(1),
        Observe::Settled => {
            let settled = match &state.belief.estimator {
                None => true,
                Some(est) => {
                    let e = est.estimate();
                    let rel =
                        |r: Range, v: f64| (v - r.lo).max(r.hi - v) / v.max(f64::MIN_POSITIVE);
                    state.cuts_done >= SETTLE_MAX_CUTS
                        || (rel(e.bounds.beta, e.beta) <= SETTLED_REL
                            && rel(e.bounds.phi, e.phi) <= SETTLED_REL)
                }
            };
            if settled {
                MAX_OBSERVE_EVERY
            } else {
                1
            }
        }
    }
}

/// The next decision and the batch to execute before the next observation: one cut at a
/// time ([`decide`], the paper's loop) where the schedule asks for one, else
/// [`decide_batch`]. The batch is empty when it is the decision's cut alone.
fn decide_observing(
    job: &ValidJob,
    state: &FeedbackState,
    now: &Surface,
    steer: &Steering,
) -> (Decision, bool, Vec<Cut>) {
    let want = scheduled_batch(job, state);
    if want <= 1 {
        let (d, planned) = decide(job, state, now, steer);
        return (d, planned, Vec::new());
    }
    let (d, planned, mut batch) = decide_batch(job, state, now, steer, want);
    if batch.len() <= 1 {
        batch.clear();
    }
    (d, planned, batch)
}

/// The relative width u of a lead or robust box (the box's low corner is (1 - u) of the
/// estimate) that holds the estimate's credible box: the deeper of its two low edges.
fn box_u(e: &Estimate) -> f64 {
    (1.0 - e.bounds.beta.lo / e.beta)
        .max(1.0 - e.bounds.phi.lo / e.phi.max(f64::MIN_POSITIVE))
        .clamp(0.0, MAX_LEAD_U)
}

/// What a feedback run did.
pub struct Run {
    pub cuts: Vec<Cut>,
    /// The plant's true surface at the end.
    pub truth: Surface,
    pub state: FeedbackState,
    pub stop: StopReason,
    /// Measurements taken: one per executed batch (per cut unless `observe_every` batches).
    pub observations: usize,
    /// The tissue estimate after every cut, when the job identifies.
    pub identification: Option<Identification>,
    /// The model check after the last observation, and the first observation that found
    /// a mismatch.
    pub model_check: ModelCheckReport,
    pub first_mismatch: Option<usize>,
}

/// The receding-horizon loop in feedback mode: execute each decided cut on the plant (the
/// job's, or the nominal model), measure, step, until done.
pub fn run(job: &ValidJob, steer: &Steering) -> Run {
    let p = &job.problem;
    let lambda = job.planner.horizon().lambda;
    let nominal = Plant::nominal(p, job.seed);
    let plant = job.plant.as_ref().unwrap_or(&nominal);
    let mut truth = p.initial_surface();
    let mut cuts = Vec::new();
    let (mut state, mut d) = begin(job, steer);
    let mut history = Vec::new();
    let mut observations = 0;
    while let Next::Cut(_) = d.next {
        // Execute the batch (one cut unless `observe_every` says more), then measure once:
        // the noise of the measurement after cut k is drawn from stream k, as per cut.
        for cut in state.pending() {
            truth = plant.execute(&truth, &cut, cuts.len());
            cuts.push(cut);
        }
        let observed = plant.observe(&truth, cuts.len() - 1);
        observations += 1;
        // The cost the sensor shows: of the points measured, else of the belief after them.
        let shown = match &observed {
            Observation::Points(s) => Some(metrics::cost(p, s, lambda)),
            Observation::Heights(_) => None,
        };
        let progress = Progress {
            round: state.rounds,
            nodes_expanded: state.work,
            best_cost: shown.unwrap_or(state.predicted_cost),
            cuts: cuts.len(),
        };
        (steer.progress)(&progress);
        (state, d) = step(job, &state, observed, steer);
        if let Some(est) = &state.belief.estimator {
            history.push(EstimateAt::of(cuts.len(), &est.estimate()));
        }
        tracing::debug!(
            cuts = cuts.len(),
            next_batch = state.pending().len(),
            decisions = state.rounds,
            predicted_cost = state.predicted_cost,
            estimate = ?state.estimate().map(|e| (e.beta, e.phi, e.bounds)),
            "feedback observation"
        );
    }
    let stop = state.reason.unwrap_or(StopReason::Converged);
    let identification = state.belief.estimator.as_ref().map(|est| {
        let e = est.estimate();
        Identification {
            beta: e.beta,
            phi: e.phi,
            beta_sd: e.beta_sd,
            phi_sd: e.phi_sd,
            bounds: e.bounds,
            shape: e.shape,
            history,
        }
    });
    Run {
        cuts,
        truth,
        stop,
        observations,
        identification,
        model_check: state.model_check(),
        first_mismatch: state.model_check.first_mismatch(),
        state,
    }
}
