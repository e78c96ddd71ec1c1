//! The shared store: PostgreSQL, for N instances behind a load balancer (the River / Oban
//! shape: the queue is a table, the claim `FOR UPDATE SKIP LOCKED`).
//!
//! The driver is the synchronous `postgres` crate behind an r2d2 pool (the [`Store`] trait
//! is synchronous). The schema is versioned by the `ablation_schema` table and brought up
//! to date at start-up by the numbered migrations in `migrations/postgres/`, in one
//! transaction under a transaction-level advisory lock, so that instances starting at once
//! migrate one after the other.
//!
//! Every transition is one guarded statement (`WHERE state = 'running' AND owner = $2`), so
//! a stale owner's late write matches no row. Timestamps are written with millisecond
//! precision, as SQLite's text holds them, so that both backends give the same records.

mod rows;

use std::collections::HashMap;
use std::time::Duration;

use chrono::{DateTime, SubsecRound, Utc};
use postgres::error::SqlState;
use postgres::{GenericClient, NoTls};
use r2d2::{Pool, PooledConnection};
use r2d2_postgres::PostgresConnectionManager;
use uuid::Uuid;

use super::rows::{opt_cuts, opt_json, to_json, JobRow, SessionRow};
use super::{
    AuditEntry, Backend, Expired, Finish, JobRecord, JobState, Lease, NewAudit, NewJob, NewStep,
    ProgressSnapshot, Recovered, Renewal, SessionRecord, StepRecord, Store, StoreError,
    StoreResult, Submitted,
};

/// The migrations in order; `ablation_schema` holds the versions applied.
const MIGRATIONS: [&str; 5] = [
    include_str!("../migrations/postgres/0001_initial.sql"),
    include_str!("../migrations/postgres/0002_access_keys_audit.sql"),
    include_str!("../migrations/postgres/0003_adaptive_step_estimate.sql"),
    include_str!("../migrations/postgres/0004_fb3d_observe_batches.sql"),
    include_str!("../migrations/postgres/0005_plan_repair.sql"),
];

/// The schema version this code writes.
const SCHEMA_VERSION: i32 = MIGRATIONS.len() as i32;

/// The advisory lock the migration holds ("ablation" in ASCII).
const MIGRATION_LOCK: i64 = 0x61_62_6c_61_74_69_6f_6e;

const JOB_COLS: &str = "id, seq, state, body, idempotency_key, created_at, started_at, \
                        finished_at, progress, error, cancel_requested, attempts, owner, \
                        lease_until, submitted_by";
const SESSION_COLS: &str = "id, body, created_at, updated_at, cuts_done, initial_cost, \
                            initial_metrics, truth, next_cut, reason, predicted_cost, work, \
                            rounds, belief, submitted_by, next_cuts, plan";
const AUDIT_COLS: &str = "seq, at, actor, client_ip, action, target, status";
/// The advisory lock key that serialises audit appends (ASCII "audit" in the low bytes).
const AUDIT_LOCK: i64 = 0x61_75_64_69_74;
const STEP_COLS: &str =
    "step, at, cut, observed, metrics, next_cut, reason, predicted_cost, work, estimate, \
     cuts, next_cuts, replanned";

type Manager = PostgresConnectionManager<NoTls>;

/// A pool of connections to one PostgreSQL database.
pub struct PostgresStore {
    /// Taken in `drop`: the driver's connections own small runtimes, which must not be
    /// dropped on an async thread.
    pool: Option<Pool<Manager>>,
}

/// The store's error for a driver error, with the server's message when there is one.
pub(super) fn pg(e: postgres::Error) -> StoreError {
    match e.as_db_error() {
        Some(db) => {
            StoreError::Backend(format!("postgres: {}: {}", db.code().code(), db.message()))
        }
        None => StoreError::Backend(format!("postgres: {e}")),
    }
}

fn is_unique_violation(e: &postgres::Error) -> bool {
    e.code() == Some(&SqlState::UNIQUE_VIOLATION)
}

/// Millisecond precision, as the API and SQLite write times.
fn ms(t: DateTime<Utc>) -> DateTime<Utc> {
    t.trunc_subsecs(3)
}

fn int(v: impl TryInto<i64>, what: &str) -> StoreResult<i64> {
    v.try_into()
        .map_err(|_| StoreError::Backend(format!("{what} does not fit a 64-bit integer")))
}

impl PostgresStore {
    /// Connects to `url` (`postgres://user@host:port/db`) with at most `pool_size`
    /// connections and migrates the database to [`SCHEMA_VERSION`].
    pub fn connect(url: &str, pool_size: u32) -> StoreResult<PostgresStore> {
        let config: postgres::Config = url
            .parse()
            .map_err(|e| StoreError::Backend(format!("the database URL does not parse: {e}")))?;
        let manager = PostgresConnectionManager::new(config, NoTls);
        let pool = Pool::builder()
            .max_size(pool_size.max(2))
            .min_idle(Some(2))
            .connection_timeout(Duration::from_secs(10))
            .build(manager)
            .map_err(|e| StoreError::Backend(format!("connecting to PostgreSQL: {e}")))?;
        let store = PostgresStore { pool: Some(pool) };
        migrate(&mut *store.conn()?)?;
        Ok(store)
    }

    fn conn(&self) -> StoreResult<PooledConnection<Manager>> {
        let pool = self
            .pool
            .as_ref()
            .ok_or_else(|| StoreError::Backend("the store is closed".into()))?;
        pool.get()
            .map_err(|e| StoreError::Backend(format!("no PostgreSQL connection: {e}")))
    }
}

impl Drop for PostgresStore {
    fn drop(&mut self) {
        if let Some(pool) = self.pool.take() {
            let _ = std::thread::spawn(move || drop(pool)).join();
        }
    }
}

/// Applies the migrations not yet recorded, in one transaction under the advisory lock.
fn migrate(c: &mut postgres::Client) -> StoreResult<()> {
    let mut tx = c.transaction().map_err(pg)?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])
        .map_err(pg)?;
    tx.batch_execute(
        "CREATE TABLE IF NOT EXISTS ablation_schema (
             version INTEGER PRIMARY KEY,
             applied_at TIMESTAMPTZ NOT NULL DEFAULT now()
         )",
    )
    .map_err(pg)?;
    let version: i32 = tx
        .query_one("SELECT COALESCE(MAX(version), 0) FROM ablation_schema", &[])
        .map_err(pg)?
        .get(0);
    if version > SCHEMA_VERSION {
        return Err(StoreError::Conflict(format!(
            "the database has schema version {version}, written by a newer release; this one \
             knows versions up to {SCHEMA_VERSION}"
        )));
    }
    for (i, sql) in MIGRATIONS.iter().enumerate().skip(version as usize) {
        let v = i as i32 + 1;
        tx.batch_execute(sql)
            .map_err(|e| StoreError::Backend(format!("migration {v}: {}", pg(e))))?;
        tx.execute("INSERT INTO ablation_schema (version) VALUES ($1)", &[&v])
            .map_err(pg)?;
    }
    tx.commit().map_err(pg)?;
    if version < SCHEMA_VERSION {
        tracing::info!(from = version, to = SCHEMA_VERSION, "store schema migrated");
    }
    Ok(())
}

fn job_by(c: &mut impl GenericClient, column: &str, key: &str) -> StoreResult<Option<JobRow>> {
    c.query_opt(
        &format!("SELECT {JOB_COLS} FROM jobs WHERE {column} = $1"),
        &[&key],
    )
    .map_err(pg)?
    .map(|r| rows::job(&r))
    .transpose()
}

/// What an earlier job with the same idempotency key means for this submission.
fn replay(earlier: JobRow, body: &str) -> StoreResult<Submitted> {
    // Compared as canonical text: a parse and re-encode could move a float.
    let same = earlier.body == body;
    let e = earlier.decode()?;
    Ok(if same {
        Submitted::Replayed(e)
    } else {
        Submitted::KeyConflict
    })
}

fn uuids(rows: Vec<postgres::Row>) -> StoreResult<Vec<Uuid>> {
    rows.iter()
        .map(|r| {
            let id: String = r.try_get(0).map_err(pg)?;
            Uuid::parse_str(&id).map_err(|e| StoreError::Corrupt {
                what: format!("job {id}"),
                detail: format!("column id: {e}"),
            })
        })
        .collect()
}

impl Store for PostgresStore {
    fn submit_job(&self, job: NewJob, capacity: usize) -> StoreResult<Submitted> {
        let body = to_json(&job.body)?;
        let mut c = self.conn()?;
        if let Some(key) = &job.idempotency_key {
            if let Some(e) = job_by(&mut *c, "idempotency_key", key)? {
                return replay(e, &body);
            }
        }
        // The bound is checked outside a lock: instances submitting at once may overfill
        // it by a few jobs, never by more than one each.
        let queued: i64 = c
            .query_one("SELECT COUNT(*) FROM jobs WHERE state = 'queued'", &[])
            .map_err(pg)?
            .get(0);
        if queued >= int(capacity, "capacity")? {
            return Ok(Submitted::QueueFull);
        }
        let inserted = c.query_opt(
            &format!(
                "INSERT INTO jobs (id, state, body, idempotency_key, created_at, submitted_by) \
                 VALUES ($1, 'queued', $2, $3, $4, $5) RETURNING {JOB_COLS}"
            ),
            &[
                &job.id.to_string(),
                &body,
                &job.idempotency_key,
                &ms(job.created_at),
                &job.submitted_by,
            ],
        );
        match inserted {
            Ok(Some(row)) => Ok(Submitted::Created(rows::job(&row)?.decode()?)),
            Ok(None) => Err(StoreError::Backend(format!(
                "job {} vanished after its insert",
                job.id
            ))),
            // Another instance inserted the same key in between: that job decides.
            Err(e) if is_unique_violation(&e) && job.idempotency_key.is_some() => {
                let key = job.idempotency_key.as_deref().unwrap_or_default();
                match job_by(&mut *c, "idempotency_key", key)? {
                    Some(e) => replay(e, &body),
                    None => Err(StoreError::Backend(format!(
                        "idempotency key {key:?} conflicted but no job holds it"
                    ))),
                }
            }
            Err(e) => Err(pg(e)),
        }
    }

    fn job(&self, id: Uuid) -> StoreResult<Option<JobRecord>> {
        job_by(&mut *self.conn()?, "id", &id.to_string())?
            .map(JobRow::decode)
            .transpose()
    }

    fn jobs(&self, ids: &[Uuid]) -> StoreResult<Vec<JobRecord>> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<String> = ids.iter().map(Uuid::to_string).collect();
        self.conn()?
            .query(
                &format!("SELECT {JOB_COLS} FROM jobs WHERE id = ANY($1)"),
                &[&ids],
            )
            .map_err(pg)?
            .iter()
            .map(|r| rows::job(r)?.decode())
            .collect()
    }

    fn job_result(&self, id: Uuid) -> StoreResult<Option<String>> {
        Ok(self
            .conn()?
            .query_opt("SELECT result FROM jobs WHERE id = $1", &[&id.to_string()])
            .map_err(pg)?
            .and_then(|r| r.get::<_, Option<String>>(0)))
    }

    fn list_jobs(
        &self,
        state: Option<JobState>,
        limit: usize,
        before: Option<i64>,
    ) -> StoreResult<Vec<JobRecord>> {
        self.conn()?
            .query(
                &format!(
                    "SELECT {JOB_COLS} FROM jobs WHERE ($1::text IS NULL OR state = $1) \
                     AND seq < $2 ORDER BY seq DESC LIMIT $3"
                ),
                &[
                    &state.map(JobState::as_str),
                    &before.unwrap_or(i64::MAX),
                    &int(limit, "limit")?,
                ],
            )
            .map_err(pg)?
            .iter()
            .map(|r| rows::job(r)?.decode())
            .collect()
    }

    fn claim_next_job(&self, lease: Lease, now: DateTime<Utc>) -> StoreResult<Option<JobRecord>> {
        let mut c = self.conn()?;
        let mut tx = c.transaction().map_err(pg)?;
        let row = tx
            .query_opt(
                &format!(
                    "UPDATE jobs SET state = 'running', started_at = $1, progress = NULL, \
                     attempts = attempts + 1, owner = $2, lease_until = $3 \
                     WHERE seq = (SELECT seq FROM jobs WHERE state = 'queued' ORDER BY seq \
                                  LIMIT 1 FOR UPDATE SKIP LOCKED) \
                     RETURNING {JOB_COLS}"
                ),
                &[&ms(now), &lease.owner.to_string(), &ms(lease.until)],
            )
            .map_err(pg)?;
        let Some(row) = row else {
            return Ok(None);
        };
        let row = rows::job(&row)?;
        let seq = row.seq;
        match row.decode() {
            Ok(rec) => {
                tx.commit().map_err(pg)?;
                Ok(Some(rec))
            }
            Err(e) => {
                tx.execute(
                    "UPDATE jobs SET state = 'failed', finished_at = $2, error = $3, \
                     owner = NULL, lease_until = NULL WHERE seq = $1",
                    &[&seq, &ms(now), &e.to_string()],
                )
                .map_err(pg)?;
                tx.commit().map_err(pg)?;
                Err(e)
            }
        }
    }

    fn update_progress(
        &self,
        id: Uuid,
        lease: Lease,
        p: &ProgressSnapshot,
    ) -> StoreResult<Renewal> {
        let progress = to_json(p)?;
        let row = self
            .conn()?
            .query_opt(
                "UPDATE jobs SET progress = $3, lease_until = $4 \
                 WHERE id = $1 AND state = 'running' AND owner = $2 \
                 RETURNING cancel_requested",
                &[
                    &id.to_string(),
                    &lease.owner.to_string(),
                    &progress,
                    &ms(lease.until),
                ],
            )
            .map_err(pg)?;
        Ok(match row {
            Some(r) => Renewal::Held {
                cancel_requested: r.try_get(0).map_err(pg)?,
            },
            None => Renewal::Lost,
        })
    }

    fn renew_leases(&self, lease: Lease) -> StoreResult<usize> {
        let n = self
            .conn()?
            .execute(
                "UPDATE jobs SET lease_until = $2 WHERE state = 'running' AND owner = $1",
                &[&lease.owner.to_string(), &ms(lease.until)],
            )
            .map_err(pg)?;
        Ok(n as usize)
    }

    fn finish_job(&self, id: Uuid, owner: Uuid, f: &Finish) -> StoreResult<bool> {
        let progress = opt_json(f.progress.as_ref())?;
        let n = self
            .conn()?
            .execute(
                "UPDATE jobs SET state = $3, result = $4, error = $5, progress = $6, \
                 finished_at = $7, owner = NULL, lease_until = NULL \
                 WHERE id = $1 AND state = 'running' AND owner = $2",
                &[
                    &id.to_string(),
                    &owner.to_string(),
                    &f.state.as_str(),
                    &f.result,
                    &f.error,
                    &progress,
                    &ms(f.finished_at),
                ],
            )
            .map_err(pg)?;
        Ok(n == 1)
    }

    fn release_job(&self, id: Uuid, owner: Uuid) -> StoreResult<bool> {
        let n = self
            .conn()?
            .execute(
                "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                 attempts = GREATEST(attempts - 1, 0), owner = NULL, lease_until = NULL \
                 WHERE id = $1 AND state = 'running' AND owner = $2",
                &[&id.to_string(), &owner.to_string()],
            )
            .map_err(pg)?;
        Ok(n == 1)
    }

    fn release_all(&self, owner: Uuid) -> StoreResult<usize> {
        let n = self
            .conn()?
            .execute(
                "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                 attempts = GREATEST(attempts - 1, 0), owner = NULL, lease_until = NULL \
                 WHERE state = 'running' AND owner = $1",
                &[&owner.to_string()],
            )
            .map_err(pg)?;
        Ok(n as usize)
    }

    fn cancel_queued(
        &self,
        id: Uuid,
        result: Option<&str>,
        error: Option<&str>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool> {
        let n = self
            .conn()?
            .execute(
                "UPDATE jobs SET state = 'cancelled', result = $2, error = $3, \
                 finished_at = $4, cancel_requested = TRUE WHERE id = $1 AND state = 'queued'",
                &[&id.to_string(), &result, &error, &ms(now)],
            )
            .map_err(pg)?;
        Ok(n == 1)
    }

    fn request_cancel(&self, id: Uuid) -> StoreResult<bool> {
        let n = self
            .conn()?
            .execute(
                "UPDATE jobs SET cancel_requested = TRUE WHERE id = $1 AND state = 'running'",
                &[&id.to_string()],
            )
            .map_err(pg)?;
        Ok(n == 1)
    }

    fn cancel_requests(&self, owner: Uuid) -> StoreResult<Vec<Uuid>> {
        let rows = self
            .conn()?
            .query(
                "SELECT id FROM jobs WHERE state = 'running' AND owner = $1 \
                 AND cancel_requested",
                &[&owner.to_string()],
            )
            .map_err(pg)?;
        uuids(rows)
    }

    fn recover_expired(&self, max_attempts: u32, now: DateTime<Utc>) -> StoreResult<Recovered> {
        const EXPIRED: &str = "state = 'running' AND (lease_until IS NULL OR lease_until < $1)";
        let max = i32::try_from(max_attempts).unwrap_or(i32::MAX);
        let mut c = self.conn()?;
        let mut tx = c.transaction().map_err(pg)?;
        let failed = tx
            .execute(
                &format!(
                    "UPDATE jobs SET state = 'failed', finished_at = $1, error = $3, \
                     owner = NULL, lease_until = NULL WHERE {EXPIRED} AND attempts >= $2"
                ),
                &[
                    &ms(now),
                    &max,
                    &format!(
                        "the server stopped during each of {max_attempts} attempts to run this job"
                    ),
                ],
            )
            .map_err(pg)?;
        let requeued = tx
            .execute(
                &format!(
                    "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                     owner = NULL, lease_until = NULL WHERE {EXPIRED}"
                ),
                &[&ms(now)],
            )
            .map_err(pg)?;
        tx.commit().map_err(pg)?;
        Ok(Recovered {
            requeued: requeued as usize,
            failed: failed as usize,
        })
    }

    fn job_counts(&self) -> StoreResult<HashMap<JobState, u64>> {
        let rows = self
            .conn()?
            .query("SELECT state, COUNT(*) FROM jobs GROUP BY state", &[])
            .map_err(pg)?;
        let mut m = HashMap::new();
        for r in rows {
            let (s, n): (String, i64) = (r.try_get(0).map_err(pg)?, r.try_get(1).map_err(pg)?);
            let state = JobState::parse(&s).ok_or_else(|| StoreError::Corrupt {
                what: format!("{n} job(s)"),
                detail: format!("column state: unknown job state {s:?}"),
            })?;
            m.insert(state, n.max(0) as u64);
        }
        Ok(m)
    }

    fn insert_session(&self, s: &SessionRecord) -> StoreResult<()> {
        let (body, metrics) = (to_json(&s.body)?, to_json(&s.initial_metrics)?);
        let (next_cut, reason) = (opt_json(s.next_cut.as_ref())?, opt_json(s.reason.as_ref())?);
        let (belief, truth) = (opt_json(s.belief.as_ref())?, opt_json(s.truth.as_ref())?);
        self.conn()?
            .execute(
                &format!(
                    "INSERT INTO sessions ({SESSION_COLS}) \
                     VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17)"
                ),
                &[
                    &s.id.to_string(),
                    &body,
                    &ms(s.created_at),
                    &ms(s.updated_at),
                    &int(s.cuts_done, "cuts_done")?,
                    &s.initial_cost,
                    &metrics,
                    &truth,
                    &next_cut,
                    &reason,
                    &s.predicted_cost,
                    &int(s.work, "work")?,
                    &int(s.rounds, "rounds")?,
                    &belief,
                    &s.submitted_by,
                    &opt_cuts(&s.next_cuts)?,
                    &opt_cuts(&s.plan)?,
                ],
            )
            .map_err(pg)?;
        Ok(())
    }

    fn session(&self, id: Uuid) -> StoreResult<Option<SessionRecord>> {
        self.conn()?
            .query_opt(
                &format!("SELECT {SESSION_COLS} FROM sessions WHERE id = $1"),
                &[&id.to_string()],
            )
            .map_err(pg)?
            .map(|r| rows::session(&r).and_then(SessionRow::decode))
            .transpose()
    }

    fn session_steps(&self, id: Uuid) -> StoreResult<Vec<StepRecord>> {
        self.conn()?
            .query(
                &format!(
                    "SELECT {STEP_COLS} FROM session_steps WHERE session_id = $1 ORDER BY step"
                ),
                &[&id.to_string()],
            )
            .map_err(pg)?
            .iter()
            .map(|r| rows::step(r)?.decode(id))
            .collect()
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
        let mut c = self.conn()?;
        let mut tx = c.transaction().map_err(pg)?;
        // The row lock makes a concurrent step on another instance wait, then see the new
        // cut count and match nothing.
        let updated = tx
            .execute(
                "UPDATE sessions SET cuts_done = $3, updated_at = $4, \
                 truth = COALESCE($5, truth), next_cut = $6, reason = $7, \
                 predicted_cost = $8, work = $9, rounds = $10, belief = $11, next_cuts = $12, \
                 plan = $13 \
                 WHERE id = $1 AND cuts_done = $2 AND reason IS NULL",
                &[
                    &id.to_string(),
                    &int(expected, "cuts_done")?,
                    &int(st.cuts_done, "cuts_done")?,
                    &ms(s.at),
                    &truth,
                    &next_cut,
                    &reason,
                    &st.predicted_cost,
                    &int(st.work, "work")?,
                    &int(st.rounds, "rounds")?,
                    &belief,
                    &opt_cuts(&st.next_cuts)?,
                    &opt_cuts(&st.plan)?,
                ],
            )
            .map_err(pg)?;
        if updated != 1 {
            return Ok(false);
        }
        tx.execute(
            &format!(
                "INSERT INTO session_steps (session_id, {STEP_COLS}) \
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14)"
            ),
            &[
                &id.to_string(),
                &int(s.step, "step")?,
                &ms(s.at),
                &cut,
                &observed,
                &metrics,
                &step_next,
                &step_reason,
                &s.predicted_cost,
                &int(s.work, "work")?,
                &estimate,
                &opt_cuts(&s.cuts)?,
                &opt_cuts(&s.next_cuts)?,
                &opt_json(s.replanned.as_ref())?,
            ],
        )
        .map_err(pg)?;
        tx.commit().map_err(pg)?;
        Ok(true)
    }

    fn delete_session(&self, id: Uuid) -> StoreResult<bool> {
        let mut c = self.conn()?;
        let mut tx = c.transaction().map_err(pg)?;
        tx.execute(
            "DELETE FROM session_steps WHERE session_id = $1",
            &[&id.to_string()],
        )
        .map_err(pg)?;
        let n = tx
            .execute("DELETE FROM sessions WHERE id = $1", &[&id.to_string()])
            .map_err(pg)?;
        tx.commit().map_err(pg)?;
        Ok(n == 1)
    }

    fn session_steps_page(
        &self,
        id: Uuid,
        after: usize,
        limit: usize,
    ) -> StoreResult<Vec<StepRecord>> {
        let (after, limit) = (int(after, "after")?, int(limit, "limit")?);
        self.conn()?
            .query(
                &format!(
                    "SELECT {STEP_COLS} FROM session_steps WHERE session_id = $1 AND step > $2 \
                     ORDER BY step LIMIT $3"
                ),
                &[&id.to_string(), &after, &limit],
            )
            .map_err(pg)?
            .iter()
            .map(|r| rows::step(r)?.decode(id))
            .collect()
    }

    fn last_session_step(&self, id: Uuid) -> StoreResult<Option<StepRecord>> {
        self.conn()?
            .query_opt(
                &format!(
                    "SELECT {STEP_COLS} FROM session_steps WHERE session_id = $1 \
                     ORDER BY step DESC LIMIT 1"
                ),
                &[&id.to_string()],
            )
            .map_err(pg)?
            .map(|r| rows::step(&r)?.decode(id))
            .transpose()
    }

    fn session_step_count(&self, id: Uuid) -> StoreResult<usize> {
        let n: i64 = self
            .conn()?
            .query_one(
                "SELECT COUNT(*) FROM session_steps WHERE session_id = $1",
                &[&id.to_string()],
            )
            .map_err(pg)?
            .get(0);
        Ok(n.max(0) as usize)
    }

    fn delete_expired(&self, cutoff: DateTime<Utc>) -> StoreResult<Expired> {
        let cutoff = ms(cutoff);
        let mut c = self.conn()?;
        let mut tx = c.transaction().map_err(pg)?;
        let jobs = tx
            .execute(
                "DELETE FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') \
                 AND finished_at IS NOT NULL AND finished_at < $1",
                &[&cutoff],
            )
            .map_err(pg)?;
        // The session rows first: a step being recorded waits on the row lock, then finds
        // the session gone and records nothing.
        let ids: Vec<String> = tx
            .query(
                "DELETE FROM sessions WHERE updated_at < $1 RETURNING id",
                &[&cutoff],
            )
            .map_err(pg)?
            .iter()
            .map(|r| r.get(0))
            .collect();
        tx.execute(
            "DELETE FROM session_steps WHERE session_id = ANY($1)",
            &[&ids],
        )
        .map_err(pg)?;
        tx.commit().map_err(pg)?;
        Ok(Expired {
            jobs: jobs as usize,
            sessions: ids.len(),
        })
    }

    fn session_count(&self) -> StoreResult<u64> {
        let n: i64 = self
            .conn()?
            .query_one("SELECT COUNT(*) FROM sessions", &[])
            .map_err(pg)?
            .get(0);
        Ok(n.max(0) as u64)
    }

    /// Appends under a transaction-scoped advisory lock, so that `seq` order is commit order:
    /// without it an insert that drew seq 10 could commit after one that drew 11, and a reader
    /// paging `after = 11` would never see 10.
    fn append_audit(&self, e: &NewAudit) -> StoreResult<()> {
        let mut c = self.conn()?;
        let mut tx = c.transaction().map_err(pg)?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&AUDIT_LOCK])
            .map_err(pg)?;
        tx.execute(
            "INSERT INTO audit (at, actor, client_ip, action, target, status) \
                 VALUES ($1, $2, $3, $4, $5, $6)",
            &[
                &ms(e.at),
                &e.actor,
                &e.client_ip,
                &e.action,
                &e.target,
                &i32::from(e.status),
            ],
        )
        .map_err(pg)?;
        tx.commit().map_err(pg)?;
        Ok(())
    }

    fn audit_log(&self, limit: usize, after: Option<i64>) -> StoreResult<Vec<AuditEntry>> {
        self.conn()?
            .query(
                &format!("SELECT {AUDIT_COLS} FROM audit WHERE seq > $1 ORDER BY seq LIMIT $2"),
                &[&after.unwrap_or(0), &int(limit, "limit")?],
            )
            .map_err(pg)?
            .iter()
            .map(|r| rows::audit(r)?.decode())
            .collect()
    }

    fn ping(&self) -> StoreResult<()> {
        self.conn()?.simple_query("SELECT 1").map_err(pg)?;
        Ok(())
    }

    fn backend(&self) -> Backend {
        Backend::Postgres
    }
}
