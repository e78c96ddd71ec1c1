//! Live jobs: the cancel flags a planner polls and the latest snapshot of a job that a
//! worker here runs or somebody watches (a `watch` channel per job). Entries exist only
//! while needed: a worker's run or a subscriber.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::watch;
use uuid::Uuid;

use super::jobs::Job;
use crate::service::lock;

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
