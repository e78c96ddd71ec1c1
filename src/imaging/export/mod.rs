//! A plan's result as a NIfTI-1 label volume on the planning frame (docs/model.md 7), so that
//! a viewer shows what was removed, what is left and what was overcut over the patient's
//! images.
//!
//! Voxels take the grid's cells in x and y and `dz` along w; their boxes tile `[z_min, 0]`.
//! The label of a voxel compares its centre height with the final height of the point that
//! started in its cell (the Lagrangian identity, not whichever point ends above it) and with
//! the objective there; nothing is labelled above the problem's initial surface.

use std::io::Write;

use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

use super::columns::axes;
use super::error::ImagingError;
use super::nifti::HEADER_LEN;

mod dicom_out;
pub mod rtstruct;
pub mod sections;
pub mod seg;

use crate::control::PlanResult;
use crate::model::problem::{Frame, ProblemSpec};
use crate::model::Problem;
pub use dicom_out::DicomExport;

/// Removed tissue above the objective.
pub const LABEL_REMOVED: u8 = 1;
/// Target tissue still there.
pub const LABEL_TARGET_LEFT: u8 = 2;
/// Tissue removed below the objective (healthy tissue).
pub const LABEL_OVERCUT: u8 = 3;
/// Largest export volume, voxels (one byte each).
pub const MAX_EXPORT_VOXELS: usize = 1 << 30;
/// NIfTI intent code of a label volume.
const INTENT_LABEL: i16 = 1002;
/// sform and qform code: aligned to an anatomical image (the patient's).
const XFORM_ALIGNED_ANAT: i16 = 2;

/// The labels and their placement, before encoding.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelVolume {
    /// nx, ny, nz: x and y are the grid's, z grows towards +w.
    pub dims: [usize; 3],
    /// Voxel sizes dx, dy, dz, mm.
    pub spacing: [f64; 3],
    /// Voxel (i, j, k) -> RAS mm: rows of `[m | offset]`.
    pub affine_ras: [[f64; 4]; 3],
    /// Centre height of the lowest voxel layer, frame mm.
    pub z0: f64,
    /// The planning frame, and the frame x and y of voxel (0, 0)'s centre.
    pub frame: Frame,
    pub x0: f64,
    pub y0: f64,
    /// One label per voxel, i fastest, then j, then k.
    pub labels: Vec<u8>,
}

/// `{"problem", "result"}` as `ablation-planner export` reads it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExportRequest {
    pub problem: ProblemSpec,
    pub result: PlanResult,
}

/// What an export writes: the NIfTI label volume, an RT Structure Set, or a Segmentation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExportFormat {
    Nifti,
    Rtstruct,
    Seg,
}

impl ExportFormat {
    /// `nifti`, `rtstruct` or `seg`.
    pub fn parse(s: &str) -> Result<Self, ImagingError> {
        match s {
            "nifti" => Ok(ExportFormat::Nifti),
            "rtstruct" => Ok(ExportFormat::Rtstruct),
            "seg" => Ok(ExportFormat::Seg),
            other => Err(ImagingError::invalid(
                "format",
                format!("must be nifti, rtstruct or seg, got {other:?}"),
            )),
        }
    }
}

/// The reason a problem has no DICOM export, None when it has one: the DICOM objects go
/// into the source's patient space, which only an imported problem knows.
pub fn dicom_refusal(spec: &ProblemSpec) -> Option<&'static str> {
    match (&spec.frame, &spec.source) {
        (Some(_), Some(_)) => None,
        _ => Some(
            "the DICOM exports need a problem imported from images (POST /v1/imports or `ablation-planner import`): this problem has no `source` (and `frame`) to place the result in the patient's space",
        ),
    }
}

/// Exports `result` of `spec` (already validated as `problem`) as `format`; `key` seeds the
/// DICOM objects' UIDs.
pub fn export_as(
    spec: &ProblemSpec,
    problem: &Problem,
    result: &PlanResult,
    format: ExportFormat,
    dz: Option<f64>,
    key: &[u8],
    created: chrono::DateTime<chrono::Utc>,
) -> Result<Vec<u8>, ImagingError> {
    if format == ExportFormat::Nifti {
        return export_nifti_gz(problem, result, dz);
    }
    if let Some(why) = dicom_refusal(spec) {
        return Err(ImagingError::invalid("problem.source", why));
    }
    let Some(source) = spec.source.as_deref() else {
        return Err(ImagingError::invalid("problem.source", "required"));
    };
    let e = DicomExport {
        source,
        key: key.to_vec(),
        created,
    };
    match format {
        ExportFormat::Rtstruct => rtstruct::export_rtstruct(problem, result, &e, dz),
        _ => seg::export_seg(problem, result, &e, dz),
    }
}

impl ExportRequest {
    /// Validates the problem and exports the result as `format` (`nifti`, `rtstruct`,
    /// `seg`); the DICOM objects' UIDs derive from `key` (the request's bytes).
    pub fn export_as(
        &self,
        format: &str,
        dz: Option<f64>,
        key: &[u8],
    ) -> Result<Vec<u8>, ImagingError> {
        let format = ExportFormat::parse(format)?;
        let p = self
            .problem
            .validate()
            .map_err(|e| ImagingError::from_validation(e, "problem"))?;
        export_as(
            &self.problem,
            &p,
            &self.result,
            format,
            dz,
            key,
            chrono::Utc::now(),
        )
    }

    pub fn from_json_str(text: &str) -> Result<Self, ImagingError> {
        crate::model::problem::from_json_str(text).map_err(|e| ImagingError::from_validation(e, ""))
    }

    /// Validates the problem and exports the result.
    pub fn export(&self, dz: Option<f64>) -> Result<Vec<u8>, ImagingError> {
        let p = self
            .problem
            .validate()
            .map_err(|e| ImagingError::from_validation(e, "problem"))?;
        export_nifti_gz(&p, &self.result, dz)
    }
}

fn uniform(a: &[f64], field: &str) -> Result<f64, ImagingError> {
    let d = a[1] - a[0];
    if a.windows(2)
        .any(|w| ((w[1] - w[0]) - d).abs() > 1e-6 * d + 1e-9)
    {
        return Err(ImagingError::invalid(
            field,
            "must be evenly spaced: a NIfTI volume has one voxel size per axis",
        ));
    }
    Ok(d)
}

/// The label volume of a result (see the module doc).
pub fn export_labels(
    problem: &Problem,
    result: &PlanResult,
    dz: Option<f64>,
) -> Result<LabelVolume, ImagingError> {
    let frame = problem.frame.ok_or_else(|| {
        ImagingError::invalid(
            "problem.frame",
            "required: export places the result in patient space through the frame that import writes into the problem",
        )
    })?;
    let ys = problem.grid.y.as_ref().ok_or_else(|| {
        ImagingError::invalid("problem.grid.y", "required: export needs a 3-D problem")
    })?;
    let xs = &problem.grid.x;
    let (nx, ny) = (xs.len(), ys.len());
    let dx = uniform(xs, "problem.grid.x")?;
    let dy = uniform(ys, "problem.grid.y")?;
    let dz = dz.unwrap_or(dx);
    if !dz.is_finite() || dz <= 0.0 || dz > 1e3 {
        return Err(ImagingError::invalid(
            "dz",
            format!("must be a voxel height in (0, 1000] mm, got {dz}"),
        ));
    }
    if result.points.len() != nx * ny {
        return Err(ImagingError::invalid(
            "result.points",
            format!(
                "has {} points but the problem's grid has {}",
                result.points.len(),
                nx * ny
            ),
        ));
    }
    if let Some(i) = result
        .points
        .iter()
        .position(|p| p.iter().any(|v| !v.is_finite()))
    {
        return Err(ImagingError::invalid(
            format!("result.points[{i}]"),
            "must be finite",
        ));
    }
    let zd = &problem.objective.values;
    let lowest = result
        .points
        .iter()
        .map(|p| p[2])
        .chain(zd.iter().copied())
        .fold(0.0, f64::min);
    let nz = ((-lowest / dz) - 1e-9).ceil().max(1.0);
    let voxels = nz * (nx * ny) as f64;
    if nz > i16::MAX as f64
        || nx > i16::MAX as usize
        || ny > i16::MAX as usize
        || voxels > MAX_EXPORT_VOXELS as f64
    {
        return Err(ImagingError::too_large(
            "dz",
            format!(
                "{nx} x {ny} x {nz} voxels: NIfTI allows 32767 per axis and export at most {MAX_EXPORT_VOXELS} in all; choose a larger dz"
            ),
        ));
    }
    let nz = nz as usize;
    let z_min = -(nz as f64) * dz;
    let z0 = z_min + dz / 2.0;
    let mut labels = vec![0u8; nx * ny * nz];
    for j in 0..ny {
        for i in 0..nx {
            let cell = j * nx + i;
            let (zf, zd, top) = (result.points[cell][2], zd[cell], problem.initial[cell]);
            for k in 0..nz {
                let h = z0 + k as f64 * dz;
                // Above the initial surface there was no tissue to remove (imported
                // problems start flat at 0, so this only matters for other problems).
                let l = if h > top {
                    0
                } else if h > zf && h > zd {
                    LABEL_REMOVED
                } else if h > zd && h <= zf {
                    LABEL_TARGET_LEFT
                } else if h > zf && h <= zd {
                    LABEL_OVERCUT
                } else {
                    0
                };
                labels[i + nx * (j + ny * k)] = l;
            }
        }
    }
    let (o, u, v, w) = axes(&frame);
    // RAS = LPS with x and y negated (+ 0.0 keeps a negated zero positive).
    let ras = |p: Vector3<f64>| Vector3::new(-p.x + 0.0, -p.y + 0.0, p.z);
    let cols = [ras(u * dx), ras(v * dy), ras(w * dz)];
    let off = ras(o + u * xs[0] + v * ys[0] + w * z0);
    let affine_ras = std::array::from_fn(|r| [cols[0][r], cols[1][r], cols[2][r], off[r]]);
    Ok(LabelVolume {
        dims: [nx, ny, nz],
        spacing: [dx, dy, dz],
        affine_ras,
        z0,
        frame,
        x0: xs[0],
        y0: ys[0],
        labels,
    })
}

/// A result as a gzipped NIfTI-1 label volume (docs/model.md 7): labels 1 removed, 2 target
/// left, 3 overcut; RAS affine in both sform and qform (code 2), mm.
pub fn export_nifti_gz(
    problem: &Problem,
    result: &PlanResult,
    dz: Option<f64>,
) -> Result<Vec<u8>, ImagingError> {
    let vol = export_labels(problem, result, dz)?;
    let mut bytes = header(&vol);
    bytes.extend_from_slice(&vol.labels);
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    gz.write_all(&bytes)
        .and_then(|_| gz.finish())
        .map_err(|e| ImagingError::new(super::ErrorKind::Invalid, "", format!("gzip: {e}")))
}

/// The rotation of a proper rotation matrix as NIfTI's quaternion (b, c, d), a >= 0.
fn quaternion(r: &Matrix3<f64>) -> [f64; 3] {
    let (r11, r12, r13) = (r[(0, 0)], r[(0, 1)], r[(0, 2)]);
    let (r21, r22, r23) = (r[(1, 0)], r[(1, 1)], r[(1, 2)]);
    let (r31, r32, r33) = (r[(2, 0)], r[(2, 1)], r[(2, 2)]);
    let a = r11 + r22 + r33 + 1.0;
    let (a, b, c, d) = if a > 0.5 {
        let a = 0.5 * a.sqrt();
        (
            a,
            0.25 * (r32 - r23) / a,
            0.25 * (r13 - r31) / a,
            0.25 * (r21 - r12) / a,
        )
    } else {
        let xd = 1.0 + r11 - (r22 + r33);
        let yd = 1.0 + r22 - (r11 + r33);
        let zd = 1.0 + r33 - (r11 + r22);
        if xd > 1.0 {
            let b = 0.5 * xd.sqrt();
            (
                0.25 * (r32 - r23) / b,
                b,
                0.25 * (r12 + r21) / b,
                0.25 * (r13 + r31) / b,
            )
        } else if yd > 1.0 {
            let c = 0.5 * yd.sqrt();
            (
                0.25 * (r13 - r31) / c,
                0.25 * (r12 + r21) / c,
                c,
                0.25 * (r23 + r32) / c,
            )
        } else {
            let d = 0.5 * zd.sqrt();
            (
                0.25 * (r21 - r12) / d,
                0.25 * (r13 + r31) / d,
                0.25 * (r23 + r32) / d,
                d,
            )
        }
    };
    if a < 0.0 {
        [-b, -c, -d]
    } else {
        [b, c, d]
    }
}

/// The 348-byte NIfTI-1 header and the 4-byte empty extension flag, little endian.
fn header(vol: &LabelVolume) -> Vec<u8> {
    let mut h = vec![0u8; HEADER_LEN + 4];
    let put = |h: &mut Vec<u8>, at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
    let f32s = |h: &mut Vec<u8>, at: usize, v: &[f64]| {
        for (i, x) in v.iter().enumerate() {
            h[at + 4 * i..at + 4 * i + 4].copy_from_slice(&(*x as f32).to_le_bytes());
        }
    };
    put(&mut h, 0, &(HEADER_LEN as i32).to_le_bytes());
    let dims = [3, vol.dims[0], vol.dims[1], vol.dims[2], 1, 1, 1, 1];
    for (i, d) in dims.iter().enumerate() {
        put(&mut h, 40 + 2 * i, &(*d as i16).to_le_bytes());
    }
    put(&mut h, 68, &INTENT_LABEL.to_le_bytes());
    put(&mut h, 70, &2i16.to_le_bytes()); // uint8
    put(&mut h, 72, &8i16.to_le_bytes());
    let [dx, dy, dz] = vol.spacing;
    f32s(&mut h, 76, &[1.0, dx, dy, dz, 1.0]);
    f32s(&mut h, 108, &[(HEADER_LEN + 4) as f64, 1.0, 0.0]);
    h[123] = 2; // mm
    f32s(&mut h, 124, &[3.0, 0.0]); // cal_max, cal_min
    put(
        &mut h,
        148,
        b"ablation plan: 1 removed, 2 target left, 3 overcut",
    );
    put(&mut h, 252, &XFORM_ALIGNED_ANAT.to_le_bytes());
    put(&mut h, 254, &XFORM_ALIGNED_ANAT.to_le_bytes());
    let a = &vol.affine_ras;
    let m = Matrix3::from_fn(|r, c| a[r][c]);
    let rot = Matrix3::from_fn(|r, c| m[(r, c)] / vol.spacing[c]);
    let q = quaternion(&rot);
    f32s(&mut h, 256, &[q[0], q[1], q[2], a[0][3], a[1][3], a[2][3]]);
    for (r, row) in a.iter().enumerate() {
        f32s(&mut h, 280 + 16 * r, row);
    }
    put(&mut h, 328, b"ablation labels");
    put(&mut h, 344, b"n+1\0");
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternions_round_trip_through_the_nifti_formula() {
        let angles = [
            (0.3, -1.1, 2.0),
            (3.1, 0.0, 0.0),
            (0.0, 3.1, 0.2),
            (1.0, 2.0, 3.0),
        ];
        for (x, y, z) in angles {
            let r = *nalgebra::Rotation3::from_euler_angles(x, y, z).matrix();
            let [b, c, d] = quaternion(&r);
            let a = (1.0 - b * b - c * c - d * d).max(0.0).sqrt();
            let back = Matrix3::new(
                a * a + b * b - c * c - d * d,
                2.0 * (b * c - a * d),
                2.0 * (b * d + a * c),
                2.0 * (b * c + a * d),
                a * a + c * c - b * b - d * d,
                2.0 * (c * d - a * b),
                2.0 * (b * d - a * c),
                2.0 * (c * d + a * b),
                a * a + d * d - c * c - b * b,
            );
            assert!((back - r).abs().max() < 1e-9, "{r} {back}");
        }
    }
}
