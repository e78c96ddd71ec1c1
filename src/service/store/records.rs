//! The store's typed records: what the backends read and write, independent of either.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use uuid::Uuid;

use crate::control::feedback::{Belief, FeedbackState};
use crate::control::identify::EstimateReport;
use crate::control::{Replan, StopReason};
use crate::model::Cut;

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|k| k.as_str() == s)
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

/// Progress of a job as the API shows it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ProgressSnapshot {
    pub round: usize,
    pub nodes_expanded: u64,
    /// Lowest C* found so far; null before the job starts.
    pub best_cost: Option<f64>,
    pub cuts: usize,
    pub elapsed_s: f64,
}

/// A job as stored (the plan result is fetched separately: it can be large).
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    pub id: Uuid,
    /// Insertion order; the list cursor.
    pub seq: i64,
    pub state: JobState,
    /// The request body.
    pub body: Value,
    pub idempotency_key: Option<String>,
    pub created_at: DateTime<Utc>,
    pub started_at: Option<DateTime<Utc>>,
    pub finished_at: Option<DateTime<Utc>>,
    pub progress: Option<ProgressSnapshot>,
    pub error: Option<String>,
    pub cancel_requested: bool,
    /// How many times a worker claimed it (a run that dies keeps its attempt; one handed
    /// back at shutdown does not).
    pub attempts: u32,
    /// The instance running it (while running).
    pub owner: Option<Uuid>,
    /// When the owner's claim runs out unless renewed (while running).
    pub lease_until: Option<DateTime<Utc>>,
    /// The name of the API key that submitted it (None: no keys configured, or a job the
    /// store held before keys existed).
    pub submitted_by: Option<String>,
}

/// A job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: Uuid,
    /// The request body; stored as canonical JSON (object keys sorted), which is also what
    /// an idempotent replay is compared by.
    pub body: Value,
    pub idempotency_key: Option<String>,
    pub created_at: DateTime<Utc>,
    /// The name of the submitting API key (None without keys).
    pub submitted_by: Option<String>,
}

/// What `submit_job` did.
#[derive(Debug, Clone)]
pub enum Submitted {
    Created(JobRecord),
    /// Same Idempotency-Key and body as an earlier job: that job.
    Replayed(JobRecord),
    /// Same Idempotency-Key, another body.
    KeyConflict,
    /// `capacity` jobs are already queued.
    QueueFull,
}

/// A claim on a running job: the instance holding it and until when.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lease {
    pub owner: Uuid,
    pub until: DateTime<Utc>,
}

/// What a progress write found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Renewal {
    /// The owner still runs the job (lease renewed); whether a cancel was requested.
    Held { cancel_requested: bool },
    /// The job is no longer this owner's run (taken back after its lease expired, or
    /// finished): stop, record nothing.
    Lost,
}

/// The end of a run.
#[derive(Debug, Clone)]
pub struct Finish {
    pub state: JobState,
    /// The plan result JSON, kept byte for byte as the worker encoded it (it is served as
    /// is, and a parse and re-encode could move a float by one ulp).
    pub result: Option<String>,
    pub error: Option<String>,
    pub progress: Option<ProgressSnapshot>,
    pub finished_at: DateTime<Utc>,
    /// What the job owes other systems now that it ends, enqueued in the finish's own
    /// transaction (due at `finished_at`), so that a crash right after loses none.
    pub deliveries: Vec<super::outbox::NewDelivery>,
}

/// What a recovery sweep did with running jobs whose lease had expired.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Recovered {
    /// Back on the queue.
    pub requeued: usize,
    /// Claimed `max_attempts` times already: failed.
    pub failed: usize,
}

/// What a retention sweep deleted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Expired {
    pub jobs: usize,
    pub sessions: usize,
    /// Settled deliveries (delivered or failed).
    pub deliveries: usize,
}

/// A feedback session: its request and where its controller stands (the fields of
/// [`FeedbackState`], one column each).
#[derive(Debug, Clone, PartialEq)]
pub struct SessionRecord {
    pub id: Uuid,
    /// The request body.
    pub body: Value,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
    /// Metrics of the initial surface (`metrics::Metrics` as JSON).
    pub initial_metrics: Value,
    pub cuts_done: usize,
    pub initial_cost: f64,
    /// Planner work over all decisions so far.
    pub work: u64,
    /// Decisions that ran the planner (0 for sessions the first release stored).
    pub rounds: usize,
    /// The cut to execute next; None once done.
    pub next_cut: Option<Cut>,
    /// Why the session is done; None while it goes on.
    pub reason: Option<StopReason>,
    /// C* the nominal model predicts if the whole last re-plan were executed.
    pub predicted_cost: f64,
    /// None only for a session the first release stored that has no step yet: its belief is
    /// the problem's initial surface, which the store does not know.
    pub belief: Option<Belief>,
    /// Plant sessions: the true surface `[[x, y, z]]`.
    pub truth: Option<Vec<[f64; 3]>>,
    /// The name of the API key that created it (None without keys).
    pub submitted_by: Option<String>,
    /// The batch to execute before the next observation (`observe_every` above 1; its
    /// first is `next_cut`); empty when one cut is observed at a time.
    pub next_cuts: Vec<Cut>,
    /// The rest of the last plan, which the next step repairs (`replan: repair`).
    pub plan: Vec<Cut>,
}

impl SessionRecord {
    /// A new session whose first decision left the controller in `state`.
    pub fn new(
        id: Uuid,
        body: Value,
        now: DateTime<Utc>,
        initial_metrics: Value,
        state: FeedbackState,
        truth: Option<Vec<[f64; 3]>>,
    ) -> SessionRecord {
        SessionRecord {
            id,
            body,
            created_at: now,
            updated_at: now,
            initial_metrics,
            cuts_done: state.cuts_done,
            initial_cost: state.initial_cost,
            work: state.work,
            rounds: state.rounds,
            next_cut: state.next_cut,
            reason: state.reason,
            predicted_cost: state.predicted_cost,
            belief: Some(state.belief),
            truth,
            submitted_by: None,
            next_cuts: state.next_cuts,
            plan: state.plan,
        }
    }

    /// The controller's state; `initial` is the belief of a session stored without one.
    pub fn feedback_state(&self, initial: impl FnOnce() -> Belief) -> FeedbackState {
        FeedbackState {
            cuts_done: self.cuts_done,
            initial_cost: self.initial_cost,
            work: self.work,
            rounds: self.rounds,
            belief: self.belief.clone().unwrap_or_else(initial),
            next_cut: self.next_cut,
            next_cuts: self.next_cuts.clone(),
            reason: self.reason,
            predicted_cost: self.predicted_cost,
            plan: self.plan.clone(),
            replanned: None,
            // It travels inside the estimator (without identification it is not kept).
            model_check: self
                .belief
                .as_ref()
                .and_then(|b| b.estimator.as_ref()?.check.clone())
                .unwrap_or_default(),
        }
    }
}

/// One executed cut of a session and what came of it.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// 1-based: cuts executed after this step.
    pub step: usize,
    pub at: DateTime<Utc>,
    pub cut: Cut,
    /// The observed surface `[[x, y, z]]`.
    pub observed: Vec<[f64; 3]>,
    /// Metrics of the observed surface (`metrics::Metrics` as JSON).
    pub metrics: Value,
    pub next_cut: Option<Cut>,
    pub reason: Option<StopReason>,
    pub predicted_cost: f64,
    /// Planner work of this decision.
    pub work: u64,
    /// With identification: the tissue estimate this decision planned with and its box.
    pub estimate: Option<EstimateReport>,
    /// The batch this step executed when it was more than `cut` alone (`cut` is its
    /// first); empty otherwise.
    pub cuts: Vec<Cut>,
    /// The batch decided next when more than `next_cut` alone; empty otherwise.
    pub next_cuts: Vec<Cut>,
    /// How this step's decision re-planned; None where it did not plan (a budget ended
    /// it) and in steps stored before plan repair.
    pub replanned: Option<Replan>,
}

/// A step to record and where the controller stands after it (`state.cuts_done` is
/// `step.step`).
#[derive(Debug, Clone, PartialEq)]
pub struct NewStep {
    pub step: StepRecord,
    pub state: FeedbackState,
    /// Plant sessions: the true surface after the cut.
    pub truth: Option<Vec<[f64; 3]>>,
}

/// One entry of the audit log: who (key name, client address) did what to which resource,
/// when, and the HTTP status it ended with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AuditEntry {
    /// Insertion order; the paging cursor.
    pub seq: i64,
    pub entry: NewAudit,
}

/// An audit entry to append.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NewAudit {
    pub at: DateTime<Utc>,
    /// The API key's name; None when no keys are configured.
    pub actor: Option<String>,
    /// The client's IP address as the listener saw it.
    pub client_ip: Option<String>,
    /// What was done: `submit_job`, `cancel_job`, `create_session`, ...
    pub action: String,
    /// The id acted on (a job or session id); None where there is none (an import).
    pub target: Option<String>,
    pub status: u16,
}
