//! Live jobs: the latest snapshot of each job that a planner here runs or somebody watches
//! (a `watch` channel per job), and for a run here the [`Run`] its planner polls and
//! reports into. Entries exist only while needed: a run or a subscriber. The [`Hub`] is
//! owned by the queue ([`super::queue::Queue`]); everything else reaches it through the
//! queue's narrow methods.
//!
//! A planner reports its progress into a [`ProgressCell`] (atomics, no lock), never into
//! the channel or the store itself: planner threads run under `SCHED_IDLE`, and one that
//! lost its core while holding the channel's lock or the store's would hold up the status
//! reads or the submissions behind it until a core fell idle. The progress publisher
//! ([`super::progress`]) moves the cell's news on to the channel and the store.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::watch;
use uuid::Uuid;

use super::job::Job;
use crate::service::lock;
use crate::service::store::{JobState, ProgressSnapshot};
/// The latest progress of a run, written by its planner threads without blocking anyone
/// and read by the progress publisher without waiting for them (a sequence lock whose reader
/// gives up, instead of spinning, while a write is under way).
#[derive(Default)]
pub struct ProgressCell {
    /// Odd while a write is under way; advances by two per write.
    seq: AtomicU64,
    round: AtomicU64,
    nodes: AtomicU64,
    cost: AtomicU64,
    cuts: AtomicU64,
    elapsed: AtomicU64,
    /// Orders the planner threads among themselves (the reader never takes it).
    writer: Mutex<()>,
}

impl ProgressCell {
    pub fn store(&self, p: &ProgressSnapshot) {
        let _w = lock(&self.writer);
        let s = self.seq.load(Ordering::Relaxed);
        self.seq.store(s + 1, Ordering::Relaxed);
        std::sync::atomic::fence(Ordering::Release);
        self.round.store(p.round as u64, Ordering::Relaxed);
        self.nodes.store(p.nodes_expanded, Ordering::Relaxed);
        self.cost
            .store(p.best_cost.unwrap_or(f64::NAN).to_bits(), Ordering::Relaxed);
        self.cuts.store(p.cuts as u64, Ordering::Relaxed);
        self.elapsed.store(p.elapsed_s.to_bits(), Ordering::Relaxed);
        self.seq.store(s + 2, Ordering::Release);
    }

    /// The progress written last and its sequence number (0: none yet), or None while a
    /// write is under way (ask again later).
    pub fn load(&self) -> Option<(u64, ProgressSnapshot)> {
        let s = self.seq.load(Ordering::Acquire);
        if s == 0 {
            return Some((0, ProgressSnapshot::default()));
        }
        if s % 2 == 1 {
            return None;
        }
        let cost = f64::from_bits(self.cost.load(Ordering::Relaxed));
        let p = ProgressSnapshot {
            round: self.round.load(Ordering::Relaxed) as usize,
            nodes_expanded: self.nodes.load(Ordering::Relaxed),
            best_cost: (!cost.is_nan()).then_some(cost),
            cuts: self.cuts.load(Ordering::Relaxed) as usize,
            elapsed_s: f64::from_bits(self.elapsed.load(Ordering::Relaxed)),
        };
        std::sync::atomic::fence(Ordering::Acquire);
        (self.seq.load(Ordering::Relaxed) == s).then_some((s, p))
    }
}

/// Why a run was asked to stop, beside its cancel flag.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Stop {
    /// A user asked to cancel: the run stores its best plan as `cancelled`.
    pub by_user: bool,
    /// The service is shutting down: the job goes back to the queue.
    pub shutdown: bool,
    /// This instance lost the job (its lease was taken back): the run records nothing.
    pub lost: bool,
}

/// A run of a job on a planner thread here.
pub struct Run {
    /// Polled by the planner: the one flag read without a lock, since a planner thread must
    /// never wait for anyone. Whoever sets it says why in `stop` first.
    pub cancel: AtomicBool,
    /// The run's progress as its planner reports it (see the module doc).
    pub progress: ProgressCell,
    stop: Mutex<Stop>,
    /// Whether progress may still go to the store: the publisher writes under this lock and
    /// the runner clears it once the plan is done, so that no progress write (and no lease
    /// renewal it answers) comes after the run's end.
    writes: Mutex<bool>,
}

impl Run {
    fn new() -> Run {
        Run {
            cancel: AtomicBool::new(false),
            progress: ProgressCell::default(),
            stop: Mutex::new(Stop::default()),
            writes: Mutex::new(true),
        }
    }

    fn halt(&self, why: impl FnOnce(&mut Stop)) {
        why(&mut lock(&self.stop));
        self.cancel.store(true, Ordering::SeqCst);
    }

    /// A user's cancel (here or through another instance).
    pub fn cancel_by_user(&self) {
        self.halt(|s| s.by_user = true);
    }

    /// The shutdown's interruption.
    pub fn interrupt(&self) {
        self.halt(|s| s.shutdown = true);
    }

    /// The lease was taken back.
    pub fn lose(&self) {
        self.halt(|s| s.lost = true);
    }

    /// Why the run was asked to stop (all false: it was not).
    pub fn stop(&self) -> Stop {
        *lock(&self.stop)
    }

    /// Runs `write` (a progress write to the store) unless the run has ended.
    pub fn write_progress(&self, write: impl FnOnce()) {
        let open = lock(&self.writes);
        if *open {
            write();
        }
    }

    /// No progress write from now on; waits for one under way to end.
    pub fn end_writes(&self) {
        *lock(&self.writes) = false;
    }
}

/// A live job: its watchers' channel, and its run when a planner here runs it.
struct Entry {
    tx: watch::Sender<Job>,
    run: Option<Arc<Run>>,
}

/// Live jobs by id.
#[derive(Default)]
pub struct Hub {
    map: Mutex<HashMap<Uuid, Entry>>,
}

impl Hub {
    /// Subscribes to `id`'s snapshots, making its entry from `init` when there is none.
    pub fn subscribe(&self, id: Uuid, init: impl FnOnce() -> Job) -> watch::Receiver<Job> {
        lock(&self.map)
            .entry(id)
            .or_insert_with(|| Entry {
                tx: watch::Sender::new(init()),
                run: None,
            })
            .tx
            .subscribe()
    }

    /// A run of `id` begins here, its watchers seeing `job`.
    pub fn begin_run(&self, id: Uuid, job: Job) -> Arc<Run> {
        let mut m = lock(&self.map);
        let e = m.entry(id).or_insert_with(|| Entry {
            tx: watch::Sender::new(job.clone()),
            run: None,
        });
        e.tx.send_replace(job);
        let run = Arc::new(Run::new());
        e.run = Some(run.clone());
        run
    }

    /// The run of `id` here, if one plans it.
    pub fn run(&self, id: Uuid) -> Option<Arc<Run>> {
        lock(&self.map).get(&id).and_then(|e| e.run.clone())
    }

    /// Every run here.
    pub fn runs(&self) -> Vec<(Uuid, Arc<Run>)> {
        lock(&self.map)
            .iter()
            .filter_map(|(id, e)| e.run.clone().map(|r| (*id, r)))
            .collect()
    }

    /// The snapshot of `id` while a run here plans it.
    pub fn running(&self, id: Uuid) -> Option<Job> {
        let m = lock(&self.map);
        let e = m.get(&id).filter(|e| e.run.is_some())?;
        let job = e.tx.borrow();
        (job.state == JobState::Running).then(|| job.clone())
    }

    /// The snapshot of `id`, whoever keeps it live.
    pub fn snapshot(&self, id: Uuid) -> Option<Job> {
        lock(&self.map).get(&id).map(|e| e.tx.borrow().clone())
    }

    /// Changes `id`'s snapshot as `f` says, telling its watchers when `f` returns true.
    pub fn modify(&self, id: Uuid, f: impl FnOnce(&mut Job) -> bool) {
        if let Some(e) = lock(&self.map).get(&id) {
            e.tx.send_if_modified(f);
        }
    }

    /// [`Hub::modify`], unless a run here plans `id` (its own snapshots win).
    pub fn modify_watched(&self, id: Uuid, f: impl FnOnce(&mut Job) -> bool) {
        if let Some(e) = lock(&self.map).get(&id).filter(|e| e.run.is_none()) {
            e.tx.send_if_modified(f);
        }
    }

    /// The jobs somebody here watches that no run here plans.
    pub fn watched_elsewhere(&self) -> Vec<Uuid> {
        lock(&self.map)
            .iter()
            .filter(|(_, e)| e.run.is_none() && e.tx.receiver_count() > 0)
            .map(|(id, _)| *id)
            .collect()
    }

    /// Publishes the final snapshot and forgets the job.
    pub fn finish(&self, id: Uuid, job: Job) {
        if let Some(e) = lock(&self.map).remove(&id) {
            e.tx.send_replace(job);
        }
    }

    /// [`Hub::finish`], unless a run here plans `id`.
    pub fn finish_watched(&self, id: Uuid, job: Job) {
        let mut m = lock(&self.map);
        if m.get(&id).is_some_and(|e| e.run.is_none()) {
            if let Some(e) = m.remove(&id) {
                e.tx.send_replace(job);
            }
        }
    }

    /// A run here ended without a final view (handed back, or unreadable): the entry stays
    /// for its watchers only.
    pub fn end_run(&self, id: Uuid) {
        let mut m = lock(&self.map);
        if let Some(e) = m.get_mut(&id) {
            e.run = None;
            if e.tx.receiver_count() == 0 {
                m.remove(&id);
            }
        }
    }

    /// Forgets a job nobody watches and no run here plans.
    pub fn release(&self, id: Uuid) {
        let mut m = lock(&self.map);
        if m.get(&id)
            .is_some_and(|e| e.tx.receiver_count() == 0 && e.run.is_none())
        {
            m.remove(&id);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cell_gives_back_what_was_written_last_with_its_number() {
        let c = ProgressCell::default();
        assert_eq!(c.load(), Some((0, ProgressSnapshot::default())));
        let p = ProgressSnapshot {
            round: 2,
            nodes_expanded: 1234,
            best_cost: Some(0.5),
            cuts: 3,
            elapsed_s: 1.25,
        };
        c.store(&p);
        c.store(&ProgressSnapshot { cuts: 4, ..p });
        let (n, got) = c.load().unwrap();
        assert_eq!(n, 4);
        assert_eq!(got, ProgressSnapshot { cuts: 4, ..p });
    }

    #[test]
    fn a_run_says_why_it_stopped_and_writes_nothing_after_its_end() {
        let run = Run::new();
        assert_eq!(run.stop(), Stop::default());
        run.interrupt();
        run.cancel_by_user();
        assert!(run.cancel.load(Ordering::SeqCst));
        let s = run.stop();
        assert!(s.by_user && s.shutdown && !s.lost);
        let mut writes = 0;
        run.write_progress(|| writes += 1);
        run.end_writes();
        run.write_progress(|| writes += 1);
        assert_eq!(writes, 1);
    }

    #[test]
    fn an_entry_lives_while_a_run_or_a_watcher_needs_it() {
        let hub = Hub::default();
        let id = Uuid::new_v4();
        let job = crate::service::app::job::tests::job(id, JobState::Running);
        let run = hub.begin_run(id, job.clone());
        assert!(Arc::ptr_eq(&hub.run(id).unwrap(), &run));
        assert_eq!(hub.running(id).map(|j| j.state), Some(JobState::Running));
        let rx = hub.subscribe(id, || unreachable!("the run's entry exists"));
        assert!(hub.watched_elsewhere().is_empty());
        hub.end_run(id);
        // A watcher keeps the entry after the run was handed back...
        assert_eq!(hub.watched_elsewhere(), vec![id]);
        assert!(hub.running(id).is_none());
        drop(rx);
        // ...and nobody left, the entry goes.
        hub.release(id);
        assert!(hub.snapshot(id).is_none());
    }
}
