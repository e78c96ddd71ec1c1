//! Live state across instances on a shared store: a job may run on one instance and be
//! watched or cancelled through another. One thread per instance polls the store twice a
//! second, and only for what it has live:
//! - the jobs its workers run: cancels requested elsewhere (between the run's progress
//!   writes) reach the planner's flag;
//! - the jobs it watches that another instance runs (or that wait in the queue): their
//!   stored snapshot (the owner writes progress as often as this polls) goes to the
//!   watchers, and the final one ends the watch;
//! - the jobs in its status cache that have not finished and do not run here: re-read in
//!   one query, so that a status read here shows another instance's claim, progress,
//!   cancel or finish at most [`SYNC_EVERY`] plus one store round trip late (the staleness
//!   bound of `GET /v1/jobs/{id}` across instances).
//!
//! A single instance with its embedded store has everything in memory and runs no such
//! thread.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use chrono::Utc;

use super::jobs::{Job, Jobs};

/// How often the store is polled for other instances' changes.
pub const SYNC_EVERY: Duration = Duration::from_millis(250);
/// Most ids in one re-read of cached jobs.
const REFRESH_BATCH: usize = 500;

impl Jobs {
    pub(super) fn sync_loop(self: Arc<Self>) {
        while !self.is_stopping() {
            self.sync_once();
            if self.stop.wait(SYNC_EVERY) {
                break;
            }
        }
    }

    /// One poll: cancels for the runs here, snapshots for the jobs watched here, the
    /// cached status of the rest.
    pub(super) fn sync_once(&self) {
        self.refresh_cache();
        let live = self.hub.all_with_ids();
        if live
            .iter()
            .any(|(_, l)| l.running_here.load(Ordering::SeqCst))
        {
            match self.store.cancel_requests(self.instance) {
                Ok(ids) => {
                    for id in ids {
                        if let Some(l) = self.hub.get(id) {
                            if !l.user_cancel.load(Ordering::SeqCst) {
                                tracing::info!(job = %id, "cancel requested through another instance");
                                l.cancel_by_user();
                                l.tx.send_modify(|v| v.cancel_requested = true);
                            }
                        }
                    }
                }
                Err(e) => tracing::warn!(error = %e, "polling for cancels failed"),
            }
        }
        for (id, l) in live {
            if l.running_here.load(Ordering::SeqCst) || l.tx.receiver_count() == 0 {
                continue;
            }
            let rec = match self.store.job(id) {
                Ok(Some(r)) => r,
                Ok(None) => continue,
                Err(e) => {
                    tracing::warn!(job = %id, error = %e, "polling a watched job failed");
                    continue;
                }
            };
            let job = Job::of(&rec, Utc::now());
            // A worker here may have claimed it meanwhile: its own snapshots win.
            if l.running_here.load(Ordering::SeqCst) {
                continue;
            }
            if job.state.is_terminal() {
                self.publish_final(job);
            } else {
                l.tx.send_if_modified(|v| {
                    let changed = v.state != job.state
                        || v.progress != job.progress
                        || v.cancel_requested != job.cancel_requested
                        || v.attempts != job.attempts;
                    if changed {
                        *v = job;
                    }
                    changed
                });
            }
        }
    }
}

impl Jobs {
    /// Re-reads the cached jobs that have not finished and do not run here; an entry
    /// written since it was listed keeps the newer write, one the store no longer has is
    /// forgotten.
    fn refresh_cache(&self) {
        let here = |id| {
            self.hub
                .get(id)
                .is_some_and(|l| l.running_here.load(Ordering::SeqCst))
        };
        let pending: Vec<(uuid::Uuid, u64)> = self
            .cache
            .unfinished()
            .into_iter()
            .filter(|(id, _)| !here(*id))
            .collect();
        for batch in pending.chunks(REFRESH_BATCH) {
            let ids: Vec<uuid::Uuid> = batch.iter().map(|(id, _)| *id).collect();
            let recs = match self.store.jobs(&ids) {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!(error = %e, "re-reading cached jobs failed");
                    return;
                }
            };
            let now = Utc::now();
            let mut found: std::collections::HashMap<uuid::Uuid, Job> =
                recs.iter().map(|r| (r.id, Job::of(r, now))).collect();
            for (id, ver) in batch {
                match found.remove(id) {
                    Some(job) => {
                        self.cache.refresh(*ver, job);
                    }
                    None => self.cache.forget(*id),
                }
            }
        }
    }
}
