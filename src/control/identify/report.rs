//! How an estimate is reported: after each cut ([`EstimateAt`]) and with a session step
//! ([`EstimateReport`], its credible box as `[lo, hi]` pairs).

use serde::{Deserialize, Serialize};

use super::{Estimate, ShapeEstimate};

/// The tissue estimate after one executed cut.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EstimateAt {
    /// Cuts executed when the estimate was made.
    pub cuts: usize,
    pub beta: f64,
    pub phi: f64,
    pub beta_sd: f64,
    pub phi_sd: f64,
}

impl EstimateAt {
    pub fn of(cuts: usize, e: &Estimate) -> EstimateAt {
        EstimateAt {
            cuts,
            beta: e.beta,
            phi: e.phi,
            beta_sd: e.beta_sd,
            phi_sd: e.phi_sd,
        }
    }
}

/// The estimate as a session step reports it: the tissue estimate a decision planned with
/// and the credible box it kept the cut safe for (`box: {beta: [lo, hi], phi: [lo, hi]}`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EstimateReport {
    pub beta: f64,
    pub phi: f64,
    pub beta_sd: f64,
    pub phi_sd: f64,
    #[serde(rename = "box")]
    pub bounds: BoxReport,
    /// The crater shape in use (w, order) and its credible ranges.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shape: Option<ShapeEstimate>,
    /// The model check after the observation this estimate learnt from (docs/model.md 5.6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_check: Option<crate::control::model_check::ModelCheckReport>,
}

/// A [`TissueBox`] as `[lo, hi]` pairs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxReport {
    pub beta: [f64; 2],
    pub phi: [f64; 2],
}

impl From<&Estimate> for EstimateReport {
    fn from(e: &Estimate) -> EstimateReport {
        EstimateReport {
            beta: e.beta,
            phi: e.phi,
            beta_sd: e.beta_sd,
            phi_sd: e.phi_sd,
            bounds: BoxReport {
                beta: [e.bounds.beta.lo, e.bounds.beta.hi],
                phi: [e.bounds.phi.lo, e.bounds.phi.hi],
            },
            shape: e.shape,
            model_check: None,
        }
    }
}
