//! The nonlinear-optimisation planner (docs/model.md 5.1): feasibility, improvement, cancel,
//! determinism. Its figures come from `ablation-planner bench`, not from tests.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use ablation_planner::metrics;
use ablation_planner::model::problem::from_value;
use ablation_planner::model::{Problem, ProblemSpec, Surface};
use ablation_planner::planner::nonlinear::{NlpParams, NonlinearOpt};
use ablation_planner::planner::policy::{lead_robust, Execution};
use ablation_planner::planner::{unsteered, Planner, Progress, RoundPlan, Steering};
use serde_json::json;

fn scenario(name: &str) -> Problem {
    ablation_planner::scenario::problem(name)
        .unwrap()
        .validate()
        .unwrap()
}

/// One round of the nonlinear planner as a feedback step runs it: the lead box at its
/// first-cut default unless `params` sets one.
fn plan_round(
    p: &Problem,
    state: &Surface,
    params: &NlpParams,
    lambda: f64,
    steer: &Steering,
    done: Progress,
) -> RoundPlan {
    let lead = lead_robust(params.lead_robust, Execution::FirstCutOnly);
    NonlinearOpt::new(params, lambda, lead).plan_round(p, state, 1, done.round, steer, done)
}

fn round(p: &Problem, state: &Surface, params: &NlpParams) -> RoundPlan {
    unsteered(|s| plan_round(p, state, params, 2.0, s, Progress::default()))
}

/// Re-simulates the plan's cuts and checks the floor point by point.
fn check_plan(p: &Problem, state: &Surface, r: &RoundPlan) {
    let mut s = state.clone();
    s.apply_all(&r.cuts, &p.tissue, &p.laser);
    assert_eq!(s, r.state, "returned state is not the forward model's");
    for (b, a) in state.points.iter().zip(&s.points) {
        if p.violates(b.x, b.y, b.z) {
            assert!(a.z >= b.z, "a violating point moved deeper: {b:?} -> {a:?}");
        } else {
            assert!(
                !p.violates(a.x, a.y, a.z),
                "point violates the floor: {a:?}"
            );
        }
    }
    // The lead cut (safe alone under the lead box) first, then descending power.
    for w in r.cuts.iter().skip(1).collect::<Vec<_>>().windows(2) {
        assert!(w[0].power >= w[1].power, "cuts not in descending power");
    }
    let mut at: Vec<(f64, f64)> = r.cuts.iter().map(|c| (c.x, c.y)).collect();
    at.sort_by(|a, b| a.partial_cmp(b).unwrap());
    at.dedup();
    assert_eq!(at.len(), r.cuts.len(), "two cuts at one location");
    for c in &r.cuts {
        assert!(c.theta_x == 0.0 && c.theta_y == 0.0);
        assert!(c.power * p.laser.dt > p.tissue.phi && c.power <= p.laser.max_power);
    }
    assert!((r.cost - metrics::cost(p, &r.state, 2.0)).abs() <= 1e-9 * r.cost.max(1.0));
}

fn mse(p: &Problem, start: &Surface, now: &Surface) -> f64 {
    metrics::evaluate(p, start, now, 2.0).mse
}

#[test]
fn two_d_scenarios_never_violate_and_improve() {
    for name in ["square-well", "sawtooth", "two-cut"] {
        let p = scenario(name);
        let s0 = p.initial_surface();
        let r = round(&p, &s0, &NlpParams::default());
        check_plan(&p, &s0, &r);
        let m0 = mse(&p, &s0, &s0);
        let m = mse(&p, &s0, &r.state);
        assert!(!r.cuts.is_empty(), "{name}: no cuts");
        assert!(m < 0.1 * m0, "{name}: mse {m} vs initial {m0}");
        assert!(metrics::violating_points(&p, &r.state) == 0);
        assert!(r.work > 0);
    }
}

/// A small amorphous 3-D problem with a floor that cuts into the objective in places.
fn small_3d() -> Problem {
    let n = 18;
    let x: Vec<f64> = (0..n)
        .map(|i| -3.0 + 6.0 * i as f64 / (n - 1) as f64)
        .collect();
    let mut zd = Vec::new();
    let mut zc = Vec::new();
    for (iy, &y) in x.iter().enumerate() {
        let mut rd = Vec::new();
        let mut rc = Vec::new();
        for (ix, &xx) in x.iter().enumerate() {
            let t = (2.5 * (-(xx * xx / 3.0 + (y - 0.3) * (y - 0.3) / 1.5)).exp()
                + 1.2 * (-((xx - 1.2).powi(2) + (y + 1.0).powi(2))).exp()
                + 0.1 * ((ix * 7 + iy * 13) % 5) as f64 / 5.0
                - 0.4)
                .max(0.0);
            rd.push(-t);
            // A ridge of floor rising into the objective along y = 0.8 x.
            let ridge = -1.0 + 0.9 * (-(y - 0.8 * xx).powi(2) * 4.0).exp();
            rc.push((-t - 0.3).max(ridge).min(0.0));
        }
        zd.push(rd);
        zc.push(rc);
    }
    let spec: ProblemSpec = from_value(json!({
        "grid": {"x": x, "y": x},
        "objective": zd,
        "constraint": zc,
        "tissue": {"beta": 2.995, "phi": 1.939},
        "laser": {"w": 0.966, "max_power": 11.07}
    }))
    .unwrap();
    spec.validate().unwrap()
}

#[test]
fn small_3d_problem_never_violates_and_improves() {
    let p = small_3d();
    let s0 = p.initial_surface();
    let r = round(&p, &s0, &NlpParams::default());
    check_plan(&p, &s0, &r);
    assert!(!r.cuts.is_empty());
    assert!(mse(&p, &s0, &r.state) < 0.5 * mse(&p, &s0, &s0));
    // A second round from the predicted state is still safe.
    let r2 = round(
        &p,
        &r.state,
        &NlpParams {
            starts: Some(1),
            ..Default::default()
        },
    );
    check_plan(&p, &r.state, &r2);
    assert!(r2.cost <= r.cost);
}

#[test]
fn no_constraint_problem() {
    let x: Vec<f64> = (0..60).map(|i| -3.0 + 6.0 * i as f64 / 59.0).collect();
    let zd: Vec<f64> = x.iter().map(|&x| -1.5 * (-(x * x)).exp()).collect();
    let spec: ProblemSpec = from_value(json!({
        "grid": {"x": x}, "objective": zd, "tissue": {"beta": 2.995, "phi": 1.939}
    }))
    .unwrap();
    let p = spec.validate().unwrap();
    let s0 = p.initial_surface();
    let r = round(&p, &s0, &NlpParams::default());
    check_plan(&p, &s0, &r);
    assert!(mse(&p, &s0, &r.state) < 0.1 * mse(&p, &s0, &s0));
}

#[test]
fn floor_above_the_objective_never_violates() {
    // Square well whose floor rises above the objective (a vessel) in the middle.
    let x: Vec<f64> = (0..100).map(|i| -5.0 + 10.0 * i as f64 / 99.0).collect();
    let zd: Vec<f64> = x
        .iter()
        .map(|&x| if x.abs() <= 3.0 { -2.0 } else { 0.0 })
        .collect();
    let zc: Vec<f64> = x
        .iter()
        .zip(&zd)
        .map(|(&x, &d)| {
            if x.abs() < 0.8 {
                -0.7
            } else {
                d - 0.05 * x.abs() - 0.2
            }
        })
        .collect();
    let spec: ProblemSpec = from_value(json!({
        "grid": {"x": x}, "objective": zd, "constraint": zc,
        "tissue": {"beta": 2.995, "phi": 1.939}
    }))
    .unwrap();
    let p = spec.validate().unwrap();
    let s0 = p.initial_surface();
    let r = round(&p, &s0, &NlpParams::default());
    check_plan(&p, &s0, &r);
    assert!(r.cost < metrics::cost(&p, &s0, 2.0));
    // The vessel region is dug to the floor at most.
    for q in &r.state.points {
        if q.x.abs() < 0.8 {
            assert!(q.z >= -0.7 - 1e-9);
        }
    }
}

#[test]
fn a_state_that_already_violates_is_not_dug_deeper() {
    let p = scenario("square-well");
    let mut s = p.initial_surface();
    // A plant overcut: a few points already below the floor.
    for k in [30usize, 31, 60] {
        let q = &mut s.points[k];
        q.z = p.zc(q.x, q.y) - 0.1;
    }
    let r = round(&p, &s, &NlpParams::default());
    check_plan(&p, &s, &r);
    assert!(!r.cuts.is_empty());
}

#[test]
fn cancel_before_the_call_returns_an_empty_feasible_plan() {
    let p = scenario("sawtooth");
    let s0 = p.initial_surface();
    let flag = AtomicBool::new(true);
    let sink = |_: &Progress| {};
    let r = plan_round(
        &p,
        &s0,
        &NlpParams::default(),
        2.0,
        &Steering::new(&flag, &sink),
        Progress::default(),
    );
    check_plan(&p, &s0, &r);
    assert!(r.cuts.is_empty());
}

#[test]
fn cancel_from_progress_returns_promptly_with_a_feasible_plan() {
    let p = scenario("square-well");
    let s0 = p.initial_surface();
    let flag = AtomicBool::new(false);
    let calls = AtomicUsize::new(0);
    let sink = |pr: &Progress| {
        assert_eq!(pr.round, 3);
        assert!(pr.nodes_expanded > 100);
        if calls.fetch_add(1, Ordering::Relaxed) >= 3 {
            flag.store(true, Ordering::Relaxed);
        }
    };
    let done = Progress {
        round: 3,
        nodes_expanded: 100,
        best_cost: 0.0,
        cuts: 0,
    };
    let r = plan_round(
        &p,
        &s0,
        &NlpParams::default(),
        2.0,
        &Steering::new(&flag, &sink),
        done,
    );
    check_plan(&p, &s0, &r);
    // Every start stops at its next poll: a handful of iterations in all.
    assert!(r.work <= 12, "work {}", r.work);
    let full = round(&p, &s0, &NlpParams::default());
    assert!(full.work > r.work);
}

#[test]
fn same_input_same_plan() {
    let p = scenario("two-cut");
    let s0 = p.initial_surface();
    let a = round(&p, &s0, &NlpParams::default());
    let b = round(&p, &s0, &NlpParams::default());
    assert_eq!(a.cuts, b.cuts);
    assert_eq!(a.state, b.state);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let c = pool.install(|| round(&p, &s0, &NlpParams::default()));
    assert_eq!(a.cuts, c.cuts);
}

#[test]
fn params_validate_with_field_names() {
    let p = scenario("two-cut");
    let bad: NlpParams = from_value(json!({"max_iter": 0, "starts": 9, "tol": -1.0,
        "pseudo_constraint": 1.5, "robust": 0.7}))
    .unwrap();
    let e = bad.validate(&p).unwrap_err();
    let fields: Vec<&str> = e.errors.iter().map(|e| e.field.as_str()).collect();
    for f in ["max_iter", "starts", "tol", "pseudo_constraint", "robust"] {
        assert!(fields.contains(&f), "{f} missing in {fields:?}");
    }
    assert!(NlpParams::default().validate(&p).is_ok());
    let tiny: NlpParams = from_value(json!({"max_pairs": 10})).unwrap();
    let e = tiny.validate(&p).unwrap_err();
    assert_eq!(e.errors[0].field, "max_pairs");
    assert!(from_value::<NlpParams>(json!({"bogus": 1})).is_err());
}

#[test]
fn robust_plan_holds_for_the_worst_corner_of_the_box() {
    use ablation_planner::model::Tissue;
    let p = scenario("two-cut");
    let s0 = p.initial_surface();
    let params = NlpParams {
        robust: Some(0.05),
        ..Default::default()
    };
    let r = round(&p, &s0, &params);
    check_plan(&p, &s0, &r);
    assert!(!r.cuts.is_empty());
    let worst = Tissue {
        beta: p.tissue.beta * 0.95,
        phi: p.tissue.phi * 0.95,
    };
    let mut s = s0.clone();
    s.apply_all(&r.cuts, &worst, &p.laser);
    assert_eq!(metrics::violating_points(&p, &s), 0);
    // The nominal plan, by contrast, does violate on that plant.
    let nominal = round(&p, &s0, &NlpParams::default());
    let mut s = s0.clone();
    s.apply_all(&nominal.cuts, &worst, &p.laser);
    assert!(metrics::violating_points(&p, &s) > 0);
}

#[test]
fn the_lead_cut_alone_survives_the_lead_box() {
    use ablation_planner::model::Tissue;
    let worst = Tissue {
        beta: 2.995 * 0.95,
        phi: 1.939 * 0.95,
    };
    for name in ["square-well", "two-cut"] {
        let p = scenario(name);
        let s0 = p.initial_surface();
        let r = round(&p, &s0, &NlpParams::default());
        check_plan(&p, &s0, &r);
        let mut s = s0.clone();
        s.apply(&r.cuts[0], &worst, &p.laser);
        assert_eq!(metrics::violating_points(&p, &s), 0, "{name}");
        // Without it the biggest cut goes first (descending power throughout).
        let plain = round(
            &p,
            &s0,
            &NlpParams {
                lead_robust: Some(0.0),
                ..Default::default()
            },
        );
        check_plan(&p, &s0, &plain);
        for w in plain.cuts.windows(2) {
            assert!(w[0].power >= w[1].power);
        }
    }
}

#[test]
fn feedback_under_mismatch_does_not_violate_where_feedforward_does() {
    use ablation_planner::control::plan;
    let run = |mode: &str| {
        let job = from_value(json!({"scenario": "two-cut",
            "planner": {"kind": "nonlinear-opt", "max_cuts": 12},
            "control": {"mode": mode, "plant": {"beta": 2.995 * 0.95, "phi": 1.939 * 0.95}}}))
        .unwrap();
        plan(&job).unwrap()
    };
    let ff = run("feedforward");
    let fb = run("feedback");
    assert!(
        ff.metrics.violating_points > 0,
        "the mismatch makes feed-forward overcut"
    );
    assert_eq!(fb.metrics.violating_points, 0);
    assert_eq!(fb.cuts.len(), 12);
}
