//! The per-thread overlay of the node being expanded: which points its path moved and
//! where they are now, marked from the tree's diffs (or a checkpoint) in a stamp array
//! that is reset in O(1) per build; and the draw of a laser position among its points.
//!
//! A build copies nothing: each point's slot refers to the tree's entry that holds its
//! latest position, and `refs` lists those entries in the order the walk up the path
//! first meets them (the order the position draw and the checkpoints use). A node's
//! total position weight over its overlay and the root's weight over the same points
//! are kept in the tree (carried from its parent's as the child is made), so the draw
//! walks the overlay only as far as the point it lands on. The diffs a build stamps come
//! from the node's trail, one cache line ([`super::tree::Trail`]).

use std::cell::RefCell;

use nalgebra::Point3;
use rand::Rng;

use super::root::Root;
use super::sampling::position_weight;
use super::stream::Stream;
use super::tree::{Checkpoint, Entry, Tree, NO_CHECKPOINT};
use crate::model::beam::CutKernel;
use crate::model::{Problem, Tissue};

/// Rejection draws of a position before the exact (sorted) method takes over.
const MAX_REJECTIONS: usize = 64;

/// A point's mark in a stamp array: `gen` equal to the array's generation says the point
/// is in the set, at `slot`. One pair, so that a lookup touches one cache line.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Mark {
    pub gen: u32,
    pub slot: u32,
}

/// Per-thread scratch: the overlay of the node being expanded.
pub(super) struct Scratch {
    /// `mark[i].gen == gen`: point i is in the overlay, at the tree's entry `mark[i].slot`
    /// ([`Tree::entry`], with the checkpoint `cp`).
    pub mark: Vec<Mark>,
    pub gen: u32,
    /// The checkpoint the build took (its points are found through its index).
    pub cp: u32,
    /// The diffs' entries of the overlay, in the order the walk first met them:
    /// `refs[..ndiff]` (n slots, so a build writes without growing a vector); the
    /// checkpoint's entries not stamped follow them.
    refs: Vec<u32>,
    ndiff: usize,
    /// The node built, and its sums (position weight over the overlay, root weight over
    /// the overlay's points).
    in_t: f64,
    root_w_t: f64,
    /// (sorted indices, cumulative root weights) for the exact complement draw.
    sorted: Option<(Vec<u32>, Vec<f64>)>,
    /// The points the cut being expanded moves, and which they are: `mmark[i].gen ==
    /// mgen` when point i is `moved[mmark[i].slot]`.
    pub moved: Vec<Entry>,
    pub mmark: Vec<Mark>,
    pub mgen: u32,
    /// 2-D walks: per candidate point of the cut, in the grid's order, its move if any.
    pub probed: Vec<Option<(Entry, f64)>>,
    /// 3-D walks: the moves of the cut (new entry, old error), in the walk's order.
    pub kept: Vec<(Entry, f64)>,
    /// Robust rounds: every point of the node's state on the robust box's low corner.
    pub shadow: Vec<Point3<f64>>,
    /// (tree id, node) of the overlay held, and of the shadow held: a node's state never
    /// changes, so drawing the same node again reuses them.
    built: Option<(u64, u32)>,
    shadow_of: Option<(u64, u32)>,
}

impl Scratch {
    pub fn new() -> Self {
        Scratch {
            mark: Vec::new(),
            gen: 0,
            cp: NO_CHECKPOINT,
            refs: Vec::new(),
            ndiff: 0,
            in_t: 0.0,
            root_w_t: 0.0,
            sorted: None,
            moved: Vec::new(),
            mmark: Vec::new(),
            mgen: 0,
            probed: Vec::new(),
            kept: Vec::new(),
            shadow: Vec::new(),
            built: None,
            shadow_of: None,
        }
    }

    /// The overlay of `node` (and in robust rounds its low corner's state, from the
    /// round's low-corner start `shadow`), unless this scratch holds them already.
    pub fn prepare(
        &mut self,
        tree: &Tree,
        root: &Root,
        node: u32,
        shadow: Option<(&[Point3<f64>], &Tissue)>,
    ) {
        let key = Some((tree.id, node));
        if self.built != key {
            self.build(tree, root, node);
            self.built = key;
        }
        if let Some((start, worst)) = shadow {
            if self.shadow_of != key {
                self.build_shadow(tree, root.problem, start, node, worst);
                self.shadow_of = key;
            }
        }
    }

    /// Builds the low corner's state of `node`: the round's low-corner start with the
    /// node's path replayed on the tissue `worst`. The tree keeps no low-corner diffs, so
    /// this costs the path's length times the points, once per chunk of expansions.
    pub fn build_shadow(
        &mut self,
        tree: &Tree,
        problem: &Problem,
        start: &[Point3<f64>],
        node: u32,
        worst: &Tissue,
    ) {
        self.shadow_of = None;
        self.shadow.clear();
        self.shadow.extend_from_slice(start);
        for cut in tree.path(node) {
            let k = CutKernel::new(&cut, worst, &problem.laser);
            if k.radius <= 0.0 {
                continue;
            }
            for p in &mut self.shadow {
                *p = k.displace(p);
            }
        }
    }

    fn ensure(&mut self, n: usize) {
        if self.mark.len() != n {
            self.mark = vec![Mark::default(); n];
            self.mmark = vec![Mark::default(); n];
            self.refs = vec![0; n];
            self.gen = 0;
            self.mgen = 0;
        }
    }

    fn next_gen(&mut self) {
        self.gen = self.gen.wrapping_add(1);
        if self.gen == 0 {
            self.mark.iter_mut().for_each(|m| m.gen = 0);
            self.gen = 1;
        }
    }

    /// Starts a new set of moved points (`moved` empty, no point marked).
    pub fn clear_moved(&mut self) {
        self.moved.clear();
        self.mgen = self.mgen.wrapping_add(1);
        if self.mgen == 0 {
            self.mmark.iter_mut().for_each(|m| m.gen = 0);
            self.mgen = 1;
        }
    }

    /// Builds the overlay of `node`: each point its path moved, at its latest position.
    /// Walking up the path, the first entry met for a point is its latest position.
    pub fn build(&mut self, tree: &Tree, root: &Root, node: u32) {
        self.ensure(root.pts.len());
        self.next_gen();
        self.sorted = None;
        self.built = None;
        self.cp = NO_CHECKPOINT;
        let gen = self.gen;
        let (mark, refs) = (&mut self.mark[..], &mut self.refs[..]);
        let mut len = 0usize;
        let mut stamp = |s: u32, n: u32| {
            let s = s as usize;
            for (j, &idx) in tree.entry_idx[s..s + n as usize].iter().enumerate() {
                let m = &mut mark[idx as usize];
                if m.gen != gen {
                    let r = (s + j) as u32;
                    *m = Mark { gen, slot: r };
                    refs[len] = r;
                    len += 1;
                }
            }
        };
        // The checkpoint the walk ends at holds the whole overlay there: its points not
        // stamped by the diffs below are looked up in its index, not stamped.
        let trail = &tree.trails[node as usize];
        self.cp = match trail.diffs() {
            Some(diffs) => {
                diffs.iter().for_each(|&(s, n)| stamp(s, n));
                trail.cp
            }
            None => tree.walk_links(node, stamp),
        };
        self.ndiff = len;
        // The node's sums, computed when it was made ([`Child::sums`]).
        let (in_t, rw) = tree.sums[node as usize];
        self.in_t = in_t;
        self.root_w_t = rw;
    }

    /// The sums a child of the node built here keeps ([`Tree::sums`]), its cut having
    /// moved the points of `moved`: the node's own, less the weights the moved points had
    /// in it, plus their new ones; a point new to the overlay brings its root weight.
    /// O(moved) rather than a walk of the child's whole overlay when it is first drawn.
    pub fn child_sums(&self, tree: &Tree, root: &Root, eps_l: f64) -> (f64, f64) {
        let view = self.view(tree);
        let (mut in_t, mut rw) = (self.in_t, self.root_w_t);
        for en in &self.moved {
            in_t += position_weight(en.e, eps_l);
            match view.get(en.idx as usize) {
                Some(old) => in_t -= position_weight(old.e, eps_l),
                None => rw += root.w[en.idx as usize],
            }
        }
        (in_t.max(0.0), rw)
    }

    /// The overlay's entries, in order.
    pub fn overlay<'t>(&'t self, tree: &'t Tree) -> impl Iterator<Item = &'t Entry> + 't {
        let diffs = self.refs[..self.ndiff]
            .iter()
            .map(|&r| &tree.entries[r as usize]);
        let cp: &[Entry] = match self.cp {
            NO_CHECKPOINT => &[],
            c => &tree.checkpoints[c as usize].entries,
        };
        let (mark, gen) = (&self.mark[..], self.gen);
        // The checkpoint's points, less those a diff below it moved again.
        let taken = cp.iter().filter(move |en| mark[en.idx as usize].gen != gen);
        diffs.chain(taken)
    }

    /// At least as many as the points the overlay holds.
    pub fn len_bound(&self, tree: &Tree) -> usize {
        self.ndiff + self.view(tree).cp.map_or(0, |c| c.entries.len())
    }

    /// Where the overlay's points are, for lookups.
    #[inline]
    pub fn view<'t>(&'t self, tree: &'t Tree) -> View<'t> {
        View::new(&self.mark, self.gen, self.cp, tree)
    }

    /// The point's position and error in the node's state.
    #[inline]
    pub fn current(&self, tree: &Tree, root: &Root, i: usize) -> (Point3<f64>, f64) {
        match self.view(tree).get(i) {
            Some(en) => (en.pos, en.e),
            None => (root.pts[i], root.e[i]),
        }
    }

    /// Draws a laser position among the node's points, weight max(0, e)^2 + eps_L: first
    /// whether it lies in the overlay (whose weights are the node's own) or outside it
    /// (the root's weights), then the point.
    pub fn sample_position(
        &mut self,
        tree: &Tree,
        root: &Root,
        eps_l: f64,
        rng: &mut Stream,
    ) -> (Point3<f64>, f64) {
        let (in_t, outside, total_root) = weights(root, (self.in_t, self.root_w_t));
        let u = rng.random::<f64>() * (in_t + outside);
        if u < in_t {
            // The first point of the overlay whose cumulative weight exceeds u (the last
            // one if rounding leaves none).
            let mut acc = 0.0;
            let mut last = None;
            for en in self.overlay(tree) {
                acc += position_weight(en.e, eps_l);
                if acc > u {
                    return (en.pos, en.e);
                }
                last = Some(en);
            }
            if let Some(en) = last {
                return (en.pos, en.e);
            }
        }
        // Outside the overlay: the root's draw, rejecting overlay points (a few tries unless
        // the overlay holds most of the root's weight).
        for _ in 0..MAX_REJECTIONS {
            let v = rng.random::<f64>() * total_root;
            let i = root.draw(v);
            if !self.view(tree).contains(i) {
                return (root.pts[i], root.e[i]);
            }
        }
        let i = self.draw_outside(tree, root, rng.random::<f64>() * outside);
        self.current(tree, root, i)
    }

    /// Exact draw from the points outside the overlay: C(i) = cum[i+1] - (root weight of
    /// overlay points <= i) is non-decreasing; the first i with C(i) > v.
    fn draw_outside(&mut self, tree: &Tree, root: &Root, v: f64) -> usize {
        let overlay: Vec<u32> = match self.sorted {
            Some(_) => Vec::new(),
            None => self.overlay(tree).map(|en| en.idx).collect(),
        };
        let (idx, c) = self.sorted.get_or_insert_with(|| {
            let mut idx = overlay;
            idx.sort_unstable();
            let mut c = Vec::with_capacity(idx.len());
            let mut acc = 0.0;
            for &i in &idx {
                acc += root.w[i as usize];
                c.push(acc);
            }
            (idx, c)
        });
        let comp = |i: usize| -> f64 {
            let k = idx.partition_point(|&t| (t as usize) <= i);
            root.cum[i + 1] - if k > 0 { c[k - 1] } else { 0.0 }
        };
        let (mut lo, mut hi) = (0usize, root.pts.len() - 1);
        while lo < hi {
            let mid = (lo + hi) / 2;
            if comp(mid) > v {
                hi = mid;
            } else {
                lo = mid + 1;
            }
        }
        lo
    }
}

/// A node's position weights, from its sums (position weight over its overlay, root
/// weight over the same points): (over the overlay, over the points outside it, over the
/// root's points), as [`Scratch::sample_position`] splits its draw.
#[inline]
fn weights(root: &Root, (in_t, root_w_t): (f64, f64)) -> (f64, f64, f64) {
    let total_root = root.cum[root.cum.len() - 1];
    (in_t, (total_root - root_w_t).max(0.0), total_root)
}

/// The point that [`Scratch::sample_position`]'s first root draw lands on, for a node of
/// sums `sums` (its [`Tree::sums`]) and a stream in the state `rng` (read ahead on a copy,
/// not consumed); None when the draw falls in the overlay. Only a hint, to touch what that
/// draw will read: the point may still be refused as one of the overlay's.
pub(super) fn first_root_draw(root: &Root, sums: (f64, f64), rng: &Stream) -> Option<usize> {
    let mut rng = rng.clone();
    let (in_t, outside, total_root) = weights(root, sums);
    let u = rng.random::<f64>() * (in_t + outside);
    (u >= in_t).then(|| root.draw(rng.random::<f64>() * total_root))
}

/// Where an overlay's points are: the diffs' entries it stamped, then its checkpoint's
/// index; None: the point is where the root has it.
#[derive(Clone, Copy)]
pub(super) struct View<'a> {
    mark: &'a [Mark],
    gen: u32,
    entries: &'a [Entry],
    cp: Option<&'a Checkpoint>,
}

impl<'a> View<'a> {
    /// The view of a scratch's `mark` and `gen` with the checkpoint `cp` it took.
    #[inline]
    pub fn new(mark: &'a [Mark], gen: u32, cp: u32, tree: &'a Tree) -> Self {
        View {
            mark,
            gen,
            entries: &tree.entries,
            cp: (cp != NO_CHECKPOINT).then(|| &tree.checkpoints[cp as usize]),
        }
    }

    /// Whether the path moved point `i` (as `get(i).is_some()`, without the entry).
    #[inline]
    pub fn contains(&self, i: usize) -> bool {
        self.mark[i].gen == self.gen || self.cp.is_some_and(|c| c.holds(i))
    }

    /// Point `i`'s entry in the overlay, if the path moved it.
    #[inline]
    pub fn get(&self, i: usize) -> Option<&'a Entry> {
        let m = self.mark[i];
        if m.gen == self.gen {
            Some(&self.entries[m.slot as usize])
        } else {
            self.cp.and_then(|c| c.find(i))
        }
    }
}

thread_local! {
    pub(super) static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::new());
}
