//! The worker pool: a fixed number of std threads claim the oldest queued job
//! (`JobQueue::claim_next_job`) and run the planner there, never on tokio's threads. A
//! doorbell (condvar) wakes an idle worker when a job arrives, here or (on a shared store,
//! through the store's wake-ups, see [`super::sync`]) on another instance; workers also
//! poll the store every half second, the safety net for a wake-up missed.
//!
//! Planner threads (the workers and rayon's pool) run under `SCHED_IDLE` or a nice value
//! (`--planner-sched`, [`crate::service::lower_priority`]) and take no lock that anything
//! else waits for: a run's progress goes into its [`super::live::ProgressCell`], and the
//! progress thread (normal priority) publishes it to the status reads and event streams
//! every [`PUBLISH_EVERY`] and writes it to the store every `progress_flush`.
//!
//! Each claim is a lease for this instance. Progress writes renew it, and a lease keeper
//! thread renews every lease this instance holds a few times per lease period (a planner
//! may go quiet for longer than one) and takes back the jobs of other owners whose lease
//! has run out. A shutdown hands the running jobs back at once.

use std::collections::{HashMap, HashSet};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use chrono::Utc;
use uuid::Uuid;

use super::jobs::{Job, Jobs, MAX_ATTEMPTS};
use super::live::Live;
use super::panic_message;
use crate::control::{run_plan, PlanJob, PlanResult, StopReason};
use crate::model::problem::from_value;
use crate::planner::{Progress, Steering};
use crate::service::lock;
use crate::service::store::{
    Finish, JobRecord, JobState, Lease, ProgressSnapshot, Renewal, StoreError,
};

/// How often the progress thread publishes the runs' progress to their watchers (status
/// reads and event streams see it at most this late).
pub const PUBLISH_EVERY: Duration = Duration::from_millis(20);

/// Wakes idle workers. The generation counter closes the gap between "the queue looked
/// empty" and "went to sleep".
#[derive(Default)]
pub struct Doorbell {
    generation: Mutex<u64>,
    cv: Condvar,
}

impl Doorbell {
    pub(super) fn generation(&self) -> u64 {
        *lock(&self.generation)
    }
    pub fn ring(&self, all: bool) {
        *lock(&self.generation) += 1;
        if all {
            self.cv.notify_all();
        } else {
            self.cv.notify_one();
        }
    }
    pub(super) fn wait_since(&self, seen: u64, timeout: Duration) {
        let g = lock(&self.generation);
        let _ = self.cv.wait_timeout_while(g, timeout, |n| *n == seen);
    }
}

/// A stop signal a sleeping thread can wait on (the lease keeper's; the doorbell is the
/// workers').
#[derive(Default)]
pub struct Stop {
    stopped: Mutex<bool>,
    cv: Condvar,
}

impl Stop {
    fn set(&self) {
        *lock(&self.stopped) = true;
        self.cv.notify_all();
    }
    /// Sleeps `timeout` or until stopped; true once stopped.
    pub(super) fn wait(&self, timeout: Duration) -> bool {
        let g = lock(&self.stopped);
        let g = self
            .cv
            .wait_timeout_while(g, timeout, |s| !*s)
            .map_or_else(|e| e.into_inner().0, |r| r.0);
        *g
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

impl Jobs {
    pub(super) fn spawn_threads(self: &Arc<Self>) -> Result<(), StoreError> {
        let mut threads = lock(&self.threads);
        for n in 0..self.cfg.workers {
            let j = self.clone();
            let h = std::thread::Builder::new()
                .name(format!("planner-{n}"))
                .spawn(move || j.worker_loop())?;
            threads.push(h);
        }
        // From this (normal) thread: a thread inherits its creator's policy, and this one
        // must not run as a planner does.
        let j = self.clone();
        let h = std::thread::Builder::new()
            .name("progress".into())
            .spawn(move || j.progress_loop())?;
        threads.push(h);
        let j = self.clone();
        let h = std::thread::Builder::new()
            .name("lease-keeper".into())
            .spawn(move || j.keeper_loop())?;
        threads.push(h);
        let j = self.clone();
        let h = std::thread::Builder::new()
            .name("retention".into())
            .spawn(move || j.retention_loop())?;
        threads.push(h);
        if self.store.backend().is_shared() {
            let j = self.clone();
            let h = std::thread::Builder::new()
                .name("live-sync".into())
                .spawn(move || j.sync_loop())?;
            threads.push(h);
        }
        Ok(())
    }

    /// A lease for this instance from now on.
    fn lease(&self) -> Lease {
        Lease {
            owner: self.instance,
            until: Utc::now() + self.cfg.lease,
        }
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
        self.sync_bell.ring(true);
        self.stop.set();
    }

    /// Waits (at most `timeout`) for the threads to exit, then hands back to the queue any
    /// job a worker still runs, so that another instance or the next start need not wait
    /// for its lease to run out.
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
                "workers still running at shutdown; their jobs go back to the queue"
            );
        }
        match self.store.release_all(self.instance) {
            Ok(0) => {}
            Ok(n) => tracing::info!(jobs = n, "running jobs handed back to the queue"),
            Err(e) => tracing::error!(error = %e, "handing back the running jobs failed"),
        }
        all
    }

    fn worker_loop(self: Arc<Self>) {
        crate::service::lower_priority(self.cfg.planner);
        while !self.is_stopping() {
            let seen = self.bell.generation();
            match self.store.claim_next_job(self.lease(), Utc::now()) {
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
                            deliveries: Vec::new(),
                        };
                        let _ = self.store.finish_job(id, self.instance, &f);
                        match self.store.job(id) {
                            Ok(Some(r)) => self.publish_final(Job::of(&r, Utc::now())),
                            _ => self.forget_cached(id),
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

    /// Renews this instance's leases and takes back expired ones, a few times per lease.
    fn keeper_loop(self: Arc<Self>) {
        let every = (self.cfg.lease / 3).clamp(Duration::from_millis(50), Duration::from_secs(10));
        while !self.is_stopping() {
            if let Err(e) = self.store.renew_leases(self.lease()) {
                tracing::warn!(error = %e, "renewing the leases failed");
            }
            match self.store.recover_expired(MAX_ATTEMPTS, Utc::now()) {
                Ok(r) if r.requeued + r.failed > 0 => {
                    // Jobs moved without this instance's doing: re-read them.
                    self.cache.forget_unfinished();
                    tracing::info!(
                        requeued = r.requeued,
                        failed = r.failed,
                        "took back jobs whose owner's lease had expired"
                    );
                    self.bell.ring(true);
                }
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "recovering expired jobs failed"),
            }
            if self.stop.wait(every) {
                break;
            }
        }
    }

    /// Moves the progress the planners report ([`super::live::ProgressCell`]) on to the
    /// runs' watch channels every [`PUBLISH_EVERY`], and to the store every
    /// `progress_flush` (which renews the lease and brings back a cancel made elsewhere),
    /// so that no planner thread ever holds a lock that a status read or a submission
    /// waits for (see [`super::live`]).
    fn progress_loop(self: Arc<Self>) {
        // id -> (the progress published last, by its number; when the store last had it)
        let mut seen: HashMap<Uuid, (u64, Instant)> = HashMap::new();
        loop {
            let mut running = HashSet::new();
            for (id, l) in self.hub.all_with_ids() {
                if !l.running_here.load(Ordering::SeqCst) {
                    continue;
                }
                running.insert(id);
                let Some((n, snap)) = l.progress.load() else {
                    continue;
                };
                let e = seen.entry(id).or_insert((0, Instant::now()));
                if n == 0 || n == e.0 {
                    continue;
                }
                e.0 = n;
                l.tx.send_if_modified(|v| {
                    let news = v.state == JobState::Running && v.progress != snap;
                    if news {
                        v.progress = snap;
                    }
                    news
                });
                if e.1.elapsed() >= self.cfg.progress_flush {
                    e.1 = Instant::now();
                    self.flush_progress(id, &l, &snap);
                }
            }
            seen.retain(|id, _| running.contains(id));
            if self.stop.wait(PUBLISH_EVERY) {
                break;
            }
        }
    }

    /// Writes a run's progress to the store, renewing its lease, and acts on what the
    /// store says back: a cancel made through the store, or the run no longer ours.
    fn flush_progress(&self, id: Uuid, live: &Live, snap: &ProgressSnapshot) {
        let _g = lock(&live.flushing);
        if !live.planning.load(Ordering::SeqCst) {
            return;
        }
        match self.store.update_progress(id, self.lease(), snap) {
            // Cancelled through the store (another instance, or a restart).
            Ok(Renewal::Held {
                cancel_requested: true,
            }) => {
                // Status reads of a run here answer from its snapshot: it says so.
                live.cancel_by_user();
                live.tx.send_modify(|v| v.cancel_requested = true);
            }
            Ok(Renewal::Held { .. }) => {}
            Ok(Renewal::Lost) => live.lose(),
            Err(e) => tracing::warn!(job = %id, error = %e, "progress flush failed"),
        }
    }

    fn run_job(&self, rec: JobRecord) {
        let id = rec.id;
        let t0 = Instant::now();
        let live = self.hub.entry(id, || Job::of(&rec, Utc::now()));
        live.running_here.store(true, Ordering::SeqCst);
        live.tx.send_replace(Job::of(&rec, Utc::now()));
        self.cache.put(Job::of(&rec, Utc::now()));
        if rec.cancel_requested {
            live.cancel_by_user();
        }
        if self.is_stopping() {
            live.cancel.store(true, Ordering::SeqCst);
        }
        let busy = BusyGuard::new(&self.busy);
        tracing::info!(job = %id, attempt = rec.attempts, "job started");

        // Into the run's cell only: the progress thread takes it on from there.
        let on_progress = |p: &Progress| {
            live.progress.store(&ProgressSnapshot {
                round: p.round,
                nodes_expanded: p.nodes_expanded,
                best_cost: Some(p.best_cost),
                cuts: p.cuts,
                elapsed_s: t0.elapsed().as_secs_f64(),
            });
        };
        live.planning.store(true, Ordering::SeqCst);
        let outcome = catch_unwind(AssertUnwindSafe(|| -> Result<PlanResult, String> {
            let job: PlanJob =
                from_value(rec.body.clone()).map_err(|e| format!("invalid job: {e}"))?;
            let valid = job.validate().map_err(|e| format!("invalid job: {e}"))?;
            Ok(run_plan(
                &valid,
                &Steering {
                    cancel: &live.cancel,
                    progress: &on_progress,
                    // The server's cap; the job's own deadline_s is applied by run_plan.
                    deadline: t0.checked_add(self.cfg.limits.max_job),
                },
            ))
        }));
        // No progress write from here on (one under way ends first).
        live.planning.store(false, Ordering::SeqCst);
        drop(lock(&live.flushing));
        drop(busy);
        let took = t0.elapsed();
        let user_cancelled = live.user_cancel.load(Ordering::SeqCst);
        let interrupted = live.cancel.load(Ordering::SeqCst) && !user_cancelled;

        if live.lost.load(Ordering::SeqCst) {
            // Another run owns the job now: this one records nothing.
            tracing::warn!(job = %id, "the job's lease was lost during the run; its result is dropped");
            match self.store.job(id) {
                Ok(Some(r)) => {
                    let job = Job::of(&r, Utc::now());
                    self.cache.put(job.clone());
                    live.running_here.store(false, Ordering::SeqCst);
                    self.hub.finish(id, job);
                }
                _ => {
                    self.forget_cached(id);
                    live.running_here.store(false, Ordering::SeqCst);
                }
            }
            return;
        }
        let finish = match outcome {
            Ok(Ok(r)) if interrupted && r.stats.stop_reason == StopReason::Cancelled => {
                // Shutdown: the job runs again from the start at the next start-up
                // (plans are deterministic by seed).
                match self.store.release_job(id, self.instance) {
                    Ok(true) => tracing::info!(job = %id, "job interrupted by shutdown; requeued"),
                    Ok(false) => {
                        tracing::warn!(job = %id, "job interrupted by shutdown was no longer ours")
                    }
                    Err(e) => {
                        tracing::error!(job = %id, error = %e, "requeueing an interrupted job failed")
                    }
                }
                // Back in the queue: the next read goes to the store.
                self.forget_cached(id);
                live.running_here.store(false, Ordering::SeqCst);
                return;
            }
            Ok(Ok(r)) => finish_of(&r, took),
            Ok(Err(msg)) => failed(msg),
            Err(p) => {
                let msg = format!("the planner failed: {}", panic_message(p.as_ref()));
                tracing::error!(job = %id, error = %msg, "job failed");
                failed(msg)
            }
        };
        let mut finish = finish;
        finish.deliveries = self.outbound.owed(&rec, &finish);
        let state = finish.state;
        match self.store.finish_job(id, self.instance, &finish) {
            Ok(true) if !finish.deliveries.is_empty() => self.outbound.wake(),
            Ok(true) => {}
            Ok(false) => {
                tracing::warn!(job = %id, "job was no longer ours when it finished; its result is dropped")
            }
            Err(e) => tracing::error!(job = %id, error = %e, "storing a job's end failed"),
        }
        self.metrics.record_job(state, took);
        tracing::info!(job = %id, state = state.as_str(), seconds = took.as_secs_f64(), "job finished");
        match self.store.job(id) {
            Ok(Some(r)) => {
                // Cached before the run stops counting as live here, so that no read in
                // between sees the claim's view.
                let job = Job::of(&r, Utc::now());
                self.cache.put(job.clone());
                live.running_here.store(false, Ordering::SeqCst);
                self.hub.finish(id, job);
            }
            _ => {
                self.forget_cached(id);
                let mut v = live.tx.borrow().clone();
                v.state = state;
                live.running_here.store(false, Ordering::SeqCst);
                self.hub.finish(id, v);
            }
        }
    }
}

fn failed(msg: String) -> Finish {
    Finish {
        state: JobState::Failed,
        result: None,
        error: Some(msg),
        progress: None,
        finished_at: Utc::now(),
        deliveries: Vec::new(),
    }
}

/// The end of a run that returned a plan: succeeded, or cancelled by its user.
fn finish_of(r: &PlanResult, took: Duration) -> Finish {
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
    match serde_json::to_string(r) {
        Ok(json) => Finish {
            state,
            result: Some(json),
            error: None,
            progress: Some(progress),
            finished_at: Utc::now(),
            deliveries: Vec::new(),
        },
        Err(e) => Finish {
            progress: Some(progress),
            ..failed(format!("the result could not be encoded: {e}"))
        },
    }
}
