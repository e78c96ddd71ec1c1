//! Nonlinear optimisation planner (SPEC.md 5.1, paper II-B).
//!
//! # Problem
//! One vertical cut per location, the locations being the current state's points
//! (x_i, y_i). Power E_i in [0, E_max]; E_i dt <= phi is no cut. The depth at point j is
//!
//! ```text
//! D_j(E) = (1/beta) sum_i max(0, E_i dt g(r_ij) - phi),   g(r) = exp(-2 (r/w)^(2P))
//! ```
//!
//! and the planner solves `min_E |D(E) - D_d|^2  s.t.  D(E) <= D_c,  0 <= E <= E_max` with
//! `D_d = z - z_d` and `D_c = z - z_c` at every point (no row where there is no floor).
//!
//! # Sparsity
//! `g(r) E_max dt <= phi` beyond `r_max = crater_radius(E_max dt, phi, w, P)`, so every
//! location only touches the points within `r_max`, found with a bucket grid; nothing is
//! ever n x n. Locations none of whose neighbours lies above the objective are dropped (a
//! cut there can only add overcut), and so are locations that cannot cut at all. Memory is
//! O(pairs): a few 10^4 pairs for `tumor-3d` (peak RSS of a round about 90 MB).
//!
//! # Algorithm: trust-region sequential QP, Clarabel sub-problems
//! Each pair term `max(0, a E_i - phi)` is convex and piecewise linear in E_i, so D is
//! convex, the feasible set `{E : D(E) <= D_c}` is convex, and within one activation
//! pattern D is affine and |D - D_d|^2 an exact quadratic. At an iterate E^k, with a box
//! trust region |E - E^k|_inf <= Delta, the sub-problem is a sparse convex QP that
//! Clarabel (interior point) solves:
//! - objective: the Gauss-Newton model |D(E^k) + J d - D_d|^2 + mu |d|^2, J the right
//!   derivative of D (pairs active or exactly at their threshold). It is exact as long as
//!   the step keeps the activation pattern; the trust region handles the rest.
//! - constraint: *exact* over the whole trust region through the epigraph of each pair's
//!   term (`t_p >= 0, t_p >= (a (E_i + d_i) - phi) / beta, sum_p t_p <= D_c_j`). Pairs
//!   active across the region enter linearly, pairs inactive across it drop out, and so do
//!   rows that the region cannot push to their cap: the QP stays small.
//! - the step is checked on the true model: a row left above its cap by the solver's
//!   tolerance is repaired by shrinking only the power increases around it (D is monotone
//!   in every power, so no other row gets deeper); then the actual / predicted decrease
//!   ratio accepts or rejects the step and resizes Delta.
//! - E = 0 is stationary (the gradient vanishes below threshold): before each sub-problem
//!   every cut that is off at a point still above the objective is *parked* at its
//!   threshold phi / dt (where it removes nothing, so neither the objective nor
//!   feasibility changes), so that the model sees the slope of switching it on.
//!
//! Every iterate is feasible, so a cancelled run returns the best iterate it has.
//! Deterministic starting guesses run in parallel (`starts`, default 2 of 5): a "locally
//! uniform" guess that inverts the depth of a uniform neighbourhood, then shallow active
//! cuts at 1.2, 1.05, 1.5 phi / dt where the point lies above the objective (as in the scipy
//! peer), then the uniform guess at 0.7 of the depth. A guess is made feasible by scaling
//! it as a whole, or locally around the offending rows when that would halve it. The best
//! result wins, ties going to the earlier start, so the plan does not depend on the thread
//! count.
//!
//! Measured alternatives (see the module tests and the report): a secant model that
//! anticipates activations over the trust region, a softplus continuation of the threshold
//! (graduated non-convexity), a roughness penalty continuation and greedy matching-pursuit
//! starts all reached equal or worse local minima, at 2-4x the time; parking is what lets
//! the exact model reach the peer's minima or better.
//!
//! # Safety
//! The returned plan is re-simulated with the forward model ([`Surface::apply`]) and
//! checked point by point: a point that did not violate the floor must not violate it, and
//! a point that already did (a plant overcut seen in feedback) must not move deeper. The
//! planner caps such points' depth at 0 (as bounds on the powers around them) and, should
//! the re-simulation still disagree, scales every power down until it passes (D is
//! monotone in every E_i and E = 0 moves nothing). A plan that does not lower C* is
//! returned as no cuts.
//!
//! # Model mismatch
//! - Cut order: descending power, except that the first cut is the biggest one that,
//!   fired alone on the current state, respects the floor for every tissue in the box
//!   beta, phi in [(1-u) nominal, nominal], u = `lead_robust` (default 0.05, the paper's
//!   mismatch). Feedback executes only that cut before re-planning, so with a plant in the
//!   box it never violates the floor (measured on the canonical 2-D scenarios). When no cut
//!   qualifies, the biggest one that can is lowered until it does and the rest is
//!   re-optimised around it; in feed-forward that costs a little (set `lead_robust: 0` for
//!   pure descending power). When no cut can be made safe alone, the round offers no cuts
//!   (feedback then stops, or the hybrid's graph search leads with a safe cut of its own).
//! - `robust: u` makes the whole round's plan safe for every tissue in the box (the
//!   constraint model uses the low corner; the feasible set stays convex), at the price
//!   of a more conservative plan. It guarantees one round; a multi-round feed-forward plan
//!   re-plans from the *nominal* prediction, so it does not carry the guarantee over.
//! - `pseudo_constraint: f` plans against the floor raised towards the objective, as in
//!   graph search.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{check_uncertainty, Progress, RoundPlan, Steering};
use crate::metrics::{self, point_cost};
use crate::model::beam::crater_radius;
use crate::model::problem::{FieldError, ValidationError};
use crate::model::{Cut, Problem, Surface, Tissue};

/// Default outer (sequential QP) iterations per start and round.
pub const DEFAULT_MAX_ITER: usize = 200;
/// Default relative objective decrease below which a start stops.
pub const DEFAULT_TOL: f64 = 1e-6;
/// Number of built-in starting guesses.
pub const START_COUNT: usize = 5;
/// Default number of starts run.
pub const DEFAULT_STARTS: usize = 2;
/// Default uncertainty under which a plan's first cut alone must be safe.
pub const DEFAULT_LEAD_ROBUST: f64 = 0.05;
/// Default cap on the number of beam-point pairs (memory guard: ~50 bytes each).
pub const DEFAULT_MAX_PAIRS: usize = 20_000_000;

/// Parameters of `{"kind": "nonlinear-opt", ...}`; every field optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NlpParams {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_c: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_cuts: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_rounds: Option<usize>,
    /// Outer (sequential QP) iterations per start and round (default 200).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_iter: Option<usize>,
    /// How many of the built-in starting guesses to run, 1..=5 (default 2), in parallel;
    /// the best is kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub starts: Option<usize>,
    /// A start stops once accepted steps improve |D - D_d|^2 by less than `tol` times its
    /// value at E = 0, three times running (default 1e-6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tol: Option<f64>,
    /// Pseudo-constraint (SPEC.md 5.4), as in graph search: plan against the floor raised
    /// this fraction of the way towards the objective, z_c + f (max(z_d, z_c) - z_c);
    /// 0 (default) = the true floor, 1 = never cut below the objective.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pseudo_constraint: Option<f64>,
    /// Robust constraint (SPEC.md 5.4): the relative uncertainty u of the tissue, in
    /// [0, 0.5). The floor must hold for every beta in [(1-u) beta, beta] and phi in
    /// [(1-u) phi, phi] (depth grows as both shrink, so the low corner is the worst
    /// case), so a plant within that box never violates it, in feed-forward or feedback.
    /// Default 0: the nominal model only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robust: Option<f64>,
    /// Uncertainty u in [0, 0.5) under which the plan's *first* cut alone must respect
    /// the floor (default 0.05, the paper's mismatch; 0 = plain descending power). The
    /// biggest such cut goes first, ahead of bigger ones; if none qualifies the biggest cut
    /// is lowered until it does; if none can be, the round offers no cuts. Feedback
    /// executes only that cut before re-planning, so a plant within the box never
    /// violates; feed-forward executes every cut anyway.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lead_robust: Option<f64>,
    /// Largest number of beam-point pairs the planner may hold (default 2e7); a problem
    /// whose beam covers more is refused at validation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_pairs: Option<usize>,
}

impl NlpParams {
    /// Checks the parameters; field names carry no `planner.` prefix (the caller adds it).
    pub fn validate(&self, problem: &Problem) -> Result<(), ValidationError> {
        let mut errors = Vec::new();
        let mut bad = |f: &str, m: String| {
            errors.push(FieldError {
                field: f.into(),
                message: m,
            })
        };
        if self.max_iter == Some(0) {
            bad("max_iter", "must be >= 1".into());
        }
        if let Some(s) = self.starts {
            if !(1..=START_COUNT).contains(&s) {
                bad("starts", format!("must be 1..={START_COUNT}, got {s}"));
            }
        }
        if let Some(t) = self.tol {
            if !t.is_finite() || t < 0.0 {
                bad("tol", format!("must be a finite number >= 0, got {t}"));
            }
        }
        if let Some(f) = self.pseudo_constraint {
            if !f.is_finite() || !(0.0..=1.0).contains(&f) {
                bad("pseudo_constraint", format!("must lie in [0, 1], got {f}"));
            }
        }
        let lead = self.lead_robust.unwrap_or(DEFAULT_LEAD_ROBUST);
        check_uncertainty("lead_robust", lead, &mut bad);
        let robust = self.robust.unwrap_or(0.0);
        check_uncertainty("robust", robust, &mut bad);
        let ok = |v: f64| if (0.0..0.5).contains(&v) { v } else { 0.0 };
        let u = ok(robust).max(ok(lead));
        let max = self.max_pairs.unwrap_or(DEFAULT_MAX_PAIRS);
        if max == 0 {
            bad("max_pairs", "must be >= 1".into());
        } else {
            let est = estimated_pairs(problem, u);
            if est > max as f64 {
                bad(
                    "max_pairs",
                    format!(
                        "the beam (crater radius {:.3} mm at max_power) covers about {est:.3e} \
                         beam-point pairs on this grid, more than max_pairs = {max}",
                        cut_radius(problem, u)
                    ),
                );
            }
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ValidationError { errors })
        }
    }
}

/// Radius beyond which no cut of this problem removes anything, for the threshold
/// (1 - u) phi. With phi = 0 the support is unbounded in exact arithmetic; there it is
/// where g underflows to exactly 0.
fn cut_radius(problem: &Problem, u: f64) -> f64 {
    let l = &problem.laser;
    let phi = problem.tissue.phi * (1.0 - u);
    let r = crater_radius(l.max_power * l.dt, phi, l.w, l.order);
    if r.is_finite() {
        r
    } else {
        l.w * (750.0f64 / 2.0).powf(1.0 / (2.0 * l.order))
    }
}

/// Upper estimate of the number of beam-point pairs (box count on the mean spacing).
fn estimated_pairs(problem: &Problem, u: f64) -> f64 {
    let r = cut_radius(problem, u);
    let per_axis = |a: &[f64]| -> f64 {
        let n = a.len();
        if n < 2 {
            return 1.0;
        }
        let h = (a[n - 1] - a[0]) / (n - 1) as f64;
        (2.0 * r / h + 1.0).min(n as f64)
    };
    let mut k = per_axis(&problem.grid.x);
    if let Some(y) = &problem.grid.y {
        k *= per_axis(y);
    }
    k * problem.len() as f64
}

/// The superposition data of one round: points, targets, caps, candidate cut locations and
/// the sparse beam-point coupling, by location (columns) and by point (rows).
#[derive(Clone)]
struct Setup {
    /// Horizontal positions of the state's points.
    xy: Vec<(f64, f64)>,
    /// Desired depth D_d per point.
    dd: Vec<f64>,
    /// Largest depth allowed per point; infinite where there is no floor.
    cap: Vec<f64>,
    /// Point index of each variable (candidate cut location).
    loc: Vec<usize>,
    /// Upper bound of each variable's power.
    ub: Vec<f64>,
    /// Pairs by variable: `col_ptr[k]..col_ptr[k+1]` index `col_pt` (point) and `col_g`.
    col_ptr: Vec<usize>,
    col_pt: Vec<u32>,
    col_g: Vec<f64>,
    /// Pairs by point: `row_ptr[j]..row_ptr[j+1]` index `row_var` (variable) and `row_g`.
    row_ptr: Vec<usize>,
    row_var: Vec<u32>,
    row_g: Vec<f64>,
    dt: f64,
    phi: f64,
    inv_beta: f64,
    /// Tissue of the constraint model: nominal, or the robust box's low corner.
    phi_c: f64,
    inv_beta_c: f64,
    emax: f64,
    lambda: f64,
}

impl Setup {
    /// Depth of one pair: the same arithmetic as `CutKernel::depth_at_distance`.
    #[inline]
    fn term(&self, e: f64, g: f64) -> f64 {
        ((e * self.dt) * g - self.phi).max(0.0) * self.inv_beta
    }

    /// Depth of one pair in the constraint model.
    #[inline]
    fn term_c(&self, e: f64, g: f64) -> f64 {
        ((e * self.dt) * g - self.phi_c).max(0.0) * self.inv_beta_c
    }

    fn cdepth_at(&self, e: &[f64], j: usize) -> f64 {
        let mut s = 0.0;
        for p in self.row_ptr[j]..self.row_ptr[j + 1] {
            s += self.term_c(e[self.row_var[p] as usize], self.row_g[p]);
        }
        s
    }

    /// Depths of the constraint model.
    fn cdepth(&self, e: &[f64]) -> Vec<f64> {
        (0..self.dd.len()).map(|j| self.cdepth_at(e, j)).collect()
    }

    fn nvar(&self) -> usize {
        self.loc.len()
    }

    fn depth_at(&self, e: &[f64], j: usize) -> f64 {
        let mut s = 0.0;
        for p in self.row_ptr[j]..self.row_ptr[j + 1] {
            s += self.term(e[self.row_var[p] as usize], self.row_g[p]);
        }
        s
    }

    fn depth(&self, e: &[f64]) -> Vec<f64> {
        (0..self.dd.len()).map(|j| self.depth_at(e, j)).collect()
    }

    fn objective(&self, dep: &[f64]) -> f64 {
        dep.iter()
            .zip(&self.dd)
            .map(|(d, t)| (d - t) * (d - t))
            .sum()
    }

    fn cost(&self, dep: &[f64]) -> f64 {
        dep.iter()
            .zip(&self.dd)
            .map(|(d, t)| point_cost(t - d, self.lambda))
            .sum()
    }

    /// Whether constraint-model depths `cdep` respect every cap.
    fn feasible(&self, cdep: &[f64]) -> bool {
        cdep.iter().zip(&self.cap).all(|(d, c)| d <= c)
    }

    fn active_cuts(&self, e: &[f64]) -> usize {
        e.iter().filter(|&&v| v * self.dt > self.phi).count()
    }

    /// A feasible version of a starting guess: scaled down as a whole when that keeps at
    /// least half of it (its shape is what picks the basin), otherwise repaired locally
    /// (a few rows, e.g. a vessel above the objective, would shrink everything).
    fn feasible_start(&self, e0: Vec<f64>) -> (Vec<f64>, Vec<f64>) {
        let dep = self.cdepth(&e0);
        if self.feasible(&dep) {
            return (e0, dep);
        }
        let scaled = |f: f64| e0.iter().map(|v| v * f).collect::<Vec<_>>();
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..50 {
            let mid = 0.5 * (lo + hi);
            if self.feasible(&self.cdepth(&scaled(mid))) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        if lo >= 0.5 {
            let e = scaled(lo);
            let dep = self.cdepth(&e);
            return (e, dep);
        }
        self.repair(&vec![0.0; self.nvar()], e0)
    }

    /// Moves `e` from `base` (feasible) towards `target` keeping it feasible: the power
    /// increases around rows above their cap are shrunk (bisection per repair pass) until
    /// no row is. Returns the feasible powers and their constraint-model depths.
    fn repair(&self, base: &[f64], target: Vec<f64>) -> (Vec<f64>, Vec<f64>) {
        let mut e = target;
        let mut dep = self.cdepth(&e);
        for _ in 0..8 {
            let bad: Vec<usize> = (0..dep.len()).filter(|&j| dep[j] > self.cap[j]).collect();
            if bad.is_empty() {
                return (e, dep);
            }
            let mut adj: Vec<usize> = bad
                .iter()
                .flat_map(|&j| self.row_ptr[j]..self.row_ptr[j + 1])
                .map(|p| self.row_var[p] as usize)
                .filter(|&k| e[k] > base[k])
                .collect();
            adj.sort_unstable();
            adj.dedup();
            let at = |a: f64, e: &mut Vec<f64>, from: &[f64]| {
                for &k in &adj {
                    e[k] = base[k] + a * (from[k] - base[k]);
                }
            };
            let from = e.clone();
            let ok = |a: f64| {
                let mut t = from.clone();
                at(a, &mut t, &from);
                bad.iter().all(|&j| self.cdepth_at(&t, j) <= self.cap[j])
            };
            let (mut lo, mut hi) = (0.0, 1.0);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if ok(mid) {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            at(lo, &mut e, &from);
            dep = self.cdepth(&e);
        }
        if self.feasible(&dep) {
            (e, dep)
        } else {
            (base.to_vec(), self.cdepth(base))
        }
    }
}

/// A usable cut location: its power bound and its (point, g) pairs.
type Neighbours = (f64, Vec<(u32, f64)>);

/// Builds the round's data from the state.
fn setup(problem: &Problem, state: &Surface, params: &NlpParams, lambda: f64) -> Setup {
    let pseudo = params.pseudo_constraint.unwrap_or(0.0).clamp(0.0, 1.0);
    let u = params.robust.unwrap_or(0.0).clamp(0.0, 0.49);
    // Pairs reach as far as the widest crater any model here uses (the lead box's too).
    let u_reach = u.max(
        params
            .lead_robust
            .unwrap_or(DEFAULT_LEAD_ROBUST)
            .clamp(0.0, 0.49),
    );
    let l = &problem.laser;
    let t = &problem.tissue;
    let n = state.len();
    let xy: Vec<(f64, f64)> = state.points.iter().map(|p| (p.x, p.y)).collect();
    let dd: Vec<f64> = state
        .points
        .iter()
        .map(|p| p.z - problem.zd(p.x, p.y))
        .collect();
    let cap: Vec<f64> = state
        .points
        .iter()
        .map(|p| {
            let zc = problem.zc(p.x, p.y);
            if zc == f64::NEG_INFINITY {
                f64::INFINITY
            } else if problem.violates(p.x, p.y, p.z) {
                0.0
            } else {
                let floor = zc + pseudo * (problem.zd(p.x, p.y).max(zc) - zc);
                // A point within a nanometre of its floor counts as on it: no depth at all
                // (and no degenerate sub-problem row).
                let room = p.z - floor;
                if room < 1e-9 {
                    0.0
                } else {
                    room
                }
            }
        })
        .collect();
    let dt = l.dt;
    let phi = t.phi;
    let emax = l.max_power;
    let inv_w = 1.0 / l.w;
    let order = l.order;
    let phi_c = phi * (1.0 - u);
    let phi_reach = phi * (1.0 - u_reach);
    let radius = cut_radius(problem, u_reach) * (1.0 + 1e-9) + 1e-12;
    let gfun = |d: f64| {
        let r = d * inv_w;
        if order == 1.0 {
            (-2.0 * r * r).exp()
        } else {
            (-2.0 * r.powf(2.0 * order)).exp()
        }
    };
    let reach = |g: f64| (emax * dt) * g - phi_reach > 0.0;

    // Bucket grid with cells of the crater radius.
    let (mut x0, mut y0, mut x1, mut y1) = (
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in &xy {
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    // Cells of at least the crater radius, and never many more cells than points.
    let mut h = radius.max(1e-12);
    let count = |h: f64| {
        let nbx = ((x1 - x0) / h).floor() + 1.0;
        let nby = ((y1 - y0) / h).floor() + 1.0;
        (nbx, nby)
    };
    while {
        let (a, b) = count(h);
        a * b > 4.0 * n as f64 + 64.0
    } {
        h *= 2.0;
    }
    let (nbx, nby) = count(h);
    let (nbx, nby) = (nbx as usize, nby as usize);
    let cell_of = |x: f64, y: f64| -> (usize, usize) {
        let cx = (((x - x0) / h).floor().max(0.0) as usize).min(nbx - 1);
        let cy = (((y - y0) / h).floor().max(0.0) as usize).min(nby - 1);
        (cx, cy)
    };
    let mut start = vec![0usize; nbx * nby + 1];
    for &(x, y) in &xy {
        let (cx, cy) = cell_of(x, y);
        start[cy * nbx + cx + 1] += 1;
    }
    for c in 0..nbx * nby {
        start[c + 1] += start[c];
    }
    let mut fill = start.clone();
    let mut bucket = vec![0u32; n];
    for (k, &(x, y)) in xy.iter().enumerate() {
        let (cx, cy) = cell_of(x, y);
        bucket[fill[cy * nbx + cx]] = k as u32;
        fill[cy * nbx + cx] += 1;
    }

    // Neighbour list of every point as a cut location (parallel, then kept in order).
    let lists: Vec<Option<Neighbours>> = (0..n)
        .into_par_iter()
        .map(|i| {
            let (xi, yi) = xy[i];
            let (cx, cy) = cell_of(xi, yi);
            let mut out: Vec<(u32, f64)> = Vec::new();
            let mut useful = false;
            let mut ub = emax;
            for by in cy.saturating_sub(1)..=(cy + 1).min(nby - 1) {
                for bx in cx.saturating_sub(1)..=(cx + 1).min(nbx - 1) {
                    let b = by * nbx + bx;
                    for &j in &bucket[start[b]..start[b + 1]] {
                        let (xj, yj) = xy[j as usize];
                        let (dx, dy) = (xj - xi, yj - yi);
                        let d = (dx * dx + dy * dy).sqrt();
                        if d > radius {
                            continue;
                        }
                        let g = gfun(d);
                        if !reach(g) {
                            continue;
                        }
                        let j = j as usize;
                        // Useful: the nominal crater reaches a point above the objective.
                        if dd[j] > 0.0 && (emax * dt) * g - phi > 0.0 {
                            useful = true;
                        }
                        if cap[j] == 0.0 {
                            // The point may not move at all: keep this pair below threshold.
                            ub = ub.min(phi_c / (dt * g) * (1.0 - 1e-12));
                        }
                        out.push((j as u32, g));
                    }
                }
            }
            if !useful || ub * dt <= phi {
                return None;
            }
            out.sort_by_key(|p| p.0);
            Some((ub, out))
        })
        .collect();

    let mut loc = Vec::new();
    let mut ub = Vec::new();
    let mut col_ptr = vec![0usize];
    let mut col_pt = Vec::new();
    let mut col_g = Vec::new();
    let mut row_count = vec![0usize; n + 1];
    for (i, item) in lists.into_iter().enumerate() {
        if let Some((u, pairs)) = item {
            loc.push(i);
            ub.push(u);
            for (j, g) in pairs {
                col_pt.push(j);
                col_g.push(g);
                row_count[j as usize + 1] += 1;
            }
            col_ptr.push(col_pt.len());
        }
    }
    for j in 0..n {
        row_count[j + 1] += row_count[j];
    }
    let row_ptr = row_count;
    let mut fill = row_ptr.clone();
    let mut row_var = vec![0u32; col_pt.len()];
    let mut row_g = vec![0.0; col_pt.len()];
    for k in 0..loc.len() {
        for p in col_ptr[k]..col_ptr[k + 1] {
            let j = col_pt[p] as usize;
            row_var[fill[j]] = k as u32;
            row_g[fill[j]] = col_g[p];
            fill[j] += 1;
        }
    }
    Setup {
        xy,
        dd,
        cap,
        loc,
        ub,
        col_ptr,
        col_pt,
        col_g,
        row_ptr,
        row_var,
        row_g,
        dt,
        phi,
        inv_beta: 1.0 / t.beta,
        phi_c,
        inv_beta_c: 1.0 / (t.beta * (1.0 - u)),
        emax,
        lambda,
    }
}

/// Shallow active cuts, `scale` phi / dt, wherever the point lies above the objective.
fn shallow(s: &Setup, scale: f64) -> Vec<f64> {
    (0..s.nvar())
        .map(|k| {
            if s.dd[s.loc[k]] > 0.0 {
                (scale * s.phi / s.dt).min(s.ub[k])
            } else {
                0.0
            }
        })
        .collect()
}

/// Locally uniform: at each location the power that, given to all its neighbours as well,
/// digs `factor` D_d there (bisection on the monotone, piecewise linear depth).
fn uniform(s: &Setup, factor: f64) -> Vec<f64> {
    (0..s.nvar())
        .map(|k| {
            let j = s.loc[k];
            let want = s.dd[j] * factor;
            if want <= 0.0 {
                return 0.0;
            }
            let f = |e: f64| -> f64 {
                (s.row_ptr[j]..s.row_ptr[j + 1])
                    .map(|p| s.term(e, s.row_g[p]))
                    .sum()
            };
            let hi = s.ub[k];
            if f(hi) <= want {
                return hi;
            }
            let (mut a, mut b) = (s.phi / s.dt, hi);
            for _ in 0..60 {
                let m = 0.5 * (a + b);
                if f(m) < want {
                    a = m;
                } else {
                    b = m;
                }
            }
            0.5 * (a + b)
        })
        .collect()
}

/// The built-in starting guesses, best first (measured on the canonical scenarios).
fn start(s: &Setup, i: usize) -> Vec<f64> {
    match i {
        0 => uniform(s, 1.0),
        1 => shallow(s, 1.2),
        2 => shallow(s, 1.05),
        3 => shallow(s, 1.5),
        _ => uniform(s, 0.7),
    }
}

/// What the starts share: iteration count and the best C* so far, for progress reports.
struct Shared<'a> {
    steer: &'a Steering<'a>,
    done: Progress,
    iterations: AtomicU64,
    best: Mutex<(f64, usize)>,
}

impl Shared<'_> {
    fn report(&self, s: &Setup, dep: &[f64], e: &[f64]) {
        let it = self.iterations.fetch_add(1, Ordering::Relaxed) + 1;
        let c = s.cost(dep);
        let (best_cost, cuts) = {
            let mut b = self.best.lock().unwrap_or_else(|p| p.into_inner());
            if c < b.0 {
                *b = (c, s.active_cuts(e));
            }
            *b
        };
        (self.steer.progress)(&Progress {
            round: self.done.round,
            nodes_expanded: self.done.nodes_expanded + it,
            best_cost,
            cuts: self.done.cuts + cuts,
        });
    }
}

/// Levenberg-Marquardt damping of the sub-problem (keeps it strictly convex in d).
const MU: f64 = 1e-9;

/// A sub-problem's step over all variables and the model slope of every pair (by column
/// position; 0 where the model ignores the pair).
struct Step {
    d: Vec<f64>,
    slope: Vec<f64>,
}

/// Why a sub-problem gave no step.
enum Stall {
    /// Nothing left to optimise: no cut can change any depth.
    Nothing,
    /// The QP solver failed (numerics): retry with a smaller trust region.
    Solver,
}

/// Decrease m(0) - m(d) of the sub-problem's model for a step `d`.
fn model_decrease(s: &Setup, dep: &[f64], slope: &[f64], d: &[f64]) -> f64 {
    let mut gd = vec![0.0; dep.len()];
    let mut touched = Vec::new();
    for (k, &dk) in d.iter().enumerate() {
        if dk == 0.0 {
            continue;
        }
        let range = s.col_ptr[k]..s.col_ptr[k + 1];
        for (&sl, &j) in slope[range.clone()].iter().zip(&s.col_pt[range]) {
            if sl > 0.0 {
                touched.push(j as usize);
                gd[j as usize] += sl * dk;
            }
        }
    }
    touched.sort_unstable();
    touched.dedup();
    let mut dec = 0.0;
    for j in touched {
        let r = dep[j] - s.dd[j];
        let m = r + gd[j];
        dec += r * r - m * m;
    }
    dec - MU * d.iter().map(|v| v * v).sum::<f64>()
}

/// The trust-region sub-problem at `e` (nominal depths `dep`, constraint-model depths
/// `cdep`), solved by Clarabel.
///
/// Variables `[d (moving powers), t (lifted pairs), rho (residuals)]`; minimise
/// `sum rho^2 + mu |d|^2` subject to `rho = D + J d - D_d` (zero cone), the box
/// `-min(E, Delta) <= d <= min(ub - E, Delta)`, and for every constraint row the exact
/// epigraph of its pair terms (nonnegative cone).
fn qp_step(s: &Setup, e: &[f64], dep: &[f64], cdep: &[f64], delta: f64) -> Result<Step, Stall> {
    let nv = s.nvar();
    let n = s.dd.len();
    let up: Vec<f64> = (0..nv)
        .map(|k| (s.ub[k] - e[k]).min(delta).max(0.0))
        .collect();
    let dn: Vec<f64> = (0..nv).map(|k| e[k].min(delta).max(0.0)).collect();

    // Right derivative of every pair: active, or exactly at its threshold (parked).
    let mut slope = vec![0.0; s.col_g.len()];
    let mut obj_row = vec![usize::MAX; n];
    let mut used = vec![false; nv];
    for k in 0..nv {
        for p in s.col_ptr[k]..s.col_ptr[k + 1] {
            let g = s.col_g[p];
            if (e[k] * s.dt) * g >= s.phi * (1.0 - 1e-9) {
                slope[p] = s.dt * g * s.inv_beta;
                obj_row[s.col_pt[p] as usize] = 0;
                used[k] = true;
            }
        }
    }
    // Constraint rows the region can push to their cap.
    let mut cons_rows = Vec::new();
    for j in 0..n {
        let c = s.cap[j];
        if !c.is_finite() || c <= 0.0 {
            continue;
        }
        let mut dmax = 0.0;
        for p in s.row_ptr[j]..s.row_ptr[j + 1] {
            let k = s.row_var[p] as usize;
            dmax += s.term_c(e[k] + up[k], s.row_g[p]);
        }
        if dmax > c - 1e-12 {
            cons_rows.push(j);
            for p in s.row_ptr[j]..s.row_ptr[j + 1] {
                used[s.row_var[p] as usize] = true;
            }
        }
    }
    let mut col_of = vec![usize::MAX; nv];
    let mut vars = Vec::new();
    for k in 0..nv {
        if used[k] {
            col_of[k] = vars.len();
            vars.push(k);
        }
    }
    let mut rows = Vec::new();
    for (j, r) in obj_row.iter_mut().enumerate() {
        if *r == 0 {
            *r = rows.len();
            rows.push(j);
        }
    }
    if vars.is_empty() || rows.is_empty() {
        return Err(Stall::Nothing);
    }
    let md = vars.len();
    let nr = rows.len();

    // Constraint-row pairs that may switch on or off inside the region: lifted.
    let mut lifted: Vec<(usize, usize, f64)> = Vec::new();
    for &j in &cons_rows {
        for p in s.row_ptr[j]..s.row_ptr[j + 1] {
            let k = s.row_var[p] as usize;
            let g = s.row_g[p];
            let always_on = s.term_c(e[k] - dn[k], g) > 0.0;
            if !always_on && s.term_c(e[k] + up[k], g) > 0.0 {
                lifted.push((j, k, g));
            }
        }
    }
    let nt = lifted.len();
    let nx = md + nt + nr;
    let (mut ci, mut cj, mut cv) = (Vec::new(), Vec::new(), Vec::new());
    let mut b = Vec::new();
    let mut row = 0usize;
    let mut entry = |i: usize, j: usize, v: f64| {
        ci.push(i);
        cj.push(j);
        cv.push(v);
    };
    // Zero cone: rho_r - J d = D - D_d.
    for (r, &j) in rows.iter().enumerate() {
        entry(row + r, md + nt + r, 1.0);
        b.push(dep[j] - s.dd[j]);
    }
    for &k in &vars {
        for p in s.col_ptr[k]..s.col_ptr[k + 1] {
            if slope[p] > 0.0 {
                entry(row + obj_row[s.col_pt[p] as usize], col_of[k], -slope[p]);
            }
        }
    }
    row += nr;
    let nzero = row;
    // Box on d.
    for (c, &k) in vars.iter().enumerate() {
        entry(row, c, 1.0);
        b.push(up[k]);
        entry(row + 1, c, -1.0);
        b.push(dn[k]);
        row += 2;
    }
    // Lifted pairs: t >= 0 and t >= (a (E + d) - phi) / beta.
    for (q, &(_, k, g)) in lifted.iter().enumerate() {
        entry(row, md + q, -1.0);
        b.push(0.0);
        entry(row + 1, col_of[k], s.dt * g * s.inv_beta_c);
        entry(row + 1, md + q, -1.0);
        b.push(-((e[k] * s.dt) * g - s.phi_c) * s.inv_beta_c);
        row += 2;
    }
    // Constraint rows: always-on pairs linearly, lifted pairs through t.
    let mut q = 0usize;
    for &j in &cons_rows {
        let mut constant = 0.0;
        for p in s.row_ptr[j]..s.row_ptr[j + 1] {
            let k = s.row_var[p] as usize;
            let g = s.row_g[p];
            if s.term_c(e[k] - dn[k], g) > 0.0 {
                constant += s.term_c(e[k], g);
                entry(row, col_of[k], s.dt * g * s.inv_beta_c);
            }
        }
        while q < nt && lifted[q].0 == j {
            entry(row, md + q, 1.0);
            q += 1;
        }
        // Aim a hair inside the cap (solver tolerance), never below the current depth,
        // so that d = 0 stays feasible.
        let target = (s.cap[j] - 1e-9 * s.cap[j].max(1.0)).max(cdep[j]);
        b.push(target - constant);
        row += 1;
    }
    let nrow = row;
    let a = CscMatrix::new_from_triplets(nrow, nx, ci, cj, cv);
    let pdiag: Vec<f64> = (0..nx)
        .map(|c| {
            if c < md {
                2.0 * MU
            } else if c < md + nt {
                0.0
            } else {
                2.0
            }
        })
        .collect();
    let pc: Vec<usize> = (0..nx).collect();
    let pmat = CscMatrix::new_from_triplets(nx, nx, pc.clone(), pc, pdiag);
    let qv = vec![0.0; nx];
    let cones = [
        SupportedConeT::ZeroConeT(nzero),
        SupportedConeT::NonnegativeConeT(nrow - nzero),
    ];
    // No iterative refinement: every step is repaired and judged on the true model anyway,
    // and refinement's extra triangular solves were a third of each round's time (measured:
    // square-well 0.126 -> 0.081 s, sawtooth 0.120 -> 0.077 s, two-cut 0.088 -> 0.053 s on
    // one thread, the same MSE to 1e-4 relative or better).
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(100)
        .iterative_refinement_enable(false)
        .build()
        .map_err(|_| Stall::Solver)?;
    let mut solver =
        DefaultSolver::new(&pmat, &qv, &a, &b, &cones, settings).map_err(|_| Stall::Solver)?;
    solver.solve();
    // Any finite primal point will do as a candidate step (it is repaired and then judged
    // on the true model); only infeasibility certificates and NaNs are refused.
    let x = &solver.solution.x;
    let certificate = matches!(
        solver.solution.status,
        SolverStatus::PrimalInfeasible
            | SolverStatus::DualInfeasible
            | SolverStatus::AlmostPrimalInfeasible
            | SolverStatus::AlmostDualInfeasible
            | SolverStatus::Unsolved
    );
    if certificate || x.iter().any(|v| !v.is_finite()) {
        return Err(Stall::Solver);
    }
    let mut d = vec![0.0; nv];
    for (c, &k) in vars.iter().enumerate() {
        d[k] = x[c].clamp(-dn[k], up[k]);
    }
    Ok(Step { d, slope })
}

/// One start: trust-region SQP from `e0`. Returns the powers and |D - D_d|^2.
fn solve_from(
    s: &Setup,
    e0: Vec<f64>,
    max_iter: usize,
    tol: f64,
    shared: &Shared,
) -> (Vec<f64>, f64) {
    let (mut e, mut cdep) = s.feasible_start(e0);
    let mut dep = s.depth(&e);
    let mut f = s.objective(&dep);
    let f_ref: f64 = s.dd.iter().map(|v| v * v).sum::<f64>().max(1e-300);
    let mut delta = 0.25 * s.emax;
    let delta_min = 1e-7 * s.emax;
    let park = s.phi / s.dt * (1.0 - 1e-12);
    let mut small = 0;
    let mut failures = 0;
    for _ in 0..max_iter {
        if shared.steer.cancelled() {
            break;
        }
        // Park the off cuts at points still above the objective at their threshold. That
        // moves nothing nominally; a robust constraint model (lower threshold) does see it,
        // so there the parking is repaired like a step.
        let unparked = e.clone();
        let mut parked = false;
        for (k, ek) in e.iter_mut().enumerate() {
            let j = s.loc[k];
            if *ek < park && dep[j] < s.dd[j] && park <= s.ub[k] {
                *ek = park;
                parked = true;
            }
        }
        if parked && s.phi_c < s.phi {
            (e, cdep) = s.repair(&unparked, e);
        }
        let step = match qp_step(s, &e, &dep, &cdep, delta) {
            Ok(step) => {
                failures = 0;
                step
            }
            Err(Stall::Solver) if failures < 4 && delta > delta_min => {
                failures += 1;
                delta *= 0.25;
                shared.report(s, &dep, &e);
                continue;
            }
            Err(_) => {
                shared.report(s, &dep, &e);
                break;
            }
        };
        let dnorm = step.d.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if dnorm <= 1e-14 {
            shared.report(s, &dep, &e);
            break;
        }
        let target: Vec<f64> = (0..s.nvar())
            .map(|k| (e[k] + step.d[k]).clamp(0.0, s.ub[k]))
            .collect();
        let (e_try, cdep_try) = s.repair(&e, target);
        let dep_try = s.depth(&e_try);
        let d_true: Vec<f64> = (0..s.nvar()).map(|k| e_try[k] - e[k]).collect();
        let f_try = s.objective(&dep_try);
        let pred = model_decrease(s, &dep, &step.slope, &d_true);
        let actual = f - f_try;
        let ratio = if pred > 0.0 { actual / pred } else { -1.0 };
        let stepnorm = d_true.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if actual > 0.0 && ratio > 1e-3 {
            e = e_try;
            dep = dep_try;
            cdep = cdep_try;
            f = f_try;
            small = if actual < tol * f_ref { small + 1 } else { 0 };
        }
        if ratio < 0.25 {
            // Shrink from the sub-problem's step: a step the repair cancelled says
            // nothing about a good radius.
            delta = 0.25 * delta.min(dnorm);
        } else if ratio > 0.75 && stepnorm > 0.8 * delta {
            delta = (2.0 * delta).min(s.emax);
        }
        shared.report(s, &dep, &e);
        if small >= 3 || delta < delta_min {
            break;
        }
    }
    (e, f)
}

/// One round: vertical cuts, one per location (the state's points), powers in
/// [0, E_max], in descending power. Never returns a plan whose predicted state violates the
/// constraint, nor one that moves an already violating point deeper; returns no cuts (and
/// the state unchanged) when nothing lowers C*.
pub fn plan_round(
    problem: &Problem,
    state: &Surface,
    params: &NlpParams,
    lambda: f64,
    steer: &Steering,
    done: Progress,
) -> RoundPlan {
    let c_now = metrics::cost(problem, state, lambda);
    let empty = |work: u64| RoundPlan {
        cuts: Vec::new(),
        state: state.clone(),
        cost: c_now,
        work,
    };
    if state.is_empty() || steer.cancelled() {
        return empty(0);
    }
    let s = setup(problem, state, params, lambda);
    if s.nvar() == 0 {
        return empty(0);
    }
    let shared = Shared {
        steer,
        done,
        iterations: AtomicU64::new(0),
        best: Mutex::new((c_now, 0)),
    };
    let max_iter = params.max_iter.unwrap_or(DEFAULT_MAX_ITER).max(1);
    let tol = params.tol.unwrap_or(DEFAULT_TOL);
    let n_starts = params
        .starts
        .unwrap_or(DEFAULT_STARTS)
        .clamp(1, START_COUNT);
    let results: Vec<(Vec<f64>, f64)> = (0..n_starts)
        .into_par_iter()
        .map(|i| solve_from(&s, start(&s, i), max_iter, tol, &shared))
        .collect();
    let mut best = 0;
    for (i, r) in results.iter().enumerate() {
        if r.1 < results[best].1 {
            best = i;
        }
    }
    let mut e = results[best].0.clone();
    let cut_of = |k: usize, power: f64| {
        let (x, y) = s.xy[s.loc[k]];
        Cut::vertical(x, y, power)
    };
    let descending = |e: &[f64]| {
        let mut order: Vec<usize> = (0..s.nvar()).filter(|&k| e[k] * s.dt > s.phi).collect();
        order.sort_by(|&a, &b| e[b].total_cmp(&e[a]).then(a.cmp(&b)));
        order
    };

    // The lead cut: the one feedback executes before re-planning (see `lead_robust`).
    let lead_u = params
        .lead_robust
        .unwrap_or(DEFAULT_LEAD_ROBUST)
        .clamp(0.0, 0.49);
    let lead_tissue = problem.tissue.low_corner(lead_u);
    let alone_safe = |c: &Cut| {
        let mut next = state.clone();
        next.apply(c, &lead_tissue, &problem.laser);
        safe(problem, state, &next)
    };
    let mut lead = None;
    if lead_u > 0.0 && !steer.cancelled() {
        // Largest power each location may fire alone under the lead box: every pair's
        // worst-case depth within the room its point has above the true floor (closed form;
        // the forward model confirms the choice).
        let room: Vec<f64> = state
            .points
            .iter()
            .map(|q| {
                let zc = problem.zc(q.x, q.y);
                if zc == f64::NEG_INFINITY {
                    f64::INFINITY
                } else if problem.violates(q.x, q.y, q.z) {
                    0.0
                } else {
                    (q.z - zc).max(0.0)
                }
            })
            .collect();
        let e_safe: Vec<f64> = (0..s.nvar())
            .map(|k| {
                (s.col_ptr[k]..s.col_ptr[k + 1])
                    .map(|p| {
                        let (j, g) = (s.col_pt[p] as usize, s.col_g[p]);
                        (room[j] * lead_tissue.beta + lead_tissue.phi) / (s.dt * g)
                    })
                    .fold(f64::INFINITY, f64::min)
                    * (1.0 - 1e-9)
            })
            .collect();
        let order = descending(&e);
        lead = order
            .iter()
            .copied()
            .find(|&k| e[k] <= e_safe[k] && alone_safe(&cut_of(k, e[k])));
        if lead.is_none() {
            // No cut is safe alone: lower the biggest that can stay a cut until it is, then
            // re-optimise the others around it (one more warm-started run). (Lowering the
            // one that needs the least lowering instead measured no better.)
            let threshold = s.phi / s.dt * (1.0 + 1e-9);
            let pick = order.iter().copied().find(|&k| e_safe[k] > threshold);
            if let Some(k0) = pick {
                let mut power = e_safe[k0];
                if !alone_safe(&cut_of(k0, power)) {
                    let (mut lo, mut hi) = (s.phi / s.dt, power);
                    for _ in 0..50 {
                        let mid = 0.5 * (lo + hi);
                        if alone_safe(&cut_of(k0, mid)) {
                            lo = mid;
                        } else {
                            hi = mid;
                        }
                    }
                    power = lo;
                }
                if power > threshold && alone_safe(&cut_of(k0, power)) {
                    let mut capped = s.clone();
                    capped.ub[k0] = power;
                    let mut e0 = e.clone();
                    e0[k0] = power;
                    e = solve_from(&capped, e0, max_iter, tol, &shared).0;
                    lead = if e[k0] * s.dt > s.phi {
                        Some(k0)
                    } else {
                        descending(&e)
                            .into_iter()
                            .find(|&k| e[k] <= e_safe[k] && alone_safe(&cut_of(k, e[k])))
                    };
                }
            }
        }
    }
    let work = shared.iterations.load(Ordering::Relaxed);
    if lead_u > 0.0 && lead.is_none() && !steer.cancelled() {
        // No cut is safe alone for the lead box (every one left would cut into the floor on
        // some plant in it): offer none rather than a first cut that may violate.
        return empty(work);
    }
    let mut order = descending(&e);
    if let Some(k) = lead {
        if let Some(i) = order.iter().position(|&q| q == k) {
            order.remove(i);
            order.insert(0, k);
        }
    }
    let cuts_at = |scale: f64| -> Vec<Cut> {
        order
            .iter()
            .map(|&k| cut_of(k, e[k] * scale))
            .filter(|c| c.power * s.dt > s.phi)
            .collect()
    };
    let simulate = |cuts: &[Cut], tissue: &Tissue| {
        let mut next = state.clone();
        next.apply_all(cuts, tissue, &problem.laser);
        next
    };
    // The nominal forward model must respect the floor; with a robust box, so must the
    // box's worst corner.
    let u = params.robust.unwrap_or(0.0).clamp(0.0, 0.49);
    let worst = problem.tissue.low_corner(u);
    let passes = |cuts: &[Cut]| {
        safe(problem, state, &simulate(cuts, &problem.tissue))
            && (u == 0.0 || safe(problem, state, &simulate(cuts, &worst)))
    };
    let mut cuts = cuts_at(1.0);
    if !passes(&cuts) {
        // The forward model disagrees with the planner's (it should not): back off. Scaling
        // keeps the lead cut safe alone (depth is monotone in power).
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if passes(&cuts_at(mid)) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        cuts = cuts_at(lo);
        if !passes(&cuts) {
            return empty(work);
        }
    }
    let next = simulate(&cuts, &problem.tissue);
    let cost = metrics::cost(problem, &next, lambda);
    if cuts.is_empty() || cost >= c_now {
        return empty(work);
    }
    RoundPlan {
        cuts,
        state: next,
        cost,
        work,
    }
}

/// No point that respected the floor violates it, and no point that already violated it
/// moved deeper.
fn safe(problem: &Problem, before: &Surface, after: &Surface) -> bool {
    before.points.iter().zip(&after.points).all(|(b, a)| {
        if problem.violates(b.x, b.y, b.z) {
            a.z >= b.z
        } else {
            !problem.violates(a.x, a.y, a.z)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_cut() -> Problem {
        crate::scenario::problem("two-cut")
            .unwrap()
            .validate()
            .unwrap()
    }

    #[test]
    fn the_sparse_model_matches_the_forward_model() {
        let p = two_cut();
        let state = p.initial_surface();
        let s = setup(&p, &state, &NlpParams::default(), 2.0);
        assert!(s.nvar() > 0 && s.nvar() < state.len());
        // Deterministic spread of powers, some below threshold.
        let e: Vec<f64> = (0..s.nvar())
            .map(|k| (k as f64 * 0.37).sin().abs() * p.laser.max_power)
            .collect();
        let dep = s.depth(&e);
        let cuts: Vec<Cut> = (0..s.nvar())
            .filter(|&k| e[k] * s.dt > s.phi)
            .map(|k| Cut::vertical(s.xy[s.loc[k]].0, s.xy[s.loc[k]].1, e[k]))
            .collect();
        let mut next = state.clone();
        next.apply_all(&cuts, &p.tissue, &p.laser);
        for (j, (a, b)) in state.points.iter().zip(&next.points).enumerate() {
            assert!(((a.z - b.z) - dep[j]).abs() < 1e-12, "point {j}");
        }
    }

    #[test]
    fn a_sub_problem_step_is_feasible_after_repair() {
        let p = two_cut();
        let state = p.initial_surface();
        let s = setup(&p, &state, &NlpParams::default(), 2.0);
        let (e, cdep) = s.feasible_start(start(&s, 0));
        assert!(s.feasible(&cdep));
        let dep = s.depth(&e);
        let step = qp_step(&s, &e, &dep, &cdep, 0.25 * s.emax).ok().unwrap();
        let target: Vec<f64> = (0..s.nvar())
            .map(|k| (e[k] + step.d[k]).clamp(0.0, s.ub[k]))
            .collect();
        let (e2, cdep2) = s.repair(&e, target);
        assert!(s.feasible(&cdep2));
        assert!(s.objective(&s.depth(&e2)) < s.objective(&dep));
    }
}
