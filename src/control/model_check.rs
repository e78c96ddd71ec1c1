//! The model check (docs/model.md 5.6): does the model, with what the controller knows of
//! its parameters, explain what the sensor saw?
//!
//! After every observation the innovation of each point that the executed cuts could have
//! reached (observed minus predicted height) is normalised by the variance the controller
//! expects of it: the sensor's, the prediction's (the estimate's covariance), and the
//! spread of the depth over the credible box (which covers the crater's rim, where the
//! prediction is not linear in the parameters). The check sums the normalised squares over
//! the last [`WINDOW`] observations and compares their mean with the chi-square bound of
//! that many terms at [`BOUND_SDS`] standard deviations (Wilson-Hilferty). Points the
//! outlier gate refused are left out: they are the sensor's fault, not the model's.
//!
//! The statistic is a mean, 1 when the model explains the residuals exactly as expected.
//! The status changes only when the statistic crosses the bound, and `since_step` names the
//! observation at which it last changed.

use serde::{Deserialize, Serialize};

use super::belief::Belief;
use super::identify::Estimator;
use crate::model::beam::CutKernel;
use crate::model::{Cut, Laser, Surface, Tissue};

/// The outlier gate: an innovation is refused when it stands out from both neighbours'
/// (in grid order) by more than this many of its sds, in the same direction...
pub const GATE_SDS: f64 = 6.0;
/// ... and by at least this much, mm: a spike, where a wrong model's residuals vary smoothly
/// along the surface.
pub const GATE_MIN_MM: f64 = 0.05;
/// The reach of the check around a cut: points up to this many crater radii (of the box's
/// deepest tissue) from its axis, so that a wider crater than predicted shows.
const REACH: f64 = 1.3;

/// Observations in the sliding window.
pub const WINDOW: usize = 5;
/// The bound's quantile, in standard normal deviations (about 3e-5 one-sided).
pub const BOUND_SDS: f64 = 4.0;
/// The bound on the mean is never below this: the innovations of one cut's points share
/// the estimate's error, so they are fewer independent terms than points.
pub const MIN_BOUND: f64 = 2.0;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    #[default]
    Consistent,
    Mismatch,
}

/// `model_check` as a feedback result and a session step report it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelCheckReport {
    pub status: Status,
    /// Mean normalised innovation squared over the window.
    pub statistic: f64,
    /// Its bound: above it the status is `mismatch`.
    pub threshold: f64,
    /// The observation (1 = the first) since which the status holds (0: from the start).
    pub since_step: usize,
    /// With `mismatch`: `residuals` (the model in use does not explain what the sensor saw)
    /// or `shape` (it does, with a crater shape the identification found in place of the
    /// laser's own); absent while `consistent`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cause: Option<Cause>,
}

/// Why the model check says `mismatch`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Cause {
    Residuals,
    Shape,
}

/// One observation's innovations, summed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Innovations {
    /// Sum of r^2 / S.
    pub nis: f64,
    /// Points counted.
    pub points: usize,
    /// Sum of r^2 - S: what the expected variance does not explain, mm^2.
    pub excess: f64,
    /// Points the gate refused as outliers.
    pub gated: usize,
}

impl Innovations {
    /// Adds one point's innovation `r` with expected variance `s`.
    pub fn add(&mut self, r: f64, s: f64) {
        self.nis += r * r / s;
        self.excess += r * r - s;
        self.points += 1;
    }
}

/// The check's state between observations (it serialises with a session).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ModelCheck {
    window: Vec<Innovations>,
    observations: usize,
    status: Status,
    since_step: usize,
    statistic: f64,
    threshold: f64,
    /// The first observation at which the status was `mismatch`, if ever.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    first_mismatch: Option<usize>,
    /// The observation since which the identification holds the laser's own crater shape
    /// rejected (a spot or an order other than the request's), if it does.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    shape_rejected_at: Option<usize>,
}

impl ModelCheck {
    /// Records one observation's innovations and updates the status.
    pub fn record(&mut self, inn: Innovations) {
        self.observations += 1;
        self.window.push(inn);
        if self.window.len() > WINDOW {
            self.window.remove(0);
        }
        let (nis, n) = self
            .window
            .iter()
            .fold((0.0, 0usize), |(s, k), w| (s + w.nis, k + w.points));
        if n == 0 {
            return;
        }
        self.statistic = nis / n as f64;
        self.threshold = chi2_bound_mean(n);
        let status = if self.statistic > self.threshold {
            Status::Mismatch
        } else {
            Status::Consistent
        };
        if status != self.status {
            self.status = status;
            self.since_step = self.observations;
        }
        if status == Status::Mismatch && self.first_mismatch.is_none() {
            self.first_mismatch = Some(self.observations);
        }
    }

    /// Records, after the same observation, whether the identification now rejects the
    /// laser's own crater shape. The model the request described is then wrong even where
    /// the shape identified in its place explains the residuals: the report says
    /// `mismatch` (the focus has moved, say), while the controller's caution follows the
    /// residuals alone ([`ModelCheck::mismatch`]).
    pub fn record_shape(&mut self, rejected: bool) {
        match (rejected, self.shape_rejected_at) {
            (true, None) => {
                self.shape_rejected_at = Some(self.observations);
                if self.first_mismatch.is_none() {
                    self.first_mismatch = Some(self.observations);
                }
            }
            (false, Some(_)) => self.shape_rejected_at = None,
            _ => {}
        }
    }

    /// Whether the residuals exceed their bound: what the controller turns cautious on.
    pub fn mismatch(&self) -> bool {
        self.status == Status::Mismatch
    }

    /// The first observation that found a mismatch, of the residuals or of the shape.
    pub fn first_mismatch(&self) -> Option<usize> {
        self.first_mismatch
    }

    /// The rms of the residual the expected variance does not explain over the window, mm:
    /// what a safety margin adds on mismatch.
    pub fn unexplained_sd(&self) -> f64 {
        let (excess, n) = self
            .window
            .iter()
            .fold((0.0, 0usize), |(s, k), w| (s + w.excess, k + w.points));
        if n == 0 {
            0.0
        } else {
            (excess / n as f64).max(0.0).sqrt()
        }
    }

    /// The report: `mismatch` while the residuals exceed their bound or the laser's own
    /// crater shape is rejected, since the earlier of the two; else `consistent` since the
    /// residuals last came within the bound.
    pub fn report(&self) -> ModelCheckReport {
        let (status, since_step, cause) = match (self.status, self.shape_rejected_at) {
            (Status::Mismatch, Some(at)) => (
                Status::Mismatch,
                self.since_step.min(at),
                Some(Cause::Residuals),
            ),
            (Status::Mismatch, None) => (Status::Mismatch, self.since_step, Some(Cause::Residuals)),
            (Status::Consistent, Some(at)) => (Status::Mismatch, at, Some(Cause::Shape)),
            (Status::Consistent, None) => (Status::Consistent, self.since_step, None),
        };
        ModelCheckReport {
            status,
            statistic: self.statistic,
            threshold: if self.threshold > 0.0 {
                self.threshold
            } else {
                chi2_bound_mean(1)
            },
            since_step,
            cause,
        }
    }
}

/// Which heights of `observed` the outlier gate refuses, given the prediction `predicted`
/// and the expected innovation sd `sd` of each point: isolated spikes of the innovation.
pub fn gate(predicted: &Belief, observed: &Surface, sd: &[f64]) -> Vec<bool> {
    let r: Vec<f64> = observed
        .points
        .iter()
        .enumerate()
        .map(|(i, q)| q.z - predicted.surface.get(i).map_or(q.z, |p| p[2]))
        .collect();
    gate_residuals(&r, sd)
}

/// The gate on innovations `r` in grid order (NaN: not measured) with expected sds `sd`:
/// a residual is refused when it stands out from both neighbours' in the same direction.
pub fn gate_residuals(r: &[f64], sd: &[f64]) -> Vec<bool> {
    let n = r.len();
    (0..n)
        .map(|i| {
            let g = (GATE_SDS * sd.get(i).copied().unwrap_or(0.0)).max(GATE_MIN_MM);
            let side = |j: usize| r[i] - r[j];
            let (a, b) = match (i.checked_sub(1), (i + 1 < n).then_some(i + 1)) {
                (Some(a), Some(b)) => (side(a), side(b)),
                (Some(a), None) => (side(a), side(a)),
                (None, Some(b)) => (side(b), side(b)),
                (None, None) => return false,
            };
            r[i].is_finite() && a.signum() == b.signum() && a.abs().min(b.abs()) > g
        })
        .collect()
}

/// The expected sd of each point's innovation and the points the `cuts` could have
/// reached: the sensor's `sensor_sd`, the prediction's variance, and, identifying, half
/// the spread of the depth over the credible box (with the crater shape in use, `laser`).
pub fn expected(
    before: &Belief,
    predicted: &Belief,
    cuts: &[Cut],
    est: Option<&Estimator>,
    nominal: Tissue,
    laser: &Laser,
    sensor_sd: f64,
) -> (Vec<f64>, Vec<bool>) {
    let pts = before.surface();
    let (deep, shallow) = match est {
        Some(e) => {
            let b = e.estimate().bounds;
            (b.deepest(), b.shallowest())
        }
        None => (nominal, nominal),
    };
    let wide = Laser {
        w: laser.w * REACH,
        ..laser.clone()
    };
    let kernels: Vec<(CutKernel, CutKernel, f64)> = cuts
        .iter()
        .map(|c| {
            let reach = CutKernel::new(c, &deep, &wide).radius;
            (
                CutKernel::new(c, &deep, laser),
                CutKernel::new(c, &shallow, laser),
                reach,
            )
        })
        .collect();
    let mut sd = Vec::with_capacity(pts.len());
    let mut reached = Vec::with_capacity(pts.len());
    for (i, p) in pts.points.iter().enumerate() {
        let mut spread = 0.0;
        let mut hit = false;
        for (kd, ks, reach) in &kernels {
            let d = kd.distance(p);
            if d < *reach {
                hit = true;
                spread += kd.depth_at_distance(d) - ks.depth_at_distance(d);
            }
        }
        let v = sensor_sd * sensor_sd + predicted.var_at(i) + 0.25 * spread * spread;
        sd.push(v.sqrt());
        reached.push(hit);
    }
    (sd, reached)
}

/// The innovations of the `reached` points the gate let through.
pub fn innovations(
    predicted: &Belief,
    observed: &Surface,
    sd: &[f64],
    reached: &[bool],
    gated: &[bool],
) -> Innovations {
    let r: Vec<f64> = observed
        .points
        .iter()
        .enumerate()
        .map(|(i, q)| predicted.surface.get(i).map_or(f64::NAN, |p| q.z - p[2]))
        .collect();
    innovations_of(&r, sd, reached, gated)
}

/// The same from the residuals `r` themselves (NaN: not measured), in grid order.
pub fn innovations_of(r: &[f64], sd: &[f64], reached: &[bool], gated: &[bool]) -> Innovations {
    let mut inn = Innovations::default();
    for (i, r) in r.iter().enumerate() {
        if gated.get(i).copied().unwrap_or(false) {
            inn.gated += 1;
            continue;
        }
        let (Some(&s), Some(true)) = (sd.get(i), reached.get(i).copied()) else {
            continue;
        };
        if r.is_finite() && s > 0.0 {
            inn.add(*r, s * s);
        }
    }
    inn
}

/// The [`BOUND_SDS`] upper quantile of chi-square with `n` degrees of freedom, divided by
/// n (Wilson-Hilferty), at least [`MIN_BOUND`].
pub fn chi2_bound_mean(n: usize) -> f64 {
    let k = n.max(1) as f64;
    let a = 2.0 / (9.0 * k);
    let q = (1.0 - a + BOUND_SDS * a.sqrt()).powi(3);
    q.max(MIN_BOUND)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bound_is_a_mean_and_tightens_with_more_terms() {
        assert!(chi2_bound_mean(100) < chi2_bound_mean(10));
        assert_eq!(chi2_bound_mean(10_000), MIN_BOUND);
        assert!(chi2_bound_mean(1) > 5.0);
    }

    #[test]
    fn residuals_beyond_the_bound_say_mismatch_and_when() {
        let mut c = ModelCheck::default();
        let ok = |c: &mut ModelCheck| {
            let mut i = Innovations::default();
            (0..50).for_each(|_| i.add(0.01, 1e-4));
            c.record(i);
        };
        ok(&mut c);
        ok(&mut c);
        assert_eq!(c.report().status, Status::Consistent);
        let mut bad = Innovations::default();
        (0..50).for_each(|_| bad.add(0.1, 1e-4));
        c.record(bad);
        let r = c.report();
        assert_eq!((r.status, r.since_step), (Status::Mismatch, 3));
        assert!(r.statistic > r.threshold);
        assert!(c.unexplained_sd() > 0.05);
        for _ in 0..WINDOW {
            ok(&mut c);
        }
        let r = c.report();
        assert_eq!((r.status, r.since_step), (Status::Consistent, 3 + WINDOW));
        assert_eq!(c.first_mismatch(), Some(3));
    }

    #[test]
    fn a_rejected_shape_is_a_mismatch_of_the_shape_until_it_is_taken_back() {
        let mut c = ModelCheck::default();
        let quiet = || {
            let mut i = Innovations::default();
            i.add(0.01, 1e-4);
            i
        };
        c.record(quiet());
        c.record_shape(false);
        assert_eq!(c.report().status, Status::Consistent);
        assert_eq!(c.report().cause, None);
        c.record(quiet());
        c.record_shape(true);
        let r = c.report();
        assert_eq!(
            (r.status, r.since_step, r.cause),
            (Status::Mismatch, 2, Some(Cause::Shape))
        );
        assert!(
            !c.mismatch(),
            "the residuals alone make the controller cautious"
        );
        assert_eq!(c.first_mismatch(), Some(2));
        c.record(quiet());
        c.record_shape(true);
        assert_eq!(c.report().since_step, 2, "held since the rejection");
        c.record(quiet());
        c.record_shape(false);
        assert_eq!(c.report().status, Status::Consistent);
        assert_eq!(c.first_mismatch(), Some(2));
    }
}
