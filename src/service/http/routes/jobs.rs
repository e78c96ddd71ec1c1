//! `/v1/jobs`: submit, status, result, list, cancel, server-sent events.

use std::collections::HashMap;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Json;

use super::{timeout, Routes};
use crate::imaging::ExportFormat;
use crate::service::app::JobState;
use crate::service::config::Config;
use crate::service::http::access::Caller;
use crate::service::http::error::ApiError;
use crate::service::http::extract::{known_params, page_limit, parse_id, JsonBody};
use crate::service::http::sse::events;
use crate::service::http::views::{DeliveryView, JobPage, JobView};
use crate::service::http::ApiState;

pub const DEFAULT_LIMIT: usize = 50;
pub const MAX_LIMIT: usize = 500;

pub fn routes(cfg: &Config) -> Routes {
    let t = timeout(cfg.request_timeout);
    Routes::new()
        .add(
            "/v1/jobs",
            &["GET", "POST"],
            get(list).post(submit).layer(t),
        )
        .add(
            "/v1/jobs/{id}",
            &["GET", "DELETE"],
            get(status).delete(cancel).layer(t),
        )
        .add("/v1/jobs/{id}/result", &["GET"], get(result).layer(t))
        .add("/v1/jobs/{id}/request", &["GET"], get(request).layer(t))
        .add("/v1/jobs/{id}/events", &["GET"], get(events))
        .add(
            "/v1/jobs/{id}/export.nii.gz",
            &["GET"],
            get(export_nifti).layer(t),
        )
        .add(
            "/v1/jobs/{id}/export.rtstruct.dcm",
            &["GET"],
            get(export_rtstruct).layer(t),
        )
        .add(
            "/v1/jobs/{id}/export.seg.dcm",
            &["GET"],
            get(export_seg).layer(t),
        )
}

fn idempotency_key(h: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(v) = h.get("idempotency-key") else {
        return Ok(None);
    };
    let s = v
        .to_str()
        .ok()
        .map(str::trim)
        .filter(|s| !s.is_empty() && s.len() <= 255)
        .ok_or_else(|| {
            ApiError::malformed("Idempotency-Key must be 1 to 255 visible ASCII characters")
        })?;
    // The structured-field form of the IETF draft quotes the key: accept both.
    Ok(Some(s.trim_matches('"').to_string()))
}

async fn submit(
    State(s): State<ApiState>,
    caller: Caller,
    headers: HeaderMap,
    JsonBody(body): JsonBody,
) -> Result<Response, ApiError> {
    let key = idempotency_key(&headers)?;
    let (job, replayed) = s.app.jobs.submit(body, key, caller.name).await?;
    let view = JobView::from(&job);
    let location = HeaderValue::from_str(&view.links.self_).map_err(ApiError::internal)?;
    let mut r = (StatusCode::ACCEPTED, Json(view)).into_response();
    r.headers_mut().insert(header::LOCATION, location);
    if replayed {
        r.headers_mut()
            .insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    Ok(r)
}

async fn status(
    State(s): State<ApiState>,
    Path(id): Path<String>,
) -> Result<Json<JobView>, ApiError> {
    let id = parse_id(&id, "job")?;
    let job = s.app.jobs.get(id).await?;
    // The outbox is read only for an ended job that asked for deliveries: a status read
    // otherwise stays in memory.
    let deliveries = if job.owes_deliveries && job.state.is_terminal() {
        s.app.jobs.deliveries(id).await?
    } else {
        Vec::new()
    };
    let mut view = JobView::of(job);
    view.deliveries = Some(deliveries.iter().map(DeliveryView::from).collect());
    Ok(Json(view))
}

async fn result(State(s): State<ApiState>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let id = parse_id(&id, "job")?;
    let json = s.app.jobs.result(id).await?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        json,
    )
        .into_response())
}

/// The body the job was submitted with: the UI draws a job's problem from it.
async fn request(
    State(s): State<ApiState>,
    Path(id): Path<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let id = parse_id(&id, "job")?;
    Ok(Json(s.app.jobs.request(id).await?))
}

/// The result of a finished job on imaging as a NIfTI-1 label volume (`.nii.gz`); `?dz=`
/// sets the voxel height along the frame's w, mm.
async fn export_nifti(
    s: State<ApiState>,
    id: Path<String>,
    q: Query<HashMap<String, String>>,
) -> Result<Response, ApiError> {
    export(s, id, q, ExportFormat::Nifti).await
}

/// The same regions as a DICOM RT Structure Set in the source's patient space (409 for a
/// job not planned on an imported problem).
async fn export_rtstruct(
    s: State<ApiState>,
    id: Path<String>,
    q: Query<HashMap<String, String>>,
) -> Result<Response, ApiError> {
    export(s, id, q, ExportFormat::Rtstruct).await
}

/// The same regions as a binary DICOM Segmentation on the NIfTI export's voxel grid.
async fn export_seg(
    s: State<ApiState>,
    id: Path<String>,
    q: Query<HashMap<String, String>>,
) -> Result<Response, ApiError> {
    export(s, id, q, ExportFormat::Seg).await
}

async fn export(
    State(s): State<ApiState>,
    Path(id): Path<String>,
    Query(q): Query<HashMap<String, String>>,
    format: ExportFormat,
) -> Result<Response, ApiError> {
    let id = parse_id(&id, "job")?;
    known_params(&q, &["dz"], "the export")?;
    let dz =
        match q.get("dz") {
            None => None,
            Some(v) => Some(v.parse::<f64>().map_err(|_| {
                ApiError::malformed(format!("dz must be a number of mm, got {v:?}"))
            })?),
        };
    let bytes = s.app.export(id, format, dz).await?;
    let (ext, mime) = match format {
        ExportFormat::Nifti => ("nii.gz", "application/gzip"),
        ExportFormat::Rtstruct => ("rtstruct.dcm", "application/dicom"),
        ExportFormat::Seg => ("seg.dcm", "application/dicom"),
    };
    let disposition = HeaderValue::from_str(&format!("attachment; filename=\"{id}.{ext}\""))
        .map_err(ApiError::internal)?;
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(mime)),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        bytes,
    )
        .into_response())
}

/// A submit key cancels only its own jobs (403 for another's); an admin key any.
async fn cancel(
    State(s): State<ApiState>,
    caller: Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let id = parse_id(&id, "job")?;
    if caller.scope.is_some() {
        let job = s.app.jobs.get(id).await?;
        caller.check_owner(job.submitted_by.as_deref(), "job", &id.to_string())?;
    }
    let (job, complete) = s.app.jobs.cancel(id).await?;
    let code = if complete {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    Ok((code, Json(JobView::from(&job))).into_response())
}

async fn list(
    State(s): State<ApiState>,
    Query(q): Query<HashMap<String, String>>,
) -> Result<Json<JobPage>, ApiError> {
    known_params(&q, &["state", "limit", "cursor"], "the job list")?;
    let state = match q.get("state").map(String::as_str) {
        None | Some("") => None,
        Some(v) => Some(JobState::parse(v).ok_or_else(|| {
            ApiError::malformed(format!(
                "state must be one of queued, running, succeeded, failed, cancelled; got {v:?}"
            ))
        })?),
    };
    let limit = page_limit(q.get("limit"), DEFAULT_LIMIT, MAX_LIMIT)?;
    let before = match q.get("cursor").map(String::as_str) {
        None | Some("") => None,
        Some(v) => Some(v.parse::<i64>().ok().filter(|n| *n > 0).ok_or_else(|| {
            ApiError::malformed(format!("cursor {v:?} is not one this service gave out"))
        })?),
    };
    Ok(Json(JobPage::from(
        &s.app.jobs.list(state, limit, before).await?,
    )))
}
