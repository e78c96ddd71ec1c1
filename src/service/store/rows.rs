//! Rows as the backends hold them (JSON and timestamps as text), and their decoding into
//! the store's typed records: a column that does not decode is a [`StoreError::Corrupt`]
//! naming the row and the column. Each backend reads its rows into these.

use chrono::{DateTime, Utc};
use serde::de::DeserializeOwned;
use serde::Serialize;
use uuid::Uuid;

use crate::service::store::{
    AuditEntry, JobRecord, JobState, NewAudit, SessionRecord, StepRecord, StoreError, StoreResult,
};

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
pub(super) fn opt_cuts(v: &[crate::model::Cut]) -> StoreResult<Option<String>> {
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
