//! The built-in plant simulator: the same point-ablation model with its own "true" tissue
//! parameters (and beam radius), observed with optional seeded Gaussian noise on z.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::model::problem::{FieldError, ValidationError, MAX_MAGNITUDE};
use crate::model::{Cut, Laser, Problem, Surface, Tissue};

/// `control.plant` as sent: true beta and phi, optional beam radius and noise (mm, 1 sigma).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    pub beta: f64,
    pub phi: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_std: Option<f64>,
}

/// A resolved plant.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    pub tissue: Tissue,
    pub laser: Laser,
    pub noise_std: f64,
    pub seed: u64,
}

impl PlantSpec {
    pub fn resolve(&self, problem: &Problem, seed: u64) -> Result<Plant, ValidationError> {
        let mut errors = Vec::new();
        let mut bad = |f: &str, m: String| {
            errors.push(FieldError {
                field: f.into(),
                message: m,
            })
        };
        if !self.beta.is_finite() || self.beta <= 0.0 || self.beta > MAX_MAGNITUDE {
            bad(
                "beta",
                format!("must be a finite number > 0, got {}", self.beta),
            );
        }
        if !self.phi.is_finite() || self.phi < 0.0 || self.phi > MAX_MAGNITUDE {
            bad(
                "phi",
                format!("must be a finite number >= 0, got {}", self.phi),
            );
        }
        if let Some(w) = self.w {
            if !w.is_finite() || w <= 0.0 || w > MAX_MAGNITUDE {
                bad("w", format!("must be a finite number > 0, got {w}"));
            }
        }
        let noise = self.noise_std.unwrap_or(0.0);
        if !noise.is_finite() || !(0.0..=1e3).contains(&noise) {
            bad(
                "noise_std",
                format!("must be a finite number >= 0, got {noise}"),
            );
        }
        if !errors.is_empty() {
            return Err(ValidationError { errors });
        }
        let mut laser = problem.laser.clone();
        if let Some(w) = self.w {
            laser.w = w;
        }
        Ok(Plant {
            tissue: Tissue {
                beta: self.beta,
                phi: self.phi,
            },
            laser,
            noise_std: noise,
            seed,
        })
    }
}

impl Plant {
    /// The nominal model as a plant: no mismatch, no noise.
    pub fn nominal(problem: &Problem, seed: u64) -> Plant {
        Plant {
            tissue: problem.tissue,
            laser: problem.laser.clone(),
            noise_std: 0.0,
            seed,
        }
    }

    /// The true surface after executing `cut` on `truth`.
    pub fn execute(&self, truth: &Surface, cut: &Cut) -> Surface {
        let mut s = truth.clone();
        s.apply(cut, &self.tissue, &self.laser);
        s
    }

    /// Executes `cut` on the true surface and measures it: (truth, observed). `k`, the cuts
    /// done before this one, fixes the noise drawn.
    pub fn step(&self, truth: &Surface, cut: &Cut, k: usize) -> (Surface, Surface) {
        let t = self.execute(truth, cut);
        let observed = self.observe(&t, k);
        (t, observed)
    }

    /// What the sensor reports after `step` cuts: the truth with N(0, noise_std^2) on each z,
    /// drawn from a stream fixed by (seed, step).
    pub fn observe(&self, truth: &Surface, step: usize) -> Surface {
        if self.noise_std == 0.0 {
            return truth.clone();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x6f62_7365_7276_6521);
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
