//! Plan jobs: submission, reads, cancellation and watching. The worker pool that runs them
//! is [`super::workers`].
//!
//! The queue lives in the store: a submission commits a queued row and rings the workers'
//! doorbell. While a job runs here its progress is held in memory ([`super::live`]) and
//! written to the store every `progress_flush`. Cancelling sets the job's flag; the planner
//! returns its best plan so far. A shutdown sets the same flag without the user's mark, and
//! the job goes back to the queue.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use chrono::{DateTime, Utc};
use serde_json::Value;
use tokio::sync::watch;
use uuid::Uuid;

use super::cache::StatusCache;
use super::live::Hub;
use super::workers::{Doorbell, Stop};
use super::{blocking, AppError, AppResult};
use crate::control::{parse_request, run_plan, PlanJob};
use crate::model::problem::from_value;
use crate::planner::{Progress, Steering};
use crate::service::metrics::Metrics;
use crate::service::store::{
    JobRecord, JobState, NewJob, ProgressSnapshot, Store, StoreError, Submitted,
};

/// A job left running by this many dead processes is marked failed instead of re-run.
pub const MAX_ATTEMPTS: u32 = 3;
/// How long a client should wait before resubmitting to a full queue.
pub const RETRY_AFTER: Duration = Duration::from_secs(5);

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
}

/// A page of jobs, newest first.
#[derive(Debug, Clone)]
pub struct JobList {
    pub jobs: Vec<Job>,
    /// The seq to list before for the next page; None on the last.
    pub next_cursor: Option<i64>,
}

/// How the queue and its workers run.
#[derive(Debug, Clone, Copy)]
pub struct JobsConfig {
    /// Worker threads; 0 queues jobs without running them.
    pub workers: usize,
    /// Most jobs waiting in the queue.
    pub capacity: usize,
    /// How often a running job's progress is written to the store (which renews its lease).
    pub progress_flush: Duration,
    /// How long a claim on a running job lasts unless renewed.
    pub lease: Duration,
    /// Scheduling of the worker threads (see [`crate::service::lower_priority`]).
    pub planner: crate::service::PlannerPriority,
    /// Deadline cap, memory limit, retention.
    pub limits: super::Limits,
}

/// The job side of the service.
pub struct Jobs {
    pub(super) store: Arc<dyn Store>,
    pub(super) hub: Hub,
    /// What status reads answer from.
    pub(super) cache: StatusCache,
    pub(super) bell: Doorbell,
    /// Wakes the live-sync thread when the store says another instance changed a job.
    pub(super) sync_bell: Doorbell,
    /// Wakes the lease keeper at shutdown.
    pub(super) stop: Stop,
    pub(super) stopping: AtomicBool,
    pub(super) busy: AtomicUsize,
    pub(super) metrics: Arc<Metrics>,
    /// What jobs may ask to have delivered, and what a finished one owes.
    pub(super) outbound: Arc<dyn super::Outbound>,
    pub(super) threads: Mutex<Vec<JoinHandle<()>>>,
    pub(super) cfg: JobsConfig,
    /// This process's instance id: the owner of the jobs its workers claim.
    pub instance: Uuid,
}

/// The plan of a job cancelled before it ran: no cuts, the initial surface, stop reason
/// `cancelled`. The planner is not called (the cancel flag is set from the start).
fn empty_plan(body: &Value) -> Result<String, String> {
    let job: PlanJob = from_value(body.clone()).map_err(|e| e.to_string())?;
    let valid = job.validate().map_err(|e| e.to_string())?;
    let flag = AtomicBool::new(true);
    let sink = |_: &Progress| {};
    let r = run_plan(&valid, &Steering::new(&flag, &sink));
    serde_json::to_string(&r).map_err(|e| e.to_string())
}

impl Jobs {
    /// Takes back the jobs whose lease expired (their owner died) and starts the workers
    /// and the lease keeper.
    pub fn start(
        store: Arc<dyn Store>,
        cfg: JobsConfig,
        outbound: Arc<dyn super::Outbound>,
        metrics: Arc<Metrics>,
    ) -> Result<Arc<Jobs>, StoreError> {
        let r = store.recover_expired(MAX_ATTEMPTS, Utc::now())?;
        if r.requeued + r.failed > 0 {
            tracing::info!(
                requeued = r.requeued,
                failed = r.failed,
                "recovered jobs whose owner's lease had expired"
            );
        }
        let jobs = Arc::new(Jobs {
            store,
            hub: Hub::default(),
            cache: StatusCache::default(),
            bell: Doorbell::default(),
            sync_bell: Doorbell::default(),
            stop: Stop::default(),
            stopping: AtomicBool::new(false),
            busy: AtomicUsize::new(0),
            metrics,
            outbound,
            threads: Mutex::new(Vec::new()),
            cfg,
            instance: Uuid::new_v4(),
        });
        jobs.spawn_threads()?;
        jobs.listen();
        Ok(jobs)
    }

    pub fn workers(&self) -> usize {
        self.cfg.workers
    }

    pub fn capacity(&self) -> usize {
        self.cfg.capacity
    }

    pub fn busy(&self) -> usize {
        self.busy.load(Ordering::Relaxed)
    }

    pub fn is_stopping(&self) -> bool {
        self.stopping.load(Ordering::SeqCst)
    }

    /// Validates and enqueues a job on behalf of the API key named `submitted_by`. Returns
    /// it and whether it was an idempotent replay of an earlier submission.
    pub async fn submit(
        self: &Arc<Self>,
        body: Value,
        idempotency_key: Option<String>,
        submitted_by: Option<String>,
    ) -> AppResult<(Job, bool)> {
        if self.is_stopping() {
            return Err(AppError::Unavailable("the service is shutting down".into()));
        }
        let me = self.clone();
        let out = blocking(move || {
            let job: PlanJob = parse_request(body.clone())?;
            let valid = job.validate();
            // Every bad field at once: the deliveries' beside the plan's.
            match (valid, me.outbound.admit(&job)) {
                (Ok(v), Ok(())) => {
                    me.cfg.limits.admit(&v)?;
                }
                (Err(mut e), Err(d)) => {
                    e.errors.extend(d.errors);
                    return Err(e.into());
                }
                (Err(e), _) | (_, Err(e)) => return Err(e.into()),
            }
            let new = NewJob {
                id: Uuid::new_v4(),
                body,
                idempotency_key: idempotency_key.clone(),
                created_at: Utc::now(),
                submitted_by,
            };
            match me.store.submit_job(new, me.cfg.capacity)? {
                Submitted::Created(r) => {
                    let job = Job::of(&r, Utc::now());
                    me.cache.put(job.clone());
                    Ok((job, false))
                }
                Submitted::Replayed(r) => Ok((me.live(&r), true)),
                Submitted::KeyConflict => Err(AppError::IdempotencyMismatch(
                    idempotency_key.unwrap_or_default(),
                )),
                Submitted::QueueFull => Err(AppError::QueueFull {
                    capacity: me.cfg.capacity,
                    retry_after: RETRY_AFTER,
                }),
            }
        })
        .await?;
        if !out.1 {
            tracing::info!(job = %out.0.id, "job queued");
            self.bell.ring(false);
        }
        Ok(out)
    }

    /// The job of a record, with the live progress when a worker here runs it.
    pub fn live(&self, rec: &JobRecord) -> Job {
        let mut v = Job::of(rec, Utc::now());
        if rec.state == JobState::Running {
            if let Some(l) = self.hub.get(rec.id) {
                let live = l.tx.borrow();
                if live.state == JobState::Running {
                    v.progress = live.progress;
                    v.cancel_requested |= live.cancel_requested;
                }
            }
        }
        v
    }

    pub(super) fn record(&self, id: Uuid) -> AppResult<JobRecord> {
        self.store
            .job(id)?
            .ok_or_else(|| AppError::not_found("job", id.to_string()))
    }

    /// The request body job `id` was submitted with (so a client can draw its problem).
    /// The body as a `PlanJob` document: the stored form writes absent options as `null`
    /// (`"problem": null` beside a scenario), which the document spells by leaving them out.
    pub async fn request(self: &Arc<Self>, id: Uuid) -> AppResult<serde_json::Value> {
        let me = self.clone();
        blocking(move || Ok(without_nulls(me.record(id)?.body))).await
    }

    /// A job's status: from memory (the live snapshot of a run here, else the status
    /// cache) without touching the store; on a miss from the store, filling the cache.
    pub async fn get(self: &Arc<Self>, id: Uuid) -> AppResult<Job> {
        if let Some(job) = self.cached(id) {
            return Ok(job);
        }
        let me = self.clone();
        blocking(move || {
            let token = me.cache.token();
            let rec = me.record(id)?;
            me.cache.fill(token, Job::of(&rec, Utc::now()));
            Ok(me.live(&rec))
        })
        .await
    }

    /// The job as this instance knows it without asking the store: a run here answers
    /// from its live snapshot, anything else from the status cache (a running job's
    /// elapsed time counted to now).
    pub fn cached(&self, id: Uuid) -> Option<Job> {
        if let Some(l) = self.hub.get(id) {
            if l.running_here.load(Ordering::SeqCst) {
                let v = l.tx.borrow().clone();
                if v.state == JobState::Running {
                    return Some(v);
                }
            }
        }
        let mut job = self.cache.get(id)?;
        if job.state == JobState::Running {
            if let Some(s) = job.started_at {
                job.progress.elapsed_s =
                    ((Utc::now() - s).num_milliseconds().max(0) as f64) / 1000.0;
            }
        }
        Some(job)
    }

    /// Publishes a job's final view: to the status cache first, then to its watchers (who
    /// may read the status right after the last snapshot).
    pub(super) fn publish_final(&self, job: Job) {
        self.cache.put(job.clone());
        self.hub.finish(job.id, job);
    }

    /// Forgets a job whose cached view may be stale (the store could not be read back).
    pub(super) fn forget_cached(&self, id: Uuid) {
        self.cache.forget(id);
    }

    pub async fn list(
        self: &Arc<Self>,
        state: Option<JobState>,
        limit: usize,
        before: Option<i64>,
    ) -> AppResult<JobList> {
        let me = self.clone();
        blocking(move || {
            let recs = me.store.list_jobs(state, limit, before)?;
            let next_cursor = if recs.len() == limit {
                recs.last().map(|r| r.seq)
            } else {
                None
            };
            Ok(JobList {
                jobs: recs.iter().map(|r| me.live(r)).collect(),
                next_cursor,
            })
        })
        .await
    }

    /// The plan result JSON of a finished job.
    pub async fn result(self: &Arc<Self>, id: Uuid) -> AppResult<String> {
        let me = self.clone();
        blocking(move || {
            let rec = me.record(id)?;
            let result = match rec.state {
                JobState::Queued | JobState::Running => {
                    return Err(AppError::Conflict(format!(
                        "job {id} is {}: its result is available once it has finished",
                        rec.state.as_str()
                    )))
                }
                JobState::Succeeded | JobState::Cancelled => me.store.job_result(id)?,
                JobState::Failed => None,
            };
            match (result, rec.state) {
                (Some(json), _) => Ok(json),
                (None, JobState::Succeeded) => Err(AppError::internal(format!(
                    "job {id} finished without a stored result"
                ))),
                (None, state) => Err(AppError::Conflict(format!(
                    "job {id} {} and has no result: {}",
                    state.as_str(),
                    rec.error.unwrap_or_default()
                ))),
            }
        })
        .await
    }

    /// Cancels a job: a queued one at once (its result is the empty plan), a running one by
    /// its flag (the worker stores the best plan so far). Returns the job and whether the
    /// cancellation is complete.
    pub async fn cancel(self: &Arc<Self>, id: Uuid) -> AppResult<(Job, bool)> {
        let me = self.clone();
        blocking(move || {
            for _ in 0..3 {
                let rec = me.record(id)?;
                match rec.state {
                    JobState::Queued => {
                        // A request that no longer validates (an incompatible upgrade) could
                        // never run: it is cancelled without a plan, saying why.
                        let (result, error) = match empty_plan(&rec.body) {
                            Ok(r) => (Some(r), None),
                            Err(e) => (None, Some(format!("the request cannot be planned: {e}"))),
                        };
                        let now = Utc::now();
                        if me
                            .store
                            .cancel_queued(id, result.as_deref(), error.as_deref(), now)?
                        {
                            let rec = me.record(id)?;
                            me.owe_after_cancel(&rec);
                            let job = Job::of(&rec, Utc::now());
                            me.publish_final(job.clone());
                            me.metrics.record_job(JobState::Cancelled, Duration::ZERO);
                            tracing::info!(job = %id, "queued job cancelled");
                            return Ok((job, true));
                        }
                        // A worker claimed it meanwhile: cancel the run.
                    }
                    JobState::Running => {
                        if !me.store.request_cancel(id)? {
                            continue; // it just finished
                        }
                        me.cache.update(id, |v| v.cancel_requested = true);
                        if let Some(l) = me.hub.get(id) {
                            l.cancel_by_user();
                            l.tx.send_modify(|v| v.cancel_requested = true);
                        }
                        tracing::info!(job = %id, "running job asked to cancel");
                        let mut v = me.live(&rec);
                        v.cancel_requested = true;
                        return Ok((v, false));
                    }
                    JobState::Cancelled => return Ok((Job::of(&rec, Utc::now()), true)),
                    JobState::Succeeded | JobState::Failed => {
                        return Err(AppError::Conflict(format!(
                            "job {id} has already {}",
                            rec.state.as_str()
                        )))
                    }
                }
            }
            Err(AppError::Conflict(format!(
                "job {id} changed state during the cancellation; retry"
            )))
        })
        .await
    }

    /// Subscribes to a job's snapshots (creating its live entry when needed) and returns
    /// the job as it is now, read after subscribing so that a finish in between is seen.
    /// Call [`Jobs::unwatch`] when done.
    pub async fn watch(self: &Arc<Self>, id: Uuid) -> AppResult<(watch::Receiver<Job>, Job)> {
        let first = self.get(id).await?;
        let rx = if first.state.is_terminal() {
            let (tx, rx) = watch::channel(first);
            drop(tx);
            rx
        } else {
            self.hub.entry(id, || first).tx.subscribe()
        };
        let now = self.get(id).await?;
        Ok((rx, now))
    }

    /// Drops the live entry of a job nobody watches any more.
    pub fn unwatch(&self, id: Uuid) {
        self.hub.release(id);
    }
}

/// `v` with every object member whose value is `null` left out, at any depth.
fn without_nulls(v: serde_json::Value) -> serde_json::Value {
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
