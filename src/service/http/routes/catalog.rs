//! `/v1/simulate` (the forward model, synchronous), `/v1/scenarios`, and `/v1/imports`
//! (a label map or RT Structure Set upload becomes a problem).

use axum::extract::{Multipart, Path, State};
use axum::routing::{get, post};
use axum::Json;
use serde_json::{json, Value};

use super::{timeout, Routes};
use crate::imaging::Imported;
use crate::job::SimulateResult;
use crate::model::problem::FieldError;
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
        .add("/v1/imports", &["POST"], post(import).layer(t))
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

/// `POST /v1/imports`: multipart/form-data with a part `file` (the NIfTI-1 label map, `.nii`
/// or `.nii.gz`, or the DICOM RT Structure Set) and a part `options` (the import options
/// JSON); answers `{problem, import}`.
async fn import(
    State(s): State<ApiState>,
    mut form: Multipart,
) -> Result<Json<Imported>, ApiError> {
    let mut file = None;
    let mut options = None;
    let bad = |field: &str, m: String| ApiError::Malformed {
        detail: format!("{field}: {m}"),
        errors: vec![FieldError {
            field: field.into(),
            message: m,
        }],
    };
    while let Some(part) = form
        .next_field()
        .await
        .map_err(|e| bad("body", format!("not readable as multipart/form-data: {e}")))?
    {
        match part.name() {
            Some("file") => {
                let bytes = part
                    .bytes()
                    .await
                    .map_err(|e| bad("file", format!("could not be read: {e}")))?;
                file = Some(bytes.to_vec());
            }
            Some("options") => {
                let text = part
                    .text()
                    .await
                    .map_err(|e| bad("options", format!("could not be read: {e}")))?;
                let v: Value = serde_json::from_str(&text)
                    .map_err(|e| bad("options", format!("is not JSON: {e}")))?;
                options = Some(v);
            }
            // Other parts (a client's extra fields) are ignored.
            _ => {}
        }
    }
    let file = file.ok_or_else(|| {
        bad(
            "file",
            "required: the image file as a part named `file`".into(),
        )
    })?;
    let options = options.ok_or_else(|| {
        bad(
            "options",
            "required: the import options JSON as a part named `options` (at least {\"target\": ...})".into(),
        )
    })?;
    Ok(Json(s.app.import(file, options).await?))
}
