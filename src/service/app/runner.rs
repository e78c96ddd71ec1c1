//! The runner: the bounded pool of planner threads, the only std threads of the job side.
//! Each claims the oldest queued job (`JobQueue::claim_next_job`) under a lease for this
//! instance, runs [`crate::control::run_plan`] there (never on tokio's threads) and records
//! the finish.
//!
//! Work is announced on one channel ([`Wakeups`]): the queue sends on it after a
//! submission, the lease keeper after taking jobs back, live sync when the store says
//! another instance queued one. The runner's own dispatch task is the one thing that wakes
//! an idle planner thread (a condvar doorbell they sleep on); the threads also look every
//! [`POLL_EVERY`], the safety net for a wake-up missed. When the [`Shutdown`] token is
//! cancelled the dispatch task interrupts every run here (the jobs go back to the queue)
//! and wakes every thread so that it exits.
//!
//! Planner threads (these and rayon's pool) run under `SCHED_IDLE` or a nice value
//! (`--planner-sched`, [`crate::service::lower_priority`]) and take no lock that anything
//! else waits for while they plan: a run's progress goes into its
//! [`super::live::ProgressCell`], and the progress publisher ([`super::progress`]) takes it
//! on from there.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use chrono::Utc;
use tokio::sync::mpsc;
use tokio_util::task::TaskTracker;
use uuid::Uuid;

use super::job::Job;
use super::queue::Queue;
use super::{lease, panic_message, JobsConfig};
use crate::control::{run_plan, PlanJob, PlanResult, StopReason};
use crate::model::problem::from_value;
use crate::planner::{Progress, Steering};
use crate::service::lock;
use crate::service::metrics::Metrics;
use crate::service::shutdown::Shutdown;
use crate::service::store::{Finish, JobRecord, JobState, ProgressSnapshot, Store};

/// How often an idle planner thread looks at the queue without being woken.
pub const POLL_EVERY: Duration = Duration::from_millis(500);
/// Wake-ups the channel holds; beyond them a wake-up is dropped (those waiting already wake
/// every idle thread that one more would).
const WAKE_BACKLOG: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Wake {
    One,
    All,
}

/// Tells the runner that there is work to claim; cheap to clone, never blocks.
#[derive(Clone)]
pub struct Wakeups(mpsc::Sender<Wake>);

/// The runner's end of [`Wakeups`].
pub struct WakeRx(mpsc::Receiver<Wake>);

impl Wakeups {
    pub fn channel() -> (Wakeups, WakeRx) {
        let (tx, rx) = mpsc::channel(WAKE_BACKLOG);
        (Wakeups(tx), WakeRx(rx))
    }

    /// One job became claimable.
    pub fn one(&self) {
        let _ = self.0.try_send(Wake::One);
    }

    /// Any number may have: every idle planner thread looks.
    pub fn all(&self) {
        let _ = self.0.try_send(Wake::All);
    }
}

/// What idle planner threads sleep on. The generation counter closes the gap between "the
/// queue looked empty" and "went to sleep". Rung by the dispatch task alone.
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

/// Counts a busy planner thread for as long as it lives (also when a run unwinds).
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

/// The planner threads and what they share.
pub struct Runner {
    queue: Arc<Queue>,
    store: Arc<dyn Store>,
    bell: Doorbell,
    /// Threads planning now (a gauge for readiness and metrics).
    busy: AtomicUsize,
    metrics: Arc<Metrics>,
    cfg: JobsConfig,
    shutdown: Shutdown,
}

impl Runner {
    /// Starts `cfg.workers` planner threads and the dispatch task; `tasks` learns of both
    /// (the threads through a task that ends when the last of them has).
    pub fn start(
        queue: Arc<Queue>,
        store: Arc<dyn Store>,
        cfg: JobsConfig,
        metrics: Arc<Metrics>,
        wake: WakeRx,
        shutdown: Shutdown,
        tasks: &TaskTracker,
    ) -> std::io::Result<Arc<Runner>> {
        let runner = Arc::new(Runner {
            queue,
            store,
            bell: Doorbell::default(),
            busy: AtomicUsize::new(0),
            metrics,
            cfg,
            shutdown,
        });
        // Each thread holds a sender; the channel closes when the last one exits, after
        // the thread has let go of the runner (and with it the store: the next process on
        // the same data directory may open it at once).
        let (alive, mut ended) = mpsc::channel::<()>(1);
        for n in 0..cfg.workers {
            let (r, alive) = (runner.clone(), alive.clone());
            std::thread::Builder::new()
                .name(format!("planner-{n}"))
                .spawn(move || {
                    r.work();
                    drop(alive);
                })?;
        }
        drop(alive);
        tasks.spawn(async move { while ended.recv().await.is_some() {} });
        tasks.spawn(runner.clone().dispatch(wake));
        Ok(runner)
    }

    pub fn workers(&self) -> usize {
        self.cfg.workers
    }

    pub fn busy(&self) -> usize {
        self.busy.load(Ordering::Relaxed)
    }

    /// Moves wake-ups on to the planner threads until shutdown; then interrupts the runs
    /// here and wakes every thread, so that each hands its job back and exits.
    async fn dispatch(self: Arc<Self>, mut wake: WakeRx) {
        loop {
            tokio::select! {
                biased;
                _ = self.shutdown.cancelled() => break,
                w = wake.0.recv() => match w {
                    Some(w) => self.bell.ring(w == Wake::All),
                    None => {
                        self.shutdown.cancelled().await;
                        break;
                    }
                },
            }
        }
        for (_, run) in self.queue.runs() {
            run.interrupt();
        }
        self.bell.ring(true);
    }

    /// Claims and runs jobs until shutdown; consumes the thread's handle on the runner.
    fn work(self: Arc<Self>) {
        crate::service::lower_priority(self.cfg.planner);
        loop {
            // Read before the token: a wake-up of the shutdown is never slept through.
            let seen = self.bell.generation();
            if self.shutdown.is_cancelled() {
                break;
            }
            let claim = self
                .store
                .claim_next_job(lease(self.queue.instance, self.cfg.lease), Utc::now());
            match claim {
                Ok(Some(rec)) => self.run_guarded(rec),
                Ok(None) => self.bell.wait_since(seen, POLL_EVERY),
                Err(e) => {
                    tracing::error!(error = %e, "claiming a job failed");
                    self.bell.wait_since(seen, Duration::from_secs(1));
                }
            }
        }
    }

    /// [`Runner::run_job`], which catches the planner's panics itself; this guards the
    /// thread against anything else, so that the pool never shrinks.
    fn run_guarded(&self, rec: JobRecord) {
        let id = rec.id;
        if let Err(p) = catch_unwind(AssertUnwindSafe(|| self.run_job(rec))) {
            let msg = format!("the worker failed: {}", panic_message(p.as_ref()));
            tracing::error!(job = %id, error = %msg, "worker panic");
            let _ = self.store.finish_job(id, self.queue.instance, &failed(msg));
            match self.store.job(id) {
                Ok(Some(r)) => self.queue.publish_final(Job::of(&r, Utc::now())),
                _ => self.queue.run_dropped(id),
            }
        }
    }

    fn run_job(&self, rec: JobRecord) {
        let id = rec.id;
        let t0 = Instant::now();
        let run = self.queue.begin_run(&rec);
        if rec.cancel_requested {
            run.cancel_by_user();
        }
        // After the run is known to the queue: a shutdown since then has interrupted it,
        // one before is seen here.
        if self.shutdown.is_cancelled() {
            run.interrupt();
        }
        let busy = BusyGuard::new(&self.busy);
        tracing::info!(job = %id, attempt = rec.attempts, "job started");

        // Into the run's cell only: the progress publisher takes it on from there.
        let on_progress = |p: &Progress| {
            run.progress.store(&ProgressSnapshot {
                round: p.round,
                nodes_expanded: p.nodes_expanded,
                best_cost: Some(p.best_cost),
                cuts: p.cuts,
                elapsed_s: t0.elapsed().as_secs_f64(),
            });
        };
        let outcome = catch_unwind(AssertUnwindSafe(|| -> Result<PlanResult, String> {
            let job: PlanJob =
                from_value(rec.body.clone()).map_err(|e| format!("invalid job: {e}"))?;
            let valid = job.validate().map_err(|e| format!("invalid job: {e}"))?;
            Ok(run_plan(
                &valid,
                &Steering {
                    cancel: &run.cancel,
                    progress: &on_progress,
                    // The server's cap; the job's own deadline_s is applied by run_plan.
                    deadline: t0.checked_add(self.cfg.limits.max_job),
                },
            ))
        }));
        // No progress write from here on (one under way ends first).
        run.end_writes();
        drop(busy);
        let took = t0.elapsed();
        let stop = run.stop();

        if stop.lost {
            // Another run owns the job now: this one records nothing.
            tracing::warn!(job = %id, "the job's lease was lost during the run; its result is dropped");
            match self.store.job(id) {
                Ok(Some(r)) => self.queue.publish_final(Job::of(&r, Utc::now())),
                _ => self.queue.run_dropped(id),
            }
            return;
        }
        let finish = match outcome {
            Ok(Ok(r))
                if stop.shutdown
                    && !stop.by_user
                    && r.stats.stop_reason == StopReason::Cancelled =>
            {
                self.hand_back(id);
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
        // Owed in the finish's own transaction: nothing owed is lost.
        finish.deliveries = self.queue.outbound.owed(&rec, &finish);
        let state = finish.state;
        match self.store.finish_job(id, self.queue.instance, &finish) {
            Ok(true) if !finish.deliveries.is_empty() => self.queue.outbound.wake(),
            Ok(true) => {}
            Ok(false) => {
                tracing::warn!(job = %id, "job was no longer ours when it finished; its result is dropped")
            }
            Err(e) => tracing::error!(job = %id, error = %e, "storing a job's end failed"),
        }
        self.metrics.record_job(state, took);
        tracing::info!(job = %id, state = state.as_str(), seconds = took.as_secs_f64(), "job finished");
        match self.store.job(id) {
            // Cached before the run stops counting as live here, so that no read in
            // between sees the claim's view.
            Ok(Some(r)) => self.queue.publish_final(Job::of(&r, Utc::now())),
            _ => self.queue.finished_unread(id, state),
        }
    }

    /// A run interrupted by the shutdown: the job runs again from the start at the next
    /// start-up or on another instance (plans are deterministic by seed).
    fn hand_back(&self, id: Uuid) {
        match self.store.release_job(id, self.queue.instance) {
            Ok(true) => tracing::info!(job = %id, "job interrupted by shutdown; requeued"),
            Ok(false) => {
                tracing::warn!(job = %id, "job interrupted by shutdown was no longer ours")
            }
            Err(e) => {
                tracing::error!(job = %id, error = %e, "requeueing an interrupted job failed")
            }
        }
        // Back in the queue: the next read goes to the store.
        self.queue.run_dropped(id);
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
