//! The status cache: the last known view of each job this instance has seen, so that
//! `GET /v1/jobs/{id}` answers from memory, touching neither the store nor any lock a
//! planner or the store holds for long. A `moka` cache: concurrent, bounded to
//! [`CAPACITY`] jobs (TinyLFU admission, LRU eviction), and with a time to live per entry.
//!
//! How entries stay true:
//! - every transition this instance makes (submit, claim, finish, cancel, hand-back) writes
//!   its entry through, after the store committed it;
//! - a miss reads the store and fills the entry, unless a write or a removal came in
//!   between (then the read is answered but not kept: a fill never overwrites newer news);
//! - on a shared store, live sync ([`super::sync`]) re-reads every cached job that is neither finished
//!   nor run here once per [`super::sync::SYNC_EVERY`], so a job that another instance
//!   claims, finishes or cancels reads so here within that interval plus one store round
//!   trip;
//! - a finished job never changes again, but the store may forget it (retention): finished
//!   entries expire after [`FINISHED_TTL`] and are read from the store again; unfinished
//!   ones do not expire (the sync poll keeps them true).
//!
//! Every read-modify-write of one entry (update, fill, refresh, a conditional forget) is
//! one `and_compute_with`, which moka runs under that key's lock alone.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use moka::notification::RemovalCause;
use moka::ops::compute::Op;
use moka::sync::Cache;
use moka::Expiry;
use uuid::Uuid;

use super::job::Job;

/// Most jobs held.
pub const CAPACITY: usize = 16_384;
/// How long a finished job is served without asking the store whether it still exists.
pub const FINISHED_TTL: Duration = Duration::from_secs(10);

#[derive(Clone)]
struct Entry {
    job: Job,
    /// Bumped on every write: a sync poll replaces only the version it saw.
    ver: u64,
}

/// Finished jobs live [`FINISHED_TTL`] from their last write; the others until removed.
struct FinishedExpire;

impl FinishedExpire {
    fn ttl(e: &Entry) -> Option<Duration> {
        e.job.state.is_terminal().then_some(FINISHED_TTL)
    }
}

impl Expiry<Uuid, Entry> for FinishedExpire {
    fn expire_after_create(&self, _: &Uuid, e: &Entry, _: Instant) -> Option<Duration> {
        FinishedExpire::ttl(e)
    }

    fn expire_after_update(
        &self,
        _: &Uuid,
        e: &Entry,
        _: Instant,
        _: Option<Duration>,
    ) -> Option<Duration> {
        FinishedExpire::ttl(e)
    }
}

/// Job views by id (see the module doc).
pub struct StatusCache {
    jobs: Cache<Uuid, Entry>,
    /// Advances on every removal (eviction, forget): a fill whose store read started before
    /// one is dropped, since the removed entry may have been newer than the read.
    removals: Arc<AtomicU64>,
    /// Versions.
    clock: AtomicU64,
}

impl Default for StatusCache {
    fn default() -> Self {
        let removals = Arc::new(AtomicU64::new(0));
        let evicted = removals.clone();
        let jobs = Cache::builder()
            .max_capacity(CAPACITY as u64)
            .expire_after(FinishedExpire)
            .eviction_listener(move |_, _, cause| {
                // An expired entry was a finished job the store may read back as it is; one
                // pushed out for room may have been newer than a read in flight.
                if cause == RemovalCause::Size {
                    evicted.fetch_add(1, Ordering::SeqCst);
                }
            })
            .build();
        StatusCache {
            jobs,
            removals,
            clock: AtomicU64::new(1),
        }
    }
}

/// A token taken before a store read, to fill the cache with what it returned.
#[derive(Debug, Clone, Copy)]
pub struct FillToken(u64);

impl StatusCache {
    fn entry(&self, job: Job) -> Entry {
        Entry {
            job,
            ver: self.clock.fetch_add(1, Ordering::Relaxed),
        }
    }

    /// The cached view of `id`, unless absent or a finished job older than
    /// [`FINISHED_TTL`].
    pub fn get(&self, id: Uuid) -> Option<Job> {
        self.jobs.get(&id).map(|e| e.job)
    }

    /// Writes a view this instance just committed to the store.
    pub fn put(&self, job: Job) {
        let e = self.entry(job);
        self.jobs.insert(e.job.id, e);
    }

    /// Changes the entry of `id`, if there is one, the way `f` says.
    pub fn update(&self, id: Uuid, f: impl FnOnce(&mut Job)) {
        self.jobs.entry(id).and_compute_with(|old| match old {
            Some(old) => {
                let mut e = self.entry(old.into_value().job);
                f(&mut e.job);
                Op::Put(e)
            }
            None => Op::Nop,
        });
    }

    /// Forgets `id` (the store deleted it, or its cached state can no longer be trusted).
    pub fn forget(&self, id: Uuid) {
        self.removals.fetch_add(1, Ordering::SeqCst);
        self.jobs.invalidate(&id);
    }

    /// Forgets the entries `drop` picks, each checked under its key's lock.
    fn forget_if(&self, drop: impl Fn(&Job) -> bool) {
        self.removals.fetch_add(1, Ordering::SeqCst);
        for (id, e) in self.jobs.iter() {
            if drop(&e.job) {
                self.jobs.entry(*id).and_compute_with(|cur| match cur {
                    Some(cur) if drop(&cur.value().job) => Op::Remove,
                    _ => Op::Nop,
                });
            }
        }
    }

    /// Forgets every job that finished before `cutoff`: the retention sweep deleted them
    /// from the store, and a read must answer 404 at once, not a finished view.
    pub fn forget_finished_before(&self, cutoff: chrono::DateTime<chrono::Utc>) {
        self.forget_if(|j| j.state.is_terminal() && j.finished_at < Some(cutoff));
    }

    /// Forgets every job that has not finished: after a recovery sweep moved jobs this
    /// cache may hold.
    pub fn forget_unfinished(&self) {
        self.forget_if(|j| !j.state.is_terminal());
    }

    /// Take before reading the store for [`StatusCache::fill`].
    pub fn token(&self) -> FillToken {
        FillToken(self.removals.load(Ordering::SeqCst))
    }

    /// Keeps a view read from the store after `token` was taken, unless the cache holds a
    /// live entry for it (written meanwhile: newer than the read) or removed anything since
    /// (the removed entry could have been newer). Returns whether it was kept.
    pub fn fill(&self, token: FillToken, job: Job) -> bool {
        let id = job.id;
        let r = self.jobs.entry(id).and_compute_with(|cur| {
            if cur.is_some() || self.removals.load(Ordering::SeqCst) != token.0 {
                Op::Nop
            } else {
                Op::Put(self.entry(job))
            }
        });
        matches!(r, moka::ops::compute::CompResult::Inserted(_))
    }

    /// The cached jobs that have not finished, with the version of each, for the sync poll.
    pub fn unfinished(&self) -> Vec<(Uuid, u64)> {
        self.jobs
            .iter()
            .filter(|(_, e)| !e.job.state.is_terminal())
            .map(|(id, e)| (*id, e.ver))
            .collect()
    }

    /// Replaces an entry by what a sync poll re-read, if it still has the version the poll
    /// saw (a write since is newer than the read).
    pub fn refresh(&self, ver: u64, job: Job) -> bool {
        let r = self.jobs.entry(job.id).and_compute_with(|cur| match cur {
            Some(cur) if cur.value().ver == ver => Op::Put(self.entry(job)),
            _ => Op::Nop,
        });
        matches!(r, moka::ops::compute::CompResult::ReplacedWith(_))
    }

    /// How many jobs are cached (after moka's pending evictions have run).
    pub fn len(&self) -> usize {
        self.jobs.run_pending_tasks();
        usize::try_from(self.jobs.entry_count()).unwrap_or(usize::MAX)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::store::JobState;
    use chrono::Utc;

    fn job(state: JobState) -> Job {
        crate::service::app::job::tests::job(Uuid::new_v4(), state)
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
