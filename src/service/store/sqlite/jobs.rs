//! The job queue on SQLite: every transition one statement on the single writer (the
//! claim needs no `SKIP LOCKED`: one process owns the file).

use std::collections::HashMap;

use chrono::{DateTime, Utc};
use rusqlite::{params, Connection, TransactionBehavior};
use uuid::Uuid;

use super::{all, first, SqliteStore};
use crate::service::store::rows::{int, job_count, job_id, opt_json, to_json, JobRow, JOB_COLS};
use crate::service::store::{
    ts, Finish, JobQueue, JobReads, JobRecord, JobState, Lease, NewJob, ProgressSnapshot,
    Recovered, Renewal, StoreError, StoreResult, Submitted,
};

fn job_row(c: &Connection, column: &str, key: &str) -> StoreResult<Option<JobRow>> {
    first(
        &mut c.prepare_cached(&format!("SELECT {JOB_COLS} FROM jobs WHERE {column} = ?1"))?,
        [key],
        |r| JobRow::read(r),
    )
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

const RELEASE: &str = "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                       attempts = MAX(attempts - 1, 0), owner = NULL, lease_until = NULL \
                       WHERE state = 'running' AND owner = ?1";

impl JobQueue for SqliteStore {
    fn submit_job(&self, job: NewJob, capacity: usize) -> StoreResult<Submitted> {
        let body = to_json(&job.body)?;
        self.write(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            if let Some(key) = &job.idempotency_key {
                if let Some(e) = job_row(&tx, "idempotency_key", key)? {
                    return replay(e, &body);
                }
            }
            let queued: i64 = tx
                .prepare_cached("SELECT COUNT(*) FROM jobs WHERE state = 'queued'")?
                .query_row([], |r| r.get(0))?;
            if queued >= int(capacity, "capacity")? {
                return Ok(Submitted::QueueFull);
            }
            let row = first(
                &mut tx.prepare_cached(&format!(
                    "INSERT INTO jobs (id, state, body, idempotency_key, created_at, \
                     submitted_by) VALUES (?1, 'queued', ?2, ?3, ?4, ?5) RETURNING {JOB_COLS}"
                ))?,
                params![
                    job.id.to_string(),
                    body,
                    job.idempotency_key,
                    ts(job.created_at),
                    job.submitted_by
                ],
                |r| JobRow::read(r),
            )?
            .ok_or_else(|| {
                StoreError::Backend(format!("job {} vanished after its insert", job.id))
            })?;
            let rec = row.decode()?;
            tx.commit()?;
            Ok(Submitted::Created(rec))
        })
    }

    fn claim_next_job(&self, lease: Lease, now: DateTime<Utc>) -> StoreResult<Option<JobRecord>> {
        self.write(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let row = first(
                &mut tx.prepare_cached(&format!(
                    "UPDATE jobs SET state = 'running', started_at = ?1, progress = NULL, \
                     attempts = attempts + 1, owner = ?2, lease_until = ?3 \
                     WHERE seq = (SELECT seq FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1) \
                     RETURNING {JOB_COLS}"
                ))?,
                params![ts(now), lease.owner.to_string(), ts(lease.until)],
                |r| JobRow::read(r),
            )?;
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
            let cancel = first(
                &mut c.prepare_cached(
                    "UPDATE jobs SET progress = ?3, lease_until = ?4 \
                     WHERE id = ?1 AND state = 'running' AND owner = ?2 \
                     RETURNING cancel_requested",
                )?,
                params![
                    id.to_string(),
                    lease.owner.to_string(),
                    progress,
                    ts(lease.until)
                ],
                |r| Ok(r.get::<_, i64>(0)?),
            )?;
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
            // The deliveries owed commit with the end, or neither does.
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
            let finished =
                tx.prepare_cached(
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
                ])? == 1;
            if finished {
                super::outbox::insert(&tx, id, &f.deliveries, f.finished_at)?;
            }
            tx.commit()?;
            Ok(finished)
        })
    }

    fn release_job(&self, id: Uuid, owner: Uuid) -> StoreResult<bool> {
        self.write(|c| {
            Ok(c.prepare_cached(&format!("{RELEASE} AND id = ?2"))?
                .execute([owner.to_string(), id.to_string()])?
                == 1)
        })
    }

    fn release_all(&self, owner: Uuid) -> StoreResult<usize> {
        self.write(|c| Ok(c.prepare_cached(RELEASE)?.execute([owner.to_string()])?))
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
            all(
                &mut c.prepare_cached(
                    "SELECT id FROM jobs WHERE state = 'running' AND owner = ?1 \
                     AND cancel_requested = 1",
                )?,
                [owner.to_string()],
                |r| job_id(&r.get::<_, String>(0)?),
            )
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

    fn delete_finished_jobs(&self, cutoff: DateTime<Utc>) -> StoreResult<usize> {
        self.write(|c| {
            Ok(c.execute(
                "DELETE FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') \
                 AND finished_at IS NOT NULL AND finished_at < ?1",
                [ts(cutoff)],
            )?)
        })
    }
}

impl JobReads for SqliteStore {
    fn job(&self, id: Uuid) -> StoreResult<Option<JobRecord>> {
        self.read(|c| {
            job_row(c, "id", &id.to_string())?
                .map(JobRow::decode)
                .transpose()
        })
    }

    fn jobs(&self, ids: &[Uuid]) -> StoreResult<Vec<JobRecord>> {
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            out.extend(self.job(*id)?);
        }
        Ok(out)
    }

    fn job_result(&self, id: Uuid) -> StoreResult<Option<String>> {
        self.read(|c| {
            Ok(first(
                &mut c.prepare_cached("SELECT result FROM jobs WHERE id = ?1")?,
                [id.to_string()],
                |r| Ok(r.get::<_, Option<String>>(0)?),
            )?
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
            all(
                &mut c.prepare_cached(&format!(
                    "SELECT {JOB_COLS} FROM jobs WHERE (?1 IS NULL OR state = ?1) AND seq < ?2 \
                     ORDER BY seq DESC LIMIT ?3"
                ))?,
                params![
                    state.map(JobState::as_str),
                    before.unwrap_or(i64::MAX),
                    int(limit, "limit")?
                ],
                |r| JobRow::read(r)?.decode(),
            )
        })
    }

    fn job_counts(&self) -> StoreResult<HashMap<JobState, u64>> {
        self.read(|c| {
            all(
                &mut c.prepare_cached("SELECT state, COUNT(*) FROM jobs GROUP BY state")?,
                [],
                |r| job_count(&r.get::<_, String>(0)?, r.get(1)?),
            )
            .map(|v| v.into_iter().collect())
        })
    }
}
