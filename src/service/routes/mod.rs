//! The routers, one per area, and their assembly with the tower-http layers.
//!
//! Every route is added through [`Routes::add`], which also records it in a table: the
//! OpenAPI test compares that table (and the live router) with `openapi/openapi.yaml`.

pub mod catalog;
pub mod jobs;
pub mod ops;
pub mod sessions;

use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::MethodRouter;
use axum::Router;
use serde_json::Value;
use tower_http::compression::CompressionLayer;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::limit::RequestBodyLimitLayer;
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;
use uuid::Uuid;

use super::config::Config;
use super::error::{self, ApiError};
use super::AppState;
use crate::model::problem::{FieldError, ValidationError};

/// A router and the (method, path) of every route in it.
pub struct Routes {
    pub router: Router<AppState>,
    pub table: Vec<(&'static str, &'static str)>,
}

impl Routes {
    fn new() -> Routes {
        Routes {
            router: Router::new(),
            table: Vec::new(),
        }
    }

    /// Adds `path` answering `methods` with `mr` (the two must agree; the OpenAPI test
    /// checks them against a live server).
    fn add(
        mut self,
        path: &'static str,
        methods: &[&'static str],
        mr: MethodRouter<AppState>,
    ) -> Routes {
        self.table.extend(methods.iter().map(|m| (*m, path)));
        self.router = self.router.route(path, mr);
        self
    }

    fn merge(mut self, other: Routes) -> Routes {
        self.table.extend(other.table);
        self.router = self.router.merge(other.router);
        self
    }
}

/// Timeout of a synchronous route: answers 503 (problem+json) when it runs out.
fn timeout(d: Duration) -> TimeoutLayer {
    TimeoutLayer::with_status_code(StatusCode::SERVICE_UNAVAILABLE, d)
}

/// The routes behind the API key.
fn protected(cfg: &Config) -> Routes {
    jobs::routes(cfg)
        .merge(sessions::routes(cfg))
        .merge(catalog::routes(cfg))
        .merge(ops::protected(cfg))
}

/// Every (method, path) the service answers, as the router is built for `cfg`.
pub fn table(cfg: &Config) -> Vec<(&'static str, &'static str)> {
    let mut t = protected(cfg).table;
    t.extend(ops::open(cfg).table);
    t
}

/// CORS for the configured origins; none configured, no CORS layer (same origin only).
fn cors(cfg: &Config) -> Result<Option<CorsLayer>, String> {
    if cfg.cors_origins.is_empty() {
        return Ok(None);
    }
    let base = CorsLayer::new()
        .allow_methods([Method::GET, Method::POST, Method::DELETE])
        .allow_headers([
            header::AUTHORIZATION,
            header::CONTENT_TYPE,
            header::HeaderName::from_static("idempotency-key"),
        ])
        .expose_headers([header::LOCATION, header::RETRY_AFTER])
        .max_age(Duration::from_secs(600));
    if cfg.cors_origins.iter().any(|o| o == "*") {
        return Ok(Some(base.allow_origin(AllowOrigin::any())));
    }
    let origins = cfg
        .cors_origins
        .iter()
        .map(|o| HeaderValue::from_str(o).map_err(|_| format!("bad --cors-origin {o:?}")))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Some(base.allow_origin(AllowOrigin::list(origins))))
}

/// The whole application: routes, auth, metrics, errors as problem+json, and the
/// tower-http layers (tracing, CORS, compression, body limit; timeouts per route).
pub fn app(state: AppState) -> Result<Router, String> {
    let cfg = state.cfg.clone();
    let api = protected(&cfg)
        .router
        .route_layer(middleware::from_fn_with_state(state.clone(), require_key));
    let router = api
        .merge(ops::open(&cfg).router)
        .fallback(ops::fallback)
        .layer(middleware::from_fn_with_state(
            state.clone(),
            super::metrics::track,
        ))
        .layer(DefaultBodyLimit::max(cfg.body_limit))
        .layer(RequestBodyLimitLayer::new(cfg.body_limit))
        .layer(middleware::from_fn(error::problemize))
        .layer(CompressionLayer::new());
    let router = match cors(&cfg)? {
        Some(c) => router.layer(c),
        None => router,
    };
    Ok(router.layer(TraceLayer::new_for_http()).with_state(state))
}

/// `Authorization: Bearer KEY` when an API key is configured.
async fn require_key(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if let Some(key) = &s.cfg.api_key {
        let given = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split_once(' '))
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, token)| token.trim());
        if !given.is_some_and(|t| constant_time_eq(t.as_bytes(), key.as_bytes())) {
            return ApiError::Unauthorized.into_response();
        }
    }
    next.run(req).await
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A path id: anything that is not a UUID is an unknown id (404).
pub fn parse_id(s: &str, what: &'static str) -> Result<Uuid, ApiError> {
    Uuid::parse_str(s).map_err(|_| ApiError::not_found(what, s))
}

/// A JSON request body: `Content-Type: application/json` (or `+json`), within the body
/// limit, parsed as JSON. Syntax errors are 400; a number out of range names its field (422).
pub struct JsonBody(pub Value);

fn is_json(ct: &str) -> bool {
    let mime = ct
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    mime == "application/json" || (mime.starts_with("application/") && mime.ends_with("+json"))
}

impl FromRequest<AppState> for JsonBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, ApiError> {
        let ct = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("");
        if !is_json(ct) {
            return Err(ApiError::UnsupportedMediaType(if ct.is_empty() {
                "send the body as application/json (no Content-Type was given)".into()
            } else {
                format!("send the body as application/json, not {ct}")
            }));
        }
        let limit = state.cfg.body_limit;
        let bytes = Bytes::from_request(req, state).await.map_err(|e| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::TooLarge(limit)
            } else {
                ApiError::malformed(format!("reading the body failed: {}", e.body_text()))
            }
        })?;
        if bytes.len() > 256 << 10 {
            super::blocking(move || parse_json(&bytes))
                .await
                .map(JsonBody)
        } else {
            parse_json(&bytes).map(JsonBody)
        }
    }
}

/// Parses a body, naming the field of an error where there is one.
pub fn parse_json(bytes: &[u8]) -> Result<Value, ApiError> {
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Err(ApiError::malformed(
            "the request body is empty; send a JSON object",
        ));
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let v: Result<Value, _> = serde_path_to_error::deserialize(&mut de);
    let v = match v {
        Ok(v) => v,
        Err(e) => {
            let path = e.path().to_string();
            let field = if path == "." { String::new() } else { path };
            let inner = e.into_inner();
            let msg = inner.to_string();
            if msg.starts_with("number out of range") {
                return Err(ValidationError::one(field, msg).into());
            }
            return Err(ApiError::Malformed {
                detail: format!("the body is not valid JSON: {msg}"),
                errors: if field.is_empty() {
                    Vec::new()
                } else {
                    vec![crate::model::FieldError {
                        field,
                        message: msg,
                    }]
                },
            });
        }
    };
    de.end()
        .map_err(|e| ApiError::malformed(format!("the body is not valid JSON: {e}")))?;
    check_magnitudes(&v)?;
    Ok(v)
}

/// Largest magnitude the service takes for a real-valued field (mm, rad, W, s, J/mm^3...):
/// nothing physical comes near it, and beyond it sums of squares overflow f64.
pub const MAX_MAGNITUDE: f64 = 1e9;
/// Integer fields exempt from [`MAX_MAGNITUDE`] (seeds, counts, budgets).
const COUNT_FIELDS: [&str; 9] = [
    "seed",
    "k_f",
    "max_cuts",
    "max_rounds",
    "max_iter",
    "starts",
    "max_pairs",
    "power_levels",
    "step",
];

/// Refuses numbers beyond [`MAX_MAGNITUDE`] anywhere in a body, naming each (422).
fn check_magnitudes(v: &Value) -> Result<(), ValidationError> {
    fn walk(v: &Value, path: &mut String, key: Option<&str>, out: &mut Vec<FieldError>) {
        if out.len() >= 20 {
            return;
        }
        match v {
            Value::Number(n) => {
                let count =
                    key.is_some_and(|k| COUNT_FIELDS.contains(&k)) && (n.is_u64() || n.is_i64());
                if let Some(x) = n.as_f64() {
                    if !count && x.abs() > MAX_MAGNITUDE {
                        out.push(FieldError {
                            field: path.clone(),
                            message: format!(
                                "{x} is beyond the +-{MAX_MAGNITUDE:e} this service accepts"
                            ),
                        });
                    }
                }
            }
            Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    let len = path.len();
                    path.push_str(&format!("[{i}]"));
                    walk(x, path, key, out);
                    path.truncate(len);
                }
            }
            Value::Object(m) => {
                for (k, x) in m {
                    let len = path.len();
                    if !path.is_empty() {
                        path.push('.');
                    }
                    path.push_str(k);
                    walk(x, path, Some(k), out);
                    path.truncate(len);
                }
            }
            _ => {}
        }
    }
    let mut errors = Vec::new();
    walk(v, &mut String::new(), None, &mut errors);
    if errors.is_empty() {
        Ok(())
    } else {
        Err(ValidationError { errors })
    }
}
