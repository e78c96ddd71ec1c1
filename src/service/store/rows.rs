//! Rows as the backends hold them (JSON and timestamps as text), read and decoded once for
//! both backends: each backend only says how to read one column of its row ([`Columns`]),
//! and the records are encoded for writing here too ([`SessionParams`], [`StepParams`]).
//! A column that does not decode is a [`StoreError::Corrupt`] naming the row and the column.

use chrono::{DateTime, Utc};
use serde::de::DeserializeOwned;
use serde::Serialize;
use uuid::Uuid;

use crate::model::Cut;
use crate::service::store::{
    AuditEntry, DeliveryRecord, DeliveryState, DeliveryTarget, JobRecord, JobState, NewAudit,
    NewStep, SessionRecord, StepRecord, StoreError, StoreResult,
};

/// One column of a backend's row, by position, in the shapes the shared rows hold: text,
/// integers (booleans and 32-bit counts widened), floats, and times as the store's RFC 3339
/// text.
pub(super) trait Columns {
    fn text(&self, i: usize) -> StoreResult<String>;
    fn opt_text(&self, i: usize) -> StoreResult<Option<String>>;
    fn int(&self, i: usize) -> StoreResult<i64>;
    fn float(&self, i: usize) -> StoreResult<f64>;
    fn opt_float(&self, i: usize) -> StoreResult<Option<f64>>;
    fn time(&self, i: usize) -> StoreResult<String>;
    fn opt_time(&self, i: usize) -> StoreResult<Option<String>>;
}

/// The columns each row is read from, in the order the readers below expect.
pub(super) const JOB_COLS: &str = "id, seq, state, body, idempotency_key, created_at, \
    started_at, finished_at, progress, error, cancel_requested, attempts, owner, lease_until, \
    submitted_by";
pub(super) const SESSION_COLS: &str = "id, body, created_at, updated_at, cuts_done, \
    initial_cost, initial_metrics, truth, next_cut, reason, predicted_cost, work, rounds, \
    belief, submitted_by, next_cuts, plan";
pub(super) const STEP_COLS: &str = "step, at, cut, observed, metrics, next_cut, reason, \
    predicted_cost, work, estimate, cuts, next_cuts, replanned";
pub(super) const AUDIT_COLS: &str = "seq, at, actor, client_ip, action, target, status";
pub(super) const OUTBOX_COLS: &str = "id, seq, job_id, target, format, url, payload, state, \
    created_at, due_at, attempts, owner, lease_until, delivered_at, settled_at, error, \
    sop_instance_uid";

/// Names the row being decoded in a [`StoreError::Corrupt`].
struct Decode(String);

impl Decode {
    fn err(&self, column: &str, e: impl std::fmt::Display) -> StoreError {
        StoreError::Corrupt {
            what: self.0.clone(),
            detail: format!("column {column}: {e}"),
        }
    }
    fn json<T: DeserializeOwned>(&self, column: &str, s: &str) -> StoreResult<T> {
        serde_json::from_str(s).map_err(|e| self.err(column, e))
    }
    fn opt_json<T: DeserializeOwned>(
        &self,
        column: &str,
        s: Option<String>,
    ) -> StoreResult<Option<T>> {
        s.map(|s| self.json(column, &s)).transpose()
    }
    fn ts(&self, column: &str, s: &str) -> StoreResult<DateTime<Utc>> {
        DateTime::parse_from_rfc3339(s)
            .map(|t| t.with_timezone(&Utc))
            .map_err(|e| self.err(column, format!("{e} in {s:?}")))
    }
    fn opt_ts(&self, column: &str, s: Option<String>) -> StoreResult<Option<DateTime<Utc>>> {
        s.map(|s| self.ts(column, &s)).transpose()
    }
    fn uuid(&self, column: &str, s: &str) -> StoreResult<Uuid> {
        Uuid::parse_str(s).map_err(|e| self.err(column, format!("{e} in {s:?}")))
    }
    fn count<T: TryFrom<i64>>(&self, column: &str, v: i64) -> StoreResult<T> {
        T::try_from(v).map_err(|_| self.err(column, format!("{v} is out of range")))
    }
}

pub(super) fn to_json<T: Serialize>(v: &T) -> StoreResult<String> {
    serde_json::to_string(v).map_err(|e| StoreError::Backend(format!("encoding JSON: {e}")))
}

pub(super) fn opt_json<T: Serialize>(v: Option<&T>) -> StoreResult<Option<String>> {
    v.map(to_json).transpose()
}

/// A batch of cuts as a column: NULL when empty (one cut at a time).
pub(super) fn opt_cuts(v: &[Cut]) -> StoreResult<Option<String>> {
    if v.is_empty() {
        Ok(None)
    } else {
        to_json(&v).map(Some)
    }
}

/// A jobs row as the store holds it, before decoding.
pub(super) struct JobRow {
    pub(super) id: String,
    pub(super) seq: i64,
    pub(super) state: String,
    /// Canonical JSON text, which an idempotent replay is compared by.
    pub(super) body: String,
    pub(super) idempotency_key: Option<String>,
    pub(super) created_at: String,
    pub(super) started_at: Option<String>,
    pub(super) finished_at: Option<String>,
    pub(super) progress: Option<String>,
    pub(super) error: Option<String>,
    pub(super) cancel_requested: i64,
    pub(super) attempts: i64,
    pub(super) owner: Option<String>,
    pub(super) lease_until: Option<String>,
    pub(super) submitted_by: Option<String>,
}

impl JobRow {
    /// Reads the columns of [`JOB_COLS`].
    pub(super) fn read(r: &impl Columns) -> StoreResult<JobRow> {
        Ok(JobRow {
            id: r.text(0)?,
            seq: r.int(1)?,
            state: r.text(2)?,
            body: r.text(3)?,
            idempotency_key: r.opt_text(4)?,
            created_at: r.time(5)?,
            started_at: r.opt_time(6)?,
            finished_at: r.opt_time(7)?,
            progress: r.opt_text(8)?,
            error: r.opt_text(9)?,
            cancel_requested: r.int(10)?,
            attempts: r.int(11)?,
            owner: r.opt_text(12)?,
            lease_until: r.opt_time(13)?,
            submitted_by: r.opt_text(14)?,
        })
    }

    pub(super) fn decode(self) -> StoreResult<JobRecord> {
        let d = Decode(format!("job {} (seq {})", self.id, self.seq));
        Ok(JobRecord {
            id: d.uuid("id", &self.id)?,
            seq: self.seq,
            state: JobState::parse(&self.state)
                .ok_or_else(|| d.err("state", format!("unknown job state {:?}", self.state)))?,
            body: d.json("body", &self.body)?,
            idempotency_key: self.idempotency_key,
            created_at: d.ts("created_at", &self.created_at)?,
            started_at: d.opt_ts("started_at", self.started_at)?,
            finished_at: d.opt_ts("finished_at", self.finished_at)?,
            progress: d.opt_json("progress", self.progress)?,
            error: self.error,
            cancel_requested: self.cancel_requested != 0,
            attempts: d.count("attempts", self.attempts)?,
            owner: self.owner.map(|o| d.uuid("owner", &o)).transpose()?,
            lease_until: d.opt_ts("lease_until", self.lease_until)?,
            submitted_by: self.submitted_by,
        })
    }
}

/// A sessions row before decoding.
pub(super) struct SessionRow {
    pub(super) id: String,
    pub(super) body: String,
    pub(super) created_at: String,
    pub(super) updated_at: String,
    pub(super) cuts_done: i64,
    pub(super) initial_cost: f64,
    pub(super) initial_metrics: String,
    pub(super) truth: Option<String>,
    pub(super) next_cut: Option<String>,
    pub(super) reason: Option<String>,
    pub(super) predicted_cost: Option<f64>,
    pub(super) work: i64,
    pub(super) rounds: i64,
    pub(super) belief: Option<String>,
    pub(super) submitted_by: Option<String>,
    /// JSON of the pending batch; NULL when one cut is observed at a time.
    pub(super) next_cuts: Option<String>,
    /// JSON of the rest of the last plan (`replan: repair`); NULL when there is none.
    pub(super) plan: Option<String>,
}

impl SessionRow {
    /// Reads the columns of [`SESSION_COLS`].
    pub(super) fn read(r: &impl Columns) -> StoreResult<SessionRow> {
        Ok(SessionRow {
            id: r.text(0)?,
            body: r.text(1)?,
            created_at: r.time(2)?,
            updated_at: r.time(3)?,
            cuts_done: r.int(4)?,
            initial_cost: r.float(5)?,
            initial_metrics: r.text(6)?,
            truth: r.opt_text(7)?,
            next_cut: r.opt_text(8)?,
            reason: r.opt_text(9)?,
            predicted_cost: r.opt_float(10)?,
            work: r.int(11)?,
            rounds: r.int(12)?,
            belief: r.opt_text(13)?,
            submitted_by: r.opt_text(14)?,
            next_cuts: r.opt_text(15)?,
            plan: r.opt_text(16)?,
        })
    }

    pub(super) fn decode(self) -> StoreResult<SessionRecord> {
        let d = Decode(format!("session {}", self.id));
        Ok(SessionRecord {
            id: d.uuid("id", &self.id)?,
            body: d.json("body", &self.body)?,
            created_at: d.ts("created_at", &self.created_at)?,
            updated_at: d.ts("updated_at", &self.updated_at)?,
            initial_metrics: d.json("initial_metrics", &self.initial_metrics)?,
            cuts_done: d.count("cuts_done", self.cuts_done)?,
            initial_cost: self.initial_cost,
            work: d.count("work", self.work)?,
            rounds: d.count("rounds", self.rounds)?,
            next_cut: d.opt_json("next_cut", self.next_cut)?,
            reason: d.opt_json("reason", self.reason)?,
            predicted_cost: self
                .predicted_cost
                .ok_or_else(|| d.err("predicted_cost", "missing"))?,
            belief: d.opt_json("belief", self.belief)?,
            truth: d.opt_json("truth", self.truth)?,
            submitted_by: self.submitted_by,
            next_cuts: d.opt_json("next_cuts", self.next_cuts)?.unwrap_or_default(),
            plan: d.opt_json("plan", self.plan)?.unwrap_or_default(),
        })
    }
}

/// A session_steps row before decoding.
pub(super) struct StepRow {
    pub(super) step: i64,
    pub(super) at: String,
    pub(super) cut: String,
    pub(super) observed: String,
    pub(super) metrics: String,
    pub(super) next_cut: Option<String>,
    pub(super) reason: Option<String>,
    pub(super) predicted_cost: f64,
    pub(super) work: i64,
    /// JSON of the estimate; NULL without identification (and in steps stored before it).
    pub(super) estimate: Option<String>,
    /// JSON of the batch executed and the one decided; NULL when one cut at a time.
    pub(super) cuts: Option<String>,
    pub(super) next_cuts: Option<String>,
    /// JSON of how the decision re-planned; NULL in steps stored before plan repair.
    pub(super) replanned: Option<String>,
}

impl StepRow {
    /// Reads the columns of [`STEP_COLS`].
    pub(super) fn read(r: &impl Columns) -> StoreResult<StepRow> {
        Ok(StepRow {
            step: r.int(0)?,
            at: r.time(1)?,
            cut: r.text(2)?,
            observed: r.text(3)?,
            metrics: r.text(4)?,
            next_cut: r.opt_text(5)?,
            reason: r.opt_text(6)?,
            predicted_cost: r.float(7)?,
            work: r.int(8)?,
            estimate: r.opt_text(9)?,
            cuts: r.opt_text(10)?,
            next_cuts: r.opt_text(11)?,
            replanned: r.opt_text(12)?,
        })
    }

    pub(super) fn decode(self, session: Uuid) -> StoreResult<StepRecord> {
        let d = Decode(format!("step {} of session {session}", self.step));
        Ok(StepRecord {
            step: d.count("step", self.step)?,
            at: d.ts("at", &self.at)?,
            cut: d.json("cut", &self.cut)?,
            observed: d.json("observed", &self.observed)?,
            metrics: d.json("metrics", &self.metrics)?,
            next_cut: d.opt_json("next_cut", self.next_cut)?,
            reason: d.opt_json("reason", self.reason)?,
            predicted_cost: self.predicted_cost,
            work: d.count("work", self.work)?,
            estimate: d.opt_json("estimate", self.estimate)?,
            cuts: d.opt_json("cuts", self.cuts)?.unwrap_or_default(),
            next_cuts: d.opt_json("next_cuts", self.next_cuts)?.unwrap_or_default(),
            replanned: d.opt_json("replanned", self.replanned)?,
        })
    }
}

/// An audit row before decoding.
pub(super) struct AuditRow {
    pub(super) seq: i64,
    pub(super) at: String,
    pub(super) actor: Option<String>,
    pub(super) client_ip: Option<String>,
    pub(super) action: String,
    pub(super) target: Option<String>,
    pub(super) status: i64,
}

impl AuditRow {
    /// Reads the columns of [`AUDIT_COLS`].
    pub(super) fn read(r: &impl Columns) -> StoreResult<AuditRow> {
        Ok(AuditRow {
            seq: r.int(0)?,
            at: r.time(1)?,
            actor: r.opt_text(2)?,
            client_ip: r.opt_text(3)?,
            action: r.text(4)?,
            target: r.opt_text(5)?,
            status: r.int(6)?,
        })
    }

    pub(super) fn decode(self) -> StoreResult<AuditEntry> {
        let d = Decode(format!("audit entry {}", self.seq));
        Ok(AuditEntry {
            seq: self.seq,
            entry: NewAudit {
                at: d.ts("at", &self.at)?,
                actor: self.actor,
                client_ip: self.client_ip,
                action: self.action,
                target: self.target,
                status: d.count("status", self.status)?,
            },
        })
    }
}

/// An outbox row before decoding.
pub(super) struct DeliveryRow {
    pub(super) id: String,
    pub(super) seq: i64,
    pub(super) job_id: String,
    pub(super) target: String,
    pub(super) format: Option<String>,
    pub(super) url: String,
    pub(super) payload: String,
    pub(super) state: String,
    pub(super) created_at: String,
    pub(super) due_at: String,
    pub(super) attempts: i64,
    pub(super) owner: Option<String>,
    pub(super) lease_until: Option<String>,
    pub(super) delivered_at: Option<String>,
    pub(super) settled_at: Option<String>,
    pub(super) error: Option<String>,
    pub(super) sop_instance_uid: Option<String>,
}

impl DeliveryRow {
    /// Reads the columns of [`OUTBOX_COLS`].
    pub(super) fn read(r: &impl Columns) -> StoreResult<DeliveryRow> {
        Ok(DeliveryRow {
            id: r.text(0)?,
            seq: r.int(1)?,
            job_id: r.text(2)?,
            target: r.text(3)?,
            format: r.opt_text(4)?,
            url: r.text(5)?,
            payload: r.text(6)?,
            state: r.text(7)?,
            created_at: r.time(8)?,
            due_at: r.time(9)?,
            attempts: r.int(10)?,
            owner: r.opt_text(11)?,
            lease_until: r.opt_time(12)?,
            delivered_at: r.opt_time(13)?,
            settled_at: r.opt_time(14)?,
            error: r.opt_text(15)?,
            sop_instance_uid: r.opt_text(16)?,
        })
    }

    pub(super) fn decode(self) -> StoreResult<DeliveryRecord> {
        let d = Decode(format!("delivery {} (seq {})", self.id, self.seq));
        Ok(DeliveryRecord {
            id: d.uuid("id", &self.id)?,
            seq: self.seq,
            job_id: d.uuid("job_id", &self.job_id)?,
            target: DeliveryTarget::parse(&self.target)
                .ok_or_else(|| d.err("target", format!("unknown target {:?}", self.target)))?,
            format: self.format,
            url: self.url,
            payload: self.payload,
            state: DeliveryState::parse(&self.state)
                .ok_or_else(|| d.err("state", format!("unknown state {:?}", self.state)))?,
            created_at: d.ts("created_at", &self.created_at)?,
            due_at: d.ts("due_at", &self.due_at)?,
            attempts: d.count("attempts", self.attempts)?,
            owner: self.owner.map(|o| d.uuid("owner", &o)).transpose()?,
            lease_until: d.opt_ts("lease_until", self.lease_until)?,
            delivered_at: d.opt_ts("delivered_at", self.delivered_at)?,
            settled_at: d.opt_ts("settled_at", self.settled_at)?,
            error: self.error,
            sop_instance_uid: self.sop_instance_uid,
        })
    }
}

/// An id column read back as a job id.
pub(super) fn job_id(id: &str) -> StoreResult<Uuid> {
    Uuid::parse_str(id).map_err(|e| StoreError::Corrupt {
        what: format!("job {id}"),
        detail: format!("column id: {e}"),
    })
}

/// A `(state, count)` row of the job counts.
pub(super) fn job_count(state: &str, n: i64) -> StoreResult<(JobState, u64)> {
    let s = JobState::parse(state).ok_or_else(|| StoreError::Corrupt {
        what: format!("{n} job(s)"),
        detail: format!("column state: unknown job state {state:?}"),
    })?;
    Ok((s, n.max(0) as u64))
}

/// i64 for the backends' integer columns (neither has unsigned ones).
pub(super) fn int(v: impl TryInto<i64>, what: &str) -> StoreResult<i64> {
    v.try_into()
        .map_err(|_| StoreError::Backend(format!("{what} does not fit a 64-bit integer")))
}

/// A session's columns as written, in [`SESSION_COLS`] order (times apart: each backend
/// writes its own kind).
pub(super) struct SessionParams {
    pub(super) id: String,
    pub(super) body: String,
    pub(super) cuts_done: i64,
    pub(super) initial_cost: f64,
    pub(super) initial_metrics: String,
    pub(super) truth: Option<String>,
    pub(super) next_cut: Option<String>,
    pub(super) reason: Option<String>,
    pub(super) predicted_cost: f64,
    pub(super) work: i64,
    pub(super) rounds: i64,
    pub(super) belief: Option<String>,
    pub(super) submitted_by: Option<String>,
    pub(super) next_cuts: Option<String>,
    pub(super) plan: Option<String>,
}

impl SessionParams {
    pub(super) fn of(s: &SessionRecord) -> StoreResult<SessionParams> {
        Ok(SessionParams {
            id: s.id.to_string(),
            body: to_json(&s.body)?,
            cuts_done: int(s.cuts_done, "cuts_done")?,
            initial_cost: s.initial_cost,
            initial_metrics: to_json(&s.initial_metrics)?,
            truth: opt_json(s.truth.as_ref())?,
            next_cut: opt_json(s.next_cut.as_ref())?,
            reason: opt_json(s.reason.as_ref())?,
            predicted_cost: s.predicted_cost,
            work: int(s.work, "work")?,
            rounds: int(s.rounds, "rounds")?,
            belief: opt_json(s.belief.as_ref())?,
            submitted_by: s.submitted_by.clone(),
            next_cuts: opt_cuts(&s.next_cuts)?,
            plan: opt_cuts(&s.plan)?,
        })
    }
}

/// A recorded step as written: the session's new state (the `UPDATE`, guarded by
/// `expected` cuts done) and the step row (the `INSERT`, in [`STEP_COLS`] order).
pub(super) struct StepParams {
    pub(super) session: String,
    pub(super) expected: i64,
    // The session's columns after the step.
    pub(super) cuts_done: i64,
    pub(super) truth: Option<String>,
    pub(super) next_cut: Option<String>,
    pub(super) reason: Option<String>,
    pub(super) predicted_cost: f64,
    pub(super) work: i64,
    pub(super) rounds: i64,
    pub(super) belief: String,
    pub(super) next_cuts: Option<String>,
    pub(super) plan: Option<String>,
    // The step's row.
    pub(super) step: i64,
    pub(super) cut: String,
    pub(super) observed: String,
    pub(super) metrics: String,
    pub(super) step_next_cut: Option<String>,
    pub(super) step_reason: Option<String>,
    pub(super) step_predicted_cost: f64,
    pub(super) step_work: i64,
    pub(super) estimate: Option<String>,
    pub(super) cuts: Option<String>,
    pub(super) step_next_cuts: Option<String>,
    pub(super) replanned: Option<String>,
}

impl StepParams {
    pub(super) fn of(id: Uuid, expected: usize, n: &NewStep) -> StoreResult<StepParams> {
        let (s, st) = (&n.step, &n.state);
        if st.cuts_done != s.step {
            return Err(StoreError::Backend(format!(
                "step {} of session {id} leaves {} cuts done",
                s.step, st.cuts_done
            )));
        }
        Ok(StepParams {
            session: id.to_string(),
            expected: int(expected, "cuts_done")?,
            cuts_done: int(st.cuts_done, "cuts_done")?,
            truth: opt_json(n.truth.as_ref())?,
            next_cut: opt_json(st.next_cut.as_ref())?,
            reason: opt_json(st.reason.as_ref())?,
            predicted_cost: st.predicted_cost,
            work: int(st.work, "work")?,
            rounds: int(st.rounds, "rounds")?,
            belief: to_json(&st.belief)?,
            next_cuts: opt_cuts(&st.next_cuts)?,
            plan: opt_cuts(&st.plan)?,
            step: int(s.step, "step")?,
            cut: to_json(&s.cut)?,
            observed: to_json(&s.observed)?,
            metrics: to_json(&s.metrics)?,
            step_next_cut: opt_json(s.next_cut.as_ref())?,
            step_reason: opt_json(s.reason.as_ref())?,
            step_predicted_cost: s.predicted_cost,
            step_work: int(s.work, "work")?,
            estimate: opt_json(s.estimate.as_ref())?,
            cuts: opt_cuts(&s.cuts)?,
            step_next_cuts: opt_cuts(&s.next_cuts)?,
            replanned: opt_json(s.replanned.as_ref())?,
        })
    }
}
