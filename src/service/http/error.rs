//! Errors as RFC 9457 `application/problem+json`: [`ApiError`], the application's
//! [`AppError`] and the errors only HTTP knows, each with its status, problem type and
//! title; and [`problemize`], a middleware that rewrites any other error response (405 from
//! the router, 413 from the body limit, 503 from a timeout) into the same shape.

use axum::body::Body;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::imaging::ErrorKind;
use crate::model::problem::{FieldError, ValidationError};
use crate::service::app::AppError;

pub const PROBLEM_JSON: &str = "application/problem+json";

/// Problem type URIs (RFC 9457 `type`); `about:blank` for plain HTTP statuses.
pub mod types {
    pub const VALIDATION: &str = "urn:ablation-planner:problem:validation";
    pub const MALFORMED: &str = "urn:ablation-planner:problem:malformed-request";
    pub const NOT_FOUND: &str = "urn:ablation-planner:problem:not-found";
    pub const NO_ROUTE: &str = "urn:ablation-planner:problem:no-such-route";
    pub const CONFLICT: &str = "urn:ablation-planner:problem:conflict";
    pub const IDEMPOTENCY: &str = "urn:ablation-planner:problem:idempotency-key-reused";
    pub const QUEUE_FULL: &str = "urn:ablation-planner:problem:queue-full";
    pub const UNAUTHORIZED: &str = "urn:ablation-planner:problem:unauthorized";
    pub const FORBIDDEN: &str = "urn:ablation-planner:problem:forbidden";
    pub const RATE_LIMITED: &str = "urn:ablation-planner:problem:rate-limited";
    pub const TOO_LARGE: &str = "urn:ablation-planner:problem:body-too-large";
    pub const MEDIA_TYPE: &str = "urn:ablation-planner:problem:unsupported-media-type";
    pub const UNAVAILABLE: &str = "urn:ablation-planner:problem:unavailable";
    pub const INTERNAL: &str = "urn:ablation-planner:problem:internal";
    pub const INVALID_IMAGE: &str = "urn:ablation-planner:problem:invalid-image";
    pub const WORK_LIMIT: &str = "urn:ablation-planner:problem:work-limit";
    pub const UPSTREAM: &str = "urn:ablation-planner:problem:upstream";
}

/// The problem+json body.
#[derive(Debug, Clone, Serialize)]
pub struct Problem {
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub errors: Option<Vec<FieldError>>,
}

/// Everything a handler can answer besides success: the application's errors, and those
/// only HTTP knows (the body, the media type, the key).
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// Not JSON, or not the JSON of the expected shape at the top level (400).
    #[error("{detail}")]
    Malformed {
        detail: String,
        errors: Vec<FieldError>,
    },
    #[error("missing or wrong API key: send `Authorization: Bearer KEY`")]
    Unauthorized,
    /// The key is known but its scope (or ownership) does not allow the call (403).
    #[error("{0}")]
    Forbidden(String),
    /// Over the per-key rate limit (429); retry after this many whole seconds.
    #[error("more than {limit} requests per second: retry after {retry_after_s} s")]
    RateLimited { limit: u32, retry_after_s: u64 },
    #[error("request body larger than the limit of {0} bytes")]
    TooLarge(usize),
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error(transparent)]
    App(#[from] AppError),
}

impl From<ValidationError> for ApiError {
    fn from(e: ValidationError) -> Self {
        ApiError::App(AppError::Validation(e))
    }
}

impl ApiError {
    pub fn malformed(detail: impl Into<String>) -> Self {
        ApiError::Malformed {
            detail: detail.into(),
            errors: Vec::new(),
        }
    }
    pub fn not_found(what: &'static str, id: impl Into<String>) -> Self {
        ApiError::App(AppError::not_found(what, id))
    }
    pub fn internal(e: impl std::fmt::Display) -> Self {
        ApiError::App(AppError::internal(e))
    }

    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::Malformed { .. } => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::RateLimited { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::App(e) => match e {
                AppError::Validation(_)
                | AppError::IdempotencyMismatch(_)
                | AppError::WorkLimit(_) => StatusCode::UNPROCESSABLE_ENTITY,
                AppError::NotFound { .. } => StatusCode::NOT_FOUND,
                AppError::Conflict(_) => StatusCode::CONFLICT,
                AppError::QueueFull { .. } => StatusCode::TOO_MANY_REQUESTS,
                AppError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
                AppError::Upstream(_) => StatusCode::BAD_GATEWAY,
                AppError::Imaging(i) => match i.kind {
                    ErrorKind::Invalid | ErrorKind::Corrupt => StatusCode::UNPROCESSABLE_ENTITY,
                    ErrorKind::Unsupported => StatusCode::UNSUPPORTED_MEDIA_TYPE,
                    ErrorKind::TooLarge => StatusCode::PAYLOAD_TOO_LARGE,
                },
                AppError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            },
        }
    }

    pub fn problem(&self) -> Problem {
        let (kind, title) = match self {
            ApiError::Malformed { .. } => (types::MALFORMED, "Malformed request"),
            ApiError::Unauthorized => (types::UNAUTHORIZED, "Unauthorized"),
            ApiError::Forbidden(_) => (types::FORBIDDEN, "Forbidden"),
            ApiError::RateLimited { .. } => (types::RATE_LIMITED, "Too many requests"),
            ApiError::TooLarge(_) => (types::TOO_LARGE, "Request body too large"),
            ApiError::UnsupportedMediaType(_) => (types::MEDIA_TYPE, "Unsupported media type"),
            ApiError::App(e) => match e {
                AppError::Validation(_) => (types::VALIDATION, "Invalid request"),
                AppError::NotFound { .. } => (types::NOT_FOUND, "Not found"),
                AppError::Conflict(_) => (types::CONFLICT, "Conflict"),
                AppError::IdempotencyMismatch(_) => (types::IDEMPOTENCY, "Idempotency key reused"),
                AppError::QueueFull { .. } => (types::QUEUE_FULL, "Queue full"),
                AppError::Unavailable(_) => (types::UNAVAILABLE, "Service unavailable"),
                AppError::Upstream(_) => (types::UPSTREAM, "Bad gateway"),
                AppError::Imaging(i) => match i.kind {
                    ErrorKind::Invalid => (types::VALIDATION, "Invalid request"),
                    ErrorKind::Corrupt => (types::INVALID_IMAGE, "Invalid image"),
                    ErrorKind::Unsupported => (types::MEDIA_TYPE, "Unsupported image"),
                    ErrorKind::TooLarge => (types::TOO_LARGE, "Image too large"),
                },
                AppError::WorkLimit(_) => (types::WORK_LIMIT, "Work over the limit"),
                AppError::Internal(_) => (types::INTERNAL, "Internal error"),
            },
        };
        let errors = match self {
            ApiError::App(AppError::Validation(v) | AppError::WorkLimit(v)) => {
                Some(v.errors.clone())
            }
            ApiError::App(AppError::Imaging(i)) => Some(i.errors.clone()),
            ApiError::Malformed { errors, .. } if !errors.is_empty() => Some(errors.clone()),
            _ => None,
        };
        Problem {
            kind: kind.into(),
            title: title.into(),
            status: self.status().as_u16(),
            detail: self.to_string(),
            errors,
        }
    }
}

impl Problem {
    pub fn into_response_with(self, status: StatusCode) -> Response {
        let body = serde_json::to_vec(&self).unwrap_or_default();
        let mut r = Response::new(Body::from(body));
        *r.status_mut() = status;
        r.headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        r
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if matches!(self, ApiError::App(AppError::Internal(_))) {
            tracing::error!(error = %self, "internal error");
        }
        let status = self.status();
        let mut r = self.problem().into_response_with(status);
        match &self {
            ApiError::App(AppError::QueueFull { retry_after, .. }) => {
                r.headers_mut().insert(
                    header::RETRY_AFTER,
                    HeaderValue::from(retry_after.as_secs()),
                );
            }
            ApiError::RateLimited { retry_after_s, .. } => {
                r.headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from(*retry_after_s));
            }
            ApiError::Unauthorized => {
                r.headers_mut().insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"ablation-planner\""),
                );
            }
            ApiError::App(AppError::Unavailable(_)) => {
                r.headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
            }
            _ => {}
        }
        r
    }
}

/// The answer to an unknown path.
pub fn no_route(method: &axum::http::Method, path: &str) -> Response {
    Problem {
        kind: types::NO_ROUTE.into(),
        title: "Not found".into(),
        status: 404,
        detail: format!("no route {method} {path}"),
        errors: None,
    }
    .into_response_with(StatusCode::NOT_FOUND)
}

/// Rewrites every error answer that is not problem+json yet (axum's 405, the body-limit
/// layer's 413, the timeout layer's 503, extractor rejections) into problem+json, keeping
/// its status and headers (Allow, Retry-After).
pub async fn problemize(resp: Response) -> Response {
    let status = resp.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return resp;
    }
    let is_problem = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with(PROBLEM_JSON));
    if is_problem {
        return resp;
    }
    let (mut parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 64 << 10)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let (kind, detail) = match status {
        StatusCode::PAYLOAD_TOO_LARGE => (
            types::TOO_LARGE,
            "request body larger than the limit".to_string(),
        ),
        StatusCode::SERVICE_UNAVAILABLE | StatusCode::REQUEST_TIMEOUT => (
            types::UNAVAILABLE,
            "the request took longer than the server's timeout".to_string(),
        ),
        StatusCode::METHOD_NOT_ALLOWED => (
            "about:blank",
            "method not allowed on this route".to_string(),
        ),
        _ => ("about:blank", text.clone()),
    };
    let detail = if text.is_empty() || detail == text {
        detail
    } else {
        format!("{detail}: {text}")
    };
    let problem = Problem {
        kind: kind.into(),
        title: status.canonical_reason().unwrap_or("Error").into(),
        status: status.as_u16(),
        detail,
        errors: None,
    };
    let body = serde_json::to_vec(&problem).unwrap_or_default();
    parts
        .headers
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    parts.headers.remove(header::CONTENT_LENGTH);
    if status == StatusCode::SERVICE_UNAVAILABLE && !parts.headers.contains_key(header::RETRY_AFTER)
    {
        parts
            .headers
            .insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
    }
    Response::from_parts(parts, Body::from(body))
}
