//! The trust-region sub-problem of the sequential QP: a sparse convex QP in the power
//! step d, built from the pairs that matter at the iterate and solved by Clarabel.
//!
//! Variables `[d (moving powers), t (lifted pairs), rho (residuals)]`; minimise
//! `sum rho^2 + mu |d|^2` subject to `rho = D + J d - D_d` (zero cone), the box
//! `-min(E, Delta) <= d <= min(ub - E, Delta)`, and for every constraint row the exact
//! epigraph of its pair terms (nonnegative cone).

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

use super::ipm::{self, Qp};
use super::setup::Setup;

/// Levenberg-Marquardt damping of the sub-problem (keeps it strictly convex in d).
pub(super) const MU: f64 = 1e-9;
/// A pair counts as active (the model sees its slope) from this far, relative, below its
/// threshold: parked cuts sit just below it.
const ACTIVE_TOL: f64 = 1e-9;
/// A constraint row enters the sub-problem when the region can push it within this of its
/// cap.
const CAP_REACH_TOL: f64 = 1e-12;
/// A row's target sits this far, relative, inside its cap (the solver's tolerance).
const CAP_MARGIN: f64 = 1e-9;
/// Whether the 2-D sub-problems go to the structured dense interior point of [`ipm`]
/// (Clarabel stays the fallback and takes the large ones): its steps are as good (the tests
/// compare them with Clarabel's) and a round takes ~3x fewer instructions. Its plans differ
/// from Clarabel's (the rounds are chaotic); on the golden plans the MSE moved both ways
/// (nonlinear sawtooth 2.18e-2 -> 2.34e-2, two-cut 1.31e-2 -> 1.29e-2, feedback two-cut
/// 8.93e-3 -> 5.60e-3).
pub(super) const DENSE_QP: bool = true;
/// Largest sub-problem (moving steps) solved by the dense interior point of [`ipm`]; its
/// reduced matrix is dense md x md, so larger ones (3-D) go to Clarabel's sparse LDL^T.
const MAX_DENSE_STEPS: usize = 256;
/// Interior-point iterations per sub-problem (Clarabel).
const QP_MAX_ITER: u32 = 100;

/// A sub-problem's step over all variables and the model slope of every pair (by column
/// position; 0 where the model ignores the pair).
pub(super) struct Step {
    pub d: Vec<f64>,
    pub slope: Vec<f64>,
}

/// Why a sub-problem gave no step.
pub(super) enum Stall {
    /// Nothing left to optimise: no cut can change any depth.
    Nothing,
    /// The QP solver failed (numerics): retry with a smaller trust region.
    Solver,
}

/// Decrease m(0) - m(d) of the sub-problem's model for a step `d`.
pub(super) fn model_decrease(s: &Setup, dep: &[f64], slope: &[f64], d: &[f64]) -> f64 {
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

/// Which variables, residual rows, constraint rows and lifted pairs the sub-problem has.
struct Layout {
    /// Step bounds of every variable: d in [-dn, up].
    up: Vec<f64>,
    dn: Vec<f64>,
    /// Model slope of every pair (by column position), 0 where inactive.
    slope: Vec<f64>,
    /// Residual row of every point the model sees (by point).
    obj_row: Vec<usize>,
    /// Points of the residual rows, in row order.
    rows: Vec<usize>,
    /// The variables that move, and the column of each (by variable).
    vars: Vec<usize>,
    col_of: Vec<usize>,
    /// Constraint rows the region can push to their cap.
    cons_rows: Vec<usize>,
    /// Constraint-row pairs that may switch on or off inside the region: (row, var, g).
    lifted: Vec<(usize, usize, f64)>,
}

impl Layout {
    fn new(s: &Setup, e: &[f64], delta: f64) -> Result<Layout, Stall> {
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
                if (e[k] * s.dt) * g >= s.nominal.phi * (1.0 - ACTIVE_TOL) {
                    slope[p] = s.nominal.slope(s.dt, g);
                    obj_row[s.col_pt[p] as usize] = 0;
                    used[k] = true;
                }
            }
        }
        let cons_rows = constraint_rows(s, e, &up, &mut used);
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
        let lifted = lifted_pairs(s, e, &up, &dn, &cons_rows);
        Ok(Layout {
            up,
            dn,
            slope,
            obj_row,
            rows,
            vars,
            col_of,
            cons_rows,
            lifted,
        })
    }
}

/// Constraint rows the region can push to their cap; their variables all move.
fn constraint_rows(s: &Setup, e: &[f64], up: &[f64], used: &mut [bool]) -> Vec<usize> {
    let mut cons_rows = Vec::new();
    for j in 0..s.dd.len() {
        let c = s.cap[j];
        if !c.is_finite() || c <= 0.0 {
            continue;
        }
        let mut dmax = 0.0;
        for p in s.row_ptr[j]..s.row_ptr[j + 1] {
            let k = s.row_var[p] as usize;
            dmax += s.term_c(e[k] + up[k], s.row_g[p]);
        }
        if dmax > c - CAP_REACH_TOL {
            cons_rows.push(j);
            for p in s.row_ptr[j]..s.row_ptr[j + 1] {
                used[s.row_var[p] as usize] = true;
            }
        }
    }
    cons_rows
}

/// Constraint-row pairs that may switch on or off inside the region: lifted.
fn lifted_pairs(
    s: &Setup,
    e: &[f64],
    up: &[f64],
    dn: &[f64],
    cons_rows: &[usize],
) -> Vec<(usize, usize, f64)> {
    let mut lifted = Vec::new();
    for &j in cons_rows {
        for p in s.row_ptr[j]..s.row_ptr[j + 1] {
            let k = s.row_var[p] as usize;
            let g = s.row_g[p];
            let always_on = s.term_c(e[k] - dn[k], g) > 0.0;
            if !always_on && s.term_c(e[k] + up[k], g) > 0.0 {
                lifted.push((j, k, g));
            }
        }
    }
    lifted
}

/// The constraint matrix A x + s = b, s in the cones, as triplets.
struct Constraints {
    ci: Vec<usize>,
    cj: Vec<usize>,
    cv: Vec<f64>,
    b: Vec<f64>,
    /// Rows of the zero cone (the residual definitions), ahead of the nonnegative ones.
    nzero: usize,
}

impl Constraints {
    fn entry(&mut self, i: usize, j: usize, v: f64) {
        self.ci.push(i);
        self.cj.push(j);
        self.cv.push(v);
    }

    fn rows(&self) -> usize {
        self.b.len()
    }

    /// Every block in the order of the cones: residual definitions (zero cone), then the
    /// step box, the lifted pairs and the capped rows (nonnegative cone).
    fn assemble(s: &Setup, e: &[f64], dep: &[f64], cdep: &[f64], l: &Layout) -> Constraints {
        let mut c = Constraints {
            ci: Vec::new(),
            cj: Vec::new(),
            cv: Vec::new(),
            b: Vec::new(),
            nzero: l.rows.len(),
        };
        c.residuals(s, dep, l);
        c.step_box(l);
        c.lifted(s, e, l);
        c.caps(s, e, cdep, l);
        c
    }

    /// Zero cone: rho_r - J d = D - D_d.
    fn residuals(&mut self, s: &Setup, dep: &[f64], l: &Layout) {
        let (md, nt) = (l.vars.len(), l.lifted.len());
        for (r, &j) in l.rows.iter().enumerate() {
            self.entry(r, md + nt + r, 1.0);
            self.b.push(dep[j] - s.dd[j]);
        }
        for &k in &l.vars {
            for p in s.col_ptr[k]..s.col_ptr[k + 1] {
                if l.slope[p] > 0.0 {
                    self.entry(l.obj_row[s.col_pt[p] as usize], l.col_of[k], -l.slope[p]);
                }
            }
        }
    }

    /// The box -dn <= d <= up.
    fn step_box(&mut self, l: &Layout) {
        for (col, &k) in l.vars.iter().enumerate() {
            let row = self.rows();
            self.entry(row, col, 1.0);
            self.b.push(l.up[k]);
            self.entry(row + 1, col, -1.0);
            self.b.push(l.dn[k]);
        }
    }

    /// Lifted pairs: t >= 0 and t >= (a (E + d) - phi) / beta.
    fn lifted(&mut self, s: &Setup, e: &[f64], l: &Layout) {
        let md = l.vars.len();
        for (q, &(_, k, g)) in l.lifted.iter().enumerate() {
            let row = self.rows();
            self.entry(row, md + q, -1.0);
            self.b.push(0.0);
            self.entry(row + 1, l.col_of[k], s.constraint.slope(s.dt, g));
            self.entry(row + 1, md + q, -1.0);
            self.b.push(-s.constraint.linear_depth(e[k] * s.dt, g));
        }
    }

    /// Constraint rows: always-on pairs linearly, lifted pairs through t, below the cap.
    fn caps(&mut self, s: &Setup, e: &[f64], cdep: &[f64], l: &Layout) {
        let (md, nt) = (l.vars.len(), l.lifted.len());
        let mut q = 0usize;
        for &j in &l.cons_rows {
            let row = self.rows();
            let mut constant = 0.0;
            for p in s.row_ptr[j]..s.row_ptr[j + 1] {
                let k = s.row_var[p] as usize;
                let g = s.row_g[p];
                if s.term_c(e[k] - l.dn[k], g) > 0.0 {
                    constant += s.term_c(e[k], g);
                    self.entry(row, l.col_of[k], s.constraint.slope(s.dt, g));
                }
            }
            while q < nt && l.lifted[q].0 == j {
                self.entry(row, md + q, 1.0);
                q += 1;
            }
            self.b.push(cap_target(s, cdep, j) - constant);
        }
    }
}

/// The sub-problem in the structured form of [`ipm`]: the residuals folded into the
/// steps' Hessian `2 (J^T J + mu I)` and gradient `2 J^T r`; the box, the lifted pairs and
/// the capped rows as Clarabel's nonnegative cone has them.
fn dense_qp(s: &Setup, e: &[f64], dep: &[f64], cdep: &[f64], l: &Layout) -> Qp {
    let md = l.vars.len();
    let mut qp = Qp::new(md);
    // J by residual rows: (column, slope).
    let nr = l.rows.len();
    let mut ptr = vec![0usize; nr + 1];
    for &k in &l.vars {
        for p in s.col_ptr[k]..s.col_ptr[k + 1] {
            if l.slope[p] > 0.0 {
                ptr[l.obj_row[s.col_pt[p] as usize] + 1] += 1;
            }
        }
    }
    for r in 0..nr {
        ptr[r + 1] += ptr[r];
    }
    let mut fill = ptr.clone();
    let mut jrow = vec![(0usize, 0.0f64); ptr[nr]];
    for &k in &l.vars {
        for p in s.col_ptr[k]..s.col_ptr[k + 1] {
            if l.slope[p] > 0.0 {
                let r = l.obj_row[s.col_pt[p] as usize];
                jrow[fill[r]] = (l.col_of[k], l.slope[p]);
                fill[r] += 1;
            }
        }
    }
    for (r, &j) in l.rows.iter().enumerate() {
        let res = dep[j] - s.dd[j];
        qp.c0 += res * res;
        let row = &jrow[ptr[r]..ptr[r + 1]];
        for (a, &(ca, va)) in row.iter().enumerate() {
            qp.q[ca] += 2.0 * res * va;
            for &(cb, vb) in &row[..a] {
                qp.p[ca * md + cb] += 2.0 * va * vb;
                qp.p[cb * md + ca] += 2.0 * va * vb;
            }
            qp.p[ca * md + ca] += 2.0 * va * va;
        }
    }
    for (col, &k) in l.vars.iter().enumerate() {
        qp.p[col * md + col] += 2.0 * MU;
        qp.up[col] = l.up[k];
        qp.dn[col] = l.dn[k];
    }
    let mut q = 0usize;
    for &j in &l.cons_rows {
        let mut constant = 0.0;
        for p in s.row_ptr[j]..s.row_ptr[j + 1] {
            let k = s.row_var[p] as usize;
            let g = s.row_g[p];
            if s.term_c(e[k] - l.dn[k], g) > 0.0 {
                constant += s.term_c(e[k], g);
                qp.cap_entry(l.col_of[k], s.constraint.slope(s.dt, g));
            }
        }
        while q < l.lifted.len() && l.lifted[q].0 == j {
            let (_, k, g) = l.lifted[q];
            qp.lift(
                l.col_of[k],
                s.constraint.slope(s.dt, g),
                s.constraint.linear_depth(e[k] * s.dt, g),
            );
            q += 1;
        }
        qp.close_cap(cap_target(s, cdep, j) - constant);
    }
    qp
}

/// A capped row's target: a hair inside the cap (solver tolerance), never below the
/// current depth, so that d = 0 stays feasible.
fn cap_target(s: &Setup, cdep: &[f64], j: usize) -> f64 {
    (s.cap[j] - CAP_MARGIN * s.cap[j].max(1.0)).max(cdep[j])
}

/// The trust-region sub-problem at `e` (nominal depths `dep`, constraint-model depths
/// `cdep`) with radius `delta`, solved by Clarabel.
pub(super) fn qp_step(
    s: &Setup,
    e: &[f64],
    dep: &[f64],
    cdep: &[f64],
    delta: f64,
) -> Result<Step, Stall> {
    let layout = Layout::new(s, e, delta)?;
    let dense = DENSE_QP && layout.vars.len() <= MAX_DENSE_STEPS;
    let x = match dense
        .then(|| ipm::solve(&dense_qp(s, e, dep, cdep, &layout)))
        .flatten()
    {
        Some(x) => x,
        None => {
            let cons = Constraints::assemble(s, e, dep, cdep, &layout);
            solve(&layout, cons)?
        }
    };
    let mut d = vec![0.0; s.nvar()];
    for (c, &k) in layout.vars.iter().enumerate() {
        d[k] = x[c].clamp(-layout.dn[k], layout.up[k]);
    }
    Ok(Step {
        d,
        slope: layout.slope,
    })
}

/// Solves the QP; any finite primal point will do as a candidate step (it is repaired and
/// then judged on the true model), only infeasibility certificates and NaNs are refused.
fn solve(l: &Layout, c: Constraints) -> Result<Vec<f64>, Stall> {
    let md = l.vars.len();
    let nt = l.lifted.len();
    let nx = md + nt + l.rows.len();
    let nrow = c.rows();
    let a = CscMatrix::new_from_triplets(nrow, nx, c.ci, c.cj, c.cv);
    let pdiag: Vec<f64> = (0..nx)
        .map(|col| {
            if col < md {
                2.0 * MU
            } else if col < md + nt {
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
        SupportedConeT::ZeroConeT(c.nzero),
        SupportedConeT::NonnegativeConeT(nrow - c.nzero),
    ];
    // No iterative refinement: every step is repaired and judged on the true model anyway,
    // and refinement's extra triangular solves cost a large share of a round's time
    // without changing the plans' quality.
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .max_iter(QP_MAX_ITER)
        .iterative_refinement_enable(false)
        .build()
        .map_err(|_| Stall::Solver)?;
    let mut solver =
        DefaultSolver::new(&pmat, &qv, &a, &c.b, &cones, settings).map_err(|_| Stall::Solver)?;
    solver.solve();
    let certificate = matches!(
        solver.solution.status,
        SolverStatus::PrimalInfeasible
            | SolverStatus::DualInfeasible
            | SolverStatus::AlmostPrimalInfeasible
            | SolverStatus::AlmostDualInfeasible
            | SolverStatus::Unsolved
    );
    let x = std::mem::take(&mut solver.solution.x);
    if certificate || x.iter().any(|v| !v.is_finite()) {
        return Err(Stall::Solver);
    }
    Ok(x)
}

#[cfg(test)]
mod tests {
    use super::super::params::{NlpParams, Settings};
    use super::super::setup::setup;
    use super::*;

    /// The sub-problem's objective (residuals and damping) at step `x` of the QP's columns.
    fn model(qp: &Qp, x: &[f64]) -> f64 {
        let md = qp.md;
        let mut f = qp.c0;
        for i in 0..md {
            f += qp.q[i] * x[i];
            for j in 0..md {
                f += 0.5 * x[i] * qp.p[i * md + j] * x[j];
            }
        }
        f
    }

    /// On two-cut's first round, at spread-out iterates and radii, the dense interior point
    /// reaches Clarabel's optimum of the same sub-problem.
    #[test]
    fn the_dense_interior_point_matches_clarabel_on_real_sub_problems() {
        let p = crate::scenario::problem("two-cut")
            .unwrap()
            .validate()
            .unwrap();
        let state = p.initial_surface();
        let s = setup(&p, &state, &Settings::new(&NlpParams::default(), 2.0, 0.0));
        for (i, delta) in [0.02, 0.1, 0.25, 1.0].into_iter().enumerate() {
            let e0: Vec<f64> = (0..s.nvar())
                .map(|k| ((k + 3 * i) as f64 * 0.37).sin().abs() * s.emax)
                .collect();
            let (e, cdep) = s.feasible_start(e0);
            let dep = s.depth(&e);
            let Ok(layout) = Layout::new(&s, &e, delta * s.emax) else {
                continue;
            };
            let qp = dense_qp(&s, &e, &dep, &cdep, &layout);
            let x = ipm::solve(&qp).expect("the interior point converges");
            let cons = Constraints::assemble(&s, &e, &dep, &cdep, &layout);
            let y = solve(&layout, cons).ok().expect("Clarabel solves it");
            let (fx, fy) = (model(&qp, &x), model(&qp, &y[..qp.md]));
            assert!(
                (fx - fy).abs() <= 1e-6 * fy.abs().max(1.0),
                "radius {delta}: ipm {fx} clarabel {fy}"
            );
        }
    }
}
