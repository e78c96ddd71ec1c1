//! The decision a feedback controller makes after each observation: the next cut, or done.
//! Stateless by design: a session is its job, the latest observation and the cut count, so
//! a service can persist it and resume after a restart with the same answers.

use serde::{Deserialize, Serialize};

use super::{StopReason, ValidJob};
use crate::metrics;
use crate::model::{Cut, Surface};
use crate::planner::policy::{self, Execution};
use crate::planner::{Progress, Steering};

/// What to do next.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Next {
    Cut(Cut),
    Done(StopReason),
}

#[derive(Debug, Clone)]
pub struct Decision {
    pub next: Next,
    /// Planner work spent on this decision (nodes expanded or solver iterations).
    pub work: u64,
    /// C* the nominal model predicts if the whole re-plan were executed.
    pub predicted_cost: f64,
}

/// Plans from `observed` (after `cuts_done` cuts) and returns the first cut of the plan, or
/// done when the budget is spent, the plan is cancelled, or the best plan improves C* by less
/// than eps_c of `initial_cost`. Round `cuts_done + 1` fixes the random draws.
pub fn decide(
    job: &ValidJob,
    observed: &Surface,
    initial_cost: f64,
    cuts_done: usize,
    steer: &Steering,
    progress: Progress,
) -> Decision {
    let h = job.planner.horizon();
    let now = metrics::cost(&job.problem, observed, h.lambda);
    let done = |r: StopReason| Decision {
        next: Next::Done(r),
        work: 0,
        predicted_cost: now,
    };
    if cuts_done >= h.max_cuts {
        return done(StopReason::MaxCuts);
    }
    if steer.cancelled() {
        return done(StopReason::Cancelled);
    }
    let planner = policy::resolve(&job.planner, &job.problem, Execution::FirstCutOnly);
    let r = planner.plan_round(
        &job.problem,
        observed,
        job.seed,
        cuts_done + 1,
        steer,
        progress,
    );
    if steer.cancelled() {
        return Decision {
            work: r.work,
            ..done(StopReason::Cancelled)
        };
    }
    if r.cuts.is_empty() || now - r.cost < h.eps_c * initial_cost {
        return Decision {
            work: r.work,
            ..done(StopReason::Converged)
        };
    }
    Decision {
        next: Next::Cut(r.cuts[0]),
        work: r.work,
        predicted_cost: r.cost,
    }
}
