//! The search tree of one round. A node stores only the points its cut moved (a *diff*,
//! as entries in one shared array); its state is the root plus the diffs on its path.
//! Every [`CHECKPOINT_EVERY`] levels a node also keeps its whole overlay (while the round's
//! budget lasts), and every node keeps its [`Trail`], the diffs from it up to that
//! checkpoint, so rebuilding a state reads one line and a bounded number of diffs.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use nalgebra::Point3;

use super::params::Settings;
use super::root::Root;
use super::sampling::{node_weight, Fenwick};
use crate::model::Cut;

/// One moved point of a node: its index, new position and error e = z - z_d there.
#[derive(Debug, Clone, Copy)]
pub(super) struct Entry {
    pub pos: Point3<f64>,
    pub e: f64,
    pub idx: u32,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Node {
    pub cut: Cut,
    pub cost: f64,
    pub depth: u32,
}

/// Where a node's state lies: its parent, diff and checkpoint, kept apart from the node's
/// cut and cost (16 bytes a level). A build reads its node's [`Trail`] instead, and walks
/// the links only where the trail was too long to keep; the path's cuts come from here.
#[derive(Debug, Clone, Copy)]
pub(super) struct Link {
    pub parent: u32,
    /// The node's diff is `Tree::entries[start..start + len]`.
    pub start: u32,
    pub len: u32,
    /// Index into `Tree::checkpoints`, or NO_CHECKPOINT.
    pub cp: u32,
}

pub(super) const NO_CHECKPOINT: u32 = u32::MAX;

/// Diffs a [`Trail`] holds: a node's trail ends at the nearest checkpoint at or above it,
/// and checkpoints lie [`CHECKPOINT_EVERY`] levels apart while the budget lasts.
const TRAIL_DIFFS: usize = CHECKPOINT_EVERY as usize - 1;
/// [`Trail::n`] of a trail that did not fit (below a checkpoint refused for the budget): a
/// build walks the links instead. Its [`Trail::cp`] is still where that walk ends.
pub(super) const LONG_TRAIL: u32 = u32::MAX;

/// What a build of a node reads, in one cache line: the diffs (start, len) of the node
/// and its ancestors up to the nearest checkpoint, in the order the walk up the path
/// meets them, and that checkpoint. Without it a build followed the parent links, one
/// cache miss per level (a tumor-3d round's links do not stay in cache); with it, the
/// path is one load, and the loads of its diffs are independent.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
pub(super) struct Trail {
    /// The checkpoint the walk ends at, or NO_CHECKPOINT (the root), long trails included.
    pub cp: u32,
    /// Diffs in `diffs`, or LONG_TRAIL.
    pub n: u32,
    pub diffs: [(u32, u32); TRAIL_DIFFS],
}

impl Trail {
    /// The root's: nothing to stamp, no checkpoint.
    pub(super) const ROOT: Trail = Trail {
        cp: NO_CHECKPOINT,
        n: 0,
        diffs: [(0, 0); TRAIL_DIFFS],
    };

    /// The diffs to stamp, or None when the trail did not fit (walk the links).
    #[inline]
    pub fn diffs(&self) -> Option<&[(u32, u32)]> {
        self.diffs.get(..self.n as usize)
    }

    /// The trail of a child of the node of this trail, with diff (start, len) and
    /// checkpoint `cp` (or NO_CHECKPOINT).
    pub(super) fn child(&self, start: u32, len: u32, cp: u32) -> Trail {
        if cp != NO_CHECKPOINT {
            return Trail { cp, ..Trail::ROOT };
        }
        let mut t = Trail {
            cp: self.cp,
            n: LONG_TRAIL,
            diffs: [(0, 0); TRAIL_DIFFS],
        };
        if let Some(up) = self.diffs().filter(|d| d.len() < TRAIL_DIFFS) {
            t.diffs[0] = (start, len);
            t.diffs[1..=up.len()].copy_from_slice(up);
            t.n = up.len() as u32 + 1;
        }
        t
    }
}
/// Every node this many levels deep keeps its whole overlay, so that rebuilding an overlay
/// stamps at most this many levels' diffs while the checkpoint budget lasts (a 2-D path
/// touches the same points again and again).
pub(super) const CHECKPOINT_EVERY: u32 = 8;
/// Memory the checkpoints of one round may take, in entries (40 bytes each).
pub(super) const CHECKPOINT_BUDGET: usize = 6_000_000;

/// The allocations of a round's tree that the next round of the same search takes over
/// ([`Tree::into_spare`]; [`Tree::new`] clears them). A tumor-3d round's diffs fill a few
/// hundred megabytes; allocated afresh, their pages fault in one by one during the
/// insertions, the round's serial part, while the other threads wait.
#[derive(Default)]
pub(super) struct Spare {
    nodes: Vec<Node>,
    links: Vec<Link>,
    trails: Vec<Trail>,
    sums: Vec<(f64, f64)>,
    entries: Vec<Entry>,
    entry_idx: Vec<u32>,
}

impl Spare {
    /// Entries the spare can hold without allocating.
    #[cfg(test)]
    pub fn held(&self) -> usize {
        self.entries.capacity()
    }
}

/// A search's [`Spare`] between its rounds, held as long as the search: a feed-forward
/// job's rounds reuse it; a feedback decision plans one round and drops it. Clones share
/// it (the hybrid finishes with a copy of its search under another lead box). Not part of
/// the search's identity: equality ignores it.
#[derive(Default, Clone)]
pub(super) struct SpareCell(Arc<Mutex<Option<Spare>>>);

impl SpareCell {
    /// The spare left by the last round, if any (a round running beside another of the
    /// same search finds none and allocates).
    pub fn take(&self) -> Spare {
        self.0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
            .unwrap_or_default()
    }

    /// Keeps `spare` for the next round, in place of any spare held.
    pub fn put(&self, spare: Spare) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = Some(spare);
    }
}

impl PartialEq for SpareCell {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for SpareCell {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SpareCell")
    }
}

pub(super) struct Tree {
    /// Unique among the trees of this process: keys the overlays cached per thread.
    pub id: u64,
    pub nodes: Vec<Node>,
    /// Per node, its parent, diff and checkpoint.
    pub links: Vec<Link>,
    /// Per node, what a build of it stamps ([`Trail`]).
    pub trails: Vec<Trail>,
    pub entries: Vec<Entry>,
    /// `entries[r].idx`, alone: a build reads only the indices of a path's diffs, 16 to
    /// a cache line rather than 1.6.
    pub entry_idx: Vec<u32>,
    pub checkpoints: Vec<Checkpoint>,
    pub checkpoint_entries: usize,
    /// Per node: the sum of the position weights over its overlay and the sum of the
    /// root's weights over the same points (what the position draw needs before it walks
    /// the overlay), carried from parent to child ([`Child::sums`]).
    pub sums: Vec<(f64, f64)>,
    /// Node weights, for drawing the node to expand.
    pub fen: Fenwick,
    /// Largest C* of any node.
    pub c_max: f64,
    /// The node of lowest C*.
    pub best: u32,
    /// Largest horizontal distance of any moved point from its root position.
    pub drift: f64,
    /// Lowest z of any point in the tree.
    pub z_min: f64,
    /// 3-D, per bucket of the root's grid: the lowest z any of its points has in the tree,
    /// and the largest horizontal distance any of them has moved from its root position.
    pub bucket_low: Vec<f64>,
    pub bucket_drift: Vec<f64>,
}

/// A new tree's [`Tree::id`].
pub(super) fn next_tree_id() -> u64 {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    NEXT.fetch_add(1, Ordering::Relaxed)
}

/// A child computed in parallel, inserted later in expansion order. What insertion needs
/// of it beyond a copy (its checkpoint's index, how far its points moved, its depth, the
/// bucket bounds it raises) is computed with it, on the pool: insertion is the round's
/// serial part, and the other threads wait for it.
pub(super) struct Child {
    pub parent: u32,
    /// Its parent's depth plus one (the parent's node is in cache where the child is
    /// made, a miss at insertion).
    depth: u32,
    /// Its parent's trail, read where the parent was just built (a miss at insertion).
    up: Trail,
    pub cut: Cut,
    pub cost: f64,
    pub entries: Vec<Entry>,
    /// The child's whole overlay when its depth calls for a checkpoint.
    pub checkpoint: Option<Box<Checkpoint>>,
    /// Its [`Tree::sums`], from its parent's ([`super::overlay::Scratch::child_sums`]).
    pub sums: (f64, f64),
    /// The largest horizontal distance of its entries from their root positions, and
    /// their lowest z.
    drift: f64,
    z_low: f64,
    /// 3-D: (bucket, drift, z) of each entry that moves its bucket's
    /// [`Tree::bucket_drift`] up or [`Tree::bucket_low`] down, as the tree stood before
    /// the batch. An entry that does neither changes neither bound whenever it is
    /// inserted (a max stays a max), and after a round's first batches nearly all do
    /// neither: insertion then touches no bucket.
    raises: Vec<(u32, f64, f64)>,
}

impl Child {
    /// The child of `parent` in `tree` (as it stood before the batch).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        root: &Root,
        tree: &Tree,
        parent: u32,
        cut: Cut,
        cost: f64,
        entries: Vec<Entry>,
        checkpoint: Option<Vec<Entry>>,
        sums: (f64, f64),
    ) -> Self {
        let (mut drift, mut z_low) = (0.0f64, f64::INFINITY);
        let mut raises = Vec::new();
        let buckets = !root.bucket.is_empty();
        for en in &entries {
            let d = root.drift_of(en);
            drift = drift.max(d);
            z_low = z_low.min(en.pos.z);
            if buckets {
                let b = root.bucket[en.idx as usize];
                if d > tree.bucket_drift[b as usize] || en.pos.z < tree.bucket_low[b as usize] {
                    raises.push((b, d, en.pos.z));
                }
            }
        }
        Child {
            parent,
            depth: tree.nodes[parent as usize].depth + 1,
            up: tree.trails[parent as usize],
            cut,
            cost,
            entries,
            checkpoint: checkpoint.map(|all| Box::new(Checkpoint::new(all, root.pts.len()))),
            sums,
            drift,
            z_low,
            raises,
        }
    }
}

impl Tree {
    /// The tree holding only the root, of cost `root_cost`, in `spare`'s allocations.
    pub fn new(root: &Root, root_cost: f64, prm: &Settings, spare: Spare) -> Self {
        let Spare {
            mut nodes,
            mut links,
            mut trails,
            mut sums,
            mut entries,
            mut entry_idx,
        } = spare;
        nodes.clear();
        links.clear();
        trails.clear();
        sums.clear();
        entries.clear();
        entry_idx.clear();
        nodes.push(Node {
            cut: Cut::vertical(0.0, 0.0, 0.0),
            cost: root_cost,
            depth: 0,
        });
        links.push(Link {
            parent: 0,
            start: 0,
            len: 0,
            cp: NO_CHECKPOINT,
        });
        trails.push(Trail::ROOT);
        sums.push((0.0, 0.0));
        Tree {
            id: next_tree_id(),
            nodes,
            links,
            trails,
            sums,
            entries,
            entry_idx,
            checkpoints: Vec::new(),
            checkpoint_entries: 0,
            fen: Fenwick::from_weights(&[node_weight(root_cost, root_cost, prm.a, prm.eps_n)]),
            c_max: root_cost,
            best: 0,
            drift: 0.0,
            z_min: root.pts.iter().map(|p| p.z).fold(f64::INFINITY, f64::min),
            bucket_low: {
                let mut low = vec![f64::INFINITY; root.bucket_box.len()];
                for (p, &b) in root.pts.iter().zip(&root.bucket) {
                    low[b as usize] = low[b as usize].min(p.z);
                }
                low
            },
            bucket_drift: vec![0.0; root.bucket_box.len()],
        }
    }

    /// The tree's largest allocations, for the next round ([`Spare`]); the rest is freed.
    pub fn into_spare(self) -> Spare {
        Spare {
            nodes: self.nodes,
            links: self.links,
            trails: self.trails,
            sums: self.sums,
            entries: self.entries,
            entry_idx: self.entry_idx,
        }
    }

    /// Whether a point of bucket `b` may lie, in some node, within horizontal distance `r`
    /// of the axis through (cx, cy, 0) with tangents (tx, ty), measured at the point's own
    /// height: the axis crosses the bucket's heights [low, high] within a box, the points
    /// lie within their root box widened by the bucket's drift. False rules out every
    /// point of the bucket (3-D rounds only).
    #[inline]
    pub fn may_reach(
        &self,
        root: &Root,
        b: usize,
        (cx, cy): (f64, f64),
        (tx, ty): (f64, f64),
        r: f64,
    ) -> bool {
        let bx = &root.bucket_box[b];
        let (lo, hi) = (self.bucket_low[b], bx[4]);
        let dr = self.bucket_drift[b];
        // The axis at height z is at (cx - z tx, cy - z ty).
        let (ax0, ax1) = minmax(cx - hi * tx, cx - lo * tx);
        let (ay0, ay1) = minmax(cy - hi * ty, cy - lo * ty);
        let dx = (ax0 - (bx[1] + dr)).max((bx[0] - dr) - ax1).max(0.0);
        let dy = (ay0 - (bx[3] + dr)).max((bx[2] - dr) - ay1).max(0.0);
        dx * dx + dy * dy <= r * r
    }

    pub fn best_node(&self) -> &Node {
        &self.nodes[self.best as usize]
    }

    /// Adds a batch's children in expansion order. A child above the old C_max changes
    /// every node's weight: the Fenwick tree is then rebuilt once, after the batch.
    pub fn insert(&mut self, prm: &Settings, children: Vec<(u64, Child)>) {
        let old_max = self.c_max;
        for (_, c) in &children {
            self.c_max = self.c_max.max(c.cost);
        }
        let rebuild = self.c_max > old_max;
        for (_, c) in children {
            self.push(c);
            if !rebuild {
                let cost = self.nodes[self.nodes.len() - 1].cost;
                self.fen
                    .push(node_weight(self.c_max, cost, prm.a, prm.eps_n));
            }
        }
        if rebuild {
            let w: Vec<f64> = self
                .nodes
                .iter()
                .map(|nd| node_weight(self.c_max, nd.cost, prm.a, prm.eps_n))
                .collect();
            self.fen = Fenwick::from_weights(&w);
        }
    }

    /// Appends one child's node, diff and checkpoint; tracks drift, z_min, the bucket
    /// bounds the child raises and the best.
    fn push(&mut self, c: Child) {
        // Entries are referred to by u32: far beyond any memory.
        assert!(self.entries.len() + c.entries.len() < u32::MAX as usize);
        let start = self.entries.len() as u32;
        debug_assert_eq!(c.depth, self.nodes[c.parent as usize].depth + 1);
        self.drift = self.drift.max(c.drift);
        self.z_min = self.z_min.min(c.z_low);
        for &(b, d, z) in &c.raises {
            let b = b as usize;
            self.bucket_drift[b] = self.bucket_drift[b].max(d);
            self.bucket_low[b] = self.bucket_low[b].min(z);
        }
        self.entries.extend_from_slice(&c.entries);
        self.entry_idx.extend(c.entries.iter().map(|en| en.idx));
        let id = self.nodes.len() as u32;
        // Kept only while the budget allows: decided here, in expansion order, so the
        // tree is the same whatever the thread count (and plans never depend on it).
        let cp = match c.checkpoint {
            Some(all) if self.checkpoint_entries + all.entries.len() <= CHECKPOINT_BUDGET => {
                self.checkpoint_entries += all.entries.len();
                self.checkpoints.push(*all);
                (self.checkpoints.len() - 1) as u32
            }
            _ => NO_CHECKPOINT,
        };
        self.sums.push(c.sums);
        self.nodes.push(Node {
            cut: c.cut,
            cost: c.cost,
            depth: c.depth,
        });
        let len = c.entries.len() as u32;
        self.links.push(Link {
            parent: c.parent,
            start,
            len,
            cp,
        });
        self.trails.push(c.up.child(start, len, cp));
        if c.cost < self.best_node().cost {
            self.best = id;
        }
    }

    /// Touches what the builds of `nodes` will read first: each node's trail, then the
    /// first index of each of its diffs, all independent loads whose cache misses overlap
    /// (a trail too long to keep is walked up its links). Writes each build's checkpoint
    /// (or NO_CHECKPOINT) to `cps`. Changes nothing.
    pub fn warm(&self, nodes: &[usize], cps: &mut [u32]) {
        let n = nodes.len().min(cps.len());
        let mut acc = 0u64;
        let touch = |s: u32| u64::from(self.entry_idx.get(s as usize).copied().unwrap_or(0));
        for (&node, cp) in nodes[..n].iter().zip(&mut cps[..n]) {
            if let Some(s) = self.sums.get(node) {
                acc ^= s.0.to_bits();
            }
            let Some(t) = self.trails.get(node) else {
                *cp = NO_CHECKPOINT;
                continue;
            };
            *cp = t.cp;
            match t.diffs() {
                Some(d) => d.iter().for_each(|&(s, _)| acc ^= touch(s)),
                None => {
                    self.walk_links(node as u32, |s, _| acc ^= touch(s));
                }
            }
        }
        std::hint::black_box(acc);
    }

    /// Walks from `node` up its links to the nearest checkpoint, calling `f` with each
    /// diff (start, len) met on the way, in the order a build stamps them, and returns that
    /// checkpoint (NO_CHECKPOINT at the root, whose diff is empty): what a trail holds, for
    /// the trails too long to keep.
    pub fn walk_links(&self, node: u32, mut f: impl FnMut(u32, u32)) -> u32 {
        let mut cur = node;
        while cur != 0 {
            let l = &self.links[cur as usize];
            if l.cp != NO_CHECKPOINT {
                return l.cp;
            }
            f(l.start, l.len);
            cur = l.parent;
        }
        self.links[0].cp
    }

    /// Touches where the checkpoints `cps` (NO_CHECKPOINT: none) say whether they hold the
    /// points `pts` (None: nothing to touch), independent loads, as [`Tree::warm`] does for
    /// the trails. Changes nothing.
    pub fn warm_holds(&self, cps: &[u32], pts: &[Option<usize>]) {
        let mut acc = false;
        for (&cp, &i) in cps.iter().zip(pts) {
            if let (Some(c), Some(i)) = (self.checkpoints.get(cp as usize), i) {
                acc ^= c.holds(i);
            }
        }
        std::hint::black_box(acc);
    }

    /// Cuts on the path from the root to `node`, in execution order.
    pub fn path(&self, node: u32) -> Vec<Cut> {
        let mut cuts = Vec::new();
        let mut cur = node;
        while cur != 0 {
            cuts.push(self.nodes[cur as usize].cut);
            cur = self.links[cur as usize].parent;
        }
        cuts.reverse();
        cuts
    }
}

/// A node's whole overlay (its checkpoint), with an index of the points it holds, so that
/// a build from it stamps nothing: a lookup asks the index (a bit test, a rank, one
/// load). In 3-D a checkpoint holds hundreds of points and most expansions are rejected
/// after looking at a few dozen, so stamping every entry was half of the search's time.
pub(super) struct Checkpoint {
    /// The overlay's entries, in the order the walk up the path met them.
    pub entries: Vec<Entry>,
    /// Bit i % 64 of word i / 64 set: point i is in the checkpoint.
    bits: Vec<u64>,
    /// Per word, how many points of the checkpoint lie before it.
    rank: Vec<u32>,
    /// Per point of the checkpoint, in point order, its position in `entries`.
    at: Vec<u32>,
}

impl Checkpoint {
    /// The checkpoint of `entries` (each point at most once) over `n` points.
    pub fn new(entries: Vec<Entry>, n: usize) -> Self {
        let words = n.div_ceil(64);
        let mut bits = vec![0u64; words];
        for en in &entries {
            let i = en.idx as usize;
            bits[i / 64] |= 1 << (i % 64);
        }
        let mut rank = Vec::with_capacity(words);
        let mut acc = 0u32;
        for w in &bits {
            rank.push(acc);
            acc += w.count_ones();
        }
        let mut at = vec![0u32; entries.len()];
        for (j, en) in entries.iter().enumerate() {
            let i = en.idx as usize;
            let below = bits[i / 64] & ((1u64 << (i % 64)) - 1);
            at[(rank[i / 64] + below.count_ones()) as usize] = j as u32;
        }
        Checkpoint {
            entries,
            bits,
            rank,
            at,
        }
    }

    /// Whether the checkpoint holds point `i`.
    #[inline]
    pub fn holds(&self, i: usize) -> bool {
        self.bits
            .get(i / 64)
            .is_some_and(|w| w & (1u64 << (i % 64)) != 0)
    }

    /// Point `i`'s entry in the checkpoint, if it holds the point.
    #[inline]
    pub fn find(&self, i: usize) -> Option<&Entry> {
        let w = *self.bits.get(i / 64)?;
        let bit = 1u64 << (i % 64);
        if w & bit == 0 {
            return None;
        }
        let r = self.rank[i / 64] + (w & (bit - 1)).count_ones();
        Some(&self.entries[self.at[r as usize] as usize])
    }
}

/// (min, max) of two values.
#[inline]
fn minmax(a: f64, b: f64) -> (f64, f64) {
    if a <= b {
        (a, b)
    } else {
        (b, a)
    }
}
