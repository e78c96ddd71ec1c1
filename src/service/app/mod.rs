//! The application: plan jobs on a worker pool, feedback sessions, the forward model, and
//! what readiness and metrics report. Plain Rust over the store and the control layer: no
//! HTTP type, URL or status code here; every failure is an [`AppError`].
//!
//! - [`jobs`]: submission, reads, cancellation, watching; [`workers`]: the pool that runs
//!   them under a lease; [`live`]: live progress and cancel flags; [`sync`]: the same across
//!   instances on a shared store; [`cache`]: the status views reads answer from
//! - [`sessions`]: feedback sessions, one [`crate::control::feedback::step`] per cut
//! - [`catalog`]: the forward model (under the CPU budget) and the scenarios

pub mod cache;
pub mod catalog;
pub mod error;
pub mod imaging;
pub mod jobs;
pub mod limits;
pub mod live;
pub mod sessions;
pub mod sync;
pub mod workers;

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::Semaphore;

pub use error::{AppError, AppResult};
pub use jobs::{Job, JobList, Jobs, JobsConfig};
pub use limits::Limits;
pub use sessions::{Session, Sessions, StepPage, Summary};

/// The store's records and formats the application hands out as they are.
pub use crate::service::store::{
    ts, AuditEntry, JobState, NewAudit, ProgressSnapshot, SessionRecord, StepRecord,
};

use crate::service::delivery::dicomweb::Pacs;
use crate::service::metrics::{Gauges, Metrics};
use crate::service::shutdown::Shutdown;
use crate::service::store::{Backend, Store, StoreError};

/// The application a server (or a test) drives.
pub struct App {
    pub jobs: Arc<Jobs>,
    pub sessions: Arc<Sessions>,
    pub metrics: Arc<Metrics>,
    store: Arc<dyn Store>,
    /// Bounds the synchronous CPU work of the forward model.
    cpu: Arc<Semaphore>,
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
    /// Recovers expired jobs and starts the workers over `store`. When `shutdown` is
    /// cancelled the workers stop taking jobs and hand the running ones back to the queue,
    /// and sessions stop their planners.
    pub async fn start(
        store: Arc<dyn Store>,
        cfg: JobsConfig,
        shutdown: Shutdown,
    ) -> Result<App, StoreError> {
        let metrics = Arc::new(Metrics::default());
        let jobs = {
            let (store, metrics) = (store.clone(), metrics.clone());
            tokio::task::spawn_blocking(move || Jobs::start(store, cfg, metrics))
                .await
                .map_err(|e| StoreError::Backend(format!("starting the workers: {e}")))??
        };
        tokio::spawn({
            let (jobs, shutdown) = (jobs.clone(), shutdown.clone());
            async move {
                shutdown.cancelled().await;
                jobs.begin_shutdown();
            }
        });
        let sessions = Arc::new(Sessions::new(
            store.clone(),
            cfg.workers.max(1),
            cfg.limits,
            metrics.clone(),
            shutdown,
        ));
        Ok(App {
            jobs,
            sessions,
            metrics,
            store,
            cpu: Arc::new(Semaphore::new(crate::service::config::cores())),
            pacs: None,
        })
    }

    /// This application with `pacs` as the PACS that DICOMweb imports fetch from.
    pub fn with_pacs(mut self, pacs: Option<Pacs>) -> App {
        self.pacs = pacs.map(Arc::new);
        self
    }

    /// Waits (at most `timeout`) for the workers, then hands back what they still run.
    pub async fn join(&self, timeout: Duration) {
        let jobs = self.jobs.clone();
        let _ = tokio::task::spawn_blocking(move || jobs.join(timeout)).await;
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
            workers: self.jobs.workers(),
            workers_busy: self.jobs.busy(),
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
            workers: self.jobs.workers(),
            workers_busy: self.jobs.busy(),
            sessions,
            instance: self.jobs.instance.to_string(),
            store: self.store.backend().as_str(),
        })
    }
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
