//! A job as the application reports it, and a page of them.

use chrono::{DateTime, Utc};
use uuid::Uuid;

use crate::service::store::{JobRecord, JobState, ProgressSnapshot};

/// A job as the application reports it: the stored record, with the live progress of a
/// run here and the elapsed time of a running one.
#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    pub id: Uuid,
    pub state: JobState,
    pub created_at: DateTime<Utc>,
    pub started_at: Option<DateTime<Utc>>,
    pub finished_at: Option<DateTime<Utc>>,
    pub progress: ProgressSnapshot,
    pub error: Option<String>,
    pub cancel_requested: bool,
    pub attempts: u32,
    /// The scenario the request names (none for a problem given inline), for job lists.
    pub scenario: Option<String>,
    /// The planner kind the request names (none: the default planner).
    pub planner: Option<String>,
    /// The name of the API key that submitted it.
    pub submitted_by: Option<String>,
    /// Whether the request asks for deliveries (`callback`, `deliver`): only then is the
    /// outbox read for the job's view.
    pub owes_deliveries: bool,
}

impl Job {
    /// The job as its record says, `now` giving a running job's elapsed time.
    pub fn of(rec: &JobRecord, now: DateTime<Utc>) -> Job {
        let mut progress = rec.progress.unwrap_or_default();
        if rec.state == JobState::Running {
            if let Some(s) = rec.started_at {
                progress.elapsed_s = ((now - s).num_milliseconds().max(0) as f64) / 1000.0;
            }
        }
        Job {
            id: rec.id,
            state: rec.state,
            created_at: rec.created_at,
            started_at: rec.started_at,
            finished_at: rec.finished_at,
            progress,
            error: rec.error.clone(),
            cancel_requested: rec.cancel_requested,
            attempts: rec.attempts,
            scenario: rec.body["scenario"].as_str().map(str::to_string),
            planner: rec.body["planner"]["kind"].as_str().map(str::to_string),
            submitted_by: rec.submitted_by.clone(),
            owes_deliveries: !rec.body["callback"].is_null() || !rec.body["deliver"].is_null(),
        }
    }

    /// The same view with a running job's elapsed time counted to `now`.
    pub fn aged(mut self, now: DateTime<Utc>) -> Job {
        if self.state == JobState::Running {
            if let Some(s) = self.started_at {
                self.progress.elapsed_s = ((now - s).num_milliseconds().max(0) as f64) / 1000.0;
            }
        }
        self
    }
}

/// A page of jobs, newest first.
#[derive(Debug, Clone)]
pub struct JobList {
    pub jobs: Vec<Job>,
    /// The seq to list before for the next page; None on the last.
    pub next_cursor: Option<i64>,
}

/// `v` with every object member whose value is `null` left out, at any depth.
pub(super) fn without_nulls(v: serde_json::Value) -> serde_json::Value {
    use serde_json::Value;
    match v {
        Value::Object(m) => Value::Object(
            m.into_iter()
                .filter(|(_, v)| !v.is_null())
                .map(|(k, v)| (k, without_nulls(v)))
                .collect(),
        ),
        Value::Array(a) => Value::Array(a.into_iter().map(without_nulls).collect()),
        other => other,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A job in `state`, made now, for the unit tests of what holds jobs.
    pub(crate) fn job(id: Uuid, state: JobState) -> Job {
        Job {
            id,
            state,
            created_at: Utc::now(),
            started_at: None,
            finished_at: None,
            progress: ProgressSnapshot::default(),
            error: None,
            cancel_requested: false,
            attempts: 0,
            scenario: None,
            planner: None,
            submitted_by: None,
            owes_deliveries: false,
        }
    }

    #[test]
    fn nulls_go_at_any_depth_and_the_rest_stays() {
        let v = serde_json::json!({"a": null, "b": {"c": null, "d": 1}, "e": [{"f": null}]});
        assert_eq!(
            without_nulls(v),
            serde_json::json!({"b": {"d": 1}, "e": [{}]})
        );
    }
}
