//! `/v1/audit`: the audit log, oldest first, for admin keys (open like every route when no
//! keys are configured).

use std::collections::HashMap;

use axum::extract::{Query, State};
use axum::routing::get;
use axum::Json;

use super::{timeout, Routes};
use crate::service::config::Config;
use crate::service::http::error::ApiError;
use crate::service::http::extract::{known_params, page_limit};
use crate::service::http::views::AuditPage;
use crate::service::http::ApiState;

/// The route, which [`crate::service::http::access::guard`] keeps to admin keys.
pub const AUDIT_ROUTE: &str = "/v1/audit";
pub const DEFAULT_LIMIT: usize = 100;
pub const MAX_LIMIT: usize = 1000;

pub fn routes(cfg: &Config) -> Routes {
    Routes::new().add(
        AUDIT_ROUTE,
        &["GET"],
        get(list).layer(timeout(cfg.request_timeout)),
    )
}

async fn list(
    State(s): State<ApiState>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Json<AuditPage>, ApiError> {
    known_params(&q, &["limit", "after"], "the audit log")?;
    let limit = page_limit(q.get("limit"), DEFAULT_LIMIT, MAX_LIMIT)?;
    let after = match q.get("after").map(String::as_str) {
        None | Some("") => None,
        Some(v) => Some(v.parse::<i64>().ok().filter(|n| *n >= 0).ok_or_else(|| {
            ApiError::malformed(format!("after {v:?} is not a cursor this service gave out"))
        })?),
    };
    let (entries, next) = s.app.audit_log(limit, after).await?;
    Ok(Json(AuditPage::of(&entries, next, limit)))
}
