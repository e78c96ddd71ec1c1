//! The physics: grids and interpolated surfaces, the laser beam and the tissue, and the
//! Lagrangian point cloud that a cut displaces (SPEC.md sections 1-3).
//!
//! Everything here is plain synchronous Rust with no knowledge of planners or HTTP.

pub mod beam;
pub mod grid;
pub mod problem;
pub mod surface;

pub use beam::{Cut, Laser, Tissue};
pub use grid::{Field, Grid};
pub use problem::{FieldError, Problem, ProblemSpec, ValidationError};
pub use surface::Surface;
