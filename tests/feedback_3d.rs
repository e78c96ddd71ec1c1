//! 3-D closed loop (docs/model.md 5.5, "Observing every n cuts"): `control.observe_every`
//! executes batches of cuts between observations, every cut of a batch safe for the
//! estimate's credible box, on a small 3-D problem (seconds, not the tumour's minutes).

use ablation_planner::control::feedback::{self, Next};
use ablation_planner::control::{self, Observe, PlanJob};
use ablation_planner::metrics;
use ablation_planner::model::problem::from_value;
use ablation_planner::model::Tissue;
use ablation_planner::planner::unsteered;
use serde_json::{json, Value};

#[path = "common/feedback.rs"]
mod fbtest;
use fbtest::{job, new_violations};

/// A 16 x 16 grid over [-4, 4]^2 mm: a bowl 1.5 mm deep to remove, the floor 0.4 mm
/// below it.
fn bowl() -> Value {
    let xs: Vec<f64> = (0..16).map(|i| -4.0 + 8.0 * i as f64 / 15.0).collect();
    // Rows z[iy][ix].
    let zd: Vec<Vec<f64>> = xs
        .iter()
        .map(|&y| {
            xs.iter()
                .map(|&x: &f64| -1.5 * (-(x * x + y * y) / 6.0).exp())
                .collect()
        })
        .collect();
    let zc: Vec<Vec<f64>> = zd
        .iter()
        .map(|r| r.iter().map(|z| z - 0.4).collect())
        .collect();
    json!({"grid": {"x": xs, "y": xs}, "objective": zd, "constraint": zc,
           "tissue": {"beta": 2.995, "phi": 1.939}})
}

/// The mismatched, noisy plant of issue 9's 3-D target: beta 10 % and phi 8 % low.
fn plant() -> Value {
    json!({"beta": 2.995 * 0.90, "phi": 1.939 * 0.92, "noise_std": 0.01})
}

fn planner() -> Value {
    json!({"kind": "graph-search", "k_f": 1500, "max_cuts": 60})
}

/// With observe_every 6 the controller executes batches of at most 6 cuts (6 while the
/// plan has them), observes once per batch, and every batch, fired on the surface it
/// believes, violates nothing for any corner of the credible box it planned against; the
/// plant's true surface never goes below the floor, and the estimate learns the tissue.
#[test]
fn batches_of_observe_every_cuts_are_safe_for_the_box_and_observed_once() {
    let v = job(json!({"problem": bowl(), "planner": planner(), "seed": 2,
        "control": {"mode": "feedback", "identify": true, "plant": plant(),
                    "observe_every": 6}}))
    .validate()
    .unwrap();
    assert_eq!(v.observe, Observe::Every(6));
    let p = &v.problem;
    let plant = v.plant.clone().unwrap();
    let mut truth = p.initial_surface();
    let (mut state, mut d) = unsteered(|st| feedback::begin(&v, st));
    let (mut batches, mut full, mut cuts) = (0, 0, 0);
    while let Next::Cut(first) = d.next {
        let batch = state.pending();
        assert_eq!(batch[0], first, "next_cut is the batch's first");
        assert!(batch.len() <= 6, "batch of {}", batch.len());
        full += usize::from(batch.len() == 6);
        let e = state.estimate().expect("identifying");
        let believed = state.belief.surface();
        for beta in e.bounds.beta {
            for phi in e.bounds.phi {
                let mut s = believed.clone();
                s.apply_all(&batch, &Tissue { beta, phi }, &p.laser);
                assert_eq!(
                    new_violations(p, &believed, &s),
                    0,
                    "batch {batches} on corner ({beta}, {phi})"
                );
            }
        }
        for (i, c) in batch.iter().enumerate() {
            truth = plant.execute(&truth, c, cuts + i);
        }
        cuts += batch.len();
        batches += 1;
        let observed = plant.observe(&truth, cuts - 1);
        (state, d) = unsteered(|st| feedback::step(&v, &state, observed, st));
        assert_eq!(state.cuts_done, cuts, "the state counts every executed cut");
    }
    assert!(full >= 2, "{full} full batches of {batches}");
    assert!(cuts > 6, "{cuts} cuts");
    assert_eq!(metrics::violating_points(p, &truth), 0);
    let e = state.estimate().unwrap();
    assert!(
        (e.beta / (2.995 * 0.90) - 1.0).abs() < 0.03 && (e.phi / (1.939 * 0.92) - 1.0).abs() < 0.03,
        "{e:?}"
    );
}

/// The job's loop observes once per batch: its identification history has one entry per
/// observation, at most observe_every cuts apart, and the plan removes tissue safely.
#[test]
fn the_feedback_job_observes_every_n_cuts() {
    let r = control::plan(&job(
        json!({"problem": bowl(), "planner": planner(), "seed": 1,
        "control": {"mode": "feedback", "identify": true, "plant": plant(),
                    "observe_every": 5}}),
    ))
    .unwrap();
    assert_eq!(r.metrics.violating_points, 0);
    let id = r.identification.expect("identifying");
    let mut last = 0;
    for h in &id.history {
        assert!(h.cuts > last && h.cuts - last <= 5, "{:?}", id.history);
        last = h.cuts;
    }
    assert_eq!(
        last,
        r.cuts.len(),
        "the last observation follows the last cut"
    );
    assert!(
        id.history.len() < r.cuts.len(),
        "fewer observations than cuts"
    );
    assert!(
        r.metrics.remaining_pct < 50.0,
        "removes tissue: {:?}",
        r.metrics
    );
}

/// The 3-D default observes one cut at a time until the estimate has settled, then runs
/// whole re-plans between observations; 2-D keeps observing every cut. Bad values are
/// refused naming the field.
#[test]
fn the_default_batches_in_3d_once_settled_and_bad_values_are_refused() {
    let v = job(json!({"problem": bowl(), "planner": planner(), "seed": 1,
        "control": {"mode": "feedback", "identify": true, "plant": plant()}}))
    .validate()
    .unwrap();
    assert_eq!(v.observe, Observe::Settled);
    let r = unsteered(|st| feedback::run(&v, st));
    assert_eq!(metrics::violating_points(&v.problem, &r.truth), 0);
    let id = r.identification.unwrap();
    let first_batch = id.history.windows(2).find(|w| w[1].cuts - w[0].cuts > 1);
    assert!(
        id.history[0].cuts == 1 && first_batch.is_some(),
        "{:?}",
        id.history
    );
    assert!(id.history.len() < r.cuts.len());
    let two = job(json!({"scenario": "two-cut", "control": {"mode": "feedback"}}))
        .validate()
        .unwrap();
    assert_eq!(two.observe, Observe::Every(1));
    for (bad, field) in [
        (json!(0), "control.observe_every"),
        (json!(100_001), "control.observe_every"),
        (json!(2.5), "observe_every"),
        (json!(-1), "observe_every"),
    ] {
        let e = from_value::<PlanJob>(json!({"scenario": "two-cut",
            "control": {"mode": "feedback", "observe_every": bad}}))
        .map_err(|e| e.errors)
        .and_then(|j| j.validate().map_err(|e| e.errors));
        let errs = e.expect_err("refused");
        assert!(
            errs.iter().any(|f| f.field.contains(field)),
            "{bad}: {errs:?}"
        );
    }
    let ff = job(json!({"scenario": "two-cut", "control": {"observe_every": 3}}))
        .validate()
        .unwrap_err();
    assert!(ff.errors.iter().any(|f| f.field == "control.observe_every"));
}
