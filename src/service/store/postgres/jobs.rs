//! The job queue on PostgreSQL: every transition one guarded statement; those that make
//! work claimable or a job's state new also `pg_notify` in that statement, so the wake-up
//! leaves with the commit and never before it.

use std::collections::HashMap;

use chrono::{DateTime, Utc};
use deadpool_postgres::Object;
use tokio_postgres::Statement;
use uuid::Uuid;

use super::{conn, is_unique_violation, ms, pg, PostgresStore, CHANNEL};
use crate::service::store::rows::{int, job_count, job_id, opt_json, to_json, JobRow, JOB_COLS};
use crate::service::store::{
    EventSink, Finish, JobQueue, JobReads, JobRecord, JobState, Lease, NewJob, ProgressSnapshot,
    Recovered, Renewal, StoreError, StoreResult, Submitted,
};

pub(super) async fn stmt(c: &Object, sql: &str) -> StoreResult<Statement> {
    c.prepare_cached(sql).await.map_err(pg)
}

async fn job_by(c: &Object, column: &str, key: &str) -> StoreResult<Option<JobRow>> {
    let st = stmt(
        c,
        &format!("SELECT {JOB_COLS} FROM jobs WHERE {column} = $1"),
    )
    .await?;
    c.query_opt(&st, &[&key])
        .await
        .map_err(pg)?
        .map(|r| JobRow::read(&r))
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

/// `RETURNING` this to announce that work is claimable (identical notifications of one
/// transaction are delivered once).
fn queued() -> String {
    format!("pg_notify('{CHANNEL}', 'queued')")
}
/// `RETURNING` this to announce a change of the row's job.
fn changed() -> String {
    format!("pg_notify('{CHANNEL}', 'changed:' || id)")
}

const RELEASE: &str = "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                       attempts = GREATEST(attempts - 1, 0), owner = NULL, lease_until = NULL \
                       WHERE state = 'running' AND owner = $1";

impl JobQueue for PostgresStore {
    fn submit_job(&self, job: NewJob, capacity: usize) -> StoreResult<Submitted> {
        let body = to_json(&job.body)?;
        let capacity = int(capacity, "capacity")?;
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            if let Some(key) = &job.idempotency_key {
                if let Some(e) = job_by(&c, "idempotency_key", key).await? {
                    return replay(e, &body);
                }
            }
            // The bound is checked outside a lock: instances submitting at once may
            // overfill it by a few jobs, never by more than one each.
            let st = stmt(&c, "SELECT COUNT(*) FROM jobs WHERE state = 'queued'").await?;
            let queued_now: i64 = c.query_one(&st, &[]).await.map_err(pg)?.get(0);
            if queued_now >= capacity {
                return Ok(Submitted::QueueFull);
            }
            let st = stmt(
                &c,
                &format!(
                    "WITH j AS (INSERT INTO jobs (id, state, body, idempotency_key, created_at, \
                     submitted_by) VALUES ($1, 'queued', $2, $3, $4, $5) RETURNING {JOB_COLS}) \
                     SELECT j.*, {} FROM j",
                    queued()
                ),
            )
            .await?;
            let inserted = c
                .query_opt(
                    &st,
                    &[
                        &job.id.to_string(),
                        &body,
                        &job.idempotency_key,
                        &ms(job.created_at),
                        &job.submitted_by,
                    ],
                )
                .await;
            match inserted {
                Ok(Some(row)) => Ok(Submitted::Created(JobRow::read(&row)?.decode()?)),
                Ok(None) => Err(StoreError::Backend(format!(
                    "job {} vanished after its insert",
                    job.id
                ))),
                // Another instance inserted the same key in between: that job decides.
                Err(e) if is_unique_violation(&e) && job.idempotency_key.is_some() => {
                    let key = job.idempotency_key.as_deref().unwrap_or_default();
                    match job_by(&c, "idempotency_key", key).await? {
                        Some(e) => replay(e, &body),
                        None => Err(StoreError::Backend(format!(
                            "idempotency key {key:?} conflicted but no job holds it"
                        ))),
                    }
                }
                Err(e) => Err(pg(e)),
            }
        })
    }

    fn claim_next_job(&self, lease: Lease, now: DateTime<Utc>) -> StoreResult<Option<JobRecord>> {
        self.run(move |pool| async move {
            let mut c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "UPDATE jobs SET state = 'running', started_at = $1, progress = NULL, \
                     attempts = attempts + 1, owner = $2, lease_until = $3 \
                     WHERE seq = (SELECT seq FROM jobs WHERE state = 'queued' ORDER BY seq \
                                  LIMIT 1 FOR UPDATE SKIP LOCKED) \
                     RETURNING {JOB_COLS}, {}",
                    changed()
                ),
            )
            .await?;
            let tx = c.transaction().await.map_err(pg)?;
            let row = tx
                .query_opt(&st, &[&ms(now), &lease.owner.to_string(), &ms(lease.until)])
                .await
                .map_err(pg)?;
            let Some(row) = row else {
                return Ok(None);
            };
            let row = JobRow::read(&row)?;
            let seq = row.seq;
            match row.decode() {
                Ok(rec) => {
                    tx.commit().await.map_err(pg)?;
                    Ok(Some(rec))
                }
                Err(e) => {
                    tx.execute(
                        "UPDATE jobs SET state = 'failed', finished_at = $2, error = $3, \
                         owner = NULL, lease_until = NULL WHERE seq = $1",
                        &[&seq, &ms(now), &e.to_string()],
                    )
                    .await
                    .map_err(pg)?;
                    tx.commit().await.map_err(pg)?;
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
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                "UPDATE jobs SET progress = $3, lease_until = $4 \
                 WHERE id = $1 AND state = 'running' AND owner = $2 RETURNING cancel_requested",
            )
            .await?;
            let row = c
                .query_opt(
                    &st,
                    &[
                        &id.to_string(),
                        &lease.owner.to_string(),
                        &progress,
                        &ms(lease.until),
                    ],
                )
                .await
                .map_err(pg)?;
            Ok(match row {
                Some(r) => Renewal::Held {
                    cancel_requested: r.try_get(0).map_err(pg)?,
                },
                None => Renewal::Lost,
            })
        })
    }

    fn renew_leases(&self, lease: Lease) -> StoreResult<usize> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                "UPDATE jobs SET lease_until = $2 WHERE state = 'running' AND owner = $1",
            )
            .await?;
            let n = c
                .execute(&st, &[&lease.owner.to_string(), &ms(lease.until)])
                .await
                .map_err(pg)?;
            Ok(n as usize)
        })
    }

    fn finish_job(&self, id: Uuid, owner: Uuid, f: &Finish) -> StoreResult<bool> {
        let progress = opt_json(f.progress.as_ref())?;
        let f = f.clone();
        self.run(move |pool| async move {
            let mut c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "UPDATE jobs SET state = $3, result = $4, error = $5, progress = $6, \
                     finished_at = $7, owner = NULL, lease_until = NULL \
                     WHERE id = $1 AND state = 'running' AND owner = $2 RETURNING {}",
                    changed()
                ),
            )
            .await?;
            // The deliveries owed commit with the end, or neither does.
            let tx = c.transaction().await.map_err(pg)?;
            let n = tx
                .execute(
                    &st,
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
                .await
                .map_err(pg)?;
            if n == 1 {
                super::outbox::insert(&tx, id, &f.deliveries, f.finished_at).await?;
            }
            tx.commit().await.map_err(pg)?;
            Ok(n == 1)
        })
    }

    fn release_job(&self, id: Uuid, owner: Uuid) -> StoreResult<bool> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(&c, &format!("{RELEASE} AND id = $2 RETURNING {}", queued())).await?;
            let n = c
                .execute(&st, &[&owner.to_string(), &id.to_string()])
                .await
                .map_err(pg)?;
            Ok(n == 1)
        })
    }

    fn release_all(&self, owner: Uuid) -> StoreResult<usize> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(&c, &format!("{RELEASE} RETURNING {}", queued())).await?;
            let n = c.execute(&st, &[&owner.to_string()]).await.map_err(pg)?;
            Ok(n as usize)
        })
    }

    fn cancel_queued(
        &self,
        id: Uuid,
        result: Option<&str>,
        error: Option<&str>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool> {
        let (result, error) = (result.map(str::to_string), error.map(str::to_string));
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "UPDATE jobs SET state = 'cancelled', result = $2, error = $3, \
                     finished_at = $4, cancel_requested = TRUE \
                     WHERE id = $1 AND state = 'queued' RETURNING {}",
                    changed()
                ),
            )
            .await?;
            let n = c
                .execute(&st, &[&id.to_string(), &result, &error, &ms(now)])
                .await
                .map_err(pg)?;
            Ok(n == 1)
        })
    }

    fn request_cancel(&self, id: Uuid) -> StoreResult<bool> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "UPDATE jobs SET cancel_requested = TRUE WHERE id = $1 AND state = 'running' \
                     RETURNING pg_notify('{CHANNEL}', 'cancel:' || id)"
                ),
            )
            .await?;
            let n = c.execute(&st, &[&id.to_string()]).await.map_err(pg)?;
            Ok(n == 1)
        })
    }

    fn cancel_requests(&self, owner: Uuid) -> StoreResult<Vec<Uuid>> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                "SELECT id FROM jobs WHERE state = 'running' AND owner = $1 \
                 AND cancel_requested",
            )
            .await?;
            c.query(&st, &[&owner.to_string()])
                .await
                .map_err(pg)?
                .iter()
                .map(|r| job_id(&r.try_get::<_, String>(0).map_err(pg)?))
                .collect()
        })
    }

    fn recover_expired(&self, max_attempts: u32, now: DateTime<Utc>) -> StoreResult<Recovered> {
        const EXPIRED: &str = "state = 'running' AND (lease_until IS NULL OR lease_until < $1)";
        let max = i32::try_from(max_attempts).unwrap_or(i32::MAX);
        let why =
            format!("the server stopped during each of {max_attempts} attempts to run this job");
        self.run(move |pool| async move {
            let mut c = conn(&pool).await?;
            let tx = c.transaction().await.map_err(pg)?;
            let failed = tx
                .execute(
                    &format!(
                        "UPDATE jobs SET state = 'failed', finished_at = $1, error = $3, \
                         owner = NULL, lease_until = NULL WHERE {EXPIRED} AND attempts >= $2 \
                         RETURNING {}",
                        changed()
                    ),
                    &[&ms(now), &max, &why],
                )
                .await
                .map_err(pg)?;
            let requeued = tx
                .execute(
                    &format!(
                        "UPDATE jobs SET state = 'queued', started_at = NULL, progress = NULL, \
                         owner = NULL, lease_until = NULL WHERE {EXPIRED} RETURNING {}",
                        queued()
                    ),
                    &[&ms(now)],
                )
                .await
                .map_err(pg)?;
            tx.commit().await.map_err(pg)?;
            Ok(Recovered {
                requeued: requeued as usize,
                failed: failed as usize,
            })
        })
    }

    fn delete_finished_jobs(&self, cutoff: DateTime<Utc>) -> StoreResult<usize> {
        self.run(move |pool| async move {
            let n = conn(&pool)
                .await?
                .execute(
                    "DELETE FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') \
                     AND finished_at IS NOT NULL AND finished_at < $1",
                    &[&ms(cutoff)],
                )
                .await
                .map_err(pg)?;
            Ok(n as usize)
        })
    }

    fn subscribe(&self, sink: EventSink) -> StoreResult<bool> {
        self.listener.subscribe(sink)?;
        Ok(true)
    }
}

impl JobReads for PostgresStore {
    fn job(&self, id: Uuid) -> StoreResult<Option<JobRecord>> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            job_by(&c, "id", &id.to_string())
                .await?
                .map(JobRow::decode)
                .transpose()
        })
    }

    fn jobs(&self, ids: &[Uuid]) -> StoreResult<Vec<JobRecord>> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<String> = ids.iter().map(Uuid::to_string).collect();
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!("SELECT {JOB_COLS} FROM jobs WHERE id = ANY($1)"),
            )
            .await?;
            c.query(&st, &[&ids])
                .await
                .map_err(pg)?
                .iter()
                .map(|r| JobRow::read(r)?.decode())
                .collect()
        })
    }

    fn job_result(&self, id: Uuid) -> StoreResult<Option<String>> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(&c, "SELECT result FROM jobs WHERE id = $1").await?;
            Ok(c.query_opt(&st, &[&id.to_string()])
                .await
                .map_err(pg)?
                .and_then(|r| r.get::<_, Option<String>>(0)))
        })
    }

    fn list_jobs(
        &self,
        state: Option<JobState>,
        limit: usize,
        before: Option<i64>,
    ) -> StoreResult<Vec<JobRecord>> {
        let limit = int(limit, "limit")?;
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "SELECT {JOB_COLS} FROM jobs WHERE ($1::text IS NULL OR state = $1) \
                     AND seq < $2 ORDER BY seq DESC LIMIT $3"
                ),
            )
            .await?;
            c.query(
                &st,
                &[
                    &state.map(JobState::as_str),
                    &before.unwrap_or(i64::MAX),
                    &limit,
                ],
            )
            .await
            .map_err(pg)?
            .iter()
            .map(|r| JobRow::read(r)?.decode())
            .collect()
        })
    }

    fn job_counts(&self) -> StoreResult<HashMap<JobState, u64>> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            c.query("SELECT state, COUNT(*) FROM jobs GROUP BY state", &[])
                .await
                .map_err(pg)?
                .iter()
                .map(|r| {
                    job_count(
                        &r.try_get::<_, String>(0).map_err(pg)?,
                        r.try_get(1).map_err(pg)?,
                    )
                })
                .collect()
        })
    }
}
