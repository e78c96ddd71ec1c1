//! The planning frame: where a problem sits in the patient (imaging import writes it, export
//! reads it; docs/model.md 7). The physics never reads it.

use serde::{Deserialize, Serialize};

use super::problem::MAX_MAGNITUDE;

/// Largest deviation from orthonormal accepted in a frame's `u` and `v`.
pub const FRAME_TOL: f64 = 1e-6;

/// The planning frame in patient space (LPS mm): the problem's point (x, y, z) is the patient
/// point `origin + x u + y v + z w` with `w = u x v`, so the laser comes from +w. The physics
/// never reads it; it is carried so that a plan can go back into the patient's images.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Frame {
    pub origin: [f64; 3],
    pub u: [f64; 3],
    pub v: [f64; 3],
}

impl Frame {
    /// `w = u x v`, the direction the laser comes from.
    pub fn w(&self) -> [f64; 3] {
        let (u, v) = (self.u, self.v);
        [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ]
    }

    /// The patient point of frame point (x, y, z).
    pub fn to_patient(&self, x: f64, y: f64, z: f64) -> [f64; 3] {
        let w = self.w();
        std::array::from_fn(|a| self.origin[a] + x * self.u[a] + y * self.v[a] + z * w[a])
    }

    /// Records what is wrong with this frame under `field`: non-finite or huge numbers, and
    /// `u`, `v` that are not orthonormal (within [`FRAME_TOL`]).
    pub fn check(&self, field: &str, push: &mut impl FnMut(&str, String)) {
        let mut finite = true;
        for (name, a) in [("origin", self.origin), ("u", self.u), ("v", self.v)] {
            if a.iter().any(|c| !c.is_finite() || c.abs() > MAX_MAGNITUDE) {
                push(
                    &format!("{field}.{name}"),
                    format!("must hold 3 finite numbers within +-{MAX_MAGNITUDE:e}, got {a:?}"),
                );
                finite = false;
            }
        }
        if !finite {
            return;
        }
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        for (name, a) in [("u", self.u), ("v", self.v)] {
            let n = dot(a, a).sqrt();
            if (n - 1.0).abs() > FRAME_TOL {
                push(
                    &format!("{field}.{name}"),
                    format!("must be a unit vector (u and v orthonormal), got length {n}"),
                );
            }
        }
        let uv = dot(self.u, self.v);
        if uv.abs() > FRAME_TOL {
            push(
                &format!("{field}.v"),
                format!("must be orthogonal to u (u and v orthonormal), got u.v = {uv}"),
            );
        }
    }
}
