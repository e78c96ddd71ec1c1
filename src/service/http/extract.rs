//! Request extractors: path ids, and JSON bodies parsed with every error named (syntax is
//! 400; a number out of range or beyond [`MAX_MAGNITUDE`] names its field, 422).

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, StatusCode};
use serde_json::Value;
use uuid::Uuid;

use super::error::ApiError;
use super::ApiState;
use crate::model::problem::{FieldError, ValidationError};

/// A path id: anything that is not a UUID is an unknown id (404).
/// The `?limit=` of a paged list: absent means `default`, else an integer in 1..=`max`
/// (400 naming it otherwise). One rule for every paged route.
pub fn page_limit(v: Option<&String>, default: usize, max: usize) -> Result<usize, ApiError> {
    match v {
        None => Ok(default),
        Some(v) => v
            .parse::<usize>()
            .ok()
            .filter(|n| (1..=max).contains(n))
            .ok_or_else(|| {
                ApiError::malformed(format!("limit must be an integer 1..={max}, got {v:?}"))
            }),
    }
}

/// Refuses a query parameter `route` does not take (400 naming it), as a body refuses an
/// unknown member: a misspelt `?stat=running` must not list every job.
pub fn known_params(
    q: &std::collections::HashMap<String, String>,
    known: &[&str],
    route: &str,
) -> Result<(), ApiError> {
    let Some(k) = q.keys().find(|k| !known.contains(&k.as_str())) else {
        return Ok(());
    };
    let message = format!(
        "unknown query parameter {k:?}: {route} takes {}",
        known.join(", ")
    );
    Err(ApiError::Malformed {
        detail: message.clone(),
        errors: vec![FieldError {
            field: k.clone(),
            message,
        }],
    })
}

pub fn parse_id(s: &str, what: &'static str) -> Result<Uuid, ApiError> {
    Uuid::parse_str(s).map_err(|_| ApiError::not_found(what, s))
}

/// A JSON request body: `Content-Type: application/json` (or `+json`), within the body
/// limit, parsed as JSON. Syntax errors are 400; a number out of range names its field (422).
pub struct JsonBody(pub Value);

pub(crate) fn is_json(ct: &str) -> bool {
    let mime = ct
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    mime == "application/json" || (mime.starts_with("application/") && mime.ends_with("+json"))
}

impl FromRequest<ApiState> for JsonBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &ApiState) -> Result<Self, ApiError> {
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
            tokio::task::spawn_blocking(move || parse_json(&bytes))
                .await
                .map_err(|e| ApiError::internal(format!("blocking task failed: {e}")))?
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
                    vec![FieldError {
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
