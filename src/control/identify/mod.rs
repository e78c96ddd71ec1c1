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

mod censored;
mod report;
pub mod shape;

use censored::clipped_posterior;
pub use report::{BoxReport, EstimateAt, EstimateReport};
pub use shape::ShapeEstimate;
use shape::Shapes;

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
    /// The crater's shape in use and its credible ranges, when the shape is identified.
    pub shape: Option<ShapeEstimate>,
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

/// What a feedback result reports of the identification: the final estimate and its history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identification {
    pub beta: f64,
    pub phi: f64,
    pub beta_sd: f64,
    pub phi_sd: f64,
    /// The credible box the last decision planned against.
    pub bounds: TissueBox,
    /// The crater shape in use at the end and its credible ranges.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shape: Option<ShapeEstimate>,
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
    /// The candidate shapes of the crater (w, P), when the shape is identified too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    shapes: Option<Shapes>,
    /// The model check, kept here so that it travels with a stored session's belief.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub check: Option<crate::control::model_check::ModelCheck>,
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
            shapes: None,
            check: None,
        }
    }

    /// Identifies the crater's shape too, from candidates around `laser`'s ([`shape`]).
    pub fn with_shapes(mut self, laser: &Laser) -> Estimator {
        self.shapes = Some(Shapes::new(laser));
        self
    }

    /// `laser` with the crater shape in use: its own until the data reject it.
    pub fn laser(&self, laser: &Laser) -> Laser {
        match &self.shapes {
            Some(s) => s.laser(s.adopted, laser),
            None => laser.clone(),
        }
    }

    /// The laser a decision keeps the floor for: the shape in use, widened to the credible
    /// set's widest spot once the data rejected the laser's own shape (at every distance
    /// from the axis a wider spot delivers more energy, so it cuts deepest).
    pub fn safety_laser(&self, laser: &Laser) -> Laser {
        let mut l = self.laser(laser);
        if let (Some(s), Some(e)) = (&self.shapes, self.estimate().shape) {
            if (l.w - s.w0).abs() > 1e-12 || l.order != s.p0 {
                l.w = e.w_box.hi.max(l.w);
            }
        }
        l
    }

    /// Whether the data rejected the laser's own crater shape.
    pub fn shape_rejected(&self) -> bool {
        self.shapes.as_ref().is_some_and(|s| {
            let c = &s.cands[s.adopted];
            (c.w - s.w0).abs() > 1e-12 || c.order != s.p0
        })
    }

    /// The shapes' scores for the current noise level.
    fn shape_scores(&self, s: &Shapes) -> Vec<f64> {
        let sd = match (self.sensor_sd, s.residual_var()) {
            (Some(sd), _) => sd,
            (None, Some(v)) => v.sqrt().max(MIN_NOISE_SD),
            (None, None) => DEFAULT_NOISE_SD,
        };
        s.scores(self.prior_mean, self.prior_sd, sd)
    }

    /// After a cut's rows: adopts the best shape where it beats the one in use clearly; the
    /// regression then restarts from that shape's statistics (the censored points' lessons
    /// were learnt with the old shape and are dropped).
    fn reconsider_shape(&mut self) {
        let Some(s) = &self.shapes else { return };
        let scores = self.shape_scores(s);
        let pick = s.choose(&scores);
        if pick == s.adopted {
            return;
        }
        let (hh, hy, yy) = s.stats(pick);
        let rows = s.rows;
        self.hh = hh;
        self.hy = hy;
        self.yy = yy;
        self.rows = rows;
        self.site_info = [0.0; 4];
        self.site_eta = [0.0; 2];
        self.phi_floors.clear();
        if let Some(s) = &mut self.shapes {
            s.adopted = pick;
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
        let laser = &self.laser(laser);
        // The tissue does not enter the delivered energy nor the beam's geometry.
        let k = CutKernel::new(cut, &Tissue::default(), laser);
        let ez = k.dir.z;
        let mut added = 0;
        let mut censored = Vec::new();
        let energy = cut.power * laser.dt;
        for (p, q) in before.points.iter().zip(&observed.points) {
            // A height the sensor did not give (or the gate refused) is no information.
            if !(p.z.is_finite() && q.z.is_finite()) {
                continue;
            }
            let d = k.distance(p);
            if let Some(s) = &mut self.shapes {
                let a = s.delivered(energy, d, laser);
                let least = a.iter().copied().fold(f64::INFINITY, f64::min);
                if (least - bounds.phi.hi) / bounds.beta.hi > MIN_DEPTH {
                    s.add_row(&a, scale * ez, scale * (q.z - p.z));
                }
            }
            let a = k.delivered_at_distance(d);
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
        self.reconsider_shape();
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
        let laser = &self.laser(laser);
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
            if !(p0.z.is_finite() && q.z.is_finite()) {
                continue;
            }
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
            shape: self.shapes.as_ref().map(|s| {
                let scores = self.shape_scores(s);
                s.estimate(s.adopted, &scores)
            }),
        }
    }
}

/// Whether the box's deepest tissue cuts a point that receives energy `a` (its shallowest
/// tissue may not: then the point is censored).
fn cuts_for_some(a: f64, b: &TissueBox) -> bool {
    (a - b.phi.lo) / b.beta.lo > MIN_DEPTH
}

#[cfg(test)]
mod tests;
