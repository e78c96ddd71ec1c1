//! PostgreSQL's rows read into the store's backend-neutral rows: timestamps become the
//! store's RFC 3339 text, booleans and 32-bit counts the shared row's integers.

use chrono::{DateTime, Utc};
use postgres::Row;

use super::pg;
use crate::service::store::rows::{AuditRow, JobRow, SessionRow, StepRow};
use crate::service::store::{ts, StoreResult};

fn text_ts(r: &Row, i: usize) -> StoreResult<String> {
    Ok(ts(r.try_get::<_, DateTime<Utc>>(i).map_err(pg)?))
}

fn opt_ts(r: &Row, i: usize) -> StoreResult<Option<String>> {
    Ok(r.try_get::<_, Option<DateTime<Utc>>>(i)
        .map_err(pg)?
        .map(ts))
}

pub(super) fn job(r: &Row) -> StoreResult<JobRow> {
    Ok(JobRow {
        id: r.try_get(0).map_err(pg)?,
        seq: r.try_get(1).map_err(pg)?,
        state: r.try_get(2).map_err(pg)?,
        body: r.try_get(3).map_err(pg)?,
        idempotency_key: r.try_get(4).map_err(pg)?,
        created_at: text_ts(r, 5)?,
        started_at: opt_ts(r, 6)?,
        finished_at: opt_ts(r, 7)?,
        progress: r.try_get(8).map_err(pg)?,
        error: r.try_get(9).map_err(pg)?,
        cancel_requested: i64::from(r.try_get::<_, bool>(10).map_err(pg)?),
        attempts: i64::from(r.try_get::<_, i32>(11).map_err(pg)?),
        owner: r.try_get(12).map_err(pg)?,
        lease_until: opt_ts(r, 13)?,
        submitted_by: r.try_get(14).map_err(pg)?,
    })
}

pub(super) fn session(r: &Row) -> StoreResult<SessionRow> {
    Ok(SessionRow {
        id: r.try_get(0).map_err(pg)?,
        body: r.try_get(1).map_err(pg)?,
        created_at: text_ts(r, 2)?,
        updated_at: text_ts(r, 3)?,
        cuts_done: r.try_get(4).map_err(pg)?,
        initial_cost: r.try_get(5).map_err(pg)?,
        initial_metrics: r.try_get(6).map_err(pg)?,
        truth: r.try_get(7).map_err(pg)?,
        next_cut: r.try_get(8).map_err(pg)?,
        reason: r.try_get(9).map_err(pg)?,
        predicted_cost: r.try_get(10).map_err(pg)?,
        work: r.try_get(11).map_err(pg)?,
        rounds: r.try_get(12).map_err(pg)?,
        belief: r.try_get(13).map_err(pg)?,
        submitted_by: r.try_get(14).map_err(pg)?,
        next_cuts: r.try_get(15).map_err(pg)?,
        plan: r.try_get(16).map_err(pg)?,
    })
}

pub(super) fn step(r: &Row) -> StoreResult<StepRow> {
    Ok(StepRow {
        step: r.try_get(0).map_err(pg)?,
        at: text_ts(r, 1)?,
        cut: r.try_get(2).map_err(pg)?,
        observed: r.try_get(3).map_err(pg)?,
        metrics: r.try_get(4).map_err(pg)?,
        next_cut: r.try_get(5).map_err(pg)?,
        reason: r.try_get(6).map_err(pg)?,
        predicted_cost: r.try_get(7).map_err(pg)?,
        work: r.try_get(8).map_err(pg)?,
        estimate: r.try_get(9).map_err(pg)?,
        cuts: r.try_get(10).map_err(pg)?,
        next_cuts: r.try_get(11).map_err(pg)?,
        replanned: r.try_get(12).map_err(pg)?,
    })
}

pub(super) fn audit(r: &Row) -> StoreResult<AuditRow> {
    Ok(AuditRow {
        seq: r.try_get(0).map_err(pg)?,
        at: text_ts(r, 1)?,
        actor: r.try_get(2).map_err(pg)?,
        client_ip: r.try_get(3).map_err(pg)?,
        action: r.try_get(4).map_err(pg)?,
        target: r.try_get(5).map_err(pg)?,
        status: i64::from(r.try_get::<_, i32>(6).map_err(pg)?),
    })
}
