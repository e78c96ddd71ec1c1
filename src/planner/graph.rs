//! Random-tree graph search (SPEC.md 5.2, paper Algorithm 1), built to scale to 3-D.
//!
//! The algorithm is the paper's: pick a node with weight (max C* - C*_i)^a + eps_n, a laser
//! position among its points with weight max(0, e)^2 + eps_L, a tilt uniformly in
//! [-theta_max, theta_max] (two tilts in 3-D), a power level with weight
//! exp(b (max E - |E_k - E_p|)), simulate, keep the child unless it violates the floor.
//! What makes it fast:
//! - a cut moves only the points within its finite crater radius, so a node stores just
//!   the points its cut moved (a *diff*); a node's state is the root plus the diffs on its
//!   path, rebuilt into a per-thread overlay (stamp array) when the node is expanded;
//! - a child's cost is its parent's plus the change over the moved points;
//! - the candidate points of a cut come from a bucket index of the root's points, widened by
//!   the largest sideways drift any point has taken in this tree;
//! - expansions run in batches on rayon. Nodes of a batch are drawn from the tree as it
//!   stood before the batch, and expansion k of a round draws from its own ChaCha stream
//!   (seed, round, k), so the same job and seed give the same plan for any thread count.
//!
//! Two small departures from the paper, both documented in the API: a cut that moves no
//! point (power at or below threshold) adds no node, and a round gives up after
//! `20 k_F` expansions if nearly every child violates the constraint.

use std::cell::RefCell;

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::NlpParams;
use super::{check_uncertainty, resolve_levels, Progress, RoundPlan, Steering};
use crate::metrics::{self, point_cost, DEFAULT_LAMBDA};
use crate::model::beam::CutKernel;
use crate::model::problem::{FieldError, PowerLevels, ValidationError};
use crate::model::{Cut, Problem, Surface, Tissue};

pub const DEFAULT_K_F: usize = 100_000;
pub const DEFAULT_A: f64 = 6.0;
pub const DEFAULT_B: f64 = 0.5;
pub const DEFAULT_EPS_N: f64 = 1e-6;
pub const DEFAULT_EPS_L: f64 = 1e-8;
/// Plan against the objective as the floor by default (SPEC 5.4's pseudo-constraint, the
/// paper's own suggestion): the surgeon's resection boundary is not cut below, and the 2-D
/// plans are 3-6x better (two-cut 1.6e-4 to 4.3e-4 over seeds 1-5, against 7.5e-4 to
/// 1.6e-3 at 0). `0` restores the paper's Algorithm 1, which overcuts down to the floor.
pub const DEFAULT_PSEUDO_CONSTRAINT: f64 = 1.0;
/// Default uncertainty the first cut alone must be safe under (the paper's 5 % mismatch).
pub const DEFAULT_LEAD_ROBUST: f64 = 0.05;
/// Largest tree accepted per round (memory: about 0.5 KiB per node in 2-D and 3-D).
pub const MAX_K_F: usize = 5_000_000;
/// Expansions sharing one overlay build.
const CHUNK: usize = 16;
/// Rejection draws of a position before the exact (sorted) method takes over.
const MAX_REJECTIONS: usize = 64;

/// Parameters of `{"kind": "graph-search", ...}`; every field optional (SPEC.md defaults).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphParams {
    /// Tree size per round (default 1e5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k_f: Option<usize>,
    /// Node weight exponent: (max C* - C*_i)^a + eps_n (default 6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<f64>,
    /// Power weight sharpness: exp(b (max E - |E_k - E_p|)) (default 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub b: Option<f64>,
    /// Overcut weight of C* (default 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    /// Node weight floor (default 1e-6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_n: Option<f64>,
    /// Position weight floor (default 1e-8).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_l: Option<f64>,
    /// Largest beam tilt sampled, rad (default: the laser's max_angle, 0.35).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta_max: Option<f64>,
    /// Override of the laser's power levels: a count or a list in W.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub power_levels: Option<PowerLevels>,
    /// Stop a round as soon as a node's C* is at or below this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_cost: Option<f64>,
    /// Where the beam is aimed: through the sampled surface point (`surface`, default) or
    /// through that point's (x, y) on the z = 0 plane (`plane`, the paper's code).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aim: Option<Aim>,
    /// Pseudo-constraint (SPEC.md 5.4): plan against the floor raised this fraction of the
    /// way towards the objective, z_c + f (max(z_d, z_c) - z_c); 0 = the true floor,
    /// 1 (default) = never cut below the objective. The true floor is always enforced too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pseudo_constraint: Option<f64>,
    /// The hybrid of SPEC.md 5.4: each round first lets the nonlinear planner debulk with
    /// vertical cuts, then the graph search finishes from the state it predicts, with
    /// angled ones; `none` is the paper's Algorithm 1 alone. Default: `nonlinear-opt` in
    /// feed-forward (measured: 2-D MSE 10-80x lower and 2x faster than the search alone;
    /// tumor-3d 2.0 % remaining instead of 9.4 %, in 10 s instead of 120 s), falling back
    /// to `none` where the nonlinear planner would refuse the problem (max_pairs); `none`
    /// in feedback and sessions, where only a plan's first cut is executed and the
    /// search's first cut does more than the debulk's small safe one (two-cut, plant 5 %
    /// off: MSE 1.9e-3 in 23 cuts and 42 s, against 2.7e-3 in 55 cuts and 84 s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub debulk: Option<Debulk>,
    /// Uncertainty u in [0, 0.5) under which the plan's *first* cut alone must respect the
    /// floor (default 0.05, the paper's mismatch), as in the nonlinear planner: a child of
    /// the root is kept only if it violates nothing for every tissue with beta and phi in
    /// [(1-u) nominal, nominal] (the low corner cuts deepest). Feedback executes only that
    /// cut before re-planning, so a plant within the box never cuts into the floor;
    /// feed-forward sets 0 unless the job sets it. Passed on to the debulk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lead_robust: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_c: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_cuts: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_rounds: Option<usize>,
}

/// Whether a graph-search round starts with a nonlinear-optimisation debulk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Debulk {
    /// The search alone (the paper's Algorithm 1).
    None,
    /// The nonlinear planner first, with this search's lambda and pseudo-constraint.
    NonlinearOpt,
}

/// How a sampled laser position becomes the cut's (x_L, y_L) on the z = 0 plane.
///
/// SPEC.md 5.2 picks "a laser position among that node's surface points". With `surface`
/// the beam is aimed at that point: x_L = x + z tan theta_x (and y likewise), so a tilted
/// beam still passes through the point it was chosen for, however deep it lies. With
/// `plane` the beam passes through (x, y, 0), as the paper's code and peer_graph.py do;
/// in a deep crater a tilted beam then lands |z| tan theta away from the chosen point.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Aim {
    #[default]
    Surface,
    Plane,
}

/// Parameters with every default applied.
#[derive(Debug, Clone, PartialEq)]
pub struct Resolved {
    pub k_f: usize,
    pub a: f64,
    pub b: f64,
    pub lambda: f64,
    pub eps_n: f64,
    pub eps_l: f64,
    pub theta_max: f64,
    pub levels: Vec<f64>,
    pub target_cost: f64,
    pub pseudo: f64,
    pub aim_surface: bool,
    /// The root's children must be safe for this tissue too (the lead box's low corner).
    pub lead_tissue: Option<Tissue>,
}

impl GraphParams {
    pub fn resolve(&self, problem: &Problem, lambda: f64) -> Resolved {
        Resolved {
            k_f: self.k_f.unwrap_or(DEFAULT_K_F),
            a: self.a.unwrap_or(DEFAULT_A),
            b: self.b.unwrap_or(DEFAULT_B),
            lambda,
            eps_n: self.eps_n.unwrap_or(DEFAULT_EPS_N),
            eps_l: self.eps_l.unwrap_or(DEFAULT_EPS_L),
            theta_max: self.theta_max.unwrap_or(problem.laser.max_angle),
            levels: resolve_levels(problem, &self.power_levels),
            target_cost: self.target_cost.unwrap_or(f64::NEG_INFINITY),
            pseudo: self.pseudo_constraint.unwrap_or(DEFAULT_PSEUDO_CONSTRAINT),
            aim_surface: self.aim.unwrap_or_default() == Aim::Surface,
            lead_tissue: {
                let u = self.lead_robust.unwrap_or(DEFAULT_LEAD_ROBUST);
                (u > 0.0).then_some(problem.tissue.low_corner(u))
            },
        }
    }

    /// Field names are relative (`k_f`); the caller prefixes `planner.`.
    pub fn validate(&self, problem: &Problem) -> Result<(), ValidationError> {
        let mut errors = Vec::new();
        let mut bad = |f: &str, m: String| {
            errors.push(FieldError {
                field: f.into(),
                message: m,
            })
        };
        if let Some(k) = self.k_f {
            if !(1..=MAX_K_F).contains(&k) {
                bad("k_f", format!("must lie in 1..={MAX_K_F}, got {k}"));
            }
        }
        let finite_at_least = |v: Option<f64>, lo: f64, strict: bool| match v {
            None => true,
            Some(x) => x.is_finite() && if strict { x > lo } else { x >= lo },
        };
        if !finite_at_least(self.a, 0.0, false) || self.a.is_some_and(|a| a > 64.0) {
            bad(
                "a",
                format!("must lie in [0, 64], got {:?}", self.a.unwrap_or_default()),
            );
        }
        if !finite_at_least(self.b, 0.0, false) {
            bad(
                "b",
                format!(
                    "must be a finite number >= 0, got {}",
                    self.b.unwrap_or_default()
                ),
            );
        }
        if !finite_at_least(self.eps_n, 0.0, true) {
            bad(
                "eps_n",
                format!(
                    "must be a finite number > 0, got {}",
                    self.eps_n.unwrap_or_default()
                ),
            );
        }
        if !finite_at_least(self.eps_l, 0.0, true) {
            bad(
                "eps_l",
                format!(
                    "must be a finite number > 0, got {}",
                    self.eps_l.unwrap_or_default()
                ),
            );
        }
        if let Some(t) = self.theta_max {
            if !t.is_finite() || !(0.0..=1.4).contains(&t) {
                bad("theta_max", format!("must lie in [0, 1.4] rad, got {t}"));
            }
        }
        if let Some(f) = self.pseudo_constraint {
            if !f.is_finite() || !(0.0..=1.0).contains(&f) {
                bad("pseudo_constraint", format!("must lie in [0, 1], got {f}"));
            }
        }
        if let Some(u) = self.lead_robust {
            check_uncertainty("lead_robust", u, &mut bad);
        }
        if let Some(t) = self.target_cost {
            if !t.is_finite() || t < 0.0 {
                bad(
                    "target_cost",
                    format!("must be a finite number >= 0, got {t}"),
                );
            }
        }
        if let Some(levels) = &self.power_levels {
            levels.check("power_levels", problem.laser.max_power, &mut bad);
        }
        if self.debulk == Some(Debulk::NonlinearOpt) {
            if let Err(e) = self.debulk_params(DEFAULT_LAMBDA).validate(problem) {
                for f in e.errors {
                    bad(
                        "debulk",
                        format!("the nonlinear planner cannot debulk: {}", f.message),
                    );
                }
            }
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ValidationError { errors })
        }
    }
}

impl GraphParams {
    /// The nonlinear planner's parameters when a round debulks first (`debulk` set to
    /// `nonlinear-opt`, explicitly or by [`GraphParams::for_feedforward`]), else None.
    pub fn debulker(&self, lambda: f64) -> Option<NlpParams> {
        (self.debulk == Some(Debulk::NonlinearOpt)).then(|| self.debulk_params(lambda))
    }

    /// These parameters as a feed-forward plan uses them: unless the job says otherwise,
    /// no lead box (every cut is executed anyway) and the nonlinear debulk, except where
    /// the nonlinear planner would refuse the problem (too many beam-point pairs).
    pub fn for_feedforward(&self, problem: &Problem, lambda: f64) -> GraphParams {
        let mut g = self.clone();
        g.lead_robust.get_or_insert(0.0);
        if g.debulk.is_none() {
            let ok = g.debulk_params(lambda).validate(problem).is_ok();
            g.debulk = Some(if ok {
                Debulk::NonlinearOpt
            } else {
                Debulk::None
            });
        }
        g
    }

    fn debulk_params(&self, lambda: f64) -> NlpParams {
        NlpParams {
            lambda: Some(lambda),
            pseudo_constraint: Some(self.pseudo_constraint.unwrap_or(DEFAULT_PSEUDO_CONSTRAINT)),
            lead_robust: self.lead_robust,
            ..NlpParams::default()
        }
    }
}

// ------------------------------------------------------------------ sampling weights

/// Node weight (max C* - C*_i)^a + eps_n.
#[inline]
pub fn node_weight(c_max: f64, c: f64, a: f64, eps_n: f64) -> f64 {
    let d = (c_max - c).max(0.0);
    let w = if a == 6.0 {
        let d2 = d * d;
        d2 * d2 * d2
    } else {
        d.powf(a)
    };
    if w.is_finite() {
        w + eps_n
    } else {
        f64::MAX / 1e6
    }
}

/// Position weight max(0, e)^2 + eps_L: the tissue still to remove at a point.
#[inline]
pub fn position_weight(e: f64, eps_l: f64) -> f64 {
    let u = e.max(0.0);
    u * u + eps_l
}

/// E_p: the power that cuts a point with error `e` exactly to the objective with a
/// vertical cut centred on it, (beta |e| + phi) / dt.
#[inline]
pub fn ideal_power(e: f64, beta: f64, phi: f64, dt: f64) -> f64 {
    (beta * e.abs() + phi) / dt
}

/// Draws power levels with weight exp(b (max E - |E_k - E_p|)) in O(log L): weights fall
/// off geometrically on both sides of E_p, so prefix sums of exp(-b (E_k - E_0)) and
/// exp(-b (E_max - E_k)) give each side's mass and inverse with two exponentials.
#[derive(Debug, Clone)]
pub struct PowerSampler {
    levels: Vec<f64>,
    b: f64,
    q: Vec<f64>,
    qsuf: Vec<f64>,
    r: Vec<f64>,
    rpre: Vec<f64>,
    direct: bool,
}

impl PowerSampler {
    pub fn new(levels: Vec<f64>, b: f64) -> Self {
        let l = levels.len();
        let (e0, emax) = (levels[0], levels[l - 1]);
        let direct = b * (emax - e0) > 600.0;
        let q: Vec<f64> = levels.iter().map(|e| (-b * (e - e0)).exp()).collect();
        let r: Vec<f64> = levels.iter().map(|e| (-b * (emax - e)).exp()).collect();
        let mut qsuf = vec![0.0; l + 1];
        for k in (0..l).rev() {
            qsuf[k] = qsuf[k + 1] + q[k];
        }
        let mut rpre = vec![0.0; l + 1];
        for k in 0..l {
            rpre[k + 1] = rpre[k] + r[k];
        }
        PowerSampler {
            levels,
            b,
            q,
            qsuf,
            r,
            rpre,
            direct,
        }
    }

    /// The exact weights of every level for E_p = `ep` (for tests and the direct path).
    pub fn weights(&self, ep: f64) -> Vec<f64> {
        let emax = self.levels[self.levels.len() - 1];
        self.levels
            .iter()
            .map(|e| (self.b * (emax - (e - ep).abs())).exp())
            .collect()
    }

    /// Level drawn for E_p = `ep` with `u` uniform in [0, 1).
    pub fn sample(&self, ep: f64, u: f64) -> f64 {
        let l = self.levels.len();
        if l == 1 {
            return self.levels[0];
        }
        if self.direct {
            let w: Vec<f64> = self
                .levels
                .iter()
                .map(|e| (-self.b * (e - ep).abs()).exp())
                .collect();
            return self.levels[pick(&w, u)];
        }
        let a = self.levels.partition_point(|&e| e < ep);
        let (sa, fa) = if a < l {
            let f = (-self.b * (self.levels[a] - ep)).exp();
            (f * self.qsuf[a] / self.q[a], f)
        } else {
            (0.0, 0.0)
        };
        let (sb, fb) = if a > 0 {
            let f = (-self.b * (ep - self.levels[a - 1])).exp();
            (f * self.rpre[a] / self.r[a - 1], f)
        } else {
            (0.0, 0.0)
        };
        let total = sa + sb;
        if !(total > 0.0 && total.is_finite()) {
            return self.levels[a.min(l - 1)];
        }
        let u = u * total;
        if u < sb {
            let target = u / fb * self.r[a - 1];
            let k = self.rpre[1..=a].partition_point(|&c| c <= target);
            self.levels[k.min(a - 1)]
        } else {
            let target = (u - sb) / fa * self.q[a];
            let thr = self.qsuf[a] - target;
            let k = a + self.qsuf[a + 1..=l].partition_point(|&c| c >= thr);
            self.levels[k.min(l - 1)]
        }
    }
}

/// Index drawn from non-negative weights `w` with `u` uniform in [0, 1).
fn pick(w: &[f64], u: f64) -> usize {
    let total: f64 = w.iter().sum();
    let mut t = u * total;
    for (i, &x) in w.iter().enumerate() {
        if t < x {
            return i;
        }
        t -= x;
    }
    w.len() - 1
}

/// Fenwick tree of node weights: draw a node in O(log N), add one in O(log N).
#[derive(Debug, Clone, Default)]
pub struct Fenwick {
    tree: Vec<f64>,
    len: usize,
    total: f64,
}

impl Fenwick {
    pub fn from_weights(w: &[f64]) -> Self {
        Fenwick::build(w, w.len().next_power_of_two().max(1))
    }

    /// O(cap) construction: each slot passes its sum on to its Fenwick parent.
    fn build(leaves: &[f64], cap: usize) -> Self {
        let mut tree = vec![0.0; cap + 1];
        for (i, &x) in leaves.iter().enumerate() {
            tree[i + 1] += x;
            let j = (i + 1) + ((i + 1) & (i + 1).wrapping_neg());
            if j <= cap {
                let v = tree[i + 1];
                tree[j] += v;
            }
        }
        for i in leaves.len() + 1..=cap {
            let j = i + (i & i.wrapping_neg());
            if j <= cap {
                let v = tree[i];
                tree[j] += v;
            }
        }
        Fenwick {
            tree,
            len: leaves.len(),
            total: leaves.iter().sum(),
        }
    }

    pub fn push(&mut self, w: f64) {
        let cap = self.tree.len() - 1;
        if self.len == cap {
            let leaves: Vec<f64> = (0..self.len).map(|i| self.get(i)).collect();
            *self = Fenwick::build(&leaves, cap * 2);
        }
        let mut i = self.len + 1;
        while i < self.tree.len() {
            self.tree[i] += w;
            i += i & i.wrapping_neg();
        }
        self.len += 1;
        self.total += w;
    }

    fn prefix(&self, mut i: usize) -> f64 {
        let mut s = 0.0;
        while i > 0 {
            s += self.tree[i];
            i -= i & i.wrapping_neg();
        }
        s
    }

    fn get(&self, i: usize) -> f64 {
        self.prefix(i + 1) - self.prefix(i)
    }

    pub fn total(&self) -> f64 {
        self.total
    }

    /// Index whose cumulative weight first exceeds `u * total`, u in [0, 1).
    pub fn sample(&self, u: f64) -> usize {
        let mut t = u * self.total;
        let mut pos = 0;
        let mut step = (self.tree.len() - 1).next_power_of_two();
        while step > 0 {
            let nxt = pos + step;
            if nxt < self.tree.len() && self.tree[nxt] <= t {
                t -= self.tree[nxt];
                pos = nxt;
            }
            step >>= 1;
        }
        pos.min(self.len.saturating_sub(1))
    }
}

// ------------------------------------------------------------------ the tree

/// One moved point of a node: its index, new position and error e = z - z_d there.
#[derive(Debug, Clone, Copy)]
struct Entry {
    pos: Point3<f64>,
    e: f64,
    idx: u32,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    parent: u32,
    cut: Cut,
    cost: f64,
    start: u32,
    len: u32,
    depth: u32,
    /// Index into `Tree::checkpoints`, or NO_CHECKPOINT.
    cp: u32,
}

const NO_CHECKPOINT: u32 = u32::MAX;
/// Every node this many levels deep keeps its whole overlay, so that rebuilding an overlay
/// walks at most this many levels (a 2-D path touches the same points again and again).
const CHECKPOINT_EVERY: u32 = 8;
/// Memory the checkpoints of one round may take, in entries (40 bytes each).
const CHECKPOINT_BUDGET: usize = 6_000_000;

/// A uniform bucket grid over the root points' (x, y).
struct BucketIndex {
    x0: f64,
    y0: f64,
    inv_h: f64,
    nx: usize,
    ny: usize,
    start: Vec<u32>,
    items: Vec<u32>,
}

impl BucketIndex {
    fn new(pts: &[Point3<f64>], three_d: bool) -> Self {
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for p in pts {
            x0 = x0.min(p.x);
            x1 = x1.max(p.x);
            y0 = y0.min(p.y);
            y1 = y1.max(p.y);
        }
        let n = pts.len().max(1) as f64;
        // About two points a bucket.
        let h = if three_d {
            (((x1 - x0).max(1e-9) * (y1 - y0).max(1e-9)) / n * 2.0).sqrt()
        } else {
            (x1 - x0).max(1e-9) / n * 2.0
        }
        .max(1e-9);
        let nx = (((x1 - x0) / h) as usize + 1).min(1 << 12);
        let ny = if three_d {
            (((y1 - y0) / h) as usize + 1).min(1 << 12)
        } else {
            1
        };
        let inv_h = 1.0 / h;
        let cell = |p: &Point3<f64>| -> usize {
            let ix = (((p.x - x0) * inv_h) as usize).min(nx - 1);
            let iy = if three_d {
                (((p.y - y0) * inv_h) as usize).min(ny - 1)
            } else {
                0
            };
            iy * nx + ix
        };
        let mut count = vec![0u32; nx * ny + 1];
        for p in pts {
            count[cell(p) + 1] += 1;
        }
        for i in 0..nx * ny {
            count[i + 1] += count[i];
        }
        let mut fill = count.clone();
        let mut items = vec![0u32; pts.len()];
        for (i, p) in pts.iter().enumerate() {
            let c = cell(p);
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        BucketIndex {
            x0,
            y0,
            inv_h,
            nx,
            ny,
            start: count,
            items,
        }
    }

    /// `query` on the box spanned by the two x and the two y values, widened by `d`.
    #[inline]
    fn around(&self, (xa, xb): (f64, f64), (ya, yb): (f64, f64), d: f64, f: impl FnMut(u32)) {
        self.query(
            xa.min(xb) - d,
            xa.max(xb) + d,
            ya.min(yb) - d,
            ya.max(yb) + d,
            f,
        )
    }

    /// Calls `f` for every point whose bucket meets the box (a superset of the points in it).
    #[inline]
    fn query(&self, xmin: f64, xmax: f64, ymin: f64, ymax: f64, mut f: impl FnMut(u32)) {
        let clampi = |v: f64, n: usize| -> usize {
            if v <= 0.0 {
                0
            } else {
                (v as usize).min(n - 1)
            }
        };
        let ix0 = clampi((xmin - self.x0) * self.inv_h, self.nx);
        let ix1 = clampi((xmax - self.x0) * self.inv_h, self.nx);
        let (iy0, iy1) = if self.ny == 1 {
            (0, 0)
        } else {
            (
                clampi((ymin - self.y0) * self.inv_h, self.ny),
                clampi((ymax - self.y0) * self.inv_h, self.ny),
            )
        };
        for iy in iy0..=iy1 {
            let row = iy * self.nx;
            let (a, b) = (
                self.start[row + ix0] as usize,
                self.start[row + ix1 + 1] as usize,
            );
            for &i in &self.items[a..b] {
                f(i);
            }
        }
    }
}

/// What a round knows about its root state.
struct Root<'a> {
    problem: &'a Problem,
    pts: &'a [Point3<f64>],
    e: Vec<f64>,
    /// Cumulative position weights, len n + 1.
    cum: Vec<f64>,
    w: Vec<f64>,
    index: BucketIndex,
    z_max: f64,
}

/// Per-thread scratch: the overlay of the node being expanded.
struct Scratch {
    stamp: Vec<u32>,
    slot: Vec<u32>,
    gen: u32,
    t: Vec<Entry>,
    tcum: Vec<f64>,
    /// Sum of the root's position weights over the overlay's points.
    root_w_t: f64,
    /// (sorted indices, cumulative root weights) for the exact complement draw.
    sorted: Option<(Vec<u32>, Vec<f64>)>,
    moved: Vec<Entry>,
}

impl Scratch {
    fn new() -> Self {
        Scratch {
            stamp: Vec::new(),
            slot: Vec::new(),
            gen: 0,
            t: Vec::new(),
            tcum: Vec::new(),
            root_w_t: 0.0,
            sorted: None,
            moved: Vec::new(),
        }
    }

    fn ensure(&mut self, n: usize) {
        if self.stamp.len() != n {
            self.stamp = vec![0; n];
            self.slot = vec![0; n];
            self.gen = 0;
        }
    }

    fn next_gen(&mut self) {
        self.gen = self.gen.wrapping_add(1);
        if self.gen == 0 {
            self.stamp.iter_mut().for_each(|s| *s = 0);
            self.gen = 1;
        }
    }

    /// Builds the overlay of `node`: each point its path moved, at its latest position.
    fn build(&mut self, tree: &Tree, root: &Root, node: u32, eps_l: f64) {
        self.ensure(root.pts.len());
        self.next_gen();
        self.t.clear();
        self.sorted = None;
        let mut cur = node;
        loop {
            let nd = &tree.nodes[cur as usize];
            if nd.cp != NO_CHECKPOINT {
                // The checkpoint holds the whole overlay at `cur`: take what is not newer.
                for en in &tree.checkpoints[nd.cp as usize] {
                    let i = en.idx as usize;
                    if self.stamp[i] != self.gen {
                        self.stamp[i] = self.gen;
                        self.slot[i] = self.t.len() as u32;
                        self.t.push(*en);
                    }
                }
                break;
            }
            for en in &tree.entries[nd.start as usize..(nd.start + nd.len) as usize] {
                let i = en.idx as usize;
                if self.stamp[i] != self.gen {
                    self.stamp[i] = self.gen;
                    self.slot[i] = self.t.len() as u32;
                    self.t.push(*en);
                }
            }
            if cur == 0 {
                break;
            }
            cur = nd.parent;
        }
        self.tcum.clear();
        let mut acc = 0.0;
        let mut rw = 0.0;
        for en in &self.t {
            acc += position_weight(en.e, eps_l);
            self.tcum.push(acc);
            rw += root.w[en.idx as usize];
        }
        self.root_w_t = rw;
    }

    #[inline]
    fn current(&self, root: &Root, i: usize) -> (Point3<f64>, f64) {
        if self.stamp[i] == self.gen {
            let en = &self.t[self.slot[i] as usize];
            (en.pos, en.e)
        } else {
            (root.pts[i], root.e[i])
        }
    }

    /// Draws a laser position among the node's points, weight max(0, e)^2 + eps_L.
    fn sample_position(&mut self, root: &Root, rng: &mut ChaCha8Rng) -> (Point3<f64>, f64) {
        let total_root = root.cum[root.cum.len() - 1];
        let in_t = self.tcum.last().copied().unwrap_or(0.0);
        let outside = (total_root - self.root_w_t).max(0.0);
        let u = rng.random::<f64>() * (in_t + outside);
        if u < in_t {
            let k = self.tcum.partition_point(|&c| c <= u).min(self.t.len() - 1);
            let en = &self.t[k];
            return (en.pos, en.e);
        }
        let n = root.pts.len();
        for _ in 0..MAX_REJECTIONS {
            let v = rng.random::<f64>() * total_root;
            let i = root.cum[1..].partition_point(|&c| c <= v).min(n - 1);
            if self.stamp[i] != self.gen {
                return (root.pts[i], root.e[i]);
            }
        }
        // Exact draw from the points outside the overlay: C(i) = cum[i+1] - (root weight of
        // overlay points <= i) is non-decreasing; find the first i with C(i) > v.
        if self.sorted.is_none() {
            let mut idx: Vec<u32> = self.t.iter().map(|e| e.idx).collect();
            idx.sort_unstable();
            let mut c = Vec::with_capacity(idx.len());
            let mut acc = 0.0;
            for &i in &idx {
                acc += root.w[i as usize];
                c.push(acc);
            }
            self.sorted = Some((idx, c));
        }
        let (idx, c) = self.sorted.as_ref().expect("just built");
        let v = rng.random::<f64>() * outside;
        let comp = |i: usize| -> f64 {
            let k = idx.partition_point(|&t| (t as usize) <= i);
            root.cum[i + 1] - if k > 0 { c[k - 1] } else { 0.0 }
        };
        let (mut lo, mut hi) = (0usize, n - 1);
        while lo < hi {
            let mid = (lo + hi) / 2;
            if comp(mid) > v {
                hi = mid;
            } else {
                lo = mid + 1;
            }
        }
        self.current(root, lo)
    }
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::new());
}

struct Tree {
    nodes: Vec<Node>,
    entries: Vec<Entry>,
    checkpoints: Vec<Vec<Entry>>,
    checkpoint_entries: usize,
    fen: Fenwick,
    c_max: f64,
    best: u32,
    /// Largest horizontal distance of any moved point from its root position.
    drift: f64,
    /// Lowest z of any point in the tree.
    z_min: f64,
}

/// A child computed in parallel, inserted later in expansion order.
struct Child {
    parent: u32,
    cut: Cut,
    cost: f64,
    entries: Vec<Entry>,
    /// The child's whole overlay when its depth calls for a checkpoint.
    checkpoint: Option<Vec<Entry>>,
}

/// Samples one cut for the node whose overlay is in `sc` and simulates it.
fn expand(
    tree: &Tree,
    root: &Root,
    prm: &Resolved,
    power: &PowerSampler,
    sc: &mut Scratch,
    parent: u32,
    rng: &mut ChaCha8Rng,
) -> Option<Child> {
    let p = root.problem;
    let three_d = p.is_3d();
    let (pos, e) = sc.sample_position(root, rng);
    let th = prm.theta_max;
    let mut draw_angle = || {
        if th > 0.0 {
            rng.random_range(-th..=th)
        } else {
            0.0
        }
    };
    let theta_x = draw_angle();
    let theta_y = if three_d { draw_angle() } else { 0.0 };
    let ep = ideal_power(e, p.tissue.beta, p.tissue.phi, p.laser.dt);
    let powr = power.sample(ep, rng.random::<f64>());
    // Aim: the beam passes through the chosen point itself (x_L = x + z tan theta), or,
    // with aim = plane, through the point's (x, y) on the z = 0 plane as the paper writes it.
    let (ax, ay) = if prm.aim_surface {
        (
            pos.z * theta_x.tan(),
            if three_d { pos.z * theta_y.tan() } else { 0.0 },
        )
    } else {
        (0.0, 0.0)
    };
    let cut = Cut {
        x: pos.x + ax,
        y: if three_d { pos.y + ay } else { 0.0 },
        theta_x,
        theta_y,
        power: powr,
    };
    let k = CutKernel::new(&cut, &p.tissue, &p.laser);
    if k.radius <= 0.0 {
        return None;
    }
    // Candidates: the axis crosses heights z_min..z_max at L + (-z) (tan tx, tan ty); a point
    // within R of the axis lies within R sqrt(1 + tan^2 + tan^2) of it horizontally.
    let (tx, ty) = (theta_x.tan(), theta_y.tan());
    let stretch = (1.0 + tx * tx + ty * ty).sqrt();
    let dil = k.radius * stretch + tree.drift + 1e-9;
    let (za, zb) = (-root.z_max, -tree.z_min);
    let (xa, xb) = (cut.x + za * tx, cut.x + zb * tx);
    let (ya, yb) = (cut.y + za * ty, cut.y + zb * ty);
    if let (0, Some(lo)) = (parent, &prm.lead_tissue) {
        // A first cut must be safe alone for the whole lead box: check its low corner (a
        // wider, deeper crater) on the root's points.
        let kl = CutKernel::new(&cut, lo, &p.laser);
        let dl = kl.radius * stretch + 1e-9;
        let mut unsafe_ = false;
        root.index.around((xa, xb), (ya, yb), dl, |i| {
            if !unsafe_ {
                if let Some(np) = kl.displaced(&root.pts[i as usize]) {
                    unsafe_ = p.violates(np.x, np.y, np.z);
                }
            }
        });
        if unsafe_ {
            return None;
        }
    }
    sc.moved.clear();
    let mut delta = 0.0;
    let mut violated = false;
    let lambda = prm.lambda;
    let pseudo = prm.pseudo;
    let moved = &mut sc.moved;
    let (stamp, slot, t, gen) = (&sc.stamp, &sc.slot, &sc.t, sc.gen);
    root.index.around((xa, xb), (ya, yb), dil, |i| {
        if violated {
            return;
        }
        let iu = i as usize;
        let (q, e_old) = if stamp[iu] == gen {
            let en = &t[slot[iu] as usize];
            (en.pos, en.e)
        } else {
            (root.pts[iu], root.e[iu])
        };
        if let Some(np) = k.displaced(&q) {
            if p.violates(np.x, np.y, np.z) {
                violated = true;
                return;
            }
            let zd = p.zd(np.x, np.y);
            if pseudo > 0.0 {
                let zc = p.zc(np.x, np.y);
                if zc.is_finite() && np.z < zc + pseudo * (zd.max(zc) - zc) - 1e-9 {
                    violated = true;
                    return;
                }
                if !zc.is_finite() && pseudo >= 1.0 && np.z < zd - 1e-9 {
                    violated = true;
                    return;
                }
            }
            let e_new = np.z - zd;
            delta += point_cost(e_new, lambda) - point_cost(e_old, lambda);
            moved.push(Entry {
                pos: np,
                e: e_new,
                idx: i,
            });
        }
    });
    if violated || sc.moved.is_empty() {
        return None;
    }
    let pn = &tree.nodes[parent as usize];
    let cost = pn.cost + delta;
    let checkpoint = ((pn.depth + 1).is_multiple_of(CHECKPOINT_EVERY)
        && tree.checkpoint_entries < CHECKPOINT_BUDGET)
        .then(|| {
            // The parent's overlay (in `sc`) with this cut's moves applied on top.
            let mut all = sc.t.clone();
            for en in &sc.moved {
                let i = en.idx as usize;
                if sc.stamp[i] == sc.gen {
                    all[sc.slot[i] as usize] = *en;
                } else {
                    all.push(*en);
                }
            }
            all
        });
    Some(Child {
        parent,
        cut,
        cost,
        entries: sc.moved.clone(),
        checkpoint,
    })
}

/// Seed of round `round` of a job seeded `seed` (splitmix64 of both).
fn round_seed(seed: u64, round: usize) -> u64 {
    let mut z = seed ^ (round as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Expansions per batch: a function of k_F and the dimension only, never of the thread
/// count. A batch cannot build on its own children, so smaller batches search deeper; 3-D
/// expansions cost enough that small batches still keep both cores busy.
fn batch_size(k_f: usize, three_d: bool) -> usize {
    if three_d {
        (k_f / 1024).clamp(8, 32)
    } else {
        (k_f / 64).clamp(16, 256)
    }
}

/// Plans one round from `state` (Algorithm 1 until the tree holds k_F nodes or the target
/// cost is reached) and returns the path to the lowest-cost node.
#[allow(clippy::too_many_arguments)]
pub fn plan_round(
    problem: &Problem,
    state: &Surface,
    params: &GraphParams,
    lambda: f64,
    seed: u64,
    round: usize,
    steer: &Steering,
    done: Progress,
) -> RoundPlan {
    let prm = params.resolve(problem, lambda);
    let pts = &state.points;
    let n = pts.len();
    let e: Vec<f64> = pts.iter().map(|p| p.z - problem.zd(p.x, p.y)).collect();
    let w: Vec<f64> = e.iter().map(|&x| position_weight(x, prm.eps_l)).collect();
    let mut cum = vec![0.0; n + 1];
    for i in 0..n {
        cum[i + 1] = cum[i] + w[i];
    }
    let root = Root {
        problem,
        pts,
        cum,
        w,
        index: BucketIndex::new(pts, problem.is_3d()),
        z_max: pts.iter().map(|p| p.z).fold(f64::NEG_INFINITY, f64::max),
        e,
    };
    let root_cost: f64 = root.e.iter().map(|&x| point_cost(x, lambda)).sum();
    let power = PowerSampler::new(prm.levels.clone(), prm.b);
    let mut tree = Tree {
        nodes: vec![Node {
            parent: 0,
            cut: Cut::vertical(0.0, 0.0, 0.0),
            cost: root_cost,
            start: 0,
            len: 0,
            depth: 0,
            cp: NO_CHECKPOINT,
        }],
        entries: Vec::new(),
        checkpoints: Vec::new(),
        checkpoint_entries: 0,
        fen: Fenwick::from_weights(&[node_weight(root_cost, root_cost, prm.a, prm.eps_n)]),
        c_max: root_cost,
        best: 0,
        drift: 0.0,
        z_min: pts.iter().map(|p| p.z).fold(f64::INFINITY, f64::min),
    };

    let rs = round_seed(seed, round);
    let base = ChaCha8Rng::seed_from_u64(rs);
    let bsize = batch_size(prm.k_f, problem.is_3d());
    let cap = (prm.k_f as u64).saturating_mul(20);
    let mut expansions: u64 = 0;
    while tree.nodes.len() < prm.k_f
        && expansions < cap
        && tree.nodes[tree.best as usize].cost > prm.target_cost
        && !steer.cancelled()
        && n > 0
    {
        let b = bsize.min(prm.k_f - tree.nodes.len()).max(1);
        // Node draws, each from its own stream (expansion k: stream k | 2^63), in parallel.
        let fen = &tree.fen;
        // Expansion k draws everything, its node first, from ChaCha stream k of the round.
        let mut picks: Vec<(u32, u64, ChaCha8Rng)> = (0..b as u64)
            .into_par_iter()
            .map(|k| {
                let id = expansions + k;
                let mut rng = base.clone();
                rng.set_stream(id);
                (fen.sample(rng.random::<f64>()) as u32, id, rng)
            })
            .collect();
        picks.sort_by_key(|p| (p.0, p.1));
        let mut chunks: Vec<&mut [(u32, u64, ChaCha8Rng)]> = Vec::new();
        let mut rest: &mut [(u32, u64, ChaCha8Rng)] = &mut picks;
        while !rest.is_empty() {
            let mut t = 1;
            while t < rest.len() && t < CHUNK && rest[t].0 == rest[0].0 {
                t += 1;
            }
            let (head, tail) = rest.split_at_mut(t);
            chunks.push(head);
            rest = tail;
        }
        let tree_ref = &tree;
        let root_ref = &root;
        let mut children: Vec<(u64, Child)> = chunks
            .into_par_iter()
            .flat_map_iter(|chunk| {
                SCRATCH.with(|cell| {
                    let mut sc = cell.borrow_mut();
                    sc.build(tree_ref, root_ref, chunk[0].0, prm.eps_l);
                    let mut out = Vec::with_capacity(chunk.len());
                    for (node, k, rng) in chunk.iter_mut() {
                        if let Some(c) =
                            expand(tree_ref, root_ref, &prm, &power, &mut sc, *node, rng)
                        {
                            out.push((*k, c));
                        }
                    }
                    out
                })
            })
            .collect();
        children.sort_by_key(|(k, _)| *k);
        expansions += b as u64;
        insert(&mut tree, &root, &prm, children);
        let best = tree.nodes[tree.best as usize].cost;
        (steer.progress)(&Progress {
            round: done.round,
            nodes_expanded: done.nodes_expanded + expansions,
            best_cost: best,
            cuts: done.cuts + tree.nodes[tree.best as usize].depth as usize,
        });
    }

    let cuts = path(&tree, tree.best);
    let mut out = state.clone();
    if tree.best != 0 {
        SCRATCH.with(|cell| {
            let mut sc = cell.borrow_mut();
            sc.build(&tree, &root, tree.best, prm.eps_l);
            for en in &sc.t {
                out.points[en.idx as usize] = en.pos;
            }
        });
    }
    let cost = metrics::cost(problem, &out, lambda);
    RoundPlan {
        cuts,
        state: out,
        cost,
        work: expansions,
    }
}

fn insert(tree: &mut Tree, root: &Root, prm: &Resolved, children: Vec<(u64, Child)>) {
    let old_max = tree.c_max;
    for (_, c) in &children {
        tree.c_max = tree.c_max.max(c.cost);
    }
    let rebuild = tree.c_max > old_max;
    for (_, c) in children {
        let start = tree.entries.len() as u32;
        for en in &c.entries {
            let r = &root.pts[en.idx as usize];
            let dx = en.pos.x - r.x;
            let dy = en.pos.y - r.y;
            tree.drift = tree.drift.max((dx * dx + dy * dy).sqrt());
            tree.z_min = tree.z_min.min(en.pos.z);
        }
        tree.entries.extend_from_slice(&c.entries);
        let id = tree.nodes.len() as u32;
        // Kept only while the budget allows: decided here, in expansion order, so the
        // tree is the same whatever the thread count (and plans never depend on it).
        let cp = match c.checkpoint {
            Some(all) if tree.checkpoint_entries + all.len() <= CHECKPOINT_BUDGET => {
                tree.checkpoint_entries += all.len();
                tree.checkpoints.push(all);
                (tree.checkpoints.len() - 1) as u32
            }
            _ => NO_CHECKPOINT,
        };
        tree.nodes.push(Node {
            parent: c.parent,
            cut: c.cut,
            cost: c.cost,
            start,
            len: c.entries.len() as u32,
            depth: tree.nodes[c.parent as usize].depth + 1,
            cp,
        });
        if c.cost < tree.nodes[tree.best as usize].cost {
            tree.best = id;
        }
        if !rebuild {
            tree.fen
                .push(node_weight(tree.c_max, c.cost, prm.a, prm.eps_n));
        }
    }
    if rebuild {
        let w: Vec<f64> = tree
            .nodes
            .iter()
            .map(|nd| node_weight(tree.c_max, nd.cost, prm.a, prm.eps_n))
            .collect();
        tree.fen = Fenwick::from_weights(&w);
    }
}

/// Cuts on the path from the root to `node`, in execution order.
fn path(tree: &Tree, node: u32) -> Vec<Cut> {
    let mut cuts = Vec::new();
    let mut cur = node;
    while cur != 0 {
        let nd = &tree.nodes[cur as usize];
        cuts.push(nd.cut);
        cur = nd.parent;
    }
    cuts.reverse();
    cuts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn power_sampler_matches_the_weights() {
        let levels = crate::model::Laser::default_levels(1.939, 1.0, 11.07, 100);
        let s = PowerSampler::new(levels.clone(), 0.5);
        for ep in [0.5, 1.939, 4.3, 7.77, 11.07, 15.0] {
            let w = s.weights(ep);
            let total: f64 = w.iter().sum();
            let m = 200_000;
            let mut counts = vec![0usize; levels.len()];
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            for _ in 0..m {
                let e = s.sample(ep, rng.random::<f64>());
                let k = levels.iter().position(|&l| l == e).unwrap();
                counts[k] += 1;
            }
            for k in 0..levels.len() {
                let p = w[k] / total;
                let sd = (p * (1.0 - p) / m as f64).sqrt();
                let got = counts[k] as f64 / m as f64;
                assert!(
                    (got - p).abs() < 5.0 * sd + 1e-4,
                    "ep {ep} level {k}: {got} vs {p}"
                );
            }
        }
    }

    #[test]
    fn fenwick_draws_in_proportion_and_grows() {
        let mut f = Fenwick::from_weights(&[1.0]);
        let w = [1.0, 0.0, 3.0, 0.5, 2.5, 0.0, 1.0];
        for &x in &w[1..] {
            f.push(x);
        }
        assert!((f.total() - 8.0).abs() < 1e-12);
        let mut counts = [0usize; 7];
        let m = 80_000;
        for i in 0..m {
            counts[f.sample((i as f64 + 0.5) / m as f64)] += 1;
        }
        for k in 0..7 {
            assert!(
                (counts[k] as f64 / m as f64 - w[k] / 8.0).abs() < 1e-3,
                "{k}: {counts:?}"
            );
        }
    }

    #[test]
    fn node_weights_follow_the_spec() {
        assert_eq!(node_weight(10.0, 10.0, 6.0, 1e-6), 1e-6);
        assert!((node_weight(10.0, 8.0, 6.0, 1e-6) - (64.0 + 1e-6)).abs() < 1e-12);
        assert!((node_weight(3.0, 1.0, 2.5, 0.0) - 2f64.powf(2.5)).abs() < 1e-12);
        assert_eq!(position_weight(-1.0, 1e-8), 1e-8);
        assert!((position_weight(0.5, 1e-8) - 0.25 - 1e-8).abs() < 1e-15);
    }

    fn small_problem() -> Problem {
        let spec = serde_json::json!({"grid": {"x": [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]},
            "objective": [0.0, -0.3, -1.0, -0.8, -0.1, 0.0],
            "tissue": {"beta": 2.995, "phi": 1.939}});
        crate::model::problem::from_value::<crate::model::ProblemSpec>(spec)
            .unwrap()
            .validate()
            .unwrap()
    }

    /// A root, one child that moved points 2 and 3, and the tree holding both.
    fn small_tree(p: &Problem, s: &Surface, c_child: f64) -> (Vec<f64>, Tree, Root<'static>) {
        let pts: &'static [Point3<f64>] = Box::leak(s.points.clone().into_boxed_slice());
        let p: &'static Problem = Box::leak(Box::new(p.clone()));
        let e: Vec<f64> = pts.iter().map(|q| q.z - p.zd(q.x, q.y)).collect();
        let w: Vec<f64> = e.iter().map(|&x| position_weight(x, 1e-8)).collect();
        let mut cum = vec![0.0];
        for x in &w {
            cum.push(cum.last().unwrap() + x);
        }
        let root = Root {
            problem: p,
            pts,
            e: e.clone(),
            cum,
            w,
            index: BucketIndex::new(pts, false),
            z_max: 0.0,
        };
        let moved = [(2usize, -0.9), (3usize, -0.2)];
        let entries: Vec<Entry> = moved
            .iter()
            .map(|&(i, z)| {
                let pos = Point3::new(pts[i].x, 0.0, z);
                Entry {
                    pos,
                    e: z - p.zd(pos.x, 0.0),
                    idx: i as u32,
                }
            })
            .collect();
        let mut child_e = e.clone();
        for en in &entries {
            child_e[en.idx as usize] = en.e;
        }
        let c0 = 10.0;
        let tree = Tree {
            nodes: vec![
                Node {
                    parent: 0,
                    cut: Cut::vertical(0.0, 0.0, 0.0),
                    cost: c0,
                    start: 0,
                    len: 0,
                    depth: 0,
                    cp: NO_CHECKPOINT,
                },
                Node {
                    parent: 0,
                    cut: Cut::vertical(1.0, 0.0, 5.0),
                    cost: c_child,
                    start: 0,
                    len: 2,
                    depth: 1,
                    cp: NO_CHECKPOINT,
                },
            ],
            entries,
            checkpoints: vec![],
            checkpoint_entries: 0,
            fen: Fenwick::from_weights(&[
                node_weight(c0, c0, 6.0, 1e-6),
                node_weight(c0, c_child, 6.0, 1e-6),
            ]),
            c_max: c0,
            best: 1,
            drift: 0.0,
            z_min: -0.9,
        };
        (child_e, tree, root)
    }

    #[test]
    fn positions_are_drawn_with_the_nodes_own_weights() {
        let p = small_problem();
        let s = p.initial_surface();
        let (child_e, tree, root) = small_tree(&p, &s, 7.5);
        let want: Vec<f64> = child_e.iter().map(|&x| position_weight(x, 1e-8)).collect();
        let total: f64 = want.iter().sum();
        let mut sc = Scratch::new();
        sc.build(&tree, &root, 1, 1e-8);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let m = 100_000;
        let mut counts = [0usize; 6];
        for _ in 0..m {
            let (pos, e) = sc.sample_position(&root, &mut rng);
            let i = (pos.x / 0.5).round() as usize;
            assert_eq!(e, child_e[i], "the node's error, not the root's");
            counts[i] += 1;
        }
        for i in 0..6 {
            let pi = want[i] / total;
            let got = counts[i] as f64 / m as f64;
            assert!((got - pi).abs() < 0.01, "point {i}: {got} vs {pi}");
        }
    }

    #[test]
    fn nodes_are_drawn_with_weight_max_cost_gap_to_the_a() {
        let p = small_problem();
        let s = p.initial_surface();
        let (_, mut tree, root) = small_tree(&p, &s, 7.5);
        let prm = GraphParams::default().resolve(&p, 2.0);
        // Add a child worse than the root: it becomes C_max and every weight is rebuilt.
        let worse = Child {
            parent: 1,
            cut: Cut::vertical(2.0, 0.0, 9.0),
            cost: 11.0,
            entries: vec![],
            checkpoint: None,
        };
        let better = Child {
            parent: 1,
            cut: Cut::vertical(2.0, 0.0, 3.0),
            cost: 7.0,
            entries: vec![],
            checkpoint: None,
        };
        insert(&mut tree, &root, &prm, vec![(0, worse), (1, better)]);
        assert_eq!(tree.c_max, 11.0);
        assert_eq!(tree.best, 3);
        let costs = [10.0, 7.5, 11.0, 7.0];
        let w: Vec<f64> = costs
            .iter()
            .map(|&c| (11.0f64 - c).powi(6) + 1e-6)
            .collect();
        let total: f64 = w.iter().sum();
        let m = 200_000;
        let mut counts = [0usize; 4];
        for i in 0..m {
            counts[tree.fen.sample((i as f64 + 0.5) / m as f64)] += 1;
        }
        for k in 0..4 {
            assert!(
                (counts[k] as f64 / m as f64 - w[k] / total).abs() < 1e-3,
                "{k}: {counts:?}"
            );
        }
    }
}
