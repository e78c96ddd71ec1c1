//! Online identification of the tissue (docs/model.md 5.5): every executed cut that
//! clearly ablated a point gives one linear equation in theta = (1/beta, phi/beta).
//!
//! Where a cut ablates, a point moves along the beam by depth = theta1 a - theta2, with
//! a = E dt g(d) the energy the beam delivers at the point's distance d from its axis. The
//! sensor measures heights, so a row is the measured height change against
//! e_z (a, -1), with e_z the beam direction's z component (negative: cuts go down). Only points
//! that every tissue in the current box would cut give rows: near the crater's rim the depth
//! is clipped at 0 and the relation is no longer linear. A point that some tissues of the
//! box cut and others do not is censored: where a cut gave no row, its censored points update
//! the posterior by assumed density filtering instead ([`Estimator::observe_censored`]) and
//! bound phi from below, so that a cut that removes nothing still teaches the estimator
//! where phi lies.
//!
//! The estimator keeps sufficient statistics (sums of h h^T, h y, y^2), not a running
//! covariance, so that the noise level can be re-estimated from the residuals at any time and
//! the posterior recomputed exactly; the state is a few numbers and serialises with a
//! session. The prior is Gaussian in theta, centred on the nominal tissue, with one standard
//! deviation spanning the prior box beta, phi in [(1 - u), (1 + u)] x nominal.

use serde::{Deserialize, Serialize};

use crate::model::beam::CutKernel;
use crate::model::{Cut, Laser, Surface, Tissue};

/// Credible boxes are this many posterior standard deviations wide on each side.
pub const BOX_SDS: f64 = 3.0;
/// Measurement sd assumed until enough rows exist to estimate it, mm.
pub const DEFAULT_NOISE_SD: f64 = 0.01;
/// The noise sd is never taken below this, mm: it stands for the model's own error (a
/// height map interpolates points that angled cuts moved sideways) and keeps a noiseless
/// sensor from making the information matrix infinite.
pub const MIN_NOISE_SD: f64 = 1e-5;
/// Rows needed before the noise sd is estimated from residuals (when the sensor's is unknown).
const MIN_ROWS_FOR_NOISE: usize = 8;
/// A row is used only when every tissue in the box cuts the point at least this deep, mm.
const MIN_DEPTH: f64 = 1e-6;

/// A closed range of a tissue parameter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Range {
    pub lo: f64,
    pub hi: f64,
}

/// The box of tissues the controller considers possible.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TissueBox {
    pub beta: Range,
    pub phi: Range,
}

impl TissueBox {
    /// beta and phi within (1 -+ u) of `nominal`.
    pub fn around(nominal: Tissue, u: f64) -> TissueBox {
        TissueBox {
            beta: Range {
                lo: nominal.beta * (1.0 - u),
                hi: nominal.beta * (1.0 + u),
            },
            phi: Range {
                lo: nominal.phi * (1.0 - u),
                hi: nominal.phi * (1.0 + u),
            },
        }
    }

    /// The tissue that cuts deepest: depth grows as beta and phi shrink.
    pub fn deepest(&self) -> Tissue {
        Tissue {
            beta: self.beta.lo,
            phi: self.phi.lo,
        }
    }

    /// The tissue that cuts least.
    pub fn shallowest(&self) -> Tissue {
        Tissue {
            beta: self.beta.hi,
            phi: self.phi.hi,
        }
    }

    pub fn contains(&self, t: Tissue) -> bool {
        (self.beta.lo..=self.beta.hi).contains(&t.beta)
            && (self.phi.lo..=self.phi.hi).contains(&t.phi)
    }
}

/// The estimate after the rows seen so far.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub beta: f64,
    pub phi: f64,
    pub beta_sd: f64,
    pub phi_sd: f64,
    /// The credible box (BOX_SDS sd each side), never wider than the prior box.
    pub bounds: TissueBox,
    /// Measurement sd used, mm (the sensor's when known, else estimated from residuals).
    pub noise_sd: f64,
    /// Regression rows used so far.
    pub rows: usize,
}

impl Estimate {
    pub fn tissue(&self) -> Tissue {
        Tissue {
            beta: self.beta,
            phi: self.phi,
        }
    }

    /// The estimate a decision plans with: the mean moved into the credible box. The mean
    /// leaves the box when a censored observation moved it past the prior box (a cut fired
    /// near threshold that removed nothing says only "phi is higher", and the Gaussian's
    /// mean then lies far past the cut's energy); planning with it would ask for cuts the
    /// box's deepest tissue cannot take safely, while the box's edge fires a cut just
    /// stronger than the one that removed nothing.
    pub fn in_box(&self) -> Estimate {
        Estimate {
            beta: self.beta.clamp(self.bounds.beta.lo, self.bounds.beta.hi),
            phi: self.phi.clamp(self.bounds.phi.lo, self.bounds.phi.hi),
            ..*self
        }
    }
}

/// The tissue estimate after one executed cut.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EstimateAt {
    /// Cuts executed when the estimate was made.
    pub cuts: usize,
    pub beta: f64,
    pub phi: f64,
    pub beta_sd: f64,
    pub phi_sd: f64,
}

impl EstimateAt {
    pub fn of(cuts: usize, e: &Estimate) -> EstimateAt {
        EstimateAt {
            cuts,
            beta: e.beta,
            phi: e.phi,
            beta_sd: e.beta_sd,
            phi_sd: e.phi_sd,
        }
    }
}

/// The estimate as a session step reports it: the tissue estimate a decision planned with
/// and the credible box it kept the cut safe for (`box: {beta: [lo, hi], phi: [lo, hi]}`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EstimateReport {
    pub beta: f64,
    pub phi: f64,
    pub beta_sd: f64,
    pub phi_sd: f64,
    #[serde(rename = "box")]
    pub bounds: BoxReport,
}

/// A [`TissueBox`] as `[lo, hi]` pairs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxReport {
    pub beta: [f64; 2],
    pub phi: [f64; 2],
}

impl From<&Estimate> for EstimateReport {
    fn from(e: &Estimate) -> EstimateReport {
        EstimateReport {
            beta: e.beta,
            phi: e.phi,
            beta_sd: e.beta_sd,
            phi_sd: e.phi_sd,
            bounds: BoxReport {
                beta: [e.bounds.beta.lo, e.bounds.beta.hi],
                phi: [e.bounds.phi.lo, e.bounds.phi.hi],
            },
        }
    }
}

/// What a feedback result reports of the identification: the final estimate and its history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identification {
    pub beta: f64,
    pub phi: f64,
    pub beta_sd: f64,
    pub phi_sd: f64,
    /// The credible box the last decision planned against.
    pub bounds: TissueBox,
    pub history: Vec<EstimateAt>,
}

/// Recursive least squares on theta with a Gaussian prior, as sufficient statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimator {
    /// Prior mean of theta = (1/beta, phi/beta).
    prior_mean: [f64; 2],
    /// Prior sd of theta.
    prior_sd: [f64; 2],
    /// The prior box in tissue space; credible boxes are clipped to it.
    prior_box: TissueBox,
    /// The sensor's noise sd when known, mm.
    sensor_sd: Option<f64>,
    /// Sums over rows of h h^T (row-major 2 x 2), h y, y^2, and the row count.
    hh: [f64; 4],
    hy: [f64; 2],
    yy: f64,
    rows: usize,
    /// Heights of the last raw measurement, in grid order (empty before the first). The
    /// next cut's rows difference against it, not against the belief: the belief was
    /// predicted with the estimate itself, so its errors correlate with the estimate's and
    /// rows made from it make the posterior overconfident.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    last_z: Vec<f64>,
    /// What the censored observations taught ([`Estimator::observe_censored`]), as the
    /// information (row-major 2 x 2) and information-weighted mean they add to the
    /// posterior. Unlike the rows, they are not rescaled when the noise sd is re-estimated:
    /// each was matched to the posterior of its time.
    #[serde(default)]
    site_info: [f64; 4],
    #[serde(default)]
    site_eta: [f64; 2],
    /// Hard lower bounds on phi from censored points, `[a, delta]`: a point that received
    /// energy `a` moved less than `delta` deeper than it could have by noise (3 sd), so
    /// every tissue with (a - phi) / beta > delta is ruled out: phi >= a - delta beta. The
    /// Gaussian posterior cannot hold such an edge, and without it the box's deepest
    /// tissue stays deep after cuts that removed nothing. Only bounds no other one
    /// dominates over the prior box's beta are kept.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    phi_floors: Vec<[f64; 2]>,
}

impl Estimator {
    /// A prior centred on `nominal` with beta and phi within (1 -+ u) of it; `sensor_sd` is
    /// the measurement sd when the sensor's is known.
    pub fn new(nominal: Tissue, u: f64, sensor_sd: Option<f64>) -> Estimator {
        let b = TissueBox::around(nominal, u);
        // theta1 = 1/beta spans [1/beta_hi, 1/beta_lo]; theta2 = phi/beta spans
        // [phi_lo/beta_hi, phi_hi/beta_lo]. One sd is half of each span.
        let t1 = (1.0 / b.beta.hi, 1.0 / b.beta.lo);
        let t2 = (b.phi.lo / b.beta.hi, b.phi.hi / b.beta.lo);
        Estimator {
            prior_mean: [1.0 / nominal.beta, nominal.phi / nominal.beta],
            prior_sd: [
                ((t1.1 - t1.0) / 2.0).max(f64::MIN_POSITIVE),
                ((t2.1 - t2.0) / 2.0).max(f64::MIN_POSITIVE),
            ],
            prior_box: b,
            sensor_sd: sensor_sd.map(|s| s.max(MIN_NOISE_SD)),
            hh: [0.0; 4],
            hy: [0.0; 2],
            yy: 0.0,
            rows: 0,
            last_z: Vec::new(),
            site_info: [0.0; 4],
            site_eta: [0.0; 2],
            phi_floors: Vec::new(),
        }
    }

    /// Keeps the heights of a raw measurement for the next cut's rows.
    pub fn remember(&mut self, observed: &Surface) {
        self.last_z = observed.points.iter().map(|p| p.z).collect();
    }

    /// The last raw measurement, on the points of `belief` (whose x and y are the measured
    /// ones); None before the first measurement.
    pub fn last_measured(&self, belief: &Surface) -> Option<Surface> {
        if self.last_z.len() != belief.len() || self.last_z.is_empty() {
            return None;
        }
        let mut s = belief.clone();
        for (p, z) in s.points.iter_mut().zip(&self.last_z) {
            p.z = *z;
        }
        Some(s)
    }

    /// Adds the rows of one executed cut: `before` is the surface the cut was fired on (the
    /// controller's belief), `observed` the measurement after it, point for point.
    /// `before_rel_sd` is the sd of `before`'s heights relative to the sensor's: 0 for a
    /// surface known exactly (the initial one), 1 for a raw earlier measurement; a row's
    /// variance is the sensor's times (1 + before_rel_sd^2). Returns the rows added.
    pub fn observe_cut(
        &mut self,
        before: &Surface,
        observed: &Surface,
        cut: &Cut,
        laser: &Laser,
        before_rel_sd: f64,
    ) -> usize {
        let scale = 1.0 / (1.0 + before_rel_sd * before_rel_sd).sqrt();
        let bounds = self.estimate().bounds;
        // The tissue does not enter the delivered energy nor the beam's geometry.
        let k = CutKernel::new(cut, &Tissue::default(), laser);
        let ez = k.dir.z;
        let mut added = 0;
        let mut censored = Vec::new();
        for (p, q) in before.points.iter().zip(&observed.points) {
            let a = k.delivered_at_distance(k.distance(p));
            // Shallowest tissue of the box: theta1 = 1/beta_hi, theta2 = phi_hi/beta_hi.
            let least = (a - bounds.phi.hi) / bounds.beta.hi;
            if least <= MIN_DEPTH {
                if cuts_for_some(a, &bounds) {
                    censored.push((a, scale * ez, scale * (q.z - p.z)));
                }
                continue;
            }
            self.add_row([scale * ez * a, -scale * ez], scale * (q.z - p.z));
            added += 1;
        }
        self.absorb_censored(added, &censored, bounds.beta.hi);
        added
    }

    /// After a cut's `rows`: where it gave none, each censored point `(a, c, y)` is matched
    /// to the posterior, and the one that bounds phi from below the most (at the box's
    /// `beta_hi`) is kept as a hard bound. Censored points only where the cut gave no row:
    /// then they are all the cut tells. Beside rows they add little, and their shallow
    /// depths carry the model's own error at the crater's rim: learnt from after every cut,
    /// they made identifying nonlinear feedback under noise violate the floor (1-3 points in
    /// 3 of 32 noisy sweep rows; 0 this way).
    fn absorb_censored(&mut self, rows: usize, censored: &[(f64, f64, f64)], beta_hi: f64) {
        if rows > 0 {
            return;
        }
        let sd = self.noise_sd();
        let mut best: Option<[f64; 2]> = None;
        for &(a, c, y) in censored {
            self.observe_censored(a, c, y);
            if c >= 0.0 {
                continue;
            }
            // The depth measured (y / c) plus 3 sd of its noise.
            let delta = (y / c).max(0.0) + BOX_SDS * sd / -c;
            if best.is_none_or(|[b, d]| a - delta * beta_hi > b - d * beta_hi) {
                best = Some([a, delta]);
            }
        }
        if let Some(f) = best {
            self.add_phi_floor(f);
        }
    }

    /// Keeps `f` unless a kept bound dominates it over the prior box's beta; drops the kept
    /// bounds it dominates.
    fn add_phi_floor(&mut self, f: [f64; 2]) {
        let ends = [self.prior_box.beta.lo, self.prior_box.beta.hi];
        let at = |g: [f64; 2], beta: f64| g[0] - g[1] * beta;
        let dominates = |g: [f64; 2], h: [f64; 2]| ends.iter().all(|&b| at(g, b) >= at(h, b));
        if self.phi_floors.iter().any(|&g| dominates(g, f)) {
            return;
        }
        self.phi_floors.retain(|&g| !dominates(f, g));
        self.phi_floors.push(f);
    }

    /// The highest hard lower bound on phi for tissues with beta up to `beta_hi`.
    fn phi_floor(&self, beta_hi: f64) -> f64 {
        self.phi_floors
            .iter()
            .map(|g| g[0] - g[1] * beta_hi)
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Learns from a point where some tissues of the box would have cut and others not
    /// (its delivered energy `a` lies near phi): its height change `y` (scaled, as a row's)
    /// is `c max(0, theta1 a - theta2)` plus noise, with `c` the scaled beam direction's z
    /// component. Not linear, so the posterior is updated by assumed density filtering: the
    /// Gaussian along `s = theta1 a - theta2` is replaced by the mean and variance of the
    /// exact posterior along it (a Gaussian cut by the clip at 0, in closed form), and the
    /// difference kept as a site. This is what teaches the estimator that phi is higher than
    /// planned when a cut fired near threshold removes nothing: no point then moves clearly
    /// and no row exists. Updates that would not shrink the variance are skipped.
    pub fn observe_censored(&mut self, a: f64, c: f64, y: f64) {
        let sd = self.noise_sd();
        let (m, cov) = self.posterior(sd);
        let h = [a, -1.0];
        let mu = h[0] * m[0] + h[1] * m[1];
        let v = h[0] * (cov[0] * h[0] + cov[1] * h[1]) + h[1] * (cov[2] * h[0] + cov[3] * h[1]);
        let Some((mu2, v2)) = clipped_posterior(mu, v, c, y, sd) else {
            return;
        };
        if !(v2 > 0.0 && v2 < v) {
            return;
        }
        let tau = 1.0 / v2 - 1.0 / v;
        let eta = mu2 / v2 - mu / v;
        if !(tau.is_finite() && eta.is_finite()) {
            return;
        }
        self.site_info[0] += tau * h[0] * h[0];
        self.site_info[1] += tau * h[0] * h[1];
        self.site_info[2] += tau * h[1] * h[0];
        self.site_info[3] += tau * h[1] * h[1];
        self.site_eta[0] += eta * h[0];
        self.site_eta[1] += eta * h[1];
    }

    /// [`Estimator::observe_cut`] for a batch of cuts observed once, after the last:
    /// `before` is the surface the first was fired on, `observed` the measurement after the
    /// batch. A point's height change is linear in theta when every cut of the batch either
    /// cuts it for every tissue of the box or for none, and the cuts that do are vertical
    /// (a vertical beam's reach does not depend on how deep earlier cuts took the point) or
    /// are a single cut (fired on the point where `before` has it). Such a point gives one
    /// row: the sum of the single-cut rows. A point that one cut alone reached, and whose
    /// depth under it is censored (some tissue of the box cuts it, some does not), is learnt
    /// from as by [`Estimator::observe_censored`]. Other points are left out. The point's path
    /// through the batch is followed with the current estimate, to tell which later cuts
    /// reach it. Returns the rows added.
    pub fn observe_batch(
        &mut self,
        before: &Surface,
        observed: &Surface,
        cuts: &[Cut],
        laser: &Laser,
        before_rel_sd: f64,
    ) -> usize {
        let scale = 1.0 / (1.0 + before_rel_sd * before_rel_sd).sqrt();
        let e = self.estimate();
        let bounds = e.bounds;
        let deepest = bounds.deepest();
        // Kernels of the deepest tissue: their reach is the box's widest.
        let kernels: Vec<(CutKernel, bool)> = cuts
            .iter()
            .map(|c| {
                let vertical = c.theta_x == 0.0 && c.theta_y == 0.0;
                (CutKernel::new(c, &deepest, laser), vertical)
            })
            .filter(|(k, _)| k.radius > 0.0)
            .collect();
        let mut added = 0;
        let mut censored = Vec::new();
        for (p0, q) in before.points.iter().zip(&observed.points) {
            let mut p = *p0;
            let (mut h, mut clear, mut angled) = ([0.0, 0.0], 0usize, false);
            // Cuts that may have reached the point, and the last whose depth is censored.
            let (mut reach, mut unclear) = (0usize, None);
            for (k, vertical) in &kernels {
                let d = k.distance(&p);
                if d >= k.radius {
                    continue;
                }
                let a = k.delivered_at_distance(d);
                if a <= bounds.phi.lo {
                    continue;
                }
                reach += 1;
                let least = (a - bounds.phi.hi) / bounds.beta.hi;
                if least <= MIN_DEPTH {
                    unclear = Some((a, scale * k.dir.z));
                    continue;
                }
                h[0] += k.dir.z * a;
                h[1] -= k.dir.z;
                clear += 1;
                angled |= !vertical;
                let depth = ((a - e.phi) / e.beta).max(0.0);
                p += depth * k.dir;
            }
            if let Some((a, c)) = unclear {
                // Only a point that one cut alone reached is censored in a known way.
                if reach == 1 {
                    censored.push((a, c, scale * (q.z - p0.z)));
                }
                continue;
            }
            if clear == 0 || (clear > 1 && angled) {
                continue;
            }
            self.add_row([scale * h[0], scale * h[1]], scale * (q.z - p0.z));
            added += 1;
        }
        self.absorb_censored(added, &censored, bounds.beta.hi);
        added
    }

    fn add_row(&mut self, h: [f64; 2], y: f64) {
        self.hh[0] += h[0] * h[0];
        self.hh[1] += h[0] * h[1];
        self.hh[2] += h[1] * h[0];
        self.hh[3] += h[1] * h[1];
        self.hy[0] += h[0] * y;
        self.hy[1] += h[1] * y;
        self.yy += y * y;
        self.rows += 1;
    }

    /// The posterior mean and covariance of theta for measurement sd `sd`.
    fn posterior(&self, sd: f64) -> ([f64; 2], [f64; 4]) {
        let r = 1.0 / (sd * sd);
        let p0 = [
            1.0 / (self.prior_sd[0] * self.prior_sd[0]),
            1.0 / (self.prior_sd[1] * self.prior_sd[1]),
        ];
        let si = &self.site_info;
        let info = [
            p0[0] + r * self.hh[0] + si[0],
            r * self.hh[1] + si[1],
            r * self.hh[2] + si[2],
            p0[1] + r * self.hh[3] + si[3],
        ];
        let eta = [
            p0[0] * self.prior_mean[0] + r * self.hy[0] + self.site_eta[0],
            p0[1] * self.prior_mean[1] + r * self.hy[1] + self.site_eta[1],
        ];
        let det = info[0] * info[3] - info[1] * info[2];
        let cov = [info[3] / det, -info[1] / det, -info[2] / det, info[0] / det];
        let m = [
            cov[0] * eta[0] + cov[1] * eta[1],
            cov[2] * eta[0] + cov[3] * eta[1],
        ];
        (m, cov)
    }

    /// The measurement sd: the sensor's, else the residuals' once there are enough rows.
    fn noise_sd(&self) -> f64 {
        if let Some(s) = self.sensor_sd {
            return s;
        }
        if self.rows < MIN_ROWS_FOR_NOISE {
            return DEFAULT_NOISE_SD;
        }
        // Residuals of the fit made with the default sd (the mean hardly depends on it
        // once the data dominate the prior).
        let (m, _) = self.posterior(DEFAULT_NOISE_SD);
        let fit = m[0] * self.hy[0] + m[1] * self.hy[1];
        let quad = m[0] * (self.hh[0] * m[0] + self.hh[1] * m[1])
            + m[1] * (self.hh[2] * m[0] + self.hh[3] * m[1]);
        let rss = (self.yy - 2.0 * fit + quad).max(0.0);
        (rss / (self.rows - 2) as f64).sqrt().max(MIN_NOISE_SD)
    }

    /// The posterior mean and covariance (row-major 2 x 2) of theta = (1/beta, phi/beta).
    pub fn theta(&self) -> ([f64; 2], [f64; 4]) {
        self.posterior(self.noise_sd())
    }

    /// The current estimate of beta and phi, their sds (delta method) and the credible box.
    pub fn estimate(&self) -> Estimate {
        let sd = self.noise_sd();
        let (m, c) = self.posterior(sd);
        // Keep theta physical: beta > 0 and phi >= 0.
        let t1 = m[0].max(1e-12);
        let t2 = m[1].max(0.0);
        let beta = 1.0 / t1;
        let phi = t2 / t1;
        // beta = 1/t1: d/dt1 = -1/t1^2. phi = t2/t1: gradient (-t2/t1^2, 1/t1).
        let beta_sd = (c[0].max(0.0)).sqrt() / (t1 * t1);
        let g = [-t2 / (t1 * t1), 1.0 / t1];
        let phi_var = g[0] * (c[0] * g[0] + c[1] * g[1]) + g[1] * (c[2] * g[0] + c[3] * g[1]);
        let phi_sd = phi_var.max(0.0).sqrt();
        let clip = |v: f64, s: f64, prior: Range| {
            let lo = (v - BOX_SDS * s).clamp(prior.lo, prior.hi);
            let hi = (v + BOX_SDS * s).clamp(prior.lo, prior.hi);
            Range {
                lo: lo.min(hi),
                hi: hi.max(lo),
            }
        };
        let beta_box = clip(beta, beta_sd, self.prior_box.beta);
        let mut phi_box = clip(phi, phi_sd, self.prior_box.phi);
        // The hard bounds from censored points: the mean and the box no lower (the box is
        // then never below them, even where the prior box is).
        let floor = self.phi_floor(beta_box.hi);
        phi_box.lo = phi_box.lo.max(floor);
        phi_box.hi = phi_box.hi.max(floor);
        Estimate {
            beta,
            phi: phi.max(floor),
            beta_sd,
            phi_sd,
            bounds: TissueBox {
                beta: beta_box,
                phi: phi_box,
            },
            noise_sd: sd,
            rows: self.rows,
        }
    }
}

/// Whether the box's deepest tissue cuts a point that receives energy `a` (its shallowest
/// tissue may not: then the point is censored).
fn cuts_for_some(a: f64, b: &TissueBox) -> bool {
    (a - b.phi.lo) / b.beta.lo > MIN_DEPTH
}

/// Mean and variance of s given `y = c max(0, s) + N(0, sd^2)` and the prior s ~ N(mu, v):
/// a mixture of the prior cut to s <= 0 (where y is pure noise) and the linear posterior
/// cut to s > 0, weighted by their evidence. None when the numbers degenerate.
fn clipped_posterior(mu: f64, v: f64, c: f64, y: f64, sd: f64) -> Option<(f64, f64)> {
    if !(v > 0.0 && sd > 0.0) {
        return None;
    }
    let r = sd * sd;
    // s <= 0: evidence N(y; 0, r) Phi(-mu / sqrt v).
    let sv = v.sqrt();
    let lw_lo = log_normal_pdf(y, 0.0, r) + log_ndtr(-mu / sv);
    let (m_lo, v_lo) = truncated(mu, v, false);
    // s > 0: N(s; mu, v) N(y; c s, r) = N(y; c mu, r + c^2 v) N(s; m2, v2).
    let v2 = 1.0 / (1.0 / v + c * c / r);
    let m2 = v2 * (mu / v + c * y / r);
    let lw_hi = log_normal_pdf(y, c * mu, r + c * c * v) + log_ndtr(m2 / v2.sqrt());
    let (m_hi, v_hi) = truncated(m2, v2, true);
    let top = lw_lo.max(lw_hi);
    if !top.is_finite() {
        return None;
    }
    let (w_lo, w_hi) = ((lw_lo - top).exp(), (lw_hi - top).exp());
    let (p_lo, p_hi) = (w_lo / (w_lo + w_hi), w_hi / (w_lo + w_hi));
    let mean = p_lo * m_lo + p_hi * m_hi;
    let second = p_lo * (v_lo + m_lo * m_lo) + p_hi * (v_hi + m_hi * m_hi);
    let var = second - mean * mean;
    (mean.is_finite() && var.is_finite()).then_some((mean, var.max(0.0)))
}

/// Mean and variance of N(m, v) cut to s > 0 (`above`) or s <= 0.
fn truncated(m: f64, v: f64, above: bool) -> (f64, f64) {
    let sv = v.sqrt();
    // x: the standardised distance of the mean inside the kept half-line.
    let x = if above { m / sv } else { -m / sv };
    // Inverse Mills ratio phi(x) / Phi(x), from logs so that deep tails stay finite.
    let lam = (log_normal_pdf(x, 0.0, 1.0) - log_ndtr(x)).exp();
    let shift = sv * lam;
    let var = (v * (1.0 - x * lam - lam * lam)).max(0.0);
    (if above { m + shift } else { m - shift }, var)
}

fn log_normal_pdf(x: f64, m: f64, var: f64) -> f64 {
    -0.5 * ((x - m) * (x - m) / var + (2.0 * std::f64::consts::PI * var).ln())
}

/// ln Phi(x), the standard normal cdf, accurate in the lower tail: Phi(x) = erfc(-x/sqrt 2)/2
/// with erfc in Chebyshev form t exp(-z^2 + P(t)) (fractional error under 1.2e-7).
fn log_ndtr(x: f64) -> f64 {
    let z = -x / std::f64::consts::SQRT_2;
    if z > 0.0 {
        log_erfc_pos(z) - std::f64::consts::LN_2
    } else {
        // Phi(x) = 1 - erfc(-z)/2 for x >= 0.
        (-0.5 * log_erfc_pos(-z).exp()).ln_1p()
    }
}

/// ln erfc(z) for z >= 0.
fn log_erfc_pos(z: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    t.ln() - z * z + poly
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Plant;
    use crate::model::Problem;
    use crate::scenario;

    fn two_cut() -> Problem {
        scenario::problem("two-cut").unwrap().validate().unwrap()
    }

    /// Fires `cuts` on a plant and feeds the estimator, as the feedback loop does.
    fn identify(truth: Tissue, noise: f64, seed: u64, cuts: &[Cut], sensor: bool) -> Estimator {
        let p = two_cut();
        let plant = Plant {
            tissue: truth,
            laser: p.laser.clone(),
            noise_std: noise,
            seed,
            ..Plant::nominal(&p, seed)
        };
        let mut est = Estimator::new(p.tissue, 0.2, sensor.then_some(noise));
        let mut t = p.initial_surface();
        let mut seen = t.clone();
        for (k, c) in cuts.iter().enumerate() {
            let (t2, obs) = plant.step(&t, c, k);
            let rel = if k == 0 { 0.0 } else { 1.0 };
            est.observe_cut(&seen, &obs, c, &p.laser, rel);
            t = t2;
            seen = obs;
        }
        est
    }

    fn cuts() -> Vec<Cut> {
        (0..6)
            .map(|i| Cut {
                x: -2.0 + 0.8 * i as f64,
                y: 0.0,
                theta_x: if i % 2 == 0 { 0.0 } else { 0.2 },
                theta_y: 0.0,
                power: 4.0 + 1.2 * i as f64,
            })
            .collect()
    }

    #[test]
    fn a_noiseless_plant_is_identified_exactly() {
        let truth = Tissue {
            beta: 2.995 * 0.85,
            phi: 1.939 * 1.12,
        };
        let e = identify(truth, 0.0, 1, &cuts(), true).estimate();
        assert!(e.rows > 20, "{e:?}");
        assert!((e.beta - truth.beta).abs() < 1e-4 * truth.beta, "{e:?}");
        assert!((e.phi - truth.phi).abs() < 1e-4 * truth.phi, "{e:?}");
        assert!(e.bounds.contains(truth));
    }

    #[test]
    fn without_data_the_box_is_the_prior_box() {
        let p = two_cut();
        let e = Estimator::new(p.tissue, 0.2, None).estimate();
        assert_eq!(e.bounds, TissueBox::around(p.tissue, 0.2));
        assert!((e.beta - p.tissue.beta).abs() < 1e-12);
        assert_eq!(e.rows, 0);
    }

    #[test]
    fn the_credible_box_holds_the_truth_on_noisy_plants() {
        let truth = Tissue {
            beta: 2.995 * 0.95,
            phi: 1.939 * 0.95,
        };
        for sensor in [true, false] {
            let mut held = 0;
            for seed in 0..40 {
                let e = identify(truth, 0.01, seed, &cuts(), sensor).estimate();
                if e.bounds.contains(truth) {
                    held += 1;
                }
                assert!(e.noise_sd > 0.0);
            }
            assert!(held >= 38, "sensor sd known: {sensor}; held {held} of 40");
        }
    }

    #[test]
    fn log_ndtr_matches_the_normal_cdf_into_its_tails() {
        for (x, want) in [
            (0.0, 0.5_f64),
            (-1.0, 0.158_655_253_931_457_05),
            (1.0, 0.841_344_746_068_542_9),
            (-10.0, 7.619_853_024_160_527e-24),
            (-40.0, 3.655_893_540_915_9e-350_f64.max(f64::MIN_POSITIVE)),
        ] {
            if want <= f64::MIN_POSITIVE {
                // ln Phi(-40) = -804.608...: finite, where Phi itself underflows.
                assert!(
                    (log_ndtr(x) + 804.608_442_013_754).abs() < 1e-4,
                    "{}",
                    log_ndtr(x)
                );
                continue;
            }
            let got = log_ndtr(x);
            assert!(
                (got - want.ln()).abs() < 2e-7,
                "x {x}: {got} against {}",
                want.ln()
            );
        }
    }

    #[test]
    fn far_from_the_clip_a_censored_point_is_a_linear_row() {
        // Prior s ~ N(0.5, 0.01), the point moved 0.45 deep (c = -1), sd 0.01: the
        // posterior along s is the linear one.
        let (m, v) = clipped_posterior(0.5, 0.01, -1.0, -0.45, 0.01).unwrap();
        let v_lin = 1.0 / (1.0 / 0.01 + 1.0 / 1e-4);
        let m_lin = v_lin * (0.5 / 0.01 + 0.45 / 1e-4);
        assert!(
            (m - m_lin).abs() < 1e-9 && (v - v_lin).abs() < 1e-12,
            "{m} {v}"
        );
    }

    #[test]
    fn a_point_that_did_not_move_puts_s_below_the_clip() {
        // The prior expects a 0.03 mm cut, the sensor saw none: s moves below 0, its
        // variance shrinks.
        let (m, v) = clipped_posterior(0.03, 0.04, -1.0, 0.0, 0.01).unwrap();
        assert!(m < 0.0 && v < 0.04, "{m} {v}");
        // A noiseless sensor: the posterior is the prior cut at s <= 0.
        let (m0, _) = clipped_posterior(0.03, 0.04, -1.0, 0.0, MIN_NOISE_SD).unwrap();
        let sv = 0.2_f64;
        let x = -0.03 / sv;
        let lam = (log_normal_pdf(x, 0.0, 1.0) - log_ndtr(x)).exp();
        assert!((m0 - (0.03 - sv * lam)).abs() < 1e-4, "{m0}");
    }

    /// Cuts fired with their peak delivered energy 6 % above the nominal threshold, on a
    /// plant whose threshold is 15 % above it, remove nothing: no row. The points they
    /// reached teach the estimator that phi is above that energy, and the box keeps the
    /// truth (before censored points were used, the estimate stayed at nominal phi).
    #[test]
    fn cuts_that_remove_nothing_raise_phi() {
        let p = two_cut();
        let nominal = p.tissue;
        let truth = Tissue {
            beta: nominal.beta,
            phi: nominal.phi * 1.15,
        };
        let probe = Cut {
            x: 0.0,
            y: 0.0,
            theta_x: 0.0,
            theta_y: 0.0,
            power: 1.0,
        };
        let per_watt =
            CutKernel::new(&probe, &Tissue::default(), &p.laser).delivered_at_distance(0.0);
        let power = 1.06 * nominal.phi / per_watt;
        let cuts: Vec<Cut> = [-1.5, -0.5, 0.5]
            .iter()
            .map(|&x| Cut { x, power, ..probe })
            .collect();
        let e = identify(truth, 0.0, 1, &cuts, true).estimate();
        assert_eq!(e.rows, 0, "{e:?}");
        assert!(e.phi >= 1.05 * nominal.phi, "{e:?}");
        assert!(e.bounds.phi.lo >= 1.05 * nominal.phi, "{e:?}");
        assert!(e.bounds.contains(truth), "{e:?}");
        let mut held = 0;
        for seed in 0..40 {
            let e = identify(truth, 0.01, seed, &cuts, true).estimate();
            assert!(e.phi > nominal.phi, "seed {seed}: {e:?}");
            held += usize::from(e.bounds.contains(truth));
        }
        assert!(held >= 38, "held {held} of 40");
    }
}
