//! Live jobs: the cancel flags a planner polls and the latest snapshot of a job that a
//! worker here runs or somebody watches (a `watch` channel per job). Entries exist only
//! while needed: a worker's run or a subscriber.
//!
//! A planner reports its progress into a [`ProgressCell`] (atomics, no lock), never into
//! the channel or the store itself: planner threads run under `SCHED_IDLE`, and one that
//! lost its core while holding the channel's lock or the store's would hold up the status
//! reads or the submissions behind it until a core fell idle. The progress thread (see
//! [`super::workers`]) moves the cell's news on to the channel and the store.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::watch;
use uuid::Uuid;

use super::jobs::Job;
use crate::service::lock;
use crate::service::store::ProgressSnapshot;

/// The latest progress of a run, written by its planner threads without blocking anyone
/// and read by the progress thread without waiting for them (a sequence lock whose reader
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

/// A job somebody watches or a worker runs.
pub struct Live {
    /// Polled by the planner.
    pub cancel: AtomicBool,
    /// Set when a user asked to cancel (as opposed to a shutdown interrupting the run).
    pub user_cancel: AtomicBool,
    /// Set when this instance lost the job (its lease was taken back): the run records
    /// nothing.
    pub lost: AtomicBool,
    /// A worker of this process runs it.
    pub running_here: AtomicBool,
    /// The run's progress as its planner reports it (see the module doc).
    pub progress: ProgressCell,
    /// Set while a worker here plans it: the progress thread writes its progress to the
    /// store only then.
    pub planning: AtomicBool,
    /// Held by the progress thread while it writes the run's progress to the store, and
    /// taken once by the worker when the plan is done, so that no write of progress (and
    /// no renewal it answers) comes after the run's end.
    pub flushing: Mutex<()>,
    pub tx: watch::Sender<Job>,
}

impl Live {
    pub fn cancel_by_user(&self) {
        self.user_cancel.store(true, Ordering::SeqCst);
        self.cancel.store(true, Ordering::SeqCst);
    }

    pub fn lose(&self) {
        self.lost.store(true, Ordering::SeqCst);
        self.cancel.store(true, Ordering::SeqCst);
    }
}

/// Live jobs by id.
#[derive(Default)]
pub struct Hub {
    map: Mutex<HashMap<Uuid, Arc<Live>>>,
}

impl Hub {
    /// The entry of `id`, made from `init` when there is none.
    pub fn entry(&self, id: Uuid, init: impl FnOnce() -> Job) -> Arc<Live> {
        lock(&self.map)
            .entry(id)
            .or_insert_with(|| {
                Arc::new(Live {
                    cancel: AtomicBool::new(false),
                    user_cancel: AtomicBool::new(false),
                    lost: AtomicBool::new(false),
                    running_here: AtomicBool::new(false),
                    progress: ProgressCell::default(),
                    planning: AtomicBool::new(false),
                    flushing: Mutex::new(()),
                    tx: watch::Sender::new(init()),
                })
            })
            .clone()
    }

    pub fn get(&self, id: Uuid) -> Option<Arc<Live>> {
        lock(&self.map).get(&id).cloned()
    }

    /// Publishes the final snapshot and forgets the job.
    pub fn finish(&self, id: Uuid, job: Job) {
        if let Some(l) = lock(&self.map).remove(&id) {
            l.tx.send_replace(job);
        }
    }

    /// Forgets a job nobody watches and no worker here runs.
    pub fn release(&self, id: Uuid) {
        let mut m = lock(&self.map);
        if let Some(l) = m.get(&id) {
            if l.tx.receiver_count() == 0 && !l.running_here.load(Ordering::SeqCst) {
                m.remove(&id);
            }
        }
    }

    pub fn all_with_ids(&self) -> Vec<(Uuid, Arc<Live>)> {
        lock(&self.map)
            .iter()
            .map(|(id, l)| (*id, l.clone()))
            .collect()
    }

    pub fn all(&self) -> Vec<Arc<Live>> {
        lock(&self.map).values().cloned().collect()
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
}
