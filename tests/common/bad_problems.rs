//! Invalid problems, one per validation rule of the model: an edit to a good problem
//! ([`good_problem`]) and the field the refusal must name. The CLI (tests/cli_model.rs) and
//! every HTTP route (tests/http_errors.rs) refuse each of them.
#![allow(dead_code)]

use serde_json::{json, Value};

/// An edit that makes [`good_problem`] invalid.
pub type Edit = Box<dyn Fn(&mut Value)>;

/// A valid 2-D problem on five points.
pub fn good_problem() -> Value {
    json!({"grid": {"x": [-2.0, -1.0, 0.0, 1.0, 2.0]}, "objective": [0.0, -1.0, -1.5, -1.0, 0.0],
           "constraint": [-0.2, -1.5, -2.0, -1.5, -0.2], "tissue": {"beta": 2.995, "phi": 1.939}})
}

/// (what, the edit, the field the refusal names).
pub fn cases() -> Vec<(&'static str, Edit, &'static str)> {
    vec![
        (
            "objective length",
            Box::new(|p| p["objective"] = json!([0.0, 1.0])),
            "problem.objective",
        ),
        (
            "initial length",
            Box::new(|p| p["initial"] = json!([0.0])),
            "problem.initial",
        ),
        (
            "constraint length",
            Box::new(|p| p["constraint"] = json!(vec![-1.0; 7])),
            "problem.constraint",
        ),
        (
            "3-D rows",
            Box::new(|p| p["grid"]["y"] = json!([0.0, 1.0])),
            "problem.objective",
        ),
        (
            "grid not increasing",
            Box::new(|p| p["grid"]["x"] = json!([-2.0, -1.0, -1.0, 1.0, 2.0])),
            "problem.grid.x[2]",
        ),
        (
            "grid decreasing y",
            Box::new(|p| p["grid"]["y"] = json!([1.0, 0.0])),
            "problem.grid.y[1]",
        ),
        (
            "grid too small",
            Box::new(|p| {
                p["grid"]["x"] = json!([0.0]);
                p["objective"] = json!([0.0]);
            }),
            "problem.grid.x",
        ),
        (
            "not a number",
            Box::new(|p| p["objective"][1] = json!("deep")),
            "problem.objective[1]",
        ),
        (
            "null",
            Box::new(|p| p["objective"][1] = json!(null)),
            "problem.objective[1]",
        ),
        (
            "beta 0",
            Box::new(|p| p["tissue"]["beta"] = json!(0.0)),
            "problem.tissue.beta",
        ),
        (
            "beta < 0",
            Box::new(|p| p["tissue"]["beta"] = json!(-3.0)),
            "problem.tissue.beta",
        ),
        (
            "phi < 0",
            Box::new(|p| p["tissue"]["phi"] = json!(-0.1)),
            "problem.tissue.phi",
        ),
        (
            "w 0",
            Box::new(|p| p["laser"] = json!({"w": 0.0})),
            "problem.laser.w",
        ),
        (
            "dt < 0",
            Box::new(|p| p["laser"] = json!({"dt": -1.0})),
            "problem.laser.dt",
        ),
        (
            "max_power 0",
            Box::new(|p| p["laser"] = json!({"max_power": 0.0})),
            "problem.laser.max_power",
        ),
        (
            "order < 1",
            Box::new(|p| p["laser"] = json!({"order": 0.9})),
            "problem.laser.order",
        ),
        (
            "constraint above initial",
            Box::new(|p| p["constraint"][0] = json!(0.1)),
            "problem.constraint[0]",
        ),
        (
            "unknown field",
            Box::new(|p| p["objectve"] = json!([0.0])),
            "problem",
        ),
        (
            "tissue missing",
            Box::new(|p| {
                p.as_object_mut().unwrap().remove("tissue");
            }),
            "problem",
        ),
        (
            "tissue a string",
            Box::new(|p| p["tissue"] = json!("soft")),
            "problem.tissue",
        ),
    ]
}
