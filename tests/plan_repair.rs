//! Plan repair (docs/model.md, "Plan repair"): every answered cut keeps the floor for the
//! credible box's deepest corner, a repair of a plan that nothing departed from is the
//! rest of that plan, and a repair that falls short says it planned in full.

use ablation_planner::control::feedback::{self, FeedbackState, Next};
use ablation_planner::control::{PlanJob, Replan, ValidJob};
use ablation_planner::model::problem::from_value;
use ablation_planner::model::{Surface, Tissue};
use ablation_planner::planner::{robust, unsteered};
use proptest::prelude::*;
use serde_json::{json, Value};

#[path = "common/feedback.rs"]
mod fbtest;

fn job(v: Value) -> ValidJob {
    from_value::<PlanJob>(v).unwrap().validate().unwrap()
}

/// The deepest-cutting tissue the decision that left `state` planned against: the
/// credible box's low corner with identification.
fn corner(state: &FeedbackState) -> Tissue {
    let est = state.belief.estimator.as_ref().expect("identifying");
    est.estimate().in_box().bounds.deepest()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 6, ..ProptestConfig::default() })]

    /// Repaired or full, every cut a decision answers, fired on the believed surface with
    /// the credible box's deepest tissue, moves no point through the floor.
    #[test]
    fn every_answered_cut_keeps_the_floor_for_the_credible_corner(
        seed in 1u64..1000,
        low in 0.85f64..1.0,
        repair in any::<bool>(),
    ) {
        let t = Tissue::default();
        let replan = if repair { "repair" } else { "full" };
        let v = job(json!({"scenario": "two-cut",
            "planner": {"kind": "graph-search", "k_f": 1500, "max_cuts": 6},
            "control": {"mode": "feedback", "replan": replan,
                "plant": {"beta": t.beta * low, "phi": t.phi * low, "noise_std": 0.01}},
            "seed": seed}));
        let plant = v.plant.clone().unwrap();
        let p = &v.problem;
        let (mut state, mut d) = unsteered(|s| feedback::begin(&v, s));
        let mut truth = p.initial_surface();
        let mut k = 0;
        let check = |state: &FeedbackState| {
            let Some(cut) = state.next_cut else { return };
            let before = state.belief.surface();
            let mut after = before.clone();
            after.apply(&cut, &corner(state), &p.laser);
            assert!(robust::respects(p, &before, &after), "cut {cut:?} of {state:?}");
        };
        check(&state);
        while let Next::Cut(c) = d.next {
            truth = plant.execute(&truth, &c, k);
            let observed = plant.observe(&truth, k);
            k += 1;
            (state, d) = unsteered(|s| feedback::step(&v, &state, observed, s));
            check(&state);
        }
        prop_assert!(k >= 1);
    }
}

/// A plant equal to the model, no noise, no identification and no lead box: the
/// observation is exactly what the plan predicted, and the repair answers the rest of the
/// first plan, cut for cut, without searching.
#[test]
fn a_repair_of_a_plan_nothing_departed_from_is_its_rest() {
    let v = job(json!({"scenario": "two-cut",
        "planner": {"kind": "graph-search", "k_f": 3000, "lead_robust": 0.0},
        "control": {"mode": "feedback", "identify": false, "replan": "repair"}, "seed": 5}));
    assert_eq!(v.replan, Replan::Repair);
    let (s1, d1) = unsteered(|s| feedback::begin(&v, s));
    assert_eq!(
        d1.replanned,
        Some(Replan::Full),
        "the first decision plans in full"
    );
    assert!(s1.plan.len() >= 2, "a plan of several cuts: {:?}", s1.plan);
    let Next::Cut(first) = d1.next else {
        panic!("the first plan cuts")
    };
    let mut truth = v.problem.initial_surface();
    truth.apply(&first, &v.problem.tissue, &v.problem.laser);
    let (s2, d2) = unsteered(|s| feedback::step(&v, &s1, truth.clone(), s));
    assert_eq!(d2.replanned, Some(Replan::Repair));
    assert_eq!(d2.work, 0, "nothing departed: no search");
    assert_eq!(d2.next, Next::Cut(s1.plan[0]));
    assert_eq!(s2.plan, s1.plan[1..].to_vec());
    assert_eq!(s2.predicted_cost, s1.predicted_cost);
}

/// A decision with no rest to repair (a session stored before plan repair keeps none) plans
/// in full and says so; under `replan: full` every decision does, and keeps no rest.
#[test]
fn a_decision_that_falls_back_to_a_full_plan_says_so() {
    for replan in ["repair", "full"] {
        let v = job(json!({"scenario": "two-cut",
            "planner": {"kind": "graph-search", "k_f": 3000},
            "control": {"mode": "feedback", "identify": false, "replan": replan}, "seed": 2}));
        let (mut s1, d1) = unsteered(|s| feedback::begin(&v, s));
        let Next::Cut(first) = d1.next else {
            panic!("the first plan cuts")
        };
        if replan == "full" {
            assert!(s1.plan.is_empty(), "full keeps no plan");
        }
        s1.plan.clear();
        let mut truth: Surface = v.problem.initial_surface();
        truth.apply(&first, &v.problem.tissue, &v.problem.laser);
        let (s2, d2) = unsteered(|s| feedback::step(&v, &s1, truth, s));
        assert_eq!(d2.replanned, Some(Replan::Full), "{replan}");
        assert_eq!(s2.replanned, Some(Replan::Full), "{replan}");
    }
}

/// `replan` is a feedback field with two values: anything else is refused naming it.
#[test]
fn a_bad_replan_is_refused_naming_the_field() {
    for (control, field) in [
        (
            json!({"mode": "feedback", "replan": "sometimes"}),
            "control.replan",
        ),
        (json!({"replan": "full"}), "control.replan"),
    ] {
        let e = from_value::<PlanJob>(json!({"scenario": "two-cut", "control": control}))
            .and_then(|j| j.validate().map(|_| ()))
            .unwrap_err();
        assert!(
            e.errors.iter().any(|f| f.field == field),
            "{field}: {:?}",
            e.errors
        );
    }
}

/// The session of tests/sensor_heights.rs (two-cut, graph search k_f 3000, a client's
/// tissue beta -6 % and phi +3 %, noise 0.01 mm), seed 2, fed points: repaired with the
/// local search appended after the kept cuts, its answered cuts were stale ones of older
/// plans, and it ended at 3.3 % remaining (MSE 5.1e-3) where full plans end at 1.8 %
/// (4.4e-4). Re-rooted at the believed surface, the repair ends within 1.25x of full's MSE
/// (or 2e-4), with no violating point in either.
#[test]
fn a_repaired_session_ends_as_well_as_full_plans_on_the_plant_that_stalled_it() {
    use ablation_planner::control::PlantSpec;
    use ablation_planner::metrics;
    let seed = 2;
    let end = |replan: &str| {
        let v = job(json!({
            "scenario": "two-cut",
            "planner": {"kind": "graph-search", "k_f": 3000, "max_cuts": 150},
            "control": {"mode": "feedback", "noise_std": 0.01, "replan": replan},
            "seed": seed
        }));
        let t = v.problem.tissue;
        let mut spec = PlantSpec::tissue(0.94 * t.beta, 1.03 * t.phi);
        spec.noise_std = Some(0.01);
        let plant = spec.resolve(&v.problem, seed).unwrap();
        let d = fbtest::drive(&v, &plant, fbtest::Report::Points, seed);
        let p = &v.problem;
        metrics::evaluate(
            p,
            &p.initial_surface(),
            &d.truth,
            v.planner.horizon().lambda,
        )
    };
    let (full, repair) = (end("full"), end("repair"));
    eprintln!(
        "full: mse {:.3e} viol {}; repair: mse {:.3e} viol {}",
        full.mse, full.violating_points, repair.mse, repair.violating_points
    );
    assert_eq!(full.violating_points, 0);
    assert_eq!(repair.violating_points, 0);
    assert!(
        repair.mse <= 1.25 * full.mse || repair.mse <= full.mse + 2e-4,
        "repair {:.3e}, full {:.3e}",
        repair.mse,
        full.mse
    );
}
