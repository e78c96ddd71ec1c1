//! What the feedback controller believes about the surface between cuts (docs/model.md
//! 5.5): each point's position and the variance of its height.
//!
//! After a cut the belief is predicted with the current tissue estimate (the cut moves each
//! point along the beam; the estimate's uncertainty adds to the variance of the points it
//! moved), then fused with the measurement, point by point, as a scalar Kalman update of z.
//! Points the cut did not reach keep their height and only gain information, so repeated
//! noisy measurements of the untouched surface average out. With a noiseless sensor the
//! belief is the measurement.

use serde::{Deserialize, Serialize};

use crate::model::beam::CutKernel;
use crate::model::{Cut, Laser, Surface};

use super::identify::Estimator;

/// The surface the next re-plan starts from, with the variance of each height.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Belief {
    /// `[[x, y, z]]` in grid order.
    pub surface: Vec<[f64; 3]>,
    /// Variance of each point's z, mm^2 (0: known exactly). Absent in beliefs stored before
    /// variances were kept: those are exact.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub var: Vec<f64>,
    /// The tissue estimator, when the controller identifies the tissue online.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<Estimator>,
    /// The part of each point's height sd that comes from the tissue estimate's error, mm
    /// (0 where absent). That error is one and the same for every cut the point has
    /// seen, so it adds up linearly over the cuts (the sd, not the variance), and a
    /// fusion shrinks it by the weight it leaves the prediction. `var` includes its square.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub bias: Vec<f64>,
    /// Whether the belief was read from height maps (docs/model.md, "The sensor"): points
    /// may then lie under the visible surface, where no measurement reaches them, and a cut
    /// that would push healthy tissue there is refused.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub sensed: bool,
}

impl Belief {
    /// A surface known exactly (the initial one, or a noiseless measurement).
    pub fn of(surface: &Surface) -> Belief {
        Belief {
            surface: surface.to_triples(),
            var: Vec::new(),
            estimator: None,
            bias: Vec::new(),
            sensed: false,
        }
    }

    pub fn surface(&self) -> Surface {
        Surface::from_triples(&self.surface)
    }

    /// Variance of point `i`'s height.
    pub fn var_at(&self, i: usize) -> f64 {
        self.var.get(i).copied().unwrap_or(0.0)
    }

    /// The sd of point `i`'s height that comes from the tissue estimate, mm.
    pub fn bias_at(&self, i: usize) -> f64 {
        self.bias.get(i).copied().unwrap_or(0.0)
    }

    /// Point `i`'s height after a prediction whose depth has sd `s` from the tissue
    /// estimate: the estimate's error is the one the point's earlier cuts had too, so the
    /// sd from it grows by `s` (perfectly correlated), and the variance by
    /// `2 b s + s^2` rather than `s^2`.
    fn add_estimate_sd(&mut self, i: usize, s: f64) {
        let b = self.bias_at(i);
        self.var[i] += (2.0 * b + s) * s;
        self.bias[i] = b + s;
    }

    /// Sizes `var` and `bias` to the surface (a belief known exactly has them empty).
    pub(super) fn sized(&mut self) {
        let n = self.surface.len();
        if self.var.len() != n {
            self.var = vec![0.0; n];
        }
        if self.bias.len() != n {
            self.bias = vec![0.0; n];
        }
    }

    /// The largest height sd over the surface, mm.
    pub fn max_sd(&self) -> f64 {
        self.var.iter().fold(0.0_f64, |m, v| m.max(*v)).sqrt()
    }

    /// The mean height variance, mm^2: the sd of the belief relative to a sensor's is
    /// sqrt(mean_var) / noise_sd.
    pub fn mean_var(&self) -> f64 {
        if self.var.is_empty() {
            0.0
        } else {
            self.var.iter().sum::<f64>() / self.var.len() as f64
        }
    }

    /// The belief after `cut`, predicted with the estimator's current tissue: points move
    /// along the beam by the estimated depth, and the variance of the depth (from the
    /// estimate's covariance) adds to the variance of their height.
    pub fn predict(&self, cut: &Cut, est: &Estimator, laser: &Laser) -> Belief {
        let e = est.estimate();
        let k = CutKernel::new(cut, &e.tissue(), laser);
        let (_, cov) = est.theta();
        let ez2 = k.dir.z * k.dir.z;
        let mut out = self.clone();
        out.sized();
        let pts = self.surface();
        for (i, p) in pts.points.iter().enumerate() {
            let Some(q) = k.displaced(p) else { continue };
            out.surface[i] = [q.x, q.y, q.z];
            let a = k.delivered_at_distance(k.distance(p));
            // depth = theta1 a - theta2: variance h C h^T with h = (a, -1).
            let dv = hch([a, -1.0], &cov);
            out.add_estimate_sd(i, (ez2 * dv.max(0.0)).sqrt());
        }
        out
    }

    /// [`Belief::predict`] through a batch of cuts in order: each point follows the cuts
    /// that reach it, and the variance its height gains is that of the summed depth, whose
    /// errors all come from the same theta (h C h^T with h summed over the cuts).
    pub fn predict_batch(&self, cuts: &[Cut], est: &Estimator, laser: &Laser) -> Belief {
        let e = est.estimate();
        let (_, cov) = est.theta();
        let kernels: Vec<CutKernel> = cuts
            .iter()
            .map(|c| CutKernel::new(c, &e.tissue(), laser))
            .filter(|k| k.radius > 0.0)
            .collect();
        let mut out = self.clone();
        out.sized();
        let pts = self.surface();
        for (i, p0) in pts.points.iter().enumerate() {
            let (mut p, mut h, mut moved) = (*p0, [0.0, 0.0], false);
            for k in &kernels {
                let Some(q) = k.displaced(&p) else { continue };
                let a = k.delivered_at_distance(k.distance(&p));
                h[0] += k.dir.z * a;
                h[1] -= k.dir.z;
                p = q;
                moved = true;
            }
            if moved {
                out.surface[i] = [p.x, p.y, p.z];
                out.add_estimate_sd(i, hch(h, &cov).max(0.0).sqrt());
            }
        }
        out
    }

    /// Fuses a measurement with sd `noise_sd` into this (predicted) belief: each z becomes
    /// the variance-weighted mean of prediction and measurement; x and y are the measured
    /// ones. A noiseless measurement replaces the belief.
    pub fn fuse(&self, observed: &Surface, noise_sd: f64) -> Belief {
        if noise_sd <= 0.0 {
            return Belief {
                estimator: self.estimator.clone(),
                sensed: self.sensed,
                ..Belief::of(observed)
            };
        }
        let r = noise_sd * noise_sd;
        let mut out = Belief {
            surface: observed.to_triples(),
            var: vec![r; observed.len()],
            estimator: self.estimator.clone(),
            bias: vec![0.0; observed.len()],
            sensed: self.sensed,
        };
        for (i, o) in out.surface.iter_mut().enumerate() {
            let Some(pred) = self.surface.get(i) else {
                continue;
            };
            let v = self.var_at(i);
            // Prediction and measurement of z, weighted by their inverse variances.
            let z = (pred[2] * r + o[2] * v) / (v + r);
            o[2] = z;
            out.var[i] = v * r / (v + r);
            // The prediction keeps the weight r / (v + r), and with it that share of the
            // estimate's error.
            out.bias[i] = self.bias_at(i) * r / (v + r);
        }
        out
    }
}

/// h C h^T for the row `h` and the 2 x 2 covariance `cov` (row-major): the variance of a
/// depth h theta.
fn hch(h: [f64; 2], cov: &[f64; 4]) -> f64 {
    h[0] * (cov[0] * h[0] + cov[1] * h[1]) + h[1] * (cov[2] * h[0] + cov[3] * h[1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Tissue;

    fn flat(n: usize) -> Surface {
        Surface::from_triples(
            &(0..n)
                .map(|i| [i as f64 * 0.1, 0.0, 0.0])
                .collect::<Vec<_>>(),
        )
    }

    #[test]
    fn fusing_repeated_measurements_of_an_untouched_surface_averages_them() {
        let mut b = Belief::of(&flat(3));
        // An exact belief stays exact whatever the sensor says.
        let noisy = Surface::from_triples(&[[0.0, 0.0, 0.1], [0.1, 0.0, -0.1], [0.2, 0.0, 0.0]]);
        assert_eq!(b.fuse(&noisy, 0.01).surface, b.surface);
        // A measured one (variance r) averages: after n fusions the variance is r / n.
        b.var = vec![1e-4; 3];
        let once = b.fuse(&noisy, 0.01);
        assert!((once.var[0] - 0.5e-4).abs() < 1e-12);
        assert!((once.surface[0][2] - 0.05).abs() < 1e-12);
        // A noiseless sensor replaces the belief.
        assert_eq!(b.fuse(&noisy, 0.0), Belief::of(&noisy));
    }

    #[test]
    fn prediction_moves_the_cut_points_and_adds_the_estimates_uncertainty() {
        let t = Tissue::default();
        let laser = crate::scenario::problem("two-cut")
            .unwrap()
            .validate()
            .unwrap()
            .laser;
        let est = Estimator::new(t, 0.2, Some(0.01));
        let b = Belief::of(&flat(40));
        let cut = Cut::vertical(2.0, 0.0, 8.0);
        let p = b.predict(&cut, &est, &laser);
        let mut exact = b.surface();
        exact.apply(&cut, &t, &laser);
        for (a, b) in p.surface.iter().zip(exact.to_triples()) {
            assert!(
                (a[2] - b[2]).abs() < 1e-12,
                "the estimate starts at nominal"
            );
        }
        for (i, (a, q)) in b.surface.iter().zip(&p.surface).enumerate() {
            if a == q {
                assert_eq!(p.var[i], 0.0, "untouched point {i}");
            } else {
                assert!(p.var[i] > 0.0, "cut point {i}");
            }
        }
    }
}
