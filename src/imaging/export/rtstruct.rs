//! A result as a DICOM RT Structure Set in the source's patient space (docs/model.md 7.1):
//! the ROIs `planned removal`, `target left` and `overcut` (labels 1, 2, 3 of the NIfTI
//! export), contoured on the source's planes, then a structure set source's target and
//! avoid ROIs as it gave them.

use dicom_core::VR;
use dicom_dictionary_std::{tags, uids};
use nalgebra::Vector3;

use super::dicom_out::{common, finish, put_ds, put_is, put_seq, put_str, DicomExport, Obj};
use super::{export_labels, sections, LABEL_OVERCUT, LABEL_REMOVED, LABEL_TARGET_LEFT};
use crate::control::PlanResult;
use crate::imaging::error::ImagingError;
use crate::model::source::SourceRole;
use crate::model::Problem;

/// The exported regions: label, ROI name, display colour, RT ROI Interpreted Type.
pub const RESULT_ROIS: [(u8, &str, [u8; 3], &str); 3] = [
    (
        LABEL_REMOVED,
        "planned removal",
        [255, 200, 0],
        "TREATED_VOLUME",
    ),
    (LABEL_TARGET_LEFT, "target left", [255, 0, 0], "CONTROL"),
    (LABEL_OVERCUT, "overcut", [160, 0, 255], "CONTROL"),
];

struct RoiOut {
    number: i64,
    name: String,
    color: [u8; 3],
    kind: &'static str,
    generation: &'static str,
    contours: Vec<Vec<f64>>,
}

/// The result as an RTSTRUCT file (`dz`: the label volume's voxel height, as for the NIfTI
/// export).
pub fn export_rtstruct(
    problem: &Problem,
    result: &PlanResult,
    e: &DicomExport,
    dz: Option<f64>,
) -> Result<Vec<u8>, ImagingError> {
    let vol = export_labels(problem, result, dz)?;
    let src = e.source;
    let n = Vector3::from(src.planes.normal).normalize();
    let (lo, hi) = sections::extent_along(&vol, &n);
    let offsets = sections::plane_offsets(&src.planes, lo, hi, vol.spacing[2])?;
    let secs = sections::sections(&vol, &n, &offsets)?;

    let mut rois: Vec<RoiOut> = RESULT_ROIS
        .iter()
        .map(|&(label, name, color, kind)| RoiOut {
            number: label as i64,
            name: name.into(),
            color,
            kind,
            generation: "AUTOMATIC",
            contours: secs
                .iter()
                .filter(|s| s.label == label)
                .flat_map(|s| &s.loops)
                .map(|l| l.iter().flatten().copied().collect())
                .collect(),
        })
        .collect();
    for (i, r) in src.rois.iter().enumerate() {
        let (color, kind) = match r.role {
            SourceRole::Target => ([0, 200, 0], ""),
            SourceRole::Avoid => ([0, 120, 255], "AVOIDANCE"),
        };
        rois.push(RoiOut {
            number: (RESULT_ROIS.len() + 1 + i) as i64,
            name: r.name.clone(),
            color,
            kind,
            generation: "",
            contours: r.contours.clone(),
        });
    }

    let (mut o, _) = common(
        e,
        uids::RT_STRUCTURE_SET_STORAGE,
        "RTSTRUCT",
        "rtstruct",
        "ablation plan: planned removal, target left, overcut",
    );
    let date = e.created.format("%Y%m%d").to_string();
    let time = e.created.format("%H%M%S").to_string();
    let for_uid = &src.frame_of_reference_uid;
    put_str(&mut o, tags::STRUCTURE_SET_LABEL, VR::SH, "ablation plan");
    put_str(&mut o, tags::STRUCTURE_SET_NAME, VR::LO, "ablation plan");
    put_str(&mut o, tags::STRUCTURE_SET_DATE, VR::DA, &date);
    put_str(&mut o, tags::STRUCTURE_SET_TIME, VR::TM, &time);
    let mut rf = Obj::new_empty();
    put_str(&mut rf, tags::FRAME_OF_REFERENCE_UID, VR::UI, for_uid);
    put_seq(
        &mut o,
        tags::REFERENCED_FRAME_OF_REFERENCE_SEQUENCE,
        vec![rf],
    );

    let mut set = Vec::new();
    let mut contours = Vec::new();
    let mut observations = Vec::new();
    for r in &rois {
        let mut s = Obj::new_empty();
        put_is(&mut s, tags::ROI_NUMBER, r.number);
        put_str(
            &mut s,
            tags::REFERENCED_FRAME_OF_REFERENCE_UID,
            VR::UI,
            for_uid,
        );
        put_str(&mut s, tags::ROI_NAME, VR::LO, &r.name);
        put_str(&mut s, tags::ROI_GENERATION_ALGORITHM, VR::CS, r.generation);
        set.push(s);

        let mut c = Obj::new_empty();
        put_is(&mut c, tags::REFERENCED_ROI_NUMBER, r.number);
        super::dicom_out::put_strs(
            &mut c,
            tags::ROI_DISPLAY_COLOR,
            VR::IS,
            r.color.iter().map(|v| v.to_string()).collect(),
        );
        if !r.contours.is_empty() {
            let items = r
                .contours
                .iter()
                .enumerate()
                .map(|(i, pts)| {
                    let mut it = Obj::new_empty();
                    put_is(&mut it, tags::CONTOUR_NUMBER, i as i64 + 1);
                    put_str(
                        &mut it,
                        tags::CONTOUR_GEOMETRIC_TYPE,
                        VR::CS,
                        "CLOSED_PLANAR",
                    );
                    put_is(
                        &mut it,
                        tags::NUMBER_OF_CONTOUR_POINTS,
                        (pts.len() / 3) as i64,
                    );
                    put_ds(&mut it, tags::CONTOUR_DATA, pts);
                    it
                })
                .collect();
            put_seq(&mut c, tags::CONTOUR_SEQUENCE, items);
        }
        contours.push(c);

        let mut ob = Obj::new_empty();
        put_is(&mut ob, tags::OBSERVATION_NUMBER, r.number);
        put_is(&mut ob, tags::REFERENCED_ROI_NUMBER, r.number);
        put_str(&mut ob, tags::RTROI_INTERPRETED_TYPE, VR::CS, r.kind);
        put_str(&mut ob, tags::ROI_INTERPRETER, VR::PN, "");
        observations.push(ob);
    }
    put_seq(&mut o, tags::STRUCTURE_SET_ROI_SEQUENCE, set);
    put_seq(&mut o, tags::ROI_CONTOUR_SEQUENCE, contours);
    put_seq(&mut o, tags::RTROI_OBSERVATIONS_SEQUENCE, observations);
    finish(o)
}
