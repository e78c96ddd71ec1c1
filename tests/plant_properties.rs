//! The plant simulator's members (docs/model.md, "Plants outside the model"): each changes
//! what it should and nothing else, and a seed reproduces every draw.

use ablation_planner::control::sensor::Observation;
use ablation_planner::control::{Plant, PlantSpec};
use ablation_planner::model::problem::from_value;
use ablation_planner::model::{Cut, Problem, Surface};
use proptest::prelude::*;
use serde_json::json;

fn two_cut() -> Problem {
    ablation_planner::scenario::problem("two-cut")
        .unwrap()
        .validate()
        .unwrap()
}

fn plant(p: &Problem, extra: serde_json::Value, seed: u64) -> Plant {
    let mut v = json!({"beta": p.tissue.beta, "phi": p.tissue.phi});
    v.as_object_mut()
        .unwrap()
        .extend(extra.as_object().unwrap().clone());
    let spec: PlantSpec = from_value(v).unwrap();
    spec.resolve(p, seed).unwrap()
}

fn heights(o: Observation) -> Vec<Option<f64>> {
    match o {
        Observation::Heights(z) => z,
        Observation::Points(_) => panic!("a height sensor"),
    }
}

fn cut() -> impl Strategy<Value = Cut> {
    (-3.0..3.0f64, -0.4..0.4f64, 4.0..14.0f64).prop_map(|(x, t, power)| Cut {
        x,
        y: 0.0,
        theta_x: t,
        theta_y: 0.0,
        power,
    })
}

/// The surface after `cuts`, on `plant`.
fn run(plant: &Plant, p: &Problem, cuts: &[Cut]) -> Surface {
    cuts.iter()
        .enumerate()
        .fold(p.initial_surface(), |s, (k, c)| plant.execute(&s, c, k))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn order_changes_the_crater_but_not_its_centre(c in cut(), order in 1.2..3.0f64) {
        let p = two_cut();
        let c = Cut { theta_x: 0.0, ..c };
        let gauss = plant(&p, json!({}), 1);
        let flat = plant(&p, json!({"order": order}), 1);
        let (a, b) = (run(&gauss, &p, &[c]), run(&flat, &p, &[c]));
        // A vertical beam: x stays, and a point on the axis (g = 1 whatever P) cuts alike.
        for (q, r) in a.points.iter().zip(&b.points) {
            prop_assert_eq!(q.x, r.x);
            if (q.x - c.x).abs() < 1e-12 {
                prop_assert!((q.z - r.z).abs() < 1e-12);
            }
        }
        prop_assert_eq!(flat.tissue, gauss.tissue);
        prop_assert_eq!(flat.laser.w, gauss.laser.w);
    }

    #[test]
    fn a_patch_cuts_its_own_points_with_its_tissue_and_leaves_the_rest(
        c in cut(), lo in -3.0..0.0f64, width in 0.5..3.0f64, f in 0.75..1.25f64,
    ) {
        let p = two_cut();
        let t = p.tissue;
        let base = plant(&p, json!({}), 1);
        let patched = plant(&p, json!({"patches": [
            {"x": [lo, lo + width], "beta": f * t.beta, "phi": f * t.phi}]}), 1);
        let other = plant(&p, json!({}), 1);
        let other = Plant { tissue: ablation_planner::model::Tissue { beta: f * t.beta, phi: f * t.phi }, ..other };
        let start = p.initial_surface();
        let (a, b, o) = (base.execute(&start, &c, 0), patched.execute(&start, &c, 0), other.execute(&start, &c, 0));
        for (i, q) in start.points.iter().enumerate() {
            let inside = q.x >= lo && q.x <= lo + width;
            let want = if inside { o.points[i] } else { a.points[i] };
            prop_assert_eq!(b.points[i], want, "point {} at x {}", i, q.x);
        }
    }

    #[test]
    fn jitter_scales_each_cuts_energy_alone_and_a_seed_repeats_it(
        c in cut(), j in 0.01..0.05f64, seed in 0u64..1000,
    ) {
        let p = two_cut();
        let jit = plant(&p, json!({"pulse_jitter": j}), seed);
        let fired = jit.fired(&c, 3);
        prop_assert_eq!((fired.x, fired.theta_x), (c.x, c.theta_x));
        prop_assert!(fired.power >= 0.0 && (fired.power / c.power - 1.0).abs() < 8.0 * j);
        prop_assert_eq!(jit.fired(&c, 3), fired, "the same seed and cut number, the same draw");
        prop_assert_eq!(jit.execute(&p.initial_surface(), &c, 3), plant(&p, json!({}), seed).execute(&p.initial_surface(), &fired, 0));
        prop_assert_eq!(plant(&p, json!({}), seed).fired(&c, 3), c);
    }

    #[test]
    fn outliers_move_some_heights_by_their_size_and_nothing_else(
        cuts in proptest::collection::vec(cut(), 1..3), rate in 0.05..0.5f64, mm in 0.1..0.5f64,
        seed in 0u64..1000,
    ) {
        let p = two_cut();
        let clean = plant(&p, json!({"dropout": 0.1, "noise_std": 0.01}), seed);
        let dirty = plant(&p, json!({"dropout": 0.1, "noise_std": 0.01, "outlier_rate": rate, "outlier_mm": mm}), seed);
        let truth = run(&clean, &p, &cuts);
        prop_assert_eq!(&run(&dirty, &p, &cuts), &truth, "the sensor does not touch the tissue");
        let (a, b) = (heights(clean.observe(&truth, 2)), heights(dirty.observe(&truth, 2)));
        for (x, y) in a.iter().zip(&b) {
            prop_assert_eq!(x.is_some(), y.is_some(), "the same heights missing");
            if let (Some(x), Some(y)) = (x, y) {
                let d = (y - x).abs();
                prop_assert!(d < 1e-9 || (d - mm).abs() < 1e-9, "off by {}", d);
            }
        }
        prop_assert_eq!(heights(dirty.observe(&truth, 2)), b, "a seed repeats the draws");
    }

    #[test]
    fn dropouts_only_remove_heights(
        cuts in proptest::collection::vec(cut(), 1..3), d in 0.05..0.5f64, seed in 0u64..1000,
    ) {
        let p = two_cut();
        let few = plant(&p, json!({"dropout": 1e-9, "noise_std": 0.01}), seed);
        let many = plant(&p, json!({"dropout": d, "noise_std": 0.01}), seed);
        let truth = run(&few, &p, &cuts);
        let (a, b) = (heights(few.observe(&truth, 1)), heights(many.observe(&truth, 1)));
        prop_assert!(b.iter().any(Option::is_some));
        for (x, y) in a.iter().zip(&b) {
            if let Some(y) = y {
                prop_assert_eq!(Some(*y), *x);
            }
        }
    }
}

#[test]
fn a_sensor_without_outliers_or_dropouts_measures_the_points() {
    let p = two_cut();
    let s = plant(&p, json!({"noise_std": 0.01}), 1);
    assert!(matches!(
        s.observe(&p.initial_surface(), 0),
        Observation::Points(_)
    ));
}
