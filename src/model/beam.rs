//! The laser, the tissue and one cut (docs/model.md sections 2-3); the beam equation itself is in
//! [`super::kernel`].

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::kernel::{crater_radius, Ablation, Profile};

/// Canonical tissue and laser values (docs/model.md section 6), fitted on a soft-tissue phantom.
pub const DEFAULT_BETA: f64 = 2.995;
pub const DEFAULT_PHI: f64 = 1.939;
pub const DEFAULT_W: f64 = 0.966;
pub const DEFAULT_DT: f64 = 1.0;
pub const DEFAULT_MAX_POWER: f64 = 11.07;
pub const DEFAULT_POWER_LEVELS: usize = 100;
pub const DEFAULT_MAX_ANGLE: f64 = 0.35;

/// Tissue parameters: beta (J/mm^3, density x ablation enthalpy) and phi (J/mm^2, threshold).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tissue {
    pub beta: f64,
    pub phi: f64,
}

impl Default for Tissue {
    fn default() -> Self {
        Tissue {
            beta: DEFAULT_BETA,
            phi: DEFAULT_PHI,
        }
    }
}

impl Tissue {
    /// The low corner of the uncertainty box beta, phi in [(1-u) nominal, nominal]: the
    /// tissue that cuts deepest (depth grows as both shrink, docs/model.md 5.4).
    pub fn low_corner(&self, u: f64) -> Tissue {
        Tissue {
            beta: self.beta * (1.0 - u),
            phi: self.phi * (1.0 - u),
        }
    }
}

/// The laser as the planners see it, every field resolved to a value.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Laser {
    /// 1/e^2 beam radius, mm.
    pub w: f64,
    /// Exposure per cut, s.
    pub dt: f64,
    /// Maximum power E_max, W.
    pub max_power: f64,
    /// Super-Gaussian order P (1 = Gaussian).
    pub order: f64,
    /// Discrete power levels the graph search samples from, ascending.
    pub power_levels: Vec<f64>,
    /// Largest beam tilt from vertical, rad, per axis.
    pub max_angle: f64,
}

impl Laser {
    /// The default levels (docs/model.md, "Defaults"): `count` values evenly from phi/dt to E_max.
    pub fn default_levels(phi: f64, dt: f64, max_power: f64, count: usize) -> Vec<f64> {
        let lo = phi / dt;
        if count <= 1 {
            return vec![max_power];
        }
        (0..count)
            .map(|k| lo + (max_power - lo) * k as f64 / (count - 1) as f64)
            .collect()
    }
}

/// One laser cut: beam through (x, y, 0), tilted by theta_x / theta_y, fired at `power` W
/// for the problem's exposure dt. 2-D cuts have y = theta_y = 0. An unknown member is
/// refused: a misspelt `theta_x` must not fire the beam vertically.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cut {
    pub x: f64,
    #[serde(default)]
    pub y: f64,
    #[serde(default)]
    pub theta_x: f64,
    #[serde(default)]
    pub theta_y: f64,
    pub power: f64,
}

impl Cut {
    pub fn vertical(x: f64, y: f64, power: f64) -> Self {
        Cut {
            x,
            y,
            theta_x: 0.0,
            theta_y: 0.0,
            power,
        }
    }

    /// Unit beam direction e = (tan theta_x, tan theta_y, -1) / |.|; theta = 0 fires down.
    pub fn direction(&self) -> Vector3<f64> {
        Vector3::new(self.theta_x.tan(), self.theta_y.tan(), -1.0).normalize()
    }

    pub fn origin(&self) -> Point3<f64> {
        Point3::new(self.x, self.y, 0.0)
    }
}

/// Everything needed to evaluate one cut against many points, computed once per cut.
#[derive(Debug, Clone, Copy)]
pub struct CutKernel {
    pub origin: Point3<f64>,
    pub dir: Vector3<f64>,
    /// E dt
    energy: f64,
    profile: Profile,
    ablation: Ablation,
    /// Points farther than this from the axis are not ablated (depth is exactly 0).
    pub radius: f64,
}

impl CutKernel {
    pub fn new(cut: &Cut, tissue: &Tissue, laser: &Laser) -> Self {
        CutKernel::with_tans(cut, (cut.theta_x.tan(), cut.theta_y.tan()), tissue, laser)
    }

    /// [`CutKernel::new`] with the tilts' tangents already computed (`tans`, as
    /// `theta.tan()` gives them), for callers that need them too.
    pub fn with_tans(cut: &Cut, tans: (f64, f64), tissue: &Tissue, laser: &Laser) -> Self {
        let radius = crater_radius(cut.power * laser.dt, tissue.phi, laser.w, laser.order);
        CutKernel::with_radius(cut, tans, radius, tissue, laser)
    }

    /// [`CutKernel::with_tans`] with the crater radius already known: `radius` must be
    /// `crater_radius` of this cut's energy, as a table over power levels holds it.
    pub fn with_radius(
        cut: &Cut,
        tans: (f64, f64),
        radius: f64,
        tissue: &Tissue,
        laser: &Laser,
    ) -> Self {
        let energy = cut.power * laser.dt;
        CutKernel {
            origin: cut.origin(),
            dir: Vector3::new(tans.0, tans.1, -1.0).normalize(),
            energy,
            profile: Profile::new(laser),
            ablation: Ablation::new(tissue),
            radius,
        }
    }

    /// Depth of ablation at distance `d` from the axis: max(0, E dt g(d) - phi) / beta.
    #[inline]
    pub fn depth_at_distance(&self, d: f64) -> f64 {
        self.ablation.depth(self.energy, self.profile.g(d))
    }

    /// The energy the beam delivers at distance `d` from its axis, E dt g(d), before the
    /// tissue's threshold and efficiency: the regressor of the tissue's identification.
    #[inline]
    pub fn delivered_at_distance(&self, d: f64) -> f64 {
        self.energy * self.profile.g(d)
    }

    /// Distance from `p` to the beam axis.
    #[inline]
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        let rel = p - self.origin;
        let along = rel.dot(&self.dir);
        (rel - along * self.dir).norm()
    }

    /// The displaced point (paper eq. 1): p + depth(d) e.
    #[inline]
    pub fn displace(&self, p: &Point3<f64>) -> Point3<f64> {
        self.displaced(p).unwrap_or(*p)
    }

    /// The displaced point, or None when the cut leaves `p` where it is. The planners use
    /// this very function, so their predictions equal the simulator's bit for bit.
    #[inline]
    pub fn displaced(&self, p: &Point3<f64>) -> Option<Point3<f64>> {
        if self.radius <= 0.0 {
            return None;
        }
        let d = self.distance(p);
        if d >= self.radius {
            return None;
        }
        let depth = self.depth_at_distance(d);
        (depth > 0.0).then(|| p + depth * self.dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn laser() -> Laser {
        Laser {
            w: DEFAULT_W,
            dt: 1.0,
            max_power: DEFAULT_MAX_POWER,
            order: 1.0,
            power_levels: Laser::default_levels(DEFAULT_PHI, 1.0, DEFAULT_MAX_POWER, 100),
            max_angle: DEFAULT_MAX_ANGLE,
        }
    }

    #[test]
    fn depth_vanishes_at_the_crater_radius() {
        let t = Tissue::default();
        for order in [1.0, 2.0, 3.5] {
            let l = Laser { order, ..laser() };
            let k = CutKernel::new(&Cut::vertical(0.0, 0.0, 9.0), &t, &l);
            assert!(k.radius > 0.0);
            assert!(k.depth_at_distance(k.radius * (1.0 - 1e-9)) >= 0.0);
            assert!(k.depth_at_distance(k.radius * 1.000001) == 0.0);
            assert!(k.depth_at_distance(k.radius * 0.99) > 0.0);
        }
    }

    #[test]
    fn below_threshold_cuts_nothing() {
        let t = Tissue::default();
        let k = CutKernel::new(&Cut::vertical(0.0, 0.0, t.phi * 0.999), &t, &laser());
        assert_eq!(k.radius, 0.0);
        let p = Point3::new(0.0, 0.0, 0.0);
        assert_eq!(k.displace(&p), p);
    }

    #[test]
    fn default_levels_span_threshold_to_max() {
        let v = Laser::default_levels(1.939, 1.0, 11.07, 100);
        assert_eq!(v.len(), 100);
        assert!((v[0] - 1.939).abs() < 1e-15 && (v[99] - 11.07).abs() < 1e-12);
    }
}
