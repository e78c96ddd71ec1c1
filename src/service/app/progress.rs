//! The progress publisher: a tokio task that, every [`PUBLISH_EVERY`], moves the progress
//! the planners report ([`super::live::ProgressCell`]) on to the runs' watchers, and every
//! `progress_flush` writes it to the store. The store's answer renews the lease, brings back
//! a cancel made elsewhere, or says the run is no longer ours.
//!
//! So no planner thread ever holds a lock that a status read or a submission waits for
//! (see [`super::live`]); the store writes go through `spawn_blocking`, one batch at a time,
//! and publishing to watchers goes on meanwhile.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::task::JoinHandle;
use tokio::time::MissedTickBehavior;
use uuid::Uuid;

use super::lease;
use super::live::Run;
use super::queue::Queue;
use crate::service::shutdown::Shutdown;
use crate::service::store::{ProgressSnapshot, Renewal, Store};

/// How often the runs' progress reaches their watchers (status reads and event streams see
/// it at most this late).
pub const PUBLISH_EVERY: Duration = Duration::from_millis(20);

/// Moves progress from the planners to the watchers and the store (see the module doc).
pub struct ProgressPublisher {
    queue: Arc<Queue>,
    store: Arc<dyn Store>,
    lease: Duration,
    flush_every: Duration,
}

impl ProgressPublisher {
    pub fn new(
        queue: Arc<Queue>,
        store: Arc<dyn Store>,
        lease: Duration,
        flush_every: Duration,
    ) -> ProgressPublisher {
        ProgressPublisher {
            queue,
            store,
            lease,
            flush_every,
        }
    }

    /// Publishes until shutdown; a store write under way is waited for.
    pub async fn run(self, shutdown: Shutdown) {
        let me = Arc::new(self);
        // id -> (the progress published last, by its number; when the store last had it)
        let mut seen: HashMap<Uuid, (u64, Instant)> = HashMap::new();
        let mut flushing: Option<JoinHandle<()>> = None;
        let mut tick = tokio::time::interval(PUBLISH_EVERY);
        tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                biased;
                _ = shutdown.cancelled() => break,
                _ = tick.tick() => {}
            }
            if flushing.as_ref().is_some_and(JoinHandle::is_finished) {
                flushing = None;
            }
            let runs = me.queue.runs();
            let here: HashSet<Uuid> = runs.iter().map(|(id, _)| *id).collect();
            seen.retain(|id, _| here.contains(id));
            let mut due = Vec::new();
            for (id, run) in runs {
                let Some((n, snap)) = run.progress.load() else {
                    continue;
                };
                let e = seen.entry(id).or_insert((0, Instant::now()));
                if n == 0 || n == e.0 {
                    continue;
                }
                e.0 = n;
                me.queue.show_progress(id, snap);
                if flushing.is_none() && e.1.elapsed() >= me.flush_every {
                    e.1 = Instant::now();
                    due.push((id, run, snap));
                }
            }
            if !due.is_empty() {
                let me = me.clone();
                flushing = Some(tokio::task::spawn_blocking(move || {
                    for (id, run, snap) in due {
                        me.flush(id, &run, &snap);
                    }
                }));
            }
        }
        if let Some(h) = flushing {
            let _ = h.await;
        }
    }

    /// Writes a run's progress to the store, renewing its lease, and acts on what the
    /// store says back: a cancel made through the store, or the run no longer ours.
    fn flush(&self, id: Uuid, run: &Run, snap: &ProgressSnapshot) {
        run.write_progress(|| {
            let held = lease(self.queue.instance, self.lease);
            match self.store.update_progress(id, held, snap) {
                // Cancelled through the store (another instance, or a restart).
                Ok(Renewal::Held {
                    cancel_requested: true,
                }) => self.queue.cancel_from_elsewhere(id),
                Ok(Renewal::Held { .. }) => {}
                Ok(Renewal::Lost) => run.lose(),
                Err(e) => tracing::warn!(job = %id, error = %e, "progress flush failed"),
            }
        });
    }
}
