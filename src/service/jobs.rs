//! Plan jobs: submission, the worker pool, cancellation, live progress.
//!
//! The queue lives in the store: `POST /v1/jobs` commits a queued row, a fixed number of std
//! worker threads claim the oldest one (`Store::claim_next_job`) and run the planner there,
//! never on tokio's threads. A doorbell (condvar) wakes an idle worker when a job arrives;
//! workers also poll the store every half second, which is what a shared queue needs.
//!
//! While a job runs its progress is held in memory (a `watch` channel per job, read by
//! `GET /v1/jobs/{id}` and the SSE stream) and written to the store every second.
//! Cancelling sets the job's flag; the planner returns its best plan so far. A shutdown
//! sets the same flag without the user's mark, and the job goes back to the queue.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use chrono::{DateTime, Utc};
use serde::Serialize;
use serde_json::Value;
use tokio::sync::watch;
use uuid::Uuid;

use super::error::ApiError;
use super::metrics::Metrics;
use super::store::{
    ts, Finish, JobRecord, JobState, NewJob, ProgressSnapshot, Store, StoreError, Submitted,
};
use super::{blocking, lock};
use crate::control::{run_plan, PlanJob, PlanResult, StopReason};
use crate::model::problem::{from_json_str, from_value, ValidationError};
use crate::planner::{GraphParams, NlpParams, Progress, Steering};

/// A job left running by this many dead processes is marked failed instead of re-run.
pub const MAX_ATTEMPTS: u32 = 3;
/// Retry-After of a 429, s.
pub const RETRY_AFTER_S: u64 = 5;

/// Links of a job resource.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JobLinks {
    #[serde(rename = "self")]
    pub self_: String,
    pub result: String,
    pub events: String,
}

/// The job resource of the API.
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
    pub links: JobLinks,
}

impl JobView {
    pub fn of(rec: &JobRecord, now: DateTime<Utc>) -> JobView {
        let mut progress = rec.progress.unwrap_or_default();
        if rec.state == JobState::Running {
            if let Some(s) = rec.started_at {
                progress.elapsed_s = ((now - s).num_milliseconds().max(0) as f64) / 1000.0;
            }
        }
        let base = format!("/v1/jobs/{}", rec.id);
        JobView {
            id: rec.id,
            state: rec.state,
            created_at: ts(rec.created_at),
            started_at: rec.started_at.map(ts),
            finished_at: rec.finished_at.map(ts),
            progress,
            error: rec.error.clone(),
            cancel_requested: rec.cancel_requested,
            links: JobLinks {
                result: format!("{base}/result"),
                events: format!("{base}/events"),
                self_: base,
            },
        }
    }
}

/// A job somebody watches or a worker runs: its cancel flags and latest view.
pub struct Live {
    /// Polled by the planner.
    pub cancel: AtomicBool,
    /// Set when a user asked to cancel (as opposed to a shutdown interrupting the run).
    pub user_cancel: AtomicBool,
    /// A worker of this process runs it.
    running_here: AtomicBool,
    tx: watch::Sender<JobView>,
}

impl Live {
    fn cancel_by_user(&self) {
        self.user_cancel.store(true, Ordering::SeqCst);
        self.cancel.store(true, Ordering::SeqCst);
    }
}

/// Live jobs by id.
#[derive(Default)]
pub struct Hub {
    map: Mutex<HashMap<Uuid, Arc<Live>>>,
}

impl Hub {
    fn entry(&self, id: Uuid, init: impl FnOnce() -> JobView) -> Arc<Live> {
        lock(&self.map)
            .entry(id)
            .or_insert_with(|| {
                Arc::new(Live {
                    cancel: AtomicBool::new(false),
                    user_cancel: AtomicBool::new(false),
                    running_here: AtomicBool::new(false),
                    tx: watch::Sender::new(init()),
                })
            })
            .clone()
    }

    pub fn get(&self, id: Uuid) -> Option<Arc<Live>> {
        lock(&self.map).get(&id).cloned()
    }

    /// Publishes the final view and forgets the job.
    fn finish(&self, id: Uuid, view: JobView) {
        if let Some(l) = lock(&self.map).remove(&id) {
            l.tx.send_replace(view);
        }
    }

    /// Forgets a job nobody watches and no worker here runs.
    fn release(&self, id: Uuid) {
        let mut m = lock(&self.map);
        if let Some(l) = m.get(&id) {
            if l.tx.receiver_count() == 0 && !l.running_here.load(Ordering::SeqCst) {
                m.remove(&id);
            }
        }
    }

    fn all(&self) -> Vec<Arc<Live>> {
        lock(&self.map).values().cloned().collect()
    }
}

/// Wakes idle workers. The generation counter closes the gap between "the queue looked
/// empty" and "went to sleep".
#[derive(Default)]
struct Doorbell {
    generation: Mutex<u64>,
    cv: Condvar,
}

impl Doorbell {
    fn generation(&self) -> u64 {
        *lock(&self.generation)
    }
    fn ring(&self, all: bool) {
        *lock(&self.generation) += 1;
        if all {
            self.cv.notify_all();
        } else {
            self.cv.notify_one();
        }
    }
    fn wait_since(&self, seen: u64, timeout: Duration) {
        let g = lock(&self.generation);
        let _ = self.cv.wait_timeout_while(g, timeout, |n| *n == seen);
    }
}

/// Counts a busy worker for as long as it lives (also when a run unwinds).
struct BusyGuard<'a>(&'a AtomicUsize);

impl<'a> BusyGuard<'a> {
    fn new(n: &'a AtomicUsize) -> Self {
        n.fetch_add(1, Ordering::Relaxed);
        BusyGuard(n)
    }
}

impl Drop for BusyGuard<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The job side of the service.
pub struct Jobs {
    store: Arc<dyn Store>,
    pub hub: Hub,
    bell: Doorbell,
    stopping: AtomicBool,
    pub capacity: usize,
    pub workers: usize,
    busy: AtomicUsize,
    flush: Duration,
    metrics: Arc<Metrics>,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

/// A page of `GET /v1/jobs`.
#[derive(Debug, Serialize)]
pub struct JobPage {
    pub jobs: Vec<JobView>,
    pub next_cursor: Option<String>,
}

/// The message of a caught panic.
pub(crate) fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Parses a request body (a job or a session) with `from_value`, naming the field inside
/// `planner` when its parameters are wrong: `PlannerSpec` is an internally tagged enum, and
/// serde buffers those, which loses the path below `planner`.
pub(crate) fn parse_request<T: serde::de::DeserializeOwned>(
    body: Value,
) -> Result<T, ValidationError> {
    let planner = body.get("planner").cloned();
    from_value::<T>(body).map_err(|e| {
        let refined = match (&planner, e.errors.first()) {
            (Some(Value::Object(p)), Some(f)) if f.field == "planner" => {
                let mut rest = p.clone();
                let kind = rest.remove("kind");
                let rest = Value::Object(rest);
                match kind.as_ref().and_then(Value::as_str) {
                    Some("graph-search") => from_value::<GraphParams>(rest).err(),
                    Some("nonlinear-opt") => from_value::<NlpParams>(rest).err(),
                    _ => None,
                }
            }
            _ => None,
        };
        refined.map_or(e, |r| r.prefixed("planner"))
    })
}

/// The plan of a job cancelled before it ran: no cuts, the initial surface, stop reason
/// `cancelled`. The planner is not called (the cancel flag is set from the start).
fn empty_plan(body: &str) -> Option<String> {
    let job: PlanJob = from_json_str(body).ok()?;
    let valid = job.validate().ok()?;
    let flag = AtomicBool::new(true);
    let sink = |_: &Progress| {};
    let r = run_plan(
        &valid,
        &Steering {
            cancel: &flag,
            progress: &sink,
        },
    );
    serde_json::to_string(&r).ok()
}

impl Jobs {
    /// Recovers jobs a dead process left running and starts the workers.
    pub fn start(
        store: Arc<dyn Store>,
        workers: usize,
        capacity: usize,
        flush: Duration,
        metrics: Arc<Metrics>,
    ) -> Result<Arc<Jobs>, StoreError> {
        let (requeued, failed) = store.recover(MAX_ATTEMPTS, Utc::now())?;
        if requeued + failed > 0 {
            tracing::info!(
                requeued,
                failed,
                "recovered jobs left running by an earlier process"
            );
        }
        let jobs = Arc::new(Jobs {
            store,
            hub: Hub::default(),
            bell: Doorbell::default(),
            stopping: AtomicBool::new(false),
            capacity,
            workers,
            busy: AtomicUsize::new(0),
            flush,
            metrics,
            threads: Mutex::new(Vec::new()),
        });
        let mut threads = lock(&jobs.threads);
        for n in 0..workers {
            let j = jobs.clone();
            let h = std::thread::Builder::new()
                .name(format!("planner-{n}"))
                .spawn(move || j.worker_loop())
                .map_err(StoreError::Io)?;
            threads.push(h);
        }
        drop(threads);
        Ok(jobs)
    }

    pub fn busy(&self) -> usize {
        self.busy.load(Ordering::Relaxed)
    }

    pub fn is_stopping(&self) -> bool {
        self.stopping.load(Ordering::SeqCst)
    }

    /// Validates and enqueues a job. Returns its view and whether it was an idempotent
    /// replay of an earlier submission.
    pub async fn submit(
        self: &Arc<Self>,
        body: Value,
        idempotency_key: Option<String>,
    ) -> Result<(JobView, bool), ApiError> {
        if self.is_stopping() {
            return Err(ApiError::Unavailable("the service is shutting down".into()));
        }
        let me = self.clone();
        let out = blocking(move || {
            let canonical = serde_json::to_string(&body).map_err(ApiError::internal)?;
            let job: PlanJob = parse_request(body)?;
            job.validate()?;
            let new = NewJob {
                id: Uuid::new_v4(),
                body: canonical,
                idempotency_key: idempotency_key.clone(),
                created_at: Utc::now(),
            };
            match me.store.submit_job(new, me.capacity)? {
                Submitted::Created(r) => Ok((JobView::of(&r, Utc::now()), false)),
                Submitted::Replayed(r) => Ok((me.view_live(&r), true)),
                Submitted::KeyConflict => Err(ApiError::IdempotencyMismatch(
                    idempotency_key.unwrap_or_default(),
                )),
                Submitted::QueueFull => Err(ApiError::QueueFull {
                    capacity: me.capacity,
                    retry_after_s: RETRY_AFTER_S,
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

    /// The view of a record, with the live progress when a worker here runs it.
    pub fn view_live(&self, rec: &JobRecord) -> JobView {
        let mut v = JobView::of(rec, Utc::now());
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

    async fn record(self: &Arc<Self>, id: Uuid) -> Result<JobRecord, ApiError> {
        let me = self.clone();
        blocking(move || {
            me.store
                .job(id)?
                .ok_or_else(|| ApiError::not_found("job", id.to_string()))
        })
        .await
    }

    pub async fn get(self: &Arc<Self>, id: Uuid) -> Result<JobView, ApiError> {
        let rec = self.record(id).await?;
        Ok(self.view_live(&rec))
    }

    pub async fn list(
        self: &Arc<Self>,
        state: Option<JobState>,
        limit: usize,
        before: Option<i64>,
    ) -> Result<JobPage, ApiError> {
        let me = self.clone();
        blocking(move || {
            let recs = me.store.list_jobs(state, limit, before)?;
            let next_cursor = if recs.len() == limit {
                recs.last().map(|r| r.seq.to_string())
            } else {
                None
            };
            Ok(JobPage {
                jobs: recs.iter().map(|r| me.view_live(r)).collect(),
                next_cursor,
            })
        })
        .await
    }

    /// The plan result JSON of a finished job.
    pub async fn result(self: &Arc<Self>, id: Uuid) -> Result<String, ApiError> {
        let me = self.clone();
        blocking(move || {
            let rec = me
                .store
                .job(id)?
                .ok_or_else(|| ApiError::not_found("job", id.to_string()))?;
            match rec.state {
                JobState::Queued | JobState::Running => Err(ApiError::Conflict(format!(
                    "job {id} is {}: its result is available once it has finished",
                    rec.state.as_str()
                ))),
                JobState::Failed => Err(ApiError::Conflict(format!(
                    "job {id} failed and has no result: {}",
                    rec.error.unwrap_or_default()
                ))),
                JobState::Succeeded | JobState::Cancelled => {
                    me.store.job_result(id)?.ok_or_else(|| {
                        ApiError::internal(format!("job {id} finished without a stored result"))
                    })
                }
            }
        })
        .await
    }

    /// Cancels a job: a queued one at once (its result is the empty plan), a running one by
    /// its flag (the worker stores the best plan so far). Returns the view and whether the
    /// cancellation is complete.
    pub async fn cancel(self: &Arc<Self>, id: Uuid) -> Result<(JobView, bool), ApiError> {
        let me = self.clone();
        blocking(move || {
            for _ in 0..3 {
                let rec = me
                    .store
                    .job(id)?
                    .ok_or_else(|| ApiError::not_found("job", id.to_string()))?;
                match rec.state {
                    JobState::Queued => {
                        let result = empty_plan(&rec.body).unwrap_or_else(|| "null".into());
                        if me.store.cancel_queued(id, &result, Utc::now())? {
                            let rec = me
                                .store
                                .job(id)?
                                .ok_or_else(|| ApiError::not_found("job", id.to_string()))?;
                            let v = JobView::of(&rec, Utc::now());
                            me.hub.finish(id, v.clone());
                            me.metrics.record_job(JobState::Cancelled, Duration::ZERO);
                            tracing::info!(job = %id, "queued job cancelled");
                            return Ok((v, true));
                        }
                        // A worker claimed it meanwhile: cancel the run.
                    }
                    JobState::Running => {
                        if !me.store.request_cancel(id)? {
                            continue; // it just finished
                        }
                        if let Some(l) = me.hub.get(id) {
                            l.cancel_by_user();
                            l.tx.send_modify(|v| v.cancel_requested = true);
                        }
                        tracing::info!(job = %id, "running job asked to cancel");
                        let mut v = me.view_live(&rec);
                        v.cancel_requested = true;
                        return Ok((v, false));
                    }
                    JobState::Cancelled => return Ok((JobView::of(&rec, Utc::now()), true)),
                    JobState::Succeeded | JobState::Failed => {
                        return Err(ApiError::Conflict(format!(
                            "job {id} has already {}",
                            rec.state.as_str()
                        )))
                    }
                }
            }
            Err(ApiError::Conflict(format!(
                "job {id} changed state during the cancellation; retry"
            )))
        })
        .await
    }

    /// Subscribes to a job's views (creating its live entry when needed) and returns the
    /// current record too, read after subscribing so that a finish in between is seen.
    pub async fn watch(
        self: &Arc<Self>,
        id: Uuid,
    ) -> Result<(watch::Receiver<JobView>, JobRecord), ApiError> {
        let first = self.record(id).await?;
        let rx = if first.state.is_terminal() {
            let (tx, rx) = watch::channel(JobView::of(&first, Utc::now()));
            drop(tx);
            rx
        } else {
            self.hub
                .entry(id, || JobView::of(&first, Utc::now()))
                .tx
                .subscribe()
        };
        let now = self.record(id).await?;
        Ok((rx, now))
    }

    /// Drops the live entry of a job nobody watches any more.
    pub fn unwatch(&self, id: Uuid) {
        self.hub.release(id);
    }

    /// Stops taking jobs and interrupts the running ones (they go back to the queue).
    pub fn begin_shutdown(&self) {
        self.stopping.store(true, Ordering::SeqCst);
        for l in self.hub.all() {
            if l.running_here.load(Ordering::SeqCst) {
                l.cancel.store(true, Ordering::SeqCst);
            }
        }
        self.bell.ring(true);
    }

    /// Waits (at most `timeout`) for the workers to exit.
    pub fn join(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        let mut threads = std::mem::take(&mut *lock(&self.threads));
        while !threads.is_empty() && Instant::now() < deadline {
            threads.retain(|t| !t.is_finished());
            std::thread::sleep(Duration::from_millis(20));
        }
        let all = threads.is_empty();
        if !all {
            tracing::warn!(
                left = threads.len(),
                "workers still running at shutdown; their jobs run again at the next start"
            );
        }
        all
    }

    fn worker_loop(self: Arc<Self>) {
        while !self.is_stopping() {
            let seen = self.bell.generation();
            match self.store.claim_next_job(Utc::now()) {
                Ok(Some(rec)) => {
                    // run_job catches the planner's panics itself; this guards the worker
                    // thread against anything else, so that the pool never shrinks.
                    let id = rec.id;
                    if let Err(p) = catch_unwind(AssertUnwindSafe(|| self.run_job(rec))) {
                        let msg = format!("the worker failed: {}", panic_message(p.as_ref()));
                        tracing::error!(job = %id, error = %msg, "worker panic");
                        let f = Finish {
                            state: JobState::Failed,
                            result: None,
                            error: Some(msg),
                            progress: None,
                            finished_at: Utc::now(),
                        };
                        let _ = self.store.finish_job(id, &f);
                        if let Ok(Some(r)) = self.store.job(id) {
                            self.hub.finish(id, JobView::of(&r, Utc::now()));
                        }
                    }
                }
                Ok(None) => self.bell.wait_since(seen, Duration::from_millis(500)),
                Err(e) => {
                    tracing::error!(error = %e, "claiming a job failed");
                    self.bell.wait_since(seen, Duration::from_secs(1));
                }
            }
        }
    }

    fn run_job(&self, rec: JobRecord) {
        let id = rec.id;
        let t0 = Instant::now();
        let live = self.hub.entry(id, || JobView::of(&rec, Utc::now()));
        live.running_here.store(true, Ordering::SeqCst);
        live.tx.send_replace(JobView::of(&rec, Utc::now()));
        if rec.cancel_requested {
            live.cancel_by_user();
        }
        if self.is_stopping() {
            live.cancel.store(true, Ordering::SeqCst);
        }
        let busy = BusyGuard::new(&self.busy);
        tracing::info!(job = %id, attempt = rec.attempts, "job started");

        let last_flush = Mutex::new(Instant::now());
        let on_progress = |p: &Progress| {
            let snap = ProgressSnapshot {
                round: p.round,
                nodes_expanded: p.nodes_expanded,
                best_cost: Some(p.best_cost),
                cuts: p.cuts,
                elapsed_s: t0.elapsed().as_secs_f64(),
            };
            live.tx.send_modify(|v| v.progress = snap);
            let mut lf = lock(&last_flush);
            if lf.elapsed() >= self.flush {
                *lf = Instant::now();
                drop(lf);
                match self.store.update_progress(id, &snap) {
                    // Cancelled through the store (another instance, or a restart).
                    Ok(true) => live.cancel_by_user(),
                    Ok(false) => {}
                    Err(e) => tracing::warn!(job = %id, error = %e, "progress flush failed"),
                }
            }
        };
        let outcome = catch_unwind(AssertUnwindSafe(|| -> Result<PlanResult, String> {
            let job: PlanJob = from_json_str(&rec.body).map_err(|e| format!("invalid job: {e}"))?;
            let valid = job.validate().map_err(|e| format!("invalid job: {e}"))?;
            Ok(run_plan(
                &valid,
                &Steering {
                    cancel: &live.cancel,
                    progress: &on_progress,
                },
            ))
        }));
        drop(busy);
        let took = t0.elapsed();
        let user_cancelled = live.user_cancel.load(Ordering::SeqCst);
        let interrupted = live.cancel.load(Ordering::SeqCst) && !user_cancelled;

        let finish = match outcome {
            Ok(Ok(r)) if interrupted && r.stats.stop_reason == StopReason::Cancelled => {
                // Shutdown: the job runs again from the start at the next start-up
                // (plans are deterministic by seed).
                if let Err(e) = self.store.requeue_job(id) {
                    tracing::error!(job = %id, error = %e, "requeueing an interrupted job failed");
                }
                live.running_here.store(false, Ordering::SeqCst);
                tracing::info!(job = %id, "job interrupted by shutdown; requeued");
                return;
            }
            Ok(Ok(r)) => {
                let state = if r.stats.stop_reason == StopReason::Cancelled {
                    JobState::Cancelled
                } else {
                    JobState::Succeeded
                };
                let progress = ProgressSnapshot {
                    round: r.stats.rounds,
                    nodes_expanded: r.stats.nodes_expanded,
                    best_cost: Some(r.metrics.cost),
                    cuts: r.cuts.len(),
                    elapsed_s: took.as_secs_f64(),
                };
                match serde_json::to_string(&r) {
                    Ok(json) => Finish {
                        state,
                        result: Some(json),
                        error: None,
                        progress: Some(progress),
                        finished_at: Utc::now(),
                    },
                    Err(e) => Finish {
                        state: JobState::Failed,
                        result: None,
                        error: Some(format!("the result could not be encoded: {e}")),
                        progress: Some(progress),
                        finished_at: Utc::now(),
                    },
                }
            }
            Ok(Err(msg)) => Finish {
                state: JobState::Failed,
                result: None,
                error: Some(msg),
                progress: None,
                finished_at: Utc::now(),
            },
            Err(p) => {
                let msg = format!("the planner failed: {}", panic_message(p.as_ref()));
                tracing::error!(job = %id, error = %msg, "job failed");
                Finish {
                    state: JobState::Failed,
                    result: None,
                    error: Some(msg),
                    progress: None,
                    finished_at: Utc::now(),
                }
            }
        };
        let state = finish.state;
        match self.store.finish_job(id, &finish) {
            Ok(true) => {}
            Ok(false) => tracing::warn!(job = %id, "job was no longer running when it finished"),
            Err(e) => tracing::error!(job = %id, error = %e, "storing a job's end failed"),
        }
        self.metrics.record_job(state, took);
        tracing::info!(job = %id, state = state.as_str(), seconds = took.as_secs_f64(), "job finished");
        let view = match self.store.job(id) {
            Ok(Some(r)) => JobView::of(&r, Utc::now()),
            _ => {
                let mut v = live.tx.borrow().clone();
                v.state = state;
                v
            }
        };
        live.running_here.store(false, Ordering::SeqCst);
        self.hub.finish(id, view);
    }
}
