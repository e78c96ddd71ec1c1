//! Operations routes (not under /v1): health, readiness, metrics, the OpenAPI document, the
//! UI's pages ([`super::ui`]) and, from the fallback, the UI's other files.

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Json;
use serde_json::json;

use super::Routes;
use crate::service::config::Config;
use crate::service::http::error::{self, ApiError};
use crate::service::http::ApiState;

/// The OpenAPI 3.1 description of this service.
pub const OPENAPI_YAML: &str = include_str!("../../../../openapi/openapi.yaml");

/// Routes open without the API key.
pub fn open(_cfg: &Config) -> Routes {
    Routes::new()
        .add("/healthz", &["GET"], get(healthz))
        .add("/readyz", &["GET"], get(readyz))
        .add("/openapi.yaml", &["GET"], get(openapi))
        .merge(super::ui::routes())
}

/// Routes behind the API key (when one is configured).
pub fn protected(_cfg: &Config) -> Routes {
    Routes::new().add("/metrics", &["GET"], get(metrics))
}

/// Liveness: the process answers.
async fn healthz() -> Json<serde_json::Value> {
    Json(json!({"status": "ok"}))
}

/// Readiness: the store answers and the service is not shutting down.
async fn readyz(State(s): State<ApiState>) -> Result<Json<serde_json::Value>, ApiError> {
    let r = s.app.ready().await?;
    Ok(Json(
        json!({"status": "ready", "workers": r.workers, "workers_busy": r.workers_busy, "store": r.store.as_str()}),
    ))
}

/// The exposition's media type (Prometheus asks for it, and reads it since 2.5).
const OPENMETRICS: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

async fn metrics(State(s): State<ApiState>) -> Result<Response, ApiError> {
    let text = s.app.metrics.render(&s.app.gauges().await?);
    Ok((
        [(header::CONTENT_TYPE, HeaderValue::from_static(OPENMETRICS))],
        text,
    )
        .into_response())
}

async fn openapi() -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/yaml"),
        )],
        OPENAPI_YAML,
    )
        .into_response()
}

/// The fallback: the UI's files (never under `/v1/`, so that an unknown API path is the
/// API's 404); anything else is a problem+json 404.
pub async fn fallback(State(s): State<ApiState>, req: Request) -> Response {
    let (method, path) = (req.method().clone(), req.uri().path().to_string());
    if (method == Method::GET || method == Method::HEAD) && !path.starts_with("/v1/") {
        let rel = path.trim_start_matches('/');
        if let Some(r) = super::ui::asset(&s, rel, req.headers()).await {
            return r;
        }
    }
    error::no_route(&method, &path)
}
