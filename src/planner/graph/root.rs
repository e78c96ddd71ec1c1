//! What a round knows about its root state: the points' errors and position weights, the
//! spatial index, the per-bucket bounds of 3-D points, and the guide table that starts a
//! root draw next to its point.

use nalgebra::Point3;

use super::sampling::position_weight;
use super::tree::Entry;
use crate::metrics::point_cost;
use crate::model::spatial::BucketGrid;
use crate::model::Problem;

/// What a round knows about its root state.
pub(super) struct Root<'a> {
    pub problem: &'a Problem,
    pub pts: &'a [Point3<f64>],
    /// Error e = z - z_d of every point.
    pub e: Vec<f64>,
    /// Cumulative position weights, len n + 1.
    pub cum: Vec<f64>,
    /// Where to start looking in `cum` for a root draw.
    pub guide: Guide,
    /// Position weight of every point.
    pub w: Vec<f64>,
    pub index: BucketGrid,
    pub z_max: f64,
    /// The constraint lies on the objective's grid: one cell lookup gives both heights.
    pub shared_grid: bool,
    /// 3-D: per point, its bucket in `index`; per bucket, the box of its points' root
    /// positions (x0, x1, y0, y1) and their highest z (points only move down). With the
    /// tree's [`super::tree::Tree::bucket_low`] and [`super::tree::Tree::bucket_drift`] they bound where a bucket's
    /// points can be in any node ([`super::tree::Tree::may_reach`]).
    pub bucket: Vec<u32>,
    pub bucket_box: Vec<[f64; 5]>,
}

impl<'a> Root<'a> {
    pub fn new(problem: &'a Problem, pts: &'a [Point3<f64>], eps_l: f64) -> Self {
        let n = pts.len();
        let e: Vec<f64> = pts.iter().map(|p| p.z - problem.zd(p.x, p.y)).collect();
        let w: Vec<f64> = e.iter().map(|&x| position_weight(x, eps_l)).collect();
        let mut cum = vec![0.0; n + 1];
        for i in 0..n {
            cum[i + 1] = cum[i] + w[i];
        }
        let index = BucketGrid::new(pts, problem.is_3d());
        let (bucket, bucket_box) = if problem.is_3d() {
            let bucket = index.bucket_of();
            let mut bx = vec![
                [
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::NEG_INFINITY
                ];
                index.buckets()
            ];
            for (p, &b) in pts.iter().zip(&bucket) {
                let x = &mut bx[b as usize];
                x[0] = x[0].min(p.x);
                x[1] = x[1].max(p.x);
                x[2] = x[2].min(p.y);
                x[3] = x[3].max(p.y);
                x[4] = x[4].max(p.z);
            }
            (bucket, bx)
        } else {
            (Vec::new(), Vec::new())
        };
        Root {
            problem,
            pts,
            bucket,
            bucket_box,
            guide: Guide::new(&cum),
            cum,
            w,
            index,
            z_max: pts.iter().map(|p| p.z).fold(f64::NEG_INFINITY, f64::max),
            shared_grid: problem
                .constraint
                .as_ref()
                .is_some_and(|c| c.same_grid(&problem.objective)),
            e,
        }
    }

    /// (z_c, z_d) at (x, y), as [`Problem::zc`] and [`Problem::zd`] give them.
    #[inline(always)]
    pub fn heights(&self, x: f64, y: f64) -> (f64, f64) {
        let p = self.problem;
        match &p.constraint {
            Some(c) if self.shared_grid => c.at_pair(&p.objective, x, y),
            _ => (p.zc(x, y), p.zd(x, y)),
        }
    }

    /// How far entry `en`'s point has moved horizontally from its root position.
    #[inline]
    pub fn drift_of(&self, en: &Entry) -> f64 {
        let r = &self.pts[en.idx as usize];
        let (dx, dy) = (en.pos.x - r.x, en.pos.y - r.y);
        (dx * dx + dy * dy).sqrt()
    }

    /// C* of the root state.
    pub fn cost(&self, lambda: f64) -> f64 {
        self.e.iter().map(|&x| point_cost(x, lambda)).sum()
    }

    /// The point a root draw `v` in [0, total weight) lands on: the first i with
    /// cum[i + 1] > v (the last point if rounding leaves none), as a binary search of
    /// `cum` gives it.
    #[inline]
    pub fn draw(&self, v: f64) -> usize {
        let cum = &self.cum[..];
        let n = cum.len() - 1;
        let mut i = self.guide.start(v);
        // From any start the answer of the monotone search is the same: step down while
        // the point before also exceeds v, up while this one does not.
        while i > 0 && cum[i] > v {
            i -= 1;
        }
        while i < n && cum[i + 1] <= v {
            i += 1;
        }
        i.min(n.saturating_sub(1))
    }
}

/// A guide table for draws from cumulative weights (Chen and Asau): bucket j of n equal
/// slices of the total holds the answer for the slice's low end, so a draw starts a step
/// or two from its point instead of binary-searching all of them.
#[derive(Debug, Clone)]
pub(super) struct Guide {
    start: Vec<u32>,
    scale: f64,
}

impl Guide {
    /// The guide of `cum` (len n + 1, cum[0] = 0, non-decreasing).
    pub fn new(cum: &[f64]) -> Self {
        let n = cum.len().saturating_sub(1).max(1);
        let total = cum.last().copied().unwrap_or(0.0);
        let scale = if total > 0.0 && total.is_finite() {
            n as f64 / total
        } else {
            0.0
        };
        let start = (0..n)
            .map(|j| {
                let lo = j as f64 / scale;
                cum.get(1..).map_or(0, |c| c.partition_point(|&c| c <= lo)) as u32
            })
            .collect();
        Guide { start, scale }
    }

    /// A start for the draw `v` (any start gives the same answer; a good one is close).
    #[inline]
    fn start(&self, v: f64) -> usize {
        let j = (v * self.scale) as usize;
        self.start
            .get(j.min(self.start.len() - 1))
            .map_or(0, |&s| s as usize)
    }
}
