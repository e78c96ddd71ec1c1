//! SQLite's rows read into the store's backend-neutral rows.

use rusqlite::Row;

use crate::service::store::rows::{AuditRow, JobRow, SessionRow, StepRow};

pub(super) fn job(r: &Row) -> rusqlite::Result<JobRow> {
    Ok(JobRow {
        id: r.get(0)?,
        seq: r.get(1)?,
        state: r.get(2)?,
        body: r.get(3)?,
        idempotency_key: r.get(4)?,
        created_at: r.get(5)?,
        started_at: r.get(6)?,
        finished_at: r.get(7)?,
        progress: r.get(8)?,
        error: r.get(9)?,
        cancel_requested: r.get(10)?,
        attempts: r.get(11)?,
        owner: r.get(12)?,
        lease_until: r.get(13)?,
        submitted_by: r.get(14)?,
    })
}

pub(super) fn session(r: &Row) -> rusqlite::Result<SessionRow> {
    Ok(SessionRow {
        id: r.get(0)?,
        body: r.get(1)?,
        created_at: r.get(2)?,
        updated_at: r.get(3)?,
        cuts_done: r.get(4)?,
        initial_cost: r.get(5)?,
        initial_metrics: r.get(6)?,
        truth: r.get(7)?,
        next_cut: r.get(8)?,
        reason: r.get(9)?,
        predicted_cost: r.get(10)?,
        work: r.get(11)?,
        rounds: r.get(12)?,
        belief: r.get(13)?,
        submitted_by: r.get(14)?,
        next_cuts: r.get(15)?,
        plan: r.get(16)?,
    })
}

pub(super) fn step(r: &Row) -> rusqlite::Result<StepRow> {
    Ok(StepRow {
        step: r.get(0)?,
        at: r.get(1)?,
        cut: r.get(2)?,
        observed: r.get(3)?,
        metrics: r.get(4)?,
        next_cut: r.get(5)?,
        reason: r.get(6)?,
        predicted_cost: r.get(7)?,
        work: r.get(8)?,
        estimate: r.get(9)?,
        cuts: r.get(10)?,
        next_cuts: r.get(11)?,
        replanned: r.get(12)?,
    })
}

pub(super) fn audit(r: &Row) -> rusqlite::Result<AuditRow> {
    Ok(AuditRow {
        seq: r.get(0)?,
        at: r.get(1)?,
        actor: r.get(2)?,
        client_ip: r.get(3)?,
        action: r.get(4)?,
        target: r.get(5)?,
        status: r.get(6)?,
    })
}
