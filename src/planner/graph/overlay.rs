//! The per-thread overlay of the node being expanded: which points its path moved and
//! where they are now, rebuilt from the tree's diffs (or a checkpoint) in a stamp array
//! that is reset in O(1) per build; and the draw of a laser position among its points.

use std::cell::RefCell;

use nalgebra::Point3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::sampling::position_weight;
use super::tree::{Entry, Root, Tree, NO_CHECKPOINT};
use crate::model::beam::CutKernel;
use crate::model::{Problem, Tissue};

/// Rejection draws of a position before the exact (sorted) method takes over.
const MAX_REJECTIONS: usize = 64;

/// Per-thread scratch: the overlay of the node being expanded.
pub(super) struct Scratch {
    /// `stamp[i] == gen`: point i is in the overlay, at `t[slot[i]]`.
    pub stamp: Vec<u32>,
    pub slot: Vec<u32>,
    pub gen: u32,
    /// The overlay: every point the node's path moved, at its latest position, in
    /// `t[..len]` (a node moves each point at most once per level, so n slots suffice
    /// and a build writes into them without growing a vector).
    pub t: Vec<Entry>,
    pub len: usize,
    /// Cumulative position weights over `t`.
    tcum: Vec<f64>,
    /// Sum of the root's position weights over the overlay's points.
    root_w_t: f64,
    /// (sorted indices, cumulative root weights) for the exact complement draw.
    sorted: Option<(Vec<u32>, Vec<f64>)>,
    /// The points the cut being expanded moves.
    pub moved: Vec<Entry>,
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
            stamp: Vec::new(),
            slot: Vec::new(),
            gen: 0,
            t: Vec::new(),
            len: 0,
            tcum: Vec::new(),
            root_w_t: 0.0,
            sorted: None,
            moved: Vec::new(),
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
        eps_l: f64,
        shadow: Option<(&[Point3<f64>], &Tissue)>,
    ) {
        let key = Some((tree.id, node));
        if self.built != key {
            self.build(tree, root, node, eps_l);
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
        if self.stamp.len() != n {
            self.stamp = vec![0; n];
            self.slot = vec![0; n];
            self.t = vec![
                Entry {
                    pos: Point3::origin(),
                    e: 0.0,
                    idx: 0,
                };
                n
            ];
            self.tcum = vec![0.0; n];
            self.gen = 0;
        }
    }

    /// The overlay: every point the node's path moved, at its latest position.
    #[inline]
    pub fn overlay(&self) -> &[Entry] {
        &self.t[..self.len]
    }

    fn next_gen(&mut self) {
        self.gen = self.gen.wrapping_add(1);
        if self.gen == 0 {
            self.stamp.iter_mut().for_each(|s| *s = 0);
            self.gen = 1;
        }
    }

    /// Builds the overlay of `node`: each point its path moved, at its latest position.
    /// Walking up the path, the first entry met for a point is its latest position; the
    /// overlay keeps the points in the order they are first met (the position draw and
    /// the checkpoints depend on that order).
    pub fn build(&mut self, tree: &Tree, root: &Root, node: u32, eps_l: f64) {
        self.ensure(root.pts.len());
        self.next_gen();
        self.sorted = None;
        self.built = None;
        let gen = self.gen;
        let (stamp, slot, t) = (&mut self.stamp[..], &mut self.slot[..], &mut self.t[..]);
        let mut len = 0usize;
        let mut cur = node;
        loop {
            let nd = &tree.nodes[cur as usize];
            let (entries, last) = if nd.cp != NO_CHECKPOINT {
                // The checkpoint holds the whole overlay at `cur`: take what is not newer.
                (&tree.checkpoints[nd.cp as usize][..], true)
            } else {
                let s = nd.start as usize;
                (&tree.entries[s..s + nd.len as usize], cur == 0)
            };
            for en in entries {
                let i = en.idx as usize;
                if stamp[i] != gen {
                    stamp[i] = gen;
                    slot[i] = len as u32;
                    t[len] = *en;
                    len += 1;
                }
            }
            if last {
                break;
            }
            cur = nd.parent;
        }
        self.len = len;
        let mut acc = 0.0;
        let mut rw = 0.0;
        for (c, en) in self.tcum[..len].iter_mut().zip(&self.t[..len]) {
            acc += position_weight(en.e, eps_l);
            *c = acc;
            rw += root.w[en.idx as usize];
        }
        self.root_w_t = rw;
    }

    #[inline]
    pub fn current(&self, root: &Root, i: usize) -> (Point3<f64>, f64) {
        if self.stamp[i] == self.gen {
            let en = &self.t[self.slot[i] as usize];
            (en.pos, en.e)
        } else {
            (root.pts[i], root.e[i])
        }
    }

    /// Draws a laser position among the node's points, weight max(0, e)^2 + eps_L: first
    /// whether it lies in the overlay (whose weights are the node's own) or outside it
    /// (the root's weights), then the point.
    pub fn sample_position(&mut self, root: &Root, rng: &mut ChaCha8Rng) -> (Point3<f64>, f64) {
        let total_root = root.cum[root.cum.len() - 1];
        let len = self.len;
        let in_t = if len > 0 { self.tcum[len - 1] } else { 0.0 };
        let outside = (total_root - self.root_w_t).max(0.0);
        let u = rng.random::<f64>() * (in_t + outside);
        if u < in_t {
            let k = self.tcum[..len].partition_point(|&c| c <= u).min(len - 1);
            let en = &self.t[k];
            return (en.pos, en.e);
        }
        // Outside the overlay: the root's draw, rejecting overlay points (a few tries unless
        // the overlay holds most of the root's weight).
        let n = root.pts.len();
        for _ in 0..MAX_REJECTIONS {
            let v = rng.random::<f64>() * total_root;
            let i = root.cum[1..].partition_point(|&c| c <= v).min(n - 1);
            if self.stamp[i] != self.gen {
                return (root.pts[i], root.e[i]);
            }
        }
        let i = self.draw_outside(root, rng.random::<f64>() * outside);
        self.current(root, i)
    }

    /// Exact draw from the points outside the overlay: C(i) = cum[i+1] - (root weight of
    /// overlay points <= i) is non-decreasing; the first i with C(i) > v.
    fn draw_outside(&mut self, root: &Root, v: f64) -> usize {
        let t = &self.t[..self.len];
        let (idx, c) = self.sorted.get_or_insert_with(|| {
            let mut idx: Vec<u32> = t.iter().map(|e| e.idx).collect();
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

thread_local! {
    pub(super) static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::new());
}
