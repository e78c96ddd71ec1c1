//! Live sync: what this instance shows of jobs that other instances on a shared store
//! change. A job may run on one instance and be watched or cancelled through another.
//!
//! A tokio task, started only on a shared store, owns the store's wake-ups ([`QueueEvent`],
//! `LISTEN` / `NOTIFY` on PostgreSQL): the store's thread hands each to it on a channel and
//! returns at once. A job queued anywhere wakes the runner, a cancel requested anywhere
//! reaches the planner's flag here, and a job changed anywhere starts a pass. A pass also
//! runs every [`SYNC_EVERY`] (the safety net for a wake-up missed while the store's listener
//! reconnects, or dropped when [`EVENT_BACKLOG`] were waiting), off the async threads, and
//! only for what this instance has live:
//! - the jobs its planners run: cancels requested elsewhere (between the run's progress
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
//! task.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use chrono::Utc;
use futures_util::future::OptionFuture;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::MissedTickBehavior;
use uuid::Uuid;

use super::job::Job;
use super::queue::Queue;
use super::runner::Wakeups;
use crate::service::shutdown::Shutdown;
use crate::service::store::{EventSink, QueueEvent, Store};

/// How often the store is polled for other instances' changes.
pub const SYNC_EVERY: Duration = Duration::from_millis(250);
/// Most ids in one re-read of cached jobs.
const REFRESH_BATCH: usize = 500;
/// Wake-ups from the store waiting for the task; beyond them one is dropped and the next
/// poll covers it.
pub const EVENT_BACKLOG: usize = 256;

/// The task that keeps this instance's view of other instances' jobs true.
pub struct LiveSync {
    queue: Arc<Queue>,
    store: Arc<dyn Store>,
    wake: Wakeups,
    events: mpsc::Receiver<QueueEvent>,
}

impl LiveSync {
    /// Hears the store's wake-ups from now on (blocking: the store may wait for its
    /// listener to come up).
    pub fn subscribe(queue: Arc<Queue>, store: Arc<dyn Store>, wake: Wakeups) -> LiveSync {
        let (tx, events) = mpsc::channel(EVENT_BACKLOG);
        let sink: EventSink = Box::new(move |ev| {
            let _ = tx.try_send(ev);
        });
        match store.subscribe(sink) {
            Ok(true) => tracing::debug!("listening for the store's wake-ups"),
            Ok(false) => {}
            Err(e) => tracing::warn!(error = %e, "no wake-ups from the store; polling only"),
        }
        LiveSync {
            queue,
            store,
            wake,
            events,
        }
    }

    /// Wake-ups and passes until shutdown; a pass under way is waited for.
    pub async fn run(mut self, shutdown: Shutdown) {
        let mut tick = tokio::time::interval(SYNC_EVERY);
        tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut pass: Option<JoinHandle<()>> = None;
        let mut again = true;
        let mut listening = true;
        loop {
            if again && pass.is_none() {
                again = false;
                let (queue, store) = (self.queue.clone(), self.store.clone());
                pass = Some(tokio::task::spawn_blocking(move || {
                    sync_once(&queue, store.as_ref())
                }));
            }
            tokio::select! {
                biased;
                _ = shutdown.cancelled() => break,
                ev = self.events.recv(), if listening => match ev {
                    Some(ev) => again |= self.on_event(ev),
                    None => listening = false,
                },
                _ = OptionFuture::from(pass.as_mut()), if pass.is_some() => pass = None,
                _ = tick.tick() => again = true,
            }
        }
        if let Some(p) = pass {
            let _ = p.await;
        }
    }

    /// One wake-up: what it needs at once; whether a pass should follow.
    fn on_event(&self, ev: QueueEvent) -> bool {
        match ev {
            QueueEvent::Queued => {
                self.wake.one();
                false
            }
            QueueEvent::CancelRequested(id) => {
                self.queue.cancel_from_elsewhere(id);
                true
            }
            QueueEvent::Changed(_) => true,
            // The deliverer's, which subscribes itself.
            QueueEvent::Delivery => false,
            QueueEvent::Resync => {
                self.wake.all();
                true
            }
        }
    }
}

/// One pass: the cached status of what does not run here, cancels for the runs here,
/// snapshots for the jobs watched here.
fn sync_once(queue: &Queue, store: &dyn Store) {
    refresh_cache(queue, store);
    if !queue.runs().is_empty() {
        match store.cancel_requests(queue.instance) {
            Ok(ids) => {
                for id in ids {
                    queue.cancel_from_elsewhere(id);
                }
            }
            Err(e) => tracing::warn!(error = %e, "polling for cancels failed"),
        }
    }
    for id in queue.watched_elsewhere() {
        match store.job(id) {
            Ok(Some(rec)) => queue.show_stored(Job::of(&rec, Utc::now())),
            Ok(None) => {}
            Err(e) => tracing::warn!(job = %id, error = %e, "polling a watched job failed"),
        }
    }
}

/// Re-reads the cached jobs that have not finished and do not run here; an entry written
/// since it was listed keeps the newer write, one the store no longer has is forgotten.
fn refresh_cache(queue: &Queue, store: &dyn Store) {
    let pending = queue.cached_elsewhere();
    for batch in pending.chunks(REFRESH_BATCH) {
        let ids: Vec<Uuid> = batch.iter().map(|(id, _)| *id).collect();
        let recs = match store.jobs(&ids) {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(error = %e, "re-reading cached jobs failed");
                return;
            }
        };
        let now = Utc::now();
        let mut found: HashMap<Uuid, Job> = recs.iter().map(|r| (r.id, Job::of(r, now))).collect();
        for (id, ver) in batch {
            queue.refreshed(*id, *ver, found.remove(id));
        }
    }
}
