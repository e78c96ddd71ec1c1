//! The beam equation (docs/model.md 2-3), written once: the beam's relative intensity g(d) at a
//! distance d from its axis, and the depth a cut ablates there,
//!
//! ```text
//! depth = max(0, E dt g(d) - phi) / beta,   g(d) = exp(-2 (d/w)^(2P))
//! ```
//!
//! with its inverses (the crater radius, the power that reaches a depth). The simulator
//! ([`super::beam::CutKernel`]) and the nonlinear planner's sparse model both evaluate these
//! very functions, so the planner's predictions equal the simulator's bit for bit.

use super::beam::{Laser, Tissue};

/// Exponent at which exp(-x) underflows to exactly 0 (below the smallest subnormal).
const UNDERFLOW_EXPONENT: f64 = 750.0;

/// The beam's super-Gaussian profile g(d) = exp(-2 (d/w)^(2P)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Profile {
    inv_w: f64,
    order: f64,
}

impl Profile {
    pub fn new(laser: &Laser) -> Self {
        Profile {
            inv_w: 1.0 / laser.w,
            order: laser.order,
        }
    }

    /// Relative intensity at distance `d` from the axis; the Gaussian (P = 1) avoids powf.
    #[inline]
    pub fn g(&self, d: f64) -> f64 {
        let r = d * self.inv_w;
        if self.order == 1.0 {
            (-2.0 * r * r).exp()
        } else {
            (-2.0 * r.powf(2.0 * self.order)).exp()
        }
    }
}

/// The tissue's side of the beam equation: threshold phi and 1 / beta.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ablation {
    /// Threshold fluence phi, J/mm^2.
    pub phi: f64,
    /// 1 / beta, mm^3/J.
    pub inv_beta: f64,
}

impl Ablation {
    pub fn new(tissue: &Tissue) -> Self {
        Ablation {
            phi: tissue.phi,
            inv_beta: 1.0 / tissue.beta,
        }
    }

    /// Depth ablated by a cut of energy E dt where the relative intensity is `g`:
    /// max(0, E dt g - phi) / beta.
    #[inline]
    pub fn depth(&self, energy: f64, g: f64) -> f64 {
        (energy * g - self.phi).max(0.0) * self.inv_beta
    }

    /// The same without the threshold's clip, (E dt g - phi) / beta: the affine piece an
    /// active pair follows.
    #[inline]
    pub fn linear_depth(&self, energy: f64, g: f64) -> f64 {
        (energy * g - self.phi) * self.inv_beta
    }

    /// Derivative of an active pair's depth in the power, dt g / beta.
    #[inline]
    pub fn slope(&self, dt: f64, g: f64) -> f64 {
        dt * g * self.inv_beta
    }

    /// Whether a cut of energy E dt ablates anything where the relative intensity is `g`.
    #[inline]
    pub fn ablates(&self, energy: f64, g: f64) -> bool {
        energy * g - self.phi > 0.0
    }
}

/// The beam equation solved for the power: the power whose cut ablates exactly `depth`
/// where the relative intensity is `g`, (depth beta + phi) / (dt g). Depth 0 gives the
/// threshold power there.
#[inline]
pub fn power_for_depth(tissue: &Tissue, dt: f64, g: f64, depth: f64) -> f64 {
    (depth * tissue.beta + tissue.phi) / (dt * g)
}

/// Radius beyond which a cut of energy `energy` (= E dt) removes nothing:
/// E dt exp(-2 (d/w)^(2P)) <= phi  <=>  d >= w (ln(E dt / phi) / 2)^(1 / 2P). 0 when E dt <= phi.
pub fn crater_radius(energy: f64, phi: f64, w: f64, order: f64) -> f64 {
    if energy <= phi {
        return 0.0;
    }
    if phi <= 0.0 {
        return f64::INFINITY;
    }
    w * ((energy / phi).ln() / 2.0).powf(1.0 / (2.0 * order))
}

/// Radius beyond which g underflows to exactly 0: the support of a cut when phi = 0, where
/// [`crater_radius`] is unbounded in exact arithmetic.
pub fn support_radius(w: f64, order: f64) -> f64 {
    w * (UNDERFLOW_EXPONENT / 2.0).powf(1.0 / (2.0 * order))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::beam::{DEFAULT_MAX_ANGLE, DEFAULT_MAX_POWER, DEFAULT_W};

    fn laser(order: f64) -> Laser {
        Laser {
            w: DEFAULT_W,
            dt: 1.0,
            max_power: DEFAULT_MAX_POWER,
            order,
            power_levels: vec![DEFAULT_MAX_POWER],
            max_angle: DEFAULT_MAX_ANGLE,
        }
    }

    #[test]
    fn power_for_depth_inverts_the_depth() {
        let t = Tissue::default();
        let a = Ablation::new(&t);
        for order in [1.0, 2.5] {
            let g = Profile::new(&laser(order)).g(0.4);
            for depth in [0.0, 0.3, 2.0] {
                let e = power_for_depth(&t, 1.0, g, depth);
                assert!((a.depth(e, g) - depth).abs() < 1e-12, "{order} {depth}");
            }
        }
    }

    #[test]
    fn g_vanishes_beyond_the_support() {
        for order in [1.0, 3.0] {
            let l = laser(order);
            let r = support_radius(l.w, l.order);
            assert_eq!(Profile::new(&l).g(r * 1.001), 0.0);
            assert!(Profile::new(&l).g(r * 0.9) > 0.0);
        }
    }
}
