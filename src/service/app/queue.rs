//! The queue: submission, reads, cancellation and watching of plan jobs, and the one owner
//! of what this instance shows of them.
//!
//! The queue itself lives in the store: a submission commits a queued row, then tells the
//! runner ([`super::runner`]) through its wake-up channel. What a status read answers from
//! is held here and nowhere else: the [`StatusCache`] (the last known view of each job) and
//! the [`Hub`] (the live snapshot of a job a planner here runs or somebody watches, and the
//! run's cancel flag). The runner, the progress publisher, the lease keeper, retention and
//! live sync change them only through the narrow methods at the end of this file, each
//! after the store has committed the change they report.
//!
//! Cancelling a running job sets its run's flag; the planner returns its best plan so far.
//! A shutdown sets the same flag for another reason ([`super::live::Stop`]), and the job
//! goes back to the queue.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use chrono::Utc;
use serde_json::Value;
use tokio::sync::watch;
use uuid::Uuid;

use super::cache::StatusCache;
use super::job::{without_nulls, Job, JobList};
use super::live::{Hub, Run};
use super::runner::Wakeups;
use super::{blocking, AppError, AppResult, Limits};
use crate::control::{parse_request, run_plan, PlanJob};
use crate::model::problem::from_value;
use crate::planner::{Progress, Steering};
use crate::service::metrics::Metrics;
use crate::service::shutdown::Shutdown;
use crate::service::store::{JobRecord, JobState, NewJob, ProgressSnapshot, Store, Submitted};

/// A job left running by this many dead processes is marked failed instead of re-run.
pub const MAX_ATTEMPTS: u32 = 3;
/// How long a client should wait before resubmitting to a full queue.
pub const RETRY_AFTER: Duration = Duration::from_secs(5);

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

/// Plan jobs as clients see them (see the module doc).
pub struct Queue {
    pub(super) store: Arc<dyn Store>,
    cache: StatusCache,
    hub: Hub,
    /// Tells the runner that there is work.
    wake: Wakeups,
    metrics: Arc<Metrics>,
    capacity: usize,
    limits: Limits,
    shutdown: Shutdown,
    /// What jobs may ask to have delivered, and what a finished one owes.
    pub(super) outbound: Arc<dyn super::Outbound>,
    /// This process's instance id: the owner of the jobs its runner claims.
    pub instance: Uuid,
}

impl Queue {
    pub fn new(
        store: Arc<dyn Store>,
        capacity: usize,
        limits: Limits,
        wake: Wakeups,
        metrics: Arc<Metrics>,
        outbound: Arc<dyn super::Outbound>,
        shutdown: Shutdown,
    ) -> Queue {
        Queue {
            store,
            cache: StatusCache::default(),
            hub: Hub::default(),
            wake,
            metrics,
            capacity,
            limits,
            shutdown,
            outbound,
            instance: Uuid::new_v4(),
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn is_stopping(&self) -> bool {
        self.shutdown.is_cancelled()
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
                    me.limits.admit(&v)?;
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
            match me.store.submit_job(new, me.capacity)? {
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
                    capacity: me.capacity,
                    retry_after: RETRY_AFTER,
                }),
            }
        })
        .await?;
        if !out.1 {
            tracing::info!(job = %out.0.id, "job queued");
            self.wake.one();
        }
        Ok(out)
    }

    /// The job of a record, with the live progress when a planner here runs it.
    pub fn live(&self, rec: &JobRecord) -> Job {
        let mut v = Job::of(rec, Utc::now());
        if rec.state == JobState::Running {
            if let Some(live) = self.hub.snapshot(rec.id) {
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
    pub async fn request(self: &Arc<Self>, id: Uuid) -> AppResult<Value> {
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
        if let Some(v) = self.hub.running(id) {
            return Some(v);
        }
        Some(self.cache.get(id)?.aged(Utc::now()))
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
    /// its flag (the runner stores the best plan so far). Returns the job and whether the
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
                        // The runner claimed it meanwhile: cancel the run.
                    }
                    JobState::Running => {
                        if !me.store.request_cancel(id)? {
                            continue; // it just finished
                        }
                        me.cache.update(id, |v| v.cancel_requested = true);
                        if let Some(run) = me.hub.run(id) {
                            run.cancel_by_user();
                        }
                        me.hub.modify(id, |v| {
                            v.cancel_requested = true;
                            true
                        });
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
    /// Call [`Queue::unwatch`] when done.
    pub async fn watch(self: &Arc<Self>, id: Uuid) -> AppResult<(watch::Receiver<Job>, Job)> {
        let first = self.get(id).await?;
        let rx = if first.state.is_terminal() {
            let (tx, rx) = watch::channel(first);
            drop(tx);
            rx
        } else {
            self.hub.subscribe(id, || first)
        };
        let now = self.get(id).await?;
        Ok((rx, now))
    }

    /// Drops the live entry of a job nobody watches any more.
    pub fn unwatch(&self, id: Uuid) {
        self.hub.release(id);
    }
}

/// The narrow ways in for the runner and the background tasks; each reports a change the
/// store has already committed.
impl Queue {
    /// A planner here claimed `rec`: its run, which status reads now answer from.
    pub(super) fn begin_run(&self, rec: &JobRecord) -> Arc<Run> {
        let run = self.hub.begin_run(rec.id, Job::of(rec, Utc::now()));
        self.cache.put(Job::of(rec, Utc::now()));
        run
    }

    /// The runs here.
    pub(super) fn runs(&self) -> Vec<(Uuid, Arc<Run>)> {
        self.hub.runs()
    }

    /// A run's latest progress, to its watchers.
    pub(super) fn show_progress(&self, id: Uuid, snap: ProgressSnapshot) {
        self.hub.modify(id, |v| {
            let news = v.state == JobState::Running && v.progress != snap;
            if news {
                v.progress = snap;
            }
            news
        });
    }

    /// A cancel requested through the store (another instance, or before a restart) for a
    /// job running here: the planner's flag, and the watchers see the request.
    pub(super) fn cancel_from_elsewhere(&self, id: Uuid) {
        let Some(run) = self.hub.run(id) else { return };
        if run.stop().by_user {
            return;
        }
        tracing::info!(job = %id, "cancel requested through the store");
        run.cancel_by_user();
        self.hub.modify(id, |v| {
            v.cancel_requested = true;
            true
        });
    }

    /// A job's final view: to the status cache first, then to its watchers (who may read
    /// the status right after the last snapshot); a run here of it ends.
    pub(super) fn publish_final(&self, job: Job) {
        self.cache.put(job.clone());
        self.hub.finish(job.id, job);
    }

    /// A run here finished as `state` but the store could not be read back: the watchers
    /// get the last snapshot in that state, and the next read goes to the store.
    pub(super) fn finished_unread(&self, id: Uuid, state: JobState) {
        self.cache.forget(id);
        let mut v = self.hub.snapshot(id);
        if let Some(v) = v.as_mut() {
            v.state = state;
        }
        match v {
            Some(v) => self.hub.finish(id, v),
            None => self.hub.end_run(id),
        }
    }

    /// A run here ended without a view to show (handed back to the queue, lost, or
    /// unreadable): the next read goes to the store.
    pub(super) fn run_dropped(&self, id: Uuid) {
        self.cache.forget(id);
        self.hub.end_run(id);
    }

    /// After a recovery sweep moved jobs without this instance's doing.
    pub(super) fn forget_unfinished(&self) {
        self.cache.forget_unfinished();
    }

    /// After a retention sweep (this instance's or another's) deleted what finished before
    /// `cutoff`: a read must answer 404 at once, not a finished view.
    pub(super) fn forget_finished_before(&self, cutoff: chrono::DateTime<Utc>) {
        self.cache.forget_finished_before(cutoff);
    }

    /// The cached jobs that have not finished and do not run here, with their versions.
    pub(super) fn cached_elsewhere(&self) -> Vec<(Uuid, u64)> {
        self.cache
            .unfinished()
            .into_iter()
            .filter(|(id, _)| self.hub.run(*id).is_none())
            .collect()
    }

    /// What a re-read found for a cached job (`None`: the store no longer has it); an
    /// entry written since version `ver` keeps the newer write.
    pub(super) fn refreshed(&self, id: Uuid, ver: u64, job: Option<Job>) {
        match job {
            Some(job) => {
                self.cache.refresh(ver, job);
            }
            None => self.cache.forget(id),
        }
    }

    /// The jobs watched here that no run here plans.
    pub(super) fn watched_elsewhere(&self) -> Vec<Uuid> {
        self.hub.watched_elsewhere()
    }

    /// A watched job's stored view, read for its watchers; a run here, if one began
    /// meanwhile, keeps its own snapshots.
    pub(super) fn show_stored(&self, job: Job) {
        if job.state.is_terminal() {
            if self.hub.run(job.id).is_none() {
                self.cache.put(job.clone());
                self.hub.finish_watched(job.id, job);
            }
            return;
        }
        self.hub.modify_watched(job.id, |v| {
            let changed = v.state != job.state
                || v.progress != job.progress
                || v.cancel_requested != job.cancel_requested
                || v.attempts != job.attempts;
            if changed {
                *v = job;
            }
            changed
        });
    }
}
