//! Sections of a label volume by the source's contour planes, as closed polygons in patient
//! space (docs/model.md 7.1): the RTSTRUCT export's contours.
//!
//! Each plane is sampled on a raster of pixels; a pixel takes the label of the voxel that
//! holds its centre. Where the plane is a layer of the volume (its normal is the frame's w),
//! the raster is the grid itself, so the section is exact. The boundary of each label's
//! pixels is traced into loops along pixel edges, outer boundaries counter-clockwise and
//! holes clockwise about the plane's normal, so that the even-odd interior of a plane's
//! loops is exactly its pixels.

use std::collections::HashMap;

use nalgebra::Vector3;

use super::LabelVolume;
use crate::imaging::columns::axes;
use crate::imaging::error::ImagingError;
use crate::model::source::SourcePlanes;

/// Most planes one export cuts.
pub const MAX_PLANES: usize = 20_000;
/// Most raster pixels on one plane (an oblique plane is sampled at the finest voxel size).
pub const MAX_PLANE_PIXELS: usize = 1 << 24;

/// One label's section by one plane: closed loops of patient LPS points.
#[derive(Debug, Clone, PartialEq)]
pub struct Section {
    pub label: u8,
    /// Offset of the plane along the source's normal, mm.
    pub offset: f64,
    pub loops: Vec<Vec<[f64; 3]>>,
}

/// The planes' offsets over `[lo, hi]`: the source's own, continued beyond its first and
/// last at its median spacing (`fallback` where it lists a single plane).
pub fn plane_offsets(
    planes: &SourcePlanes,
    lo: f64,
    hi: f64,
    fallback: f64,
) -> Result<Vec<f64>, ImagingError> {
    let o = &planes.offsets;
    let mut gaps: Vec<f64> = o.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    let s = gaps.get(gaps.len() / 2).copied().unwrap_or(fallback);
    let (first, last) = (o[0], o[o.len() - 1]);
    let count = |a: f64, b: f64| ((b - a) / s).max(0.0).ceil();
    if count(lo, first) + count(last, hi) + o.len() as f64 > MAX_PLANES as f64 {
        return Err(ImagingError::too_large(
            "source.planes",
            format!("the result spans more than {MAX_PLANES} of the source's {s:.3} mm planes"),
        ));
    }
    let mut out = Vec::new();
    let mut d = first - s;
    while d >= lo - 1e-9 {
        out.push(d);
        d -= s;
    }
    out.reverse();
    out.extend(
        o.iter()
            .copied()
            .filter(|d| *d >= lo - 1e-9 && *d <= hi + 1e-9),
    );
    let mut d = last + s;
    while d <= hi + 1e-9 {
        out.push(d);
        d += s;
    }
    Ok(out)
}

/// Where a plane's raster lies: pixel (c, r) has corners `p0 + c ea + r eb` to
/// `p0 + (c + 1) ea + (r + 1) eb`.
struct Raster {
    p0: Vector3<f64>,
    ea: Vector3<f64>,
    eb: Vector3<f64>,
    w: usize,
    h: usize,
}

/// The label of the voxel that holds patient point `p` (0 outside the volume).
fn label_at(vol: &LabelVolume, p: &Vector3<f64>) -> u8 {
    let (o, u, v, w) = axes(&vol.frame);
    let q = p - o;
    let [nx, ny, nz] = vol.dims;
    let [dx, dy, dz] = vol.spacing;
    // A plane on a layer boundary (the source's planes often are) takes the layer above
    // it, whatever the rounding.
    let idx = |t: f64, t0: f64, d: f64, n: usize| {
        let i = ((t - t0) / d + 0.5 + 1e-7).floor();
        (i >= 0.0 && i < n as f64).then_some(i as usize)
    };
    match (
        idx(q.dot(&u), vol.x0, dx, nx),
        idx(q.dot(&v), vol.y0, dy, ny),
        idx(q.dot(&w), vol.z0, dz, nz),
    ) {
        (Some(i), Some(j), Some(k)) => vol.labels[i + nx * (j + ny * k)],
        _ => 0,
    }
}

/// The volume's eight box corners in patient space.
fn corners(vol: &LabelVolume) -> Vec<Vector3<f64>> {
    let (o, u, v, w) = axes(&vol.frame);
    let [nx, ny, nz] = vol.dims;
    let [dx, dy, dz] = vol.spacing;
    let ext = |t0: f64, d: f64, n: usize| [t0 - d / 2.0, t0 + (n as f64 - 0.5) * d];
    let (xe, ye, ze) = (
        ext(vol.x0, dx, nx),
        ext(vol.y0, dy, ny),
        ext(vol.z0, dz, nz),
    );
    (0..8)
        .map(|c| o + u * xe[c & 1] + v * ye[c >> 1 & 1] + w * ze[c >> 2 & 1])
        .collect()
}

/// The extent of the volume's box along `n`.
pub fn extent_along(vol: &LabelVolume, n: &Vector3<f64>) -> (f64, f64) {
    corners(vol)
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(n.dot(p)), b.max(n.dot(p)))
        })
}

fn raster(vol: &LabelVolume, n: &Vector3<f64>, d: f64) -> Result<Raster, ImagingError> {
    let (o, u, v, w) = axes(&vol.frame);
    let [nx, ny, _] = vol.dims;
    let [dx, dy, dz] = vol.spacing;
    let nw = n.dot(&w);
    if nw.abs() > 1.0 - 1e-9 {
        // A layer: the raster is the grid, at the height where the plane crosses w.
        let t = (d - n.dot(&o)) / nw;
        let p0 = o + u * (vol.x0 - dx / 2.0) + v * (vol.y0 - dy / 2.0) + w * t;
        let (ea, eb) = if nw > 0.0 {
            (u * dx, v * dy)
        } else {
            (v * dy, u * dx)
        };
        let (w_, h_) = if nw > 0.0 { (nx, ny) } else { (ny, nx) };
        return Ok(Raster {
            p0,
            ea,
            eb,
            w: w_,
            h: h_,
        });
    }
    let a = {
        let t = u - n * u.dot(n);
        if t.norm() > 0.1 {
            t.normalize()
        } else {
            (v - n * v.dot(n)).normalize()
        }
    };
    let b = n.cross(&a);
    let px = dx.min(dy).min(dz);
    let cs = corners(vol);
    let span = |e: &Vector3<f64>| {
        cs.iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(e.dot(p)), hi.max(e.dot(p)))
            })
    };
    let ((alo, ahi), (blo, bhi)) = (span(&a), span(&b));
    let (wn, hn) = (((ahi - alo) / px).ceil(), ((bhi - blo) / px).ceil());
    if wn * hn > MAX_PLANE_PIXELS as f64 {
        return Err(ImagingError::too_large(
            "source.planes",
            format!(
                "an oblique section would take {wn} x {hn} pixels, more than {MAX_PLANE_PIXELS}"
            ),
        ));
    }
    Ok(Raster {
        p0: n * d + a * alo + b * blo,
        ea: a * px,
        eb: b * px,
        w: wn.max(1.0) as usize,
        h: hn.max(1.0) as usize,
    })
}

/// Every non-empty section of the labels 1..=3 by the given planes (unit normal `n`).
pub fn sections(
    vol: &LabelVolume,
    n: &Vector3<f64>,
    offsets: &[f64],
) -> Result<Vec<Section>, ImagingError> {
    let mut out = Vec::new();
    for &d in offsets {
        let r = raster(vol, n, d)?;
        let mut px = vec![0u8; r.w * r.h];
        for row in 0..r.h {
            for c in 0..r.w {
                let p = r.p0 + r.ea * (c as f64 + 0.5) + r.eb * (row as f64 + 0.5);
                px[c + r.w * row] = label_at(vol, &p);
            }
        }
        for label in 1..=3u8 {
            let mask: Vec<bool> = px.iter().map(|&l| l == label).collect();
            if !mask.iter().any(|&m| m) {
                continue;
            }
            let loops = trace(&mask, r.w, r.h)
                .into_iter()
                .map(|l| {
                    l.into_iter()
                        .map(|(c, row)| {
                            let p = r.p0 + r.ea * c as f64 + r.eb * row as f64;
                            [p.x, p.y, p.z]
                        })
                        .collect()
                })
                .collect();
            out.push(Section {
                label,
                offset: d,
                loops,
            });
        }
    }
    Ok(out)
}

/// The boundary loops of the set pixels of a `w` x `h` mask, as pixel-corner coordinates:
/// each set pixel lies on the left of every edge (outer loops counter-clockwise, holes
/// clockwise); where two pixels meet only at a corner their loops touch there without
/// crossing. Collinear corners are dropped.
pub fn trace(mask: &[bool], w: usize, h: usize) -> Vec<Vec<(i64, i64)>> {
    let set = |c: i64, r: i64| {
        c >= 0
            && r >= 0
            && (c as usize) < w
            && (r as usize) < h
            && mask[c as usize + w * r as usize]
    };
    // Directed edges, keyed by their start corner.
    let mut out_edges: HashMap<(i64, i64), Vec<(i64, i64)>> = HashMap::new();
    for r in 0..h as i64 {
        for c in 0..w as i64 {
            if !set(c, r) {
                continue;
            }
            let mut add = |a: (i64, i64), b: (i64, i64)| {
                out_edges.entry(a).or_default().push(b);
            };
            if !set(c, r - 1) {
                add((c, r), (c + 1, r));
            }
            if !set(c + 1, r) {
                add((c + 1, r), (c + 1, r + 1));
            }
            if !set(c, r + 1) {
                add((c + 1, r + 1), (c, r + 1));
            }
            if !set(c - 1, r) {
                add((c, r + 1), (c, r));
            }
        }
    }
    let mut starts: Vec<(i64, i64)> = out_edges.keys().copied().collect();
    starts.sort_unstable();
    let mut loops = Vec::new();
    for s in starts {
        while let Some(first) = out_edges.get_mut(&s).and_then(|v| v.pop()) {
            let mut pts = vec![s];
            let (mut prev, mut cur) = (s, first);
            while cur != s {
                pts.push(cur);
                let din = (cur.0 - prev.0, cur.1 - prev.1);
                let Some(cands) = out_edges.get_mut(&cur) else {
                    break;
                };
                // At a corner shared by two diagonal pixels, turn left: keep hugging the
                // pixel just walked around.
                let rank = |e: &(i64, i64)| {
                    let d = (e.0 - cur.0, e.1 - cur.1);
                    let cross = din.0 * d.1 - din.1 * d.0;
                    match cross.signum() {
                        1 => 0,
                        0 => 1,
                        _ => 2,
                    }
                };
                let Some(best) = (0..cands.len()).min_by_key(|&i| rank(&cands[i])) else {
                    break;
                };
                let next = cands.swap_remove(best);
                prev = cur;
                cur = next;
            }
            loops.push(simplify(pts));
        }
    }
    loops
}

/// Drops the corners where a loop goes straight on.
fn simplify(pts: Vec<(i64, i64)>) -> Vec<(i64, i64)> {
    let n = pts.len();
    (0..n)
        .filter(|&i| {
            let (a, b, c) = (pts[(i + n - 1) % n], pts[i], pts[(i + 1) % n]);
            (b.0 - a.0) * (c.1 - b.1) - (b.1 - a.1) * (c.0 - b.0) != 0
        })
        .map(|i| pts[i])
        .collect()
}

#[cfg(test)]
#[path = "sections_tests.rs"]
mod tests;
