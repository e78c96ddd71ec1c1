//! Rows as SQLite holds them, and their decoding into the store's typed records: a column
//! that does not decode is a [`StoreError::Corrupt`] naming the row and the column.

use chrono::{DateTime, Utc};
use rusqlite::Row;
use serde::de::DeserializeOwned;
use serde::Serialize;
use uuid::Uuid;

use crate::service::store::{
    JobRecord, JobState, SessionRecord, StepRecord, StoreError, StoreResult,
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

/// A jobs row as SQLite holds it, before decoding.
pub(super) struct JobRow {
    id: String,
    pub(super) seq: i64,
    state: String,
    /// Canonical JSON text, which an idempotent replay is compared by.
    pub(super) body: String,
    idempotency_key: Option<String>,
    created_at: String,
    started_at: Option<String>,
    finished_at: Option<String>,
    progress: Option<String>,
    error: Option<String>,
    cancel_requested: i64,
    attempts: i64,
    owner: Option<String>,
    lease_until: Option<String>,
}

impl JobRow {
    pub(super) fn read(r: &Row) -> rusqlite::Result<JobRow> {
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
        })
    }
}

/// A sessions row before decoding.
pub(super) struct SessionRow {
    id: String,
    body: String,
    created_at: String,
    updated_at: String,
    cuts_done: i64,
    initial_cost: f64,
    initial_metrics: String,
    truth: Option<String>,
    next_cut: Option<String>,
    reason: Option<String>,
    predicted_cost: Option<f64>,
    work: i64,
    rounds: i64,
    belief: Option<String>,
}

impl SessionRow {
    pub(super) fn read(r: &Row) -> rusqlite::Result<SessionRow> {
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
        })
    }
}

/// A session_steps row before decoding.
pub(super) struct StepRow {
    step: i64,
    at: String,
    cut: String,
    observed: String,
    metrics: String,
    next_cut: Option<String>,
    reason: Option<String>,
    predicted_cost: f64,
    work: i64,
}

impl StepRow {
    pub(super) fn read(r: &Row) -> rusqlite::Result<StepRow> {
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
        })
    }
}
