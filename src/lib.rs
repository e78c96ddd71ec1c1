//! Planning service for robotic laser surgery: plans laser-ablation sequences for tissue
//! volumes and steers them cut by cut against the measured result. The science is described
//! in `docs/model.md`.
//!
//! Layers, each knowing only the ones above it in this list:
//! - [`model`]: geometry, beam kernel, tissue, grids, the cut; the validated problem
//!   (docs/model.md 1-3)
//! - [`metrics`], [`scenario`]: plan quality (docs/model.md 4) and the canonical problems
//!   (docs/model.md 6); [`job`]: the forward-model request shared by the CLI and HTTP
//! - [`planner`]: the `Planner` trait, graph search, nonlinear optimisation, the hybrid, and
//!   the policy that decides mode defaults (docs/model.md 5.1-5.4)
//! - [`control`]: feed-forward, the one feedback step, the plant simulator, the belief and
//!   the tissue estimator (docs/model.md 5.3, 5.5)
//! - [`service`]: the HTTP service: `app` (jobs, queue, sessions; no HTTP), `http` (routes,
//!   views, problem+json), `store` (persistence behind a trait)
//! - [`imaging`]: NIfTI label maps and DICOM RT Structure Sets to problems, results back to
//!   NIfTI (docs/model.md 7)
//! - [`report`]: `reproduce` and `bench`; [`cli`]: the other subcommands' bodies
//!
//! Planners and control are plain synchronous Rust: they take a problem, a seed, a cancel
//! flag and a progress sink ([`planner::Steering`]) and return a plan.

pub mod cli;
pub mod control;
pub mod imaging;
pub mod job;
pub mod metrics;
pub mod model;
pub mod planner;
pub mod report;
pub mod scenario;
pub mod service;
