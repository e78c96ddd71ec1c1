//! The outbox on PostgreSQL: the claim is `FOR UPDATE SKIP LOCKED`, so deliverers on N
//! instances take each due row once; an insert sends `delivery` on the queue's channel in
//! its own statement, so the wake-up leaves with the commit.

use chrono::{DateTime, Utc};
use tokio_postgres::Transaction;
use uuid::Uuid;

use super::jobs::stmt;
use super::{conn, ms, pg, PostgresStore, CHANNEL};
use crate::service::store::rows::{DeliveryRow, OUTBOX_COLS};
use crate::service::store::{DeliveryRecord, Lease, NewDelivery, Outbox, StoreResult};

/// Inserts `deliveries` of `job`, due at `now`, on `c` (the caller's transaction).
pub(super) async fn insert(
    c: &Transaction<'_>,
    job: Uuid,
    deliveries: &[NewDelivery],
    now: DateTime<Utc>,
) -> StoreResult<()> {
    if deliveries.is_empty() {
        return Ok(());
    }
    let st = c
        .prepare(&format!(
            "INSERT INTO outbox (id, job_id, target, format, url, payload, created_at, due_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $7) \
             RETURNING pg_notify('{CHANNEL}', 'delivery')"
        ))
        .await
        .map_err(pg)?;
    let (job, now) = (job.to_string(), ms(now));
    for d in deliveries {
        c.execute(
            &st,
            &[
                &d.id.to_string(),
                &job,
                &d.target.as_str(),
                &d.format,
                &d.url,
                &d.payload,
                &now,
            ],
        )
        .await
        .map_err(pg)?;
    }
    Ok(())
}

impl Outbox for PostgresStore {
    fn enqueue_deliveries(
        &self,
        job: Uuid,
        deliveries: &[NewDelivery],
        now: DateTime<Utc>,
    ) -> StoreResult<()> {
        let deliveries = deliveries.to_vec();
        self.run(move |pool| async move {
            let mut c = conn(&pool).await?;
            let tx = c.transaction().await.map_err(pg)?;
            insert(&tx, job, &deliveries, now).await?;
            tx.commit().await.map_err(pg)
        })
    }

    fn claim_delivery(
        &self,
        lease: Lease,
        now: DateTime<Utc>,
    ) -> StoreResult<Option<DeliveryRecord>> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "UPDATE outbox SET owner = $1, lease_until = $2, attempts = attempts + 1 \
                     WHERE seq = (SELECT seq FROM outbox WHERE state = 'pending' AND due_at <= $3 \
                                  AND (lease_until IS NULL OR lease_until < $3) \
                                  ORDER BY due_at, seq LIMIT 1 FOR UPDATE SKIP LOCKED) \
                     RETURNING {OUTBOX_COLS}"
                ),
            )
            .await?;
            c.query_opt(&st, &[&lease.owner.to_string(), &ms(lease.until), &ms(now)])
                .await
                .map_err(pg)?
                .map(|r| DeliveryRow::read(&r)?.decode())
                .transpose()
        })
    }

    fn record_attempt(
        &self,
        id: Uuid,
        owner: Uuid,
        error: &str,
        next_due: Option<DateTime<Utc>>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool> {
        let error = error.to_string();
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                "UPDATE outbox SET error = $3, owner = NULL, lease_until = NULL, \
                 due_at = COALESCE($4, due_at), \
                 state = CASE WHEN $4::timestamptz IS NULL THEN 'failed' ELSE 'pending' END, \
                 settled_at = CASE WHEN $4::timestamptz IS NULL THEN $5::timestamptz ELSE NULL END \
                 WHERE id = $1 AND owner = $2 AND state = 'pending'",
            )
            .await?;
            let n = c
                .execute(
                    &st,
                    &[
                        &id.to_string(),
                        &owner.to_string(),
                        &error,
                        &next_due.map(ms),
                        &ms(now),
                    ],
                )
                .await
                .map_err(pg)?;
            Ok(n == 1)
        })
    }

    fn mark_delivered(
        &self,
        id: Uuid,
        owner: Uuid,
        sop_instance_uid: Option<&str>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool> {
        let uid = sop_instance_uid.map(str::to_string);
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                "UPDATE outbox SET state = 'delivered', delivered_at = $3, settled_at = $3, \
                 owner = NULL, lease_until = NULL, sop_instance_uid = $4 \
                 WHERE id = $1 AND owner = $2 AND state = 'pending'",
            )
            .await?;
            let n = c
                .execute(&st, &[&id.to_string(), &owner.to_string(), &ms(now), &uid])
                .await
                .map_err(pg)?;
            Ok(n == 1)
        })
    }

    fn job_deliveries(&self, job: Uuid) -> StoreResult<Vec<DeliveryRecord>> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!("SELECT {OUTBOX_COLS} FROM outbox WHERE job_id = $1 ORDER BY seq"),
            )
            .await?;
            c.query(&st, &[&job.to_string()])
                .await
                .map_err(pg)?
                .iter()
                .map(|r| DeliveryRow::read(r)?.decode())
                .collect()
        })
    }

    fn delete_settled_deliveries(&self, cutoff: DateTime<Utc>) -> StoreResult<usize> {
        self.run(move |pool| async move {
            let n = conn(&pool)
                .await?
                .execute(
                    "DELETE FROM outbox WHERE state IN ('delivered', 'failed') \
                     AND settled_at IS NOT NULL AND settled_at < $1",
                    &[&ms(cutoff)],
                )
                .await
                .map_err(pg)?;
            Ok(n as usize)
        })
    }
}
