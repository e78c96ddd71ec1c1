//! Imaging in and out: an uploaded label map or RT Structure Set becomes a planning problem
//! (run under the CPU budget: the column scan uses every core it is given), and a finished
//! job whose problem came from images goes back as a NIfTI label volume, an RT Structure
//! Set or a Segmentation.

use serde_json::Value;
use uuid::Uuid;

use super::{blocking, App, AppError, AppResult};
use crate::control::{PlanJob, PlanResult};
use crate::imaging::{self, ExportFormat, ImportOptions, Imported, Inspection, Limits};
use crate::model::problem::from_value;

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
