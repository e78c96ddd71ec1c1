//! Feedback sessions: the step-by-step interface a robot drives (SPEC.md 5.3, feedback).
//!
//! A session is its request, the latest observed surface, the cut count and the history;
//! all of it is in the store, so a restart resumes with the same answers (decisions are
//! deterministic: `control::feedback::step` fixes its random draws by seed and step).
//! Each decision runs the planner, on tokio's blocking pool under a semaphore of as many
//! permits as there are workers, beside the job workers (a robot waiting for its next cut
//! does not queue behind plan jobs). If the request goes away (client gone, step timeout)
//! the planner is cancelled and nothing is recorded.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use chrono::Utc;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::sync::{watch, Semaphore};
use uuid::Uuid;

use super::error::ApiError;
use super::metrics::Metrics;
use super::store::{ts, SessionRecord, StepRecord, Store};
use super::{blocking, lock};
use crate::control::feedback::{self, Belief, Decision, FeedbackState, Next};
use crate::control::{ControlSpec, Mode, PlanJob, PlantSpec, StopReason, ValidJob};
use crate::metrics;
use crate::model::problem::{from_json_str, from_value, FieldError, ProblemSpec, ValidationError};
use crate::model::{Cut, Problem, Surface};
use crate::planner::{PlannerSpec, Progress, Steering};

/// `POST /v1/sessions`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionRequest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub problem: Option<ProblemSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<String>,
    #[serde(default)]
    pub planner: PlannerSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// A simulated plant (true tissue parameters, noise): the session is then stepped with
    /// `POST /v1/sessions/{id}/advance`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant: Option<PlantSpec>,
}

impl SessionRequest {
    fn job(&self) -> PlanJob {
        PlanJob {
            problem: self.problem.clone(),
            scenario: self.scenario.clone(),
            planner: self.planner.clone(),
            control: Some(ControlSpec {
                mode: Mode::Feedback,
                plant: self.plant.clone(),
            }),
            seed: self.seed,
        }
    }
}

/// `POST /v1/sessions/{id}/observations`: the measured surface after the last `next_cut`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Observation {
    /// Heights on the problem's grid: row-major, or rows `z[iy][ix]` in 3-D.
    #[serde(default)]
    pub heights: Option<Value>,
    /// The surface points `[[x, y, z]]`, one per grid point, in grid order.
    #[serde(default)]
    pub points: Option<Vec<[f64; 3]>>,
    /// Cuts executed including the one observed (cuts_done + 1). With it, a retried post
    /// of the same step answers the recorded step instead of counting the cut twice.
    #[serde(default)]
    pub step: Option<usize>,
}

/// One step of a session as the API shows it (also the answer to an observation).
#[derive(Debug, Clone, Serialize)]
pub struct StepView {
    pub session_id: Uuid,
    pub step: usize,
    pub at: String,
    /// The cut executed.
    pub cut: Cut,
    /// The observed surface `[[x, y, z]]`.
    pub observed: Value,
    /// Metrics of the observed surface (SPEC.md 4).
    pub metrics: Value,
    pub done: bool,
    pub reason: Option<StopReason>,
    pub next_cut: Option<Cut>,
    /// C* the nominal model predicts if the whole re-plan were executed.
    pub predicted_cost: f64,
    /// Planner work spent on this decision.
    pub work: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SessionLinks {
    #[serde(rename = "self")]
    pub self_: String,
    pub observations: String,
    pub advance: String,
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
    pub cuts_done: usize,
    pub next_cut: Option<Cut>,
    pub done: bool,
    pub reason: Option<StopReason>,
    pub predicted_cost: Option<f64>,
    pub work: u64,
    pub initial_metrics: Value,
    pub history: Vec<StepView>,
    pub links: SessionLinks,
}

/// Cheap fields of a stored session body.
#[derive(Deserialize)]
struct Summary {
    #[serde(default)]
    scenario: Option<String>,
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    planner: Option<Value>,
    #[serde(default)]
    plant: Option<Value>,
}

pub struct Sessions {
    store: Arc<dyn Store>,
    permits: Arc<Semaphore>,
    metrics: Arc<Metrics>,
    shutdown: watch::Receiver<bool>,
    /// Validated jobs of recent sessions (re-validating a 3-D problem per step is waste).
    cache: Mutex<HashMap<Uuid, Arc<ValidJob>>>,
}

const CACHE_MAX: usize = 256;

static NO_PROGRESS: fn(&Progress) = |_| {};

fn to_value<T: Serialize>(v: &T) -> Result<Value, ApiError> {
    serde_json::to_value(v).map_err(ApiError::internal)
}

fn parse_stored(s: &str) -> Value {
    serde_json::from_str(s).unwrap_or(Value::Null)
}

fn step_view(id: Uuid, s: &StepRecord) -> StepView {
    StepView {
        session_id: id,
        step: s.step,
        at: ts(s.at),
        cut: s.cut,
        observed: parse_stored(&s.observed),
        metrics: parse_stored(&s.metrics),
        done: s.reason.is_some(),
        reason: s.reason,
        next_cut: s.next_cut,
        predicted_cost: s.predicted_cost,
        work: s.work,
    }
}

fn session_view(rec: &SessionRecord, steps: &[StepRecord]) -> SessionView {
    let sum: Summary = serde_json::from_str(&rec.body).unwrap_or(Summary {
        scenario: None,
        seed: None,
        planner: None,
        plant: None,
    });
    let planner = sum
        .planner
        .as_ref()
        .and_then(|p| p.get("kind"))
        .and_then(Value::as_str)
        .unwrap_or(PlannerSpec::default().kind())
        .to_string();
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
        scenario: sum.scenario,
        planner,
        seed: sum.seed.unwrap_or(crate::control::DEFAULT_SEED),
        plant: sum.plant.is_some(),
        cuts_done: rec.cuts_done,
        next_cut: rec.next_cut,
        done: rec.reason.is_some(),
        reason: rec.reason,
        predicted_cost: rec.predicted_cost,
        work: rec.work,
        initial_metrics: parse_stored(&rec.initial_metrics),
        history: steps.iter().map(|s| step_view(rec.id, s)).collect(),
        links: SessionLinks {
            observations: format!("{base}/observations"),
            advance: format!("{base}/advance"),
            self_: base,
        },
    }
}

/// Reads an observation into a surface of the problem's points.
fn observed_surface(problem: &Problem, obs: &Observation) -> Result<Surface, ValidationError> {
    let n = problem.len();
    let (nx, ny) = (problem.grid.nx(), problem.grid.ny());
    let mut errors = Vec::new();
    let mut bad = |f: String, m: String| {
        errors.push(FieldError {
            field: f,
            message: m,
        })
    };
    let surface = match (&obs.heights, &obs.points) {
        (Some(_), Some(_)) => {
            return Err(ValidationError::one(
                "points",
                "give either heights or points, not both",
            ))
        }
        (None, None) => {
            return Err(ValidationError::one(
                "heights",
                "required (or give points [[x, y, z]])",
            ))
        }
        (None, Some(pts)) => {
            if pts.len() != n {
                return Err(ValidationError::one(
                    "points",
                    format!(
                        "has {} points but the problem has {n} (one per grid point, in grid order)",
                        pts.len()
                    ),
                ));
            }
            for (i, p) in pts.iter().enumerate() {
                if p.iter().any(|v| !v.is_finite()) {
                    bad(format!("points[{i}]"), "must be finite".into());
                }
            }
            Surface::from_triples(pts)
        }
        (Some(h), None) => {
            let Some(arr) = h.as_array() else {
                return Err(ValidationError::one(
                    "heights",
                    "must be an array of numbers",
                ));
            };
            let mut z = Vec::with_capacity(n);
            let rows = problem.is_3d() && arr.first().is_some_and(Value::is_array);
            if rows {
                if arr.len() != ny {
                    return Err(ValidationError::one(
                        "heights",
                        format!("has {} rows but grid.y has {ny}", arr.len()),
                    ));
                }
                for (iy, row) in arr.iter().enumerate() {
                    match row.as_array() {
                        Some(r) if r.len() == nx => {
                            for (ix, v) in r.iter().enumerate() {
                                match v.as_f64() {
                                    Some(x) if x.is_finite() => z.push(x),
                                    _ => bad(
                                        format!("heights[{iy}][{ix}]"),
                                        format!("must be a finite number, got {v}"),
                                    ),
                                }
                            }
                        }
                        Some(r) => bad(
                            format!("heights[{iy}]"),
                            format!("has {} values but grid.x has {nx}", r.len()),
                        ),
                        None => bad(
                            format!("heights[{iy}]"),
                            "must be an array (one row z[iy][ix])".into(),
                        ),
                    }
                }
            } else {
                if arr.len() != n {
                    return Err(ValidationError::one(
                        "heights",
                        format!(
                            "has {} values but the grid has {n} points (row-major)",
                            arr.len()
                        ),
                    ));
                }
                for (i, v) in arr.iter().enumerate() {
                    match v.as_f64() {
                        Some(x) if x.is_finite() => z.push(x),
                        _ => bad(
                            format!("heights[{i}]"),
                            format!("must be a finite number, got {v}"),
                        ),
                    }
                }
            }
            if z.len() == n {
                Surface::from_grid(&problem.grid, &z)
            } else {
                Surface { points: Vec::new() }
            }
        }
    };
    if errors.is_empty() {
        Ok(surface)
    } else {
        Err(ValidationError { errors })
    }
}

/// Sets the flag when dropped unless disarmed: a request that goes away cancels its step.
struct CancelOnDrop(Arc<AtomicBool>, bool);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        if !self.1 {
            self.0.store(true, Ordering::SeqCst);
        }
    }
}

fn abandoned() -> ApiError {
    ApiError::Unavailable("the step was abandoned before it finished; nothing was recorded".into())
}

impl Sessions {
    pub fn new(
        store: Arc<dyn Store>,
        permits: usize,
        metrics: Arc<Metrics>,
        shutdown: watch::Receiver<bool>,
    ) -> Sessions {
        Sessions {
            store,
            permits: Arc::new(Semaphore::new(permits.max(1))),
            metrics,
            shutdown,
            cache: Mutex::new(HashMap::new()),
        }
    }

    /// Runs planner work `f` on the blocking pool under a permit; cancels it when the
    /// caller goes away and turns a panic into an error.
    async fn plan<T: Send + 'static>(
        &self,
        f: impl FnOnce(&AtomicBool) -> Result<T, ApiError> + Send + 'static,
    ) -> Result<T, ApiError> {
        let permit = self
            .permits
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| ApiError::Unavailable("the service is shutting down".into()))?;
        let flag = Arc::new(AtomicBool::new(false));
        let mut guard = CancelOnDrop(flag.clone(), false);
        let inner = flag.clone();
        let mut handle = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            catch_unwind(AssertUnwindSafe(|| f(&inner)))
        });
        let mut shutdown = self.shutdown.clone();
        let out = tokio::select! {
            r = &mut handle => r,
            _ = async move {
                if shutdown.wait_for(|v| *v).await.is_err() {
                    std::future::pending::<()>().await;
                }
            } => {
                // Shutting down: stop the planner, record nothing.
                flag.store(true, Ordering::SeqCst);
                handle.await
            }
        };
        guard.1 = true;
        match out {
            Ok(Ok(r)) => r,
            Ok(Err(p)) => Err(ApiError::Internal(format!(
                "the planner failed: {}",
                super::jobs::panic_message(p.as_ref())
            ))),
            Err(e) => Err(ApiError::internal(format!("planner task: {e}"))),
        }
    }

    fn cached_job(&self, id: Uuid, body: &str) -> Result<Arc<ValidJob>, ApiError> {
        if let Some(j) = lock(&self.cache).get(&id) {
            return Ok(j.clone());
        }
        let req: SessionRequest = from_json_str(body)?;
        let job = Arc::new(req.job().validate()?);
        let mut c = lock(&self.cache);
        if c.len() >= CACHE_MAX {
            c.clear();
        }
        c.insert(id, job.clone());
        Ok(job)
    }

    /// `POST /v1/sessions`: validates, decides the first cut, stores the session.
    pub async fn create(self: &Arc<Self>, body: Value) -> Result<SessionView, ApiError> {
        let me = self.clone();
        self.plan(move |flag| {
            let canonical = serde_json::to_string(&body).map_err(ApiError::internal)?;
            let req: SessionRequest = super::jobs::parse_request(body)?;
            let job = req.job().validate()?;
            let p = &job.problem;
            let lambda = job.planner.horizon().lambda;
            let start = p.initial_surface();
            let c0 = metrics::cost(p, &start, lambda);
            let m0 = metrics::evaluate(p, &start, &start, lambda);
            let (_, d) = feedback::begin(&job, &me.steering(flag));
            if flag.load(Ordering::SeqCst) {
                return Err(abandoned());
            }
            let (next_cut, reason) = split(&d);
            let now = Utc::now();
            let rec = SessionRecord {
                id: Uuid::new_v4(),
                body: canonical,
                created_at: now,
                updated_at: now,
                cuts_done: 0,
                initial_cost: c0,
                initial_metrics: serde_json::to_string(&m0).map_err(ApiError::internal)?,
                truth: job
                    .plant
                    .as_ref()
                    .map(|_| serde_json::to_string(&start.to_triples()).unwrap_or_default()),
                next_cut,
                reason,
                predicted_cost: Some(d.predicted_cost),
                work: d.work,
            };
            me.store.insert_session(&rec)?;
            lock(&me.cache).insert(rec.id, Arc::new(job));
            tracing::info!(session = %rec.id, "session created");
            Ok(session_view(&rec, &[]))
        })
        .await
    }

    /// Steering for a step: the request's cancel flag, no progress sink (the answer is the
    /// progress); counts the step.
    fn steering<'a>(&self, flag: &'a AtomicBool) -> Steering<'a> {
        self.metrics.session_steps.fetch_add(1, Ordering::Relaxed);
        Steering {
            cancel: flag,
            progress: &NO_PROGRESS,
        }
    }

    async fn record(self: &Arc<Self>, id: Uuid) -> Result<SessionRecord, ApiError> {
        let me = self.clone();
        blocking(move || {
            me.store
                .session(id)?
                .ok_or_else(|| ApiError::not_found("session", id.to_string()))
        })
        .await
    }

    pub async fn get(self: &Arc<Self>, id: Uuid) -> Result<SessionView, ApiError> {
        let me = self.clone();
        blocking(move || {
            let rec = me
                .store
                .session(id)?
                .ok_or_else(|| ApiError::not_found("session", id.to_string()))?;
            let steps = me.store.session_steps(id)?;
            Ok(session_view(&rec, &steps))
        })
        .await
    }

    pub async fn delete(self: &Arc<Self>, id: Uuid) -> Result<(), ApiError> {
        let me = self.clone();
        blocking(move || {
            lock(&me.cache).remove(&id);
            if me.store.delete_session(id)? {
                Ok(())
            } else {
                Err(ApiError::not_found("session", id.to_string()))
            }
        })
        .await
    }

    /// `POST /v1/sessions/{id}/observations`.
    pub async fn observe(self: &Arc<Self>, id: Uuid, body: Value) -> Result<StepView, ApiError> {
        let obs: Observation = from_value(body)?;
        let rec = self.record(id).await?;
        if rec.truth.is_some() {
            return Err(ApiError::Conflict(format!(
                "session {id} is driven by its simulated plant: step it with POST /v1/sessions/{id}/advance"
            )));
        }
        if let Some(replay) = self.replay(&rec, obs.step).await? {
            return Ok(replay);
        }
        let me = self.clone();
        self.plan(move |flag| {
            let job = me.cached_job(id, &rec.body)?;
            let observed = observed_surface(&job.problem, &obs)?;
            me.step(&rec, &job, observed, None, flag)
        })
        .await
    }

    /// `POST /v1/sessions/{id}/advance`: executes the next cut on the session's plant.
    pub async fn advance(self: &Arc<Self>, id: Uuid) -> Result<StepView, ApiError> {
        let rec = self.record(id).await?;
        let Some(truth) = rec.truth.clone() else {
            return Err(ApiError::Conflict(format!(
                "session {id} has no simulated plant: post the measured surface to /v1/sessions/{id}/observations"
            )));
        };
        let me = self.clone();
        self.plan(move |flag| {
            let job = me.cached_job(id, &rec.body)?;
            let Some(plant) = &job.plant else {
                return Err(ApiError::internal("plant session without a plant"));
            };
            let Some(cut) = rec.next_cut else {
                return Err(done_error(&rec));
            };
            let truth: Vec<[f64; 3]> = serde_json::from_str(&truth).map_err(ApiError::internal)?;
            let (truth, observed) = plant.step(&Surface::from_triples(&truth), &cut, rec.cuts_done);
            me.step(&rec, &job, observed, Some(truth), flag)
        })
        .await
    }

    /// An observation's `step` that was recorded already answers that step again.
    async fn replay(
        self: &Arc<Self>,
        rec: &SessionRecord,
        step: Option<usize>,
    ) -> Result<Option<StepView>, ApiError> {
        let Some(step) = step else { return Ok(None) };
        if step == rec.cuts_done + 1 && rec.reason.is_none() {
            return Ok(None);
        }
        if step >= 1 && step <= rec.cuts_done {
            let me = self.clone();
            let id = rec.id;
            let steps = blocking(move || Ok(me.store.session_steps(id)?)).await?;
            if let Some(s) = steps.iter().find(|s| s.step == step) {
                return Ok(Some(step_view(id, s)));
            }
        }
        if rec.reason.is_some() {
            return Err(done_error(rec));
        }
        Err(ApiError::Conflict(format!(
            "step {step} does not follow: the session has {} cut(s) done, so the next observation is step {}",
            rec.cuts_done,
            rec.cuts_done + 1
        )))
    }

    /// Metrics of the observed surface, the next decision, and the record of both.
    fn step(
        &self,
        rec: &SessionRecord,
        job: &ValidJob,
        observed: Surface,
        truth: Option<Surface>,
        flag: &AtomicBool,
    ) -> Result<StepView, ApiError> {
        let Some(cut) = rec.next_cut else {
            return Err(done_error(rec));
        };
        let p = &job.problem;
        let lambda = job.planner.horizon().lambda;
        let m = metrics::evaluate(p, &p.initial_surface(), &observed, lambda);
        let k = rec.cuts_done + 1;
        let before = FeedbackState {
            cuts_done: rec.cuts_done,
            initial_cost: rec.initial_cost,
            work: rec.work,
            rounds: 0,
            belief: Belief::of(&observed),
            next_cut: rec.next_cut,
            reason: rec.reason,
            predicted_cost: rec.predicted_cost.unwrap_or(rec.initial_cost),
        };
        let (_, d) = feedback::step(job, &before, observed.clone(), &self.steering(flag));
        if flag.load(Ordering::SeqCst) {
            return Err(abandoned());
        }
        let (next_cut, reason) = split(&d);
        let triples = observed.to_triples();
        let step = StepRecord {
            step: k,
            at: Utc::now(),
            cut,
            observed: serde_json::to_string(&triples).map_err(ApiError::internal)?,
            metrics: serde_json::to_string(&m).map_err(ApiError::internal)?,
            next_cut,
            reason,
            predicted_cost: d.predicted_cost,
            work: d.work,
        };
        let truth = truth.map(|t| serde_json::to_string(&t.to_triples()).unwrap_or_default());
        if !self
            .store
            .record_step(rec.id, rec.cuts_done, &step, truth.as_deref())?
        {
            return match self.store.session(rec.id)? {
                None => Err(ApiError::not_found("session", rec.id.to_string())),
                Some(now) if now.reason.is_some() => Err(done_error(&now)),
                Some(_) => Err(ApiError::Conflict(format!(
                    "session {} recorded another step meanwhile; fetch it and retry",
                    rec.id
                ))),
            };
        }
        Ok(StepView {
            session_id: rec.id,
            step: k,
            at: ts(step.at),
            cut,
            observed: to_value(&triples)?,
            metrics: to_value(&m)?,
            done: reason.is_some(),
            reason,
            next_cut,
            predicted_cost: d.predicted_cost,
            work: d.work,
        })
    }
}

fn split(d: &Decision) -> (Option<Cut>, Option<StopReason>) {
    match &d.next {
        Next::Cut(c) => (Some(*c), None),
        Next::Done(r) => (None, Some(*r)),
    }
}

fn done_error(rec: &SessionRecord) -> ApiError {
    let why = rec
        .reason
        .and_then(|r| serde_json::to_value(r).ok())
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_else(|| "done".into());
    ApiError::Conflict(format!(
        "session {} is done ({why}): there is no next cut",
        rec.id
    ))
}
