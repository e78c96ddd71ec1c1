//! What a plan job asks to be sent when it ends: a signed webhook to `callback.url`, and
//! its DICOM exports stored on the server's PACS (`deliver.dicomweb`). Only their shape is
//! checked here; whether this server delivers them (its allow-list, its PACS) is the
//! service's to say when the job is submitted.

use serde::{Deserialize, Serialize};

/// `callback` of a job: where its end is POSTed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Callback {
    /// An absolute `http` or `https` URL under one of the server's `--webhook-allow`
    /// prefixes.
    pub url: String,
}

/// `deliver` of a job: exports pushed to other systems once it succeeds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Deliver {
    /// The DICOM exports to store (STOW-RS) on the server's `--dicomweb-url`.
    #[serde(default)]
    pub dicomweb: Vec<DicomFormat>,
}

/// A DICOM export, as the export routes name them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DicomFormat {
    /// An RT Structure Set (`export.rtstruct.dcm`).
    Rtstruct,
    /// A binary Segmentation (`export.seg.dcm`).
    Seg,
}

impl DicomFormat {
    pub fn as_str(self) -> &'static str {
        match self {
            DicomFormat::Rtstruct => "rtstruct",
            DicomFormat::Seg => "seg",
        }
    }

    pub fn parse(s: &str) -> Option<DicomFormat> {
        [DicomFormat::Rtstruct, DicomFormat::Seg]
            .into_iter()
            .find(|f| f.as_str() == s)
    }
}
