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
use super::{Plant, StopReason, ValidJob};
use crate::metrics;
use crate::model::{Cut, Surface};
use crate::planner::{Progress, Steering};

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
    /// Why the controller is done; None while it goes on.
    pub reason: Option<StopReason>,
    /// C* the nominal model predicts if the whole last re-plan were executed.
    pub predicted_cost: f64,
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
}

impl FeedbackState {
    /// Whether there is no next cut.
    pub fn is_done(&self) -> bool {
        self.next_cut.is_none()
    }

    fn apply(&mut self, d: &Decision, planned: bool) {
        self.work += d.work;
        self.rounds += usize::from(planned);
        self.predicted_cost = d.predicted_cost;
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
        reason: None,
        predicted_cost: c0,
    };
    let (d, planned) = decide(job, &state, &start, steer);
    state.apply(&d, planned);
    (state, d)
}

/// The pending `next_cut` was executed and `observed` measured: update the belief, re-plan
/// and choose the next cut. A state that is done answers done again and plans nothing.
pub fn step(
    job: &ValidJob,
    state: &FeedbackState,
    observed: Surface,
    steer: &Steering,
) -> (FeedbackState, Decision) {
    if state.is_done() {
        let d = Decision {
            next: Next::Done(state.reason.unwrap_or(StopReason::Converged)),
            work: 0,
            predicted_cost: state.predicted_cost,
        };
        return (state.clone(), d);
    }
    let mut next = state.clone();
    next.cuts_done += 1;
    next.belief = Belief::of(&observed);
    let (d, planned) = decide(job, &next, &observed, steer);
    next.apply(&d, planned);
    (next, d)
}

/// Plans from `now` (the belief's surface) and returns the plan's first cut, or done when a
/// budget is spent, the plan is cancelled, or the best plan improves C* by less than eps_c of
/// the initial C*. Round `cuts_done + 1` fixes the random draws. The flag says whether the
/// planner ran.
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
    };
    if steer.cancelled() {
        return (done(StopReason::Cancelled, 0), false);
    }
    if state.cuts_done >= h.max_cuts {
        return (done(StopReason::MaxCuts, 0), false);
    }
    if state.cuts_done >= h.max_rounds {
        return (done(StopReason::MaxRounds, 0), false);
    }
    let progress = Progress {
        round: state.cuts_done + 1,
        nodes_expanded: state.work,
        best_cost: cost_now,
        cuts: state.cuts_done,
    };
    let r = job.planner.plan_round(
        &job.problem,
        now,
        job.seed,
        state.cuts_done + 1,
        steer,
        progress,
    );
    if steer.cancelled() {
        return (done(StopReason::Cancelled, r.work), true);
    }
    if r.cuts.is_empty() || cost_now - r.cost < h.eps_c * state.initial_cost {
        return (done(StopReason::Converged, r.work), true);
    }
    let d = Decision {
        next: Next::Cut(r.cuts[0]),
        work: r.work,
        predicted_cost: r.cost,
    };
    (d, true)
}

/// What a feedback run did.
pub struct Run {
    pub cuts: Vec<Cut>,
    /// The plant's true surface at the end.
    pub truth: Surface,
    pub state: FeedbackState,
    pub stop: StopReason,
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
    while let Next::Cut(cut) = d.next {
        let (t, observed) = plant.step(&truth, &cut, cuts.len());
        truth = t;
        cuts.push(cut);
        (steer.progress)(&Progress {
            round: state.rounds,
            nodes_expanded: state.work,
            best_cost: metrics::cost(p, &observed, lambda),
            cuts: cuts.len(),
        });
        (state, d) = step(job, &state, observed, steer);
    }
    let stop = state.reason.unwrap_or(StopReason::Converged);
    Run {
        cuts,
        truth,
        state,
        stop,
    }
}
