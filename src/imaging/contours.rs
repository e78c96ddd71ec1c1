//! Contour geometry: planes of even-odd polygons extruded into slabs, stacked along one
//! normal, and the exact intervals where a column runs inside them (docs/model.md 7).

use nalgebra::{Vector2, Vector3};

/// One contour plane of an ROI: its offset along the stack's normal, slab thickness, and
/// contours in the stack's in-plane coordinates.
#[derive(Debug, Clone)]
pub(crate) struct Plane {
    pub(crate) d: f64,
    pub(crate) s: f64,
    pub(crate) contours: Vec<Vec<Vector2<f64>>>,
    /// (min, max) of the contours' in-plane coordinates.
    lo: Vector2<f64>,
    hi: Vector2<f64>,
}

impl Plane {
    pub(crate) fn new(d: f64, s: f64, contours: Vec<Vec<Vector2<f64>>>) -> Plane {
        let all = contours.iter().flatten();
        let lo = all
            .clone()
            .fold(Vector2::repeat(f64::INFINITY), |m, p| m.inf(p));
        let hi = all.fold(Vector2::repeat(f64::NEG_INFINITY), |m, p| m.sup(p));
        Plane {
            d,
            s,
            contours,
            lo,
            hi,
        }
    }

    /// Even-odd over all of the plane's contours.
    fn inside(&self, p: &Vector2<f64>) -> bool {
        if p.x < self.lo.x || p.y < self.lo.y || p.x > self.hi.x || p.y > self.hi.y {
            return false;
        }
        let mut odd = false;
        for c in &self.contours {
            odd ^= polygon_parity(c, p);
        }
        odd
    }

    /// Area of the even-odd interior (nested contours alternate between solid and hole).
    pub(crate) fn area(&self) -> f64 {
        self.contours
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let depth = self
                    .contours
                    .iter()
                    .enumerate()
                    .filter(|(j, o)| *j != i && polygon_parity(o, &c[0]))
                    .count();
                let a = shoelace(c).abs();
                if depth % 2 == 0 {
                    a
                } else {
                    -a
                }
            })
            .sum::<f64>()
            .max(0.0)
    }
}

/// Whether `p` is inside polygon `c` by the even-odd rule (a ray towards +x).
fn polygon_parity(c: &[Vector2<f64>], p: &Vector2<f64>) -> bool {
    let mut odd = false;
    let n = c.len();
    for i in 0..n {
        let (a, b) = (c[i], c[(i + 1) % n]);
        if (a.y > p.y) != (b.y > p.y) {
            let x = a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y);
            if p.x < x {
                odd = !odd;
            }
        }
    }
    odd
}

fn shoelace(c: &[Vector2<f64>]) -> f64 {
    let n = c.len();
    (0..n)
        .map(|i| {
            let (a, b) = (c[i], c[(i + 1) % n]);
            a.x * b.y - b.x * a.y
        })
        .sum::<f64>()
        / 2.0
}

/// Planes of one normal: `n` and the in-plane axes `e1`, `e2`.
#[derive(Debug, Clone)]
pub(crate) struct Stack {
    pub(crate) n: Vector3<f64>,
    pub(crate) e1: Vector3<f64>,
    pub(crate) e2: Vector3<f64>,
    pub(crate) planes: Vec<Plane>,
}

impl Stack {
    pub(crate) fn new(n: Vector3<f64>) -> Stack {
        let seed = if n.z.abs() > 0.9 {
            Vector3::x()
        } else {
            Vector3::z()
        };
        let e1 = (seed - n * seed.dot(&n)).normalize();
        Stack {
            n,
            e1,
            e2: n.cross(&e1),
            planes: Vec::new(),
        }
    }

    pub(crate) fn contains(&self, p: &Vector3<f64>) -> bool {
        let off = self.n.dot(p);
        let q = Vector2::new(self.e1.dot(p), self.e2.dot(p));
        self.planes
            .iter()
            .any(|pl| (off - pl.d).abs() <= pl.s / 2.0 && pl.inside(&q))
    }

    /// The sub-intervals of `[t_lo, 0]` where `o + t w` is inside, as (lowest, highest).
    /// The smallest and largest `p . a` over the stack's slabs.
    pub(crate) fn extent(&self, a: &Vector3<f64>) -> Option<(f64, f64)> {
        let mut out: Option<(f64, f64)> = None;
        for pl in &self.planes {
            let half = pl.s / 2.0 * self.n.dot(a).abs();
            for p in pl.contours.iter().flatten() {
                let v = (self.e1 * p.x + self.e2 * p.y + self.n * pl.d).dot(a);
                let (lo, hi) = (v - half, v + half);
                out = Some(out.map_or((lo, hi), |(l, h)| (l.min(lo), h.max(hi))));
            }
        }
        out
    }

    pub(crate) fn span(&self, o: &Vector3<f64>, w: &Vector3<f64>, t_lo: f64) -> Option<(f64, f64)> {
        let (no, nw) = (self.n.dot(o), self.n.dot(w));
        let a = Vector2::new(self.e1.dot(o), self.e2.dot(o));
        let c = Vector2::new(self.e1.dot(w), self.e2.dot(w));
        let mut best: Option<(f64, f64)> = None;
        let mut keep = |lo: f64, hi: f64| {
            best = Some(best.map_or((lo, hi), |(l, h)| (l.min(lo), h.max(hi))));
        };
        for pl in &self.planes {
            let (t0, t1) = if nw.abs() > 1e-12 {
                let x = (pl.d - pl.s / 2.0 - no) / nw;
                let y = (pl.d + pl.s / 2.0 - no) / nw;
                (x.min(y).max(t_lo), x.max(y).min(0.0))
            } else if (no - pl.d).abs() <= pl.s / 2.0 {
                (t_lo, 0.0)
            } else {
                continue;
            };
            if t0 > t1 {
                continue;
            }
            if c.norm() < 1e-12 {
                if pl.inside(&a) {
                    keep(t0, t1);
                }
                continue;
            }
            // The column crosses the plane's contours: split [t0, t1] where it crosses an
            // edge, and test each piece at its middle.
            let (p0, p1) = (a + c * t0, a + c * t1);
            let (lo, hi) = (p0.inf(&p1), p0.sup(&p1));
            if hi.x < pl.lo.x || hi.y < pl.lo.y || lo.x > pl.hi.x || lo.y > pl.hi.y {
                continue;
            }
            let mut cuts = vec![t0, t1];
            for con in &pl.contours {
                for i in 0..con.len() {
                    let (p, q) = (con[i], con[(i + 1) % con.len()]);
                    let e = q - p;
                    let den = c.perp(&e);
                    if den.abs() < 1e-15 {
                        continue;
                    }
                    let t = (p - a).perp(&e) / den;
                    let lam = (p - a).perp(&c) / den;
                    if (0.0..=1.0).contains(&lam) && t > t0 && t < t1 {
                        cuts.push(t);
                    }
                }
            }
            cuts.sort_by(f64::total_cmp);
            for s in cuts.windows(2) {
                if s[1] > s[0] && pl.inside(&(a + c * ((s[0] + s[1]) / 2.0))) {
                    keep(s[0], s[1]);
                }
            }
        }
        best
    }
}

/// The median gap between consecutive plane offsets (the mean of the two middle gaps for
/// an even count), None for a single plane.
pub(crate) fn median_gap(ds: &[f64]) -> Option<f64> {
    let mut gaps: Vec<f64> = ds.windows(2).map(|w| w[1] - w[0]).collect();
    if gaps.is_empty() {
        return None;
    }
    gaps.sort_by(f64::total_cmp);
    let n = gaps.len();
    Some(if n % 2 == 1 {
        gaps[n / 2]
    } else {
        (gaps[n / 2 - 1] + gaps[n / 2]) / 2.0
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(h: f64) -> Vec<Vector2<f64>> {
        vec![
            Vector2::new(-h, -h),
            Vector2::new(h, -h),
            Vector2::new(h, h),
            Vector2::new(-h, h),
        ]
    }

    #[test]
    fn a_ring_has_a_hole_and_the_right_area() {
        let pl = Plane {
            d: 0.0,
            s: 1.0,
            contours: vec![square(2.0), square(1.0)],
            lo: Vector2::repeat(-2.0),
            hi: Vector2::repeat(2.0),
        };
        assert!(!pl.inside(&Vector2::new(0.0, 0.0)));
        assert!(pl.inside(&Vector2::new(1.5, 0.0)));
        assert!((pl.area() - 12.0).abs() < 1e-12);
    }

    #[test]
    fn an_oblique_column_is_split_at_the_contour_edges() {
        let mut st = Stack::new(Vector3::z());
        st.planes.push(Plane {
            d: -5.0,
            s: 10.0,
            contours: vec![square(2.0), square(1.0)],
            lo: Vector2::repeat(-2.0),
            hi: Vector2::repeat(2.0),
        });
        // Column along x (lies in the slab): inside for x in [-2, -1] and [1, 2].
        let o = Vector3::new(3.0, 0.0, -5.0);
        let w = Vector3::new(1.0, 0.0, 0.0);
        let (lo, hi) = st.span(&o, &w, -10.0).unwrap();
        assert!(
            (lo - -5.0).abs() < 1e-12 && (hi - -1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
        assert_eq!(median_gap(&[0.0, 1.0, 3.0, 4.0]), Some(1.0));
    }
}
