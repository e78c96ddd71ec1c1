//! Feedback when the model is wrong: the model check's false alarms and detections, the
//! crater shape's identification in the loop, and outliers that move nothing.

use ablation_planner::control::feedback::{self, Next, Observation};
use ablation_planner::control::{PlanJob, ValidJob};
use ablation_planner::model::problem::from_value;
use ablation_planner::planner::unsteered;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// A feedback job on two-cut with the nonlinear planner and a small cut budget.
fn job(plant: serde_json::Value, seed: u64, max_cuts: usize) -> ValidJob {
    let j: PlanJob = from_value(json!({"scenario": "two-cut",
        "planner": {"kind": "nonlinear-opt", "max_cuts": max_cuts},
        "control": {"mode": "feedback", "plant": plant}, "seed": seed}))
    .expect("valid job");
    j.validate().expect("valid job")
}

/// In class (beta and phi inside the box, the laser's spot, noise 0.01 mm), the check must
/// not cry wolf: at least 38 of 40 seeded runs never report a mismatch.
#[test]
fn in_class_noisy_plants_stay_consistent() {
    let mut quiet = 0;
    for seed in 0..40 {
        let beta = 2.995 * (0.92 + 0.004 * seed as f64);
        let phi = 1.939 * (1.06 - 0.003 * seed as f64);
        let v = job(
            json!({"beta": beta, "phi": phi, "noise_std": 0.01}),
            seed,
            8,
        );
        let r = unsteered(|s| feedback::run(&v, s));
        quiet += usize::from(r.first_mismatch.is_none());
    }
    assert!(quiet >= 38, "{quiet} of 40 in-class runs stayed consistent");
}

/// A spot 15 % tighter than the laser's is a mismatch within 10 cuts, noisy or not, and
/// the run stays safe.
#[test]
fn a_spot_15_percent_off_is_a_mismatch_within_10_cuts() {
    for (noise, seed) in [(0.01, 1), (0.01, 2), (0.0, 1)] {
        let v = job(
            json!({"beta": 2.845, "phi": 1.842, "w": 0.966 * 0.85, "noise_std": noise}),
            seed,
            10,
        );
        let r = unsteered(|s| feedback::run(&v, s));
        let first = r.first_mismatch.expect("a mismatch");
        assert!(first <= 10, "noise {noise}: first mismatch at {first}");
        let m = ablation_planner::metrics::evaluate(
            &v.problem,
            &v.problem.initial_surface(),
            &r.truth,
            2.0,
        );
        assert_eq!(m.violating_points, 0, "noise {noise}");
    }
}

/// The shape identified in the loop: a spot 8 % tighter, noiseless, is found within 3 %.
#[test]
fn the_loop_identifies_a_tighter_spot() {
    let v = job(json!({"beta": 2.845, "phi": 1.842, "w": 0.889}), 1, 10);
    let r = unsteered(|s| feedback::run(&v, s));
    let shape = r.identification.and_then(|i| i.shape).expect("a shape");
    assert!((shape.w - 0.889).abs() <= 0.03 * 0.889, "{shape:?}");
    assert!(
        r.first_mismatch.is_some(),
        "the laser's shape did not explain the craters"
    );
}

/// 1 % of the heights off by 0.5 mm (a test sensor: the plant's observation with seeded
/// outliers) move neither the estimate nor the belief: the gate refuses them.
#[test]
fn outliers_move_neither_the_estimate_nor_the_belief() {
    let v = job(
        json!({"beta": 2.845, "phi": 1.842, "noise_std": 0.01}),
        3,
        8,
    );
    let plant = v.plant.clone().expect("a plant");
    let drive = |outliers: bool| {
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let mut truth = v.problem.initial_surface();
        let (mut state, mut d) = unsteered(|s| feedback::begin(&v, s));
        let mut k = 0;
        let mut hit = Vec::new();
        while let Next::Cut(cut) = d.next {
            truth = plant.execute(&truth, &cut, k);
            // This plant's sensor tracks points (no dropouts or outliers of its own).
            let Observation::Points(mut obs) = plant.observe(&truth, k) else {
                panic!("a points sensor")
            };
            if outliers {
                for (i, p) in obs.points.iter_mut().enumerate() {
                    if rng.random::<f64>() < 0.01 {
                        p.z += if rng.random::<bool>() { 0.5 } else { -0.5 };
                        hit.push(i);
                    }
                }
            }
            k += 1;
            (state, d) = unsteered(|s| feedback::step(&v, &state, obs, s));
            if k >= 6 {
                break;
            }
        }
        (state, truth, hit)
    };
    let (clean, _, _) = drive(false);
    let (dirty, truth, hit) = drive(true);
    assert!(!hit.is_empty(), "the test sensor threw outliers");
    let (a, b) = (clean.estimate().unwrap(), dirty.estimate().unwrap());
    // Unrefused, one 0.5 mm outlier among rows of 0.01 mm noise moves theta by many sds;
    // refused, the two runs differ by the rows left out and the plans that follow.
    assert!((a.beta - b.beta).abs() < 0.5 * a.beta_sd, "{a:?} {b:?}");
    assert!((a.phi - b.phi).abs() < 0.5 * a.phi_sd, "{a:?} {b:?}");
    for i in hit {
        let z = dirty.belief.surface[i][2];
        assert!(
            (z - truth.points[i].z).abs() < 0.1,
            "point {i}: believed {z}, true {}",
            truth.points[i].z
        );
    }
}

/// The same through a depth sensor that returns heights on the grid with gaps (dropouts):
/// in class no false alarm in 20 seeded runs, and a spot 15 % tighter is a mismatch
/// within 10 cuts with 0 violating points. (Before the model check read height maps, a
/// heights sensor gave it nothing: every such run reported `consistent`.)
#[test]
fn a_heights_sensor_feeds_the_model_check() {
    let mut quiet = 0;
    for seed in 0..20 {
        let beta = 2.995 * (0.92 + 0.008 * seed as f64);
        let phi = 1.939 * (1.06 - 0.006 * seed as f64);
        let v = job(
            json!({"beta": beta, "phi": phi, "noise_std": 0.01, "dropout": 0.02}),
            seed,
            8,
        );
        let r = unsteered(|s| feedback::run(&v, s));
        quiet += usize::from(r.first_mismatch.is_none());
    }
    assert!(quiet >= 19, "{quiet} of 20 in-class runs stayed consistent");
    for seed in [1, 2] {
        let v = job(
            json!({"beta": 2.845, "phi": 1.842, "w": 0.966 * 0.85, "noise_std": 0.01,
                   "dropout": 0.02}),
            seed,
            10,
        );
        let r = unsteered(|s| feedback::run(&v, s));
        let first = r.first_mismatch.expect("a mismatch");
        assert!(first <= 10, "seed {seed}: first mismatch at {first}");
        let m = ablation_planner::metrics::evaluate(
            &v.problem,
            &v.problem.initial_surface(),
            &r.truth,
            2.0,
        );
        assert_eq!(m.violating_points, 0, "seed {seed}");
    }
}
