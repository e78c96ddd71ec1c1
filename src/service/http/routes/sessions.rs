//! `/v1/sessions`: feedback sessions driven step by step by a robot or a simulated plant.

use std::collections::HashMap;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Json;
use uuid::Uuid;

use super::{timeout, Routes};
use crate::service::config::Config;
use crate::service::http::access::Caller;
use crate::service::http::error::ApiError;
use crate::service::http::extract::{known_params, page_limit, parse_id, JsonBody};
use crate::service::http::views::{SessionView, StepPageView, StepView};
use crate::service::http::ApiState;

pub fn routes(cfg: &Config) -> Routes {
    let t = timeout(cfg.request_timeout);
    // The planner runs inside these three requests: they get the (longer) step timeout.
    let step = timeout(cfg.step_timeout);
    Routes::new()
        .add("/v1/sessions", &["POST"], post(create).layer(step))
        .add(
            "/v1/sessions/{id}",
            &["GET", "DELETE"],
            get(show).delete(delete).layer(t),
        )
        .add("/v1/sessions/{id}/steps", &["GET"], get(steps).layer(t))
        .add(
            "/v1/sessions/{id}/observations",
            &["POST"],
            post(observe).layer(step),
        )
        .add(
            "/v1/sessions/{id}/advance",
            &["POST"],
            post(advance).layer(step),
        )
}

async fn create(
    State(s): State<ApiState>,
    caller: Caller,
    JsonBody(body): JsonBody,
) -> Result<Response, ApiError> {
    let view = SessionView::from(&s.app.sessions.create(body, caller.name).await?);
    let location = HeaderValue::from_str(&view.links.self_).map_err(ApiError::internal)?;
    let mut r = (StatusCode::CREATED, Json(view)).into_response();
    r.headers_mut().insert(header::LOCATION, location);
    Ok(r)
}

async fn show(
    State(s): State<ApiState>,
    Path(id): Path<String>,
) -> Result<Json<SessionView>, ApiError> {
    let id = parse_id(&id, "session")?;
    Ok(Json(SessionView::from(&s.app.sessions.get(id).await?)))
}

/// Most steps one page holds, and how many it holds by default.
pub const MAX_STEPS_LIMIT: usize = 500;
pub const DEFAULT_STEPS_LIMIT: usize = 50;

/// `?limit=N&after=K`: N in 1..=500 (default 50), K a step number (default 0, the start).
fn page_params(q: &HashMap<String, String>) -> Result<(usize, usize), ApiError> {
    known_params(q, &["limit", "after"], "the step list")?;
    let limit = page_limit(q.get("limit"), DEFAULT_STEPS_LIMIT, MAX_STEPS_LIMIT)?;
    let after = match q.get("after") {
        None => 0,
        Some(v) => v
            .parse::<usize>()
            .ok()
            .filter(|&k| k <= u32::MAX as usize)
            .ok_or_else(|| {
                ApiError::malformed(format!(
                    "after must be a step number (an integer >= 0), got {v:?}"
                ))
            })?,
    };
    Ok((limit, after))
}

async fn steps(
    State(s): State<ApiState>,
    Path(id): Path<String>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Json<StepPageView>, ApiError> {
    let id = parse_id(&id, "session")?;
    let (limit, after) = page_params(&q)?;
    let page = s.app.sessions.steps(id, after, limit).await?;
    Ok(Json(StepPageView::of(id, &page, limit)))
}

/// A submit key changes only its own sessions (steps and deletion; 403 for another's), an
/// admin key any: a robot must not step or end a session another one drives.
async fn check_owner(s: &ApiState, caller: &Caller, id: Uuid) -> Result<(), ApiError> {
    if caller.scope.is_none() {
        return Ok(());
    }
    let owner = s.app.sessions.submitted_by(id).await?;
    caller.check_owner(owner.as_deref(), "session", &id.to_string())
}

async fn delete(
    State(s): State<ApiState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let id = parse_id(&id, "session")?;
    check_owner(&s, &caller, id).await?;
    s.app.sessions.delete(id).await?;
    Ok(StatusCode::NO_CONTENT)
}

async fn observe(
    State(s): State<ApiState>,
    caller: Caller,
    Path(id): Path<String>,
    JsonBody(body): JsonBody,
) -> Result<Json<StepView>, ApiError> {
    let id = parse_id(&id, "session")?;
    check_owner(&s, &caller, id).await?;
    Ok(Json(StepView::of(
        id,
        &s.app.sessions.observe(id, body).await?,
    )))
}

/// Takes no body (any body is ignored).
async fn advance(
    State(s): State<ApiState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Json<StepView>, ApiError> {
    let id = parse_id(&id, "session")?;
    check_owner(&s, &caller, id).await?;
    Ok(Json(StepView::of(id, &s.app.sessions.advance(id).await?)))
}
