//! The tissue surface as a Lagrangian point cloud (docs/model.md section 1) and the cut that moves it.

use nalgebra::Point3;

use super::beam::{Cut, CutKernel, Laser, Tissue};
use super::grid::Grid;

/// The air-tissue boundary: one point per grid node, in grid order (row-major). Points keep
/// their identity as cuts move them (an angled cut moves points sideways as well as down).
#[derive(Debug, Clone, PartialEq)]
pub struct Surface {
    pub points: Vec<Point3<f64>>,
}

impl Surface {
    /// Surface with heights `z` (row-major, one per grid point) on the grid's nodes.
    pub fn from_grid(grid: &Grid, z: &[f64]) -> Self {
        let points = (0..grid.len())
            .map(|k| {
                let (x, y) = grid.position(k);
                Point3::new(x, y, z[k])
            })
            .collect();
        Surface { points }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Applies one cut to every point, each from its pre-cut position (paper eq. 1).
    pub fn apply(&mut self, cut: &Cut, tissue: &Tissue, laser: &Laser) {
        let k = CutKernel::new(cut, tissue, laser);
        if k.radius <= 0.0 {
            return;
        }
        for p in &mut self.points {
            *p = k.displace(p);
        }
    }

    /// Applies cuts in order.
    pub fn apply_all<'a>(
        &mut self,
        cuts: impl IntoIterator<Item = &'a Cut>,
        tissue: &Tissue,
        laser: &Laser,
    ) {
        for c in cuts {
            self.apply(c, tissue, laser);
        }
    }

    /// Points as `[x, y, z]` triples, the JSON shape.
    pub fn to_triples(&self) -> Vec<[f64; 3]> {
        self.points.iter().map(|p| [p.x, p.y, p.z]).collect()
    }

    pub fn from_triples(t: &[[f64; 3]]) -> Self {
        Surface {
            points: t.iter().map(|a| Point3::new(a[0], a[1], a[2])).collect(),
        }
    }
}
