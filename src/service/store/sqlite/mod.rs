//! The embedded store: SQLite in `DATA_DIR/ablation.db` (rusqlite, WAL mode).
//!
//! The schema is versioned by `PRAGMA user_version` and brought up to date at start-up by
//! the numbered migrations in `migrations/`, all in one transaction: migration 1 is the
//! first release's schema unchanged, so a database it wrote upgrades in place.

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use chrono::{DateTime, Utc};
use rusqlite::{params, Connection, OpenFlags, OptionalExtension, TransactionBehavior};
use uuid::Uuid;

mod rows;

use super::rows::{opt_cuts, opt_json, to_json, AuditRow, JobRow, SessionRow};

use super::{
    ts, AuditEntry, Backend, Expired, Finish, JobRecord, JobState, Lease, NewAudit, NewJob,
    NewStep, ProgressSnapshot, Recovered, Renewal, SessionRecord, StepRecord, Store, StoreError,
    StoreResult, Submitted,
};
use crate::service::lock;

/// The migrations in order; `user_version` is how many have been applied.
const MIGRATIONS: [&str; 6] = [
    include_str!("../migrations/0001_initial.sql"),
    include_str!("../migrations/0002_leases_and_beliefs.sql"),
    include_str!("../migrations/0003_access_keys_audit.sql"),
    include_str!("../migrations/0004_adaptive_step_estimate.sql"),
    include_str!("../migrations/0005_fb3d_observe_batches.sql"),
    include_str!("../migrations/0006_plan_repair.sql"),
];

/// The schema version this code writes.
const SCHEMA_VERSION: u32 = MIGRATIONS.len() as u32;

const JOB_COLS: &str = "id, seq, state, body, idempotency_key, created_at, started_at, \
                        finished_at, progress, error, cancel_requested, attempts, owner, \
                        lease_until, submitted_by";
const SESSION_COLS: &str = "id, body, created_at, updated_at, cuts_done, initial_cost, \
                            initial_metrics, truth, next_cut, reason, predicted_cost, work, \
                            rounds, belief, submitted_by, next_cuts, plan";
const STEP_COLS: &str =
    "step, at, cut, observed, metrics, next_cut, reason, predicted_cost, work, estimate, \
     cuts, next_cuts, replanned";
const AUDIT_COLS: &str = "seq, at, actor, client_ip, action, target, status";
const READERS: usize = 4;

/// One writer connection and a few read-only ones (WAL lets them read while the writer
/// commits), each behind a std Mutex. The data directory is locked (`ablation.lock`) so
/// that two processes never share it.
pub struct SqliteStore {
    writer: Mutex<Connection>,
    readers: Vec<Mutex<Connection>>,
    next_reader: AtomicUsize,
    _lock: File,
}

impl From<rusqlite::Error> for StoreError {
    fn from(e: rusqlite::Error) -> Self {
        StoreError::Backend(e.to_string())
    }
}

impl SqliteStore {
    /// Opens (creating when missing) the store in `dir` and migrates it to
    /// [`SCHEMA_VERSION`].
    pub fn open(dir: &Path) -> StoreResult<SqliteStore> {
        std::fs::create_dir_all(dir)?;
        let lock_file = File::create(dir.join("ablation.lock"))?;
        lock_file.try_lock().map_err(|_| {
            StoreError::Conflict(format!(
                "data directory {} is in use by another ablation-planner process",
                dir.display()
            ))
        })?;
        let path = dir.join("ablation.db");
        let mut writer = Connection::open(&path)?;
        writer.busy_timeout(Duration::from_secs(5))?;
        // WAL: readers never block the writer. synchronous=NORMAL in WAL mode loses nothing
        // when the process dies (kill -9); only an OS crash may lose the last commits.
        writer.pragma_update(None, "journal_mode", "WAL")?;
        writer.pragma_update(None, "synchronous", "NORMAL")?;
        migrate(&mut writer)?;
        let mut readers = Vec::with_capacity(READERS);
        for _ in 0..READERS {
            let c = Connection::open_with_flags(
                &path,
                OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
            )?;
            c.busy_timeout(Duration::from_secs(5))?;
            readers.push(Mutex::new(c));
        }
        Ok(SqliteStore {
            writer: Mutex::new(writer),
            readers,
            next_reader: AtomicUsize::new(0),
            _lock: lock_file,
        })
    }

    fn read<T>(&self, f: impl FnOnce(&Connection) -> StoreResult<T>) -> StoreResult<T> {
        let n = self.readers.len();
        let start = self.next_reader.fetch_add(1, Ordering::Relaxed) % n;
        for i in 0..n {
            if let Ok(c) = self.readers[(start + i) % n].try_lock() {
                return f(&c);
            }
        }
        f(&lock(&self.readers[start]))
    }

    fn write<T>(&self, f: impl FnOnce(&mut Connection) -> StoreResult<T>) -> StoreResult<T> {
        f(&mut lock(&self.writer))
    }
}

/// Gives the pages freed by deletions back to the file system once they are a quarter of
/// the database: `VACUUM` rewrites the file (it holds the writer meanwhile, so it runs only
/// when that much is free), then the WAL is truncated.
fn compact(c: &Connection) -> StoreResult<()> {
    let pages: i64 = c.query_row("PRAGMA page_count", [], |r| r.get(0))?;
    let free: i64 = c.query_row("PRAGMA freelist_count", [], |r| r.get(0))?;
    if free > 0 && free * 4 >= pages {
        c.execute_batch("VACUUM")?;
        c.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(()))?;
        tracing::info!(pages, freed = free, "store compacted");
    }
    Ok(())
}

/// Applies the migrations `user_version` has not seen, in one transaction.
fn migrate(c: &mut Connection) -> StoreResult<()> {
    let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
    let version: u32 = tx.pragma_query_value(None, "user_version", |r| r.get(0))?;
    if version > SCHEMA_VERSION {
        return Err(StoreError::Conflict(format!(
            "the database has schema version {version}, written by a newer release; this one \
             knows versions up to {SCHEMA_VERSION}"
        )));
    }
    for (i, sql) in MIGRATIONS.iter().enumerate().skip(version as usize) {
        tx.execute_batch(sql)
            .map_err(|e| StoreError::Backend(format!("migration {}: {e}", i + 1)))?;
        tx.pragma_update(None, "user_version", (i + 1) as u32)?;
    }
    tx.commit()?;
    if version < SCHEMA_VERSION {
        tracing::info!(from = version, to = SCHEMA_VERSION, "store schema migrated");
    }
    Ok(())
}

fn get_job(c: &Connection, id: Uuid) -> StoreResult<Option<JobRecord>> {
    c.prepare_cached(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = ?1"))?
        .query_row([id.to_string()], rows::job)
        .optional()?
        .map(JobRow::decode)
        .transpose()
}

/// i64 for SQLite, which has no unsigned integers.
fn int(v: impl TryInto<i64>, what: &str) -> StoreResult<i64> {
    v.try_into()
        .map_err(|_| StoreError::Backend(format!("{what} does not fit a 64-bit integer")))
}

impl Store for SqliteStore {
    fn submit_job(&self, job: NewJob, capacity: usize) -> StoreResult<Submitted> {
        let body = to_json(&job.body)?;
        self.write(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            if let Some(key) = &job.idempotency_key {
                let earlier = tx
                    .prepare_cached(&format!(
                        "SELECT {JOB_COLS} FROM jobs WHERE idempotency_key = ?1"
                    ))?
                    .query_row([key], rows::job)
                    .optional()?;
                if let Some(e) = earlier {
                    // Compared as canonical text: a parse and re-encode could move a float.
                    let same = e.body == body;
                    let e = e.decode()?;
                    return Ok(if same {
                        Submitted::Replayed(e)
                    } else {
                        Submitted::KeyConflict
                    });
                }
            }
            let queued: i64 = tx
                .prepare_cached("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")?
                .query_row([], |r| r.get(0))?;
            if queued >= int(capacity, "capacity")? {
                return Ok(Submitted::QueueFull);
            }
            tx.prepare_cached(
                "INSERT INTO jobs (id, state, body, idempotency_key, created_at, submitted_by) \
                 VALUES (?1, 'queued', ?2, ?3, ?4, ?5)",
            )?
            .execute(params![
                job.id.to_string(),
                body,
                job.idempotency_key,
                ts(job.created_at),
                job.submitted_by
            ])?;
            let rec = get_job(&tx, job.id)?.ok_or_else(|| {
                StoreError::Backend(format!("job {} vanished after its insert", job.id))
            })?;
            tx.commit()?;
            Ok(Submitted::Created(rec))
        })
    }

    fn job(&self, id: Uuid) -> StoreResult<Option<JobRecord>> {
        self.read(|c| get_job(c, id))
    }

    fn job_result(&self, id: Uuid) -> StoreResult<Option<String>> {
        self.read(|c| {
            Ok(c.prepare_cached("SELECT result FROM jobs WHERE id = ?1")?
                .query_row([id.to_string()], |r| r.get::<_, Option<String>>(0))
                .optional()?
                .flatten())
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
                    int(limit, "limit")?
                ],
                rows::job,
            )?;
            rows.map(|r| r.map_err(StoreError::from).and_then(JobRow::decode))
                .collect()
        })
    }

    fn claim_next_job(&self, lease: Lease, now: DateTime<Utc>) -> StoreResult<Option<JobRecord>> {
        self.write(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let row = tx
                .prepare_cached(&format!(
                    "UPDATE jobs SET state = 'running', started_at = ?1, progress = NULL, \
                     attempts = attempts + 1, owner = ?2, lease_until = ?3 \
                     WHERE seq = (SELECT seq FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1) \
                     RETURNING {JOB_COLS}"
                ))?
                .query_row(
                    params![ts(now), lease.owner.to_string(), ts(lease.until)],
                    rows::job,
                )
                .optional()?;
            let Some(row) = row else {
                return Ok(None);
            };
            let seq = row.seq;
            match row.decode() {
                Ok(rec) => {
                    tx.commit()?;
                    Ok(Some(rec))
                }
                Err(e) => {
                    tx.execute(
                        "UPDATE jobs SET state = 'failed', finished_at = ?2, error = ?3, \
                         owner = NULL, lease_until = NULL WHERE seq = ?1",
                        params![seq, ts(now), e.to_string()],
                    )?;
                    tx.commit()?;
                    Err(e)
                }
            }
        })
    }

    fn update_progress(
        &self,
        id: Uuid,
        lease: Lease,
        p: &ProgressSnapshot,
    ) -> StoreResult<Renewal> {
        let progress = to_json(p)?;
        self.write(|c| {
            let cancel = c
                .prepare_cached(
                    "UPDATE jobs SET progress = ?3, lease_until = ?4 \
                     WHERE id = ?1 AND state = 'running' AND owner = ?2 \
                     RETURNING cancel_requested",
                )?
                .query_row(
                    params![
                        id.to_string(),
                        lease.owner.to_string(),
                        progress,
                        ts(lease.until)
                    ],
                    |r| r.get::<_, i64>(0),
                )
                .optional()?;
            Ok(match cancel {
                Some(flag) => Renewal::Held {
                    cancel_requested: flag != 0,
                },
                None => Renewal::Lost,
            })
        })
    }

    fn renew_leases(&self, lease: Lease) -> StoreResult<usize> {
        self.write(|c| {
            Ok(c.prepare_cached(
                "UPDATE jobs SET lease_until = ?2 WHERE state = 'running' AND owner = ?1",
            )?
            .execute(params![lease.owner.to_string(), ts(lease.until)])?)
        })
    }

    fn finish_job(&self, id: Uuid, owner: Uuid, f: &Finish) -> StoreResult<bool> {
        let progress = opt_json(f.progress.as_ref())?;
        self.write(|c| {
            Ok(c.prepare_cached(
                "UPDATE jobs SET state = ?3, result = ?4, error = ?5, progress = ?6, \
                 finished_at = ?7, owner = NULL, lease_until = NULL \
                 WHERE id = ?1 AND state = 'running' AND owner = ?2",
            )?
            .execute(params![
                id.to_string(),
                owner.to_string(),
                f.state.as_str(),
                f.result,
                f.error,
                progress,
                ts(f.finished_at)
            ])? == 1)
        })
    }

    fn release_job(&self, id: Uuid, owner: Uuid) -> StoreResult<bool> {
        self.write(|c| {
            Ok(c.prepare_cached(
                "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                 attempts = MAX(attempts - 1, 0), owner = NULL, lease_until = NULL \
                 WHERE id = ?1 AND state = 'running' AND owner = ?2",
            )?
            .execute([id.to_string(), owner.to_string()])?
                == 1)
        })
    }

    fn release_all(&self, owner: Uuid) -> StoreResult<usize> {
        self.write(|c| {
            Ok(c.prepare_cached(
                "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                 attempts = MAX(attempts - 1, 0), owner = NULL, lease_until = NULL \
                 WHERE state = 'running' AND owner = ?1",
            )?
            .execute([owner.to_string()])?)
        })
    }

    fn cancel_queued(
        &self,
        id: Uuid,
        result: Option<&str>,
        error: Option<&str>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool> {
        self.write(|c| {
            Ok(c.prepare_cached(
                "UPDATE jobs SET state = 'cancelled', result = ?2, error = ?3, finished_at = ?4, \
                 cancel_requested = 1 WHERE id = ?1 AND state = 'queued'",
            )?
            .execute(params![id.to_string(), result, error, ts(now)])?
                == 1)
        })
    }

    fn request_cancel(&self, id: Uuid) -> StoreResult<bool> {
        self.write(|c| {
            Ok(c.prepare_cached(
                "UPDATE jobs SET cancel_requested = 1 WHERE id = ?1 AND state = 'running'",
            )?
            .execute([id.to_string()])?
                == 1)
        })
    }

    fn cancel_requests(&self, owner: Uuid) -> StoreResult<Vec<Uuid>> {
        self.read(|c| {
            let mut st = c.prepare_cached(
                "SELECT id FROM jobs WHERE state = 'running' AND owner = ?1 AND cancel_requested = 1",
            )?;
            let ids = st.query_map([owner.to_string()], |r| r.get::<_, String>(0))?;
            ids.map(|id| {
                let id = id?;
                Uuid::parse_str(&id).map_err(|e| StoreError::Corrupt {
                    what: format!("job {id}"),
                    detail: format!("column id: {e}"),
                })
            })
            .collect()
        })
    }

    fn recover_expired(&self, max_attempts: u32, now: DateTime<Utc>) -> StoreResult<Recovered> {
        const EXPIRED: &str = "state = 'running' AND (lease_until IS NULL OR lease_until < ?1)";
        self.write(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let failed = tx.execute(
                &format!(
                    "UPDATE jobs SET state = 'failed', finished_at = ?1, error = ?3, \
                     owner = NULL, lease_until = NULL WHERE {EXPIRED} AND attempts >= ?2"
                ),
                params![
                    ts(now),
                    max_attempts,
                    format!(
                        "the server stopped during each of {max_attempts} attempts to run this job"
                    )
                ],
            )?;
            let requeued = tx.execute(
                &format!(
                    "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                     owner = NULL, lease_until = NULL WHERE {EXPIRED}"
                ),
                [ts(now)],
            )?;
            tx.commit()?;
            Ok(Recovered { requeued, failed })
        })
    }

    fn job_counts(&self) -> StoreResult<HashMap<JobState, u64>> {
        self.read(|c| {
            let mut st = c.prepare_cached("SELECT state, COUNT(*) FROM jobs GROUP BY state")?;
            let rows = st.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?)))?;
            let mut m = HashMap::new();
            for row in rows {
                let (s, n) = row?;
                let state = JobState::parse(&s).ok_or_else(|| StoreError::Corrupt {
                    what: format!("{n} job(s)"),
                    detail: format!("column state: unknown job state {s:?}"),
                })?;
                m.insert(state, n.max(0) as u64);
            }
            Ok(m)
        })
    }

    fn insert_session(&self, s: &SessionRecord) -> StoreResult<()> {
        let (body, metrics) = (to_json(&s.body)?, to_json(&s.initial_metrics)?);
        let (next_cut, reason) = (opt_json(s.next_cut.as_ref())?, opt_json(s.reason.as_ref())?);
        let (belief, truth) = (opt_json(s.belief.as_ref())?, opt_json(s.truth.as_ref())?);
        self.write(|c| {
            c.prepare_cached(&format!(
                "INSERT INTO sessions ({SESSION_COLS}) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17)"
            ))?
            .execute(params![
                s.id.to_string(),
                body,
                ts(s.created_at),
                ts(s.updated_at),
                int(s.cuts_done, "cuts_done")?,
                s.initial_cost,
                metrics,
                truth,
                next_cut,
                reason,
                s.predicted_cost,
                int(s.work, "work")?,
                int(s.rounds, "rounds")?,
                belief,
                s.submitted_by,
                opt_cuts(&s.next_cuts)?,
                opt_cuts(&s.plan)?
            ])?;
            Ok(())
        })
    }

    fn session(&self, id: Uuid) -> StoreResult<Option<SessionRecord>> {
        self.read(|c| {
            c.prepare_cached(&format!(
                "SELECT {SESSION_COLS} FROM sessions WHERE id = ?1"
            ))?
            .query_row([id.to_string()], rows::session)
            .optional()?
            .map(SessionRow::decode)
            .transpose()
        })
    }

    fn session_steps(&self, id: Uuid) -> StoreResult<Vec<StepRecord>> {
        self.read(|c| {
            let mut st = c.prepare_cached(&format!(
                "SELECT {STEP_COLS} FROM session_steps WHERE session_id = ?1 ORDER BY step"
            ))?;
            let rows = st.query_map([id.to_string()], rows::step)?;
            rows.map(|r| r.map_err(StoreError::from).and_then(|r| r.decode(id)))
                .collect()
        })
    }

    fn record_step(&self, id: Uuid, expected: usize, n: &NewStep) -> StoreResult<bool> {
        let (s, st) = (&n.step, &n.state);
        if st.cuts_done != s.step {
            return Err(StoreError::Backend(format!(
                "step {} of session {id} leaves {} cuts done",
                s.step, st.cuts_done
            )));
        }
        let (cut, observed) = (to_json(&s.cut)?, to_json(&s.observed)?);
        let metrics = to_json(&s.metrics)?;
        let (step_next, step_reason) =
            (opt_json(s.next_cut.as_ref())?, opt_json(s.reason.as_ref())?);
        let (next_cut, reason) = (
            opt_json(st.next_cut.as_ref())?,
            opt_json(st.reason.as_ref())?,
        );
        let (belief, truth) = (to_json(&st.belief)?, opt_json(n.truth.as_ref())?);
        let estimate = opt_json(s.estimate.as_ref())?;
        self.write(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let updated = tx
                .prepare_cached(
                    "UPDATE sessions SET cuts_done = ?3, updated_at = ?4, \
                     truth = COALESCE(?5, truth), next_cut = ?6, reason = ?7, \
                     predicted_cost = ?8, work = ?9, rounds = ?10, belief = ?11, next_cuts = ?12, \
                     plan = ?13 \
                     WHERE id = ?1 AND cuts_done = ?2 AND reason IS NULL",
                )?
                .execute(params![
                    id.to_string(),
                    int(expected, "cuts_done")?,
                    int(st.cuts_done, "cuts_done")?,
                    ts(s.at),
                    truth,
                    next_cut,
                    reason,
                    st.predicted_cost,
                    int(st.work, "work")?,
                    int(st.rounds, "rounds")?,
                    belief,
                    opt_cuts(&st.next_cuts)?,
                    opt_cuts(&st.plan)?
                ])?;
            if updated != 1 {
                return Ok(false);
            }
            tx.prepare_cached(&format!(
                "INSERT INTO session_steps (session_id, {STEP_COLS}) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)"
            ))?
            .execute(params![
                id.to_string(),
                int(s.step, "step")?,
                ts(s.at),
                cut,
                observed,
                metrics,
                step_next,
                step_reason,
                s.predicted_cost,
                int(s.work, "work")?,
                estimate,
                opt_cuts(&s.cuts)?,
                opt_cuts(&s.next_cuts)?,
                opt_json(s.replanned.as_ref())?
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
        self.read(|c| {
            let n: i64 = c.query_row("SELECT COUNT(*) FROM sessions", [], |r| r.get(0))?;
            Ok(n.max(0) as u64)
        })
    }

    fn append_audit(&self, e: &NewAudit) -> StoreResult<()> {
        self.write(|c| {
            c.prepare_cached(
                "INSERT INTO audit (at, actor, client_ip, action, target, status) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            )?
            .execute(params![
                ts(e.at),
                e.actor,
                e.client_ip,
                e.action,
                e.target,
                e.status
            ])?;
            Ok(())
        })
    }

    fn audit_log(&self, limit: usize, after: Option<i64>) -> StoreResult<Vec<AuditEntry>> {
        self.read(|c| {
            let mut st = c.prepare_cached(&format!(
                "SELECT {AUDIT_COLS} FROM audit WHERE seq > ?1 ORDER BY seq LIMIT ?2"
            ))?;
            let rows = st.query_map(
                params![after.unwrap_or(0), int(limit, "limit")?],
                rows::audit,
            )?;
            rows.map(|r| r.map_err(StoreError::from).and_then(AuditRow::decode))
                .collect()
        })
    }

    fn session_steps_page(
        &self,
        id: Uuid,
        after: usize,
        limit: usize,
    ) -> StoreResult<Vec<StepRecord>> {
        self.read(|c| {
            let mut st = c.prepare_cached(&format!(
                "SELECT {STEP_COLS} FROM session_steps WHERE session_id = ?1 AND step > ?2 \
                 ORDER BY step LIMIT ?3"
            ))?;
            let rows = st.query_map(
                params![id.to_string(), int(after, "after")?, int(limit, "limit")?],
                rows::step,
            )?;
            rows.map(|r| r.map_err(StoreError::from).and_then(|r| r.decode(id)))
                .collect()
        })
    }

    fn last_session_step(&self, id: Uuid) -> StoreResult<Option<StepRecord>> {
        self.read(|c| {
            c.prepare_cached(&format!(
                "SELECT {STEP_COLS} FROM session_steps WHERE session_id = ?1 \
                 ORDER BY step DESC LIMIT 1"
            ))?
            .query_row([id.to_string()], rows::step)
            .optional()?
            .map(|r| r.decode(id))
            .transpose()
        })
    }

    fn session_step_count(&self, id: Uuid) -> StoreResult<usize> {
        self.read(|c| {
            let n: i64 = c
                .prepare_cached("SELECT COUNT(*) FROM session_steps WHERE session_id = ?1")?
                .query_row([id.to_string()], |r| r.get(0))?;
            Ok(n.max(0) as usize)
        })
    }

    fn delete_expired(&self, cutoff: DateTime<Utc>) -> StoreResult<Expired> {
        let cutoff = ts(cutoff);
        self.write(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let jobs = tx.execute(
                "DELETE FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') \
                 AND finished_at IS NOT NULL AND finished_at < ?1",
                [&cutoff],
            )?;
            let ids: Vec<String> = tx
                .prepare("DELETE FROM sessions WHERE updated_at < ?1 RETURNING id")?
                .query_map([&cutoff], |r| r.get(0))?
                .collect::<Result<_, _>>()?;
            {
                let mut del = tx.prepare("DELETE FROM session_steps WHERE session_id = ?1")?;
                for id in &ids {
                    del.execute([id])?;
                }
            }
            tx.commit()?;
            if jobs + ids.len() > 0 {
                compact(c)?;
            }
            Ok(Expired {
                jobs,
                sessions: ids.len(),
            })
        })
    }

    fn ping(&self) -> StoreResult<()> {
        self.read(|c| {
            c.query_row("SELECT 1", [], |r| r.get::<_, i64>(0))?;
            Ok(())
        })
    }

    fn backend(&self) -> Backend {
        Backend::Sqlite
    }
}
