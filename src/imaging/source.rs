//! The source description an import writes into the problem ([`ImageSource`]): frame of
//! reference, copied patient and study attributes, the planes contours go on, and a
//! structure set's selected ROIs (docs/model.md 7.1). Also the UIDs this service makes.
//!
//! Attribute values are read only here, straight into [`Attributes`], whose `Debug` hides
//! them; no message of the imaging layer quotes one.

use dicom_core::{Tag, VR};
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use nalgebra::{Matrix3, Vector3};
use sha2::{Digest, Sha256};

use crate::model::source::{Attributes, SourcePlanes, COPIED_ATTRIBUTES};

/// The copied attributes' tags and value representations, in [`COPIED_ATTRIBUTES`] order.
pub(crate) const ATTRIBUTE_TAGS: [(Tag, VR); 12] = [
    (tags::SPECIFIC_CHARACTER_SET, VR::CS),
    (tags::PATIENT_NAME, VR::PN),
    (tags::PATIENT_ID, VR::LO),
    (tags::PATIENT_BIRTH_DATE, VR::DA),
    (tags::PATIENT_SEX, VR::CS),
    (tags::STUDY_INSTANCE_UID, VR::UI),
    (tags::STUDY_DATE, VR::DA),
    (tags::STUDY_TIME, VR::TM),
    (tags::REFERRING_PHYSICIAN_NAME, VR::PN),
    (tags::STUDY_ID, VR::SH),
    (tags::ACCESSION_NUMBER, VR::SH),
    (tags::STUDY_DESCRIPTION, VR::LO),
];

/// A UID under the 2.25 root (ITU-T X.667: a UUID's 128 bits in decimal), derived from
/// `what` and `key` by SHA-256, so that the same export of the same job has the same UIDs and
/// different ones never collide in practice.
pub fn derived_uid(what: &str, key: &[u8]) -> String {
    let mut h = Sha256::new();
    h.update(what.as_bytes());
    h.update([0u8]);
    h.update(key);
    let d = h.finalize();
    let mut b = [0u8; 16];
    b.copy_from_slice(&d[..16]);
    // A version-8 (hash-based) UUID, as X.667 would print it in decimal.
    b[6] = (b[6] & 0x0f) | 0x80;
    b[8] = (b[8] & 0x3f) | 0x80;
    format!("2.25.{}", u128::from_be_bytes(b))
}

/// The copied patient and study attributes the file holds (empty values are left out).
pub(crate) fn attributes(obj: &InMemDicomObject) -> Attributes {
    let mut out = Attributes::default();
    for (kw, (tag, _)) in COPIED_ATTRIBUTES.iter().zip(ATTRIBUTE_TAGS) {
        let v = obj
            .get(tag)
            .and_then(|e| e.to_str().ok())
            .map(|s| {
                s.trim_matches(|c: char| c == '\0' || c.is_whitespace())
                    .to_string()
            })
            .filter(|s| {
                !s.is_empty()
                    && s.len() <= crate::model::source::MAX_ATTRIBUTE_LEN
                    && !s.chars().any(|c| c.is_control())
            });
        if let Some(v) = v {
            if *kw == "StudyInstanceUID" && !crate::model::source::is_uid(&v) {
                continue;
            }
            out.0.insert((*kw).to_string(), v);
        }
    }
    out
}

fn uid_of(o: &InMemDicomObject, tag: Tag) -> Option<String> {
    o.get(tag)
        .and_then(|e| e.to_str().ok())
        .map(|s| {
            s.trim_matches(|c: char| c == '\0' || c.is_whitespace())
                .to_string()
        })
        .filter(|s| crate::model::source::is_uid(s))
}

/// The structure set's frame of reference: the first Referenced Frame of Reference, else an
/// ROI's, else a top-level Frame of Reference UID.
pub(crate) fn frame_of_reference(obj: &InMemDicomObject) -> Option<String> {
    let items = |o: &InMemDicomObject, t: Tag| -> Vec<InMemDicomObject> {
        o.get(t)
            .and_then(|e| e.items())
            .map(|i| i.to_vec())
            .unwrap_or_default()
    };
    items(obj, tags::REFERENCED_FRAME_OF_REFERENCE_SEQUENCE)
        .iter()
        .find_map(|i| uid_of(i, tags::FRAME_OF_REFERENCE_UID))
        .or_else(|| {
            items(obj, tags::STRUCTURE_SET_ROI_SEQUENCE)
                .iter()
                .find_map(|i| uid_of(i, tags::REFERENCED_FRAME_OF_REFERENCE_UID))
        })
        .or_else(|| uid_of(obj, tags::FRAME_OF_REFERENCE_UID))
}

/// A unit normal signed so that its largest component is positive.
pub(crate) fn canonical(n: Vector3<f64>) -> Vector3<f64> {
    let n = n.normalize();
    if n[n.iamax()] < 0.0 {
        -n
    } else {
        n
    }
}

/// A NIfTI image's k-slices: voxel (i, j, k) -> LPS `m ijk + b`, `nk` slices.
pub(crate) fn slice_planes(m: &Matrix3<f64>, b: &Vector3<f64>, nk: usize) -> SourcePlanes {
    let n = canonical(m.column(0).cross(&m.column(1)));
    let mut offsets: Vec<f64> = (0..nk.max(1))
        .map(|k| n.dot(&(m.column(2) * k as f64 + b)))
        .collect();
    offsets.sort_by(f64::total_cmp);
    offsets.dedup_by(|a, b| (*a - *b).abs() <= 1e-9);
    SourcePlanes {
        normal: [n.x, n.y, n.z],
        offsets,
    }
}
