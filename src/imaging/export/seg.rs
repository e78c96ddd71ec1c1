//! A result as a binary DICOM Segmentation on the NIfTI export's voxel grid (docs/model.md
//! 7.1): one segment per label (1 planned removal, 2 target left, 3 overcut), one frame per
//! segment and k-slice, rows along the frame's v and columns along its u, slices stepping
//! along w, in the source's frame of reference. A label map or structure set source has no
//! images to reference, so the object references none.

use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::{tags, uids};

use super::dicom_out::{
    code, common, finish, put_ds, put_is, put_seq, put_str, put_strs, put_us, DicomExport, Obj,
};
use super::export_labels;
use super::rtstruct::RESULT_ROIS;
use crate::control::PlanResult;
use crate::imaging::columns::axes;
use crate::imaging::error::ImagingError;
use crate::imaging::source::derived_uid;
use crate::model::Problem;

/// Most frames one SEG holds (three segments per k-slice).
pub const MAX_SEG_FRAMES: usize = 30_000;

/// The result as a SEG file (`dz`: the voxel height, as for the NIfTI export).
pub fn export_seg(
    problem: &Problem,
    result: &PlanResult,
    e: &DicomExport,
    dz: Option<f64>,
) -> Result<Vec<u8>, ImagingError> {
    let vol = export_labels(problem, result, dz)?;
    let [nx, ny, nz] = vol.dims;
    let frames = RESULT_ROIS.len() * nz;
    if frames > MAX_SEG_FRAMES || nx > u16::MAX as usize || ny > u16::MAX as usize {
        return Err(ImagingError::too_large(
            "dz",
            format!(
                "{nx} x {ny} pixels in {frames} frames: a SEG holds at most {MAX_SEG_FRAMES} frames of at most 65535 x 65535; choose a larger dz"
            ),
        ));
    }
    let (mut o, uids) = common(
        e,
        uids::SEGMENTATION_STORAGE,
        "SEG",
        "seg",
        "ablation plan: planned removal, target left, overcut",
    );
    put_str(
        &mut o,
        tags::CONTENT_DATE,
        VR::DA,
        &e.created.format("%Y%m%d").to_string(),
    );
    put_str(
        &mut o,
        tags::CONTENT_TIME,
        VR::TM,
        &e.created.format("%H%M%S").to_string(),
    );
    put_strs(
        &mut o,
        tags::IMAGE_TYPE,
        VR::CS,
        vec!["DERIVED".into(), "PRIMARY".into()],
    );
    put_str(&mut o, tags::CONTENT_LABEL, VR::CS, "ABLATION_PLAN");
    put_str(
        &mut o,
        tags::CONTENT_DESCRIPTION,
        VR::LO,
        "ablation plan result",
    );
    put_str(&mut o, tags::CONTENT_CREATOR_NAME, VR::PN, "");
    put_us(&mut o, tags::SAMPLES_PER_PIXEL, 1);
    put_str(
        &mut o,
        tags::PHOTOMETRIC_INTERPRETATION,
        VR::CS,
        "MONOCHROME2",
    );
    put_us(&mut o, tags::ROWS, ny as u16);
    put_us(&mut o, tags::COLUMNS, nx as u16);
    put_us(&mut o, tags::BITS_ALLOCATED, 1);
    put_us(&mut o, tags::BITS_STORED, 1);
    put_us(&mut o, tags::HIGH_BIT, 0);
    put_us(&mut o, tags::PIXEL_REPRESENTATION, 0);
    put_str(&mut o, tags::LOSSY_IMAGE_COMPRESSION, VR::CS, "00");
    put_str(&mut o, tags::SEGMENTATION_TYPE, VR::CS, "BINARY");
    put_is(&mut o, tags::NUMBER_OF_FRAMES, frames as i64);

    let segments = RESULT_ROIS
        .iter()
        .map(|&(label, name, _, _)| {
            let mut s = Obj::new_empty();
            put_us(&mut s, tags::SEGMENT_NUMBER, label as u16);
            put_str(&mut s, tags::SEGMENT_LABEL, VR::LO, name);
            put_str(&mut s, tags::SEGMENT_ALGORITHM_TYPE, VR::CS, "AUTOMATIC");
            put_str(
                &mut s,
                tags::SEGMENT_ALGORITHM_NAME,
                VR::LO,
                "ablation-planner",
            );
            put_seq(
                &mut s,
                tags::SEGMENTED_PROPERTY_CATEGORY_CODE_SEQUENCE,
                vec![code("85756007", "SCT", "Tissue")],
            );
            put_seq(
                &mut s,
                tags::SEGMENTED_PROPERTY_TYPE_CODE_SEQUENCE,
                vec![code("85756007", "SCT", "Tissue")],
            );
            s
        })
        .collect();
    put_seq(&mut o, tags::SEGMENT_SEQUENCE, segments);

    // Frames vary by segment, then by position along w.
    let dim_org = derived_uid("seg-dimensions", uids.instance.as_bytes());
    put_seq(
        &mut o,
        tags::DIMENSION_ORGANIZATION_SEQUENCE,
        vec![{
            let mut d = Obj::new_empty();
            put_str(&mut d, tags::DIMENSION_ORGANIZATION_UID, VR::UI, &dim_org);
            d
        }],
    );
    put_str(&mut o, tags::DIMENSION_ORGANIZATION_TYPE, VR::CS, "3D");
    let index = |pointer, group, label: &str| {
        let mut d = Obj::new_empty();
        put_str(&mut d, tags::DIMENSION_ORGANIZATION_UID, VR::UI, &dim_org);
        d.put(DataElement::new(
            tags::DIMENSION_INDEX_POINTER,
            VR::AT,
            PrimitiveValue::Tags([pointer].into_iter().collect()),
        ));
        d.put(DataElement::new(
            tags::FUNCTIONAL_GROUP_POINTER,
            VR::AT,
            PrimitiveValue::Tags([group].into_iter().collect()),
        ));
        put_str(&mut d, tags::DIMENSION_DESCRIPTION_LABEL, VR::LO, label);
        d
    };
    put_seq(
        &mut o,
        tags::DIMENSION_INDEX_SEQUENCE,
        vec![
            index(
                tags::REFERENCED_SEGMENT_NUMBER,
                tags::SEGMENT_IDENTIFICATION_SEQUENCE,
                "ReferencedSegmentNumber",
            ),
            index(
                tags::IMAGE_POSITION_PATIENT,
                tags::PLANE_POSITION_SEQUENCE,
                "ImagePositionPatient",
            ),
        ],
    );

    let (org, u, v, w) = axes(&vol.frame);
    let [dx, dy, dz] = vol.spacing;
    let mut shared = Obj::new_empty();
    put_seq(
        &mut shared,
        tags::PIXEL_MEASURES_SEQUENCE,
        vec![{
            let mut m = Obj::new_empty();
            put_ds(&mut m, tags::PIXEL_SPACING, &[dy, dx]);
            put_ds(&mut m, tags::SLICE_THICKNESS, &[dz]);
            put_ds(&mut m, tags::SPACING_BETWEEN_SLICES, &[dz]);
            m
        }],
    );
    put_seq(
        &mut shared,
        tags::PLANE_ORIENTATION_SEQUENCE,
        vec![{
            let mut p = Obj::new_empty();
            put_ds(
                &mut p,
                tags::IMAGE_ORIENTATION_PATIENT,
                &[u.x, u.y, u.z, v.x, v.y, v.z],
            );
            p
        }],
    );
    put_seq(
        &mut o,
        tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE,
        vec![shared],
    );

    let plane = nx * ny;
    let mut bits = vec![0u8; (frames * plane).div_ceil(8).next_multiple_of(2)];
    let mut per_frame = Vec::with_capacity(frames);
    for (si, &(label, ..)) in RESULT_ROIS.iter().enumerate() {
        for k in 0..nz {
            let f = si * nz + k;
            let mut g = Obj::new_empty();
            put_seq(
                &mut g,
                tags::FRAME_CONTENT_SEQUENCE,
                vec![{
                    let mut c = Obj::new_empty();
                    c.put(DataElement::new(
                        tags::DIMENSION_INDEX_VALUES,
                        VR::UL,
                        PrimitiveValue::U32([label as u32, k as u32 + 1].into_iter().collect()),
                    ));
                    c
                }],
            );
            let p = org + u * vol.x0 + v * vol.y0 + w * (vol.z0 + k as f64 * dz);
            put_seq(
                &mut g,
                tags::PLANE_POSITION_SEQUENCE,
                vec![{
                    let mut pp = Obj::new_empty();
                    put_ds(&mut pp, tags::IMAGE_POSITION_PATIENT, &[p.x, p.y, p.z]);
                    pp
                }],
            );
            put_seq(
                &mut g,
                tags::SEGMENT_IDENTIFICATION_SEQUENCE,
                vec![{
                    let mut s = Obj::new_empty();
                    put_us(&mut s, tags::REFERENCED_SEGMENT_NUMBER, label as u16);
                    s
                }],
            );
            per_frame.push(g);
            let layer = &vol.labels[k * plane..(k + 1) * plane];
            for (at, _) in layer.iter().enumerate().filter(|(_, &l)| l == label) {
                let b = f * plane + at;
                bits[b / 8] |= 1 << (b % 8);
            }
        }
    }
    put_seq(
        &mut o,
        tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
        per_frame,
    );
    o.put(DataElement::new(
        tags::PIXEL_DATA,
        VR::OB,
        PrimitiveValue::from(bits),
    ));
    finish(o)
}
