//! A dense primal-dual interior-point method for the trust-region sub-problems, built on
//! their structure.
//!
//! A 2-D round's sub-problem has some tens of steps d, some hundreds of lifted pair terms
//! t and a few tens of capped rows. Clarabel solves it as a general sparse cone program
//! (residual variables included), with a sparse LDL^T of the whole KKT system at every
//! iteration: 99 % of a round's time. Here the residuals are folded into the Hessian
//! `P = 2 (J^T J + mu I)`, and each lifted term, which only meets its own step and its
//! own capped row, is eliminated in closed form: a capped row's terms form a diagonal
//! plus rank-one block (Sherman-Morrison), and what is left is one Cholesky factorisation
//! of an md x md matrix (inside its envelope: banded by the crater's reach in 2-D) per
//! Newton step, with Mehrotra's predictor-corrector. The caller falls back to Clarabel
//! when this does not converge.
//!
//! Problem:
//! ```text
//! min 1/2 d^T P d + q^T d + c0
//! s.t. -dn <= d <= up,  t_q >= 0,  t_q >= a_q d_{k_q} + b_q,  c_j . d + sum_{q in j} t_q <= h_j
//! ```
//! Rows in the order: up, dn, t >= 0, lifted, capped.

/// Interior-point iterations before giving up (the caller falls back to Clarabel).
const MAX_ITER: usize = 100;
/// Stopping tolerances, as Clarabel's defaults: duality gap (absolute, or relative to the
/// objective), and primal and dual residuals relative to the data.
const TOL_GAP: f64 = 1e-8;
const TOL_FEAS: f64 = 1e-8;
/// Fraction of the way to the boundary a step may go.
const STEP_FRACTION: f64 = 0.99;
/// A Cholesky pivot at or below this counts as a failure (the caller falls back).
const PIVOT_FLOOR: f64 = 1e-300;

/// The sub-problem in the form above.
pub(super) struct Qp {
    /// Steps.
    pub md: usize,
    /// Hessian of the steps, dense md x md, row-major, symmetric.
    pub p: Vec<f64>,
    pub q: Vec<f64>,
    /// Constant of the objective (only for the relative gap).
    pub c0: f64,
    /// Step box.
    pub up: Vec<f64>,
    pub dn: Vec<f64>,
    /// Lifted terms: t_q >= a_q d_{k_q} + b_q.
    lift_k: Vec<usize>,
    lift_a: Vec<f64>,
    lift_b: Vec<f64>,
    /// Capped row j: steps `cap_ptr[j]..cap_ptr[j+1]` of `cap_col` / `cap_val`, lifted
    /// terms `t_ptr[j]..t_ptr[j+1]`, right-hand side `cap_h[j]`.
    cap_ptr: Vec<usize>,
    cap_col: Vec<usize>,
    cap_val: Vec<f64>,
    t_ptr: Vec<usize>,
    cap_h: Vec<f64>,
}

impl Qp {
    /// md steps, zero objective, no bounds beyond `up` = `dn` = 0 (set them), no rows.
    pub fn new(md: usize) -> Qp {
        Qp {
            md,
            p: vec![0.0; md * md],
            q: vec![0.0; md],
            c0: 0.0,
            up: vec![0.0; md],
            dn: vec![0.0; md],
            lift_k: Vec::new(),
            lift_a: Vec::new(),
            lift_b: Vec::new(),
            cap_ptr: vec![0],
            cap_col: Vec::new(),
            cap_val: Vec::new(),
            t_ptr: vec![0],
            cap_h: Vec::new(),
        }
    }

    /// A lifted term `t >= a d_k + b` of the capped row being built.
    pub fn lift(&mut self, k: usize, a: f64, b: f64) {
        self.lift_k.push(k);
        self.lift_a.push(a);
        self.lift_b.push(b);
    }

    /// A step's coefficient in the capped row being built.
    pub fn cap_entry(&mut self, k: usize, v: f64) {
        self.cap_col.push(k);
        self.cap_val.push(v);
    }

    /// Closes the capped row being built (its steps and the lifted terms since the last
    /// row) with right-hand side `h`.
    pub fn close_cap(&mut self, h: f64) {
        self.cap_ptr.push(self.cap_col.len());
        self.t_ptr.push(self.lift_k.len());
        self.cap_h.push(h);
    }

    fn nt(&self) -> usize {
        self.lift_k.len()
    }

    fn ncap(&self) -> usize {
        self.cap_h.len()
    }

    /// Variables (steps, then lifted terms).
    fn n(&self) -> usize {
        self.md + self.nt()
    }

    fn rows(&self) -> usize {
        2 * self.md + 2 * self.nt() + self.ncap()
    }

    /// Right-hand sides of every row.
    fn h(&self) -> Vec<f64> {
        let mut h = Vec::with_capacity(self.rows());
        h.extend_from_slice(&self.up);
        h.extend_from_slice(&self.dn);
        h.extend(std::iter::repeat_n(0.0, self.nt()));
        h.extend(self.lift_b.iter().map(|b| -b));
        h.extend_from_slice(&self.cap_h);
        h
    }

    /// y = G x.
    fn g_mul(&self, x: &[f64], y: &mut [f64]) {
        let (md, nt) = (self.md, self.nt());
        let (d, t) = x.split_at(md);
        for i in 0..md {
            y[i] = d[i];
            y[md + i] = -d[i];
        }
        let o = 2 * md;
        for qi in 0..nt {
            y[o + qi] = -t[qi];
            y[o + nt + qi] = self.lift_a[qi] * d[self.lift_k[qi]] - t[qi];
        }
        let o = 2 * md + 2 * nt;
        for j in 0..self.ncap() {
            let mut acc = 0.0;
            for p in self.cap_ptr[j]..self.cap_ptr[j + 1] {
                acc += self.cap_val[p] * d[self.cap_col[p]];
            }
            acc += t[self.t_ptr[j]..self.t_ptr[j + 1]].iter().sum::<f64>();
            y[o + j] = acc;
        }
    }

    /// y += G^T z.
    fn gt_mul_add(&self, z: &[f64], y: &mut [f64]) {
        let (md, nt) = (self.md, self.nt());
        let (d, t) = y.split_at_mut(md);
        for i in 0..md {
            d[i] += z[i] - z[md + i];
        }
        let o = 2 * md;
        for qi in 0..nt {
            let zl = z[o + nt + qi];
            t[qi] -= z[o + qi] + zl;
            d[self.lift_k[qi]] += self.lift_a[qi] * zl;
        }
        let o = 2 * md + 2 * nt;
        for j in 0..self.ncap() {
            let zj = z[o + j];
            for p in self.cap_ptr[j]..self.cap_ptr[j + 1] {
                d[self.cap_col[p]] += self.cap_val[p] * zj;
            }
            for tq in &mut t[self.t_ptr[j]..self.t_ptr[j + 1]] {
                *tq += zj;
            }
        }
    }

    /// y = P d (the steps' Hessian; the lifted terms have none).
    fn p_mul(&self, x: &[f64], y: &mut [f64]) {
        let md = self.md;
        for (i, yi) in y.iter_mut().enumerate() {
            *yi = if i < md {
                let row = &self.p[i * md..(i + 1) * md];
                row.iter().zip(&x[..md]).map(|(a, b)| a * b).sum()
            } else {
                0.0
            };
        }
    }

    /// First column of every row of the reduced matrix's lower triangle (its envelope;
    /// the Cholesky factor stays inside it).
    fn envelope(&self) -> Vec<usize> {
        let md = self.md;
        let mut first: Vec<usize> = (0..md).collect();
        for (i, f) in first.iter_mut().enumerate() {
            if let Some(j) = self.p[i * md..i * md + i].iter().position(|&v| v != 0.0) {
                *f = j;
            }
        }
        for j in 0..self.ncap() {
            let cols = self.cap_col[self.cap_ptr[j]..self.cap_ptr[j + 1]]
                .iter()
                .chain(&self.lift_k[self.t_ptr[j]..self.t_ptr[j + 1]]);
            if let Some(lo) = cols.clone().min().copied() {
                for &c in cols {
                    first[c] = first[c].min(lo);
                }
            }
        }
        first
    }
}

/// The Newton system `(P + G^T W G) dx = r` for one scaling W, with the lifted terms
/// eliminated: the factor of the reduced md x md matrix and what the elimination needs.
struct Kkt {
    md: usize,
    first: Vec<usize>,
    /// Cholesky factor of the reduced matrix (lower triangle, inside the envelope).
    l: Vec<f64>,
    /// Per lifted term: diagonal of its block, delta = w0 + w_lift.
    delta: Vec<f64>,
    /// Per lifted term: its lifted row's weight.
    wl: Vec<f64>,
    /// Per capped row: its weight w and gamma = w / (1 + w sum 1/delta).
    wc: Vec<f64>,
    gamma: Vec<f64>,
    /// Sparse vector of a capped row in the reduced matrix (work space).
    chat: Vec<(usize, f64)>,
}

impl Kkt {
    fn new(qp: &Qp) -> Kkt {
        Kkt {
            md: qp.md,
            first: qp.envelope(),
            l: vec![0.0; qp.md * qp.md],
            delta: vec![0.0; qp.nt()],
            wl: vec![0.0; qp.nt()],
            wc: vec![0.0; qp.ncap()],
            gamma: vec![0.0; qp.ncap()],
            chat: Vec::new(),
        }
    }

    /// Builds and factors the reduced matrix (the lifted terms minimised out of the
    /// quadratic form); false when a pivot fails:
    /// ```text
    /// P + diag(w_up + w_dn) + sum_q (w0 w_lift / delta) a^2 e_k e_k^T + sum_j gamma_j chat_j chat_j^T
    /// chat_j = c_j + sum_q (w_lift / delta) a_q e_{k_q}
    /// ```
    fn factor(&mut self, qp: &Qp, w: &[f64]) -> bool {
        let (md, nt) = (qp.md, qp.nt());
        let l = &mut self.l;
        l.copy_from_slice(&qp.p);
        for i in 0..md {
            l[i * md + i] += w[i] + w[md + i];
        }
        let o = 2 * md;
        for qi in 0..nt {
            let (w0, wl) = (w[o + qi], w[o + nt + qi]);
            let delta = w0 + wl;
            self.delta[qi] = delta;
            self.wl[qi] = wl;
            let k = qp.lift_k[qi];
            let a = qp.lift_a[qi];
            l[k * md + k] += w0 * wl / delta * a * a;
        }
        let o = 2 * md + 2 * nt;
        for j in 0..qp.ncap() {
            let wj = w[o + j];
            let tr = qp.t_ptr[j]..qp.t_ptr[j + 1];
            let sigma: f64 = self.delta[tr.clone()].iter().map(|d| 1.0 / d).sum();
            let gamma = wj / (1.0 + wj * sigma);
            self.wc[j] = wj;
            self.gamma[j] = gamma;
            self.chat.clear();
            for p in qp.cap_ptr[j]..qp.cap_ptr[j + 1] {
                self.chat.push((qp.cap_col[p], qp.cap_val[p]));
            }
            for qi in tr {
                self.chat
                    .push((qp.lift_k[qi], self.wl[qi] / self.delta[qi] * qp.lift_a[qi]));
            }
            for (x, &(ca, va)) in self.chat.iter().enumerate() {
                let ga = gamma * va;
                for &(cb, vb) in &self.chat[..=x] {
                    let (hi, lo) = if ca >= cb { (ca, cb) } else { (cb, ca) };
                    l[hi * md + lo] += ga * vb;
                }
            }
        }
        cholesky(l, md, &self.first)
    }

    /// y = M_tt^{-1} r per capped row's block `D + w 1 1^T` (Sherman-Morrison), in place.
    fn block_solve(&self, qp: &Qp, r: &mut [f64]) {
        for j in 0..qp.ncap() {
            let tr = qp.t_ptr[j]..qp.t_ptr[j + 1];
            let s: f64 = r[tr.clone()]
                .iter()
                .zip(&self.delta[tr.clone()])
                .map(|(a, d)| a / d)
                .sum();
            let g = self.gamma[j] * s;
            for (rq, d) in r[tr.clone()].iter_mut().zip(&self.delta[tr]) {
                *rq = (*rq - g) / d;
            }
        }
    }

    /// Solves `(P + G^T W G) x = r` for x = (d, t), in place.
    fn solve(&self, qp: &Qp, x: &mut [f64]) {
        let md = self.md;
        let (d, t) = x.split_at_mut(md);
        // y = M_tt^{-1} r_t; r_d -= M_dt y.
        let mut y = t.to_vec();
        self.block_solve(qp, &mut y);
        for qi in 0..qp.nt() {
            d[qp.lift_k[qi]] += self.wl[qi] * qp.lift_a[qi] * y[qi];
        }
        for j in 0..qp.ncap() {
            let sy: f64 = y[qp.t_ptr[j]..qp.t_ptr[j + 1]].iter().sum();
            let f = self.wc[j] * sy;
            for p in qp.cap_ptr[j]..qp.cap_ptr[j + 1] {
                d[qp.cap_col[p]] -= qp.cap_val[p] * f;
            }
        }
        chol_solve(&self.l, md, &self.first, d);
        // t = M_tt^{-1} (r_t - M_td d).
        for qi in 0..qp.nt() {
            t[qi] += self.wl[qi] * qp.lift_a[qi] * d[qp.lift_k[qi]];
        }
        for j in 0..qp.ncap() {
            let mut cd = 0.0;
            for p in qp.cap_ptr[j]..qp.cap_ptr[j + 1] {
                cd += qp.cap_val[p] * d[qp.cap_col[p]];
            }
            let f = self.wc[j] * cd;
            for tq in &mut t[qp.t_ptr[j]..qp.t_ptr[j + 1]] {
                *tq -= f;
            }
        }
        self.block_solve(qp, t);
    }
}

/// In-place Cholesky factor (lower triangle, within the envelope `first`) of a symmetric
/// positive definite matrix; false when a pivot is not positive.
fn cholesky(m: &mut [f64], n: usize, first: &[usize]) -> bool {
    for j in 0..n {
        let fj = first[j];
        let (head, tail) = m.split_at_mut(j * n);
        let rowj = &mut tail[..n];
        // Row j of L: l_jk = (m_jk - sum_{i<k} l_ji l_ki) / l_kk for k < j.
        for k in fj..j {
            let lo = fj.max(first[k]);
            let rowk = &head[k * n..k * n + k + 1];
            let s: f64 = rowj[lo..k]
                .iter()
                .zip(&rowk[lo..k])
                .map(|(a, b)| a * b)
                .sum();
            rowj[k] = (rowj[k] - s) / rowk[k];
        }
        let s: f64 = rowj[fj..j].iter().map(|a| a * a).sum();
        let d = rowj[j] - s;
        // Also refuses NaN.
        if d.is_nan() || d <= PIVOT_FLOOR {
            return false;
        }
        rowj[j] = d.sqrt();
    }
    true
}

/// Solves L L^T x = b in place with the factor of [`cholesky`].
fn chol_solve(l: &[f64], n: usize, first: &[usize], b: &mut [f64]) {
    for i in 0..n {
        let f = first[i];
        let row = &l[i * n + f..i * n + i];
        let s: f64 = row.iter().zip(&b[f..i]).map(|(a, c)| a * c).sum();
        b[i] = (b[i] - s) / l[i * n + i];
    }
    for i in (0..n).rev() {
        b[i] /= l[i * n + i];
        let bi = b[i];
        let f = first[i];
        for (bk, lk) in b[f..i].iter_mut().zip(&l[i * n + f..i * n + i]) {
            *bk -= lk * bi;
        }
    }
}

/// Largest step in [0, 1] keeping `v + a dv >= 0`. Four running minima, without a
/// branch: one minimum through a division and a branch per row was a chain the core could
/// not overlap (a tenth of a 2-D round). A minimum is the same in any order (up to the
/// sign of a zero, which needs a `-0.0` or negative `v`: the slacks and duals stay
/// positive), so the steps are those of the single loop.
fn max_step(v: &[f64], dv: &[f64]) -> f64 {
    debug_assert_eq!(v.len(), dv.len());
    const LANES: usize = 4;
    let ratio = |vi: f64, di: f64| if di < 0.0 { -vi / di } else { f64::INFINITY };
    let mut acc = [1.0f64; LANES];
    let (mut vc, mut dc) = (v.chunks_exact(LANES), dv.chunks_exact(LANES));
    for (v4, d4) in (&mut vc).zip(&mut dc) {
        for l in 0..LANES {
            acc[l] = acc[l].min(ratio(v4[l], d4[l]));
        }
    }
    let mut a = acc[0].min(acc[1]).min(acc[2].min(acc[3]));
    for (&vi, &di) in vc.remainder().iter().zip(dc.remainder()) {
        a = a.min(ratio(vi, di));
    }
    a
}

fn norm_inf(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Vectors of one Newton direction (reused across iterations).
struct Direction {
    u: Vec<f64>,
    dx: Vec<f64>,
    gdx: Vec<f64>,
    ds: Vec<f64>,
    dz: Vec<f64>,
}

impl Direction {
    fn new(n: usize, m: usize) -> Direction {
        Direction {
            u: vec![0.0; m],
            dx: vec![0.0; n],
            gdx: vec![0.0; m],
            ds: vec![0.0; m],
            dz: vec![0.0; m],
        }
    }

    /// Newton direction for complementarity target `rc` (`Z ds + S dz = rc`) at (s, z)
    /// with residuals rp = G x + s - h, rd = P x + q + G^T z.
    fn compute(&mut self, qp: &Qp, kkt: &Kkt, (s, z): (&[f64], &[f64]), it: &Residuals) {
        for i in 0..s.len() {
            // -u, u = (rc + Z rp) / s.
            self.u[i] = -(it.rc[i] + z[i] * it.rp[i]) / s[i];
        }
        for (dx, rd) in self.dx.iter_mut().zip(&it.rd) {
            *dx = -rd;
        }
        qp.gt_mul_add(&self.u, &mut self.dx);
        kkt.solve(qp, &mut self.dx);
        qp.g_mul(&self.dx, &mut self.gdx);
        for i in 0..s.len() {
            self.ds[i] = -it.rp[i] - self.gdx[i];
            self.dz[i] = (z[i] * self.gdx[i]) / s[i] - self.u[i];
        }
    }

    /// Largest step in [0, 1] keeping s and z nonnegative.
    fn max_step(&self, s: &[f64], z: &[f64]) -> f64 {
        max_step(s, &self.ds).min(max_step(z, &self.dz))
    }
}

/// Residuals and the complementarity target of one iteration.
struct Residuals {
    rp: Vec<f64>,
    rd: Vec<f64>,
    rc: Vec<f64>,
}

/// Solves the QP: the steps d, or None when it does not converge within the iteration
/// budget or a factorisation fails (numerics), so that the caller can fall back.
pub(super) fn solve(qp: &Qp) -> Option<Vec<f64>> {
    let (n, m, md) = (qp.n(), qp.rows(), qp.md);
    if md == 0 || *qp.t_ptr.last()? != qp.nt() {
        return None;
    }
    let h = qp.h();
    let mut kkt = Kkt::new(qp);
    // Start (as CVXOPT's coneqp): the least-squares point of the KKT system with unit
    // scaling, slacks and duals shifted into the interior.
    let mut w = vec![1.0; m];
    if !kkt.factor(qp, &w) {
        return None;
    }
    let mut x = vec![0.0; n];
    for (xi, qi) in x.iter_mut().zip(&qp.q) {
        *xi = -qi;
    }
    qp.gt_mul_add(&h, &mut x);
    kkt.solve(qp, &mut x);
    let mut gx = vec![0.0; m];
    qp.g_mul(&x, &mut gx);
    let mut s: Vec<f64> = (0..m).map(|i| h[i] - gx[i]).collect();
    let mut z: Vec<f64> = s.iter().map(|v| -v).collect();
    for v in [&mut s, &mut z] {
        let worst = v.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(-b));
        if worst >= 0.0 {
            v.iter_mut().for_each(|e| *e += 1.0 + worst);
        }
    }
    let h_scale = 1.0f64.max(norm_inf(&h));
    let q_scale = 1.0f64.max(norm_inf(&qp.q));
    let mut px = vec![0.0; n];
    let mut res = Residuals {
        rp: vec![0.0; m],
        rd: vec![0.0; n],
        rc: vec![0.0; m],
    };
    let mut aff = Direction::new(n, m);
    let mut dir = Direction::new(n, m);
    for _ in 0..MAX_ITER {
        qp.g_mul(&x, &mut gx);
        qp.p_mul(&x, &mut px);
        for i in 0..m {
            res.rp[i] = gx[i] + s[i] - h[i];
        }
        res.rd.copy_from_slice(&px);
        for (r, qi) in res.rd.iter_mut().zip(&qp.q) {
            *r += qi;
        }
        qp.gt_mul_add(&z, &mut res.rd);
        let gap = dot(&s, &z);
        let pobj = 0.5 * dot(&x, &px) + dot(&qp.q, &x[..md]) + qp.c0;
        let dobj = pobj + dot(&z, &res.rp) - gap;
        let gap_ok = gap <= TOL_GAP || gap <= TOL_GAP * pobj.abs().min(dobj.abs()).max(1e-300);
        if gap_ok
            && norm_inf(&res.rp) <= TOL_FEAS * h_scale
            && norm_inf(&res.rd) <= TOL_FEAS * q_scale
        {
            x.truncate(md);
            return Some(x);
        }
        let mu = gap / m as f64;
        for i in 0..m {
            w[i] = z[i] / s[i];
        }
        if !kkt.factor(qp, &w) {
            return None;
        }
        // Predictor (affine scaling).
        for i in 0..m {
            res.rc[i] = -s[i] * z[i];
        }
        aff.compute(qp, &kkt, (&s, &z), &res);
        let a_aff = aff.max_step(&s, &z);
        let mu_aff = (0..m)
            .map(|i| (s[i] + a_aff * aff.ds[i]) * (z[i] + a_aff * aff.dz[i]))
            .sum::<f64>()
            / m as f64;
        let sigma = (mu_aff / mu).clamp(0.0, 1.0).powi(3);
        // Corrector: centring plus Mehrotra's second-order term.
        for i in 0..m {
            res.rc[i] = -s[i] * z[i] + sigma * mu - aff.ds[i] * aff.dz[i];
        }
        dir.compute(qp, &kkt, (&s, &z), &res);
        let a = (STEP_FRACTION * dir.max_step(&s, &z)).min(1.0);
        for (xi, dxi) in x.iter_mut().zip(&dir.dx) {
            *xi += a * dxi;
        }
        for i in 0..m {
            s[i] += a * dir.ds[i];
            z[i] += a * dir.dz[i];
        }
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
    }
    None
}

#[cfg(test)]
mod tests;
