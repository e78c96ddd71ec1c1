//! Plan quality metrics (docs/model.md section 4): errors against the objective, the constraint,
//! volumes, tolerance bands, an error histogram and the chamfer distance.

use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::model::{Problem, Surface};

/// Default overcut weight lambda of the cost C*.
pub const DEFAULT_LAMBDA: f64 = 2.0;
/// Histogram bin width, mm.
pub const HISTOGRAM_BIN: f64 = 0.25;
/// At most this many bins; wider bins beyond it.
pub const HISTOGRAM_MAX_BINS: usize = 400;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Histogram {
    /// Bin edges in mm, `counts.len() + 1` of them.
    pub edges: Vec<f64>,
    pub counts: Vec<u64>,
}

/// Every metric of docs/model.md section 4 for one surface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub mse: f64,
    pub rmse: f64,
    pub max_abs_error: f64,
    pub cost: f64,
    pub violating_points: usize,
    pub violation_fraction: f64,
    pub original_volume: f64,
    pub remaining_volume: f64,
    pub overcut_volume: f64,
    pub remaining_pct: f64,
    pub overcut_pct: f64,
    pub within_1mm: f64,
    pub within_2mm: f64,
    pub chamfer: f64,
    pub histogram: Histogram,
}

/// Cost C* of one point's error e: undercut squared, overcut squared times lambda.
#[inline]
pub fn point_cost(e: f64, lambda: f64) -> f64 {
    if e >= 0.0 {
        e * e
    } else {
        lambda * e * e
    }
}

/// Errors e = z - z_d(x, y) of every point.
pub fn errors(problem: &Problem, s: &Surface) -> Vec<f64> {
    s.points
        .iter()
        .map(|p| p.z - problem.zd(p.x, p.y))
        .collect()
}

/// C* of a surface.
pub fn cost(problem: &Problem, s: &Surface, lambda: f64) -> f64 {
    s.points
        .iter()
        .map(|p| point_cost(p.z - problem.zd(p.x, p.y), lambda))
        .sum()
}

/// Number of points that lie below the constraint.
pub fn violating_points(problem: &Problem, s: &Surface) -> usize {
    s.points
        .iter()
        .filter(|p| problem.violates(p.x, p.y, p.z))
        .count()
}

/// All metrics of `now`, a surface reached from `start` by cuts (same points, same order).
pub fn evaluate(problem: &Problem, start: &Surface, now: &Surface, lambda: f64) -> Metrics {
    let n = now.len().max(1) as f64;
    let err = errors(problem, now);
    let cells = &problem.cells;
    let mut sq = 0.0;
    let mut c = 0.0;
    let mut max_abs: f64 = 0.0;
    let (mut rem, mut over, mut orig) = (0.0, 0.0, 0.0);
    let (mut w1, mut w2) = (0usize, 0usize);
    let mut hist_e = Vec::new();
    for (k, &e) in err.iter().enumerate() {
        sq += e * e;
        c += point_cost(e, lambda);
        max_abs = max_abs.max(e.abs());
        let cell = cells.get(k).copied().unwrap_or(0.0);
        rem += e.max(0.0) * cell;
        over += (-e).max(0.0) * cell;
        let p0 = &start.points[k];
        let zd0 = problem.zd(p0.x, p0.y);
        orig += (p0.z - zd0).max(0.0) * cell;
        w1 += (e.abs() <= 1.0) as usize;
        w2 += (e.abs() <= 2.0) as usize;
        if now.points[k] != *p0 || zd0 < p0.z {
            hist_e.push(e);
        }
    }
    let viol = violating_points(problem, now);
    let pct = |v: f64| if orig > 0.0 { 100.0 * v / orig } else { 0.0 };
    Metrics {
        mse: sq / n,
        rmse: (sq / n).sqrt(),
        max_abs_error: max_abs,
        cost: c,
        violating_points: viol,
        violation_fraction: viol as f64 / n,
        original_volume: orig,
        remaining_volume: rem,
        overcut_volume: over,
        remaining_pct: pct(rem),
        overcut_pct: pct(over),
        within_1mm: w1 as f64 / n,
        within_2mm: w2 as f64 / n,
        chamfer: chamfer(&now.points, &objective_points(problem)),
        histogram: histogram(&hist_e),
    }
}

/// The objective surface sampled on its own grid.
pub fn objective_points(problem: &Problem) -> Vec<Point3<f64>> {
    (0..problem.len())
        .map(|k| {
            let (x, y) = problem.grid.position(k);
            Point3::new(x, y, problem.objective.values[k])
        })
        .collect()
}

/// Fixed 0.25 mm bins aligned on multiples of the width (widened past 400 bins). Non-finite
/// values are left out; the bin count is computed in f64 so no spread can overflow it.
pub fn histogram(e: &[f64]) -> Histogram {
    let finite: Vec<f64> = e.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() {
        return Histogram {
            edges: vec![],
            counts: vec![],
        };
    }
    let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mut width = HISTOGRAM_BIN;
    let bins = |w: f64| (hi / w).floor() - (lo / w).floor() + 1.0;
    while bins(width) > HISTOGRAM_MAX_BINS as f64 {
        width *= 2.0;
    }
    let start = (lo / width).floor() * width;
    let nb = (bins(width) as usize).clamp(1, HISTOGRAM_MAX_BINS);
    let mut counts = vec![0u64; nb];
    for &v in &finite {
        let i = ((v - start) / width).floor().clamp(0.0, (nb - 1) as f64) as usize;
        counts[i] += 1;
    }
    let edges = (0..=nb).map(|i| start + i as f64 * width).collect();
    Histogram { edges, counts }
}

/// Symmetric chamfer distance: (mean_a min_b |a-b| + mean_b min_a |a-b|) / 2.
pub fn chamfer(a: &[Point3<f64>], b: &[Point3<f64>]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return 0.0;
    }
    (mean_nearest(a, b) + mean_nearest(b, a)) / 2.0
}

/// Mean over `a` of the distance to the nearest point of `b`: a sweep over `b` sorted by x
/// that stops once the x gap alone exceeds the best distance found.
fn mean_nearest(a: &[Point3<f64>], b: &[Point3<f64>]) -> f64 {
    let mut sorted: Vec<Point3<f64>> = b.to_vec();
    sorted.sort_by(|p, q| p.x.total_cmp(&q.x));
    let xs: Vec<f64> = sorted.iter().map(|p| p.x).collect();
    // The distances in parallel, their sum in order: rayon's own sum adds in an order that
    // depends on which thread stole what, and the same plan then scored a different last
    // bit from run to run (seen as a flaky multi-instance equality test).
    let nearest: Vec<f64> = a
        .par_iter()
        .map(|p| {
            let start = xs.partition_point(|&x| x < p.x);
            let mut best = f64::INFINITY;
            let mut i = start;
            while i < sorted.len() {
                let dx = sorted[i].x - p.x;
                if dx * dx >= best {
                    break;
                }
                best = best.min((sorted[i] - p).norm_squared());
                i += 1;
            }
            let mut i = start;
            while i > 0 {
                i -= 1;
                let dx = p.x - sorted[i].x;
                if dx * dx >= best {
                    break;
                }
                best = best.min((sorted[i] - p).norm_squared());
            }
            best.sqrt()
        })
        .collect();
    nearest.iter().sum::<f64>() / a.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn chamfer_is_the_same_on_any_number_of_threads() {
        let a: Vec<Point3<f64>> = (0..5000)
            .map(|i| {
                let t = i as f64 * 0.013;
                Point3::new(t.sin() * 7.0, t.cos() * 3.0, (t * 3.1).sin())
            })
            .collect();
        let b: Vec<Point3<f64>> = a
            .iter()
            .map(|p| p + Vector3::new(0.01, -0.02, 0.3))
            .collect();
        let on = |n: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .expect("a pool")
                .install(|| chamfer(&a, &b))
                .to_bits()
        };
        let one = on(1);
        for n in [2, 3, 4, 7] {
            assert_eq!(on(n), one, "{n} threads");
        }
    }

    #[test]
    fn chamfer_matches_brute_force() {
        let a: Vec<Point3<f64>> = (0..200)
            .map(|i| {
                let t = i as f64 * 0.37;
                Point3::new(t.sin() * 3.0, (t * 1.3).cos(), (t * 0.7).sin())
            })
            .collect();
        let b: Vec<Point3<f64>> = (0..150)
            .map(|i| {
                let t = i as f64 * 0.53;
                Point3::new(t.cos() * 2.0, t.sin(), 0.2 * t.cos())
            })
            .collect();
        let brute = |a: &[Point3<f64>], b: &[Point3<f64>]| -> f64 {
            a.iter()
                .map(|p| {
                    b.iter()
                        .map(|q| (p - q).norm())
                        .fold(f64::INFINITY, f64::min)
                })
                .sum::<f64>()
                / a.len() as f64
        };
        let want = (brute(&a, &b) + brute(&b, &a)) / 2.0;
        assert!((chamfer(&a, &b) - want).abs() < 1e-12);
    }

    #[test]
    fn histogram_survives_any_spread() {
        let h = histogram(&[-1e300, 0.0, 1e300, f64::NAN, f64::INFINITY]);
        assert_eq!(h.counts.iter().sum::<u64>(), 3);
        assert!(h.counts.len() <= HISTOGRAM_MAX_BINS);
        assert_eq!(histogram(&[f64::NAN]).counts.len(), 0);
    }

    #[test]
    fn histogram_counts_every_value() {
        let e = [-0.6, -0.1, 0.0, 0.1, 0.24, 0.26, 1.9];
        let h = histogram(&e);
        assert_eq!(h.counts.iter().sum::<u64>(), e.len() as u64);
        assert_eq!(h.edges.len(), h.counts.len() + 1);
        assert!(h.edges[0] <= -0.6 && *h.edges.last().unwrap() >= 1.9);
    }
}
