//! `/v1/simulate` (the forward model, synchronous), `/v1/scenarios`, `/v1/defaults` (what
//! every optional request field is when left out), and `/v1/imports`
//! (a label map or RT Structure Set, uploaded or fetched from the PACS, becomes a problem).

use axum::extract::{FromRequest, Multipart, Path, Request, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Json;
use serde_json::{json, Value};

use super::{timeout, Routes};
use crate::imaging::{Imported, Inspection};
use crate::job::SimulateResult;
use crate::model::problem::{FieldError, ValidationError};
use crate::service::app::imaging::SeriesRef;
use crate::service::config::Config;
use crate::service::http::error::ApiError;
use crate::service::http::extract::{is_json, JsonBody};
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

/// `POST /v1/imports`, by its Content-Type: multipart/form-data with a part `file` (the
/// NIfTI-1 label map, `.nii` or `.nii.gz`, or the DICOM RT Structure Set) and a part
/// `options` (the import options JSON); or JSON `{"dicomweb": {"study", "series"},
/// "options"}`, an RT Structure Set the PACS holds. Either answers `{problem, import}`.
async fn import(State(s): State<ApiState>, req: Request) -> Response {
    let ct = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    if is_json(ct) {
        return match JsonBody::from_request(req, &s).await {
            Ok(JsonBody(body)) => import_dicomweb(&s, body).await.into_response(),
            Err(e) => e.into_response(),
        };
    }
    match Multipart::from_request(req, &s).await {
        Ok(form) => upload(&s, form).await.into_response(),
        Err(rejection) => rejection.into_response(),
    }
}

/// The members of a DICOMweb import body: `dicomweb: {study, series}` (UIDs) and `options`.
fn dicomweb_body(body: Value) -> Result<(SeriesRef, Value), ApiError> {
    let Value::Object(mut top) = body else {
        return Err(ApiError::malformed(
            "the body must be a JSON object {\"dicomweb\": {\"study\", \"series\"}, \"options\"}",
        ));
    };
    let mut errors = Vec::new();
    let mut err = |field: &str, message: &str| {
        errors.push(FieldError {
            field: field.into(),
            message: message.into(),
        })
    };
    for k in top
        .keys()
        .filter(|k| !["dicomweb", "options"].contains(&k.as_str()))
    {
        err(k, "unknown member: the body takes `dicomweb` and `options`");
    }
    let (mut study, mut series) = (String::new(), String::new());
    match top.remove("dicomweb") {
        Some(Value::Object(d)) => {
            for k in d
                .keys()
                .filter(|k| !["study", "series"].contains(&k.as_str()))
            {
                err(
                    &format!("dicomweb.{k}"),
                    "unknown member: `dicomweb` takes `study` and `series`",
                );
            }
            for (k, out) in [("study", &mut study), ("series", &mut series)] {
                match d.get(k) {
                    Some(Value::String(u)) => *out = u.clone(),
                    Some(_) => err(&format!("dicomweb.{k}"), "must be a UID string"),
                    None => err(&format!("dicomweb.{k}"), "required: the instance UID"),
                }
            }
        }
        Some(_) => err("dicomweb", "must be an object {study, series}"),
        None => err("dicomweb", "required: {study, series}, the series' UIDs"),
    }
    let options = top.remove("options");
    if options.is_none() {
        err(
            "options",
            "required: the import options (at least {\"target\": ...})",
        );
    }
    match options {
        Some(o) if errors.is_empty() => Ok((SeriesRef { study, series }, o)),
        _ => Err(ValidationError { errors }.into()),
    }
}

async fn import_dicomweb(s: &ApiState, body: Value) -> Result<Json<Imported>, ApiError> {
    let (at, options) = dicomweb_body(body)?;
    let max = s.cfg.body_limit as u64;
    Ok(Json(s.app.import_dicomweb(at, options, max).await?))
}

async fn upload(s: &ApiState, form: Multipart) -> Result<Json<Imported>, ApiError> {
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
