//! Live state across instances on a shared store: a job may run on one instance and be
//! watched or cancelled through another.
//!
//! The store's wake-ups ([`QueueEvent`], `LISTEN` / `NOTIFY` on PostgreSQL) carry the news
//! at once: a job queued anywhere rings the workers' doorbell, a cancel requested anywhere
//! reaches the planner's flag here, and a job changed anywhere wakes the sync thread. That
//! thread also polls the store every [`SYNC_EVERY`] (the safety net for a wake-up missed
//! while the store's listener reconnects), and only for what it has live:
//! - the jobs its workers run: cancels requested elsewhere (between the run's progress
//!   writes) reach the planner's flag;
//! - the jobs it watches that another instance runs (or that wait in the queue): their
//!   stored snapshot (the owner writes progress as often as this polls) goes to the
//!   watchers, and the final one ends the watch;
//! - the jobs in its status cache that have not finished and do not run here: re-read in
//!   one query, so that a status read here shows another instance's claim, cancel or
//!   finish a store round trip after its wake-up, and its progress at most [`SYNC_EVERY`]
//!   plus one round trip late (the staleness bound of `GET /v1/jobs/{id}` across
//!   instances).
//!
//! A single instance with its embedded store has everything in memory and runs no such
//! thread.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use chrono::Utc;
use uuid::Uuid;

use super::jobs::{Job, Jobs};
use crate::service::store::{EventSink, QueueEvent};

/// How often the store is polled for other instances' changes.
pub const SYNC_EVERY: Duration = Duration::from_millis(250);
/// Most ids in one re-read of cached jobs.
const REFRESH_BATCH: usize = 500;

impl Jobs {
    pub(super) fn sync_loop(self: Arc<Self>) {
        while !self.is_stopping() {
            let seen = self.sync_bell.generation();
            self.sync_once();
            self.sync_bell.wait_since(seen, SYNC_EVERY);
        }
    }

    /// Hears the store's wake-ups from now on (a store without other instances has none).
    pub(super) fn listen(self: &Arc<Self>) {
        let me = Arc::downgrade(self);
        let sink: EventSink = Box::new(move |ev| {
            if let Some(j) = me.upgrade() {
                j.on_event(ev);
            }
        });
        match self.store.subscribe(sink) {
            Ok(true) => tracing::debug!("listening for the store's wake-ups"),
            Ok(false) => {}
            Err(e) => tracing::warn!(error = %e, "no wake-ups from the store; polling only"),
        }
    }

    /// One wake-up, on the store's thread: rings what waits for it and returns at once.
    fn on_event(&self, ev: QueueEvent) {
        match ev {
            QueueEvent::Queued => self.bell.ring(false),
            QueueEvent::CancelRequested(id) => {
                self.cancel_from_elsewhere(id);
                self.sync_bell.ring(true);
            }
            QueueEvent::Changed(_) => self.sync_bell.ring(true),
            // The deliverer's, which subscribes itself.
            QueueEvent::Delivery => {}
            QueueEvent::Resync => {
                self.bell.ring(true);
                self.sync_bell.ring(true);
            }
        }
    }

    /// A cancel requested through another instance for a job running here: the planner's
    /// flag, and the watchers see the request.
    fn cancel_from_elsewhere(&self, id: Uuid) {
        if let Some(l) = self.hub.get(id) {
            if l.running_here.load(Ordering::SeqCst) && !l.user_cancel.load(Ordering::SeqCst) {
                tracing::info!(job = %id, "cancel requested through another instance");
                l.cancel_by_user();
                l.tx.send_modify(|v| v.cancel_requested = true);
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
                        self.cancel_from_elsewhere(id);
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
