//! From anatomy to a planning problem: the planning frame and its defaults, the grid, and the
//! column scan of docs/model.md section 7 (z_d, z_avoid, z_c for every grid node).
//!
//! The readers (NIfTI, RTSTRUCT) answer questions about regions in patient space through
//! [`Anatomy`]; this file knows nothing of file formats.

use nalgebra::Vector3;
use rayon::prelude::*;

use super::error::ImagingError;
use super::options::{FrameOption, GridOption, DEFAULT_CELL, DEFAULT_GRID_MARGIN};
use crate::model::problem::{Frame, MAX_POINTS};

/// The two regions an import distinguishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Region {
    /// The union of the target labels: tissue to remove.
    Target,
    /// The union of the avoid labels: organs at risk.
    Avoid,
}

/// A label oracle over patient space (LPS mm), answered exactly for the reader's geometry
/// (voxel boxes, or contour slabs). Columns are `o + t w`, t in `[t_lo, 0]`.
pub trait Anatomy: Sync {
    /// Whether patient point `p` lies in the region.
    fn contains(&self, region: Region, p: &Vector3<f64>) -> bool;
    /// The smallest and largest `p . a` over the region; None when it is empty.
    fn extent(&self, region: Region, a: &Vector3<f64>) -> Option<(f64, f64)>;
    /// The lowest t in `[t_lo, 0]` at which `o + t w` lies in the region.
    fn lowest(&self, region: Region, o: &Vector3<f64>, w: &Vector3<f64>, t_lo: f64) -> Option<f64>;
    /// The highest t in `[t_lo, 0]` at which `o + t w` lies in the region.
    fn highest(&self, region: Region, o: &Vector3<f64>, w: &Vector3<f64>, t_lo: f64)
        -> Option<f64>;
    /// Whether the file holds any avoid region at all.
    fn has_avoid(&self) -> bool;
}

pub(crate) fn v3(a: [f64; 3]) -> Vector3<f64> {
    Vector3::new(a[0], a[1], a[2])
}

/// The frame's axes as vectors.
pub(crate) fn axes(f: &Frame) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    (v3(f.origin), v3(f.u), v3(f.v), v3(f.w()))
}

/// The frame of the options, defaults filled in from the target (docs/model.md 7): u, v
/// along patient x and y; the origin at the centre of the target's extent in u and v and at
/// its top in w.
pub fn resolve_frame(opt: Option<&FrameOption>, anat: &dyn Anatomy) -> Result<Frame, ImagingError> {
    let opt = opt.cloned().unwrap_or_default();
    let u = opt.u.unwrap_or([1.0, 0.0, 0.0]);
    let v = opt.v.unwrap_or([0.0, 1.0, 0.0]);
    if let Some(origin) = opt.origin {
        return Ok(Frame { origin, u, v });
    }
    let f = Frame {
        origin: [0.0; 3],
        u,
        v,
    };
    let (_, u, v, w) = axes(&f);
    let ext = |a: &Vector3<f64>| anat.extent(Region::Target, a).ok_or_else(empty_target);
    let (u0, u1) = ext(&u)?;
    let (v0, v1) = ext(&v)?;
    let (_, w1) = ext(&w)?;
    let o = u * ((u0 + u1) / 2.0) + v * ((v0 + v1) / 2.0) + w * w1;
    Ok(Frame {
        origin: [o.x, o.y, o.z],
        u: f.u,
        v: f.v,
    })
}

pub(crate) fn empty_target() -> ImagingError {
    ImagingError::invalid(
        "target",
        "the target is empty: no voxel or contour holds it",
    )
}

/// Evenly spaced nodes `cell` apart, centred on `[lo, hi]` and covering it.
pub fn centred_axis(lo: f64, hi: f64, cell: f64) -> Vec<f64> {
    let n = (((hi - lo) / cell) - 1e-9).ceil().max(1.0) as usize + 1;
    let mid = (lo + hi) / 2.0;
    let half = (n - 1) as f64 / 2.0;
    (0..n)
        .map(|i| {
            let x = mid + (i as f64 - half) * cell;
            (x * 1e9).round() / 1e9
        })
        .collect()
}

/// The options' grid, or the default one: the target's extent in u and v (relative to the
/// origin) grown by 3 mm on each side, 0.5 mm cells.
pub fn resolve_grid(
    opt: Option<&GridOption>,
    frame: &Frame,
    anat: &dyn Anatomy,
) -> Result<GridOption, ImagingError> {
    if let Some(g) = opt {
        return Ok(g.clone());
    }
    let (o, u, v, _) = axes(frame);
    let ext = |a: &Vector3<f64>| anat.extent(Region::Target, a).ok_or_else(empty_target);
    let (u0, u1) = ext(&u)?;
    let (v0, v1) = ext(&v)?;
    let (ou, ov) = (o.dot(&u), o.dot(&v));
    let m = DEFAULT_GRID_MARGIN;
    let lo_hi = [(u0 - ou - m, u1 - ou + m), (v0 - ov - m, v1 - ov + m)];
    let n: Vec<f64> = lo_hi
        .iter()
        .map(|(lo, hi)| ((hi - lo) / DEFAULT_CELL).ceil() + 1.0)
        .collect();
    if n[0] * n[1] > MAX_POINTS as f64 {
        return Err(ImagingError::too_large(
            "grid",
            format!(
                "the target's extent ({:.1} x {:.1} mm) needs a default grid of {} x {} = {} points, more than the {MAX_POINTS} allowed: give a coarser grid",
                u1 - u0,
                v1 - v0,
                n[0],
                n[1],
                n[0] * n[1]
            ),
        ));
    }
    Ok(GridOption {
        x: centred_axis(lo_hi[0].0, lo_hi[0].1, DEFAULT_CELL),
        y: centred_axis(lo_hi[1].0, lo_hi[1].1, DEFAULT_CELL),
    })
}

/// What the column scan found, row-major (`k = iy * nx + ix`).
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    pub zd: Vec<f64>,
    pub zc: Vec<f64>,
    /// z_avoid of each column; None where the column meets no avoid region (above the
    /// depth that could matter).
    pub z_avoid: Vec<Option<f64>>,
    /// Columns whose floor rises above their objective: target left there is unreachable.
    pub unreachable: usize,
    /// Columns that meet the target.
    pub hits: usize,
}

/// The column scan: for node (x, y), `p(t) = origin + x u + y v + t w`, t <= 0;
/// z_d = lowest t in the target (0 if none), z_avoid = highest t in an avoid region,
/// z_c = min(0, max(z_d - floor_margin, z_avoid + avoid_margin)).
pub fn scan(
    anat: &dyn Anatomy,
    frame: &Frame,
    grid: &GridOption,
    floor_margin: f64,
    avoid_margin: f64,
) -> Result<Scan, ImagingError> {
    let (o, u, v, w) = axes(frame);
    // Below the target's bottom (and the margins under it) nothing changes z_d or z_c.
    let bottom = anat
        .extent(Region::Target, &w)
        .map(|(lo, _)| lo - o.dot(&w))
        .ok_or_else(empty_target)?;
    let t_lo_target = bottom.min(0.0) - 1.0;
    let t_lo_avoid = t_lo_target - floor_margin - avoid_margin;
    let with_avoid = anat.has_avoid();
    let nx = grid.x.len();
    let cols: Vec<(f64, f64, Option<f64>)> = (0..nx * grid.y.len())
        .into_par_iter()
        .map(|k| {
            let p = o + u * grid.x[k % nx] + v * grid.y[k / nx];
            let zd = anat
                .lowest(Region::Target, &p, &w, t_lo_target)
                .unwrap_or(0.0)
                .min(0.0);
            let za = if with_avoid {
                anat.highest(Region::Avoid, &p, &w, t_lo_avoid)
            } else {
                None
            };
            let zc = match za {
                None => zd - floor_margin,
                Some(a) => (zd - floor_margin).max(a + avoid_margin).min(0.0),
            };
            (zd, zc, za)
        })
        .collect();
    let hits = cols.iter().filter(|c| c.0 < 0.0).count();
    if hits == 0 {
        return Err(ImagingError::invalid(
            "target",
            "the target is empty on this grid: no column of the grid meets it below the frame's z = 0 plane",
        ));
    }
    let unreachable = cols
        .iter()
        .filter(|c| c.0 < 0.0 && c.1 > c.0 + 1e-9)
        .count();
    Ok(Scan {
        zd: cols.iter().map(|c| c.0).collect(),
        zc: cols.iter().map(|c| c.1).collect(),
        z_avoid: cols.iter().map(|c| c.2).collect(),
        unreachable,
        hits,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centred_axes_cover_their_interval() {
        let a = centred_axis(-3.2, 4.1, 0.5);
        assert!(a[0] <= -3.2 && *a.last().unwrap() >= 4.1);
        assert!((a[1] - a[0] - 0.5).abs() < 1e-9);
        assert!(((a[0] + a.last().unwrap()) / 2.0 - 0.45).abs() < 1e-9);
        let s = centred_axis(-5.0, 5.0, 0.5);
        assert_eq!(s.len(), 21);
        assert_eq!(s[10], 0.0);
    }
}
