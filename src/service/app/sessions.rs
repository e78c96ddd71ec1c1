//! Feedback sessions: the step-by-step interface a robot drives (docs/model.md, "Receding
//! horizon").
//!
//! A session is its request and the state of its feedback controller
//! ([`FeedbackState`]) plus the history of its steps, all in the store, so a restart
//! resumes with the same answers: a step is load the record, [`feedback::step`], record
//! it, and the step fixes its random draws by seed and step number. Recording is
//! optimistic: it holds only if the session still has the cut count the step started from.
//!
//! Each decision runs the planner under a semaphore of as many permits as there are
//! workers, on a rayon pool of its own (as many threads): the planners' parallel work
//! runs there, not on the pool the plan jobs keep busy, so a robot waiting for its next
//! cut never queues behind plan jobs. `/metrics` shows each decision's time by planner
//! (`ablation_session_step_seconds`). If the request goes away (client gone, step timeout)
//! or the service shuts down, the planner is cancelled and nothing is recorded.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use chrono::Utc;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::sync::Semaphore;
use uuid::Uuid;

use super::{blocking, panic_message, AppError, AppResult, Limits};
use crate::control::feedback::{self, Belief, FeedbackState};
use crate::control::{
    parse_request, ControlSpec, Mode, PlanJob, PlantSpec, Replan, ValidJob, DEFAULT_SEED,
};
use crate::metrics;
use crate::model::problem::{from_value, parse_heights, ProblemSpec, ValidationError};
use crate::model::{Problem, Surface};
use crate::planner::{PlannerSpec, Progress, Steering};
use crate::service::lock;
use crate::service::metrics::Metrics;
use crate::service::shutdown::Shutdown;
use crate::service::store::{NewStep, SessionRecord, SessionStore, StepRecord};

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
    /// [`Sessions::advance`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plant: Option<PlantSpec>,
    /// Identify the tissue online (as a feedback job's `control.identify`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub identify: Option<bool>,
    /// Relative uncertainty of the tissue the identification starts from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainty: Option<f64>,
    /// The sensor's noise sd, mm, when the robot knows it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_std: Option<f64>,
    /// Cuts executed between observations (as a feedback job's `control.observe_every`):
    /// each step then answers the batch `next_cuts` to execute before the next observation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub observe_every: Option<usize>,
    /// Excitation threshold (as a feedback job's `control.excite`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub excite: Option<f64>,
    /// How each step re-plans (as a feedback job's `control.replan`; default `full`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replan: Option<Replan>,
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
                identify: self.identify,
                uncertainty: self.uncertainty,
                noise_std: self.noise_std,
                observe_every: self.observe_every,
                excite: self.excite,
                replan: self.replan,
            }),
            seed: self.seed,
            deadline_s: None,
            callback: None,
            deliver: None,
        }
    }
}

/// The measured surface after the last `next_cut`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Observation {
    /// Heights on the problem's grid: row-major, or rows `z[iy][ix]` in 3-D.
    #[serde(default)]
    pub heights: Option<Value>,
    /// The surface points `[[x, y, z]]`, one per grid point, in grid order.
    #[serde(default)]
    pub points: Option<Vec<[f64; 3]>>,
    /// Cuts executed including those observed (cuts_done + the batch's length; + 1 when one
    /// cut is observed at a time). With it, a retried post of the same step answers the
    /// recorded step instead of counting the cuts twice.
    #[serde(default)]
    pub step: Option<usize>,
}

/// What a session's request says about it, for its reader.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub scenario: Option<String>,
    /// The planner's kind.
    pub planner: String,
    pub seed: u64,
    /// Whether a simulated plant executes the cuts.
    pub plant: bool,
}

/// A session with its latest step (the rest are paged by [`Sessions::steps`]).
#[derive(Debug, Clone)]
pub struct Session {
    pub record: SessionRecord,
    pub summary: Summary,
    pub last_step: Option<StepRecord>,
    /// Steps recorded (observations): fewer than `record.cuts_done` where steps are batches.
    pub steps: usize,
}

/// A page of a session's steps, in order.
#[derive(Debug, Clone)]
pub struct StepPage {
    pub items: Vec<StepRecord>,
    /// The step number to page after for the next page; None on the last.
    pub next_after: Option<usize>,
}

/// The fields of a stored request a reader is shown.
#[derive(Deserialize)]
struct StoredSummary {
    #[serde(default)]
    scenario: Option<String>,
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    planner: Option<StoredPlanner>,
    #[serde(default)]
    plant: Option<Value>,
}

#[derive(Deserialize)]
struct StoredPlanner {
    #[serde(default)]
    kind: Option<String>,
}

fn summary(rec: &SessionRecord) -> AppResult<Summary> {
    let s = StoredSummary::deserialize(&rec.body).map_err(|e| {
        AppError::internal(format!(
            "session {}: the stored request is corrupt: {e}",
            rec.id
        ))
    })?;
    Ok(Summary {
        scenario: s.scenario,
        planner: s
            .planner
            .and_then(|p| p.kind)
            .unwrap_or_else(|| PlannerSpec::default().kind().to_string()),
        seed: s.seed.unwrap_or(DEFAULT_SEED),
        plant: s.plant.is_some(),
    })
}

pub struct Sessions {
    store: Arc<dyn SessionStore>,
    /// The step limit (`max_step`) and the memory limit a new session must fit.
    limits: Limits,
    permits: Arc<Semaphore>,
    /// The session decisions' own rayon pool (None where it could not be built: then
    /// rayon's global pool).
    pool: Option<Arc<rayon::ThreadPool>>,
    metrics: Arc<Metrics>,
    shutdown: Shutdown,
    /// Validated jobs of recent sessions (re-validating a 3-D problem per step is waste).
    cache: Mutex<HashMap<Uuid, Arc<ValidJob>>>,
}

const CACHE_MAX: usize = 256;

static NO_PROGRESS: fn(&Progress) = |_| {};

fn to_value<T: Serialize>(v: &T) -> AppResult<Value> {
    serde_json::to_value(v).map_err(AppError::internal)
}

/// Reads an observation: the problem's points, or heights on its grid (with nulls).
fn observed_surface(
    problem: &Problem,
    obs: &Observation,
) -> Result<feedback::Observation, ValidationError> {
    match (&obs.heights, &obs.points) {
        (Some(_), Some(_)) => Err(ValidationError::one(
            "points",
            "give either heights or points, not both",
        )),
        (None, None) => Err(ValidationError::one(
            "heights",
            "required (or give points [[x, y, z]])",
        )),
        (None, Some(pts)) => {
            let n = problem.len();
            if pts.len() != n {
                return Err(ValidationError::one(
                    "points",
                    format!(
                        "has {} points but the problem has {n} (one per grid point, in grid order)",
                        pts.len()
                    ),
                ));
            }
            let errors: Vec<_> = pts
                .iter()
                .enumerate()
                .filter(|(_, p)| p.iter().any(|v| !v.is_finite()))
                .map(|(i, _)| crate::model::FieldError {
                    field: format!("points[{i}]"),
                    message: "must be finite".into(),
                })
                .collect();
            if errors.is_empty() {
                Ok(Surface::from_triples(pts).into())
            } else {
                Err(ValidationError { errors })
            }
        }
        (Some(h), None) => {
            let z = parse_heights(&problem.grid, h, "heights")?;
            Ok(feedback::Observation::Heights(z))
        }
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

/// The cuts a session executes before its next observation: its batch, else `next_cut`.
fn pending(rec: &SessionRecord) -> Vec<crate::model::Cut> {
    if rec.next_cuts.is_empty() {
        rec.next_cut.into_iter().collect()
    } else {
        rec.next_cuts.clone()
    }
}

fn abandoned() -> AppError {
    AppError::Unavailable("the step was abandoned before it finished; nothing was recorded".into())
}

fn done_error(rec: &SessionRecord) -> AppError {
    let why = rec
        .reason
        .and_then(|r| serde_json::to_value(r).ok())
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_else(|| "done".into());
    AppError::Conflict(format!(
        "session {} is done ({why}): there is no next cut",
        rec.id
    ))
}

impl Sessions {
    pub fn new(
        store: Arc<dyn SessionStore>,
        permits: usize,
        limits: Limits,
        metrics: Arc<Metrics>,
        shutdown: Shutdown,
    ) -> Sessions {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(permits.max(1))
            .thread_name(|i| format!("session-step-{i}"))
            .build()
            .map_err(|e| tracing::warn!(error = %e, "no pool of its own for session steps"))
            .ok()
            .map(Arc::new);
        Sessions {
            store,
            limits,
            permits: Arc::new(Semaphore::new(permits.max(1))),
            pool,
            metrics,
            shutdown,
            cache: Mutex::new(HashMap::new()),
        }
    }

    /// Runs planner work `f` on the blocking pool under a permit; cancels it when the
    /// caller goes away or the service shuts down, and turns a panic into an error.
    async fn plan<T: Send + 'static>(
        &self,
        f: impl FnOnce(&AtomicBool) -> AppResult<T> + Send + 'static,
    ) -> AppResult<T> {
        let permit = self
            .permits
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| AppError::Unavailable("the service is shutting down".into()))?;
        let flag = Arc::new(AtomicBool::new(false));
        let mut guard = CancelOnDrop(flag.clone(), false);
        let inner = flag.clone();
        let pool = self.pool.clone();
        let mut handle = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            catch_unwind(AssertUnwindSafe(|| match &pool {
                Some(pool) => pool.install(|| f(&inner)),
                None => f(&inner),
            }))
        });
        let out = tokio::select! {
            r = &mut handle => r,
            _ = self.shutdown.cancelled() => {
                // Shutting down: stop the planner, record nothing.
                flag.store(true, Ordering::SeqCst);
                handle.await
            }
        };
        guard.1 = true;
        match out {
            Ok(Ok(r)) => r,
            Ok(Err(p)) => Err(AppError::Internal(format!(
                "the planner failed: {}",
                panic_message(p.as_ref())
            ))),
            Err(e) => Err(AppError::internal(format!("planner task: {e}"))),
        }
    }

    /// Steering for a decision: the request's cancel flag, the step limit from now, no
    /// progress sink (the answer is the progress); counts the decision. Past the limit the
    /// re-plan stops and the step answers with the first cut of the best plan found so far
    /// (or ends the session, `deadline`, when that plan improves nothing).
    fn steering<'a>(&self, flag: &'a AtomicBool) -> Steering<'a> {
        self.metrics.session_steps.inc();
        Steering {
            cancel: flag,
            progress: &NO_PROGRESS,
            deadline: Instant::now().checked_add(self.limits.max_step),
        }
    }

    fn cached_job(&self, rec: &SessionRecord) -> AppResult<Arc<ValidJob>> {
        if let Some(j) = lock(&self.cache).get(&rec.id) {
            return Ok(j.clone());
        }
        let req: SessionRequest = from_value(rec.body.clone())?;
        let job = Arc::new(req.job().validate()?);
        let mut c = lock(&self.cache);
        if c.len() >= CACHE_MAX {
            c.clear();
        }
        c.insert(rec.id, job.clone());
        Ok(job)
    }

    /// Validates, decides the first cut, stores the session (made by the API key named
    /// `submitted_by`).
    pub async fn create(
        self: &Arc<Self>,
        body: Value,
        submitted_by: Option<String>,
    ) -> AppResult<Session> {
        let me = self.clone();
        self.plan(move |flag| {
            let req: SessionRequest = parse_request(body.clone())?;
            let job = req.job().validate()?;
            me.limits.admit(&job)?;
            let p = &job.problem;
            let start = p.initial_surface();
            let m0 = metrics::evaluate(p, &start, &start, job.planner.horizon().lambda);
            let (state, _) = feedback::begin(&job, &me.steering(flag));
            if flag.load(Ordering::SeqCst) {
                return Err(abandoned());
            }
            let truth = job.plant.as_ref().map(|_| start.to_triples());
            let mut rec = SessionRecord::new(
                Uuid::new_v4(),
                body,
                Utc::now(),
                to_value(&m0)?,
                state,
                truth,
            );
            rec.submitted_by = submitted_by;
            me.store.insert_session(&rec)?;
            lock(&me.cache).insert(rec.id, Arc::new(job));
            tracing::info!(session = %rec.id, "session created");
            Ok(Session {
                summary: summary(&rec)?,
                record: rec,
                last_step: None,
                steps: 0,
            })
        })
        .await
    }

    fn record(&self, id: Uuid) -> AppResult<SessionRecord> {
        self.store
            .session(id)?
            .ok_or_else(|| AppError::not_found("session", id.to_string()))
    }

    pub async fn get(self: &Arc<Self>, id: Uuid) -> AppResult<Session> {
        let me = self.clone();
        blocking(move || {
            let record = me.record(id)?;
            let last_step = me.store.last_session_step(id)?;
            let steps = me.store.session_step_count(id)?;
            Ok(Session {
                summary: summary(&record)?,
                record,
                last_step,
                steps,
            })
        })
        .await
    }

    /// The name of the API key that created a session (without reading its steps): what an
    /// ownership check needs.
    pub async fn submitted_by(self: &Arc<Self>, id: Uuid) -> AppResult<Option<String>> {
        let me = self.clone();
        blocking(move || Ok(me.record(id)?.submitted_by)).await
    }

    /// At most `limit` steps after step `after`; 404 for an unknown session.
    pub async fn steps(
        self: &Arc<Self>,
        id: Uuid,
        after: usize,
        limit: usize,
    ) -> AppResult<StepPage> {
        let me = self.clone();
        blocking(move || {
            let record = me.record(id)?;
            let items = me.store.session_steps_page(id, after, limit)?;
            // Step k is the k-th cut: there is more while the last one shown is not the last.
            let next_after = items
                .last()
                .map(|s| s.step)
                .filter(|&last| items.len() == limit && last < record.cuts_done);
            Ok(StepPage { items, next_after })
        })
        .await
    }

    pub async fn delete(self: &Arc<Self>, id: Uuid) -> AppResult<()> {
        let me = self.clone();
        blocking(move || {
            lock(&me.cache).remove(&id);
            if me.store.delete_session(id)? {
                Ok(())
            } else {
                Err(AppError::not_found("session", id.to_string()))
            }
        })
        .await
    }

    /// The measured surface after the last cut: metrics, and the next cut or done.
    pub async fn observe(self: &Arc<Self>, id: Uuid, body: Value) -> AppResult<StepRecord> {
        let obs: Observation = from_value(body)?;
        let me = self.clone();
        let rec = blocking(move || me.record(id)).await?;
        if rec.truth.is_some() {
            return Err(AppError::Conflict(format!(
                "session {id} is driven by its simulated plant: step it with POST /v1/sessions/{id}/advance"
            )));
        }
        if let Some(replay) = self.replay(&rec, obs.step).await? {
            return Ok(replay);
        }
        let me = self.clone();
        self.plan(move |flag| {
            let job = me.cached_job(&rec)?;
            let observed = observed_surface(&job.problem, &obs)?;
            me.step(&rec, &job, observed, None, flag)
        })
        .await
    }

    /// Executes the next cut on the session's plant and decides the one after.
    pub async fn advance(self: &Arc<Self>, id: Uuid) -> AppResult<StepRecord> {
        let me = self.clone();
        let rec = blocking(move || me.record(id)).await?;
        let Some(truth) = rec.truth.clone() else {
            return Err(AppError::Conflict(format!(
                "session {id} has no simulated plant: post the measured surface to /v1/sessions/{id}/observations"
            )));
        };
        let me = self.clone();
        self.plan(move |flag| {
            let job = me.cached_job(&rec)?;
            let Some(plant) = &job.plant else {
                return Err(AppError::internal("plant session without a plant"));
            };
            let batch = pending(&rec);
            if batch.is_empty() {
                return Err(done_error(&rec));
            }
            // The whole batch runs, then one measurement (noise stream of the last cut).
            let truth = batch
                .iter()
                .enumerate()
                .fold(Surface::from_triples(&truth), |t, (i, c)| {
                    plant.execute(&t, c, rec.cuts_done + i)
                });
            let observed = plant.observe(&truth, rec.cuts_done + batch.len() - 1);
            me.step(&rec, &job, observed, Some(truth), flag)
        })
        .await
    }

    /// An observation's `step` that was recorded already answers that step again.
    async fn replay(
        self: &Arc<Self>,
        rec: &SessionRecord,
        step: Option<usize>,
    ) -> AppResult<Option<StepRecord>> {
        let Some(step) = step else { return Ok(None) };
        let next = rec.cuts_done + pending(rec).len().max(1);
        if step == next && rec.reason.is_none() {
            return Ok(None);
        }
        if step >= 1 && step <= rec.cuts_done {
            let me = self.clone();
            let id = rec.id;
            let steps = blocking(move || Ok(me.store.session_steps_page(id, step - 1, 1)?)).await?;
            if let Some(s) = steps.into_iter().find(|s| s.step == step) {
                return Ok(Some(s));
            }
        }
        if rec.reason.is_some() {
            return Err(done_error(rec));
        }
        Err(AppError::Conflict(format!(
            "step {step} does not follow: the session has {} cut(s) done, so the next observation is step {next}",
            rec.cuts_done,
        )))
    }

    /// Metrics of the observed surface, the next decision, and the record of both.
    fn step(
        &self,
        rec: &SessionRecord,
        job: &ValidJob,
        observed: feedback::Observation,
        truth: Option<Surface>,
        flag: &AtomicBool,
    ) -> AppResult<StepRecord> {
        let batch = pending(rec);
        let Some(&cut) = batch.first() else {
            return Err(done_error(rec));
        };
        let p = &job.problem;
        let before: FeedbackState = rec.feedback_state(|| Belief::of(&p.initial_surface()));
        let points = match &observed {
            feedback::Observation::Points(s) => Some(s.clone()),
            feedback::Observation::Heights(_) => None,
        };
        let t0 = Instant::now();
        let (state, d) = feedback::step(job, &before, observed, &self.steering(flag));
        self.metrics
            .record_session_step(job.planner.kind(), t0.elapsed());
        if flag.load(Ordering::SeqCst) {
            return Err(abandoned());
        }
        // Heights are read into the belief: its points are what was observed, as the
        // controller understands the measurement (a missing height is no measurement).
        let observed = points.unwrap_or_else(|| state.belief.surface());
        let m = metrics::evaluate(
            p,
            &p.initial_surface(),
            &observed,
            job.planner.horizon().lambda,
        );
        let triples = observed.to_triples();
        let step = StepRecord {
            step: state.cuts_done,
            at: Utc::now(),
            cut,
            observed: triples,
            metrics: to_value(&m)?,
            next_cut: state.next_cut,
            reason: state.reason,
            predicted_cost: d.predicted_cost,
            work: d.work,
            estimate: state.estimate(),
            cuts: if batch.len() > 1 { batch } else { Vec::new() },
            next_cuts: state.next_cuts.clone(),
            replanned: d.replanned,
        };
        let new = NewStep {
            step,
            state,
            truth: truth.map(|t| t.to_triples()),
        };
        if !self.store.record_step(rec.id, rec.cuts_done, &new)? {
            return match self.store.session(rec.id)? {
                None => Err(AppError::not_found("session", rec.id.to_string())),
                Some(now) if now.reason.is_some() => Err(done_error(&now)),
                Some(_) => Err(AppError::Conflict(format!(
                    "session {} recorded another step meanwhile; fetch it and retry",
                    rec.id
                ))),
            };
        }
        Ok(new.step)
    }
}
