//! The status cache: the last known view of each job this instance has seen, so that
//! `GET /v1/jobs/{id}` answers from memory, touching neither the store nor any lock a
//! planner or the store holds for long (only a shard's `RwLock`, held for one clone).
//!
//! How entries stay true:
//! - every transition this instance makes (submit, claim, finish, cancel, hand-back) writes
//!   its entry through, after the store committed it;
//! - a miss reads the store and fills the entry, unless a write or a removal came in
//!   between (then the read is answered but not kept: a fill never overwrites newer news);
//! - on a shared store, the sync thread re-reads every cached job that is neither finished
//!   nor run here once per [`super::sync::SYNC_EVERY`], so a job that another instance
//!   claims, finishes or cancels reads so here within that interval plus one store round
//!   trip;
//! - a finished job never changes again, but the store may forget it (retention): finished
//!   entries are re-read from the store after [`FINISHED_TTL`].
//!
//! Bounded: at most [`CAPACITY`] entries; when full, the least recently used eighth goes.
//! Sixteen shards, each an `RwLock` held for one map operation: reads of different jobs do
//! not meet, and nothing slow (no store call, no planner) runs under one.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::RwLock;
use std::time::{Duration, Instant};

use uuid::Uuid;

use super::jobs::Job;

/// Most jobs held.
pub const CAPACITY: usize = 16_384;
/// How long a finished job is served without asking the store whether it still exists.
pub const FINISHED_TTL: Duration = Duration::from_secs(10);
const SHARDS: usize = 16;

struct Entry {
    job: Job,
    /// Bumped on every write: a sync poll replaces only the version it saw.
    ver: u64,
    /// When the entry was written or filled.
    at: Instant,
    /// The cache's clock at the last read: the eviction order.
    used: AtomicU64,
}

/// Job views by id (see the module doc).
pub struct StatusCache {
    shards: Vec<RwLock<HashMap<Uuid, Entry>>>,
    /// Advances on every removal (eviction, forget): a fill whose store read started before
    /// one is dropped, since the removed entry may have been newer than the read.
    removals: AtomicU64,
    /// Versions and read stamps.
    clock: AtomicU64,
}

impl Default for StatusCache {
    fn default() -> Self {
        StatusCache {
            shards: (0..SHARDS).map(|_| RwLock::new(HashMap::new())).collect(),
            removals: AtomicU64::new(0),
            clock: AtomicU64::new(1),
        }
    }
}

/// A token taken before a store read, to fill the cache with what it returned.
#[derive(Debug, Clone, Copy)]
pub struct FillToken(u64);

type Shard = HashMap<Uuid, Entry>;

impl StatusCache {
    fn shard(&self, id: Uuid) -> &RwLock<Shard> {
        // A v4 id's low bits are random.
        &self.shards[(id.as_u128() as usize) % SHARDS]
    }

    fn read(&self, id: Uuid) -> std::sync::RwLockReadGuard<'_, Shard> {
        self.shard(id).read().unwrap_or_else(|e| e.into_inner())
    }

    fn write(&self, id: Uuid) -> std::sync::RwLockWriteGuard<'_, Shard> {
        self.shard(id).write().unwrap_or_else(|e| e.into_inner())
    }

    fn tick(&self) -> u64 {
        self.clock.fetch_add(1, Ordering::Relaxed)
    }

    /// The cached view of `id`, unless absent or a finished job older than
    /// [`FINISHED_TTL`].
    pub fn get(&self, id: Uuid) -> Option<Job> {
        let shard = self.read(id);
        let e = shard.get(&id)?;
        if expired(e) {
            return None;
        }
        e.used.store(self.tick(), Ordering::Relaxed);
        Some(e.job.clone())
    }

    /// Writes a view this instance just committed to the store.
    pub fn put(&self, job: Job) {
        self.make_room();
        let e = self.entry(job);
        self.write(e.job.id).insert(e.job.id, e);
    }

    /// Changes the entry of `id`, if there is one, the way `f` says.
    pub fn update(&self, id: Uuid, f: impl FnOnce(&mut Job)) {
        let ver = self.tick();
        if let Some(e) = self.write(id).get_mut(&id) {
            f(&mut e.job);
            e.ver = ver;
            e.at = Instant::now();
        }
    }

    /// Forgets `id` (the store deleted it, or its cached state can no longer be trusted).
    pub fn forget(&self, id: Uuid) {
        self.removals.fetch_add(1, Ordering::SeqCst);
        self.write(id).remove(&id);
    }

    /// Forgets every job that finished before `cutoff`: the retention sweep deleted them
    /// from the store, and a read must answer 404 at once, not a finished view.
    pub fn forget_finished_before(&self, cutoff: chrono::DateTime<chrono::Utc>) {
        self.removals.fetch_add(1, Ordering::SeqCst);
        for s in &self.shards {
            s.write()
                .unwrap_or_else(|e| e.into_inner())
                .retain(|_, e| !(e.job.state.is_terminal() && e.job.finished_at < Some(cutoff)));
        }
    }

    /// Forgets every job that has not finished: after a recovery sweep moved jobs this
    /// cache may hold.
    pub fn forget_unfinished(&self) {
        self.removals.fetch_add(1, Ordering::SeqCst);
        for s in &self.shards {
            s.write()
                .unwrap_or_else(|e| e.into_inner())
                .retain(|_, e| e.job.state.is_terminal());
        }
    }

    /// Take before reading the store for [`StatusCache::fill`].
    pub fn token(&self) -> FillToken {
        FillToken(self.removals.load(Ordering::SeqCst))
    }

    /// Keeps a view read from the store after `token` was taken, unless the cache holds a
    /// live entry for it (written meanwhile: newer than the read) or removed anything since
    /// (the removed entry could have been newer). Returns whether it was kept.
    pub fn fill(&self, token: FillToken, job: Job) -> bool {
        self.make_room();
        let e = self.entry(job);
        let mut shard = self.write(e.job.id);
        if self.removals.load(Ordering::SeqCst) != token.0 {
            return false;
        }
        if shard.get(&e.job.id).is_some_and(|old| !expired(old)) {
            return false;
        }
        shard.insert(e.job.id, e);
        true
    }

    /// The cached jobs that have not finished, with the version of each, for the sync poll.
    pub fn unfinished(&self) -> Vec<(Uuid, u64)> {
        let mut out = Vec::new();
        for s in &self.shards {
            let s = s.read().unwrap_or_else(|e| e.into_inner());
            out.extend(
                s.iter()
                    .filter(|(_, e)| !e.job.state.is_terminal())
                    .map(|(id, e)| (*id, e.ver)),
            );
        }
        out
    }

    /// Replaces an entry by what a sync poll re-read, if it still has the version the poll
    /// saw (a write since is newer than the read).
    pub fn refresh(&self, ver: u64, job: Job) -> bool {
        let next = self.tick();
        let mut shard = self.write(job.id);
        match shard.get_mut(&job.id) {
            Some(e) if e.ver == ver => {
                e.job = job;
                e.ver = next;
                e.at = Instant::now();
                true
            }
            _ => false,
        }
    }

    /// How many jobs are cached.
    pub fn len(&self) -> usize {
        self.shards
            .iter()
            .map(|s| s.read().unwrap_or_else(|e| e.into_inner()).len())
            .sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn entry(&self, job: Job) -> Entry {
        let now = self.tick();
        Entry {
            job,
            ver: now,
            at: Instant::now(),
            used: AtomicU64::new(now),
        }
    }

    /// Drops the least recently used eighth when full (O(n), once every n/8 inserts at
    /// most).
    fn make_room(&self) {
        if self.len() < CAPACITY {
            return;
        }
        self.removals.fetch_add(1, Ordering::SeqCst);
        let mut stamps: Vec<u64> = Vec::with_capacity(CAPACITY);
        for s in &self.shards {
            let s = s.read().unwrap_or_else(|e| e.into_inner());
            stamps.extend(s.values().map(|e| e.used.load(Ordering::Relaxed)));
        }
        if stamps.is_empty() {
            return;
        }
        let k = (stamps.len() / 8).max(1);
        let (_, cut, _) = stamps.select_nth_unstable(k - 1);
        let cut = *cut;
        for s in &self.shards {
            s.write()
                .unwrap_or_else(|e| e.into_inner())
                .retain(|_, e| e.used.load(Ordering::Relaxed) > cut);
        }
    }
}

/// A finished entry old enough to be checked against the store again.
fn expired(e: &Entry) -> bool {
    e.job.state.is_terminal() && e.at.elapsed() >= FINISHED_TTL
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::store::{JobState, ProgressSnapshot};
    use chrono::Utc;

    fn job(state: JobState) -> Job {
        Job {
            id: Uuid::new_v4(),
            state,
            created_at: Utc::now(),
            started_at: None,
            finished_at: None,
            progress: ProgressSnapshot::default(),
            error: None,
            cancel_requested: false,
            attempts: 0,
            scenario: None,
            planner: None,
            submitted_by: None,
        }
    }

    #[test]
    fn retention_forgets_what_finished_before_the_cutoff_only() {
        let c = StatusCache::default();
        let now = Utc::now();
        let mut old = job(JobState::Succeeded);
        old.finished_at = Some(now - chrono::Duration::hours(2));
        let mut new = job(JobState::Cancelled);
        new.finished_at = Some(now);
        let running = job(JobState::Running);
        for j in [&old, &new, &running] {
            c.put(j.clone());
        }
        c.forget_finished_before(now - chrono::Duration::hours(1));
        assert!(c.get(old.id).is_none());
        assert!(c.get(new.id).is_some());
        assert!(c.get(running.id).is_some());
    }

    #[test]
    fn a_fill_never_overwrites_a_later_write() {
        let c = StatusCache::default();
        let queued = job(JobState::Queued);
        let token = c.token();
        // A worker claims the job between the store read and the fill.
        c.put(Job {
            state: JobState::Running,
            ..queued.clone()
        });
        assert!(!c.fill(token, queued.clone()));
        assert_eq!(c.get(queued.id).map(|j| j.state), Some(JobState::Running));
    }

    #[test]
    fn a_fill_keeps_a_miss_and_refresh_skips_after_a_write() {
        let c = StatusCache::default();
        let q = job(JobState::Queued);
        assert!(c.get(q.id).is_none());
        assert!(c.fill(c.token(), q.clone()));
        assert_eq!(c.get(q.id).map(|j| j.state), Some(JobState::Queued));

        let seen = c.unfinished();
        assert_eq!(seen.len(), 1);
        let ver = seen[0].1;
        c.update(q.id, |j| j.cancel_requested = true);
        let stale = Job {
            state: JobState::Running,
            ..q.clone()
        };
        assert!(!c.refresh(ver, stale.clone()));
        assert!(c.get(q.id).is_some_and(|j| j.cancel_requested));
        let ver = c.unfinished()[0].1;
        assert!(c.refresh(ver, stale));
        assert_eq!(c.get(q.id).map(|j| j.state), Some(JobState::Running));
    }

    #[test]
    fn recovery_forgets_unfinished_jobs_only() {
        let c = StatusCache::default();
        let (q, done) = (job(JobState::Running), job(JobState::Succeeded));
        c.put(q.clone());
        c.put(done.clone());
        c.forget_unfinished();
        assert!(c.get(q.id).is_none());
        assert_eq!(c.get(done.id).map(|j| j.state), Some(JobState::Succeeded));
        // A store read from before the sweep is not kept.
        let token = c.token();
        c.forget(done.id);
        assert!(c.is_empty());
        assert!(!c.fill(token, q));
    }

    #[test]
    fn stays_bounded_and_keeps_what_is_read() {
        let c = StatusCache::default();
        let hot = job(JobState::Queued);
        c.put(hot.clone());
        for _ in 0..CAPACITY + 100 {
            assert!(c.get(hot.id).is_some());
            c.put(job(JobState::Succeeded));
        }
        assert!(c.len() <= CAPACITY);
        assert!(c.get(hot.id).is_some());
    }
}
