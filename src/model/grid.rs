//! Rectilinear grids and the surfaces (objective, constraint) defined on them.

/// A rectilinear grid: strictly increasing `x` and, in 3-D, `y`. Spacing may vary.
/// Grid points are numbered row-major: point `k` is `(x[k % nx], y[k / nx])`.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    pub x: Vec<f64>,
    /// `None` for a 2-D (x, z) problem.
    pub y: Option<Vec<f64>>,
}

impl Grid {
    pub fn nx(&self) -> usize {
        self.x.len()
    }
    /// 1 in 2-D.
    pub fn ny(&self) -> usize {
        self.y.as_ref().map_or(1, |y| y.len())
    }
    pub fn len(&self) -> usize {
        self.nx() * self.ny()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn is_3d(&self) -> bool {
        self.y.is_some()
    }
    /// Horizontal position (x, y) of grid point `k`; y = 0 in 2-D.
    pub fn position(&self, k: usize) -> (f64, f64) {
        let nx = self.nx();
        let y = self.y.as_ref().map_or(0.0, |y| y[k / nx]);
        (self.x[k % nx], y)
    }
    /// Cell size of every grid point (docs/model.md section 1): width (x[i+1] - x[i-1]) / 2 inside,
    /// the neighbouring spacing at the ends; in 3-D the product of both widths.
    pub fn cell_sizes(&self) -> Vec<f64> {
        let wx = axis_widths(&self.x);
        match &self.y {
            None => wx,
            Some(y) => {
                let wy = axis_widths(y);
                let mut out = Vec::with_capacity(self.len());
                for hy in &wy {
                    for hx in &wx {
                        out.push(hx * hy);
                    }
                }
                out
            }
        }
    }
}

fn axis_widths(a: &[f64]) -> Vec<f64> {
    let n = a.len();
    (0..n)
        .map(|i| {
            if n < 2 {
                1.0
            } else if i == 0 {
                a[1] - a[0]
            } else if i == n - 1 {
                a[n - 1] - a[n - 2]
            } else {
                (a[i + 1] - a[i - 1]) / 2.0
            }
        })
        .collect()
}

/// One axis prepared for fast cell lookup: uniform axes are indexed by division, others by
/// binary search. Both give the same cell, so results do not depend on the path taken.
#[derive(Debug, Clone, PartialEq)]
struct Axis {
    v: Vec<f64>,
    uniform: Option<(f64, f64)>, // (origin, 1 / spacing)
}

impl Axis {
    fn new(v: Vec<f64>) -> Self {
        let n = v.len();
        let uniform = if n >= 2 {
            let h = (v[n - 1] - v[0]) / (n - 1) as f64;
            let ok = v
                .windows(2)
                .all(|p| ((p[1] - p[0]) - h).abs() <= 1e-9 * h.abs().max(1e-300));
            ok.then_some((v[0], 1.0 / h))
        } else {
            None
        };
        Axis { v, uniform }
    }

    /// Clamped coordinate, cell index i (0..n-2) and fraction t in [0, 1] with
    /// value = v[i] (1 - t) + v[i+1] t. Matches numpy's interp (x >= last gives the last point).
    #[inline(always)]
    fn locate(&self, x: f64) -> (usize, f64) {
        let v = &self.v;
        let n = v.len();
        if n == 1 {
            return (0, 0.0);
        }
        let x = x.clamp(v[0], v[n - 1]);
        let mut i = match self.uniform {
            Some((o, inv)) => (((x - o) * inv) as usize).min(n - 2),
            None => v.partition_point(|&a| a <= x).saturating_sub(1).min(n - 2),
        };
        // Fix up rounding of the division so that v[i] <= x < v[i+1] (or i = n-2).
        while i > 0 && x < v[i] {
            i -= 1;
        }
        while i + 2 < n && x >= v[i + 1] {
            i += 1;
        }
        let t = (x - v[i]) / (v[i + 1] - v[i]);
        (i, t)
    }
}

/// Heights given on a grid and evaluated anywhere by linear (2-D) or bilinear (3-D)
/// interpolation, clamped at the edges (docs/model.md section 4).
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    ax: Axis,
    ay: Option<Axis>,
    /// Row-major values, `z[iy * nx + ix]`.
    pub values: Vec<f64>,
}

impl Field {
    pub fn new(grid: &Grid, values: Vec<f64>) -> Self {
        debug_assert_eq!(values.len(), grid.len());
        Field {
            ax: Axis::new(grid.x.clone()),
            ay: grid.y.clone().map(Axis::new),
            values,
        }
    }

    /// The value at horizontal position (x, y); y is ignored in 2-D.
    #[inline]
    pub fn at(&self, x: f64, y: f64) -> f64 {
        self.value(self.cell(x, y))
    }

    /// Whether `other` lies on the same grid, so that [`Field::at_pair`] may share its
    /// cell lookup.
    pub fn same_grid(&self, other: &Field) -> bool {
        self.ax == other.ax && self.ay == other.ay
    }

    /// `(self.at(x, y), other.at(x, y))` for a field on the same grid
    /// ([`Field::same_grid`]), locating the cell once.
    #[inline(always)]
    pub fn at_pair(&self, other: &Field, x: f64, y: f64) -> (f64, f64) {
        if self.ay.is_none() {
            return self.at_pair_line(other, x);
        }
        let c = self.cell(x, y);
        (self.value(c), other.value(c))
    }

    /// [`Field::at_pair`] in 2-D, inlined: the graph search calls it for every point a
    /// cut moves. The same arithmetic as [`Field::value`], with one bounds check per field.
    #[inline(always)]
    fn at_pair_line(&self, other: &Field, x: f64) -> (f64, f64) {
        let (ix, tx) = self.ax.locate(x);
        match (self.values.get(ix..ix + 2), other.values.get(ix..ix + 2)) {
            (Some(a), Some(b)) => {
                if tx == 0.0 {
                    (a[0], b[0])
                } else {
                    (a[0] * (1.0 - tx) + a[1] * tx, b[0] * (1.0 - tx) + b[1] * tx)
                }
            }
            // A one-point axis.
            _ => {
                let c = (ix, tx, 0, 0.0);
                (self.value(c), other.value(c))
            }
        }
    }

    /// Cell and fractions of (x, y): (ix, tx, iy, ty), iy = ty = 0 in 2-D.
    #[inline]
    fn cell(&self, x: f64, y: f64) -> (usize, f64, usize, f64) {
        let (ix, tx) = self.ax.locate(x);
        let (iy, ty) = self.ay.as_ref().map_or((0, 0.0), |ay| ay.locate(y));
        (ix, tx, iy, ty)
    }

    /// The interpolated value in a cell from [`Field::cell`].
    #[inline]
    fn value(&self, (ix, tx, iy, ty): (usize, f64, usize, f64)) -> f64 {
        let z = &self.values;
        match &self.ay {
            None => {
                if self.ax.v.len() == 1 {
                    return z[0];
                }
                if tx == 0.0 {
                    return z[ix];
                }
                z[ix] * (1.0 - tx) + z[ix + 1] * tx
            }
            Some(ay) => {
                let nx = self.ax.v.len();
                let ix1 = (ix + 1).min(nx - 1);
                let iy1 = (iy + 1).min(ay.v.len() - 1);
                let z00 = z[iy * nx + ix];
                let z01 = z[iy * nx + ix1];
                let z10 = z[iy1 * nx + ix];
                let z11 = z[iy1 * nx + ix1];
                z00 * (1.0 - tx) * (1.0 - ty)
                    + z01 * tx * (1.0 - ty)
                    + z10 * (1.0 - tx) * ty
                    + z11 * tx * ty
            }
        }
    }
}

/// numpy's `interp(x, xp, fp)` for non-decreasing `xp`: linear, clamped at the ends.
pub fn interp1(xp: &[f64], fp: &[f64], x: f64) -> f64 {
    let n = xp.len();
    if n == 0 {
        return f64::NAN;
    }
    if x <= xp[0] {
        return fp[0];
    }
    if x >= xp[n - 1] {
        return fp[n - 1];
    }
    let j = xp.partition_point(|&a| a <= x) - 1;
    let (x0, x1) = (xp[j], xp[j + 1]);
    if x1 == x0 {
        return fp[j];
    }
    let slope = (fp[j + 1] - fp[j]) / (x1 - x0);
    slope * (x - x0) + fp[j]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_interpolation_is_clamped_and_exact_at_nodes() {
        let g = Grid {
            x: vec![0.0, 1.0, 3.0],
            y: None,
        };
        let f = Field::new(&g, vec![0.0, 2.0, 6.0]);
        assert_eq!(f.at(-5.0, 0.0), 0.0);
        assert_eq!(f.at(1.0, 0.0), 2.0);
        assert!((f.at(2.0, 0.0) - 4.0).abs() < 1e-12);
        assert_eq!(f.at(9.0, 0.0), 6.0);
    }

    #[test]
    fn uniform_and_binary_search_lookup_agree() {
        let x: Vec<f64> = (0..100).map(|i| -5.0 + 10.0 * i as f64 / 99.0).collect();
        let a = Axis::new(x.clone());
        assert!(a.uniform.is_some());
        let mut b = Axis::new(x);
        b.uniform = None;
        for k in 0..10_000 {
            let q = -6.0 + 12.0 * k as f64 / 9999.0;
            assert_eq!(a.locate(q), b.locate(q), "at {q}");
        }
        for v in a.v.clone() {
            assert_eq!(a.locate(v), b.locate(v));
        }
    }

    #[test]
    fn bilinear_reproduces_a_plane() {
        let g = Grid {
            x: vec![0.0, 1.0, 2.5],
            y: Some(vec![-1.0, 0.0, 4.0]),
        };
        let mut v = Vec::new();
        for &y in g.y.as_ref().unwrap() {
            for &x in &g.x {
                v.push(2.0 * x - 3.0 * y + 1.0);
            }
        }
        let f = Field::new(&g, v);
        let z = f.at(1.7, 2.2);
        assert!((z - (2.0 * 1.7 - 3.0 * 2.2 + 1.0)).abs() < 1e-12);
    }

    #[test]
    fn cell_sizes_follow_the_spec() {
        let g = Grid {
            x: vec![0.0, 1.0, 3.0, 4.0],
            y: None,
        };
        assert_eq!(g.cell_sizes(), vec![1.0, 1.5, 1.5, 1.0]);
    }
}
