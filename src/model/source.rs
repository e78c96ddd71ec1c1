//! What imaging import read about the source image, carried in the problem so that a result
//! can go back to the hospital as DICOM in the source's own patient space (docs/model.md 7.1).
//! The physics never reads it. The patient and study attributes it holds are shown by `Debug`
//! only as a count, so that no log line can carry them.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::problem::MAX_MAGNITUDE;

/// Most contour planes a source may list.
pub const MAX_SOURCE_PLANES: usize = 100_000;
/// Most contour points (all ROIs together) a source may carry.
pub const MAX_SOURCE_POINTS: usize = 2_000_000;
/// Longest attribute value copied from a source (DICOM's longest short-text VR is 64
/// characters; dates, names and UIDs are shorter).
pub const MAX_ATTRIBUTE_LEN: usize = 1024;

/// The patient and study attributes the DICOM exports copy, by keyword.
pub const COPIED_ATTRIBUTES: [&str; 12] = [
    "SpecificCharacterSet",
    "PatientName",
    "PatientID",
    "PatientBirthDate",
    "PatientSex",
    "StudyInstanceUID",
    "StudyDate",
    "StudyTime",
    "ReferringPhysicianName",
    "StudyID",
    "AccessionNumber",
    "StudyDescription",
];

/// The kind of file the problem was imported from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceFormat {
    Nifti,
    Rtstruct,
}

/// A region of the source structure set, kept unchanged for the RTSTRUCT export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceRole {
    Target,
    Avoid,
}

/// One selected ROI of a source structure set: its CLOSED_PLANAR contours as the file gave
/// them (x, y, z triples, patient LPS mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceRoi {
    pub number: i64,
    pub name: String,
    pub role: SourceRole,
    pub contours: Vec<Vec<f64>>,
}

/// The planes the source's contours lie on (an RTSTRUCT: its target's planes; a NIfTI
/// image: its k-slices): offsets along the unit `normal`, patient mm, increasing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourcePlanes {
    pub normal: [f64; 3],
    pub offsets: Vec<f64>,
}

/// Attributes by DICOM keyword; `Debug` shows how many, never what.
#[derive(Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Attributes(pub BTreeMap<String, String>);

impl std::fmt::Debug for Attributes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Attributes({} withheld)", self.0.len())
    }
}

impl Attributes {
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
    pub fn get(&self, keyword: &str) -> Option<&str> {
        self.0.get(keyword).map(String::as_str)
    }
}

/// The source of an imported problem (see the module doc).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSource {
    pub format: SourceFormat,
    /// The source's frame of reference (a NIfTI image has none: the import option, or a
    /// UID made for it).
    pub frame_of_reference_uid: String,
    /// Patient and study attributes copied from the source (only [`COPIED_ATTRIBUTES`]).
    #[serde(default, skip_serializing_if = "Attributes::is_empty")]
    pub attributes: Attributes,
    pub planes: SourcePlanes,
    /// The imported target and avoid ROIs of a structure set.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rois: Vec<SourceRoi>,
}

/// Whether `s` is a DICOM UID: at most 64 characters, dot-separated numbers without
/// leading zeros.
pub fn is_uid(s: &str) -> bool {
    s.len() <= 64
        && s.split('.').all(|c| {
            !c.is_empty()
                && c.bytes().all(|b| b.is_ascii_digit())
                && (c == "0" || !c.starts_with('0'))
        })
}

impl ImageSource {
    /// Records what is wrong under `field`; messages never quote the attributes' values.
    pub fn check(&self, field: &str, push: &mut impl FnMut(&str, String)) {
        if !is_uid(&self.frame_of_reference_uid) {
            push(
                &format!("{field}.frame_of_reference_uid"),
                "must be a DICOM UID (digits and dots, at most 64 characters)".into(),
            );
        }
        for (k, v) in &self.attributes.0 {
            if !COPIED_ATTRIBUTES.contains(&k.as_str()) {
                push(
                    &format!("{field}.attributes"),
                    format!(
                        "{k:?} is not one of the copied attributes ({})",
                        COPIED_ATTRIBUTES.join(", ")
                    ),
                );
            } else if v.len() > MAX_ATTRIBUTE_LEN || v.chars().any(|c| c.is_control()) {
                push(
                    &format!("{field}.attributes.{k}"),
                    format!("must be at most {MAX_ATTRIBUTE_LEN} bytes of text without control characters"),
                );
            } else if k == "StudyInstanceUID" && !is_uid(v) {
                push(
                    &format!("{field}.attributes.{k}"),
                    "must be a DICOM UID".into(),
                );
            }
        }
        let p = &self.planes;
        let n = p.normal;
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        if !len.is_finite() || (len - 1.0).abs() > 1e-6 {
            push(
                &format!("{field}.planes.normal"),
                format!("must be a unit vector, got length {len}"),
            );
        }
        if p.offsets.is_empty() || p.offsets.len() > MAX_SOURCE_PLANES {
            push(
                &format!("{field}.planes.offsets"),
                format!("must hold 1 to {MAX_SOURCE_PLANES} plane offsets"),
            );
        } else if p
            .offsets
            .iter()
            .any(|o| !o.is_finite() || o.abs() > MAX_MAGNITUDE)
            || p.offsets.windows(2).any(|w| w[1] <= w[0])
        {
            push(
                &format!("{field}.planes.offsets"),
                format!("must be finite, within +-{MAX_MAGNITUDE:e} mm and increasing"),
            );
        }
        let mut points = 0usize;
        for (i, r) in self.rois.iter().enumerate() {
            if r.name.len() > 64 || r.name.chars().any(|c| c.is_control()) {
                push(
                    &format!("{field}.rois[{i}].name"),
                    "must be at most 64 characters without control characters".into(),
                );
            }
            for (c, pts) in r.contours.iter().enumerate() {
                points = points.saturating_add(pts.len() / 3);
                if pts.len() < 9
                    || pts.len() % 3 != 0
                    || pts
                        .iter()
                        .any(|v| !v.is_finite() || v.abs() > MAX_MAGNITUDE)
                {
                    push(
                        &format!("{field}.rois[{i}].contours[{c}]"),
                        "must hold x, y, z triples of finite numbers for at least 3 points".into(),
                    );
                }
            }
        }
        if points > MAX_SOURCE_POINTS {
            push(
                &format!("{field}.rois"),
                format!("{points} contour points, more than the {MAX_SOURCE_POINTS} allowed"),
            );
        }
    }
}
