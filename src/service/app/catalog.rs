//! The forward model and the scenarios: synchronous, no store. The forward model runs
//! under the CPU budget (a semaphore of one permit per core), so that a burst of
//! simulations cannot take every core from the planners.

use serde_json::Value;

use super::{blocking, App, AppError, AppResult};
use crate::job::{self, SimulateRequest, SimulateResult};
use crate::model::problem::{from_value, ValidationError};
use crate::scenario::{self, ScenarioInfo};

/// Most point displacements (cuts x points) one simulate request may ask for (a few
/// seconds of one core): larger requests are refused rather than timed out half-way.
pub const MAX_SIMULATE_WORK: u64 = 500_000_000;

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
