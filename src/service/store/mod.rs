//! Persistence of jobs and sessions behind one interface, [`Store`], with typed records and
//! an error that names no backend; [`SqliteStore`] is the embedded default.
//!
//! The trait is synchronous (SQLite is): async callers go through `spawn_blocking`, the
//! worker threads call it directly. Every accepted job is committed before the 202 leaves,
//! so it survives `kill -9`.
//!
//! A job's life is the River / Oban shape: `queued -> running (owner, lease_until, attempt
//! n) -> succeeded | failed | cancelled`, each transition one statement. The claim moves the
//! oldest queued job to running for one instance (`owner`) until `lease_until`; the owner
//! renews the lease while it runs. Any instance may take back a running job whose lease has
//! expired (its owner died), and a finish from an owner that lost the job is refused, so
//! two instances on one store never both record a result. The same shape maps onto a
//! shared PostgreSQL queue ([`PostgresStore`], `FOR UPDATE SKIP LOCKED`), which N
//! instances use at once; `tests/store_suite.rs` is the behaviour every backend must show.
//!
//! Records are typed: JSON columns are parsed when read, and a row that does not parse is a
//! [`StoreError::Corrupt`] naming it, never a default.

mod postgres;
mod rows;
mod sqlite;

use std::collections::HashMap;

use chrono::{DateTime, SecondsFormat, Utc};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use uuid::Uuid;

use crate::control::feedback::{Belief, FeedbackState};
use crate::control::identify::EstimateReport;
use crate::control::StopReason;
use crate::model::Cut;

pub use postgres::PostgresStore;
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
    #[error("store: {0}")]
    Io(#[from] std::io::Error),
}

pub type StoreResult<T> = Result<T, StoreError>;

/// Timestamps as the API and the store write them: RFC 3339 UTC with milliseconds.
pub fn ts(t: DateTime<Utc>) -> String {
    t.to_rfc3339_opts(SecondsFormat::Millis, true)
}

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|k| k.as_str() == s)
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

/// Progress of a job as the API shows it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ProgressSnapshot {
    pub round: usize,
    pub nodes_expanded: u64,
    /// Lowest C* found so far; null before the job starts.
    pub best_cost: Option<f64>,
    pub cuts: usize,
    pub elapsed_s: f64,
}

/// A job as stored (the plan result is fetched separately: it can be large).
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    pub id: Uuid,
    /// Insertion order; the list cursor.
    pub seq: i64,
    pub state: JobState,
    /// The request body.
    pub body: Value,
    pub idempotency_key: Option<String>,
    pub created_at: DateTime<Utc>,
    pub started_at: Option<DateTime<Utc>>,
    pub finished_at: Option<DateTime<Utc>>,
    pub progress: Option<ProgressSnapshot>,
    pub error: Option<String>,
    pub cancel_requested: bool,
    /// How many times a worker claimed it (a run that dies keeps its attempt; one handed
    /// back at shutdown does not).
    pub attempts: u32,
    /// The instance running it (while running).
    pub owner: Option<Uuid>,
    /// When the owner's claim runs out unless renewed (while running).
    pub lease_until: Option<DateTime<Utc>>,
    /// The name of the API key that submitted it (None: no keys configured, or a job the
    /// store held before keys existed).
    pub submitted_by: Option<String>,
}

/// A job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: Uuid,
    /// The request body; stored as canonical JSON (object keys sorted), which is also what
    /// an idempotent replay is compared by.
    pub body: Value,
    pub idempotency_key: Option<String>,
    pub created_at: DateTime<Utc>,
    /// The name of the submitting API key (None without keys).
    pub submitted_by: Option<String>,
}

/// What `submit_job` did.
#[derive(Debug, Clone)]
pub enum Submitted {
    Created(JobRecord),
    /// Same Idempotency-Key and body as an earlier job: that job.
    Replayed(JobRecord),
    /// Same Idempotency-Key, another body.
    KeyConflict,
    /// `capacity` jobs are already queued.
    QueueFull,
}

/// A claim on a running job: the instance holding it and until when.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lease {
    pub owner: Uuid,
    pub until: DateTime<Utc>,
}

/// What a progress write found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Renewal {
    /// The owner still runs the job (lease renewed); whether a cancel was requested.
    Held { cancel_requested: bool },
    /// The job is no longer this owner's run (taken back after its lease expired, or
    /// finished): stop, record nothing.
    Lost,
}

/// The end of a run.
#[derive(Debug, Clone)]
pub struct Finish {
    pub state: JobState,
    /// The plan result JSON, kept byte for byte as the worker encoded it (it is served as
    /// is, and a parse and re-encode could move a float by one ulp).
    pub result: Option<String>,
    pub error: Option<String>,
    pub progress: Option<ProgressSnapshot>,
    pub finished_at: DateTime<Utc>,
}

/// What a recovery sweep did with running jobs whose lease had expired.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Recovered {
    /// Back on the queue.
    pub requeued: usize,
    /// Claimed `max_attempts` times already: failed.
    pub failed: usize,
}

/// What a retention sweep deleted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Expired {
    pub jobs: usize,
    pub sessions: usize,
}

/// A feedback session: its request and where its controller stands (the fields of
/// [`FeedbackState`], one column each).
#[derive(Debug, Clone, PartialEq)]
pub struct SessionRecord {
    pub id: Uuid,
    /// The request body.
    pub body: Value,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
    /// Metrics of the initial surface (`metrics::Metrics` as JSON).
    pub initial_metrics: Value,
    pub cuts_done: usize,
    pub initial_cost: f64,
    /// Planner work over all decisions so far.
    pub work: u64,
    /// Decisions that ran the planner (0 for sessions the first release stored).
    pub rounds: usize,
    /// The cut to execute next; None once done.
    pub next_cut: Option<Cut>,
    /// Why the session is done; None while it goes on.
    pub reason: Option<StopReason>,
    /// C* the nominal model predicts if the whole last re-plan were executed.
    pub predicted_cost: f64,
    /// None only for a session the first release stored that has no step yet: its belief is
    /// the problem's initial surface, which the store does not know.
    pub belief: Option<Belief>,
    /// Plant sessions: the true surface `[[x, y, z]]`.
    pub truth: Option<Vec<[f64; 3]>>,
    /// The name of the API key that created it (None without keys).
    pub submitted_by: Option<String>,
    /// The batch to execute before the next observation (`observe_every` above 1; its
    /// first is `next_cut`); empty when one cut is observed at a time.
    pub next_cuts: Vec<Cut>,
}

impl SessionRecord {
    /// A new session whose first decision left the controller in `state`.
    pub fn new(
        id: Uuid,
        body: Value,
        now: DateTime<Utc>,
        initial_metrics: Value,
        state: FeedbackState,
        truth: Option<Vec<[f64; 3]>>,
    ) -> SessionRecord {
        SessionRecord {
            id,
            body,
            created_at: now,
            updated_at: now,
            initial_metrics,
            cuts_done: state.cuts_done,
            initial_cost: state.initial_cost,
            work: state.work,
            rounds: state.rounds,
            next_cut: state.next_cut,
            reason: state.reason,
            predicted_cost: state.predicted_cost,
            belief: Some(state.belief),
            truth,
            submitted_by: None,
            next_cuts: state.next_cuts,
        }
    }

    /// The controller's state; `initial` is the belief of a session stored without one.
    pub fn feedback_state(&self, initial: impl FnOnce() -> Belief) -> FeedbackState {
        FeedbackState {
            cuts_done: self.cuts_done,
            initial_cost: self.initial_cost,
            work: self.work,
            rounds: self.rounds,
            belief: self.belief.clone().unwrap_or_else(initial),
            next_cut: self.next_cut,
            next_cuts: self.next_cuts.clone(),
            reason: self.reason,
            predicted_cost: self.predicted_cost,
            // It travels inside the estimator (without identification it is not kept).
            model_check: self
                .belief
                .as_ref()
                .and_then(|b| b.estimator.as_ref()?.check.clone())
                .unwrap_or_default(),
        }
    }
}

/// One executed cut of a session and what came of it.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// 1-based: cuts executed after this step.
    pub step: usize,
    pub at: DateTime<Utc>,
    pub cut: Cut,
    /// The observed surface `[[x, y, z]]`.
    pub observed: Vec<[f64; 3]>,
    /// Metrics of the observed surface (`metrics::Metrics` as JSON).
    pub metrics: Value,
    pub next_cut: Option<Cut>,
    pub reason: Option<StopReason>,
    pub predicted_cost: f64,
    /// Planner work of this decision.
    pub work: u64,
    /// With identification: the tissue estimate this decision planned with and its box.
    pub estimate: Option<EstimateReport>,
    /// The batch this step executed when it was more than `cut` alone (`cut` is its
    /// first); empty otherwise.
    pub cuts: Vec<Cut>,
    /// The batch decided next when more than `next_cut` alone; empty otherwise.
    pub next_cuts: Vec<Cut>,
}

/// A step to record and where the controller stands after it (`state.cuts_done` is
/// `step.step`).
#[derive(Debug, Clone, PartialEq)]
pub struct NewStep {
    pub step: StepRecord,
    pub state: FeedbackState,
    /// Plant sessions: the true surface after the cut.
    pub truth: Option<Vec<[f64; 3]>>,
}

/// One entry of the audit log: who (key name, client address) did what to which resource,
/// when, and the HTTP status it ended with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AuditEntry {
    /// Insertion order; the paging cursor.
    pub seq: i64,
    pub entry: NewAudit,
}

/// An audit entry to append.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewAudit {
    pub at: DateTime<Utc>,
    /// The API key's name; None when no keys are configured.
    pub actor: Option<String>,
    /// The client's IP address as the listener saw it.
    pub client_ip: Option<String>,
    /// What was done: `submit_job`, `cancel_job`, `create_session`, ...
    pub action: String,
    /// The id acted on (a job or session id); None where there is none (an import).
    pub target: Option<String>,
    pub status: u16,
}

/// The persistence interface of the service: jobs, the queue and its leases, sessions.
pub trait Store: Send + Sync + 'static {
    /// Inserts a job unless `capacity` jobs are queued already; honours the idempotency
    /// key (same key and body -> that job) in the same transaction.
    fn submit_job(&self, job: NewJob, capacity: usize) -> StoreResult<Submitted>;
    fn job(&self, id: Uuid) -> StoreResult<Option<JobRecord>>;
    /// The jobs of `ids` that exist, in no particular order: one round trip where the
    /// backend allows (what the status cache's re-read across instances uses).
    fn jobs(&self, ids: &[Uuid]) -> StoreResult<Vec<JobRecord>> {
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            out.extend(self.job(*id)?);
        }
        Ok(out)
    }
    /// The plan result JSON of a finished job.
    fn job_result(&self, id: Uuid) -> StoreResult<Option<String>>;
    /// Newest first; `before` is the seq of the last job of the previous page.
    fn list_jobs(
        &self,
        state: Option<JobState>,
        limit: usize,
        before: Option<i64>,
    ) -> StoreResult<Vec<JobRecord>>;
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
    /// [`Store::release_job`] for every job `owner` still runs; returns how many.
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
    /// Marks a running job to be cancelled (its owner sees it at its next progress write;
    /// survives a restart). False when not running.
    fn request_cancel(&self, id: Uuid) -> StoreResult<bool>;
    /// The running jobs of `owner` whose cancel was requested: how an owner learns of a
    /// cancel made on another instance between its progress writes.
    fn cancel_requests(&self, owner: Uuid) -> StoreResult<Vec<Uuid>>;
    /// Running jobs whose lease expired before `now` go back to the queue, except those
    /// claimed `max_attempts` times already, which fail.
    fn recover_expired(&self, max_attempts: u32, now: DateTime<Utc>) -> StoreResult<Recovered>;
    fn job_counts(&self) -> StoreResult<HashMap<JobState, u64>>;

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

    /// Retention: deletes the jobs that finished (succeeded, failed, cancelled) before
    /// `cutoff` and the sessions, done or not, last stepped (or created) before it, with
    /// their steps; then compacts the store where that pays. Queued and running jobs are
    /// never deleted. Each deletion is one statement, so instances sweeping one store at
    /// once delete every row once, and a step recorded meanwhile either lands first (the
    /// session is no longer idle) or finds the session gone.
    fn delete_expired(&self, cutoff: DateTime<Utc>) -> StoreResult<Expired>;

    /// Appends to the audit log (append-only: the schema refuses updates and deletes).
    fn append_audit(&self, e: &NewAudit) -> StoreResult<()>;
    /// Audit entries oldest first, those after the seq `after`.
    fn audit_log(&self, limit: usize, after: Option<i64>) -> StoreResult<Vec<AuditEntry>>;

    /// A cheap round trip, for readiness.
    fn ping(&self) -> StoreResult<()>;
    /// Which backend this is.
    fn backend(&self) -> Backend;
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
