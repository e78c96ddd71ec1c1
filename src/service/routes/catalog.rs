//! `/v1/simulate` (the forward model, synchronous) and `/v1/scenarios`.

use axum::extract::{Path, State};
use axum::routing::{get, post};
use axum::Json;
use serde_json::{json, Value};

use super::{timeout, JsonBody, Routes};
use crate::job::{self, SimulateRequest, SimulateResult};
use crate::model::problem::{from_value, ValidationError};
use crate::scenario;
use crate::service::config::Config;
use crate::service::error::ApiError;
use crate::service::AppState;

/// Most point displacements (cuts x points) one simulate request may ask for (a few
/// seconds of one core): larger requests are refused rather than timed out half-way.
pub const MAX_SIMULATE_WORK: u64 = 500_000_000;

pub fn routes(cfg: &Config) -> Routes {
    let t = timeout(cfg.request_timeout);
    Routes::new()
        .add("/v1/simulate", &["POST"], post(simulate).layer(t))
        .add("/v1/scenarios", &["GET"], get(list).layer(t))
        .add("/v1/scenarios/{name}", &["GET"], get(one).layer(t))
}

async fn simulate(
    State(s): State<AppState>,
    JsonBody(body): JsonBody,
) -> Result<Json<SimulateResult>, ApiError> {
    let _permit = s
        .cpu
        .clone()
        .acquire_owned()
        .await
        .map_err(ApiError::internal)?;
    let r = crate::service::blocking(move || {
        let req: SimulateRequest = from_value(body)?;
        check_work(&req)?;
        job::simulate(&req).map_err(ApiError::from)
    })
    .await?;
    Ok(Json(r))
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

async fn list() -> Json<Value> {
    Json(json!({"scenarios": scenario::SCENARIOS}))
}

/// The problem JSON of a scenario (what `ablation-planner scenario NAME` prints).
async fn one(Path(name): Path<String>) -> Result<Json<Value>, ApiError> {
    let p = scenario::problem(&name).ok_or_else(|| ApiError::not_found("scenario", &name))?;
    Ok(Json(serde_json::to_value(p).map_err(ApiError::internal)?))
}
