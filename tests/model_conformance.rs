//! Conformance with the reference model: every case of `tests/data/model-cases.json`, and the
//! canonical scenarios against `ablation_reference.py scenario NAME`, run live when the
//! reference sits beside the checkout (`../shared/reference`, with python3 and numpy), else
//! its stored output in `tests/data/` (see `tests/data/README.md` for where each came from).

mod common;

use ablation_planner::metrics;
use ablation_planner::model::problem::{from_value, ProblemSpec};
use ablation_planner::model::{Cut, Surface};
use ablation_planner::scenario;
use serde_json::{json, Value};

fn fixtures() -> Value {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/model-cases.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    serde_json::from_str(&text).expect("fixtures are JSON")
}

#[test]
fn every_ablation_case_matches_to_1e9() {
    let f = fixtures();
    let cases = f["cases"].as_array().unwrap();
    let mut checked = 0;
    for (i, case) in cases
        .iter()
        .enumerate()
        .filter(|(_, c)| c["kind"] == "ablate")
    {
        let spec = json!({"grid": case["grid"], "initial": case["initial"],
            "objective": case["initial"], "tissue": case["tissue"], "laser": case["laser"]});
        let problem = from_value::<ProblemSpec>(spec).unwrap().validate().unwrap();
        let cuts: Vec<Cut> = serde_json::from_value(case["cuts"].clone()).unwrap();
        let mut s = problem.initial_surface();
        s.apply_all(&cuts, &problem.tissue, &problem.laser);
        let want: Vec<[f64; 3]> = serde_json::from_value(case["expected_points"].clone()).unwrap();
        assert_eq!(want.len(), s.len(), "case {i}");
        for (k, (p, q)) in s.points.iter().zip(&want).enumerate() {
            for (a, b) in [(p.x, q[0]), (p.y, q[1]), (p.z, q[2])] {
                assert!(common::close(a, b, 1e-9), "case {i} point {k}: {a} vs {b}");
            }
        }
        checked += 1;
    }
    assert_eq!(checked, 12);
}

#[test]
fn the_metrics_case_matches_to_1e9() {
    let f = fixtures();
    let case = f["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["kind"] == "metrics")
        .unwrap();
    let name = case["scenario"].as_str().unwrap();
    let problem = scenario::problem(name).unwrap().validate().unwrap();
    let pts: Vec<[f64; 3]> = serde_json::from_value(case["points"].clone()).unwrap();
    let m = metrics::evaluate(
        &problem,
        &problem.initial_surface(),
        &Surface::from_triples(&pts),
        metrics::DEFAULT_LAMBDA,
    );
    let got = serde_json::to_value(&m).unwrap();
    let want = case["expected"].as_object().unwrap();
    assert!(want.len() >= 9);
    for (k, v) in want {
        let (a, b) = (got[k].as_f64().unwrap(), v.as_f64().unwrap());
        assert!(common::close(a, b, 1e-9), "{k}: ours {a}, reference {b}");
    }
}

/// The reference's scenario JSON, live from python3 + numpy when it runs here, else the copy
/// stored under tests/data (made by the same command).
fn reference_scenario(name: &str) -> Value {
    let script = common::shared_dir().join("reference/ablation_reference.py");
    if !script.exists() {
        eprintln!("{} is not here: using the stored output", script.display());
    } else if let Ok(out) = std::process::Command::new("python3")
        .arg(&script)
        .args(["scenario", name])
        .output()
    {
        if out.status.success() {
            return serde_json::from_slice(&out.stdout).unwrap();
        }
    }
    let stored = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/data/reference-scenario-{name}.json"));
    let text = std::fs::read_to_string(&stored)
        .unwrap_or_else(|e| panic!("no python3+numpy and no {}: {e}", stored.display()));
    serde_json::from_str(&text).unwrap()
}

fn assert_rows_close(a: &Value, b: &Value, what: &str) {
    let flat = |v: &Value| -> Vec<f64> {
        match v {
            Value::Array(a) if a.first().is_some_and(|x| x.is_array()) => a
                .iter()
                .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
                .collect(),
            Value::Array(a) => a.iter().map(|x| x.as_f64().unwrap()).collect(),
            _ => panic!("{what}: not an array"),
        }
    };
    let (a, b) = (flat(a), flat(b));
    assert_eq!(a.len(), b.len(), "{what}: length");
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!((x - y).abs() <= 1e-9, "{what}[{i}]: {x} vs {y}");
    }
}

#[test]
fn scenarios_equal_the_reference() {
    for name in scenario::names() {
        let r = reference_scenario(name);
        let ours = serde_json::to_value(scenario::problem(name).unwrap()).unwrap();
        assert_rows_close(&ours["grid"]["x"], &r["x"], &format!("{name} x"));
        if let Some(y) = r.get("y") {
            assert_rows_close(&ours["grid"]["y"], y, &format!("{name} y"));
        }
        assert_rows_close(
            &ours["objective"],
            &r["objective"],
            &format!("{name} objective"),
        );
        assert_rows_close(
            &ours["constraint"],
            &r["constraint"],
            &format!("{name} constraint"),
        );
    }
}

#[test]
fn tumour_original_volume_is_the_spec_value() {
    let p = scenario::problem("tumor-3d").unwrap().validate().unwrap();
    let s = p.initial_surface();
    let m = metrics::evaluate(&p, &s, &s, 2.0);
    let r = reference_scenario("tumor-3d");
    let want = r["original_volume"].as_f64().unwrap();
    assert!(
        (m.original_volume - want).abs() <= 1e-9 * want,
        "{} vs {want}",
        m.original_volume
    );
    assert!((m.original_volume - 1848.3).abs() < 0.05);
    assert_eq!(m.violating_points, 0);
}
