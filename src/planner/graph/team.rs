//! A round's team: the round's own thread and helper threads that stay with it for the
//! whole round, so that a batch of a few dozen expansions (tens of microseconds) is
//! shared out without a fork and join per batch.
//!
//! Why not rayon's join: between two batches the round's thread runs the serial insert,
//! a few microseconds; rayon's idle worker spends them in `sched_yield` or asleep on a
//! futex, and a woken worker often arrives after the batch is done. On this project's
//! 2-core machine, tumor-3d's search alone ran 71 s on one thread and 57 s on two (108 s
//! of CPU). A helper here spins (a `pause`, no system call) for a short while between
//! batches, then parks; the round's thread unparks it with the next batch.
//!
//! Execution only: task i of a batch writes slot i, so the results come back in task
//! order whoever ran them, and the plan is the same for any number of helpers.
//! A team's width is the pool's thread count (`rayon::current_num_threads`, so
//! `RAYON_NUM_THREADS` and a test's pool both set it) divided among the rounds running
//! in the process: two jobs planning at once on two cores each run on their own thread,
//! with no hand-overs at all.

use std::any::Any;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::thread::{self, Thread};
use std::time::{Duration, Instant};

/// How long a helper spins for the next batch before it parks: longer than the serial
/// part between two batches, far shorter than a scheduler's time slice.
const SPIN: Duration = Duration::from_micros(50);
/// Spins between two looks at the clock.
const SPINS_PER_CHECK: u32 = 64;

/// Rounds running in this process, teams of one included.
static ACTIVE: AtomicUsize = AtomicUsize::new(0);

/// A batch's task, type-erased: valid while the batch's thread waits in [`Team::map`].
type Task<'a> = &'a (dyn Fn(usize) + Sync);

/// What the round's thread and its helpers share.
struct Shared {
    /// The open batch: tasks `n = state >> 32`, next unclaimed `state & 0xffff_ffff`.
    /// A claim is a compare-and-swap, so a helper late from an old batch cannot take a
    /// task it did not see.
    state: AtomicU64,
    /// Points at the open batch's [`Task`].
    task: AtomicPtr<()>,
    /// Tasks of the open batch finished (run, or panicked).
    done: AtomicUsize,
    /// The first panic of the open batch, raised again on the round's thread.
    panic: Mutex<Option<Box<dyn Any + Send>>>,
    stop: AtomicBool,
    /// Per helper: parked, or about to park (the round's thread then unparks it).
    sleeping: Vec<AtomicBool>,
    /// The pool's thread count when the team formed.
    threads: usize,
    /// Whether the team shares the pool's threads with the other rounds running.
    share: bool,
}

impl Shared {
    /// Claims the next task of the open batch, if one is left.
    fn claim(&self) -> Option<usize> {
        let mut s = self.state.load(Ordering::Acquire);
        loop {
            let (n, next) = ((s >> 32) as usize, (s & 0xffff_ffff) as usize);
            if next >= n {
                return None;
            }
            match self
                .state
                .compare_exchange_weak(s, s + 1, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => return Some(next),
                Err(now) => s = now,
            }
        }
    }

    /// Whether the open batch has a task left.
    fn open(&self) -> bool {
        let s = self.state.load(Ordering::SeqCst);
        (s & 0xffff_ffff) < (s >> 32)
    }

    /// Runs claimed task `i` and counts it done, a panic included (kept for the round's
    /// thread), so that the batch always completes.
    fn run(&self, i: usize) {
        // SAFETY: a task was claimed, so the batch is open: its thread waits in `map`
        // until `done` counts this task, and the task it points at outlives that wait.
        let task: Task = unsafe { *(self.task.load(Ordering::Acquire) as *const Task) };
        if let Err(p) = catch_unwind(AssertUnwindSafe(|| task(i))) {
            let mut slot = self.panic.lock().unwrap_or_else(|e| e.into_inner());
            slot.get_or_insert(p);
        }
        self.done.fetch_add(1, Ordering::Release);
    }

    /// Helpers that may work on a batch now: the pool's threads shared among the rounds
    /// running, less the round's own thread.
    fn width(&self) -> usize {
        let rounds = if self.share {
            ACTIVE.load(Ordering::Relaxed)
        } else {
            1
        };
        helpers_for(self.threads, rounds)
    }
}

/// Helpers a round may use with `threads` pool threads and `rounds` rounds running (its
/// own included): an equal share of the threads, less the round's own.
fn helpers_for(threads: usize, rounds: usize) -> usize {
    (threads / rounds.max(1)).saturating_sub(1)
}

/// The round's handle on its team.
pub(super) struct Team<'a> {
    shared: &'a Shared,
    helpers: Vec<Thread>,
}

/// Runs `f` with a team as wide as the pool's thread count allows, shared with the other
/// rounds running.
pub(super) fn with_team<R>(f: impl FnOnce(&Team) -> R) -> R {
    team_of(rayon::current_num_threads(), true, f)
}

/// Runs `f` with a team of `threads` threads (the caller's included), sharing them with
/// the other rounds running if `share`.
pub(super) fn team_of<R>(threads: usize, share: bool, f: impl FnOnce(&Team) -> R) -> R {
    let threads = threads.max(1);
    let shared = Shared {
        state: AtomicU64::new(0),
        task: AtomicPtr::new(std::ptr::null_mut()),
        done: AtomicUsize::new(0),
        panic: Mutex::new(None),
        stop: AtomicBool::new(false),
        sleeping: (1..threads).map(|_| AtomicBool::new(false)).collect(),
        threads,
        share,
    };
    let _active = Active::enter();
    thread::scope(|s| {
        let mut helpers = Vec::with_capacity(threads - 1);
        for h in 0..threads - 1 {
            let shared = &shared;
            let spawned = thread::Builder::new()
                .name("graph-team".into())
                .spawn_scoped(s, move || helper(shared, h));
            // A helper that cannot start leaves the team narrower, nothing else.
            if let Ok(handle) = spawned {
                helpers.push(handle.thread().clone());
            }
        }
        let team = Team {
            shared: &shared,
            helpers,
        };
        // Stops the helpers however `f` ends, so that the scope's join returns.
        let _stop = Stop(&team);
        f(&team)
    })
}

/// Counts a round in [`ACTIVE`] while it runs.
struct Active;

impl Active {
    fn enter() -> Self {
        ACTIVE.fetch_add(1, Ordering::Relaxed);
        Active
    }
}

impl Drop for Active {
    fn drop(&mut self) {
        ACTIVE.fetch_sub(1, Ordering::Relaxed);
    }
}

struct Stop<'t, 'a>(&'t Team<'a>);

impl Drop for Stop<'_, '_> {
    fn drop(&mut self) {
        self.0.shared.stop.store(true, Ordering::SeqCst);
        for t in &self.0.helpers {
            t.unpark();
        }
    }
}

impl Team<'_> {
    /// `f(0), .., f(n - 1)` on the team, in that order of results.
    pub fn map<T: Send>(&self, n: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
        let sh = self.shared;
        if n <= 1 || self.helpers.is_empty() || sh.width() == 0 || n > u32::MAX as usize {
            return (0..n).map(f).collect();
        }
        let slots: Vec<Mutex<Option<T>>> = (0..n).map(|_| Mutex::new(None)).collect();
        let run = |i: usize| {
            let r = f(i);
            *slots[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
        };
        let task: Task = &run;
        sh.done.store(0, Ordering::Relaxed);
        sh.task
            .store(&task as *const Task as *mut (), Ordering::Relaxed);
        // Publishes the batch (and, by release, the task above).
        sh.state.store((n as u64) << 32, Ordering::SeqCst);
        for (t, asleep) in self.helpers.iter().zip(&sh.sleeping) {
            if asleep.load(Ordering::SeqCst) {
                t.unpark();
            }
        }
        while let Some(i) = sh.claim() {
            sh.run(i);
        }
        // The helpers' last tasks: a few microseconds at most.
        let mut spins = 0u32;
        while sh.done.load(Ordering::Acquire) < n {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(1 << 16) {
                thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        let panicked = sh.panic.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(p) = panicked {
            resume_unwind(p);
        }
        slots
            .into_iter()
            .map(|s| {
                s.into_inner()
                    .unwrap_or_else(|e| e.into_inner())
                    .expect("every task of a completed batch wrote its slot")
            })
            .collect()
    }
}

/// A helper's life: take tasks while a batch is open, spin a while for the next, park.
fn helper(sh: &Shared, h: usize) {
    let asleep = &sh.sleeping[h];
    let mut idle_since: Option<Instant> = None;
    let mut spins = 0u32;
    loop {
        if h < sh.width() {
            if let Some(i) = sh.claim() {
                sh.run(i);
                idle_since = None;
                continue;
            }
        }
        if sh.stop.load(Ordering::Acquire) {
            return;
        }
        spins = spins.wrapping_add(1);
        if !spins.is_multiple_of(SPINS_PER_CHECK) {
            std::hint::spin_loop();
            continue;
        }
        let since = *idle_since.get_or_insert_with(Instant::now);
        if since.elapsed() < SPIN {
            continue;
        }
        // Parks unless a batch opened (or the round ended) after it said so: the round's
        // thread reads `asleep` after it publishes a batch, so one of the two sees the
        // other.
        asleep.store(true, Ordering::SeqCst);
        let wanted = sh.open() && h < sh.width();
        if !wanted && !sh.stop.load(Ordering::SeqCst) {
            thread::park();
        }
        asleep.store(false, Ordering::SeqCst);
        idle_since = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    /// Waits (up to 10 s) until two tasks of a batch have started: with two threads the
    /// first task claimed holds its thread, so the other thread must take the second.
    fn both_threads(started: &AtomicUsize) {
        started.fetch_add(1, Ordering::SeqCst);
        let t0 = Instant::now();
        while started.load(Ordering::SeqCst) < 2 && t0.elapsed() < Duration::from_secs(10) {
            thread::sleep(Duration::from_micros(100));
        }
    }

    fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool")
            .install(f)
    }

    #[test]
    fn results_come_back_in_task_order_on_any_width() {
        for threads in [1, 2, 3, 5] {
            let out = in_pool(threads, || {
                with_team(|team| {
                    (0..200)
                        .map(|b| team.map(b % 37, |i| (b, i * i)))
                        .collect::<Vec<_>>()
                })
            });
            for (b, v) in out.iter().enumerate() {
                let want: Vec<_> = (0..b % 37).map(|i| (b, i * i)).collect();
                assert_eq!(v, &want, "threads {threads} batch {b}");
            }
        }
    }

    #[test]
    fn rounds_share_the_pools_threads() {
        assert_eq!(helpers_for(1, 1), 0);
        assert_eq!(helpers_for(2, 1), 1);
        assert_eq!(helpers_for(2, 2), 0);
        assert_eq!(helpers_for(2, 3), 0);
        assert_eq!(helpers_for(4, 2), 1);
        assert_eq!(helpers_for(16, 3), 4);
        assert_eq!(helpers_for(2, 0), 1);
    }

    #[test]
    fn every_task_runs_once() {
        let count = AtomicUsize::new(0);
        let hits: Vec<AtomicUsize> = (0..64).map(|_| AtomicUsize::new(0)).collect();
        team_of(4, false, |team| {
            for _ in 0..500 {
                team.map(64, |i| {
                    hits[i].fetch_add(1, Ordering::Relaxed);
                    count.fetch_add(1, Ordering::Relaxed);
                });
            }
        });
        assert_eq!(count.load(Ordering::Relaxed), 64 * 500);
        assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 500));
    }

    #[test]
    fn batches_after_a_pause_still_run() {
        // The helper parks after its spin; the next batch unparks it, and it takes tasks.
        let (first, second) = (AtomicUsize::new(0), AtomicUsize::new(0));
        let (a, b) = team_of(2, false, |team| {
            let a = team.map(8, |i| {
                both_threads(&first);
                (i, thread::current().id())
            });
            thread::sleep(Duration::from_millis(20));
            let b = team.map(8, |i| {
                both_threads(&second);
                (i, thread::current().id())
            });
            (a, b)
        });
        for batch in [a, b] {
            let order: Vec<_> = batch.iter().map(|r| r.0).collect();
            assert_eq!(order, (0..8).collect::<Vec<_>>());
            let threads: std::collections::HashSet<_> = batch.iter().map(|r| r.1).collect();
            assert_eq!(threads.len(), 2, "one thread ran the whole batch");
        }
    }

    /// The service lowers its planner threads' priority (a pool start handler); a round's
    /// helpers, spawned from the round's thread, must run at that priority too.
    #[cfg(target_os = "linux")]
    #[test]
    fn helpers_run_at_the_rounds_priority() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .start_handler(|_| {
                // SAFETY: setpriority only reads its arguments; who = 0 is this thread.
                unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 7) };
            })
            .build()
            .expect("pool");
        // Not shared: other tests' rounds may be running.
        let started = AtomicUsize::new(0);
        let seen = pool.install(|| {
            team_of(2, false, |team| {
                team.map(16, |_| {
                    both_threads(&started);
                    // SAFETY: getpriority only reads its arguments.
                    let nice = unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
                    (thread::current().id(), nice)
                })
            })
        });
        let threads: std::collections::HashSet<_> = seen.iter().map(|s| s.0).collect();
        assert!(threads.len() >= 2, "the helper took no task");
        assert!(
            seen.iter().all(|s| s.1 == 7),
            "not every task ran at nice 7: {seen:?}"
        );
    }

    #[test]
    fn a_panicking_task_reaches_the_round_and_the_team_ends() {
        for threads in [1, 2, 3] {
            let r = catch_unwind(|| {
                team_of(threads, false, |team| {
                    team.map(16, |i| {
                        thread::sleep(Duration::from_micros(200));
                        assert_ne!(i, 11, "task 11");
                        i
                    })
                })
            });
            let msg = r.expect_err("the panic reaches the caller");
            let text = msg.downcast_ref::<String>().cloned().unwrap_or_default();
            assert!(text.contains("task 11"), "{text}");
        }
    }
}
