//! Persistence of jobs and sessions behind a small interface, [`Store`], with the embedded
//! default [`SqliteStore`] (rusqlite, WAL mode, in the data directory).
//!
//! The trait is synchronous (SQLite is): async callers go through `spawn_blocking`, the
//! worker threads call it directly. Every accepted job is committed before the 202 leaves,
//! so it survives `kill -9`; a job is claimed from the queue with one atomic UPDATE, which
//! is also the shape a shared PostgreSQL queue (`FOR UPDATE SKIP LOCKED`) takes.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use chrono::{DateTime, SecondsFormat, Utc};
use rusqlite::{params, Connection, OpenFlags, OptionalExtension, Row};
use serde::{Deserialize, Serialize};
use uuid::Uuid;

use super::lock;
use crate::control::StopReason;
use crate::model::Cut;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("store: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("store: {0}")]
    Io(#[from] std::io::Error),
    #[error("store: {0}")]
    Other(String),
}

pub type StoreResult<T> = Result<T, StoreError>;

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
    /// The request body, canonical JSON (object keys sorted).
    pub body: String,
    pub idempotency_key: Option<String>,
    pub created_at: DateTime<Utc>,
    pub started_at: Option<DateTime<Utc>>,
    pub finished_at: Option<DateTime<Utc>>,
    pub progress: Option<ProgressSnapshot>,
    pub error: Option<String>,
    pub cancel_requested: bool,
    /// How many times a worker claimed it (a crash mid-run leaves it claimed).
    pub attempts: u32,
}

/// A job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: Uuid,
    pub body: String,
    pub idempotency_key: Option<String>,
    pub created_at: DateTime<Utc>,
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

/// The end of a run.
#[derive(Debug, Clone)]
pub struct Finish {
    pub state: JobState,
    pub result: Option<String>,
    pub error: Option<String>,
    pub progress: Option<ProgressSnapshot>,
    pub finished_at: DateTime<Utc>,
}

/// A feedback session: its request and where it stands. The latest observation is the last
/// step's (or the problem's initial surface before the first).
#[derive(Debug, Clone, PartialEq)]
pub struct SessionRecord {
    pub id: Uuid,
    /// The request body, canonical JSON.
    pub body: String,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
    pub cuts_done: usize,
    pub initial_cost: f64,
    /// Metrics JSON of the initial surface.
    pub initial_metrics: String,
    /// Plant sessions: the true surface, `[[x, y, z]]` JSON.
    pub truth: Option<String>,
    /// The cut to execute next; None once done.
    pub next_cut: Option<Cut>,
    /// Why the session is done; None while it goes on.
    pub reason: Option<StopReason>,
    pub predicted_cost: Option<f64>,
    /// Planner work spent on every decision so far.
    pub work: u64,
}

/// One executed cut of a session and what came of it.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// 1-based: cuts executed after this step.
    pub step: usize,
    pub at: DateTime<Utc>,
    pub cut: Cut,
    /// Observed surface `[[x, y, z]]` JSON.
    pub observed: String,
    /// Metrics JSON of the observed surface.
    pub metrics: String,
    pub next_cut: Option<Cut>,
    pub reason: Option<StopReason>,
    pub predicted_cost: f64,
    pub work: u64,
}

/// The persistence interface of the service: jobs, the queue (claim-next-job), sessions.
pub trait Store: Send + Sync + 'static {
    /// Inserts a job unless `capacity` jobs are queued already; honours the idempotency
    /// key (same key and body -> that job) in the same transaction.
    fn submit_job(&self, job: NewJob, capacity: usize) -> StoreResult<Submitted>;
    fn job(&self, id: Uuid) -> StoreResult<Option<JobRecord>>;
    /// The plan result JSON of a finished job.
    fn job_result(&self, id: Uuid) -> StoreResult<Option<String>>;
    /// Newest first; `before` is the seq of the last job of the previous page.
    fn list_jobs(
        &self,
        state: Option<JobState>,
        limit: usize,
        before: Option<i64>,
    ) -> StoreResult<Vec<JobRecord>>;
    /// Atomically moves the oldest queued job to running and returns it.
    fn claim_next_job(&self, now: DateTime<Utc>) -> StoreResult<Option<JobRecord>>;
    /// Stores a running job's progress; returns whether a cancel was requested for it.
    fn update_progress(&self, id: Uuid, progress: &ProgressSnapshot) -> StoreResult<bool>;
    /// Running -> finished. False when the job was not running.
    fn finish_job(&self, id: Uuid, finish: &Finish) -> StoreResult<bool>;
    /// Running -> queued again (the run was interrupted by a shutdown).
    fn requeue_job(&self, id: Uuid) -> StoreResult<bool>;
    /// Queued -> cancelled with the given (empty-plan) result. False when not queued.
    fn cancel_queued(&self, id: Uuid, result: &str, now: DateTime<Utc>) -> StoreResult<bool>;
    /// Marks a running job to be cancelled (survives a restart). False when not running.
    fn request_cancel(&self, id: Uuid) -> StoreResult<bool>;
    /// At start-up: jobs left running by a dead process go back to the queue, except those
    /// already claimed `max_attempts` times, which fail. Returns (requeued, failed).
    fn recover(&self, max_attempts: u32, now: DateTime<Utc>) -> StoreResult<(usize, usize)>;
    fn job_counts(&self) -> StoreResult<HashMap<JobState, u64>>;

    fn insert_session(&self, s: &SessionRecord) -> StoreResult<()>;
    fn session(&self, id: Uuid) -> StoreResult<Option<SessionRecord>>;
    fn session_steps(&self, id: Uuid) -> StoreResult<Vec<StepRecord>>;
    /// The observed surface JSON of the last step, if any.
    fn latest_observation(&self, id: Uuid) -> StoreResult<Option<String>>;
    /// Appends a step if the session still has `expected_cuts_done` cuts and is not done
    /// (optimistic concurrency). False otherwise.
    fn record_step(
        &self,
        id: Uuid,
        expected_cuts_done: usize,
        step: &StepRecord,
        truth: Option<&str>,
    ) -> StoreResult<bool>;
    fn delete_session(&self, id: Uuid) -> StoreResult<bool>;
    fn session_count(&self) -> StoreResult<u64>;

    /// A cheap round trip, for readiness.
    fn ping(&self) -> StoreResult<()>;
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    state TEXT NOT NULL,
    body TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    progress TEXT,
    result TEXT,
    error TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    attempts INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, seq);
CREATE TABLE IF NOT EXISTS sessions (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    body TEXT NOT NULL,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL,
    cuts_done INTEGER NOT NULL,
    initial_cost REAL NOT NULL,
    initial_metrics TEXT NOT NULL,
    truth TEXT,
    next_cut TEXT,
    reason TEXT,
    predicted_cost REAL,
    work INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS session_steps (
    session_id TEXT NOT NULL,
    step INTEGER NOT NULL,
    at TEXT NOT NULL,
    cut TEXT NOT NULL,
    observed TEXT NOT NULL,
    metrics TEXT NOT NULL,
    next_cut TEXT,
    reason TEXT,
    predicted_cost REAL NOT NULL,
    work INTEGER NOT NULL,
    PRIMARY KEY (session_id, step)
);
";

const JOB_COLS: &str = "id, seq, state, body, idempotency_key, created_at, started_at, \
                        finished_at, progress, error, cancel_requested, attempts";
const SESSION_COLS: &str = "id, body, created_at, updated_at, cuts_done, initial_cost, \
                            initial_metrics, truth, next_cut, reason, predicted_cost, work";

/// SQLite in `DATA_DIR/ablation.db`: one writer connection and a few read-only ones (WAL
/// lets them read while the writer commits), each behind a std Mutex. The data directory is
/// locked (`ablation.lock`) so that two processes never share it.
pub struct SqliteStore {
    writer: Mutex<Connection>,
    readers: Vec<Mutex<Connection>>,
    next_reader: AtomicUsize,
    path: PathBuf,
    _lock: File,
}

const READERS: usize = 4;

pub fn ts(t: DateTime<Utc>) -> String {
    t.to_rfc3339_opts(SecondsFormat::Millis, true)
}

fn parse_ts(s: &str) -> rusqlite::Result<DateTime<Utc>> {
    DateTime::parse_from_rfc3339(s)
        .map(|t| t.with_timezone(&Utc))
        .map_err(|e| {
            rusqlite::Error::FromSqlConversionFailure(0, rusqlite::types::Type::Text, Box::new(e))
        })
}

fn parse_json<T: serde::de::DeserializeOwned>(s: &str) -> rusqlite::Result<T> {
    serde_json::from_str(s).map_err(|e| {
        rusqlite::Error::FromSqlConversionFailure(0, rusqlite::types::Type::Text, Box::new(e))
    })
}

fn to_json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_else(|_| "null".into())
}

fn parse_uuid(s: &str) -> rusqlite::Result<Uuid> {
    Uuid::parse_str(s).map_err(|e| {
        rusqlite::Error::FromSqlConversionFailure(0, rusqlite::types::Type::Text, Box::new(e))
    })
}

fn opt_ts(v: Option<String>) -> rusqlite::Result<Option<DateTime<Utc>>> {
    v.as_deref().map(parse_ts).transpose()
}

fn job_row(r: &Row) -> rusqlite::Result<JobRecord> {
    let state: String = r.get(2)?;
    Ok(JobRecord {
        id: parse_uuid(&r.get::<_, String>(0)?)?,
        seq: r.get(1)?,
        state: JobState::parse(&state).ok_or_else(|| {
            rusqlite::Error::FromSqlConversionFailure(
                2,
                rusqlite::types::Type::Text,
                format!("unknown job state {state:?}").into(),
            )
        })?,
        body: r.get(3)?,
        idempotency_key: r.get(4)?,
        created_at: parse_ts(&r.get::<_, String>(5)?)?,
        started_at: opt_ts(r.get(6)?)?,
        finished_at: opt_ts(r.get(7)?)?,
        progress: r
            .get::<_, Option<String>>(8)?
            .as_deref()
            .map(parse_json)
            .transpose()?,
        error: r.get(9)?,
        cancel_requested: r.get::<_, i64>(10)? != 0,
        attempts: r.get(11)?,
    })
}

fn session_row(r: &Row) -> rusqlite::Result<SessionRecord> {
    Ok(SessionRecord {
        id: parse_uuid(&r.get::<_, String>(0)?)?,
        body: r.get(1)?,
        created_at: parse_ts(&r.get::<_, String>(2)?)?,
        updated_at: parse_ts(&r.get::<_, String>(3)?)?,
        cuts_done: r.get::<_, i64>(4)? as usize,
        initial_cost: r.get(5)?,
        initial_metrics: r.get(6)?,
        truth: r.get(7)?,
        next_cut: r
            .get::<_, Option<String>>(8)?
            .as_deref()
            .map(parse_json)
            .transpose()?,
        reason: r
            .get::<_, Option<String>>(9)?
            .as_deref()
            .map(parse_json)
            .transpose()?,
        predicted_cost: r.get(10)?,
        work: r.get::<_, i64>(11)? as u64,
    })
}

fn step_row(r: &Row) -> rusqlite::Result<StepRecord> {
    Ok(StepRecord {
        step: r.get::<_, i64>(0)? as usize,
        at: parse_ts(&r.get::<_, String>(1)?)?,
        cut: parse_json(&r.get::<_, String>(2)?)?,
        observed: r.get(3)?,
        metrics: r.get(4)?,
        next_cut: r
            .get::<_, Option<String>>(5)?
            .as_deref()
            .map(parse_json)
            .transpose()?,
        reason: r
            .get::<_, Option<String>>(6)?
            .as_deref()
            .map(parse_json)
            .transpose()?,
        predicted_cost: r.get(7)?,
        work: r.get::<_, i64>(8)? as u64,
    })
}

impl SqliteStore {
    /// Opens (creating when missing) the store in `dir`.
    pub fn open(dir: &Path) -> StoreResult<SqliteStore> {
        std::fs::create_dir_all(dir)?;
        let lock_file = File::create(dir.join("ablation.lock"))?;
        lock_file.try_lock().map_err(|_| {
            StoreError::Other(format!(
                "data directory {} is in use by another ablation-planner process",
                dir.display()
            ))
        })?;
        let path = dir.join("ablation.db");
        let writer = Connection::open(&path)?;
        writer.busy_timeout(std::time::Duration::from_secs(5))?;
        // WAL: readers never block the writer. synchronous=NORMAL in WAL mode loses nothing
        // when the process dies (kill -9); only an OS crash may lose the last commits.
        writer.pragma_update(None, "journal_mode", "WAL")?;
        writer.pragma_update(None, "synchronous", "NORMAL")?;
        writer.execute_batch(SCHEMA)?;
        let mut readers = Vec::with_capacity(READERS);
        for _ in 0..READERS {
            let c = Connection::open_with_flags(
                &path,
                OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
            )?;
            c.busy_timeout(std::time::Duration::from_secs(5))?;
            readers.push(Mutex::new(c));
        }
        Ok(SqliteStore {
            writer: Mutex::new(writer),
            readers,
            next_reader: AtomicUsize::new(0),
            path,
            _lock: lock_file,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn read<T>(&self, f: impl FnOnce(&Connection) -> rusqlite::Result<T>) -> StoreResult<T> {
        let n = self.readers.len();
        let start = self.next_reader.fetch_add(1, Ordering::Relaxed) % n;
        for i in 0..n {
            if let Ok(c) = self.readers[(start + i) % n].try_lock() {
                return Ok(f(&c)?);
            }
        }
        Ok(f(&lock(&self.readers[start]))?)
    }

    fn write<T>(&self, f: impl FnOnce(&mut Connection) -> rusqlite::Result<T>) -> StoreResult<T> {
        Ok(f(&mut lock(&self.writer))?)
    }
}

fn get_job(c: &Connection, id: Uuid) -> rusqlite::Result<Option<JobRecord>> {
    c.prepare_cached(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?1"))?
        .query_row([id.to_string()], job_row)
        .optional()
}

impl Store for SqliteStore {
    fn submit_job(&self, job: NewJob, capacity: usize) -> StoreResult<Submitted> {
        self.write(|c| {
            let tx = c.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
            if let Some(key) = &job.idempotency_key {
                let earlier = tx
                    .prepare_cached(&format!(
                        "SELECT {JOB_COLS} FROM jobs WHERE idempotency_key = ?1"
                    ))?
                    .query_row([key], job_row)
                    .optional()?;
                if let Some(e) = earlier {
                    return Ok(if e.body == job.body {
                        Submitted::Replayed(e)
                    } else {
                        Submitted::KeyConflict
                    });
                }
            }
            let queued: i64 = tx
                .prepare_cached("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")?
                .query_row([], |r| r.get(0))?;
            if queued as usize >= capacity {
                return Ok(Submitted::QueueFull);
            }
            tx.prepare_cached(
                "INSERT INTO jobs (id, state, body, idempotency_key, created_at) \
                 VALUES (?1, 'queued', ?2, ?3, ?4)",
            )?
            .execute(params![
                job.id.to_string(),
                job.body,
                job.idempotency_key,
                ts(job.created_at)
            ])?;
            let rec = get_job(&tx, job.id)?.ok_or(rusqlite::Error::QueryReturnedNoRows)?;
            tx.commit()?;
            Ok(Submitted::Created(rec))
        })
    }

    fn job(&self, id: Uuid) -> StoreResult<Option<JobRecord>> {
        self.read(|c| get_job(c, id))
    }

    fn job_result(&self, id: Uuid) -> StoreResult<Option<String>> {
        self.read(|c| {
            c.prepare_cached("SELECT result FROM jobs WHERE id = ?1")?
                .query_row([id.to_string()], |r| r.get::<_, Option<String>>(0))
                .optional()
                .map(Option::flatten)
        })
    }

    fn list_jobs(
        &self,
        state: Option<JobState>,
        limit: usize,
        before: Option<i64>,
    ) -> StoreResult<Vec<JobRecord>> {
        self.read(|c| {
            let mut st = c.prepare_cached(&format!(
                "SELECT {JOB_COLS} FROM jobs WHERE (?1 IS NULL OR state = ?1) AND seq < ?2 \
                 ORDER BY seq DESC LIMIT ?3"
            ))?;
            let rows = st.query_map(
                params![
                    state.map(JobState::as_str),
                    before.unwrap_or(i64::MAX),
                    limit as i64
                ],
                job_row,
            )?;
            rows.collect()
        })
    }

    fn claim_next_job(&self, now: DateTime<Utc>) -> StoreResult<Option<JobRecord>> {
        self.write(|c| {
            c.prepare_cached(&format!(
                "UPDATE jobs SET state = 'running', started_at = ?1, progress = NULL, \
                 attempts = attempts + 1 \
                 WHERE seq = (SELECT seq FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1) \
                 RETURNING {JOB_COLS}"
            ))?
            .query_row([ts(now)], job_row)
            .optional()
        })
    }

    fn update_progress(&self, id: Uuid, p: &ProgressSnapshot) -> StoreResult<bool> {
        self.write(|c| {
            c.prepare_cached(
                "UPDATE jobs SET progress = ?2 WHERE id = ?1 AND state = 'running' \
                 RETURNING cancel_requested",
            )?
            .query_row(params![id.to_string(), to_json(p)], |r| r.get::<_, i64>(0))
            .optional()
            .map(|v| v.unwrap_or(0) != 0)
        })
    }

    fn finish_job(&self, id: Uuid, f: &Finish) -> StoreResult<bool> {
        self.write(|c| {
            c.prepare_cached(
                "UPDATE jobs SET state = ?2, result = ?3, error = ?4, progress = ?5, \
                 finished_at = ?6 WHERE id = ?1 AND state = 'running'",
            )?
            .execute(params![
                id.to_string(),
                f.state.as_str(),
                f.result,
                f.error,
                f.progress.as_ref().map(to_json),
                ts(f.finished_at)
            ])
            .map(|n| n == 1)
        })
    }

    fn requeue_job(&self, id: Uuid) -> StoreResult<bool> {
        self.write(|c| {
            c.prepare_cached(
                "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                 attempts = MAX(attempts - 1, 0) WHERE id = ?1 AND state = 'running'",
            )?
            .execute([id.to_string()])
            .map(|n| n == 1)
        })
    }

    fn cancel_queued(&self, id: Uuid, result: &str, now: DateTime<Utc>) -> StoreResult<bool> {
        self.write(|c| {
            c.prepare_cached(
                "UPDATE jobs SET state = 'cancelled', result = ?2, finished_at = ?3, \
                 cancel_requested = 1 WHERE id = ?1 AND state = 'queued'",
            )?
            .execute(params![id.to_string(), result, ts(now)])
            .map(|n| n == 1)
        })
    }

    fn request_cancel(&self, id: Uuid) -> StoreResult<bool> {
        self.write(|c| {
            c.prepare_cached(
                "UPDATE jobs SET cancel_requested = 1 WHERE id = ?1 AND state = 'running'",
            )?
            .execute([id.to_string()])
            .map(|n| n == 1)
        })
    }

    fn recover(&self, max_attempts: u32, now: DateTime<Utc>) -> StoreResult<(usize, usize)> {
        self.write(|c| {
            let tx = c.transaction()?;
            let failed = tx.execute(
                "UPDATE jobs SET state = 'failed', finished_at = ?2, error = ?3 \
                 WHERE state = 'running' AND attempts >= ?1",
                params![
                    max_attempts,
                    ts(now),
                    format!(
                        "the server stopped during each of {max_attempts} attempts to run this job"
                    )
                ],
            )?;
            let requeued = tx.execute(
                "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL \
                 WHERE state = 'running'",
                [],
            )?;
            tx.commit()?;
            Ok((requeued, failed))
        })
    }

    fn job_counts(&self) -> StoreResult<HashMap<JobState, u64>> {
        self.read(|c| {
            let mut st = c.prepare_cached("SELECT state, COUNT(*) FROM jobs GROUP BY state")?;
            let rows = st.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?)))?;
            let mut m = HashMap::new();
            for row in rows {
                let (s, n) = row?;
                if let Some(k) = JobState::parse(&s) {
                    m.insert(k, n as u64);
                }
            }
            Ok(m)
        })
    }

    fn insert_session(&self, s: &SessionRecord) -> StoreResult<()> {
        self.write(|c| {
            c.prepare_cached(&format!(
                "INSERT INTO sessions ({SESSION_COLS}) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12)"
            ))?
            .execute(params![
                s.id.to_string(),
                s.body,
                ts(s.created_at),
                ts(s.updated_at),
                s.cuts_done as i64,
                s.initial_cost,
                s.initial_metrics,
                s.truth,
                s.next_cut.as_ref().map(to_json),
                s.reason.as_ref().map(to_json),
                s.predicted_cost,
                s.work as i64
            ])
            .map(|_| ())
        })
    }

    fn session(&self, id: Uuid) -> StoreResult<Option<SessionRecord>> {
        self.read(|c| {
            c.prepare_cached(&format!(
                "SELECT {SESSION_COLS} FROM sessions WHERE id = ?1"
            ))?
            .query_row([id.to_string()], session_row)
            .optional()
        })
    }

    fn session_steps(&self, id: Uuid) -> StoreResult<Vec<StepRecord>> {
        self.read(|c| {
            let mut st = c.prepare_cached(
                "SELECT step, at, cut, observed, metrics, next_cut, reason, predicted_cost, work \
                 FROM session_steps WHERE session_id = ?1 ORDER BY step",
            )?;
            let rows = st.query_map([id.to_string()], step_row)?;
            rows.collect()
        })
    }

    fn latest_observation(&self, id: Uuid) -> StoreResult<Option<String>> {
        self.read(|c| {
            c.prepare_cached(
                "SELECT observed FROM session_steps WHERE session_id = ?1 ORDER BY step DESC LIMIT 1",
            )?
            .query_row([id.to_string()], |r| r.get(0))
            .optional()
        })
    }

    fn record_step(
        &self,
        id: Uuid,
        expected: usize,
        s: &StepRecord,
        truth: Option<&str>,
    ) -> StoreResult<bool> {
        self.write(|c| {
            let tx = c.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
            let n = tx
                .prepare_cached(
                    "UPDATE sessions SET cuts_done = ?3, updated_at = ?4, truth = COALESCE(?5, truth), \
                     next_cut = ?6, reason = ?7, predicted_cost = ?8, work = work + ?9 \
                     WHERE id = ?1 AND cuts_done = ?2 AND reason IS NULL",
                )?
                .execute(params![
                    id.to_string(),
                    expected as i64,
                    s.step as i64,
                    ts(s.at),
                    truth,
                    s.next_cut.as_ref().map(to_json),
                    s.reason.as_ref().map(to_json),
                    s.predicted_cost,
                    s.work as i64
                ])?;
            if n != 1 {
                return Ok(false);
            }
            tx.prepare_cached(
                "INSERT INTO session_steps (session_id, step, at, cut, observed, metrics, \
                 next_cut, reason, predicted_cost, work) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10)",
            )?
            .execute(params![
                id.to_string(),
                s.step as i64,
                ts(s.at),
                to_json(&s.cut),
                s.observed,
                s.metrics,
                s.next_cut.as_ref().map(to_json),
                s.reason.as_ref().map(to_json),
                s.predicted_cost,
                s.work as i64
            ])?;
            tx.commit()?;
            Ok(true)
        })
    }

    fn delete_session(&self, id: Uuid) -> StoreResult<bool> {
        self.write(|c| {
            let tx = c.transaction()?;
            tx.execute(
                "DELETE FROM session_steps WHERE session_id = ?1",
                [id.to_string()],
            )?;
            let n = tx.execute("DELETE FROM sessions WHERE id = ?1", [id.to_string()])?;
            tx.commit()?;
            Ok(n == 1)
        })
    }

    fn session_count(&self) -> StoreResult<u64> {
        self.read(|c| c.query_row("SELECT COUNT(*) FROM sessions", [], |r| r.get::<_, i64>(0)))
            .map(|n| n as u64)
    }

    fn ping(&self) -> StoreResult<()> {
        self.read(|c| c.query_row("SELECT 1", [], |r| r.get::<_, i64>(0)))
            .map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn new_job(body: &str, key: Option<&str>) -> NewJob {
        NewJob {
            id: Uuid::new_v4(),
            body: body.into(),
            idempotency_key: key.map(String::from),
            created_at: Utc::now(),
        }
    }

    #[test]
    fn queue_claims_oldest_first_and_honours_capacity_and_keys() {
        let dir = tempfile::tempdir().unwrap();
        let s = SqliteStore::open(dir.path()).unwrap();
        let Submitted::Created(a) = s.submit_job(new_job("{}", Some("k")), 2).unwrap() else {
            panic!()
        };
        assert!(
            matches!(s.submit_job(new_job("{}", Some("k")), 2).unwrap(), Submitted::Replayed(r) if r.id == a.id)
        );
        assert!(matches!(
            s.submit_job(new_job("{\"x\":1}", Some("k")), 2).unwrap(),
            Submitted::KeyConflict
        ));
        let Submitted::Created(b) = s.submit_job(new_job("{}", None), 2).unwrap() else {
            panic!()
        };
        assert!(matches!(
            s.submit_job(new_job("{}", None), 2).unwrap(),
            Submitted::QueueFull
        ));
        let c = s.claim_next_job(Utc::now()).unwrap().unwrap();
        assert_eq!((c.id, c.state, c.attempts), (a.id, JobState::Running, 1));
        assert!(s.requeue_job(a.id).unwrap());
        assert_eq!(s.claim_next_job(Utc::now()).unwrap().unwrap().id, a.id);
        assert_eq!(s.claim_next_job(Utc::now()).unwrap().unwrap().id, b.id);
        assert!(s.claim_next_job(Utc::now()).unwrap().is_none());
        let listed = s.list_jobs(None, 1, None).unwrap();
        assert_eq!(listed[0].id, b.id);
        assert_eq!(
            s.list_jobs(None, 10, Some(listed[0].seq)).unwrap()[0].id,
            a.id
        );
        assert_eq!(s.recover(3, Utc::now()).unwrap(), (2, 0));
        assert_eq!(s.job_counts().unwrap()[&JobState::Queued], 2);
        drop(s);
        // Reopens with everything there; a second process may not open it at once.
        let s = SqliteStore::open(dir.path()).unwrap();
        assert!(SqliteStore::open(dir.path()).is_err());
        assert_eq!(s.job(a.id).unwrap().unwrap().state, JobState::Queued);
    }
}
