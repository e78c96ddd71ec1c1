//! Request and result shapes shared by the CLI and the HTTP API: one JSON contract for both.

use serde::{Deserialize, Serialize};

use crate::metrics::{self, Metrics};
use crate::model::problem::{FieldError, ProblemSpec, ValidationError};
use crate::model::{Cut, Problem};
use crate::scenario;

/// Resolves and validates a problem given in full (`problem`) or by canonical name
/// (`scenario`); exactly one of the two is needed.
pub fn resolve(
    problem: &Option<ProblemSpec>,
    scenario: &Option<String>,
) -> Result<Problem, ValidationError> {
    {
        match (problem, scenario) {
            (Some(p), None) => p.validate().map_err(|e| e.prefixed("problem")),
            (None, Some(name)) => scenario::problem(name)
                .ok_or_else(|| {
                    ValidationError::one(
                        "scenario",
                        format!(
                            "unknown scenario {name:?}; known: {}",
                            scenario::names().collect::<Vec<_>>().join(", ")
                        ),
                    )
                })?
                .validate(),
            (Some(_), Some(_)) => Err(ValidationError::one(
                "scenario",
                "give either problem or scenario, not both",
            )),
            (None, None) => Err(ValidationError::one(
                "problem",
                "required (or give scenario)",
            )),
        }
    }
}

/// `simulate`: the forward model applied to a list of cuts.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimulateRequest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub problem: Option<ProblemSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<String>,
    pub cuts: Vec<Cut>,
    /// Overcut weight of the reported cost (default 2).
    #[serde(default)]
    pub lambda: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SimulateResult {
    pub points: Vec<[f64; 3]>,
    pub metrics: Metrics,
}

/// Checks cuts against a problem: finite, power >= 0, tilt below 1.4 rad, 2-D cuts in-plane.
pub fn validate_cuts(problem: &Problem, cuts: &[Cut], field: &str) -> Result<(), ValidationError> {
    let mut errors = Vec::new();
    for (i, c) in cuts.iter().enumerate() {
        let mut bad = |f: &str, m: String| {
            errors.push(FieldError {
                field: format!("{field}[{i}].{f}"),
                message: m,
            })
        };
        let limit = crate::model::problem::MAX_MAGNITUDE;
        for (name, v) in [("x", c.x), ("y", c.y)] {
            if !v.is_finite() || v.abs() > limit {
                bad(
                    name,
                    format!("must be finite and within +-{limit:e}, got {v}"),
                );
            }
        }
        for (name, v) in [("theta_x", c.theta_x), ("theta_y", c.theta_y)] {
            if !v.is_finite() {
                bad(name, format!("must be finite, got {v}"));
            }
        }
        let max = problem.laser.max_power;
        if !c.power.is_finite() || c.power < 0.0 || c.power > max {
            bad(
                "power",
                format!("must lie in [0, max_power = {max}] W, got {}", c.power),
            );
        }
        for (name, v) in [("theta_x", c.theta_x), ("theta_y", c.theta_y)] {
            if v.abs() > 1.4 {
                bad(
                    name,
                    format!("tilt must lie within [-1.4, 1.4] rad, got {v}"),
                );
            }
        }
        if !problem.is_3d() {
            if c.y != 0.0 {
                bad("y", "must be 0 or absent in a 2-D problem".into());
            }
            if c.theta_y != 0.0 {
                bad("theta_y", "must be 0 or absent in a 2-D problem".into());
            }
        }
    }
    if errors.is_empty() {
        Ok(())
    } else {
        Err(ValidationError { errors })
    }
}

/// Runs a simulate request end to end.
pub fn simulate(req: &SimulateRequest) -> Result<SimulateResult, ValidationError> {
    let problem = resolve(&req.problem, &req.scenario)?;
    validate_cuts(&problem, &req.cuts, "cuts")?;
    let lambda = req.lambda.unwrap_or(metrics::DEFAULT_LAMBDA);
    if !lambda.is_finite() || lambda < 1.0 {
        return Err(ValidationError::one(
            "lambda",
            format!("must be >= 1, got {lambda}"),
        ));
    }
    let start = problem.initial_surface();
    let mut s = start.clone();
    s.apply_all(&req.cuts, &problem.tissue, &problem.laser);
    let m = metrics::evaluate(&problem, &start, &s, lambda);
    Ok(SimulateResult {
        points: s.to_triples(),
        metrics: m,
    })
}
