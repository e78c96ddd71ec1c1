//! A label map in memory: two bits per voxel (target, avoid) and the affine that places the
//! voxels in the patient. Columns are walked through the voxel boxes exactly, with a 3-D DDA
//! in voxel index space, where the boxes of any affine (oblique, sheared, flipped) are unit
//! cubes.

use nalgebra::{Matrix3, Vector3};

use super::columns::{Anatomy, Region};
use super::nifti::NiftiInfo;

/// Mask bit of a target voxel.
pub(crate) const TARGET: u8 = 1;
/// Mask bit of an avoid voxel.
pub(crate) const AVOID: u8 = 2;

/// A label map reduced to what planning needs: for each voxel, whether it is target and/or
/// avoid, and where the voxel sits in the patient.
pub struct LabelMap {
    pub(crate) dims: [usize; 3],
    pub(crate) mask: Vec<u8>,
    /// Voxel index (i, j, k) -> patient LPS: `m * ijk + b`.
    pub(crate) m: Matrix3<f64>,
    pub(crate) b: Vector3<f64>,
    pub(crate) m_inv: Matrix3<f64>,
    /// Index bounding boxes of the two regions (inclusive), None when empty.
    pub(crate) bbox: [Option<[[usize; 2]; 3]>; 2],
    pub info: NiftiInfo,
    pub warnings: Vec<String>,
    /// Volume of the target in the image, mm^3.
    pub target_volume: f64,
}

/// The inclusive index box of the voxels with `bit`, None when there are none.
pub(crate) fn bounding_box(mask: &[u8], dims: [usize; 3], bit: u8) -> Option<[[usize; 2]; 3]> {
    let [nx, ny, nz] = dims;
    let mut bb = [[usize::MAX, 0]; 3];
    for k in 0..nz {
        for j in 0..ny {
            let row = &mask[(k * ny + j) * nx..(k * ny + j + 1) * nx];
            if let Some(i0) = row.iter().position(|v| v & bit != 0) {
                let i1 = row.iter().rposition(|v| v & bit != 0).unwrap_or(i0);
                for (a, (lo, hi)) in [(0, (i0, i1)), (1, (j, j)), (2, (k, k))] {
                    bb[a][0] = bb[a][0].min(lo);
                    bb[a][1] = bb[a][1].max(hi);
                }
            }
        }
    }
    (bb[0][0] != usize::MAX).then_some(bb)
}

fn bit(r: Region) -> u8 {
    match r {
        Region::Target => TARGET,
        Region::Avoid => AVOID,
    }
}

impl LabelMap {
    fn index(&self, c: [usize; 3]) -> usize {
        c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])
    }

    /// Walks the voxel boxes that `q(t) = q0 + t d` (index space) passes for t from `t_from`
    /// to `t_to`, in that order, and returns the t where it first enters a box with `bit`.
    fn first_hit(
        &self,
        bit: u8,
        q0: Vector3<f64>,
        d: Vector3<f64>,
        t_from: f64,
        t_to: f64,
    ) -> Option<f64> {
        let sigma = if t_to >= t_from { 1.0 } else { -1.0 };
        let len = (t_to - t_from).abs();
        // Box coordinates: voxel i spans [i, i + 1].
        let g0 = q0 + d * t_from + Vector3::repeat(0.5);
        let dir = d * sigma;
        let (mut s0, mut s1) = (0.0f64, len);
        for a in 0..3 {
            let n = self.dims[a] as f64;
            if dir[a].abs() < 1e-12 {
                if !(g0[a] >= 0.0 && g0[a] <= n) {
                    return None;
                }
            } else {
                let (x, y) = ((0.0 - g0[a]) / dir[a], (n - g0[a]) / dir[a]);
                s0 = s0.max(x.min(y));
                s1 = s1.min(x.max(y));
            }
        }
        if s0.is_nan() || s1.is_nan() || s0 > s1 {
            return None;
        }
        let p = g0 + dir * s0;
        let mut cell = [0usize; 3];
        let mut next = [f64::INFINITY; 3];
        let mut delta = [f64::INFINITY; 3];
        for a in 0..3 {
            let c = p[a].floor().clamp(0.0, self.dims[a] as f64 - 1.0);
            cell[a] = c as usize;
            if dir[a] >= 1e-12 {
                next[a] = s0 + (c + 1.0 - p[a]) / dir[a];
                delta[a] = 1.0 / dir[a];
            } else if dir[a] <= -1e-12 {
                next[a] = s0 + (c - p[a]) / dir[a];
                delta[a] = -1.0 / dir[a];
            }
        }
        let mut s = s0;
        let budget = self.dims.iter().sum::<usize>() + 8;
        for _ in 0..budget {
            if self.mask[self.index(cell)] & bit != 0 {
                return Some(t_from + sigma * s);
            }
            let a = (0..3).fold(0, |m, i| if next[i] < next[m] { i } else { m });
            if next[a].is_nan() || next[a] > s1 {
                return None;
            }
            s = next[a];
            next[a] += delta[a];
            if dir[a] > 0.0 {
                cell[a] += 1;
                if cell[a] >= self.dims[a] {
                    return None;
                }
            } else {
                if cell[a] == 0 {
                    return None;
                }
                cell[a] -= 1;
            }
        }
        None
    }
}

impl Anatomy for LabelMap {
    fn contains(&self, region: Region, p: &Vector3<f64>) -> bool {
        let q = self.m_inv * (p - self.b);
        let mut c = [0usize; 3];
        for a in 0..3 {
            let r = q[a].round();
            if !(r >= 0.0 && r < self.dims[a] as f64) {
                return false;
            }
            c[a] = r as usize;
        }
        self.mask[self.index(c)] & bit(region) != 0
    }

    fn extent(&self, region: Region, dir: &Vector3<f64>) -> Option<(f64, f64)> {
        let bb = self.bbox[(bit(region) - 1) as usize]?;
        let col: [f64; 3] = std::array::from_fn(|c| self.m.column(c).dot(dir));
        let half = 0.5 * col.iter().map(|v| v.abs()).sum::<f64>();
        let base = self.b.dot(dir);
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let b = bit(region);
        for k in bb[2][0]..=bb[2][1] {
            for j in bb[1][0]..=bb[1][1] {
                let row = base + j as f64 * col[1] + k as f64 * col[2];
                for i in bb[0][0]..=bb[0][1] {
                    if self.mask[self.index([i, j, k])] & b != 0 {
                        let v = row + i as f64 * col[0];
                        lo = lo.min(v);
                        hi = hi.max(v);
                    }
                }
            }
        }
        Some((lo - half, hi + half))
    }

    fn lowest(&self, region: Region, o: &Vector3<f64>, w: &Vector3<f64>, t_lo: f64) -> Option<f64> {
        let (q0, d) = (self.m_inv * (o - self.b), self.m_inv * w);
        self.first_hit(bit(region), q0, d, t_lo, 0.0)
    }

    fn highest(
        &self,
        region: Region,
        o: &Vector3<f64>,
        w: &Vector3<f64>,
        t_lo: f64,
    ) -> Option<f64> {
        let (q0, d) = (self.m_inv * (o - self.b), self.m_inv * w);
        self.first_hit(bit(region), q0, d, 0.0, t_lo)
    }

    fn has_avoid(&self) -> bool {
        self.bbox[1].is_some()
    }
}
