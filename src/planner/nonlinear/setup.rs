//! The superposition data of one round ([`Setup`]): the state's points with their targets
//! and caps, the candidate cut locations, and the sparse beam-point pairs by location and
//! by point; and the model evaluated on it (depths, objective, feasibility, repair).

use rayon::prelude::*;

use super::bisect;
use super::params::{cut_radius, Settings};
use crate::metrics::point_cost;
use crate::model::kernel::{power_for_depth, Ablation, Profile};
use crate::model::spatial::BucketGrid;
use crate::model::{Problem, Surface};

/// A point within this depth of its floor counts as on it: no depth at all (and no
/// degenerate sub-problem row).
const ON_FLOOR: f64 = 1e-9;
/// Relative and absolute padding of the pairs' radius, so that rounding never drops a pair
/// on the crater's edge.
const RADIUS_PAD_REL: f64 = 1e-9;
const RADIUS_PAD_ABS: f64 = 1e-12;
/// A location next to a point that may not move keeps its power this far (relative) below
/// the threshold there.
const BELOW_THRESHOLD: f64 = 1e-12;
/// Bisection halvings of a start's scale.
const SCALE_BISECTIONS: usize = 50;
/// A start scaled to at least this fraction keeps its shape; below, it is repaired
/// locally instead.
const MIN_KEPT_SCALE: f64 = 0.5;
/// Repair passes, and halvings of each pass's step fraction.
const REPAIR_PASSES: usize = 8;
const REPAIR_BISECTIONS: usize = 60;

/// The superposition data of one round: points, targets, caps, candidate cut locations and
/// the sparse beam-point coupling, by location (columns) and by point (rows).
#[derive(Clone)]
pub(super) struct Setup {
    /// Horizontal positions of the state's points.
    pub xy: Vec<(f64, f64)>,
    /// Desired depth D_d per point.
    pub dd: Vec<f64>,
    /// Largest depth allowed per point; infinite where there is no floor.
    pub cap: Vec<f64>,
    /// Point index of each variable (candidate cut location).
    pub loc: Vec<usize>,
    /// Upper bound of each variable's power.
    pub ub: Vec<f64>,
    /// Pairs by variable: `col_ptr[k]..col_ptr[k+1]` index `col_pt` (point) and `col_g`.
    pub col_ptr: Vec<usize>,
    pub col_pt: Vec<u32>,
    pub col_g: Vec<f64>,
    /// Pairs by point: `row_ptr[j]..row_ptr[j+1]` index `row_var` (variable) and `row_g`.
    pub row_ptr: Vec<usize>,
    pub row_var: Vec<u32>,
    pub row_g: Vec<f64>,
    pub dt: f64,
    /// The nominal tissue.
    pub nominal: Ablation,
    /// Tissue of the constraint model: nominal, or the robust box's low corner.
    pub constraint: Ablation,
    pub emax: f64,
    pub lambda: f64,
}

impl Setup {
    /// Depth of one pair: the beam equation as the simulator evaluates it.
    #[inline]
    pub fn term(&self, e: f64, g: f64) -> f64 {
        self.nominal.depth(e * self.dt, g)
    }

    /// Depth of one pair in the constraint model.
    #[inline]
    pub fn term_c(&self, e: f64, g: f64) -> f64 {
        self.constraint.depth(e * self.dt, g)
    }

    pub fn cdepth_at(&self, e: &[f64], j: usize) -> f64 {
        let mut s = 0.0;
        for p in self.row_ptr[j]..self.row_ptr[j + 1] {
            s += self.term_c(e[self.row_var[p] as usize], self.row_g[p]);
        }
        s
    }

    /// Depths of the constraint model.
    pub fn cdepth(&self, e: &[f64]) -> Vec<f64> {
        (0..self.dd.len()).map(|j| self.cdepth_at(e, j)).collect()
    }

    pub fn nvar(&self) -> usize {
        self.loc.len()
    }

    pub fn depth_at(&self, e: &[f64], j: usize) -> f64 {
        let mut s = 0.0;
        for p in self.row_ptr[j]..self.row_ptr[j + 1] {
            s += self.term(e[self.row_var[p] as usize], self.row_g[p]);
        }
        s
    }

    pub fn depth(&self, e: &[f64]) -> Vec<f64> {
        (0..self.dd.len()).map(|j| self.depth_at(e, j)).collect()
    }

    pub fn objective(&self, dep: &[f64]) -> f64 {
        dep.iter()
            .zip(&self.dd)
            .map(|(d, t)| (d - t) * (d - t))
            .sum()
    }

    pub fn cost(&self, dep: &[f64]) -> f64 {
        dep.iter()
            .zip(&self.dd)
            .map(|(d, t)| point_cost(t - d, self.lambda))
            .sum()
    }

    /// Whether constraint-model depths `cdep` respect every cap.
    pub fn feasible(&self, cdep: &[f64]) -> bool {
        cdep.iter().zip(&self.cap).all(|(d, c)| d <= c)
    }

    /// Whether power `e` at a location is a cut at all (above the nominal threshold).
    #[inline]
    pub fn is_cut(&self, e: f64) -> bool {
        e * self.dt > self.nominal.phi
    }

    /// The nominal threshold power phi / dt.
    pub fn threshold(&self) -> f64 {
        self.nominal.phi / self.dt
    }

    pub fn active_cuts(&self, e: &[f64]) -> usize {
        e.iter().filter(|&&v| self.is_cut(v)).count()
    }

    /// A feasible version of a starting guess: scaled down as a whole when that keeps at
    /// least half of it (its shape is what picks the basin), otherwise repaired locally
    /// (a few rows, e.g. a vessel above the objective, would shrink everything).
    pub fn feasible_start(&self, e0: Vec<f64>) -> (Vec<f64>, Vec<f64>) {
        let dep = self.cdepth(&e0);
        if self.feasible(&dep) {
            return (e0, dep);
        }
        let scaled = |f: f64| e0.iter().map(|v| v * f).collect::<Vec<_>>();
        let (lo, _) = bisect(0.0, 1.0, SCALE_BISECTIONS, |mid| {
            self.feasible(&self.cdepth(&scaled(mid)))
        });
        if lo >= MIN_KEPT_SCALE {
            let e = scaled(lo);
            let dep = self.cdepth(&e);
            return (e, dep);
        }
        self.repair(&vec![0.0; self.nvar()], e0)
    }

    /// Moves `e` from `base` (feasible) towards `target` keeping it feasible: the power
    /// increases around rows above their cap are shrunk (bisection per repair pass) until
    /// no row is. Returns the feasible powers and their constraint-model depths.
    pub fn repair(&self, base: &[f64], target: Vec<f64>) -> (Vec<f64>, Vec<f64>) {
        let mut e = target;
        let mut dep = self.cdepth(&e);
        for _ in 0..REPAIR_PASSES {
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
            let (lo, _) = bisect(0.0, 1.0, REPAIR_BISECTIONS, ok);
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
pub(super) fn setup(problem: &Problem, state: &Surface, cfg: &Settings) -> Setup {
    let l = &problem.laser;
    let t = &problem.tissue;
    let xy: Vec<(f64, f64)> = state.points.iter().map(|p| (p.x, p.y)).collect();
    let dd: Vec<f64> = state
        .points
        .iter()
        .map(|p| p.z - problem.zd(p.x, p.y))
        .collect();
    let cap = caps(problem, state, cfg.pseudo);
    let lists = neighbours(problem, state, &dd, &cap, cfg);
    let (loc, ub, col_ptr, col_pt, col_g) = columns(lists);
    let (row_ptr, row_var, row_g) = rows(state.len(), &col_ptr, &col_pt, &col_g);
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
        dt: l.dt,
        nominal: Ablation::new(t),
        constraint: Ablation::new(&t.low_corner(cfg.robust)),
        emax: l.max_power,
        lambda: cfg.lambda,
    }
}

/// The depth every point may lose: the room above its planning floor for `pseudo`.
fn caps(problem: &Problem, state: &Surface, pseudo: f64) -> Vec<f64> {
    state
        .points
        .iter()
        .map(|p| {
            if problem.constraint.is_none() {
                // No constraint, no rows: even at pseudo 1 the objective is only the
                // target here.
                return f64::INFINITY;
            }
            let room = problem.room_above_floor(p, pseudo);
            if room < ON_FLOOR {
                0.0
            } else {
                room
            }
        })
        .collect()
}

/// The pairs of every point as a cut location, or None where a cut is of no use: no point
/// above the objective within its nominal crater, or a power bound at threshold. Computed
/// in parallel, kept in point order, each location's pairs in point order.
fn neighbours(
    problem: &Problem,
    state: &Surface,
    dd: &[f64],
    cap: &[f64],
    cfg: &Settings,
) -> Vec<Option<Neighbours>> {
    let l = &problem.laser;
    let t = &problem.tissue;
    let dt = l.dt;
    let emax = l.max_power;
    let profile = Profile::new(l);
    let nominal = Ablation::new(t);
    let worst = t.low_corner(cfg.robust);
    // Pairs reach as far as the widest crater any model here uses (the lead box's too).
    let u_reach = cfg.reach_uncertainty();
    let reach = Ablation::new(&t.low_corner(u_reach));
    let radius = cut_radius(problem, u_reach) * (1.0 + RADIUS_PAD_REL) + RADIUS_PAD_ABS;
    let pts = &state.points;
    let grid = BucketGrid::new(pts, problem.is_3d());
    (0..pts.len())
        .into_par_iter()
        .map(|i| {
            let (xi, yi) = (pts[i].x, pts[i].y);
            let mut out: Vec<(u32, f64)> = Vec::new();
            let mut useful = false;
            let mut ub = emax;
            grid.around((xi, xi), (yi, yi), radius, |j| {
                let (dx, dy) = (pts[j as usize].x - xi, pts[j as usize].y - yi);
                let d = (dx * dx + dy * dy).sqrt();
                if d > radius {
                    return;
                }
                let g = profile.g(d);
                if !reach.ablates(emax * dt, g) {
                    return;
                }
                let j = j as usize;
                // Useful: the nominal crater reaches a point above the objective.
                if dd[j] > 0.0 && nominal.ablates(emax * dt, g) {
                    useful = true;
                }
                if cap[j] == 0.0 {
                    // The point may not move at all: keep this pair below threshold.
                    ub = ub.min(power_for_depth(&worst, dt, g, 0.0) * (1.0 - BELOW_THRESHOLD));
                }
                out.push((j as u32, g));
            });
            if !useful || ub * dt <= t.phi {
                return None;
            }
            out.sort_by_key(|p| p.0);
            Some((ub, out))
        })
        .collect()
}

/// Pairs by location (compressed columns), the locations being the useful points.
type Columns = (Vec<usize>, Vec<f64>, Vec<usize>, Vec<u32>, Vec<f64>);

fn columns(lists: Vec<Option<Neighbours>>) -> Columns {
    let mut loc = Vec::new();
    let mut ub = Vec::new();
    let mut col_ptr = vec![0usize];
    let mut col_pt = Vec::new();
    let mut col_g = Vec::new();
    for (i, item) in lists.into_iter().enumerate() {
        if let Some((u, pairs)) = item {
            loc.push(i);
            ub.push(u);
            for (j, g) in pairs {
                col_pt.push(j);
                col_g.push(g);
            }
            col_ptr.push(col_pt.len());
        }
    }
    (loc, ub, col_ptr, col_pt, col_g)
}

/// The same pairs by point (compressed rows), each row's pairs in location order.
fn rows(
    n: usize,
    col_ptr: &[usize],
    col_pt: &[u32],
    col_g: &[f64],
) -> (Vec<usize>, Vec<u32>, Vec<f64>) {
    let mut row_ptr = vec![0usize; n + 1];
    for &j in col_pt {
        row_ptr[j as usize + 1] += 1;
    }
    for j in 0..n {
        row_ptr[j + 1] += row_ptr[j];
    }
    let mut fill = row_ptr.clone();
    let mut row_var = vec![0u32; col_pt.len()];
    let mut row_g = vec![0.0; col_pt.len()];
    for k in 0..col_ptr.len() - 1 {
        for p in col_ptr[k]..col_ptr[k + 1] {
            let j = col_pt[p] as usize;
            row_var[fill[j]] = k as u32;
            row_g[fill[j]] = col_g[p];
            fill[j] += 1;
        }
    }
    (row_ptr, row_var, row_g)
}
