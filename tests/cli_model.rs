//! The model CLI as a user calls it: `scenario`, `simulate`, and every validation rule
//! answered with exit status 2 and a message naming the field.

#[path = "common/bad_problems.rs"]
mod bad_problems;

use std::io::Write;
use std::process::{Command, Stdio};

use serde_json::{json, Value};

fn run(args: &[&str], stdin: &str) -> (i32, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn problem() -> Value {
    bad_problems::good_problem()
}

#[test]
fn simulate_writes_points_and_every_metric() {
    let req = json!({"problem": problem(), "cuts": [{"x": 0.0, "theta_x": 0.0, "power": 9.0}]});
    let (code, out, err) = run(&["simulate"], &req.to_string());
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["points"].as_array().unwrap().len(), 5);
    assert!(
        v["points"][2][2].as_f64().unwrap() < -1.0,
        "the centre is cut"
    );
    assert_eq!(v["points"][0][1], 0.0, "2-D points have y = 0");
    for k in [
        "mse",
        "rmse",
        "max_abs_error",
        "cost",
        "violating_points",
        "violation_fraction",
        "original_volume",
        "remaining_volume",
        "overcut_volume",
        "remaining_pct",
        "overcut_pct",
        "within_1mm",
        "within_2mm",
        "chamfer",
    ] {
        assert!(
            v["metrics"][k].is_number(),
            "metric {k} missing: {}",
            v["metrics"]
        );
    }
    assert!(v["metrics"]["histogram"]["edges"].is_array());
    assert!(v["metrics"]["histogram"]["counts"].is_array());
}

#[test]
fn simulate_takes_a_scenario_by_name_in_3d() {
    let req = json!({"scenario": "tumor-3d",
                     "cuts": [{"x": -2.0, "y": 1.0, "theta_x": 0.1, "theta_y": -0.2, "power": 11.0}]});
    let (code, out, err) = run(&["simulate"], &req.to_string());
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["points"].as_array().unwrap().len(), 10_000);
    assert!((v["metrics"]["original_volume"].as_f64().unwrap() - 1848.3).abs() < 0.05);
}

#[test]
fn scenario_prints_a_problem_and_lists() {
    let (code, out, _) = run(&["scenario", "square-well"], "");
    assert_eq!(code, 0);
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["grid"]["x"].as_array().unwrap().len(), 100);
    let (code, out, _) = run(&["scenario", "--list"], "");
    assert_eq!(code, 0);
    for n in ["square-well", "sawtooth", "two-cut", "tumor-3d"] {
        assert!(out.contains(n));
    }
    let (code, _, err) = run(&["scenario", "nope"], "");
    assert_eq!(code, 2);
    assert!(err.contains("unknown scenario"));
}

/// Each validation rule of the model: (edit to a good problem, field the message must name).
#[test]
fn every_validation_rule_exits_2_naming_the_field() {
    let cases = bad_problems::cases();
    for (what, edit, field) in cases {
        let mut p = problem();
        edit(&mut p);
        let req = json!({"problem": p, "cuts": []});
        let (code, out, err) = run(&["simulate"], &req.to_string());
        assert_eq!(code, 2, "{what}: exit {code}, stdout {out}, stderr {err}");
        assert!(
            err.contains(field),
            "{what}: stderr does not name {field}: {err}"
        );
        assert!(!err.contains("panicked"), "{what}: {err}");
    }
}

#[test]
fn non_finite_json_numbers_and_malformed_input_are_refused() {
    let text = problem().to_string().replace("-1.5,", "-1e999,");
    let (code, _, err) = run(
        &["simulate"],
        &format!("{{\"problem\": {text}, \"cuts\": []}}"),
    );
    assert_eq!(code, 2, "{err}");
    // serde_json keeps keys sorted, so the first -1.5 replaced is constraint[1].
    assert!(
        err.contains("problem.constraint[1]") && err.contains("out of range"),
        "{err}"
    );
    let (code, _, err) = run(&["simulate"], "{\"problem\": ");
    assert_eq!(code, 2, "{err}");
    let (code, _, err) = run(
        &["simulate"],
        &json!({"problem": problem(),
        "cuts": [{"x": 0.0, "power": -1.0}]})
        .to_string(),
    );
    assert_eq!(code, 2);
    assert!(err.contains("cuts[0].power"), "{err}");
    // Beyond the laser's power, and magnitudes no physical problem has.
    let (code, _, err) = run(
        &["simulate"],
        &json!({"problem": problem(), "cuts": [{"x": 0.0, "power": 50.0}]}).to_string(),
    );
    assert_eq!(code, 2);
    assert!(
        err.contains("cuts[0].power") && err.contains("max_power"),
        "{err}"
    );
    let mut p = problem();
    p["objective"][1] = json!(-1e300);
    let (code, _, err) = run(
        &["simulate"],
        &json!({"problem": p, "cuts": []}).to_string(),
    );
    assert_eq!(code, 2);
    assert!(err.contains("problem.objective[1]"), "{err}");
    let mut p = problem();
    p["tissue"]["beta"] = json!(1e300);
    let (code, _, err) = run(
        &["simulate"],
        &json!({"problem": p, "cuts": []}).to_string(),
    );
    assert_eq!(code, 2);
    assert!(err.contains("problem.tissue.beta"), "{err}");
}

#[test]
fn more_than_a_million_points_is_refused() {
    let x: Vec<f64> = (0..1001).map(|i| i as f64).collect();
    let req = json!({"problem": {"grid": {"x": x, "y": x}, "objective": [],
                     "tissue": {"beta": 1.0, "phi": 1.0}}, "cuts": []});
    let (code, _, err) = run(&["simulate"], &req.to_string());
    assert_eq!(code, 2);
    assert!(
        err.contains("problem.grid") && err.contains("1000000"),
        "{err}"
    );
}

#[test]
fn a_floor_above_the_objective_is_accepted() {
    let mut p = problem();
    p["constraint"][2] = json!(-0.5); // above the objective (-1.5), below the start (0)
    let (code, _, err) = run(
        &["simulate"],
        &json!({"problem": p, "cuts": []}).to_string(),
    );
    assert_eq!(code, 0, "{err}");
}

/// A reader that goes away (`plan | head -c 10`) makes the CLI say so and fail, not panic.
#[test]
fn a_closed_stdout_is_an_error_not_a_panic() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_ablation-planner"))
        .arg("simulate")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    // The read end closes before the CLI has its input, so its one write meets a closed pipe.
    drop(child.stdout.take());
    let input = json!({"problem": problem(), "cuts": []}).to_string();
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(input.as_bytes())
        .expect("write stdin");
    let out = child.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("error: writing the result"), "{err}");
}

#[test]
fn plan_refuses_a_job_over_the_memory_limit_as_the_service_does() {
    let job = json!({"scenario": "square-well", "planner": {"k_f": 2000, "max_rounds": 1}});
    let (code, out, err) = run(&["plan", "--max-job-memory", "1MiB"], &job.to_string());
    assert_eq!(code, 2, "{out} {err}");
    assert!(out.is_empty(), "{out}");
    assert!(
        err.contains("--max-job-memory") && err.contains("lower"),
        "{err}"
    );
    // Under the default limit the same job plans; `kind` defaults to graph-search.
    let (code, out, err) = run(&["plan"], &job.to_string());
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert!(v["cuts"].is_array(), "{v}");
}

/// The command line delivers nothing: a job asking for a delivery is refused naming the
/// field (a silently ignored callback would be lost), while `estimate` sizes it.
#[test]
fn plan_refuses_deliveries_naming_the_field() {
    for (field, extra) in [
        ("callback", json!({"url": "https://tps.example/hooks/a"})),
        ("deliver", json!({"dicomweb": ["rtstruct"]})),
    ] {
        let mut job = json!({"scenario": "two-cut", "planner": {"kind": "nonlinear-opt"}});
        job[field] = extra;
        let (code, out, err) = run(&["plan"], &job.to_string());
        assert_eq!(code, 2, "{field}: {out} {err}");
        assert!(out.is_empty(), "{out}");
        assert!(
            err.contains(field) && err.contains("POST /v1/jobs"),
            "{field}: {err}"
        );
        let (code, _, err) = run(&["estimate"], &job.to_string());
        assert_eq!(code, 0, "{field}: {err}");
    }
}

#[test]
fn a_cut_with_an_unknown_member_is_refused_naming_it() {
    let req = json!({"problem": problem(), "cuts": [{"x": 0.0, "theta": 0.3, "power": 9.0}]});
    let (code, _, err) = run(&["simulate"], &req.to_string());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cuts[0].theta"), "{err}");
}
