//! The forward model, the scenarios and the request defaults: synchronous, no store. The
//! forward model runs under the CPU budget (a semaphore of one permit per core), so that a
//! burst of simulations cannot take every core from the planners.

use serde_json::{json, Value};

use super::{blocking, App, AppError, AppResult};
use crate::job::{self, SimulateRequest, SimulateResult};
use crate::model::problem::{from_value, ValidationError};
use crate::scenario::{self, ScenarioInfo};
use crate::{control, imaging, model, planner};

/// Most point displacements (cuts x points) one simulate request may ask for (a few
/// seconds of one core): larger requests are refused rather than timed out half-way.
pub const MAX_SIMULATE_WORK: u64 = 500_000_000;

/// What a request's optional fields are when it leaves them out, by their place in the
/// request, read from the constants the code applies: the one source the UI and the docs
/// read (`GET /v1/defaults`). A field whose default depends on the problem (the graph
/// planner's `theta_max` is the laser's `max_angle`; `control.observe_every` is 1 in 2-D
/// and "settled" in 3-D) is not listed.
pub fn request_defaults() -> Value {
    use planner::graph::params as graph;
    use planner::nonlinear::params as nlp;
    json!({
        "seed": control::DEFAULT_SEED,
        "planner": {
            "kind": "graph-search",
            "lambda": crate::metrics::DEFAULT_LAMBDA,
            "eps_c": planner::spec::DEFAULT_EPS_C,
            "max_cuts": planner::spec::DEFAULT_MAX_CUTS,
            "max_rounds": planner::spec::DEFAULT_MAX_ROUNDS,
            "graph-search": {
                "k_f": graph::DEFAULT_K_F,
                "a": graph::DEFAULT_A,
                "b": graph::DEFAULT_B,
                "eps_n": graph::DEFAULT_EPS_N,
                "eps_l": graph::DEFAULT_EPS_L,
                "pseudo_constraint": graph::DEFAULT_PSEUDO_CONSTRAINT,
            },
            "nonlinear-opt": {
                "max_iter": nlp::DEFAULT_MAX_ITER,
                "tol": nlp::DEFAULT_TOL,
                "starts": nlp::DEFAULT_STARTS,
                "max_starts": nlp::START_COUNT,
                "max_pairs": nlp::DEFAULT_MAX_PAIRS,
                "pseudo_constraint": 0.0,
            },
        },
        "laser": {
            "w": model::beam::DEFAULT_W,
            "dt": model::beam::DEFAULT_DT,
            "max_power": model::beam::DEFAULT_MAX_POWER,
            "power_levels": model::beam::DEFAULT_POWER_LEVELS,
            "max_angle": model::beam::DEFAULT_MAX_ANGLE,
            // A Gaussian (`LaserSpec::check`).
            "order": 1.0,
        },
        "control": {
            "mode": "feedforward",
            "uncertainty": control::DEFAULT_UNCERTAINTY,
            "excite": control::DEFAULT_EXCITE,
            "replan": crate::control::Replan::default(),
            "plant": {"noise_std": 0.0},
        },
        "imports": {
            "floor_margin": imaging::DEFAULT_FLOOR_MARGIN,
            "avoid_margin": imaging::DEFAULT_AVOID_MARGIN,
            "grid_margin": imaging::DEFAULT_GRID_MARGIN,
            "cell": imaging::DEFAULT_CELL,
        },
    })
}

/// Refuses more than [`MAX_SIMULATE_WORK`] point updates.
fn check_work(req: &SimulateRequest) -> Result<(), ValidationError> {
    let points = match (&req.problem, &req.scenario) {
        (Some(p), _) => {
            (p.grid.x.len() as u64).saturating_mul(p.grid.y.as_ref().map_or(1, |y| y.len() as u64))
        }
        (None, Some(name)) => scenario::SCENARIOS
            .iter()
            .find(|i| i.name == name)
            .map_or(0, |i| i.points as u64),
        (None, None) => 0,
    };
    let work = points.saturating_mul(req.cuts.len() as u64);
    if work > MAX_SIMULATE_WORK {
        return Err(ValidationError::one(
            "cuts",
            format!(
                "{} cuts on {points} points is more than one request may simulate ({MAX_SIMULATE_WORK} point updates); split it",
                req.cuts.len()
            ),
        ));
    }
    Ok(())
}

impl App {
    /// The forward model applied to a request's cuts.
    pub async fn simulate(&self, body: Value) -> AppResult<SimulateResult> {
        let _permit = self
            .cpu
            .clone()
            .acquire_owned()
            .await
            .map_err(AppError::internal)?;
        blocking(move || {
            let req: SimulateRequest = from_value(body)?;
            check_work(&req)?;
            Ok(job::simulate(&req)?)
        })
        .await
    }

    /// [`request_defaults`].
    pub fn defaults(&self) -> Value {
        request_defaults()
    }

    /// The canonical scenarios.
    pub fn scenarios(&self) -> &'static [ScenarioInfo] {
        &scenario::SCENARIOS
    }

    /// The problem JSON of a scenario (what `ablation-planner scenario NAME` prints).
    pub fn scenario(&self, name: &str) -> AppResult<Value> {
        let p = scenario::problem(name).ok_or_else(|| AppError::not_found("scenario", name))?;
        serde_json::to_value(p).map_err(AppError::internal)
    }
}
