//! What a depth sensor sees (docs/model.md, "The sensor"): heights on the grid, the visible
//! top of the surface, some of them missing. Points are Lagrangian and an angled cut moves
//! them sideways, so a height map does not say where each point went, and it cannot see a
//! point that a cut pushed under the surface. [`Envelope`] is that visible top of a point
//! surface; [`Observation`] is a measurement as points or as heights.

use crate::model::grid::Grid;
use crate::model::Surface;

/// A measurement after a cut (or a batch of cuts).
#[derive(Debug, Clone, PartialEq)]
pub enum Observation {
    /// The surface points themselves, in grid order (a tracking sensor, or the simulator).
    Points(Surface),
    /// Heights on the problem's grid, row-major; None where the sensor saw nothing.
    Heights(Vec<Option<f64>>),
}

impl From<Surface> for Observation {
    fn from(s: Surface) -> Self {
        Observation::Points(s)
    }
}

impl Observation {
    /// The measured points; for heights, the grid's nodes at the seen heights, those that
    /// were not seen at `fill`'s height for them.
    pub fn surface(&self, grid: &Grid, fill: impl Fn(usize) -> f64) -> Surface {
        match self {
            Observation::Points(s) => s.clone(),
            Observation::Heights(z) => {
                let z: Vec<f64> = z
                    .iter()
                    .enumerate()
                    .map(|(i, v)| v.unwrap_or_else(|| fill(i)))
                    .collect();
                Surface::from_grid(grid, &z)
            }
        }
    }
}

/// A point lies on the visible surface when nothing is above it by more than this, mm.
pub const VISIBLE_TOL: f64 = 1e-6;

/// The upper envelope of a point surface over the plane: the height a ray from above hits
/// first at each (x, y). The surface is the polyline through the points in grid order
/// (2-D) or the grid's cells, each split into two triangles (3-D); elements are bucketed by
/// the grid cells their footprint covers, so a query looks at a few.
pub struct Envelope {
    xs: Vec<f64>,
    ys: Vec<f64>,
    /// Corners of each element: a segment's third corner repeats its second.
    elements: Vec<[[f64; 3]; 3]>,
    /// Element ids per bucket, row-major over (x cells, y cells).
    buckets: Vec<Vec<u32>>,
}

impl Envelope {
    pub fn new(s: &Surface, grid: &Grid) -> Envelope {
        let xs = grid.x.clone();
        let ys = grid.y.clone().unwrap_or_else(|| vec![0.0]);
        let (nx, ny) = (xs.len(), ys.len());
        let p = |k: usize| {
            let q = &s.points[k];
            [q.x, q.y, q.z]
        };
        let mut elements = Vec::new();
        if s.len() == nx * ny {
            if ny == 1 {
                for i in 0..nx.saturating_sub(1) {
                    elements.push([p(i), p(i + 1), p(i + 1)]);
                }
            } else {
                for iy in 0..ny - 1 {
                    for ix in 0..nx.saturating_sub(1) {
                        let k = iy * nx + ix;
                        elements.push([p(k), p(k + 1), p(k + nx + 1)]);
                        elements.push([p(k), p(k + nx + 1), p(k + nx)]);
                    }
                }
            }
        }
        let mut env = Envelope {
            buckets: vec![Vec::new(); cells(nx) * cells(ny)],
            xs,
            ys,
            elements,
        };
        for (id, e) in env.elements.iter().enumerate() {
            let lo = |a: usize| e.iter().map(|c| c[a]).fold(f64::INFINITY, f64::min);
            let hi = |a: usize| e.iter().map(|c| c[a]).fold(f64::NEG_INFINITY, f64::max);
            let (x0, x1) = (cell(&env.xs, lo(0)), cell(&env.xs, hi(0)));
            let (y0, y1) = (cell(&env.ys, lo(1)), cell(&env.ys, hi(1)));
            let w = cells(env.xs.len());
            for iy in y0..=y1 {
                for ix in x0..=x1 {
                    env.buckets[iy * w + ix].push(id as u32);
                }
            }
        }
        env
    }

    /// The visible height at (x, y) (y ignored in 2-D); None where no element lies above.
    pub fn at(&self, x: f64, y: f64) -> Option<f64> {
        let w = cells(self.xs.len());
        let b = cell(&self.ys, y) * w + cell(&self.xs, x);
        let three = self.ys.len() > 1;
        self.buckets[b]
            .iter()
            .filter_map(|&id| {
                let e = &self.elements[id as usize];
                if three {
                    triangle_at(e, x, y)
                } else {
                    segment_at(e, x)
                }
            })
            .reduce(f64::max)
    }

    /// The visible height at every grid node, row-major.
    pub fn on_grid(&self, grid: &Grid) -> Vec<Option<f64>> {
        (0..grid.len())
            .map(|k| {
                let (x, y) = grid.position(k);
                self.at(x, y)
            })
            .collect()
    }

    /// Whether point `p` lies under the visible surface (by more than [`VISIBLE_TOL`]).
    pub fn hides(&self, p: &nalgebra::Point3<f64>) -> bool {
        self.at(p.x, p.y).is_some_and(|top| top > p.z + VISIBLE_TOL)
    }
}

/// Cells of an axis of `n` nodes (one for a single node).
fn cells(n: usize) -> usize {
    n.saturating_sub(1).max(1)
}

/// The cell of `v` on axis `a`, clamped to the axis.
fn cell(a: &[f64], v: f64) -> usize {
    let n = cells(a.len());
    a.partition_point(|&t| t <= v).saturating_sub(1).min(n - 1)
}

/// Height of segment `e` (corners 0 and 1) above `x`, if its footprint holds `x`.
fn segment_at(e: &[[f64; 3]; 3], x: f64) -> Option<f64> {
    let (a, b) = (e[0], e[1]);
    let (lo, hi) = (a[0].min(b[0]), a[0].max(b[0]));
    if x < lo || x > hi {
        return None;
    }
    let dx = b[0] - a[0];
    if dx.abs() <= 1e-12 {
        return Some(a[2].max(b[2]));
    }
    let t = (x - a[0]) / dx;
    Some(a[2] + t * (b[2] - a[2]))
}

/// Height of triangle `e` above (x, y), if its footprint holds the point.
fn triangle_at(e: &[[f64; 3]; 3], x: f64, y: f64) -> Option<f64> {
    let [a, b, c] = *e;
    let det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1]);
    if det.abs() <= 1e-14 {
        return None;
    }
    let l1 = ((b[1] - c[1]) * (x - c[0]) + (c[0] - b[0]) * (y - c[1])) / det;
    let l2 = ((c[1] - a[1]) * (x - c[0]) + (a[0] - c[0]) * (y - c[1])) / det;
    let l3 = 1.0 - l1 - l2;
    const EPS: f64 = -1e-9;
    (l1 >= EPS && l2 >= EPS && l3 >= EPS).then(|| l1 * a[2] + l2 * b[2] + l3 * c[2])
}

#[cfg(test)]
#[path = "sensor/tests.rs"]
mod tests;
