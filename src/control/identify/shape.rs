//! Identifying the crater's shape: the beam radius w and the super-Gaussian order P that
//! the plant's craters show, beside beta and phi.
//!
//! Given a shape, a clearly cut point's depth is linear in theta = (1/beta, phi/beta), so
//! each candidate shape of a grid (w from 0.76 to 1.24 of the laser's in 2 % steps, P of 1,
//! 1.5 and 2) keeps its own least-squares statistics over the same rows: the points that
//! every candidate, with every tissue of the box, cuts clearly. Those are the points well
//! inside each crater, where the delivered energy E dt g(d) still falls off steeply with d:
//! how fast it falls off is what tells the width and the flatness of the profile. A
//! candidate's score is its penalised residual sum of squares (the prior's term included),
//! in units of the noise variance; the candidates within [`SHAPE_CHI2`] of the best are its
//! credible set. The laser's own shape stays in use until the best candidate beats it by
//! more than [`SHAPE_CHI2`]: an in-class plant is identified exactly as without shapes.

use serde::{Deserialize, Serialize};

use super::{Range, MIN_NOISE_SD};
use crate::model::kernel::Profile;
use crate::model::Laser;

/// Relative steps of w around the laser's: 0.76 ..= 1.24 of it.
const W_STEP: f64 = 0.02;
const W_STEPS: i32 = 12;
/// Orders P tried (the model's is 1).
const ORDERS: [f64; 3] = [1.0, 1.5, 2.0];
/// A shape is credible while its score is within this of the best (in noise variances):
/// about 4 sd for the two shape parameters together.
pub const SHAPE_CHI2: f64 = 16.0;
/// Rows the candidates need before the laser's shape may be replaced.
const MIN_SHAPE_ROWS: usize = 6;

/// One candidate shape and its regression statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub w: f64,
    pub order: f64,
    hh: [f64; 4],
    hy: [f64; 2],
    yy: f64,
}

/// The grid of candidate shapes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Shapes {
    /// The laser's w and P (the model's shape).
    pub w0: f64,
    pub p0: f64,
    pub cands: Vec<Candidate>,
    pub rows: usize,
    /// Index of the shape in use (the model's until another wins).
    pub adopted: usize,
}

/// The shape part of an estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ShapeEstimate {
    pub w: f64,
    pub order: f64,
    /// The credible ranges: the candidates within [`SHAPE_CHI2`] of the best.
    pub w_box: Range,
    pub order_box: Range,
}

impl Shapes {
    pub fn new(laser: &Laser) -> Shapes {
        let mut cands = Vec::new();
        for &order in &ORDERS {
            for k in -W_STEPS..=W_STEPS {
                cands.push(Candidate {
                    w: laser.w * (1.0 + W_STEP * f64::from(k)),
                    order,
                    hh: [0.0; 4],
                    hy: [0.0; 2],
                    yy: 0.0,
                });
            }
        }
        let adopted = cands
            .iter()
            .position(|c| c.order == laser.order && (c.w - laser.w).abs() < 1e-12)
            .unwrap_or(usize::MAX);
        if adopted == usize::MAX {
            // A laser whose order is not on the grid keeps its own shape.
            cands.insert(
                0,
                Candidate {
                    w: laser.w,
                    order: laser.order,
                    hh: [0.0; 4],
                    hy: [0.0; 2],
                    yy: 0.0,
                },
            );
        }
        Shapes {
            w0: laser.w,
            p0: laser.order,
            cands,
            rows: 0,
            adopted: if adopted == usize::MAX { 0 } else { adopted },
        }
    }

    /// The laser with candidate `i`'s shape.
    pub fn laser(&self, i: usize, laser: &Laser) -> Laser {
        let mut l = laser.clone();
        if let Some(c) = self.cands.get(i) {
            l.w = c.w;
            l.order = c.order;
        }
        l
    }

    /// The energy each candidate delivers at distance `d` from the axis of a cut of energy
    /// `energy` (E dt).
    pub fn delivered(&self, energy: f64, d: f64, laser: &Laser) -> Vec<f64> {
        self.cands
            .iter()
            .map(|c| {
                let l = Laser {
                    w: c.w,
                    order: c.order,
                    ..laser.clone()
                };
                energy * Profile::new(&l).g(d)
            })
            .collect()
    }

    /// Adds one row: the candidates' delivered energies `a`, the scaled beam z component
    /// `c` (the row's regressor is c (a, -1)) and the scaled height change `y`.
    pub fn add_row(&mut self, a: &[f64], c: f64, y: f64) {
        for (cand, &a) in self.cands.iter_mut().zip(a) {
            let h = [c * a, -c];
            cand.hh[0] += h[0] * h[0];
            cand.hh[1] += h[0] * h[1];
            cand.hh[2] += h[1] * h[0];
            cand.hh[3] += h[1] * h[1];
            cand.hy[0] += h[0] * y;
            cand.hy[1] += h[1] * y;
            cand.yy += y * y;
        }
        self.rows += 1;
    }

    /// Statistics of candidate `i`: (hh, hy, yy).
    pub fn stats(&self, i: usize) -> ([f64; 4], [f64; 2], f64) {
        let c = &self.cands[i];
        (c.hh, c.hy, c.yy)
    }

    /// Each candidate's score for the prior (`mean`, `sd` of theta) and noise sd `sd_y`:
    /// min over theta of |y - H theta|^2 / sd_y^2 + the prior's penalty.
    pub fn scores(&self, mean: [f64; 2], sd: [f64; 2], sd_y: f64) -> Vec<f64> {
        let r = 1.0 / (sd_y * sd_y).max(MIN_NOISE_SD * MIN_NOISE_SD);
        let p0 = [1.0 / (sd[0] * sd[0]), 1.0 / (sd[1] * sd[1])];
        let base = p0[0] * mean[0] * mean[0] + p0[1] * mean[1] * mean[1];
        self.cands
            .iter()
            .map(|c| {
                let info = [
                    p0[0] + r * c.hh[0],
                    r * c.hh[1],
                    r * c.hh[2],
                    p0[1] + r * c.hh[3],
                ];
                let eta = [p0[0] * mean[0] + r * c.hy[0], p0[1] * mean[1] + r * c.hy[1]];
                let det = info[0] * info[3] - info[1] * info[2];
                let quad = (info[3] * eta[0] * eta[0] - 2.0 * info[1] * eta[0] * eta[1]
                    + info[0] * eta[1] * eta[1])
                    / det;
                (r * c.yy + base - quad).max(0.0)
            })
            .collect()
    }

    /// The residual variance of the best-fitting candidate (its least-squares fit), for a
    /// sensor whose noise is unknown; None with too few rows.
    pub fn residual_var(&self) -> Option<f64> {
        if self.rows <= MIN_SHAPE_ROWS {
            return None;
        }
        self.cands
            .iter()
            .map(|c| {
                let det = c.hh[0] * c.hh[3] - c.hh[1] * c.hh[2];
                if det.abs() < 1e-300 {
                    return c.yy;
                }
                let quad = (c.hh[3] * c.hy[0] * c.hy[0] - 2.0 * c.hh[1] * c.hy[0] * c.hy[1]
                    + c.hh[0] * c.hy[1] * c.hy[1])
                    / det;
                (c.yy - quad).max(0.0)
            })
            .reduce(f64::min)
            .map(|rss| rss / (self.rows - 2) as f64)
    }

    /// The shape to use given `scores`: the adopted one unless the best beats it by more
    /// than [`SHAPE_CHI2`] (and enough rows exist).
    pub fn choose(&self, scores: &[f64]) -> usize {
        let best = argmin(scores);
        let keep = self.adopted.min(scores.len() - 1);
        if self.rows >= MIN_SHAPE_ROWS && scores[keep] - scores[best] > SHAPE_CHI2 {
            best
        } else {
            keep
        }
    }

    /// The shape estimate of candidate `i` with the credible ranges from `scores`.
    pub fn estimate(&self, i: usize, scores: &[f64]) -> ShapeEstimate {
        let best = scores.iter().copied().fold(f64::INFINITY, f64::min);
        let c = &self.cands[i];
        let mut w_box = Range { lo: c.w, hi: c.w };
        let mut order_box = Range {
            lo: c.order,
            hi: c.order,
        };
        for (cand, s) in self.cands.iter().zip(scores) {
            if *s - best <= SHAPE_CHI2 {
                w_box.lo = w_box.lo.min(cand.w);
                w_box.hi = w_box.hi.max(cand.w);
                order_box.lo = order_box.lo.min(cand.order);
                order_box.hi = order_box.hi.max(cand.order);
            }
        }
        ShapeEstimate {
            w: c.w,
            order: c.order,
            w_box,
            order_box,
        }
    }
}

fn argmin(v: &[f64]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x < v[best] {
            best = i;
        }
    }
    best
}
