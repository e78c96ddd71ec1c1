//! Persistence of jobs and sessions behind one small trait per concern, with typed records
//! and an error that names no backend; [`SqliteStore`] is the embedded default,
//! [`PostgresStore`] the store N instances share.
//!
//! - [`JobQueue`]: the queue and its leases (submit, claim, progress, finish, cancel,
//!   recovery, retention of finished jobs) and the wake-ups it sends other instances;
//! - [`JobReads`]: reading jobs back (by id, pages, results, counts);
//! - [`SessionStore`]: feedback sessions and their steps;
//! - [`AuditLog`]: the append-only record of who did what;
//! - [`Outbox`]: deliveries owed to other systems (webhooks, DICOMweb), enqueued in the
//!   transaction that finishes a job ([`outbox`]);
//! - [`Store`]: all of them, plus what concerns the database as a whole (readiness,
//!   retention across concerns, giving space back).
//!
//! The traits are synchronous: SQLite is, and the planner threads that drive the queue are
//! plain threads. Async callers go through `spawn_blocking`. The PostgreSQL backend is
//! async inside (tokio-postgres on a runtime the store owns, see [`postgres`]). Every
//! accepted job is committed before the 202 leaves, so it survives `kill -9`.
//!
//! A job's life is the River / Oban shape: `queued -> running (owner, lease_until, attempt
//! n) -> succeeded | failed | cancelled`, each transition one statement. The claim moves the
//! oldest queued job to running for one instance (`owner`) until `lease_until`; the owner
//! renews the lease while it runs. Any instance may take back a running job whose lease has
//! expired (its owner died), and a finish from an owner that lost the job is refused, so
//! two instances on one store never both record a result. `tests/store_suite` is the
//! behaviour every backend must show.
//!
//! Rows are encoded and decoded once for both backends ([`rows`]); the schema is one list
//! of numbered migrations with a body per backend ([`migrations`]). A row that does not
//! decode is a [`StoreError::Corrupt`] naming it, never a default.

mod migrations;
pub mod outbox;
mod postgres;
mod records;
mod rows;
mod sqlite;

use std::collections::HashMap;

use chrono::{DateTime, SecondsFormat, Utc};
use uuid::Uuid;

pub use migrations::{Migration, MIGRATIONS};
pub use outbox::{DeliveryRecord, DeliveryState, DeliveryTarget, NewDelivery, Outbox};
pub use postgres::{PostgresStore, TlsMode};
pub use records::*;
pub use sqlite::SqliteStore;

/// What can go wrong in a store, whatever the backend.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The backend failed (connection, SQL, lock); its own message.
    #[error("store: {0}")]
    Backend(String),
    /// A stored row does not decode: `what` names the row, `detail` the column and why.
    #[error("store: {what} is corrupt: {detail}")]
    Corrupt { what: String, detail: String },
    /// The data is not what this code can work with (another process holds it, a newer
    /// schema).
    #[error("store: {0}")]
    Conflict(String),
    /// The store's configuration (its URL) is not usable.
    #[error("store: {0}")]
    Config(String),
    #[error("store: {0}")]
    Io(#[from] std::io::Error),
}

pub type StoreResult<T> = Result<T, StoreError>;

/// Timestamps as the API and the store write them: RFC 3339 UTC with milliseconds.
pub fn ts(t: DateTime<Utc>) -> String {
    t.to_rfc3339_opts(SecondsFormat::Millis, true)
}

/// News about the queue from any instance on a shared store (the instance's own
/// included), so that waiting for work or for a cancel needs no polling.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QueueEvent {
    /// A job became claimable (submitted, handed back, or taken back from a dead owner).
    Queued,
    /// A cancel was requested for this running job.
    CancelRequested(Uuid),
    /// This job changed state (claimed, finished, cancelled while queued).
    Changed(Uuid),
    /// A delivery was enqueued (the outbox has work).
    Delivery,
    /// The listener lost its connection and is back: anything may have happened meanwhile.
    Resync,
}

/// Where a store delivers [`QueueEvent`]s; called on the store's own thread, so it must
/// return at once.
pub type EventSink = Box<dyn Fn(QueueEvent) + Send + Sync>;

/// The job queue: the transitions of a job's life, each one statement guarded by the
/// state (and the owner) it moves from.
pub trait JobQueue: Send + Sync + 'static {
    /// Inserts a job unless `capacity` jobs are queued already; honours the idempotency
    /// key (same key and body -> that job) in the same transaction.
    fn submit_job(&self, job: NewJob, capacity: usize) -> StoreResult<Submitted>;
    /// Atomically moves the oldest queued job to running under `lease` and returns it (one
    /// more attempt). A queued row that does not decode is failed there and then, naming
    /// why, so that it cannot block the queue; the error is returned.
    fn claim_next_job(&self, lease: Lease, now: DateTime<Utc>) -> StoreResult<Option<JobRecord>>;
    /// Stores a running job's progress and renews its lease, if `lease.owner` still runs it.
    fn update_progress(
        &self,
        id: Uuid,
        lease: Lease,
        progress: &ProgressSnapshot,
    ) -> StoreResult<Renewal>;
    /// Renews the lease of every job `lease.owner` runs; returns how many.
    fn renew_leases(&self, lease: Lease) -> StoreResult<usize>;
    /// Running -> finished, if `owner` still runs it. False otherwise (the job was taken
    /// back after its lease expired, or was not running): nothing is written.
    fn finish_job(&self, id: Uuid, owner: Uuid, finish: &Finish) -> StoreResult<bool>;
    /// Running -> queued, lease released and the attempt not counted (the run was
    /// interrupted by a shutdown), if `owner` still runs it.
    fn release_job(&self, id: Uuid, owner: Uuid) -> StoreResult<bool>;
    /// [`JobQueue::release_job`] for every job `owner` still runs; returns how many.
    fn release_all(&self, owner: Uuid) -> StoreResult<usize>;
    /// Queued -> cancelled with the given (empty-plan) result, or without one and the
    /// error saying why. False when not queued.
    fn cancel_queued(
        &self,
        id: Uuid,
        result: Option<&str>,
        error: Option<&str>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool>;
    /// Marks a running job to be cancelled (its owner hears of it at once on a shared
    /// store, else at its next progress write; survives a restart). False when not running.
    fn request_cancel(&self, id: Uuid) -> StoreResult<bool>;
    /// The running jobs of `owner` whose cancel was requested: the safety net for a cancel
    /// whose wake-up was missed.
    fn cancel_requests(&self, owner: Uuid) -> StoreResult<Vec<Uuid>>;
    /// Running jobs whose lease expired before `now` go back to the queue, except those
    /// claimed `max_attempts` times already, which fail.
    fn recover_expired(&self, max_attempts: u32, now: DateTime<Utc>) -> StoreResult<Recovered>;
    /// Retention: deletes the jobs that finished (succeeded, failed, cancelled) before
    /// `cutoff`, in one statement; queued and running jobs are never deleted.
    fn delete_finished_jobs(&self, cutoff: DateTime<Utc>) -> StoreResult<usize>;
    /// Sends every [`QueueEvent`] of the store (all instances) to `sink` from now on.
    /// False where the store has no other instances to hear from (the embedded one: the
    /// process knows everything itself), and `sink` is dropped.
    fn subscribe(&self, sink: EventSink) -> StoreResult<bool> {
        drop(sink);
        Ok(false)
    }
}

/// Reading jobs back.
pub trait JobReads: Send + Sync + 'static {
    fn job(&self, id: Uuid) -> StoreResult<Option<JobRecord>>;
    /// The jobs of `ids` that exist, in no particular order, in one round trip (what the
    /// status cache's re-read across instances uses).
    fn jobs(&self, ids: &[Uuid]) -> StoreResult<Vec<JobRecord>>;
    /// The plan result JSON of a finished job.
    fn job_result(&self, id: Uuid) -> StoreResult<Option<String>>;
    /// Newest first; `before` is the seq of the last job of the previous page.
    fn list_jobs(
        &self,
        state: Option<JobState>,
        limit: usize,
        before: Option<i64>,
    ) -> StoreResult<Vec<JobRecord>>;
    fn job_counts(&self) -> StoreResult<HashMap<JobState, u64>>;
}

/// Feedback sessions and their steps.
pub trait SessionStore: Send + Sync + 'static {
    fn insert_session(&self, s: &SessionRecord) -> StoreResult<()>;
    fn session(&self, id: Uuid) -> StoreResult<Option<SessionRecord>>;
    fn session_steps(&self, id: Uuid) -> StoreResult<Vec<StepRecord>>;
    /// Appends a step if the session still has `expected_cuts_done` cuts and is not done
    /// (optimistic concurrency). False otherwise.
    fn record_step(&self, id: Uuid, expected_cuts_done: usize, step: &NewStep)
        -> StoreResult<bool>;
    fn delete_session(&self, id: Uuid) -> StoreResult<bool>;
    fn session_count(&self) -> StoreResult<u64>;
    /// At most `limit` steps of a session after step `after` (0: from the first), in order.
    fn session_steps_page(
        &self,
        id: Uuid,
        after: usize,
        limit: usize,
    ) -> StoreResult<Vec<StepRecord>>;
    /// The session's latest step, if it has one.
    fn last_session_step(&self, id: Uuid) -> StoreResult<Option<StepRecord>>;
    /// How many steps (observations) the session has recorded: its `cuts_done` only when
    /// every step executed one cut.
    fn session_step_count(&self, id: Uuid) -> StoreResult<usize>;
    /// Retention: deletes the sessions, done or not, last stepped (or created) before
    /// `cutoff`, with their steps. The session rows go first, so a step recorded meanwhile
    /// either lands first (the session is no longer idle) or finds the session gone.
    fn delete_idle_sessions(&self, cutoff: DateTime<Utc>) -> StoreResult<usize>;
}

/// The audit log: who (key name, client address) did what to which resource.
pub trait AuditLog: Send + Sync + 'static {
    /// Appends to the audit log (append-only: the schema refuses updates and deletes).
    fn append_audit(&self, e: &NewAudit) -> StoreResult<()>;
    /// Audit entries oldest first, those after the seq `after`.
    fn audit_log(&self, limit: usize, after: Option<i64>) -> StoreResult<Vec<AuditEntry>>;
}

/// A whole store: every concern, and what concerns the database itself.
pub trait Store: JobQueue + JobReads + SessionStore + AuditLog + Outbox {
    /// A cheap round trip, for readiness.
    fn ping(&self) -> StoreResult<()>;
    /// Which backend this is.
    fn backend(&self) -> Backend;
    /// Gives space freed by deletions back, in steps short enough not to stall writers.
    fn reclaim_space(&self) -> StoreResult<()> {
        Ok(())
    }
    /// Retention across concerns: finished jobs, idle sessions and settled deliveries
    /// older than `cutoff`, then the space they held. Each deletion is one statement, so
    /// instances sweeping one store at once delete every row once.
    fn delete_expired(&self, cutoff: DateTime<Utc>) -> StoreResult<Expired> {
        let jobs = self.delete_finished_jobs(cutoff)?;
        let sessions = self.delete_idle_sessions(cutoff)?;
        let deliveries = self.delete_settled_deliveries(cutoff)?;
        if jobs + sessions + deliveries > 0 {
            self.reclaim_space()?;
        }
        Ok(Expired {
            jobs,
            sessions,
            deliveries,
        })
    }
}

/// The kinds of store.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// Embedded, one process per data directory.
    Sqlite,
    /// Shared by any number of instances.
    Postgres,
}

impl Backend {
    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres => "postgres",
        }
    }

    /// Whether other instances may run jobs from the same store, so that live state has to
    /// travel through it.
    pub fn is_shared(self) -> bool {
        self == Backend::Postgres
    }
}
