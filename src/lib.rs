//! Planning service for robotic laser surgery.
//!
//! Layers, each knowing only the ones above it in this list:
//! - [`model`]: geometry, beam and tissue; the point-ablation model (SPEC.md 1-3)
//! - [`metrics`], [`scenario`]: plan quality (SPEC.md 4) and the canonical problems (SPEC.md 6)
//! - [`planner`]: nonlinear optimisation and graph search (SPEC.md 5.1-5.2)
//! - [`control`]: receding horizon, plant simulator, feedback sessions (SPEC.md 5.3)
//! - [`imaging`]: label volumes (NIfTI, RTSTRUCT) to problems, results back to NIfTI (SPEC.md 7)
//! - [`service`]: the HTTP API over all of it

pub mod control;
pub mod imaging;
pub mod job;
pub mod metrics;
pub mod model;
pub mod planner;
pub mod report;
pub mod scenario;
pub mod service;
