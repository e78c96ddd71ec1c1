//! The outbox on SQLite: the claim needs no `SKIP LOCKED` (one process owns the file, and
//! its writer serialises every transition).

use chrono::{DateTime, Utc};
use rusqlite::{params, Connection};
use uuid::Uuid;

use super::{all, first, SqliteStore};
use crate::service::store::rows::{DeliveryRow, OUTBOX_COLS};
use crate::service::store::{ts, DeliveryRecord, Lease, NewDelivery, Outbox, StoreResult};

/// Inserts `deliveries` of `job`, due at `now`, on `c` (the caller's transaction).
pub(super) fn insert(
    c: &Connection,
    job: Uuid,
    deliveries: &[NewDelivery],
    now: DateTime<Utc>,
) -> StoreResult<()> {
    let mut st = c.prepare_cached(
        "INSERT INTO outbox (id, job_id, target, format, url, payload, created_at, due_at) \
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?7)",
    )?;
    for d in deliveries {
        st.execute(params![
            d.id.to_string(),
            job.to_string(),
            d.target.as_str(),
            d.format,
            d.url,
            d.payload,
            ts(now)
        ])?;
    }
    Ok(())
}

impl Outbox for SqliteStore {
    fn enqueue_deliveries(
        &self,
        job: Uuid,
        deliveries: &[NewDelivery],
        now: DateTime<Utc>,
    ) -> StoreResult<()> {
        if deliveries.is_empty() {
            return Ok(());
        }
        self.write(|c| {
            let tx = c.transaction()?;
            insert(&tx, job, deliveries, now)?;
            tx.commit()?;
            Ok(())
        })
    }

    fn claim_delivery(
        &self,
        lease: Lease,
        now: DateTime<Utc>,
    ) -> StoreResult<Option<DeliveryRecord>> {
        self.write(|c| {
            first(
                &mut c.prepare_cached(&format!(
                    "UPDATE outbox SET owner = ?1, lease_until = ?2, attempts = attempts + 1 \
                     WHERE seq = (SELECT seq FROM outbox WHERE state = 'pending' AND due_at <= ?3 \
                                  AND (lease_until IS NULL OR lease_until < ?3) \
                                  ORDER BY due_at, seq LIMIT 1) \
                     RETURNING {OUTBOX_COLS}"
                ))?,
                params![lease.owner.to_string(), ts(lease.until), ts(now)],
                |r| DeliveryRow::read(r)?.decode(),
            )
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
        self.write(|c| {
            Ok(c.prepare_cached(
                "UPDATE outbox SET error = ?3, owner = NULL, lease_until = NULL, \
                 due_at = COALESCE(?4, due_at), \
                 state = CASE WHEN ?4 IS NULL THEN 'failed' ELSE 'pending' END, \
                 settled_at = CASE WHEN ?4 IS NULL THEN ?5 ELSE NULL END \
                 WHERE id = ?1 AND owner = ?2 AND state = 'pending'",
            )?
            .execute(params![
                id.to_string(),
                owner.to_string(),
                error,
                next_due.map(ts),
                ts(now)
            ])? == 1)
        })
    }

    fn mark_delivered(
        &self,
        id: Uuid,
        owner: Uuid,
        sop_instance_uid: Option<&str>,
        now: DateTime<Utc>,
    ) -> StoreResult<bool> {
        self.write(|c| {
            Ok(c.prepare_cached(
                "UPDATE outbox SET state = 'delivered', delivered_at = ?3, settled_at = ?3, \
                 owner = NULL, lease_until = NULL, sop_instance_uid = ?4 \
                 WHERE id = ?1 AND owner = ?2 AND state = 'pending'",
            )?
            .execute(params![
                id.to_string(),
                owner.to_string(),
                ts(now),
                sop_instance_uid
            ])? == 1)
        })
    }

    fn job_deliveries(&self, job: Uuid) -> StoreResult<Vec<DeliveryRecord>> {
        self.read(|c| {
            all(
                &mut c.prepare_cached(&format!(
                    "SELECT {OUTBOX_COLS} FROM outbox WHERE job_id = ?1 ORDER BY seq"
                ))?,
                [job.to_string()],
                |r| DeliveryRow::read(r)?.decode(),
            )
        })
    }

    fn delete_settled_deliveries(&self, cutoff: DateTime<Utc>) -> StoreResult<usize> {
        self.write(|c| {
            Ok(c.execute(
                "DELETE FROM outbox WHERE state IN ('delivered', 'failed') \
                 AND settled_at IS NOT NULL AND settled_at < ?1",
                [ts(cutoff)],
            )?)
        })
    }
}
