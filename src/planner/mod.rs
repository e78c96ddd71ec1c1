//! The planners (docs/model.md 5.1-5.2, 5.4). Each plans one *round*: from a given state, a
//! sequence of cuts and the state the nominal model predicts after them. The receding-horizon
//! loop in [`crate::control`] calls rounds repeatedly. Planners are synchronous, take a cancel
//! flag and report progress through a callback; they know nothing of HTTP or threads beyond
//! rayon, nor of control modes.
//!
//! - [`Planner`]: what every planner offers the control layer, one round at a time.
//! - [`spec`]: [`PlannerSpec`], the request's `planner` object, and its validation.
//! - [`policy`]: the one place where a request and the way its plans are executed
//!   ([`policy::Execution`]) become a planner with concrete parameters.
//! - [`graph`]: random-tree graph search; [`nonlinear`]: nonlinear optimisation;
//!   [`hybrid`]: the nonlinear planner debulks, the search finishes.
//!
//! Adding a planner: its own module (parameters implementing [`PlannerParams`], a type
//! implementing [`Planner`]), one variant in [`PlannerSpec`] with its arm in
//! `PlannerSpec::params`, and one arm in [`policy::resolve`], where planners are built.

pub mod graph;
pub mod hybrid;
pub mod nonlinear;
pub mod policy;
pub mod robust;
pub mod spec;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::model::{Cut, Problem, Surface};

pub use graph::{GraphParams, GraphSearch};
pub use hybrid::Hybrid;
pub use nonlinear::{NlpParams, NonlinearOpt};
pub use policy::Execution;
pub use spec::{
    Horizon, PlannerParams, PlannerSpec, DEFAULT_EPS_C, DEFAULT_MAX_CUTS, DEFAULT_MAX_ROUNDS,
};

/// One planning round, whatever the algorithm.
pub trait Planner: Send + Sync {
    /// Plans one round from `state` with the nominal model of `problem`. `seed` and `round`
    /// together fix every random draw; `done_so_far` is the progress of earlier rounds,
    /// which this round's reports continue.
    fn plan_round(
        &self,
        problem: &Problem,
        state: &Surface,
        seed: u64,
        round: usize,
        steer: &Steering,
        done_so_far: Progress,
    ) -> RoundPlan;

    /// As [`Planner::plan_round`], for a robust plan: `shadow` is the state the robust
    /// box's low corner has reached (the same points after the same cuts, [`robust`]). A
    /// planner that can keep every cut safe on it does; the default plans as `plan_round`
    /// and leaves the check to the caller ([`robust::safe_prefix`]).
    #[allow(clippy::too_many_arguments)]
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
        let _ = shadow;
        self.plan_round(problem, state, seed, round, steer, done_so_far)
    }
}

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

/// How a caller steers a running plan: a cancel flag and an optional deadline, both polled
/// between batches, and a sink for progress. `run` returns the best plan found so far once
/// the flag is set or the deadline has passed; the deadline is checked exactly where the
/// flag is, so a plan that finishes in time is the same with or without one.
pub struct Steering<'a> {
    pub cancel: &'a AtomicBool,
    pub progress: &'a (dyn Fn(&Progress) + Sync),
    /// Past this instant the plan stops as if cancelled, and says `deadline`.
    pub deadline: Option<Instant>,
}

impl<'a> Steering<'a> {
    /// Steering by `cancel` alone, reporting to `progress`.
    pub fn new(cancel: &'a AtomicBool, progress: &'a (dyn Fn(&Progress) + Sync)) -> Self {
        Steering {
            cancel,
            progress,
            deadline: None,
        }
    }

    /// Whether the plan should stop now: the flag is set or the deadline has passed.
    pub fn cancelled(&self) -> bool {
        self.cancel_requested() || self.deadline_passed()
    }

    /// Whether the cancel flag itself is set (a user or a shutdown, not the clock).
    pub fn cancel_requested(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    /// Whether the deadline, if any, has passed.
    pub fn deadline_passed(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
    }

    /// The same steering with the earlier of its deadline and `at`.
    pub fn with_deadline(&self, at: Option<Instant>) -> Steering<'a> {
        let deadline = match (self.deadline, at) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        Steering {
            cancel: self.cancel,
            progress: self.progress,
            deadline,
        }
    }
}

/// A steering that never cancels and drops progress.
pub fn unsteered<R>(f: impl FnOnce(&Steering) -> R) -> R {
    let flag = AtomicBool::new(false);
    let sink = |_: &Progress| {};
    f(&Steering::new(&flag, &sink))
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

/// Checks an uncertainty u of the tissue box (`lead_robust`, `robust`, both planners):
/// beta and phi may lie down to (1 - u) of nominal, u in [0, 0.5).
pub(crate) fn check_uncertainty(field: &str, u: f64, bad: &mut impl FnMut(&str, String)) {
    if !u.is_finite() || !(0.0..0.5).contains(&u) {
        bad(field, format!("must lie in [0, 0.5), got {u}"));
    }
}
