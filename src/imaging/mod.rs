//! Imaging import and export (docs/model.md section 7): a label volume from the hospital's
//! planning tools becomes a planning problem, and a plan's result goes back into patient
//! space as a label volume that a viewer (3D Slicer) lays over the patient's images.
//!
//! - [`import`]: the file becomes an [`Anatomy`], a label oracle over patient LPS space that
//!   answers exactly for its geometry: a NIfTI-1 label map ([`nifti`] reads the header and
//!   voxels, [`voxels`] walks columns through the voxel boxes) or a DICOM RT Structure Set
//!   ([`dicom`] opens the file safely, [`rtstruct`] selects the ROIs, [`contours`] holds the
//!   slabs of even-odd polygons). [`columns`] picks the planning frame and grid and scans one
//!   column per grid node for z_d and z_c. The answer is a valid problem (carrying its
//!   frame) and an [`ImportReport`].
//! - [`export_nifti_gz`] ([`export`]): a result as a NIfTI-1 label volume on the planning
//!   frame (1 removed, 2 target left, 3 overcut); [`export_rtstruct`] and [`export_seg`]:
//!   the same regions as DICOM RT Structure Set and Segmentation in the source's patient
//!   space, which the import keeps in the problem ([`source`]).
//!
//! Every upload is untrusted: sizes are checked before anything is allocated from them, every
//! refusal is an [`ImagingError`] that names what is wrong, and patient identifiers are read
//! only into the problem's `source.attributes` (for the DICOM exports), whose `Debug` hides
//! them: no message or log line quotes one.

pub mod columns;
pub mod contours;
pub mod dicom;
mod error;
pub mod export;
pub mod nifti;
mod options;
pub mod rtstruct;
pub mod source;
pub mod voxels;

use serde::Serialize;

pub use columns::{Anatomy, Region};
pub use error::{ErrorKind, ImagingError};
pub use export::rtstruct::export_rtstruct;
pub use export::seg::export_seg;
pub use export::{
    dicom_refusal, export_as, export_labels, export_nifti_gz, DicomExport, ExportFormat,
    ExportRequest, LabelVolume,
};
pub use options::{
    FrameOption, GridOption, ImportOptions, LabelRef, Labels, Limits, DEFAULT_AVOID_MARGIN,
    DEFAULT_CELL, DEFAULT_FLOOR_MARGIN, DEFAULT_GRID_MARGIN, DEFAULT_MAX_IMAGE_BYTES,
};

use crate::model::problem::{heights_value, Frame, GridSpec, ProblemSpec};
use crate::model::source::{ImageSource, SourceFormat};
use crate::model::Grid;

/// What the image was and how it was read.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "format", rename_all = "snake_case")]
pub enum ImageInfo {
    Nifti(nifti::NiftiInfo),
    Rtstruct(rtstruct::RtstructInfo),
}

/// The grid used, in brief (the problem holds its axes).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GridSummary {
    pub nx: usize,
    pub ny: usize,
    /// First and last node along x and y, frame mm.
    pub x: [f64; 2],
    pub y: [f64; 2],
    /// Largest node spacing along x and y, mm.
    pub cell: [f64; 2],
}

/// Everything an import found besides the problem.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImportReport {
    pub image: ImageInfo,
    /// The planning frame (also in the problem).
    pub frame: Frame,
    pub grid: GridSummary,
    pub floor_margin: f64,
    pub avoid_margin: f64,
    /// The frame of reference the DICOM exports will name, and where it came from (made:
    /// pass `frame_of_reference_uid` to place the exports on the patient's images).
    pub frame_of_reference_uid: String,
    pub frame_of_reference_from: FrameOfReferenceFrom,
    /// The target's volume in the image, mm^3 (NIfTI: its voxels; RTSTRUCT: each plane's
    /// area times its slab thickness, summed over the target ROIs).
    pub target_volume: f64,
    /// The problem's original volume (tissue above the objective), mm^3.
    pub original_volume: f64,
    /// Grid columns that meet the target.
    pub target_columns: usize,
    /// Columns whose floor rises above the objective: target left there is unreachable.
    pub unreachable_columns: usize,
    pub warnings: Vec<String>,
}

/// The answer of an import: `{problem, import}`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Imported {
    pub problem: ProblemSpec,
    pub import: ImportReport,
}

/// A file read into a label oracle, with what the report says about it.
struct Loaded {
    anatomy: Box<dyn Anatomy>,
    image: ImageInfo,
    target_volume: f64,
    warnings: Vec<String>,
    /// Voxel spacings (NIfTI) or the thickest slab (RTSTRUCT), for the resolution warning.
    spacing: Vec<f64>,
    source: ImageSource,
    for_from: FrameOfReferenceFrom,
}

/// Where the exports' frame of reference came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameOfReferenceFrom {
    /// The structure set names one.
    File,
    /// The import option `frame_of_reference_uid`.
    Options,
    /// Neither: one made from the image's placement (a NIfTI image: its dims and affine, so
    /// label maps on one voxel grid share it) or a structure set's bytes.
    Made,
}

/// The frame of reference the exports name: the file's, else the option's, else one made
/// from `key`.
fn frame_of_reference(
    found: Option<String>,
    o: &ImportOptions,
    key: &[u8],
) -> (String, FrameOfReferenceFrom) {
    match (found, &o.frame_of_reference_uid) {
        (Some(u), _) => (u, FrameOfReferenceFrom::File),
        (None, Some(u)) => (u.clone(), FrameOfReferenceFrom::Options),
        (None, None) => (
            source::derived_uid("frame-of-reference", key),
            FrameOfReferenceFrom::Made,
        ),
    }
}

fn read(bytes: &[u8], o: &ImportOptions) -> Result<Loaded, ImagingError> {
    if bytes.is_empty() {
        return Err(ImagingError::corrupt("the file is empty"));
    }
    if nifti::is_gzip(bytes) || nifti::looks_like_nifti(bytes) {
        let m = nifti::read(bytes, &o.target, &o.avoid, o.limits.max_image_bytes)?;
        let placement: Vec<u8> = m
            .dims
            .iter()
            .map(|d| *d as f64)
            .chain(m.m.iter().copied())
            .chain(m.b.iter().copied())
            .flat_map(f64::to_le_bytes)
            .collect();
        let (uid, from) = frame_of_reference(None, o, &placement);
        let source = ImageSource {
            format: SourceFormat::Nifti,
            frame_of_reference_uid: uid,
            attributes: Default::default(),
            planes: source::slice_planes(&m.m, &m.b, m.dims[2]),
            rois: Vec::new(),
        };
        return Ok(Loaded {
            image: ImageInfo::Nifti(m.info.clone()),
            target_volume: m.target_volume,
            warnings: m.warnings.clone(),
            source,
            for_from: from,
            spacing: m.info.spacing.to_vec(),
            anatomy: Box::new(m),
        });
    }
    if dicom::looks_like_dicom(bytes) {
        let obj = dicom::open(bytes)?;
        let mut s = rtstruct::read(&obj, &o.target, &o.avoid)?;
        let (uid, from) = frame_of_reference(source::frame_of_reference(&obj), o, bytes);
        let source = ImageSource {
            format: SourceFormat::Rtstruct,
            frame_of_reference_uid: uid,
            attributes: source::attributes(&obj),
            planes: s.planes.clone(),
            rois: std::mem::take(&mut s.source_rois),
        };
        return Ok(Loaded {
            image: ImageInfo::Rtstruct(s.info.clone()),
            target_volume: s.target_volume,
            warnings: std::mem::take(&mut s.warnings),
            source,
            for_from: from,
            spacing: vec![s.coarsest_slab],
            anatomy: Box::new(s),
        });
    }
    Err(ImagingError::unsupported(
        "neither a NIfTI-1 label map (.nii, .nii.gz) nor a DICOM RT Structure Set",
    ))
}

/// What a file holds, before any import options are chosen: the labels of a NIfTI label
/// map or the ROIs of an RT Structure Set (a client offers them as target and avoid).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "format", rename_all = "snake_case")]
pub enum Inspection {
    Nifti(nifti::NiftiLabels),
    Rtstruct { rois: Vec<rtstruct::RoiSummary> },
}

/// Reads only what [`Inspection`] needs from `bytes`, under `limits`, with the same
/// refusals as [`import`] for what is not a label map or a structure set.
pub fn inspect(bytes: &[u8], limits: &Limits) -> Result<Inspection, ImagingError> {
    if bytes.is_empty() {
        return Err(ImagingError::corrupt("the file is empty"));
    }
    if nifti::is_gzip(bytes) || nifti::looks_like_nifti(bytes) {
        return Ok(Inspection::Nifti(nifti::labels(
            bytes,
            limits.max_image_bytes,
        )?));
    }
    if dicom::looks_like_dicom(bytes) {
        let obj = dicom::open(bytes)?;
        return Ok(Inspection::Rtstruct {
            rois: rtstruct::rois(&obj)?,
        });
    }
    Err(ImagingError::unsupported(
        "neither a NIfTI-1 label map (.nii, .nii.gz) nor a DICOM RT Structure Set",
    ))
}

fn max_gap(a: &[f64]) -> f64 {
    a.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max)
}

/// Imports a label volume as a planning problem (docs/model.md section 7).
pub fn import(bytes: &[u8], options: &ImportOptions) -> Result<Imported, ImagingError> {
    options.check()?;
    let r = read(bytes, options)?;
    let anat = r.anatomy.as_ref();
    let frame = columns::resolve_frame(options.frame.as_ref(), anat)?;
    let grid = columns::resolve_grid(options.grid.as_ref(), &frame, anat)?;
    let (fm, am) = (options.floor_margin(), options.avoid_margin());
    let scan = columns::scan(anat, &frame, &grid, fm, am)?;

    let mut warnings = r.warnings;
    let cell = [max_gap(&grid.x), max_gap(&grid.y)];
    let finest_cell = cell[0].max(cell[1]);
    let coarsest = r.spacing.iter().copied().fold(0.0, f64::max);
    let finest = r.spacing.iter().copied().fold(f64::INFINITY, f64::min);
    match r.image {
        ImageInfo::Nifti(_) if coarsest > finest * 1.01 && coarsest > finest_cell + 1e-9 => {
            warnings.push(format!(
                "anisotropic voxels ({}) coarser than the grid's {finest_cell} mm cells: depths follow the {coarsest:.3} mm steps",
                r.spacing
                    .iter()
                    .map(|s| format!("{s:.3}"))
                    .collect::<Vec<_>>()
                    .join(" x ")
            ))
        }
        ImageInfo::Rtstruct(_) if coarsest > finest_cell + 1e-9 => warnings.push(format!(
            "contour slabs up to {coarsest:.3} mm thick, coarser than the grid's {finest_cell} mm cells: depths follow the slabs"
        )),
        _ => {}
    }
    let (o, u, v, w) = columns::axes(&frame);
    if let Some((_, top)) = anat.extent(Region::Target, &w) {
        let above = top - o.dot(&w);
        if above > 1e-6 {
            warnings.push(format!(
                "the target reaches {above:.2} mm above the frame's z = 0 plane: that part is not planned"
            ));
        }
    }
    let (eu, ev) = (
        anat.extent(Region::Target, &u),
        anat.extent(Region::Target, &v),
    );
    if let (Some(eu), Some(ev)) = (eu, ev) {
        let (ou, ov) = (o.dot(&u), o.dot(&v));
        let last = |a: &[f64]| a.last().copied().unwrap_or(0.0);
        if eu.0 - ou < grid.x[0]
            || eu.1 - ou > last(&grid.x)
            || ev.0 - ov < grid.y[0]
            || ev.1 - ov > last(&grid.y)
        {
            warnings.push(
                "the target extends beyond the grid: the part outside it is not planned".into(),
            );
        }
    }

    let g = Grid {
        x: grid.x.clone(),
        y: Some(grid.y.clone()),
    };
    let spec = ProblemSpec {
        grid: GridSpec {
            x: grid.x.clone(),
            y: Some(grid.y.clone()),
        },
        initial: None,
        objective: heights_value(&g, &scan.zd),
        constraint: Some(heights_value(&g, &scan.zc)),
        tissue: options.tissue.unwrap_or_default(),
        laser: options.laser.clone().unwrap_or_default(),
        frame: Some(frame),
        source: Some(Box::new(r.source.clone())),
    };
    let problem = spec
        .validate()
        .map_err(|e| ImagingError::from_validation(e, ""))?;
    let original_volume = problem
        .cells
        .iter()
        .zip(&scan.zd)
        .map(|(c, z)| c * (-z).max(0.0))
        .sum();
    let report = ImportReport {
        image: r.image,
        frame,
        grid: GridSummary {
            nx: grid.x.len(),
            ny: grid.y.len(),
            x: [grid.x[0], grid.x[grid.x.len() - 1]],
            y: [grid.y[0], grid.y[grid.y.len() - 1]],
            cell,
        },
        floor_margin: fm,
        avoid_margin: am,
        frame_of_reference_uid: r.source.frame_of_reference_uid.clone(),
        frame_of_reference_from: r.for_from,
        target_volume: r.target_volume,
        original_volume,
        target_columns: scan.hits,
        unreachable_columns: scan.unreachable,
        warnings,
    };
    Ok(Imported {
        problem: spec,
        import: report,
    })
}
