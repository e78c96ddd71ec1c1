//! Helpers of the feedback tests (tests/adaptive.rs, tests/feedback_3d.rs): a job from JSON
//! and the floor check every executed cut must pass. Included with
//! `#[path = "common/feedback.rs"] mod fbtest;`.
#![allow(dead_code)]

use ablation_planner::control::PlanJob;
use ablation_planner::model::problem::from_value;
use ablation_planner::model::{Problem, Surface};
use serde_json::Value;

/// The job `v` describes; panics (the test's fault) where it is not one.
pub fn job(v: Value) -> PlanJob {
    from_value(v).expect("valid job")
}

/// Points of `after` below the floor that were not below it in `before`: what a cut safe
/// for a tissue must leave at 0 when fired with that tissue.
pub fn new_violations(p: &Problem, before: &Surface, after: &Surface) -> usize {
    before
        .points
        .iter()
        .zip(&after.points)
        .filter(|(b, a)| !p.violates(b.x, b.y, b.z) && p.violates(a.x, a.y, a.z))
        .count()
}

/// How an outside client reports its measurements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Report {
    /// The Lagrangian points, each with the sensor's noise.
    Points,
    /// Heights on the grid (the visible top), each with the sensor's noise; every
    /// `drop_every`-th height (counting over the grid, shifted each step) null, 0: none.
    Heights { drop_every: usize },
}

/// What a session driven by an outside client did: the true surface and the cuts.
pub struct Driven {
    pub truth: Surface,
    pub cuts: usize,
}

/// Drives a feedback controller (no plant of its own) the way an outside client drives a
/// session: it fires each cut on its own tissue (`plant`) and reports the measurement as
/// `report` says, with the noise drawn from a stream of `seed`.
pub fn drive(
    job: &ablation_planner::control::ValidJob,
    plant: &ablation_planner::control::Plant,
    report: Report,
    seed: u64,
) -> Driven {
    use ablation_planner::control::feedback::{self, Next, Observation};
    use ablation_planner::control::sensor::Envelope;
    use ablation_planner::planner::unsteered;
    use rand::SeedableRng;
    let grid = &job.problem.grid;
    let mut truth = job.problem.initial_surface();
    let (mut state, mut d) = unsteered(|st| feedback::begin(job, st));
    let mut k = 0;
    while let Next::Cut(_) = d.next {
        for cut in state.pending() {
            truth = plant.execute(&truth, &cut, k);
            k += 1;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(k as u64);
        let sd = plant.noise_std;
        let mut noise = || sd * ablation_planner::control::plant::gaussian(&mut rng);
        let observed = match report {
            Report::Points => {
                let mut s = truth.clone();
                s.points.iter_mut().for_each(|p| p.z += noise());
                Observation::Points(s)
            }
            Report::Heights { drop_every } => {
                let z = Envelope::new(&truth, grid)
                    .on_grid(grid)
                    .into_iter()
                    .enumerate()
                    .map(|(i, h)| {
                        let v = h.map(|h| h + noise());
                        let dropped = drop_every > 0 && (i + k) % drop_every == 0;
                        v.filter(|_| !dropped)
                    })
                    .collect();
                Observation::Heights(z)
            }
        };
        (state, d) = unsteered(|st| feedback::step(job, &state, observed, st));
    }
    Driven { truth, cuts: k }
}
