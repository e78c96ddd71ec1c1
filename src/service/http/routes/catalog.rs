//! `/v1/simulate` (the forward model, synchronous), `/v1/scenarios`, `/v1/defaults` (what
//! every optional request field is when left out), and `/v1/imports`
//! (a label map or RT Structure Set upload becomes a problem).

use axum::extract::{Multipart, Path, State};
use axum::routing::{get, post};
use axum::Json;
use serde_json::{json, Value};

use super::{timeout, Routes};
use crate::imaging::{Imported, Inspection};
use crate::job::SimulateResult;
use crate::model::problem::{FieldError, ValidationError};
use crate::service::config::Config;
use crate::service::http::error::ApiError;
use crate::service::http::extract::JsonBody;
use crate::service::http::ApiState;

pub fn routes(cfg: &Config) -> Routes {
    let t = timeout(cfg.request_timeout);
    Routes::new()
        .add("/v1/simulate", &["POST"], post(simulate).layer(t))
        .add("/v1/scenarios", &["GET"], get(list).layer(t))
        .add("/v1/defaults", &["GET"], get(defaults))
        .add("/v1/scenarios/{name}", &["GET"], get(one).layer(t))
        .add("/v1/imports", &["POST"], post(import).layer(t))
        .add("/v1/imports/inspect", &["POST"], post(inspect).layer(t))
}

async fn simulate(
    State(s): State<ApiState>,
    JsonBody(body): JsonBody,
) -> Result<Json<SimulateResult>, ApiError> {
    Ok(Json(s.app.simulate(body).await?))
}

/// What a request's optional fields default to, and the paging bounds of the lists.
async fn defaults(State(s): State<ApiState>) -> Json<Value> {
    use super::{audit, jobs, sessions};
    let mut d = s.app.defaults();
    d["paging"] = json!({
        "jobs": {"default": jobs::DEFAULT_LIMIT, "max": jobs::MAX_LIMIT},
        "steps": {"default": sessions::DEFAULT_STEPS_LIMIT, "max": sessions::MAX_STEPS_LIMIT},
        "audit": {"default": audit::DEFAULT_LIMIT, "max": audit::MAX_LIMIT},
    });
    Json(d)
}

async fn list(State(s): State<ApiState>) -> Json<Value> {
    Json(json!({"scenarios": s.app.scenarios()}))
}

/// The problem JSON of a scenario (what `ablation-planner scenario NAME` prints).
async fn one(State(s): State<ApiState>, Path(name): Path<String>) -> Result<Json<Value>, ApiError> {
    Ok(Json(s.app.scenario(&name)?))
}

/// The parts of an imports form: `file` (bytes) and `options` (JSON), either possibly absent.
struct ImportForm {
    file: Option<Vec<u8>>,
    options: Option<Value>,
}

fn bad_part(field: &str, m: String) -> ApiError {
    ApiError::Malformed {
        detail: format!("{field}: {m}"),
        errors: vec![FieldError {
            field: field.into(),
            message: m,
        }],
    }
}

async fn read_form(mut form: Multipart) -> Result<ImportForm, ApiError> {
    let mut out = ImportForm {
        file: None,
        options: None,
    };
    while let Some(part) = form
        .next_field()
        .await
        .map_err(|e| bad_part("body", format!("not readable as multipart/form-data: {e}")))?
    {
        match part.name() {
            Some("file") => {
                let bytes = part
                    .bytes()
                    .await
                    .map_err(|e| bad_part("file", format!("could not be read: {e}")))?;
                out.file = Some(bytes.to_vec());
            }
            Some("options") => {
                let text = part
                    .text()
                    .await
                    .map_err(|e| bad_part("options", format!("could not be read: {e}")))?;
                let v: Value = serde_json::from_str(&text)
                    .map_err(|e| bad_part("options", format!("is not JSON: {e}")))?;
                out.options = Some(v);
            }
            // An unknown part is refused like an unknown member: a misnamed `options` part
            // must not import with the defaults.
            other => {
                let name = other.unwrap_or("").to_string();
                return Err(ValidationError::one(
                    name.clone(),
                    format!("unknown part {name:?}: the form takes `file` and `options`"),
                )
                .into());
            }
        }
    }
    Ok(out)
}

fn need_file(file: Option<Vec<u8>>) -> Result<Vec<u8>, ApiError> {
    file.ok_or_else(|| {
        bad_part(
            "file",
            "required: the image file as a part named `file`".into(),
        )
    })
}

/// `POST /v1/imports`: multipart/form-data with a part `file` (the NIfTI-1 label map, `.nii`
/// or `.nii.gz`, or the DICOM RT Structure Set) and a part `options` (the import options
/// JSON); answers `{problem, import}`.
async fn import(State(s): State<ApiState>, form: Multipart) -> Result<Json<Imported>, ApiError> {
    let form = read_form(form).await?;
    let file = need_file(form.file)?;
    let options = form.options.ok_or_else(|| {
        bad_part(
            "options",
            "required: the import options JSON as a part named `options` (at least {\"target\": ...})".into(),
        )
    })?;
    Ok(Json(s.app.import(file, options).await?))
}

/// `POST /v1/imports/inspect`: the same form without `options` (one sent is ignored);
/// answers the labels (NIfTI) or ROIs (RTSTRUCT) the file holds, so that a client can offer
/// them as target and avoid before it imports.
async fn inspect(State(s): State<ApiState>, form: Multipart) -> Result<Json<Inspection>, ApiError> {
    let file = need_file(read_form(form).await?.file)?;
    Ok(Json(s.app.inspect_image(file).await?))
}
