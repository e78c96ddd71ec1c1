//! Imaging in and out: an uploaded label map or RT Structure Set becomes a planning problem
//! (run under the CPU budget: the column scan uses every core it is given), and a finished
//! job whose problem came from images goes back as a NIfTI label volume, an RT Structure
//! Set or a Segmentation.

use serde_json::Value;
use uuid::Uuid;

use super::{blocking, App, AppError, AppResult};
use crate::control::{PlanJob, PlanResult};
use crate::imaging::{
    self, ErrorKind, ExportFormat, ImagingError, ImportOptions, Imported, Inspection, Limits,
};
use crate::model::problem::{from_value, FieldError, ValidationError};
use crate::service::delivery::dicomweb::{self, DicomWebError, Failure};

/// A series in the PACS, by its study's and its own instance UIDs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SeriesRef {
    pub study: String,
    pub series: String,
}

/// The PACS failed the request: its words, for a 502, and for the operator's log (URLs and
/// UIDs, never a data set's attributes).
fn upstream(e: DicomWebError) -> AppError {
    tracing::warn!(error = %e, "DICOMweb import: the PACS failed the request");
    AppError::Upstream(format!("DICOMweb: {e}"))
}

fn not_rtstruct(what: &str) -> AppError {
    ValidationError::one(
        "dicomweb.series",
        format!("{what}: an import takes a series of one RT Structure Set (RTSTRUCT)"),
    )
    .into()
}

impl App {
    /// Reads `file` with the import options `options` (JSON) into `{problem, import}`.
    pub async fn import(&self, file: Vec<u8>, options: Value) -> AppResult<Imported> {
        let _permit = self
            .cpu
            .clone()
            .acquire_owned()
            .await
            .map_err(AppError::internal)?;
        blocking(move || {
            let options = ImportOptions::from_value(options)?;
            Ok(imaging::import(&file, &options)?)
        })
        .await
    }

    /// Fetches series `at` from the PACS (WADO-RS, at most `max_bytes`: the upload's
    /// limit) and imports it as [`App::import`] imports an upload of the same file. The
    /// series must hold one RT Structure Set: another modality, a series the PACS does not
    /// hold or no PACS configured is a validation error naming the field; a PACS that does
    /// not answer or answers an error is [`AppError::Upstream`].
    pub async fn import_dicomweb(
        &self,
        at: SeriesRef,
        options: Value,
        max_bytes: u64,
    ) -> AppResult<Imported> {
        let pacs = self.pacs.clone().ok_or_else(|| {
            ValidationError::one(
                "dicomweb",
                "this server has no PACS to fetch from: it was started without --dicomweb-url",
            )
        })?;
        let mut bad = Vec::new();
        for (field, uid) in [
            ("dicomweb.study", &at.study),
            ("dicomweb.series", &at.series),
        ] {
            if let Err(m) = dicomweb::check_uid(uid) {
                bad.push(FieldError {
                    field: field.into(),
                    message: m,
                });
            }
        }
        if !bad.is_empty() {
            return Err(ValidationError { errors: bad }.into());
        }
        // Options an upload would refuse are refused before the PACS is asked.
        ImportOptions::from_value(options.clone())?;
        let missing = || {
            AppError::from(ValidationError::one(
                "dicomweb.series",
                format!(
                    "the PACS holds no series {} in study {}",
                    at.series, at.study
                ),
            ))
        };
        let (client, base) = (&pacs.client, pacs.base_url.as_str());
        // QIDO-RS first: a CT series of hundreds of megabytes is refused without a download.
        let found = dicomweb::qido_series(client, base, Some(&at.study), Some(&at.series))
            .await
            .map_err(|e| {
                if e.is_not_found() {
                    missing()
                } else {
                    upstream(e)
                }
            })?;
        let info = found
            .into_iter()
            .find(|s| s.series_uid == at.series)
            .ok_or_else(missing)?;
        if let Some(m) = info.modality.filter(|m| m != "RTSTRUCT") {
            return Err(not_rtstruct(&format!("a {m} series")));
        }
        let files =
            dicomweb::retrieve_series_within(client, base, &at.study, &at.series, max_bytes)
                .await
                .map_err(|e| match e.kind {
                    _ if e.is_not_found() => missing(),
                    Failure::TooLarge => ImagingError::too_large(
                        "dicomweb.series",
                        format!("the series is larger than the upload limit of {max_bytes} bytes"),
                    )
                    .into(),
                    _ => upstream(e),
                })?;
        let file = match <[Vec<u8>; 1]>::try_from(files) {
            Ok([f]) => f,
            Err(files) => {
                return Err(not_rtstruct(&format!(
                    "a series of {} instances",
                    files.len()
                )))
            }
        };
        self.import(file, options).await.map_err(|e| match e {
            // The file's kind is the series' fault: the same words, under the series.
            AppError::Imaging(i) if i.kind == ErrorKind::Unsupported => {
                let m = i
                    .errors
                    .first()
                    .map_or(String::new(), |f| f.message.clone());
                not_rtstruct(&m)
            }
            e => e,
        })
    }

    /// The labels or ROIs `file` holds (no options: this is how a client learns them).
    pub async fn inspect_image(&self, file: Vec<u8>) -> AppResult<Inspection> {
        let _permit = self
            .cpu
            .clone()
            .acquire_owned()
            .await
            .map_err(AppError::internal)?;
        blocking(move || Ok(imaging::inspect(&file, &Limits::default())?)).await
    }

    /// The result of finished job `id` as `format`. The DICOM formats need a job planned on
    /// an imported problem (a conflict otherwise); their UIDs derive from the job's id, so
    /// the same export downloaded twice is the same instance.
    pub async fn export(
        &self,
        id: Uuid,
        format: ExportFormat,
        dz: Option<f64>,
    ) -> AppResult<Vec<u8>> {
        let result = self.jobs.result(id).await?;
        let queue = self.jobs.clone();
        blocking(move || {
            let rec = queue.record(id)?;
            let job: PlanJob = from_value(rec.body)
                .map_err(|e| AppError::internal(format!("job {id}: stored request: {e}")))?;
            if format != ExportFormat::Nifti {
                let why = match &job.problem {
                    None => Some("the DICOM exports need a problem imported from images: this job was planned on a scenario"),
                    Some(spec) => imaging::dicom_refusal(spec),
                };
                if let Some(why) = why {
                    return Err(AppError::Conflict(format!("job {id}: {why}")));
                }
            }
            let problem = crate::job::resolve(&job.problem, &job.scenario)
                .map_err(|e| AppError::internal(format!("job {id}: stored problem: {e}")))?;
            let result: PlanResult = serde_json::from_str(&result)
                .map_err(|e| AppError::internal(format!("job {id}: stored result: {e}")))?;
            let created = rec.finished_at.unwrap_or(rec.created_at);
            match &job.problem {
                Some(spec) => Ok(imaging::export_as(
                    spec,
                    &problem,
                    &result,
                    format,
                    dz,
                    id.as_bytes(),
                    created,
                )?),
                None => Ok(imaging::export_nifti_gz(&problem, &result, dz)?),
            }
        })
        .await
    }
}
