//! Random-tree graph search (SPEC.md 5.2, paper Algorithm 1).

use serde::{Deserialize, Serialize};

use super::{Progress, RoundPlan, Steering};
use crate::model::problem::{PowerLevels, ValidationError};
use crate::model::{Problem, Surface};

pub const DEFAULT_K_F: usize = 100_000;
pub const DEFAULT_A: f64 = 6.0;
pub const DEFAULT_B: f64 = 0.5;
pub const DEFAULT_EPS_N: f64 = 1e-6;
pub const DEFAULT_EPS_L: f64 = 1e-8;

/// Parameters of `{"kind": "graph-search", ...}`; every field optional (SPEC.md defaults).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphParams {
    /// Tree size per round.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k_f: Option<usize>,
    /// Node weight exponent: (max C* - C*_i)^a + eps_n.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<f64>,
    /// Power weight sharpness: exp(b (max E - |E_k - E_p|)).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub b: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_n: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_l: Option<f64>,
    /// Largest beam tilt sampled, rad (default: the laser's max_angle, 0.35).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta_max: Option<f64>,
    /// Override of the laser's power levels: a count or a list in W.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub power_levels: Option<PowerLevels>,
    /// Stop a round as soon as a node's C* is at or below this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_cost: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps_c: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_cuts: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_rounds: Option<usize>,
}

impl GraphParams {
    pub fn validate(&self, _problem: &Problem) -> Result<(), ValidationError> {
        Ok(())
    }
}

#[allow(clippy::too_many_arguments)]
pub fn plan_round(
    _problem: &Problem,
    _state: &Surface,
    _params: &GraphParams,
    _lambda: f64,
    _seed: u64,
    _round: usize,
    _steer: &Steering,
    _done: Progress,
) -> RoundPlan {
    todo!("graph search")
}
