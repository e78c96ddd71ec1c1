//! What the service bounds: the wall-clock time of a job and of a session step, the
//! estimated memory of the work it accepts, and how long it keeps finished work.
//!
//! Deadlines reach the planners through [`crate::planner::Steering`]'s deadline, checked where
//! the cancel flag is; work is sized by [`crate::control::cost`] before a job is queued or a
//! session created; the retention sweep runs on a thread of its own beside the workers.

use std::sync::Arc;
use std::time::Duration;

use chrono::Utc;

use super::jobs::Jobs;
use super::AppError;
use crate::control::cost::{self, Estimate};
use crate::control::ValidJob;
use crate::service::config::{
    DEFAULT_MAX_JOB_MEMORY, DEFAULT_MAX_JOB_S, DEFAULT_MAX_STEP_S, DEFAULT_RETENTION_S,
};

/// The service's limits, resolved from its flags.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Cap on a job's deadline (`--max-job-s`), counted from the start of its run.
    pub max_job: Duration,
    /// Limit of one session step's re-plan (`--max-step-s`).
    pub max_step: Duration,
    /// Largest estimated peak memory of a job or session, bytes (`--max-job-memory`).
    pub max_memory: u64,
    /// Age past which finished jobs and ended or idle sessions are deleted (`--retention-s`).
    pub retention: Duration,
}

impl Default for Limits {
    fn default() -> Limits {
        Limits {
            max_job: Duration::from_secs_f64(DEFAULT_MAX_JOB_S),
            max_step: Duration::from_secs_f64(DEFAULT_MAX_STEP_S),
            max_memory: DEFAULT_MAX_JOB_MEMORY as u64,
            retention: Duration::from_secs_f64(DEFAULT_RETENTION_S),
        }
    }
}

/// How often the retention sweep runs: min(retention / 2, 60 s), at least every 50 ms.
pub fn sweep_period(retention: Duration) -> Duration {
    (retention / 2).clamp(Duration::from_millis(50), Duration::from_secs(60))
}

impl Limits {
    /// The job's estimate, or a 422 naming the field that drives its memory when it is over
    /// `max_memory` (the field to lower, with the estimate and the limit in the message).
    pub fn admit(&self, job: &ValidJob) -> Result<Estimate, AppError> {
        cost::admit(job, self.max_memory).map_err(AppError::WorkLimit)
    }
}

impl Jobs {
    /// Deletes finished jobs and ended or idle sessions older than the retention, every
    /// [`sweep_period`], until shutdown. Safe beside other instances on the same store:
    /// each deletion is one statement over rows no run owns.
    pub(super) fn retention_loop(self: Arc<Self>) {
        let retention = self.cfg.limits.retention;
        let every = sweep_period(retention);
        loop {
            let cutoff = chrono::Duration::from_std(retention)
                .ok()
                .and_then(|r| Utc::now().checked_sub_signed(r));
            if let Some(cutoff) = cutoff {
                match self.store.delete_expired(cutoff) {
                    Ok(d) => {
                        // Always, not only when this sweep deleted some: another instance's
                        // sweep may have deleted what this cache still holds.
                        self.cache.forget_finished_before(cutoff);
                        self.metrics
                            .record_retention(d.jobs as u64, d.sessions as u64);
                        if d.jobs + d.sessions + d.deliveries > 0 {
                            tracing::info!(
                                jobs = d.jobs,
                                sessions = d.sessions,
                                deliveries = d.deliveries,
                                "retention: deleted expired records"
                            );
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "the retention sweep failed"),
                }
            }
            if self.is_stopping() || self.stop.wait(every) {
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sweep_runs_every_half_retention_at_most_a_minute() {
        assert_eq!(
            sweep_period(Duration::from_secs(604_800)),
            Duration::from_secs(60)
        );
        assert_eq!(sweep_period(Duration::from_secs(4)), Duration::from_secs(2));
        assert_eq!(
            sweep_period(Duration::from_millis(10)),
            Duration::from_millis(50)
        );
    }
}
