//! Feedback sessions, their steps and the audit log on SQLite.

use chrono::{DateTime, Utc};
use rusqlite::{params, TransactionBehavior};
use uuid::Uuid;

use super::{all, first, SqliteStore};
use crate::service::store::rows::{
    int, AuditRow, SessionParams, SessionRow, StepParams, StepRow, AUDIT_COLS, SESSION_COLS,
    STEP_COLS,
};
use crate::service::store::{
    ts, AuditEntry, AuditLog, NewAudit, NewStep, SessionRecord, SessionStore, StepRecord,
    StoreResult,
};

impl SessionStore for SqliteStore {
    fn insert_session(&self, s: &SessionRecord) -> StoreResult<()> {
        let p = SessionParams::of(s)?;
        self.write(|c| {
            c.prepare_cached(&format!(
                "INSERT INTO sessions ({SESSION_COLS}) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17)"
            ))?
            .execute(params![
                p.id,
                p.body,
                ts(s.created_at),
                ts(s.updated_at),
                p.cuts_done,
                p.initial_cost,
                p.initial_metrics,
                p.truth,
                p.next_cut,
                p.reason,
                p.predicted_cost,
                p.work,
                p.rounds,
                p.belief,
                p.submitted_by,
                p.next_cuts,
                p.plan
            ])?;
            Ok(())
        })
    }

    fn session(&self, id: Uuid) -> StoreResult<Option<SessionRecord>> {
        self.read(|c| {
            first(
                &mut c.prepare_cached(&format!(
                    "SELECT {SESSION_COLS} FROM sessions WHERE id = ?1"
                ))?,
                [id.to_string()],
                |r| SessionRow::read(r)?.decode(),
            )
        })
    }

    fn session_steps(&self, id: Uuid) -> StoreResult<Vec<StepRecord>> {
        self.session_steps_page(id, 0, i64::MAX as usize)
    }

    fn record_step(&self, id: Uuid, expected: usize, n: &NewStep) -> StoreResult<bool> {
        let p = StepParams::of(id, expected, n)?;
        let at = ts(n.step.at);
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
                    p.session,
                    p.expected,
                    p.cuts_done,
                    at,
                    p.truth,
                    p.next_cut,
                    p.reason,
                    p.predicted_cost,
                    p.work,
                    p.rounds,
                    p.belief,
                    p.next_cuts,
                    p.plan
                ])?;
            if updated != 1 {
                return Ok(false);
            }
            tx.prepare_cached(&format!(
                "INSERT INTO session_steps (session_id, {STEP_COLS}) \
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)"
            ))?
            .execute(params![
                p.session,
                p.step,
                at,
                p.cut,
                p.observed,
                p.metrics,
                p.step_next_cut,
                p.step_reason,
                p.step_predicted_cost,
                p.step_work,
                p.estimate,
                p.cuts,
                p.step_next_cuts,
                p.replanned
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

    fn session_steps_page(
        &self,
        id: Uuid,
        after: usize,
        limit: usize,
    ) -> StoreResult<Vec<StepRecord>> {
        self.read(|c| {
            all(
                &mut c.prepare_cached(&format!(
                    "SELECT {STEP_COLS} FROM session_steps WHERE session_id = ?1 AND step > ?2 \
                     ORDER BY step LIMIT ?3"
                ))?,
                params![id.to_string(), int(after, "after")?, int(limit, "limit")?],
                |r| StepRow::read(r)?.decode(id),
            )
        })
    }

    fn last_session_step(&self, id: Uuid) -> StoreResult<Option<StepRecord>> {
        self.read(|c| {
            first(
                &mut c.prepare_cached(&format!(
                    "SELECT {STEP_COLS} FROM session_steps WHERE session_id = ?1 \
                     ORDER BY step DESC LIMIT 1"
                ))?,
                [id.to_string()],
                |r| StepRow::read(r)?.decode(id),
            )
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

    fn delete_idle_sessions(&self, cutoff: DateTime<Utc>) -> StoreResult<usize> {
        let cutoff = ts(cutoff);
        self.write(|c| {
            let tx = c.transaction_with_behavior(TransactionBehavior::Immediate)?;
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
            Ok(ids.len())
        })
    }
}

impl AuditLog for SqliteStore {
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
            all(
                &mut c.prepare_cached(&format!(
                    "SELECT {AUDIT_COLS} FROM audit WHERE seq > ?1 ORDER BY seq LIMIT ?2"
                ))?,
                params![after.unwrap_or(0), int(limit, "limit")?],
                |r| AuditRow::read(r)?.decode(),
            )
        })
    }
}
