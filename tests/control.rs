//! The receding-horizon loop: budgets, plants, feedback with noise, sessions' decisions.

use ablation_planner::control::feedback::{self, FeedbackState, Next};
use ablation_planner::control::{self, PlanJob, StopReason};
use ablation_planner::metrics;
use ablation_planner::model::problem::from_value;
use ablation_planner::model::Tissue;
use ablation_planner::planner::unsteered;
use serde_json::json;

fn job(v: serde_json::Value) -> PlanJob {
    from_value(v).expect("valid job")
}

const GS: &str = r#"{"kind": "graph-search", "k_f": 2000}"#;

fn gs(extra: serde_json::Value) -> serde_json::Value {
    let mut p: serde_json::Value = serde_json::from_str(GS).unwrap();
    for (k, v) in extra.as_object().unwrap() {
        p[k] = v.clone();
    }
    p
}

#[test]
fn max_cuts_caps_feedforward_and_feedback() {
    for mode in ["feedforward", "feedback"] {
        let r = control::plan(&job(json!({"scenario": "square-well",
            "planner": gs(json!({"max_cuts": 3})), "control": {"mode": mode}})))
        .unwrap();
        assert_eq!(r.cuts.len(), 3, "{mode}");
        assert_eq!(r.stats.stop_reason, StopReason::MaxCuts, "{mode}");
    }
}

#[test]
fn feedforward_with_a_plant_reports_the_plants_surface() {
    let plant = Tissue {
        beta: 2.995 * 0.95,
        phi: 1.939 * 0.95,
    };
    let j = job(json!({"scenario": "two-cut", "planner": gs(json!({})),
        "control": {"plant": {"beta": plant.beta, "phi": plant.phi}}}));
    let v = j.validate().unwrap();
    let r = control::plan(&j).unwrap();
    let mut s = v.problem.initial_surface();
    s.apply_all(&r.cuts, &plant, &v.problem.laser);
    assert_eq!(
        s.to_triples(),
        r.points,
        "the cuts executed on the plant's tissue"
    );
    let mut nominal = v.problem.initial_surface();
    nominal.apply_all(&r.cuts, &v.problem.tissue, &v.problem.laser);
    assert_ne!(nominal.to_triples(), r.points);
}

#[test]
fn feedback_with_noise_is_reproducible_by_seed() {
    let run = |seed: u64| {
        control::plan(&job(json!({"scenario": "two-cut", "seed": seed,
            "planner": gs(json!({"max_cuts": 6})),
            "control": {"mode": "feedback", "plant": {"beta": 2.9, "phi": 1.9, "noise_std": 0.02}}})))
        .unwrap()
    };
    let a = run(11);
    let b = run(11);
    assert_eq!(a.cuts, b.cuts);
    assert_eq!(a.points, b.points);
    assert_ne!(run(12).cuts, a.cuts);
}

#[test]
fn the_nominal_plant_in_feedback_mode_never_violates() {
    let r = control::plan(&job(json!({"scenario": "sawtooth",
        "planner": gs(json!({"max_cuts": 15})), "control": {"mode": "feedback"}})))
    .unwrap();
    assert_eq!(r.metrics.violating_points, 0);
    assert!(!r.cuts.is_empty());
}

#[test]
fn a_feedback_step_is_a_pure_function_of_its_inputs() {
    let v = job(json!({"scenario": "two-cut", "planner": gs(json!({}))}))
        .validate()
        .unwrap();
    let s0 = v.problem.initial_surface();
    let c0 = metrics::cost(&v.problem, &s0, 2.0);
    let (st1, d1) = unsteered(|st| feedback::begin(&v, st));
    let (st2, d2) = unsteered(|st| feedback::begin(&v, st));
    assert_eq!(d1, d2);
    assert_eq!(st1, st2);
    let Next::Cut(c) = d1.next else {
        panic!("a fresh problem needs a cut")
    };
    assert!(c.power > 0.0);
    assert!(d1.predicted_cost < c0);
    assert_eq!((st1.cuts_done, st1.next_cut, st1.rounds), (0, Some(c), 1));
    // The same state and observation give the same step, also through a stored copy.
    let mut after = s0.clone();
    after.apply(&c, &v.problem.tissue, &v.problem.laser);
    let stored: FeedbackState =
        serde_json::from_str(&serde_json::to_string(&st1).unwrap()).unwrap();
    let (a, da) = unsteered(|st| feedback::step(&v, &st1, after.clone(), st));
    let (b, db) = unsteered(|st| feedback::step(&v, &stored, after.clone(), st));
    assert_eq!((a.clone(), da), (b, db));
    assert_eq!(a.cuts_done, 1);
    assert_eq!(a.belief.surface, after.to_triples());
    // Already at the objective: nothing left to gain.
    let flat = job(
        json!({"problem": {"grid": {"x": [0.0, 1.0, 2.0]}, "objective": [0.0, 0.0, 0.0],
        "tissue": {"beta": 3.0, "phi": 2.0}}, "planner": gs(json!({}))}),
    )
    .validate()
    .unwrap();
    let (done, d) = unsteered(|st| feedback::begin(&flat, st));
    assert_eq!(d.next, Next::Done(StopReason::Converged));
    assert!(done.is_done());
    // A done state answers done again without planning.
    let (again, d) =
        unsteered(|st| feedback::step(&flat, &done, flat.problem.initial_surface(), st));
    assert_eq!(
        (again, d.next, d.work),
        (done, Next::Done(StopReason::Converged), 0)
    );
    // Budget spent.
    let spent = FeedbackState {
        cuts_done: 9_999,
        ..st1
    };
    let (_, d) = unsteered(|st| feedback::step(&v, &spent, s0.clone(), st));
    assert_eq!(d.next, Next::Done(StopReason::MaxCuts));
}

#[test]
fn bad_control_fields_are_named() {
    let e = job(
        json!({"scenario": "two-cut", "control": {"mode": "feedback",
        "plant": {"beta": -1.0, "phi": 1.0, "noise_std": -0.1}}}),
    )
    .validate()
    .unwrap_err();
    let fields: Vec<_> = e.errors.iter().map(|e| e.field.as_str()).collect();
    assert!(fields.contains(&"control.plant.beta"), "{fields:?}");
    assert!(fields.contains(&"control.plant.noise_std"), "{fields:?}");
    let e = from_value::<PlanJob>(json!({"scenario": "two-cut", "control": {"mode": "sideways"}}))
        .unwrap_err();
    assert!(e.errors[0].field.contains("control.mode"), "{e}");
}

#[test]
fn a_bad_planner_field_is_named_exactly() {
    let e = control::parse_job(json!({"scenario": "two-cut",
        "planner": {"kind": "graph-search", "k_f": "many"}}))
    .unwrap_err();
    assert_eq!(e.errors[0].field, "planner.k_f", "{e}");
    let e = control::parse_job(json!({"scenario": "two-cut",
        "planner": {"kind": "nonlinear-opt", "bogus": 1}}))
    .unwrap_err();
    assert!(e.errors[0].field.starts_with("planner"), "{e}");
    assert!(e.to_string().contains("bogus"), "{e}");
    assert!(control::parse_job(json!({"scenario": "two-cut"})).is_ok());
}

/// Feedback that identifies the tissue: against the paper's mismatch (beta and phi 5 % low)
/// with sensor noise, the estimate is within 3 % after 5 cuts and no true point is cut below
/// the floor, with either planner.
#[test]
fn feedback_with_identification_learns_the_tissue_and_stays_safe() {
    let truth = Tissue {
        beta: 2.845,
        phi: 1.842,
    };
    for planner in [
        json!({"kind": "nonlinear-opt", "max_cuts": 12}),
        gs(json!({"max_cuts": 8})),
    ] {
        let r = control::plan(&job(
            json!({"scenario": "two-cut", "planner": planner, "seed": 3,
            "control": {"mode": "feedback", "identify": true,
                        "plant": {"beta": truth.beta, "phi": truth.phi, "noise_std": 0.01}}}),
        ))
        .unwrap();
        assert_eq!(r.metrics.violating_points, 0, "{planner}");
        let id = r.identification.as_ref().expect("an identification");
        assert_eq!(
            id.history.len(),
            r.cuts.len(),
            "{planner}: one estimate per cut"
        );
        let at5 = id.history.iter().find(|h| h.cuts == 5).expect("5 cuts");
        assert!(
            (at5.beta / truth.beta - 1.0).abs() < 0.03 && (at5.phi / truth.phi - 1.0).abs() < 0.03,
            "{planner}: {at5:?}"
        );
        assert!(
            id.bounds.beta.lo <= truth.beta && truth.beta <= id.bounds.beta.hi,
            "{planner}: {id:?}"
        );
        assert!(id.beta_sd > 0.0 && id.phi_sd > 0.0);
    }
    // Feedback identifies by default; `identify: false` has no identification, and
    // feed-forward cannot identify (asking for it is an error, not asking plans without).
    let fb = |control: serde_json::Value| {
        control::plan(&job(
            json!({"scenario": "two-cut", "planner": gs(json!({"max_cuts": 2})),
            "control": control}),
        ))
        .unwrap()
    };
    assert!(fb(json!({"mode": "feedback"})).identification.is_some());
    assert!(fb(json!({"mode": "feedback", "identify": false}))
        .identification
        .is_none());
    assert!(fb(json!({"mode": "feedforward"})).identification.is_none());
    let e = job(json!({"scenario": "two-cut", "control": {"identify": true, "uncertainty": 0.7}}))
        .validate()
        .unwrap_err();
    let fields: Vec<_> = e.errors.iter().map(|e| e.field.as_str()).collect();
    assert!(fields.contains(&"control.identify"), "{fields:?}");
    assert!(fields.contains(&"control.uncertainty"), "{fields:?}");
}
