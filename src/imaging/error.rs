//! The one error type of the imaging layer: what is wrong, and with which field or file.

use serde::Serialize;

use crate::model::problem::{FieldError, ValidationError};

/// Which kind of mistake an import or export refused; the HTTP layer picks a status from it
/// (and the CLI exits with status 2 for all of them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorKind {
    /// The options (or the problem and result of an export) are invalid, or name labels or
    /// ROIs the file does not hold.
    Invalid,
    /// The file is of a kind this service does not read (not NIfTI-1 or DICOM RTSTRUCT,
    /// NIfTI-2, a .hdr/.img pair, a complex data type).
    Unsupported,
    /// The file claims to be NIfTI or DICOM but is truncated or inconsistent.
    Corrupt,
    /// The image (or the export volume) is larger than the limits allow.
    TooLarge,
}

/// An import or export refused. Every entry names a field (`target`, `frame.u`, `file`,
/// `result.points`) and says what is wrong in words that never quote patient identifiers.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", .errors.iter().map(|e| if e.field.is_empty() { e.message.clone() } else { format!("{}: {}", e.field, e.message) }).collect::<Vec<_>>().join("; "))]
pub struct ImagingError {
    pub kind: ErrorKind,
    pub errors: Vec<FieldError>,
}

impl ImagingError {
    pub fn new(kind: ErrorKind, field: impl Into<String>, message: impl Into<String>) -> Self {
        ImagingError {
            kind,
            errors: vec![FieldError {
                field: field.into(),
                message: message.into(),
            }],
        }
    }
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Invalid, field, message)
    }
    /// A problem with the uploaded file itself.
    pub fn corrupt(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Corrupt, "file", message)
    }
    pub fn unsupported(message: impl Into<String>) -> Self {
        Self::new(ErrorKind::Unsupported, "file", message)
    }
    pub fn too_large(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::new(ErrorKind::TooLarge, field, message)
    }
    /// Validation errors of the options or of a problem, each field put under `prefix`.
    pub fn from_validation(e: ValidationError, prefix: &str) -> Self {
        let e = if prefix.is_empty() {
            e
        } else {
            e.prefixed(prefix)
        };
        ImagingError {
            kind: ErrorKind::Invalid,
            errors: e.errors,
        }
    }
}
