//! The physics: grids and interpolated surfaces, the laser beam and the tissue, and the
//! Lagrangian point cloud that a cut displaces (docs/model.md sections 1-3).
//!
//! Everything here is plain synchronous Rust with no knowledge of planners or HTTP.
//! - [`grid`]: axes, interpolation of the objective and the constraint
//! - [`kernel`]: the beam equation g(d) and the ablation depth, written only there
//! - [`beam`]: the laser, the tissue, one cut and its kernel against many points
//! - [`surface`]: the Lagrangian points and the cut that moves them
//! - [`problem`]: the validated problem; the planning floor and the room above it (its
//!   height arrays are read in `heights`)
//! - [`spatial`]: one bucket grid for "points near this beam"

pub mod beam;
pub mod frame;
pub mod grid;
mod heights;
pub mod kernel;
pub mod problem;
pub mod source;
pub mod spatial;
pub mod surface;

pub use beam::{Cut, Laser, Tissue};
pub use grid::{Field, Grid};
pub use problem::{FieldError, Problem, ProblemSpec, ValidationError};
pub use surface::Surface;
