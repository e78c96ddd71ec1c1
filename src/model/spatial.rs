//! "Which points lie near this beam?": one uniform bucket grid over the points' (x, y),
//! built once per planning round and queried with boxes. Both planners use it: the graph
//! search for the points a cut may move, the nonlinear planner for the points within a
//! crater radius of each cut location.
//!
//! A query visits the buckets row by row and, within a row, each bucket's points in index
//! order; the graph search sums costs in that order, so the order is part of the contract.

use nalgebra::Point3;

/// Points per bucket the grid aims for.
const POINTS_PER_BUCKET: f64 = 2.0;
/// Most buckets along one axis (a memory bound for very uneven point sets).
const MAX_BUCKETS_PER_AXIS: usize = 1 << 12;
/// Smallest extent and bucket size, mm: keeps a degenerate (single-point) set well-defined.
const MIN_EXTENT: f64 = 1e-9;

/// A uniform bucket grid over points' (x, y); in 2-D (or a 3-D set built as 2-D) one row.
#[derive(Debug, Clone)]
pub struct BucketGrid {
    x0: f64,
    y0: f64,
    inv_h: f64,
    nx: usize,
    ny: usize,
    /// Bucket b holds `items[start[b]..start[b + 1]]`.
    start: Vec<u32>,
    items: Vec<u32>,
}

impl BucketGrid {
    /// The grid of `pts`; `three_d` false ignores y (2-D problems).
    pub fn new(pts: &[Point3<f64>], three_d: bool) -> Self {
        let (mut x0, mut x1, mut y0, mut y1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for p in pts {
            x0 = x0.min(p.x);
            x1 = x1.max(p.x);
            y0 = y0.min(p.y);
            y1 = y1.max(p.y);
        }
        let n = pts.len().max(1) as f64;
        let h = if three_d {
            (((x1 - x0).max(MIN_EXTENT) * (y1 - y0).max(MIN_EXTENT)) / n * POINTS_PER_BUCKET).sqrt()
        } else {
            (x1 - x0).max(MIN_EXTENT) / n * POINTS_PER_BUCKET
        }
        .max(MIN_EXTENT);
        let nx = (((x1 - x0) / h) as usize + 1).min(MAX_BUCKETS_PER_AXIS);
        let ny = if three_d {
            (((y1 - y0) / h) as usize + 1).min(MAX_BUCKETS_PER_AXIS)
        } else {
            1
        };
        let inv_h = 1.0 / h;
        let cell = |p: &Point3<f64>| -> usize {
            let ix = (((p.x - x0) * inv_h) as usize).min(nx - 1);
            let iy = if three_d {
                (((p.y - y0) * inv_h) as usize).min(ny - 1)
            } else {
                0
            };
            iy * nx + ix
        };
        let mut count = vec![0u32; nx * ny + 1];
        for p in pts {
            count[cell(p) + 1] += 1;
        }
        for i in 0..nx * ny {
            count[i + 1] += count[i];
        }
        let mut fill = count.clone();
        let mut items = vec![0u32; pts.len()];
        for (i, p) in pts.iter().enumerate() {
            let c = cell(p);
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        BucketGrid {
            x0,
            y0,
            inv_h,
            nx,
            ny,
            start: count,
            items,
        }
    }

    /// [`BucketGrid::query`] on the box spanned by the two x and the two y values, widened
    /// by `d` on every side.
    #[inline]
    pub fn around(&self, xs: (f64, f64), ys: (f64, f64), d: f64, f: impl FnMut(u32)) {
        let (xmin, xmax, ymin, ymax) = widened(xs, ys, d);
        self.query(xmin, xmax, ymin, ymax, f)
    }

    /// Calls `f` for every point of the bucket ranges `cells` (as [`BucketGrid::cells`]
    /// gives them), a row of buckets as one slice, until `f` returns false; whether it ran
    /// to the end.
    #[inline]
    fn rows_while(
        &self,
        (ix0, ix1, iy0, iy1): (usize, usize, usize, usize),
        mut f: impl FnMut(u32) -> bool,
    ) -> bool {
        for iy in iy0..=iy1 {
            let row = iy * self.nx;
            let (a, b) = (
                self.start[row + ix0] as usize,
                self.start[row + ix1 + 1] as usize,
            );
            for &i in &self.items[a..b] {
                if !f(i) {
                    return false;
                }
            }
        }
        true
    }

    /// [`BucketGrid::cells`] of the box spanned by the two x and the two y values, widened by
    /// `d` on every side (the box [`BucketGrid::around`] queries).
    #[inline]
    fn cells_around(&self, xs: (f64, f64), ys: (f64, f64), d: f64) -> (usize, usize, usize, usize) {
        let (xmin, xmax, ymin, ymax) = widened(xs, ys, d);
        self.cells(xmin, xmax, ymin, ymax)
    }

    /// The bucket ranges (ix0, ix1, iy0, iy1), inclusive, that meet the box.
    #[inline]
    fn cells(&self, xmin: f64, xmax: f64, ymin: f64, ymax: f64) -> (usize, usize, usize, usize) {
        let clampi = |v: f64, n: usize| -> usize {
            if v <= 0.0 {
                0
            } else {
                (v as usize).min(n - 1)
            }
        };
        let ix0 = clampi((xmin - self.x0) * self.inv_h, self.nx);
        let ix1 = clampi((xmax - self.x0) * self.inv_h, self.nx);
        let (iy0, iy1) = if self.ny == 1 {
            (0, 0)
        } else {
            (
                clampi((ymin - self.y0) * self.inv_h, self.ny),
                clampi((ymax - self.y0) * self.inv_h, self.ny),
            )
        };
        (ix0, ix1, iy0, iy1)
    }

    /// In a one-row grid (2-D): the points [`BucketGrid::around`] visits, as one
    /// slice in its order, and the position in it of the first point of the bucket that
    /// holds `x` (clamped to the box's buckets). None for a grid of several rows.
    #[inline]
    pub fn row_around(
        &self,
        xs: (f64, f64),
        ys: (f64, f64),
        d: f64,
        x: f64,
    ) -> Option<(&[u32], usize)> {
        if self.ny != 1 {
            return None;
        }
        let (ix0, ix1, _, _) = self.cells_around(xs, ys, d);
        let (ixm, _, _, _) = self.cells(x, x, 0.0, 0.0);
        let a = self.start[ix0] as usize;
        let m = self.start[ixm.clamp(ix0, ix1)] as usize;
        let b = self.start[ix1 + 1] as usize;
        Some((&self.items[a..b], m - a))
    }

    /// How many buckets the grid has (bucket numbers run `0..buckets()`).
    pub fn buckets(&self) -> usize {
        self.nx * self.ny
    }

    /// The bucket a point of the set lies in, for every point of the set (`pts` as given
    /// to [`BucketGrid::new`]).
    pub fn bucket_of(&self) -> Vec<u32> {
        let mut of = vec![0u32; self.items.len()];
        for b in 0..self.buckets() {
            for &i in &self.items[self.start[b] as usize..self.start[b + 1] as usize] {
                of[i as usize] = b as u32;
            }
        }
        of
    }

    /// The points [`BucketGrid::around`] visits, in its order (row by row, bucket by
    /// bucket, each bucket's in index order), less those of the buckets `visit` refuses
    /// (called with the bucket's number), until `f` returns false; whether it ran to the
    /// end.
    #[inline]
    pub fn around_buckets_while(
        &self,
        (xa, xb): (f64, f64),
        (ya, yb): (f64, f64),
        d: f64,
        mut visit: impl FnMut(usize) -> bool,
        mut f: impl FnMut(u32) -> bool,
    ) -> bool {
        let (ix0, ix1, iy0, iy1) = self.cells_around((xa, xb), (ya, yb), d);
        (iy0..=iy1).all(|iy| {
            (ix0..=ix1).all(|ix| self.bucket_while(iy * self.nx + ix, &mut visit, &mut f))
        })
    }

    /// The points of bucket `b`, in index order, unless it is empty or `visit` refuses it,
    /// until `f` returns false; whether it ran to the end.
    #[inline(always)]
    fn bucket_while(
        &self,
        b: usize,
        visit: &mut impl FnMut(usize) -> bool,
        f: &mut impl FnMut(u32) -> bool,
    ) -> bool {
        let (a, e) = (self.start[b] as usize, self.start[b + 1] as usize);
        if a == e || !visit(b) {
            return true;
        }
        for &i in &self.items[a..e] {
            if !f(i) {
                return false;
            }
        }
        true
    }

    /// The points of [`BucketGrid::around_buckets_while`], the same buckets, but from the
    /// bucket that holds (x, y) (clamped to the box) outwards, ring by ring: the buckets at
    /// Chebyshev distance 1 from it, then 2, ...; within a bucket, index order. A caller that
    /// stops at the first point of some kind meets it sooner when such points cluster
    /// around (x, y); one that needs the grid's order sorts what it kept by (bucket,
    /// point), the order within a bucket.
    #[inline]
    pub fn around_buckets_from_while(
        &self,
        (xa, xb): (f64, f64),
        (ya, yb): (f64, f64),
        d: f64,
        (x, y): (f64, f64),
        mut visit: impl FnMut(usize) -> bool,
        mut f: impl FnMut(u32) -> bool,
    ) -> bool {
        let (ix0, ix1, iy0, iy1) = self.cells_around((xa, xb), (ya, yb), d);
        let (ixm, _, iym, _) = self.cells(x, x, y, y);
        let (cx, cy) = (ixm.clamp(ix0, ix1), iym.clamp(iy0, iy1));
        let rings = (cx - ix0).max(ix1 - cx).max(cy - iy0).max(iy1 - cy);
        for r in 0..=rings {
            // Ring r: its rows cy - r and cy + r, corners included, then its columns cx - r
            // and cx + r between them, each clamped to the box (ring 0: the bucket alone).
            // As (a row, or a column; the fixed coordinate; the range of the other), so
            // that one loop visits them all.
            let cols = (cx.saturating_sub(r).max(ix0), (cx + r).min(ix1) + 1);
            let rows = ((cy + 1).saturating_sub(r).max(iy0), (cy + r).min(iy1 + 1));
            let sides = [
                (true, cy.checked_sub(r).filter(|&iy| iy >= iy0), cols),
                (true, Some(cy + r).filter(|&iy| r > 0 && iy <= iy1), cols),
                (
                    false,
                    cx.checked_sub(r).filter(|&ix| r > 0 && ix >= ix0),
                    rows,
                ),
                (false, Some(cx + r).filter(|&ix| r > 0 && ix <= ix1), rows),
            ];
            for (is_row, at, (lo, hi)) in sides {
                let Some(at) = at else { continue };
                for k in lo..hi {
                    let b = if is_row {
                        at * self.nx + k
                    } else {
                        k * self.nx + at
                    };
                    if !self.bucket_while(b, &mut visit, &mut f) {
                        return false;
                    }
                }
            }
        }
        true
    }

    /// Calls `f` for every point whose bucket meets the box (a superset of the points in it).
    #[inline]
    pub fn query(&self, xmin: f64, xmax: f64, ymin: f64, ymax: f64, mut f: impl FnMut(u32)) {
        self.rows_while(self.cells(xmin, xmax, ymin, ymax), |i| {
            f(i);
            true
        });
    }
}

/// The box (xmin, xmax, ymin, ymax) spanned by the two x and the two y values, widened by
/// `d` on every side.
#[inline]
fn widened((xa, xb): (f64, f64), (ya, yb): (f64, f64), d: f64) -> (f64, f64, f64, f64) {
    (
        xa.min(xb) - d,
        xa.max(xb) + d,
        ya.min(yb) - d,
        ya.max(yb) + d,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_query_finds_every_point_in_its_box_once() {
        let pts: Vec<Point3<f64>> = (0..400)
            .map(|i| {
                let (a, b) = ((i % 23) as f64, (i / 23) as f64);
                Point3::new(0.37 * a + 0.01 * b * b, -2.0 + 0.29 * b, 0.0)
            })
            .collect();
        for three_d in [true, false] {
            let grid = BucketGrid::new(&pts, three_d);
            for (cx, cy, r) in [(1.0, 0.5, 0.6), (-3.0, 9.0, 1.0), (4.0, 1.0, 2.5)] {
                let mut seen = vec![0u32; pts.len()];
                grid.around((cx, cx), (cy, cy), r, |i| seen[i as usize] += 1);
                for (i, p) in pts.iter().enumerate() {
                    assert!(seen[i] <= 1, "point {i} visited twice");
                    let inside = (p.x - cx).abs() <= r && (!three_d || (p.y - cy).abs() <= r);
                    if inside {
                        assert_eq!(seen[i], 1, "point {i} missed");
                    }
                }
            }
        }
    }

    #[test]
    fn rings_from_the_aimed_bucket_are_the_grid_walk_reordered() {
        let pts: Vec<Point3<f64>> = (0..900)
            .map(|i| {
                let (a, b) = ((i % 30) as f64, (i / 30) as f64);
                Point3::new(0.5 * a + 0.02 * b, 0.5 * b - 0.01 * a * a, 0.0)
            })
            .collect();
        let grid = BucketGrid::new(&pts, true);
        let of = grid.bucket_of();
        let at = |b: u32| ((b as usize % grid.nx) as i64, (b as usize / grid.nx) as i64);
        for (xs, ys, d, aim) in [
            ((3.0, 4.0), (2.0, 6.5), 1.2, (3.5, 4.0)),
            ((7.0, 7.0), (7.0, 7.0), 2.0, (7.0, 5.0)),
            ((0.0, 1.0), (0.0, 1.0), 0.7, (-50.0, -50.0)),
            ((10.0, 12.0), (12.0, 9.0), 3.0, (60.0, 50.0)),
            ((2.0, 13.0), (1.0, 13.0), 0.5, (12.9, 1.1)),
        ] {
            for may in [|b: usize| b % 5 != 2, |_: usize| true] {
                let mut grid_order = Vec::new();
                assert!(grid.around_buckets_while(xs, ys, d, may, |i| {
                    grid_order.push(i);
                    true
                }));
                let mut rings = Vec::new();
                assert!(grid.around_buckets_from_while(xs, ys, d, aim, may, |i| {
                    rings.push(i);
                    true
                }));
                assert!(grid_order.len() > 4, "{xs:?} {ys:?}: {}", grid_order.len());
                let mut sorted = rings.clone();
                sorted.sort_by_key(|&i| (of[i as usize], i));
                assert_eq!(sorted, grid_order, "{xs:?} {ys:?} {aim:?}");
                // Ring by ring from the bucket under the aim, clamped to the box.
                let (ix0, ix1, iy0, iy1) = grid.cells_around(xs, ys, d);
                let (ixm, _, iym, _) = grid.cells(aim.0, aim.0, aim.1, aim.1);
                let c = (ixm.clamp(ix0, ix1) as i64, iym.clamp(iy0, iy1) as i64);
                let ring = |i: u32| {
                    let (bx, by) = at(of[i as usize]);
                    (bx - c.0).abs().max((by - c.1).abs())
                };
                let rs: Vec<i64> = rings.iter().map(|&i| ring(i)).collect();
                assert!(rs.windows(2).all(|w| w[0] <= w[1]), "{aim:?}: rings {rs:?}");
                let cb = c.1 as usize * grid.nx + c.0 as usize;
                if may(cb) && grid.start[cb] < grid.start[cb + 1] {
                    assert_eq!(rs[0], 0, "{aim:?}: the aimed bucket first");
                }
                // A false stops the walk.
                let stop_at = rings.len() / 2;
                let mut seen = 0;
                assert!(!grid.around_buckets_from_while(xs, ys, d, aim, may, |_| {
                    seen += 1;
                    seen <= stop_at
                }));
                assert_eq!(seen, stop_at + 1);
            }
        }
    }
}
