//! Nonlinear optimisation planner (SPEC.md 5.1, paper II-B). Implementation pending.

use serde::{Deserialize, Serialize};

use super::{Progress, RoundPlan, Steering};
use crate::model::problem::ValidationError;
use crate::model::{Problem, Surface};

/// Parameters of `{"kind": "nonlinear-opt", ...}`; every field optional.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NlpParams {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_c: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_cuts: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_rounds: Option<usize>,
    /// Outer (sequential QP) iterations per round.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_iter: Option<usize>,
}

impl NlpParams {
    pub fn validate(&self, _problem: &Problem) -> Result<(), ValidationError> {
        if self.max_iter == Some(0) {
            return Err(ValidationError::one("max_iter", "must be >= 1"));
        }
        Ok(())
    }
}

/// One round: vertical cuts, one per grid location, powers in [0, E_max]. Never returns a
/// plan whose predicted state violates the constraint.
pub fn plan_round(
    _problem: &Problem,
    _state: &Surface,
    _params: &NlpParams,
    _lambda: f64,
    _steer: &Steering,
    _done: Progress,
) -> RoundPlan {
    todo!("nonlinear optimisation planner")
}
