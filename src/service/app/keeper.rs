//! The lease keeper and the retention sweep: two tokio tasks that wait most of the time
//! and run a store call now and then, through `spawn_blocking`. Each ends when the
//! [`Shutdown`] token is cancelled (a sweep under way finishes first).
//!
//! - [`LeaseKeeper`]: renews every lease this instance holds a few times per lease period
//!   (a planner may go quiet for longer than one between progress writes), and takes back
//!   the jobs of any owner whose lease has run out (it died), waking the runner.
//! - [`Retention`]: deletes finished jobs and ended or idle sessions older than
//!   `--retention-s`, every [`sweep_period`]. Safe beside other instances on the same
//!   store: each deletion is one statement over rows no run owns.

use std::sync::Arc;
use std::time::Duration;

use chrono::Utc;
use tokio::time::MissedTickBehavior;

use super::lease;
use super::limits::sweep_period;
use super::queue::{Queue, MAX_ATTEMPTS};
use super::runner::Wakeups;
use crate::service::metrics::Metrics;
use crate::service::shutdown::Shutdown;
use crate::service::store::Store;

/// Ticks every `every` (the first at once) until shutdown; false once it has begun.
async fn next_tick(tick: &mut tokio::time::Interval, shutdown: &Shutdown) -> bool {
    tokio::select! {
        biased;
        _ = shutdown.cancelled() => false,
        _ = tick.tick() => true,
    }
}

fn ticker(every: Duration) -> tokio::time::Interval {
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
    tick
}

/// Renews this instance's leases and takes back expired ones (see the module doc).
pub struct LeaseKeeper {
    queue: Arc<Queue>,
    store: Arc<dyn Store>,
    wake: Wakeups,
    lease: Duration,
}

impl LeaseKeeper {
    pub fn new(
        queue: Arc<Queue>,
        store: Arc<dyn Store>,
        wake: Wakeups,
        lease: Duration,
    ) -> LeaseKeeper {
        LeaseKeeper {
            queue,
            store,
            wake,
            lease,
        }
    }

    /// A few times per lease, until shutdown.
    pub async fn run(self, shutdown: Shutdown) {
        let every = (self.lease / 3).clamp(Duration::from_millis(50), Duration::from_secs(10));
        let me = Arc::new(self);
        let mut tick = ticker(every);
        while next_tick(&mut tick, &shutdown).await {
            let m = me.clone();
            if let Ok(true) = tokio::task::spawn_blocking(move || m.sweep()).await {
                me.wake.all();
            }
        }
    }

    /// One renewal and recovery; whether jobs went back to the queue.
    fn sweep(&self) -> bool {
        if let Err(e) = self
            .store
            .renew_leases(lease(self.queue.instance, self.lease))
        {
            tracing::warn!(error = %e, "renewing the leases failed");
        }
        match self.store.recover_expired(MAX_ATTEMPTS, Utc::now()) {
            Ok(r) if r.requeued + r.failed > 0 => {
                // Jobs moved without this instance's doing: re-read them.
                self.queue.forget_unfinished();
                tracing::info!(
                    requeued = r.requeued,
                    failed = r.failed,
                    "took back jobs whose owner's lease had expired"
                );
                r.requeued > 0
            }
            Ok(_) => false,
            Err(e) => {
                tracing::warn!(error = %e, "recovering expired jobs failed");
                false
            }
        }
    }
}

/// Deletes what is older than the retention (see the module doc).
pub struct Retention {
    queue: Arc<Queue>,
    store: Arc<dyn Store>,
    metrics: Arc<Metrics>,
    retention: Duration,
}

impl Retention {
    pub fn new(
        queue: Arc<Queue>,
        store: Arc<dyn Store>,
        metrics: Arc<Metrics>,
        retention: Duration,
    ) -> Retention {
        Retention {
            queue,
            store,
            metrics,
            retention,
        }
    }

    /// Every [`sweep_period`], the first at once, until shutdown.
    pub async fn run(self, shutdown: Shutdown) {
        let me = Arc::new(self);
        let mut tick = ticker(sweep_period(me.retention));
        while next_tick(&mut tick, &shutdown).await {
            let m = me.clone();
            let _ = tokio::task::spawn_blocking(move || m.sweep()).await;
        }
    }

    fn sweep(&self) {
        let Some(cutoff) = chrono::Duration::from_std(self.retention)
            .ok()
            .and_then(|r| Utc::now().checked_sub_signed(r))
        else {
            return;
        };
        match self.store.delete_expired(cutoff) {
            Ok(d) => {
                // Always, not only when this sweep deleted some: another instance's sweep
                // may have deleted what this cache still holds.
                self.queue.forget_finished_before(cutoff);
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
}
