//! Golden plans: the exact cuts each planner makes for seed 1 on the canonical scenarios,
//! recorded in `tests/data/golden/` and compared here. They guard every refactor: a change
//! that alters a plan fails this test, and re-recording (`GOLDEN_RECORD=1 cargo test
//! --release --test golden_plans`) belongs in one commit with the reason.
//!
//! Floats are compared to 4 ulps (serde_json's parser is not guaranteed to round-trip the
//! last bit); any real change of a plan moves cuts by far more.

use std::path::PathBuf;

use ablation_planner::control::{self, PlanResult};
use ablation_planner::model::Cut;
use serde_json::{json, Value};

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden")
}

fn ulps_close(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 4.0 * f64::EPSILON * a.abs().max(b.abs())
}

fn same_cut(a: &Cut, b: &Cut) -> bool {
    ulps_close(a.x, b.x)
        && ulps_close(a.y, b.y)
        && ulps_close(a.theta_x, b.theta_x)
        && ulps_close(a.theta_y, b.theta_y)
        && ulps_close(a.power, b.power)
}

/// Plans `job` and compares with (or, under GOLDEN_RECORD=1, records) `name.json`.
fn check(name: &str, job: Value) {
    let parsed = control::parse_job(job.clone()).expect("valid job");
    let r: PlanResult = control::plan(&parsed).expect("valid job");
    let path = dir().join(format!("{name}.json"));
    if std::env::var("GOLDEN_RECORD").is_ok_and(|v| v == "1") {
        let rec = json!({
            "job": job,
            "cuts": r.cuts,
            "rounds": r.stats.rounds,
            "stop_reason": r.stats.stop_reason,
            "mse": r.metrics.mse,
            "violating_points": r.metrics.violating_points,
        });
        std::fs::write(&path, serde_json::to_string_pretty(&rec).unwrap() + "\n").unwrap();
        eprintln!("recorded {}", path.display());
        return;
    }
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let want: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        want["job"], job,
        "{name}: the stored job differs from the test's"
    );
    let cuts: Vec<Cut> = serde_json::from_value(want["cuts"].clone()).unwrap();
    assert_eq!(
        cuts.len(),
        r.cuts.len(),
        "{name}: {} cuts recorded, {} planned",
        cuts.len(),
        r.cuts.len()
    );
    for (i, (a, b)) in cuts.iter().zip(&r.cuts).enumerate() {
        assert!(same_cut(a, b), "{name}: cut {i} was {a:?}, is now {b:?}");
    }
    assert_eq!(want["rounds"], json!(r.stats.rounds), "{name}: rounds");
    assert_eq!(
        want["stop_reason"],
        json!(r.stats.stop_reason),
        "{name}: stop reason"
    );
    let mse = want["mse"].as_f64().unwrap();
    assert!(
        (mse - r.metrics.mse).abs() <= 1e-12 * mse.abs().max(1e-300),
        "{name}: mse {mse} vs {}",
        r.metrics.mse
    );
    assert_eq!(
        want["violating_points"],
        json!(r.metrics.violating_points),
        "{name}: violating points"
    );
}

const SCENARIOS_2D: [&str; 3] = ["square-well", "sawtooth", "two-cut"];

#[test]
fn graph_search_default_hybrid() {
    for s in SCENARIOS_2D {
        check(
            &format!("graph-hybrid-{s}"),
            json!({"scenario": s, "planner": {"kind": "graph-search"}, "seed": 1}),
        );
    }
}

#[test]
fn graph_search_alone() {
    for s in SCENARIOS_2D {
        check(
            &format!("graph-alone-{s}"),
            json!({"scenario": s, "planner": {"kind": "graph-search", "debulk": "none"}, "seed": 1}),
        );
    }
}

/// The 3-D search alone (buckets, checkpoints, tilts in both axes): three rounds of a
/// smaller tree than the default, so that it stays quick.
#[test]
fn graph_search_alone_tumor_3d() {
    check(
        "graph-alone-tumor-3d",
        json!({"scenario": "tumor-3d",
               "planner": {"kind": "graph-search", "debulk": "none", "k_f": 20000, "max_rounds": 3},
               "seed": 1}),
    );
}

#[test]
fn nonlinear_opt() {
    for s in SCENARIOS_2D {
        check(
            &format!("nonlinear-{s}"),
            json!({"scenario": s, "planner": {"kind": "nonlinear-opt"}, "seed": 1}),
        );
    }
}

#[test]
fn nonlinear_opt_tumor_3d() {
    check(
        "nonlinear-tumor-3d",
        json!({"scenario": "tumor-3d", "planner": {"kind": "nonlinear-opt"}, "seed": 1}),
    );
}

/// Feedback against a mismatched, noisy plant: guards the feedback step.
#[test]
fn feedback_against_a_mismatched_plant() {
    let plant = json!({"beta": 2.845, "phi": 1.842, "noise_std": 0.01});
    check(
        "feedback-nonlinear-two-cut",
        json!({"scenario": "two-cut", "planner": {"kind": "nonlinear-opt"},
               "control": {"mode": "feedback", "plant": plant}, "seed": 1}),
    );
    check(
        "feedback-graph-square-well",
        json!({"scenario": "square-well",
               "planner": {"kind": "graph-search", "k_f": 5000, "max_cuts": 12},
               "control": {"mode": "feedback", "plant": plant}, "seed": 1}),
    );
}
