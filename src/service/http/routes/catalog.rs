//! `/v1/simulate` (the forward model, synchronous) and `/v1/scenarios`.

use axum::extract::{Path, State};
use axum::routing::{get, post};
use axum::Json;
use serde_json::{json, Value};

use super::{timeout, Routes};
use crate::job::SimulateResult;
use crate::service::config::Config;
use crate::service::http::error::ApiError;
use crate::service::http::extract::JsonBody;
use crate::service::http::ApiState;

pub fn routes(cfg: &Config) -> Routes {
    let t = timeout(cfg.request_timeout);
    Routes::new()
        .add("/v1/simulate", &["POST"], post(simulate).layer(t))
        .add("/v1/scenarios", &["GET"], get(list).layer(t))
        .add("/v1/scenarios/{name}", &["GET"], get(one).layer(t))
}

async fn simulate(
    State(s): State<ApiState>,
    JsonBody(body): JsonBody,
) -> Result<Json<SimulateResult>, ApiError> {
    Ok(Json(s.app.simulate(body).await?))
}

async fn list(State(s): State<ApiState>) -> Json<Value> {
    Json(json!({"scenarios": s.app.scenarios()}))
}

/// The problem JSON of a scenario (what `ablation-planner scenario NAME` prints).
async fn one(State(s): State<ApiState>, Path(name): Path<String>) -> Result<Json<Value>, ApiError> {
    Ok(Json(s.app.scenario(&name)?))
}
