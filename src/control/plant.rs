//! The built-in plant simulator (docs/model.md, "Plants outside the model"): the
//! point-ablation model with its own "true" tissue, beam radius and profile order, tissue
//! that may differ by place or depth (patches), pulse energy that may jitter, and a sensor
//! with Gaussian noise, outliers and dropouts. Every draw comes from a ChaCha stream fixed by
//! the job's seed and the cut's (or the measurement's) number, so a seed reproduces a run.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::sensor::{Envelope, Observation};
use crate::model::beam::CutKernel;
use crate::model::grid::Grid;
use crate::model::problem::{FieldError, ValidationError, MAX_MAGNITUDE};
use crate::model::{Cut, Laser, Problem, Surface, Tissue};

/// The largest super-Gaussian order a plant may have.
pub const MAX_ORDER: f64 = 10.0;

/// `control.plant` as sent: true beta and phi, optional beam radius and order, patches of
/// other tissue, pulse jitter, and the sensor's noise (mm, 1 sigma), outliers and dropouts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    pub beta: f64,
    pub phi: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w: Option<f64>,
    /// The beam's super-Gaussian order P (1: Gaussian), whatever the laser says.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub order: Option<f64>,
    /// Boxes where the tissue differs: a point takes the first holding it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub patches: Vec<PatchSpec>,
    /// Relative sd of each executed cut's energy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pulse_jitter: Option<f64>,
    /// Probability that an observed height is an outlier, off by +-`outlier_mm`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outlier_rate: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outlier_mm: Option<f64>,
    /// Probability that an observed height is missing.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dropout: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_std: Option<f64>,
}

/// A box of other tissue as sent: ranges in problem coordinates (`y` and `z` default to
/// everywhere; a `z` range makes a layer).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatchSpec {
    pub x: [f64; 2],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<[f64; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z: Option<[f64; 2]>,
    pub beta: f64,
    pub phi: f64,
}

/// A resolved box of other tissue.
#[derive(Debug, Clone, PartialEq)]
pub struct Patch {
    pub x: [f64; 2],
    pub y: [f64; 2],
    pub z: [f64; 2],
    pub tissue: Tissue,
}

impl Patch {
    fn holds(&self, p: &nalgebra::Point3<f64>) -> bool {
        let inside = |r: [f64; 2], v: f64| r[0] <= v && v <= r[1];
        inside(self.x, p.x) && inside(self.y, p.y) && inside(self.z, p.z)
    }
}

/// The plant's sensor: what each measurement adds to the truth.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Sensor {
    pub noise_std: f64,
    pub outlier_rate: f64,
    pub outlier_mm: f64,
    pub dropout: f64,
}

impl Sensor {
    /// Whether the sensor returns heights on the grid (with outliers or gaps) rather than
    /// the Lagrangian points.
    pub fn gives_heights(&self) -> bool {
        self.outlier_rate > 0.0 || self.dropout > 0.0
    }
}

/// A resolved plant.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    pub tissue: Tissue,
    pub laser: Laser,
    pub noise_std: f64,
    pub seed: u64,
    pub patches: Vec<Patch>,
    pub pulse_jitter: f64,
    pub sensor: Sensor,
    /// The grid a height sensor measures on (the problem's).
    pub grid: Grid,
}

/// Checks and collects field errors for [`PlantSpec::resolve`].
struct Checks(Vec<FieldError>);

impl Checks {
    fn bad(&mut self, field: &str, message: String) {
        self.0.push(FieldError {
            field: field.into(),
            message,
        });
    }

    fn tissue(&mut self, prefix: &str, beta: f64, phi: f64) {
        if !beta.is_finite() || beta <= 0.0 || beta > MAX_MAGNITUDE {
            self.bad(
                &format!("{prefix}beta"),
                format!("must be a finite number > 0, got {beta}"),
            );
        }
        if !phi.is_finite() || !(0.0..=MAX_MAGNITUDE).contains(&phi) {
            self.bad(
                &format!("{prefix}phi"),
                format!("must be a finite number >= 0, got {phi}"),
            );
        }
    }

    /// A number in `[0, hi]`, default 0.
    fn rate(&mut self, field: &str, v: Option<f64>, hi: f64) -> f64 {
        let v = v.unwrap_or(0.0);
        if !v.is_finite() || !(0.0..=hi).contains(&v) {
            self.bad(
                field,
                format!("must be a finite number in [0, {hi}], got {v}"),
            );
        }
        v.clamp(0.0, hi)
    }

    /// A range `[lo, hi]` with lo <= hi, finite.
    fn range(&mut self, field: &str, r: Option<[f64; 2]>) -> [f64; 2] {
        let Some([lo, hi]) = r else {
            return [f64::NEG_INFINITY, f64::INFINITY];
        };
        if !lo.is_finite()
            || !hi.is_finite()
            || lo.abs() > MAX_MAGNITUDE
            || hi.abs() > MAX_MAGNITUDE
        {
            self.bad(
                field,
                format!("must be two finite numbers, got [{lo}, {hi}]"),
            );
        } else if lo > hi {
            self.bad(
                field,
                format!("must be [lo, hi] with lo <= hi, got [{lo}, {hi}]"),
            );
        }
        [lo, hi]
    }
}

impl PlantSpec {
    /// The spec with its tissue alone (every other member absent).
    pub fn tissue(beta: f64, phi: f64) -> PlantSpec {
        PlantSpec {
            beta,
            phi,
            w: None,
            order: None,
            patches: Vec::new(),
            pulse_jitter: None,
            outlier_rate: None,
            outlier_mm: None,
            dropout: None,
            noise_std: None,
        }
    }

    pub fn resolve(&self, problem: &Problem, seed: u64) -> Result<Plant, ValidationError> {
        let mut c = Checks(Vec::new());
        c.tissue("", self.beta, self.phi);
        if let Some(w) = self.w {
            if !w.is_finite() || w <= 0.0 || w > MAX_MAGNITUDE {
                c.bad("w", format!("must be a finite number > 0, got {w}"));
            }
        }
        if let Some(o) = self.order {
            if !o.is_finite() || !(1.0..=MAX_ORDER).contains(&o) {
                c.bad(
                    "order",
                    format!("must be a number in [1, {MAX_ORDER}], got {o}"),
                );
            }
        }
        let mut patches = Vec::with_capacity(self.patches.len());
        for (i, p) in self.patches.iter().enumerate() {
            let at = format!("patches[{i}].");
            c.tissue(&at, p.beta, p.phi);
            patches.push(Patch {
                x: c.range(&format!("{at}x"), Some(p.x)),
                y: c.range(&format!("{at}y"), p.y),
                z: c.range(&format!("{at}z"), p.z),
                tissue: Tissue {
                    beta: p.beta,
                    phi: p.phi,
                },
            });
        }
        let sensor = Sensor {
            noise_std: c.rate("noise_std", self.noise_std, 1e3),
            outlier_rate: c.rate("outlier_rate", self.outlier_rate, 1.0),
            outlier_mm: c.rate("outlier_mm", self.outlier_mm, 1e3),
            dropout: c.rate("dropout", self.dropout, 1.0),
        };
        if sensor.dropout >= 1.0 {
            c.bad(
                "dropout",
                "must be below 1: a sensor that drops every height sees nothing".into(),
            );
        }
        let pulse_jitter = c.rate("pulse_jitter", self.pulse_jitter, 1.0);
        if !c.0.is_empty() {
            return Err(ValidationError { errors: c.0 });
        }
        let mut laser = problem.laser.clone();
        if let Some(w) = self.w {
            laser.w = w;
        }
        if let Some(o) = self.order {
            laser.order = o;
        }
        Ok(Plant {
            tissue: Tissue {
                beta: self.beta,
                phi: self.phi,
            },
            laser,
            noise_std: sensor.noise_std,
            seed,
            patches,
            pulse_jitter,
            sensor,
            grid: problem.grid.clone(),
        })
    }
}

/// Stream salts: one stream family per kind of draw, so that adding one kind leaves the
/// others' draws as they were.
const NOISE_SALT: u64 = 0x6f62_7365_7276_6521;
const JITTER_SALT: u64 = 0x6a69_7474_6572_2121;
const SENSOR_SALT: u64 = 0x7365_6e73_6f72_2121;

impl Plant {
    /// The nominal model as a plant: no mismatch, no noise.
    pub fn nominal(problem: &Problem, seed: u64) -> Plant {
        Plant {
            tissue: problem.tissue,
            laser: problem.laser.clone(),
            noise_std: 0.0,
            seed,
            patches: Vec::new(),
            pulse_jitter: 0.0,
            sensor: Sensor::default(),
            grid: problem.grid.clone(),
        }
    }

    /// The tissue at `p`: the first patch holding it, else the plant's.
    pub fn tissue_at(&self, p: &nalgebra::Point3<f64>) -> Tissue {
        self.patches
            .iter()
            .find(|b| b.holds(p))
            .map_or(self.tissue, |b| b.tissue)
    }

    /// The cut as the laser fires it: its energy scaled by max(0, 1 + j N(0, 1)), drawn
    /// from stream `k` (the cuts done before it).
    pub fn fired(&self, cut: &Cut, k: usize) -> Cut {
        if self.pulse_jitter <= 0.0 {
            return *cut;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ JITTER_SALT);
        rng.set_stream(k as u64);
        let f = (1.0 + self.pulse_jitter * gaussian(&mut rng)).max(0.0);
        Cut {
            power: cut.power * f,
            ..*cut
        }
    }

    /// The true surface after executing `cut`, the plant's `k`-th (numbered from 0), on
    /// `truth`. Each point is cut with the tissue at its position before the cut.
    pub fn execute(&self, truth: &Surface, cut: &Cut, k: usize) -> Surface {
        let cut = self.fired(cut, k);
        let mut s = truth.clone();
        if self.patches.is_empty() {
            s.apply(&cut, &self.tissue, &self.laser);
            return s;
        }
        let kernel = |t: &Tissue| CutKernel::new(&cut, t, &self.laser);
        let base = kernel(&self.tissue);
        let own: Vec<CutKernel> = self.patches.iter().map(|b| kernel(&b.tissue)).collect();
        for p in &mut s.points {
            let k = self
                .patches
                .iter()
                .position(|b| b.holds(p))
                .map_or(&base, |i| &own[i]);
            *p = k.displace(p);
        }
        s
    }

    /// Executes `cut` (the `k`-th) and measures the points: (truth, observed points with the
    /// sensor's Gaussian noise). What a tracked-point sensor gives; [`Plant::observe`] is
    /// the plant's own sensor.
    pub fn step(&self, truth: &Surface, cut: &Cut, k: usize) -> (Surface, Surface) {
        let t = self.execute(truth, cut, k);
        let observed = self.noisy(&t, k);
        (t, observed)
    }

    /// What the sensor reports after `step` cuts: the truth with N(0, noise_std^2) on each
    /// z (stream `step`). A sensor with outliers or dropouts reports heights on the grid
    /// instead (the visible top of the surface), each an outlier or missing with the
    /// sensor's probabilities.
    pub fn observe(&self, truth: &Surface, step: usize) -> Observation {
        if !self.sensor.gives_heights() {
            return Observation::Points(self.noisy(truth, step));
        }
        let env = Envelope::new(truth, &self.grid);
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ SENSOR_SALT);
        rng.set_stream(step as u64);
        let s = &self.sensor;
        let mut z = env.on_grid(&self.grid);
        for h in &mut z {
            let noise = s.noise_std * gaussian(&mut rng);
            let outlier = rng.random::<f64>() < s.outlier_rate;
            let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
            let lost = rng.random::<f64>() < s.dropout;
            *h = match *h {
                Some(v) if !lost => {
                    Some(v + noise + if outlier { sign * s.outlier_mm } else { 0.0 })
                }
                _ => None,
            };
        }
        Observation::Heights(z)
    }

    /// The truth with N(0, noise_std^2) on each z, drawn from stream `step`.
    fn noisy(&self, truth: &Surface, step: usize) -> Surface {
        if self.noise_std == 0.0 {
            return truth.clone();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ NOISE_SALT);
        rng.set_stream(step as u64);
        let mut s = truth.clone();
        for p in &mut s.points {
            p.z += self.noise_std * gaussian(&mut rng);
        }
        s
    }
}

/// Standard normal draw (Box-Muller), to avoid a dependency for one distribution.
pub fn gaussian(rng: &mut impl Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
