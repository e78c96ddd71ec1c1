//! The import options: which labels to remove and to avoid, the planning frame and grid, the
//! margins, and the tissue and laser passed into the problem (docs/model.md section 7).

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::error::ImagingError;
use crate::model::problem::{check_axis, FieldError, Frame, LaserSpec, MAX_POINTS};
use crate::model::Tissue;

/// Default height of the floor below the objective, mm.
pub const DEFAULT_FLOOR_MARGIN: f64 = 0.5;
/// Default clearance kept above an avoid region, mm.
pub const DEFAULT_AVOID_MARGIN: f64 = 0.0;
/// The default grid covers the target's extent plus this much on each side, mm.
pub const DEFAULT_GRID_MARGIN: f64 = 3.0;
/// Cell size of the default grid, mm.
pub const DEFAULT_CELL: f64 = 0.5;
/// Largest decompressed image accepted by default: refused from the header alone.
pub const DEFAULT_MAX_IMAGE_BYTES: u64 = 1 << 30;
/// Largest margin accepted, mm: far beyond any anatomy.
pub const MAX_MARGIN: f64 = 1000.0;

/// One label: a NIfTI integer, or an RTSTRUCT ROI name or number.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum LabelRef {
    Number(i64),
    Name(String),
}

impl std::fmt::Display for LabelRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LabelRef::Number(n) => write!(f, "{n}"),
            LabelRef::Name(s) => write!(f, "{s:?}"),
        }
    }
}

/// A set of labels, written as one label or a list of them; their union is the region.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "Value")]
pub struct Labels(pub Vec<LabelRef>);

impl Labels {
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl TryFrom<Value> for Labels {
    type Error = String;
    fn try_from(v: Value) -> Result<Self, String> {
        let one = |x: &Value| match x {
            Value::Number(n) => n
                .as_i64()
                .map(LabelRef::Number)
                .ok_or_else(|| format!("a label must be an integer or an ROI name, got {n}")),
            Value::String(s) if !s.trim().is_empty() => Ok(LabelRef::Name(s.clone())),
            other => Err(format!(
                "a label must be an integer or an ROI name, got {other}"
            )),
        };
        match &v {
            Value::Array(a) => a.iter().map(one).collect::<Result<_, _>>().map(Labels),
            x => one(x).map(|l| Labels(vec![l])),
        }
    }
}

/// The frame as given in options: each part may be left out (u and v together) to take
/// its default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameOption {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub v: Option<[f64; 3]>,
}

/// The planning grid in frame mm: strictly increasing axes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridOption {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
}

/// Limits that protect the process from hostile uploads; not part of the JSON options.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Largest decompressed image (header and voxels), bytes.
    pub max_image_bytes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_image_bytes: DEFAULT_MAX_IMAGE_BYTES,
        }
    }
}

/// What to import and how (docs/model.md section 7). Only `target` is required.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportOptions {
    /// The tissue to remove: the union of these labels or ROIs.
    pub target: Labels,
    /// Organs at risk the floor must stay above.
    #[serde(default, skip_serializing_if = "Labels::is_empty")]
    pub avoid: Labels,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<FrameOption>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid: Option<GridOption>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub floor_margin: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub avoid_margin: Option<f64>,
    /// Defaults to the canonical tissue (docs/model.md section 6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tissue: Option<Tissue>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub laser: Option<LaserSpec>,
    /// The frame of reference of the images a NIfTI label map was drawn on, for the DICOM
    /// exports (a structure set names its own; this one is used only where it does not).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_of_reference_uid: Option<String>,
    #[serde(skip)]
    pub limits: Limits,
}

impl ImportOptions {
    /// Options that remove `target` with every default.
    pub fn new(target: Vec<LabelRef>) -> Self {
        ImportOptions {
            target: Labels(target),
            avoid: Labels::default(),
            frame: None,
            grid: None,
            floor_margin: None,
            avoid_margin: None,
            tissue: None,
            laser: None,
            frame_of_reference_uid: None,
            limits: Limits::default(),
        }
    }

    /// Parses options JSON, naming the offending field.
    pub fn from_json_str(text: &str) -> Result<Self, ImagingError> {
        crate::model::problem::from_json_str(text).map_err(|e| ImagingError::from_validation(e, ""))
    }

    /// Parses an options value, naming the offending field.
    pub fn from_value(v: Value) -> Result<Self, ImagingError> {
        crate::model::problem::from_value(v).map_err(|e| ImagingError::from_validation(e, ""))
    }

    pub fn floor_margin(&self) -> f64 {
        self.floor_margin.unwrap_or(DEFAULT_FLOOR_MARGIN)
    }
    pub fn avoid_margin(&self) -> f64 {
        self.avoid_margin.unwrap_or(DEFAULT_AVOID_MARGIN)
    }

    /// Checks everything that does not need the file; collects every error.
    pub fn check(&self) -> Result<(), ImagingError> {
        let mut errors = Vec::new();
        let mut push = |f: &str, m: String| {
            errors.push(FieldError {
                field: f.into(),
                message: m,
            })
        };
        if self.target.is_empty() {
            push("target", "must name at least one label or ROI".into());
        }
        for l in &self.target.0 {
            if self.avoid.0.contains(l) {
                push(
                    "avoid",
                    format!("label {l} is also a target: a region cannot be both"),
                );
            }
        }
        for (name, v) in [
            ("floor_margin", self.floor_margin),
            ("avoid_margin", self.avoid_margin),
        ] {
            if let Some(m) = v {
                if !m.is_finite() || !(0.0..=MAX_MARGIN).contains(&m) {
                    push(
                        name,
                        format!("must be a number in [0, {MAX_MARGIN}] mm, got {m}"),
                    );
                }
            }
        }
        if let Some(f) = &self.frame {
            match (f.u, f.v) {
                (Some(u), Some(v)) => Frame {
                    origin: f.origin.unwrap_or([0.0; 3]),
                    u,
                    v,
                }
                .check("frame", &mut push),
                (None, None) => {
                    if let Some(o) = f.origin {
                        Frame {
                            origin: o,
                            u: [1.0, 0.0, 0.0],
                            v: [0.0, 1.0, 0.0],
                        }
                        .check("frame", &mut push)
                    }
                }
                _ => push("frame", "give u and v together (or neither)".into()),
            }
        }
        if let Some(u) = &self.frame_of_reference_uid {
            if !crate::model::source::is_uid(u) {
                push(
                    "frame_of_reference_uid",
                    "must be a DICOM UID (digits and dots, at most 64 characters)".into(),
                );
            }
        }
        if let Some(g) = &self.grid {
            check_axis(&g.x, "grid.x", &mut push);
            check_axis(&g.y, "grid.y", &mut push);
            let n = g.x.len().saturating_mul(g.y.len());
            if n > MAX_POINTS {
                push(
                    "grid",
                    format!(
                        "{} x {} = {n} points, more than the {MAX_POINTS} allowed",
                        g.x.len(),
                        g.y.len()
                    ),
                );
            }
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(ImagingError {
                kind: super::ErrorKind::Invalid,
                errors,
            })
        }
    }
}
