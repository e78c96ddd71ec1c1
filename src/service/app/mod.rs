//! The application: plan jobs, feedback sessions, the forward model, and what readiness and
//! metrics report. Plain Rust over the store and the control layer: no HTTP type, URL or
//! status code here; every failure is an [`AppError`].
//!
//! The job side is a handful of types, each the one owner of its state, talking by channels
//! or narrow methods (docs/service.md, "Inside one instance"):
//! - [`Queue`] ([`queue`]): submit, read, cancel, list, watch; owns the [`cache`] of status
//!   views and the [`live`] snapshots and cancel flags, which the others change only
//!   through its narrow methods;
//! - [`Runner`] ([`runner`]): the bounded pool of planner threads (the only std threads)
//!   that claim, plan and record; woken through [`runner::Wakeups`];
//! - tokio tasks that mostly wait: [`progress::ProgressPublisher`] (planner progress to
//!   watchers and the store), [`keeper::LeaseKeeper`] (leases, recovery),
//!   [`keeper::Retention`] (the retention sweep), [`sync::LiveSync`] (other instances'
//!   changes, on a shared store). Their store calls go through `spawn_blocking`.
//!
//! One shutdown path: every task ends when the [`Shutdown`] token is cancelled, the runner
//! then interrupts its runs, and [`App::join`] waits for all of them and hands back to the
//! queue whatever still runs.
//!
//! Beside the jobs: [`sessions`] (feedback sessions, one
//! [`crate::control::feedback::step`] per cut) and [`catalog`] (the forward model under the
//! CPU budget, and the scenarios).

pub mod cache;
pub mod catalog;
pub mod error;
pub mod imaging;
pub mod job;
pub mod keeper;
pub mod limits;
pub mod live;
pub mod outbound;
pub mod progress;
pub mod queue;
pub mod runner;
pub mod sessions;
pub mod sync;
#[cfg(test)]
mod tests;

use std::sync::Arc;
use std::time::Duration;

use chrono::Utc;
use tokio::sync::Semaphore;
use tokio_util::task::TaskTracker;
use uuid::Uuid;

pub use error::{AppError, AppResult};
pub use job::{Job, JobList};
pub use limits::Limits;
pub use outbound::Outbound;
pub use queue::Queue;
pub use runner::Runner;
pub use sessions::{Session, Sessions, StepPage, Summary};

/// The store's records and formats the application hands out as they are.
pub use crate::service::store::{
    ts, AuditEntry, JobState, NewAudit, ProgressSnapshot, SessionRecord, StepRecord,
};

use crate::service::delivery::dicomweb::Pacs;
use crate::service::metrics::{Gauges, Metrics};
use crate::service::shutdown::Shutdown;
use crate::service::store::{Backend, Lease, Store, StoreError};
use keeper::{LeaseKeeper, Retention};
use progress::ProgressPublisher;
use runner::Wakeups;
use sync::LiveSync;

/// How the queue and its runner run.
#[derive(Debug, Clone, Copy)]
pub struct JobsConfig {
    /// Planner threads; 0 queues jobs without running them.
    pub workers: usize,
    /// Most jobs waiting in the queue.
    pub capacity: usize,
    /// How often a running job's progress is written to the store (which renews its lease).
    pub progress_flush: Duration,
    /// How long a claim on a running job lasts unless renewed.
    pub lease: Duration,
    /// Scheduling of the planner threads (see [`crate::service::lower_priority`]).
    pub planner: crate::service::PlannerPriority,
    /// Deadline cap, memory limit, retention.
    pub limits: Limits,
}

/// A lease for `owner` from now on, `length` long.
pub(crate) fn lease(owner: Uuid, length: Duration) -> Lease {
    Lease {
        owner,
        until: Utc::now() + length,
    }
}

/// The application a server (or a test) drives.
pub struct App {
    pub jobs: Arc<Queue>,
    pub sessions: Arc<Sessions>,
    pub metrics: Arc<Metrics>,
    runner: Arc<Runner>,
    store: Arc<dyn Store>,
    /// Bounds the synchronous CPU work of the forward model.
    cpu: Arc<Semaphore>,
    /// The long-lived tasks (and, through one of them, the planner threads): each ends when
    /// the shutdown token is cancelled, and [`App::join`] waits for them.
    tasks: TaskTracker,
    /// The PACS imports fetch from (`--dicomweb-url`); None: none configured.
    pacs: Option<Arc<Pacs>>,
}

/// What readiness reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Readiness {
    pub workers: usize,
    pub workers_busy: usize,
    /// The store that answered.
    pub store: Backend,
}

impl App {
    /// Recovers expired jobs, then starts the runner and the background tasks over
    /// `store`. When `shutdown` is cancelled they stop: the runner stops taking jobs and
    /// hands the running ones back to the queue, and sessions stop their planners.
    /// `outbound` says what jobs may ask to have delivered and what a finished one owes.
    pub async fn start(
        store: Arc<dyn Store>,
        cfg: JobsConfig,
        outbound: Arc<dyn Outbound>,
        shutdown: Shutdown,
    ) -> Result<App, StoreError> {
        let metrics = Arc::new(Metrics::default());
        {
            let store = store.clone();
            tokio::task::spawn_blocking(move || recover_at_start(store.as_ref()))
                .await
                .map_err(|e| StoreError::Backend(format!("recovering jobs: {e}")))??;
        }
        let (wake, wake_rx) = Wakeups::channel();
        let queue = Arc::new(Queue::new(
            store.clone(),
            cfg.capacity,
            cfg.limits,
            wake.clone(),
            metrics.clone(),
            outbound,
            shutdown.clone(),
        ));
        let tasks = TaskTracker::new();
        let runner = Runner::start(
            queue.clone(),
            store.clone(),
            cfg,
            metrics.clone(),
            wake_rx,
            shutdown.clone(),
            &tasks,
        )?;
        let publisher =
            ProgressPublisher::new(queue.clone(), store.clone(), cfg.lease, cfg.progress_flush);
        tasks.spawn(publisher.run(shutdown.clone()));
        let keeper = LeaseKeeper::new(queue.clone(), store.clone(), wake.clone(), cfg.lease);
        tasks.spawn(keeper.run(shutdown.clone()));
        let retention = Retention::new(
            queue.clone(),
            store.clone(),
            metrics.clone(),
            cfg.limits.retention,
        );
        tasks.spawn(retention.run(shutdown.clone()));
        if store.backend().is_shared() {
            let (queue, store, wake) = (queue.clone(), store.clone(), wake.clone());
            let sync = tokio::task::spawn_blocking(move || LiveSync::subscribe(queue, store, wake))
                .await
                .map_err(|e| StoreError::Backend(format!("subscribing to the store: {e}")))?;
            tasks.spawn(sync.run(shutdown.clone()));
        }
        // A further long-lived task goes here the same way: spawned on `tasks`, ending when
        // `shutdown` is cancelled.
        let sessions = Arc::new(Sessions::new(
            store.clone(),
            cfg.workers.max(1),
            cfg.limits,
            metrics.clone(),
            shutdown,
        ));
        Ok(App {
            jobs: queue,
            sessions,
            metrics,
            runner,
            store,
            cpu: Arc::new(Semaphore::new(crate::service::config::cores())),
            tasks,
            pacs: None,
        })
    }

    /// This application with `pacs` as the PACS that DICOMweb imports fetch from.
    pub fn with_pacs(mut self, pacs: Option<Pacs>) -> App {
        self.pacs = pacs.map(Arc::new);
        self
    }

    /// After the shutdown token was cancelled: waits (at most `timeout`) for the tasks and
    /// the planner threads, then hands back to the queue any job a planner here still runs,
    /// so that another instance or the next start need not wait for its lease to run out.
    pub async fn join(&self, timeout: Duration) {
        self.tasks.close();
        if tokio::time::timeout(timeout, self.tasks.wait())
            .await
            .is_err()
        {
            tracing::warn!("workers still running at shutdown; their jobs go back to the queue");
        }
        let (store, me) = (self.store.clone(), self.jobs.instance);
        match tokio::task::spawn_blocking(move || store.release_all(me)).await {
            Ok(Ok(0)) => {}
            Ok(Ok(n)) => tracing::info!(jobs = n, "running jobs handed back to the queue"),
            Ok(Err(e)) => tracing::error!(error = %e, "handing back the running jobs failed"),
            Err(e) => tracing::error!(error = %e, "handing back the running jobs failed"),
        }
    }

    /// Planner threads.
    pub fn workers(&self) -> usize {
        self.runner.workers()
    }

    /// This process's instance id: the owner of the jobs its runner claims.
    pub fn instance(&self) -> Uuid {
        self.jobs.instance
    }

    /// Ready: not shutting down, and the store answers.
    pub async fn ready(&self) -> AppResult<Readiness> {
        if self.jobs.is_stopping() {
            return Err(AppError::Unavailable("the service is shutting down".into()));
        }
        let store = self.store.clone();
        blocking(move || {
            store
                .ping()
                .map_err(|e| AppError::Unavailable(format!("the store does not answer: {e}")))
        })
        .await?;
        Ok(Readiness {
            workers: self.runner.workers(),
            workers_busy: self.runner.busy(),
            store: self.store.backend(),
        })
    }

    /// Appends an entry to the audit log.
    pub async fn audit(&self, entry: NewAudit) -> AppResult<()> {
        let store = self.store.clone();
        blocking(move || Ok(store.append_audit(&entry)?)).await
    }

    /// A page of the audit log, oldest first, after the seq `after`; the cursor of the next
    /// page is the last entry's seq when the page is full.
    pub async fn audit_log(
        &self,
        limit: usize,
        after: Option<i64>,
    ) -> AppResult<(Vec<AuditEntry>, Option<i64>)> {
        let store = self.store.clone();
        blocking(move || {
            let entries = store.audit_log(limit, after)?;
            let next = if entries.len() == limit {
                entries.last().map(|e| e.seq)
            } else {
                None
            };
            Ok((entries, next))
        })
        .await
    }

    /// The kind of store this instance runs on.
    pub fn backend(&self) -> Backend {
        self.store.backend()
    }

    /// The gauges of a metrics scrape.
    pub async fn gauges(&self) -> AppResult<Gauges> {
        let store = self.store.clone();
        let (jobs, sessions) =
            blocking(move || Ok((store.job_counts()?, store.session_count()?))).await?;
        Ok(Gauges {
            jobs,
            queue_capacity: self.jobs.capacity(),
            workers: self.runner.workers(),
            workers_busy: self.runner.busy(),
            sessions,
            instance: self.jobs.instance.to_string(),
            store: self.store.backend().as_str(),
        })
    }
}

/// Takes back the jobs whose lease expired while no instance watched (their owner died).
fn recover_at_start(store: &dyn Store) -> Result<(), StoreError> {
    let r = store.recover_expired(queue::MAX_ATTEMPTS, Utc::now())?;
    if r.requeued + r.failed > 0 {
        tracing::info!(
            requeued = r.requeued,
            failed = r.failed,
            "recovered jobs whose owner's lease had expired"
        );
    }
    Ok(())
}

/// Runs blocking work (the store, validation, the forward model) off the async threads.
pub(crate) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> AppResult<T> + Send + 'static,
) -> AppResult<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| AppError::internal(format!("blocking task failed: {e}")))?
}

/// The message of a caught panic.
pub(crate) fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}
