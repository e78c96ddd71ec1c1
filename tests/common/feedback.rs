//! Helpers of the feedback tests (tests/adaptive.rs, tests/feedback_3d.rs): a job from JSON
//! and the floor check every executed cut must pass. Included with
//! `#[path = "common/feedback.rs"] mod fbtest;`.
#![allow(dead_code)]

use ablation_planner::control::PlanJob;
use ablation_planner::model::problem::from_value;
use ablation_planner::model::{Problem, Surface};
use serde_json::Value;

/// The job `v` describes; panics (the test's fault) where it is not one.
pub fn job(v: Value) -> PlanJob {
    from_value(v).expect("valid job")
}

/// Points of `after` below the floor that were not below it in `before`: what a cut safe
/// for a tissue must leave at 0 when fired with that tissue.
pub fn new_violations(p: &Problem, before: &Surface, after: &Surface) -> usize {
    before
        .points
        .iter()
        .zip(&after.points)
        .filter(|(b, a)| !p.violates(b.x, b.y, b.z) && p.violates(a.x, a.y, a.z))
        .count()
}
