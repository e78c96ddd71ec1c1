//! The JSON shapes of the API's resources (`openapi/openapi.yaml` describes each) and
//! their links, made from what the application returns.

use serde::Serialize;
use serde_json::Value;
use uuid::Uuid;

use crate::control::identify::EstimateReport;
use crate::control::StopReason;
use crate::model::Cut;
use crate::service::app::{
    ts, AuditEntry, Job, JobList, JobState, ProgressSnapshot, Session, StepPage, StepRecord,
};
use crate::service::store::{DeliveryRecord, DeliveryState, DeliveryTarget};

/// Links of a job resource.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JobLinks {
    #[serde(rename = "self")]
    pub self_: String,
    pub result: String,
    pub events: String,
}

/// The job resource.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JobView {
    pub id: Uuid,
    pub state: JobState,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub progress: ProgressSnapshot,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub cancel_requested: bool,
    /// How many times a worker has claimed the job.
    pub attempts: u32,
    /// The scenario the request names; null for an inline problem.
    pub scenario: Option<String>,
    /// The planner kind the request names; null for the default.
    pub planner: Option<String>,
    /// The name of the API key that submitted it; null without keys.
    pub submitted_by: Option<String>,
    /// What the job owes other systems (`callback`, `deliver`) and how far each got: on
    /// `GET /v1/jobs/{id}`, empty until the job ends; left out of lists.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deliveries: Option<Vec<DeliveryView>>,
    pub links: JobLinks,
}

/// One delivery of a job.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeliveryView {
    /// Also the `webhook-id` of every attempt of a webhook.
    pub id: Uuid,
    pub target: DeliveryTarget,
    /// The DICOM export a `dicomweb` delivery stores (`rtstruct`, `seg`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub format: Option<String>,
    pub state: DeliveryState,
    /// Attempts made so far (one under way included).
    pub attempts: u32,
    /// When the next attempt is due; null once delivered or failed.
    pub next_attempt_at: Option<String>,
    /// What the receiver answered to the last failed attempt (status and the start of its
    /// body), or why the delivery cannot be made.
    pub last_error: Option<String>,
    pub delivered_at: Option<String>,
    /// A delivered DICOMweb store: the SOP Instance UID the PACS stored.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sop_instance_uid: Option<String>,
}

impl From<&DeliveryRecord> for DeliveryView {
    fn from(d: &DeliveryRecord) -> DeliveryView {
        DeliveryView {
            id: d.id,
            target: d.target,
            format: d.format.clone(),
            state: d.state,
            attempts: d.attempts,
            next_attempt_at: (d.state == DeliveryState::Pending).then(|| ts(d.due_at)),
            last_error: d.error.clone(),
            delivered_at: d.delivered_at.map(ts),
            sop_instance_uid: d.sop_instance_uid.clone(),
        }
    }
}

/// The URL of a job.
pub fn job_url(id: Uuid) -> String {
    format!("/v1/jobs/{id}")
}

impl From<&Job> for JobView {
    fn from(j: &Job) -> JobView {
        JobView::of(j.clone())
    }
}

impl JobView {
    /// The view of a job the caller no longer needs (its strings move, not copied).
    pub fn of(j: Job) -> JobView {
        let base = job_url(j.id);
        JobView {
            id: j.id,
            state: j.state,
            created_at: ts(j.created_at),
            started_at: j.started_at.map(ts),
            finished_at: j.finished_at.map(ts),
            progress: j.progress,
            error: j.error,
            cancel_requested: j.cancel_requested,
            attempts: j.attempts,
            scenario: j.scenario,
            planner: j.planner,
            submitted_by: j.submitted_by,
            deliveries: None,
            links: JobLinks {
                result: format!("{base}/result"),
                events: format!("{base}/events"),
                self_: base,
            },
        }
    }
}

/// A page of `GET /v1/jobs`: `items`, as every paged list names its array.
#[derive(Debug, Serialize)]
pub struct JobPage {
    pub items: Vec<JobView>,
    pub next_cursor: Option<String>,
}

impl From<&JobList> for JobPage {
    fn from(l: &JobList) -> JobPage {
        JobPage {
            items: l.jobs.iter().map(JobView::from).collect(),
            next_cursor: l.next_cursor.map(|s| s.to_string()),
        }
    }
}

/// A stored batch as shown: the batch, else the next cut alone, else nothing.
fn batch(next: Option<Cut>, batch: &[Cut]) -> Vec<Cut> {
    if batch.is_empty() {
        next.into_iter().collect()
    } else {
        batch.to_vec()
    }
}

/// One step of a session (also the answer to an observation).
#[derive(Debug, Clone, Serialize)]
pub struct StepView {
    pub session_id: Uuid,
    pub step: usize,
    pub at: String,
    /// The cut executed (the first of `cuts`).
    pub cut: Cut,
    /// Every cut this step executed before its observation, in order: `cut` alone unless
    /// the session observes every n cuts (`observe_every`).
    pub cuts: Vec<Cut>,
    /// The observed surface `[[x, y, z]]`.
    pub observed: Vec<[f64; 3]>,
    /// Metrics of the observed surface.
    pub metrics: Value,
    pub done: bool,
    pub reason: Option<StopReason>,
    pub next_cut: Option<Cut>,
    /// The cuts to execute before the next observation, in order (`next_cut` is the first;
    /// more than one with `observe_every` above 1); empty once done.
    pub next_cuts: Vec<Cut>,
    /// C* the nominal model predicts if the whole re-plan were executed.
    pub predicted_cost: f64,
    /// Planner work spent on this decision.
    pub work: u64,
    /// With identification: the tissue estimate this decision planned with and the credible
    /// box its cut was kept safe for; null without.
    pub estimate: Option<EstimateReport>,
    /// How this decision re-planned (`repair` or `full`); null where no plan ran.
    pub replanned: Option<crate::control::Replan>,
    /// With identification: the model check after this observation (docs/model.md 5.6).
    pub model_check: Option<crate::control::model_check::ModelCheckReport>,
}

impl StepView {
    pub fn of(session_id: Uuid, s: &StepRecord) -> StepView {
        StepView {
            session_id,
            step: s.step,
            at: ts(s.at),
            cut: s.cut,
            cuts: if s.cuts.is_empty() {
                vec![s.cut]
            } else {
                s.cuts.clone()
            },
            observed: s.observed.clone(),
            metrics: s.metrics.clone(),
            done: s.reason.is_some(),
            reason: s.reason,
            next_cut: s.next_cut,
            next_cuts: batch(s.next_cut, &s.next_cuts),
            predicted_cost: s.predicted_cost,
            work: s.work,
            estimate: s.estimate,
            replanned: s.replanned,
            model_check: s.estimate.and_then(|e| e.model_check),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SessionLinks {
    #[serde(rename = "self")]
    pub self_: String,
    pub observations: String,
    pub advance: String,
    /// The steps, paged (`?limit=N&after=K`).
    pub steps: String,
}

/// The session resource.
#[derive(Debug, Clone, Serialize)]
pub struct SessionView {
    pub id: Uuid,
    /// `active` or `done`.
    pub state: &'static str,
    pub created_at: String,
    pub updated_at: String,
    pub scenario: Option<String>,
    pub planner: String,
    pub seed: u64,
    /// Whether a simulated plant executes the cuts (`/advance`).
    pub plant: bool,
    /// The name of the API key that created it; null without keys.
    pub submitted_by: Option<String>,
    pub cuts_done: usize,
    pub next_cut: Option<Cut>,
    /// The cuts to execute before the next observation (`next_cut` first); empty once done.
    pub next_cuts: Vec<Cut>,
    pub done: bool,
    pub reason: Option<StopReason>,
    pub predicted_cost: Option<f64>,
    pub work: u64,
    pub initial_metrics: Value,
    /// With identification: the current tissue estimate and its credible box; null without.
    pub identification: Option<EstimateReport>,
    /// The latest step; null before the first. The others: `links.steps`.
    pub last_step: Option<StepView>,
    /// Steps recorded so far, one per observation (the items of `links.steps`): fewer than
    /// `cuts_done` where a step executes a batch (`observe_every`).
    pub observations: usize,
    /// Deprecated, kept for the clients that read it: `cuts_done` (what it always counted;
    /// the number of steps only when every step executes one cut).
    pub steps_total: usize,
    pub links: SessionLinks,
}

/// A page of `GET /v1/sessions/{id}/steps`.
#[derive(Debug, Clone, Serialize)]
pub struct StepPageView {
    pub items: Vec<StepView>,
    /// The URL of the next page; null on the last.
    pub next: Option<String>,
}

impl StepPageView {
    pub fn of(session_id: Uuid, page: &StepPage, limit: usize) -> StepPageView {
        StepPageView {
            items: page
                .items
                .iter()
                .map(|s| StepView::of(session_id, s))
                .collect(),
            next: page
                .next_after
                .map(|k| format!("/v1/sessions/{session_id}/steps?limit={limit}&after={k}")),
        }
    }
}

impl From<&Session> for SessionView {
    fn from(s: &Session) -> SessionView {
        let (rec, sum) = (&s.record, &s.summary);
        let base = format!("/v1/sessions/{}", rec.id);
        SessionView {
            id: rec.id,
            state: if rec.reason.is_some() {
                "done"
            } else {
                "active"
            },
            created_at: ts(rec.created_at),
            updated_at: ts(rec.updated_at),
            scenario: sum.scenario.clone(),
            planner: sum.planner.clone(),
            seed: sum.seed,
            plant: sum.plant,
            submitted_by: rec.submitted_by.clone(),
            cuts_done: rec.cuts_done,
            next_cut: rec.next_cut,
            next_cuts: batch(rec.next_cut, &rec.next_cuts),
            done: rec.reason.is_some(),
            reason: rec.reason,
            predicted_cost: Some(rec.predicted_cost),
            work: rec.work,
            initial_metrics: rec.initial_metrics.clone(),
            identification: rec
                .belief
                .as_ref()
                .and_then(|b| b.estimator.as_ref())
                .map(|e| EstimateReport {
                    model_check: e.check.as_ref().map(|c| c.report()),
                    ..EstimateReport::from(&e.estimate())
                }),
            last_step: s.last_step.as_ref().map(|st| StepView::of(rec.id, st)),
            observations: s.steps,
            steps_total: rec.cuts_done,
            links: SessionLinks {
                observations: format!("{base}/observations"),
                advance: format!("{base}/advance"),
                steps: format!("{base}/steps"),
                self_: base,
            },
        }
    }
}

/// One entry of the audit log.
#[derive(Debug, Clone, Serialize)]
pub struct AuditView {
    pub seq: i64,
    pub at: String,
    /// The API key's name; null without keys.
    pub actor: Option<String>,
    pub client_ip: Option<String>,
    pub action: String,
    pub target: Option<String>,
    pub status: u16,
}

/// A page of `GET /v1/audit`, oldest first; `next` is the URL of the next page.
#[derive(Debug, Clone, Serialize)]
pub struct AuditPage {
    pub entries: Vec<AuditView>,
    pub next: Option<String>,
}

impl AuditPage {
    pub fn of(entries: &[AuditEntry], next: Option<i64>, limit: usize) -> AuditPage {
        AuditPage {
            entries: entries
                .iter()
                .map(|e| AuditView {
                    seq: e.seq,
                    at: ts(e.entry.at),
                    actor: e.entry.actor.clone(),
                    client_ip: e.entry.client_ip.clone(),
                    action: e.entry.action.clone(),
                    target: e.entry.target.clone(),
                    status: e.entry.status,
                })
                .collect(),
            next: next.map(|seq| format!("/v1/audit?limit={limit}&after={seq}")),
        }
    }
}
