//! Feedback sessions, their steps and the audit log on PostgreSQL.

use chrono::{DateTime, Utc};
use uuid::Uuid;

use super::jobs::stmt;
use super::{conn, ms, pg, PostgresStore};
use crate::service::store::rows::{
    int, AuditRow, SessionParams, SessionRow, StepParams, StepRow, AUDIT_COLS, SESSION_COLS,
    STEP_COLS,
};
use crate::service::store::{
    AuditEntry, AuditLog, NewAudit, NewStep, SessionRecord, SessionStore, StepRecord, StoreResult,
};

/// The advisory lock key that serialises audit appends (ASCII "audit" in the low bytes).
const AUDIT_LOCK: i64 = 0x61_75_64_69_74;

impl SessionStore for PostgresStore {
    fn insert_session(&self, s: &SessionRecord) -> StoreResult<()> {
        let p = SessionParams::of(s)?;
        let (created, updated) = (ms(s.created_at), ms(s.updated_at));
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "INSERT INTO sessions ({SESSION_COLS}) VALUES ($1, $2, $3, $4, $5, $6, $7, \
                     $8, $9, $10, $11, $12, $13, $14, $15, $16, $17)"
                ),
            )
            .await?;
            c.execute(
                &st,
                &[
                    &p.id,
                    &p.body,
                    &created,
                    &updated,
                    &p.cuts_done,
                    &p.initial_cost,
                    &p.initial_metrics,
                    &p.truth,
                    &p.next_cut,
                    &p.reason,
                    &p.predicted_cost,
                    &p.work,
                    &p.rounds,
                    &p.belief,
                    &p.submitted_by,
                    &p.next_cuts,
                    &p.plan,
                ],
            )
            .await
            .map_err(pg)?;
            Ok(())
        })
    }

    fn session(&self, id: Uuid) -> StoreResult<Option<SessionRecord>> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!("SELECT {SESSION_COLS} FROM sessions WHERE id = $1"),
            )
            .await?;
            c.query_opt(&st, &[&id.to_string()])
                .await
                .map_err(pg)?
                .map(|r| SessionRow::read(&r)?.decode())
                .transpose()
        })
    }

    fn session_steps(&self, id: Uuid) -> StoreResult<Vec<StepRecord>> {
        self.session_steps_page(id, 0, i64::MAX as usize)
    }

    fn record_step(&self, id: Uuid, expected: usize, n: &NewStep) -> StoreResult<bool> {
        let p = StepParams::of(id, expected, n)?;
        let at = ms(n.step.at);
        self.run(move |pool| async move {
            let mut c = conn(&pool).await?;
            let tx = c.transaction().await.map_err(pg)?;
            // The row lock makes a concurrent step on another instance wait, then see the
            // new cut count and match nothing.
            let updated = tx
                .execute(
                    "UPDATE sessions SET cuts_done = $3, updated_at = $4, \
                     truth = COALESCE($5, truth), next_cut = $6, reason = $7, \
                     predicted_cost = $8, work = $9, rounds = $10, belief = $11, next_cuts = $12, \
                     plan = $13 \
                     WHERE id = $1 AND cuts_done = $2 AND reason IS NULL",
                    &[
                        &p.session,
                        &p.expected,
                        &p.cuts_done,
                        &at,
                        &p.truth,
                        &p.next_cut,
                        &p.reason,
                        &p.predicted_cost,
                        &p.work,
                        &p.rounds,
                        &p.belief,
                        &p.next_cuts,
                        &p.plan,
                    ],
                )
                .await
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
                    &p.session,
                    &p.step,
                    &at,
                    &p.cut,
                    &p.observed,
                    &p.metrics,
                    &p.step_next_cut,
                    &p.step_reason,
                    &p.step_predicted_cost,
                    &p.step_work,
                    &p.estimate,
                    &p.cuts,
                    &p.step_next_cuts,
                    &p.replanned,
                ],
            )
            .await
            .map_err(pg)?;
            tx.commit().await.map_err(pg)?;
            Ok(true)
        })
    }

    fn delete_session(&self, id: Uuid) -> StoreResult<bool> {
        self.run(move |pool| async move {
            let mut c = conn(&pool).await?;
            let tx = c.transaction().await.map_err(pg)?;
            let id = id.to_string();
            tx.execute("DELETE FROM session_steps WHERE session_id = $1", &[&id])
                .await
                .map_err(pg)?;
            let n = tx
                .execute("DELETE FROM sessions WHERE id = $1", &[&id])
                .await
                .map_err(pg)?;
            tx.commit().await.map_err(pg)?;
            Ok(n == 1)
        })
    }

    fn session_count(&self) -> StoreResult<u64> {
        self.run(move |pool| async move {
            let n: i64 = conn(&pool)
                .await?
                .query_one("SELECT COUNT(*) FROM sessions", &[])
                .await
                .map_err(pg)?
                .get(0);
            Ok(n.max(0) as u64)
        })
    }

    fn session_steps_page(
        &self,
        id: Uuid,
        after: usize,
        limit: usize,
    ) -> StoreResult<Vec<StepRecord>> {
        let (after, limit) = (int(after, "after")?, int(limit, "limit")?);
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "SELECT {STEP_COLS} FROM session_steps WHERE session_id = $1 AND step > $2 \
                     ORDER BY step LIMIT $3"
                ),
            )
            .await?;
            c.query(&st, &[&id.to_string(), &after, &limit])
                .await
                .map_err(pg)?
                .iter()
                .map(|r| StepRow::read(r)?.decode(id))
                .collect()
        })
    }

    fn last_session_step(&self, id: Uuid) -> StoreResult<Option<StepRecord>> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!(
                    "SELECT {STEP_COLS} FROM session_steps WHERE session_id = $1 \
                     ORDER BY step DESC LIMIT 1"
                ),
            )
            .await?;
            c.query_opt(&st, &[&id.to_string()])
                .await
                .map_err(pg)?
                .map(|r| StepRow::read(&r)?.decode(id))
                .transpose()
        })
    }

    fn session_step_count(&self, id: Uuid) -> StoreResult<usize> {
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                "SELECT COUNT(*) FROM session_steps WHERE session_id = $1",
            )
            .await?;
            let n: i64 = c
                .query_one(&st, &[&id.to_string()])
                .await
                .map_err(pg)?
                .get(0);
            Ok(n.max(0) as usize)
        })
    }

    fn delete_idle_sessions(&self, cutoff: DateTime<Utc>) -> StoreResult<usize> {
        let cutoff = ms(cutoff);
        self.run(move |pool| async move {
            let mut c = conn(&pool).await?;
            let tx = c.transaction().await.map_err(pg)?;
            // The session rows first: a step being recorded waits on the row lock, then
            // finds the session gone and records nothing.
            let ids: Vec<String> = tx
                .query(
                    "DELETE FROM sessions WHERE updated_at < $1 RETURNING id",
                    &[&cutoff],
                )
                .await
                .map_err(pg)?
                .iter()
                .map(|r| r.get(0))
                .collect();
            tx.execute(
                "DELETE FROM session_steps WHERE session_id = ANY($1)",
                &[&ids],
            )
            .await
            .map_err(pg)?;
            tx.commit().await.map_err(pg)?;
            Ok(ids.len())
        })
    }
}

impl AuditLog for PostgresStore {
    /// Appends under a transaction-scoped advisory lock, so that `seq` order is commit
    /// order: without it an insert that drew seq 10 could commit after one that drew 11,
    /// and a reader paging `after = 11` would never see 10.
    fn append_audit(&self, e: &NewAudit) -> StoreResult<()> {
        let e = e.clone();
        self.run(move |pool| async move {
            let mut c = conn(&pool).await?;
            let tx = c.transaction().await.map_err(pg)?;
            tx.execute("SELECT pg_advisory_xact_lock($1)", &[&AUDIT_LOCK])
                .await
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
            .await
            .map_err(pg)?;
            tx.commit().await.map_err(pg)?;
            Ok(())
        })
    }

    fn audit_log(&self, limit: usize, after: Option<i64>) -> StoreResult<Vec<AuditEntry>> {
        let limit = int(limit, "limit")?;
        self.run(move |pool| async move {
            let c = conn(&pool).await?;
            let st = stmt(
                &c,
                &format!("SELECT {AUDIT_COLS} FROM audit WHERE seq > $1 ORDER BY seq LIMIT $2"),
            )
            .await?;
            c.query(&st, &[&after.unwrap_or(0), &limit])
                .await
                .map_err(pg)?
                .iter()
                .map(|r| AuditRow::read(r)?.decode())
                .collect()
        })
    }
}
