//! Graph search and the receding-horizon loop: correctness only (no timing).

use std::sync::atomic::{AtomicBool, Ordering};

use ablation_planner::control::{self, PlanJob, PlanResult};
use ablation_planner::metrics;
use ablation_planner::model::problem::from_value;
use ablation_planner::model::{Cut, Surface, Tissue};
use ablation_planner::planner::graph::ideal_power;
use ablation_planner::planner::{GraphSearch, Planner, PlannerSpec, Progress, Steering};
use serde_json::json;

fn job(v: serde_json::Value) -> PlanJob {
    from_value(v).expect("valid job")
}

fn plan_in_pool(threads: usize, j: &PlanJob) -> PlanResult {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| control::plan(j).unwrap())
}

/// A small 3-D problem: a bowl 2 mm deep on a 24 x 20 uneven grid, floor 0.3 mm below it,
/// and a ridge of floor rising above the objective (unreachable tissue).
fn small_3d() -> serde_json::Value {
    let xs: Vec<f64> = (0..24)
        .map(|i| -3.0 + 0.25 * i as f64 + 0.002 * (i * i) as f64)
        .collect();
    let ys: Vec<f64> = (0..20).map(|i| -2.5 + 0.27 * i as f64).collect();
    let mut zd = Vec::new();
    let mut zc = Vec::new();
    for &y in &ys {
        let mut rd = Vec::new();
        let mut rc = Vec::new();
        for &x in &xs {
            let r2: f64 = x * x / 4.0 + y * y / 2.5;
            let d = -(2.0 * (1.0 - r2)).max(0.0);
            rd.push(d);
            rc.push(if (x - 0.5).abs() < 0.3 {
                d.max(-0.6)
            } else {
                d - 0.3
            });
        }
        zd.push(rd);
        zc.push(rc);
    }
    json!({"grid": {"x": xs, "y": ys}, "objective": zd, "constraint": zc,
           "tissue": {"beta": 2.995, "phi": 1.939}})
}

#[test]
fn nominal_plans_never_violate_the_constraint() {
    for scenario in ["square-well", "sawtooth", "two-cut"] {
        for (pseudo, debulk) in [
            (0.0, "none"),
            (1.0, "none"),
            (0.0, "nonlinear-opt"),
            (1.0, "nonlinear-opt"),
        ] {
            let j = job(json!({"scenario": scenario, "seed": 3,
                "planner": {"kind": "graph-search", "k_f": 3000, "pseudo_constraint": pseudo,
                            "debulk": debulk}}));
            let r = control::plan(&j).unwrap();
            assert_eq!(
                r.metrics.violating_points, 0,
                "{scenario} pseudo {pseudo} {debulk}"
            );
            assert!(!r.cuts.is_empty());
            let start = metrics::cost(
                &j.validate().unwrap().problem,
                &j.validate().unwrap().problem.initial_surface(),
                2.0,
            );
            assert!(
                r.metrics.cost < 0.2 * start,
                "{scenario}: {} vs {start}",
                r.metrics.cost
            );
        }
    }
    for debulk in ["none", "nonlinear-opt"] {
        let j = job(json!({"problem": small_3d(),
                           "planner": {"kind": "graph-search", "k_f": 3000, "debulk": debulk}}));
        let r = control::plan(&j).unwrap();
        assert_eq!(r.metrics.violating_points, 0, "{debulk}");
        assert!(
            r.metrics.remaining_pct < 50.0,
            "{debulk}: {}",
            r.metrics.remaining_pct
        );
    }
}

#[test]
fn the_default_debulks_and_the_search_then_improves_on_the_nonlinear_plan() {
    // docs/model.md 5.4's hybrid is the default; the search finishes from the nonlinear plan's
    // state, so a round is never worse than the nonlinear planner with the same floor (and the
    // debulk's own start count and tolerance).
    for (scenario, pseudo) in [("square-well", 1.0), ("two-cut", 0.0)] {
        let hybrid = control::plan(&job(json!({"scenario": scenario, "seed": 2,
            "planner": {"kind": "graph-search", "k_f": 3000, "max_rounds": 1,
                        "pseudo_constraint": pseudo}})))
        .unwrap();
        let nlp = control::plan(&job(json!({"scenario": scenario,
            "planner": {"kind": "nonlinear-opt", "max_rounds": 1, "lead_robust": 0.0,
                        "pseudo_constraint": pseudo,
                        "starts": ablation_planner::planner::hybrid::DEBULK_STARTS,
                        "tol": ablation_planner::planner::hybrid::DEBULK_TOL}})))
        .unwrap();
        assert_eq!(hybrid.metrics.violating_points, 0);
        assert!(
            hybrid.metrics.cost < nlp.metrics.cost,
            "{scenario}: hybrid {} vs nonlinear {}",
            hybrid.metrics.cost,
            nlp.metrics.cost
        );
        // The nonlinear plan's cuts come first, vertical; the search's may be angled.
        assert!(hybrid.cuts.len() > nlp.cuts.len());
        assert_eq!(hybrid.cuts[..nlp.cuts.len()], nlp.cuts[..]);
    }
}

#[test]
fn the_plan_replays_to_the_reported_surface() {
    // The cuts, simulated from scratch, give the reported points: the planner's predicted
    // state is the simulator's, bit for bit.
    let j = job(json!({"scenario": "two-cut", "planner": {"kind": "graph-search", "k_f": 2000}}));
    let v = j.validate().unwrap();
    let r = control::plan(&j).unwrap();
    let mut s = v.problem.initial_surface();
    s.apply_all(&r.cuts, &v.problem.tissue, &v.problem.laser);
    assert_eq!(s.to_triples(), r.points);
}

#[test]
fn same_seed_same_plan_for_any_thread_count() {
    for problem in [
        json!({"scenario": "sawtooth"}),
        json!({"problem": small_3d()}),
    ] {
        for debulk in ["none", "nonlinear-opt"] {
            let mut j = problem.clone();
            j["planner"] =
                json!({"kind": "graph-search", "k_f": 4000, "max_rounds": 3, "debulk": debulk});
            j["seed"] = json!(42);
            let j = job(j);
            let one = plan_in_pool(1, &j);
            let two = plan_in_pool(2, &j);
            let three = plan_in_pool(3, &j);
            assert_eq!(one.cuts, two.cuts);
            assert_eq!(one.cuts, three.cuts);
            assert_eq!(one.points, two.points);
            assert_eq!(one.stats.nodes_expanded, two.stats.nodes_expanded);
            // Another seed gives another plan.
            let mut other = j.clone();
            other.seed = Some(43);
            assert_ne!(plan_in_pool(2, &other).cuts, one.cuts);
        }
    }
}

/// 3-D batches of several chunks, where a thread out of chunks takes the others'
/// unclaimed expansions (k_F 20,000: batches of 19, three chunks; the test above has one).
#[test]
fn same_seed_same_plan_for_any_thread_count_when_3d_batches_are_shared_out() {
    let j = job(json!({"problem": small_3d(), "seed": 5,
        "planner": {"kind": "graph-search", "k_f": 20000, "max_rounds": 1, "debulk": "none"}}));
    let one = plan_in_pool(1, &j);
    assert!(one.stats.nodes_expanded >= 2 * 19, "{:?}", one.stats);
    for threads in [2, 3] {
        let other = plan_in_pool(threads, &j);
        assert_eq!(one.cuts, other.cuts, "{threads} threads");
        assert_eq!(one.points, other.points, "{threads} threads");
        assert_eq!(one.stats.nodes_expanded, other.stats.nodes_expanded);
    }
}

#[test]
fn same_seed_same_plan_through_the_cli_with_rayon_num_threads() {
    use std::io::Write;
    let input = json!({"scenario": "two-cut", "seed": 9,
                       "planner": {"kind": "graph-search", "k_f": 3000}})
    .to_string();
    let run = |threads: &str| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
            .arg("plan")
            .env("RAYON_NUM_THREADS", threads)
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        c.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
        let out = c.wait_with_output().unwrap();
        assert!(out.status.success());
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        (v["cuts"].clone(), v["points"].clone())
    };
    assert_eq!(run("1"), run("2"));
}

#[test]
fn cancel_stops_promptly_and_keeps_the_best_plan() {
    for debulk in ["none", "nonlinear-opt"] {
        let j = job(json!({"scenario": "square-well",
                       "planner": {"kind": "graph-search", "k_f": 1000000, "max_rounds": 50,
                                   "debulk": debulk}}));
        let v = j.validate().unwrap();
        let flag = AtomicBool::new(false);
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let sink = |p: &Progress| {
            // Cancel once the first few batches have run.
            if calls.fetch_add(1, Ordering::SeqCst) == 20 {
                assert!(p.best_cost.is_finite());
                flag.store(true, Ordering::SeqCst);
            }
        };
        let r = control::run_plan(&v, &Steering::new(&flag, &sink));
        assert_eq!(r.stats.stop_reason, control::StopReason::Cancelled);
        // Stopped within a batch of the flag: nowhere near the 1e6-node round.
        assert!(
            r.stats.nodes_expanded < 200_000,
            "{}",
            r.stats.nodes_expanded
        );
        assert!(!r.cuts.is_empty(), "the best plan so far is kept");
        assert_eq!(r.metrics.violating_points, 0);
        let c0 = metrics::cost(&v.problem, &v.problem.initial_surface(), 2.0);
        assert!(r.metrics.cost < c0);
        // A flag set before the start: nothing is planned, the state is the initial one.
        let set = AtomicBool::new(true);
        let r = control::run_plan(&v, &Steering::new(&set, &|_| {}));
        assert!(r.cuts.is_empty());
        assert_eq!(r.stats.stop_reason, control::StopReason::Cancelled);
    }
}

#[test]
fn ideal_power_cuts_the_chosen_point_exactly_to_the_objective() {
    let t = Tissue::default();
    let grid = ablation_planner::model::Grid {
        x: vec![-1.0, 0.0, 1.0],
        y: None,
    };
    for depth in [0.05, 0.5, 1.3, 2.69] {
        let spec = json!({"grid": {"x": grid.x}, "objective": [-depth, -depth, -depth],
                          "tissue": {"beta": t.beta, "phi": t.phi}});
        let p = from_value::<ablation_planner::model::ProblemSpec>(spec)
            .unwrap()
            .validate()
            .unwrap();
        let e = 0.0 - p.zd(0.0, 0.0);
        let ep = ideal_power(e, t.beta, t.phi, p.laser.dt);
        let mut s: Surface = p.initial_surface();
        s.apply(&Cut::vertical(0.0, 0.0, ep), &t, &p.laser);
        assert!(
            (s.points[1].z - (-depth)).abs() < 1e-12,
            "depth {depth}: {}",
            s.points[1].z
        );
    }
}

#[test]
fn feedback_violates_less_than_feedforward_under_mismatch() {
    let plant = json!({"beta": 2.995 * 0.95, "phi": 1.939 * 0.95});
    for debulk in ["none", "nonlinear-opt"] {
        let run = |mode: &str| {
            control::plan(&job(json!({"scenario": "two-cut", "seed": 5,
            "planner": {"kind": "graph-search", "k_f": 5000, "pseudo_constraint": 0.0,
                        "debulk": debulk},
            "control": {"mode": mode, "plant": plant}})))
            .unwrap()
        };
        let ff = run("feedforward");
        let fb = run("feedback");
        assert!(
            ff.metrics.violating_points > 0,
            "the mismatch makes feed-forward overcut"
        );
        assert!(
            fb.metrics.violating_points < ff.metrics.violating_points,
            "{debulk}: feedback {} vs feed-forward {}",
            fb.metrics.violating_points,
            ff.metrics.violating_points
        );
        // Each executed cut was safe alone for the whole 5 % box (lead_robust), whichever
        // planner led the round.
        assert_eq!(
            fb.metrics.violating_points, 0,
            "{debulk}: the lead cut is robust"
        );
    }
    // In feedback the default is the search alone.
    let default_fb = control::plan(&job(json!({"scenario": "two-cut", "seed": 5,
        "planner": {"kind": "graph-search", "k_f": 2000, "max_cuts": 4},
        "control": {"mode": "feedback", "plant": plant}})))
    .unwrap();
    let alone_fb = control::plan(&job(json!({"scenario": "two-cut", "seed": 5,
        "planner": {"kind": "graph-search", "k_f": 2000, "max_cuts": 4, "debulk": "none"},
        "control": {"mode": "feedback", "plant": plant}})))
    .unwrap();
    assert_eq!(default_fb.cuts, alone_fb.cuts);
}

#[test]
fn a_rounds_first_cut_is_safe_alone_for_the_lead_box() {
    // lead_robust u: the first cut of a round, fired alone on the state, violates nothing
    // for the low corner (1 - u) beta, (1 - u) phi, the deepest-cutting tissue of the box.
    let v = job(json!({"scenario": "two-cut"})).validate().unwrap();
    let p = &v.problem;
    let state = p.initial_surface();
    let low = Tissue {
        beta: p.tissue.beta * 0.95,
        phi: p.tissue.phi * 0.95,
    };
    let mut unsafe_without = 0;
    for seed in 1..=12u64 {
        for (u, pseudo) in [(0.05, 0.0), (0.0, 0.0)] {
            let params: ablation_planner::planner::GraphParams = from_value(json!({
                "k_f": 300, "lead_robust": u, "pseudo_constraint": pseudo}))
            .unwrap();
            let search = GraphSearch::new(params, 2.0, u);
            let r = ablation_planner::planner::unsteered(|st| {
                search.plan_round(p, &state, seed, 1, st, Progress::default())
            });
            let first = r.cuts[0];
            let mut s = state.clone();
            s.apply(&first, &low, &p.laser);
            let bad = s
                .points
                .iter()
                .filter(|q| p.violates(q.x, q.y, q.z))
                .count();
            if u > 0.0 {
                assert_eq!(bad, 0, "seed {seed}: {first:?}");
            } else if bad > 0 {
                unsafe_without += 1;
            }
        }
    }
    // Without the box, some first cuts would cut into the floor on the low-corner plant:
    // the check is what makes the difference.
    assert!(unsafe_without > 0);
}

#[test]
fn planner_parameters_are_validated_with_field_names() {
    for (planner, field) in [
        (json!({"kind": "graph-search", "k_f": 0}), "planner.k_f"),
        (json!({"kind": "graph-search", "a": -1.0}), "planner.a"),
        (json!({"kind": "graph-search", "b": -1.0}), "planner.b"),
        (
            json!({"kind": "graph-search", "eps_n": 0.0}),
            "planner.eps_n",
        ),
        (
            json!({"kind": "graph-search", "eps_l": -1.0}),
            "planner.eps_l",
        ),
        (
            json!({"kind": "graph-search", "theta_max": 2.0}),
            "planner.theta_max",
        ),
        (
            json!({"kind": "graph-search", "lambda": 0.5}),
            "planner.lambda",
        ),
        (
            json!({"kind": "graph-search", "power_levels": [0.0]}),
            "planner.power_levels[0]",
        ),
        (
            json!({"kind": "graph-search", "pseudo_constraint": 2.0}),
            "planner.pseudo_constraint",
        ),
        (
            json!({"kind": "graph-search", "max_cuts": 0}),
            "planner.max_cuts",
        ),
    ] {
        let j = job(json!({"scenario": "two-cut", "planner": planner}));
        let e = j.validate().unwrap_err();
        assert!(e.errors.iter().any(|e| e.field == field), "{field}: {e}");
    }
    let spec: PlannerSpec = from_value(json!({"kind": "graph-search"})).unwrap();
    assert_eq!(spec.horizon().lambda, 2.0);
    let e = control::parse_job(json!({"scenario": "two-cut",
        "planner": {"kind": "graph-search", "debulk": "magic"}}))
    .unwrap_err();
    assert!(e.errors.iter().any(|e| e.field == "planner.debulk"), "{e}");
}
