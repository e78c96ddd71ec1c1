//! The problem format shared by the CLI and the HTTP API, and its validation.
//!
//! `ProblemSpec` is the JSON shape users send; `Problem` is the validated, resolved form the
//! physics and planners work on. Validation never panics and names every bad field.

use nalgebra::Point3;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::beam::{self, Laser, Tissue};
pub use super::frame::{Frame, FRAME_TOL};
use super::grid::{Field, Grid};
use super::heights::{check_start_above, heights};
pub use super::heights::{heights_value, parse_heights};
use super::source::ImageSource;
use super::surface::Surface;

/// Largest problem accepted: the planners hold a few copies of the state per thread.
pub const MAX_POINTS: usize = 1_000_000;
/// Largest magnitude of any length, height, or parameter accepted (mm, W, J/mm^3, ...):
/// far beyond anything physical, small enough that no product of them overflows.
pub const MAX_MAGNITUDE: f64 = 1e6;
/// A point this far below the constraint counts as violating it (docs/model.md section 4).
pub const VIOLATION_TOL: f64 = 1e-9;

/// One bad field: `field` is a JSON path such as `laser.w` or `objective[3][7]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

/// Every problem found in an input, not just the first.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", .errors.iter().map(|e| format!("{}: {}", e.field, e.message)).collect::<Vec<_>>().join("; "))]
pub struct ValidationError {
    pub errors: Vec<FieldError>,
}

impl ValidationError {
    pub fn one(field: impl Into<String>, message: impl Into<String>) -> Self {
        ValidationError {
            errors: vec![FieldError {
                field: field.into(),
                message: message.into(),
            }],
        }
    }
    /// The same errors with `prefix.` put before each field name.
    pub fn prefixed(mut self, prefix: &str) -> Self {
        for e in &mut self.errors {
            e.field = if e.field.is_empty() || e.field == "." {
                prefix.to_string()
            } else if e.field.starts_with('[') {
                format!("{prefix}{}", e.field)
            } else {
                format!("{prefix}.{}", e.field)
            };
        }
        self
    }
}

/// Deserialises `value` into `T`, naming the offending field on failure.
pub fn from_value<T: DeserializeOwned>(value: Value) -> Result<T, ValidationError> {
    serde_path_to_error::deserialize(value).map_err(named)
}

/// The error of a failed parse under the field it is about: the path serde reached, and for
/// a missing member that member (`problem.tissue`, not `problem`). An empty field is the
/// whole input (not an object, say).
fn named<E: std::fmt::Display>(e: serde_path_to_error::Error<E>) -> ValidationError {
    let path = e.path().to_string();
    let path = if path == "." { String::new() } else { path };
    let msg = e.into_inner().to_string();
    let missing = msg
        .strip_prefix("missing field `")
        .and_then(|r| r.split('`').next());
    let field = match missing {
        Some(m) if path.is_empty() => m.to_string(),
        Some(m) => format!("{path}.{m}"),
        None => path,
    };
    ValidationError::one(field, msg)
}

/// Parses JSON text into `T`, naming the offending field on failure.
pub fn from_json_str<T: DeserializeOwned>(text: &str) -> Result<T, ValidationError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let v: T = serde_path_to_error::deserialize(&mut de).map_err(named)?;
    de.end()
        .map_err(|e| ValidationError::one("", e.to_string()))?;
    Ok(v)
}

/// The grid as sent: `y` absent means a 2-D problem.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    pub x: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<Vec<f64>>,
}

/// Power levels: a count (evenly from phi/dt to max_power) or an explicit list in W.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PowerLevels {
    Count(usize),
    List(Vec<f64>),
}

impl PowerLevels {
    /// Records what is wrong with these levels under `field` (a count of 1..=10000, or a
    /// list of 1..=10000 powers in (0, max_power]).
    pub fn check(&self, field: &str, max_power: f64, push: &mut impl FnMut(&str, String)) {
        match self {
            PowerLevels::Count(c) => {
                if !(1..=10_000).contains(c) {
                    push(field, format!("count must be 1..=10000, got {c}"));
                }
            }
            PowerLevels::List(v) => {
                if v.is_empty() || v.len() > 10_000 {
                    push(field, "list must hold 1..=10000 powers".into());
                }
                for (i, p) in v.iter().enumerate() {
                    if !p.is_finite() || *p <= 0.0 || *p > max_power {
                        push(
                            &format!("{field}[{i}]"),
                            format!("must be > 0 and <= max_power ({max_power}), got {p}"),
                        );
                    }
                }
            }
        }
    }

    /// The levels in W, ascending: a count spreads evenly from phi/dt to max_power.
    pub fn resolve(&self, phi: f64, dt: f64, max_power: f64) -> Vec<f64> {
        match self {
            PowerLevels::Count(c) => Laser::default_levels(phi, dt, max_power, *c),
            PowerLevels::List(v) => {
                let mut v = v.clone();
                v.sort_by(f64::total_cmp);
                v.dedup();
                v
            }
        }
    }
}

/// Laser fields as sent; each missing one takes the docs/model.md default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LaserSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub w: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dt: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_power: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub order: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub power_levels: Option<PowerLevels>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_angle: Option<f64>,
}

/// The problem as users send it. Height arrays are 1-D in 2-D and rows `z[iy][ix]` in 3-D;
/// they are kept as JSON values here so that validation can name the exact bad element.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProblemSpec {
    pub grid: GridSpec,
    /// Defaults to a flat surface at z = 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<Value>,
    pub objective: Value,
    /// The floor never to cut below (nerve, vessel). Absent means no floor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub constraint: Option<Value>,
    pub tissue: Tissue,
    #[serde(default)]
    pub laser: LaserSpec,
    /// Where the problem sits in the patient (imaging import writes it, export reads it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<Frame>,
    /// What the import read about the source image, for the DICOM exports (the physics
    /// never reads it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<Box<ImageSource>>,
}

/// A validated problem: every array matches the grid, every number is finite and in range.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub grid: Grid,
    /// Initial heights, row-major.
    pub initial: Vec<f64>,
    pub objective: Field,
    pub constraint: Option<Field>,
    pub tissue: Tissue,
    pub laser: Laser,
    /// Cell size (length in 2-D, area in 3-D) of each point, for volumes.
    pub cells: Vec<f64>,
    /// Where the problem sits in the patient, when it came from images.
    pub frame: Option<Frame>,
    /// The lead box's deepest tissue when the caller knows the box itself (feedback that
    /// identifies: the credible box's low corner, beta and phi each at their own low edge);
    /// else the lead box is (1 - lead_robust) of `tissue`, which for a box narrow in phi
    /// but wide in beta is far deeper in phi than the box.
    pub lead_corner: Option<Tissue>,
}

impl Problem {
    /// The deepest tissue the planner's lead cut must keep the floor for, with the lead box
    /// `u` (> 0) of the request.
    pub fn lead_tissue(&self, u: f64) -> Tissue {
        self.lead_corner
            .unwrap_or_else(|| self.tissue.low_corner(u))
    }

    pub fn is_3d(&self) -> bool {
        self.grid.is_3d()
    }
    pub fn len(&self) -> usize {
        self.grid.len()
    }
    pub fn is_empty(&self) -> bool {
        self.grid.is_empty()
    }
    pub fn initial_surface(&self) -> Surface {
        Surface::from_grid(&self.grid, &self.initial)
    }
    /// Objective height z_d at (x, y).
    #[inline]
    pub fn zd(&self, x: f64, y: f64) -> f64 {
        self.objective.at(x, y)
    }
    /// Constraint height z_c at (x, y); -infinity where the problem has no floor.
    #[inline]
    pub fn zc(&self, x: f64, y: f64) -> f64 {
        self.constraint
            .as_ref()
            .map_or(f64::NEG_INFINITY, |c| c.at(x, y))
    }
    /// Whether a point at (x, y, z) has cut into the constraint.
    #[inline]
    pub fn violates(&self, x: f64, y: f64, z: f64) -> bool {
        match &self.constraint {
            None => false,
            Some(c) => z < c.at(x, y) - VIOLATION_TOL,
        }
    }

    /// The planning floor at (x, y) for the pseudo-constraint `f` (docs/model.md 5.4): the
    /// constraint raised the fraction f of the way towards the objective,
    /// z_c + f (max(z_d, z_c) - z_c). Without a constraint there is no floor (-infinity),
    /// except at f >= 1, which means "never below the objective", floor or no floor.
    pub fn planning_floor(&self, x: f64, y: f64, f: f64) -> f64 {
        Problem::floor_between(self.zc(x, y), self.zd(x, y), f)
    }

    /// [`Problem::planning_floor`] from z_c and z_d already looked up at one (x, y).
    #[inline]
    pub fn floor_between(zc: f64, zd: f64, f: f64) -> f64 {
        if zc.is_finite() {
            zc + f * (zd.max(zc) - zc)
        } else if f >= 1.0 {
            zd
        } else {
            f64::NEG_INFINITY
        }
    }

    /// The depth a point at `p` may still lose before it reaches the planning floor for
    /// `f`: z - floor (negative below the floor); 0 where the point already violates the
    /// constraint (it may not move deeper); infinite where there is no floor.
    pub fn room_above_floor(&self, p: &Point3<f64>, f: f64) -> f64 {
        let floor = self.planning_floor(p.x, p.y, f);
        if floor == f64::NEG_INFINITY {
            f64::INFINITY
        } else if self.violates(p.x, p.y, p.z) {
            0.0
        } else {
            p.z - floor
        }
    }
}

/// Heights read from a problem, row-major; empty where they could not be read.
struct Heights {
    objective: Vec<f64>,
    initial: Vec<f64>,
    constraint: Option<Vec<f64>>,
}

impl ProblemSpec {
    /// Validates and resolves defaults. Collects every error it can find.
    pub fn validate(&self) -> Result<Problem, ValidationError> {
        let mut errs = Vec::new();
        let mut push = |f: &str, m: String| {
            errs.push(FieldError {
                field: f.into(),
                message: m,
            })
        };
        self.check_grid(&mut push);
        self.check_tissue(&mut push);
        let laser = self.laser.check(&mut push);
        if let Some(f) = &self.frame {
            f.check("frame", &mut push);
        }
        if let Some(s) = &self.source {
            s.check("source", &mut push);
        }
        // Height arrays: only checked against the grid when the grid itself is sound.
        let grid_ok = errs.is_empty() || errs.iter().all(|e| !e.field.starts_with("grid"));
        let heights = if grid_ok {
            self.read_heights(&mut errs)
        } else {
            Heights {
                objective: Vec::new(),
                initial: Vec::new(),
                constraint: None,
            }
        };
        if !errs.is_empty() {
            return Err(ValidationError { errors: errs });
        }

        let grid = Grid {
            x: self.grid.x.clone(),
            y: self.grid.y.clone(),
        };
        let cells = grid.cell_sizes();
        Ok(Problem {
            objective: Field::new(&grid, heights.objective),
            constraint: heights.constraint.map(|c| Field::new(&grid, c)),
            initial: heights.initial,
            tissue: self.tissue,
            laser: laser.resolve(self.tissue.phi),
            cells,
            grid,
            frame: self.frame,
            lead_corner: None,
        })
    }

    fn check_grid(&self, push: &mut impl FnMut(&str, String)) {
        check_axis(&self.grid.x, "grid.x", push);
        if let Some(y) = &self.grid.y {
            check_axis(y, "grid.y", push);
        }
        let nx = self.grid.x.len();
        let ny = self.grid.y.as_ref().map_or(1, |y| y.len());
        if nx.saturating_mul(ny) > MAX_POINTS {
            push(
                "grid",
                format!(
                    "{nx} x {ny} = {} points, more than the {MAX_POINTS} allowed",
                    nx * ny
                ),
            );
        }
    }

    fn check_tissue(&self, push: &mut impl FnMut(&str, String)) {
        let t = &self.tissue;
        positive(t.beta, "tissue.beta", push);
        if !t.phi.is_finite() || t.phi < 0.0 || t.phi > MAX_MAGNITUDE {
            push(
                "tissue.phi",
                format!(
                    "must be a finite number in [0, {MAX_MAGNITUDE:e}], got {}",
                    t.phi
                ),
            );
        }
    }

    /// Reads the height arrays against a sound grid, and checks that the start does not
    /// already lie below the constraint.
    fn read_heights(&self, errs: &mut Vec<FieldError>) -> Heights {
        let nx = self.grid.x.len();
        let ny = self.grid.y.as_ref().map_or(1, |y| y.len());
        let is3 = self.grid.y.is_some();
        let objective = heights(&self.objective, "objective", nx, ny, is3, errs);
        let initial = match &self.initial {
            None => vec![0.0; nx * ny],
            Some(v) => heights(v, "initial", nx, ny, is3, errs),
        };
        let constraint = self
            .constraint
            .as_ref()
            .map(|v| heights(v, "constraint", nx, ny, is3, errs));
        if let Some(c) = &constraint {
            if c.len() == nx * ny && initial.len() == nx * ny {
                check_start_above(c, &initial, nx, is3, errs);
            }
        }
        Heights {
            objective,
            initial,
            constraint,
        }
    }
}

/// The laser's fields with their defaults, checked but not yet resolved.
struct LaserFields {
    w: f64,
    dt: f64,
    max_power: f64,
    order: f64,
    max_angle: f64,
    levels: PowerLevels,
}

impl LaserFields {
    fn resolve(self, phi: f64) -> Laser {
        Laser {
            w: self.w,
            dt: self.dt,
            max_power: self.max_power,
            order: self.order,
            power_levels: self.levels.resolve(phi, self.dt, self.max_power),
            max_angle: self.max_angle,
        }
    }
}

impl LaserSpec {
    /// The fields with docs/model.md defaults, each bad one recorded.
    fn check(&self, push: &mut impl FnMut(&str, String)) -> LaserFields {
        let w = self.w.unwrap_or(beam::DEFAULT_W);
        let dt = self.dt.unwrap_or(beam::DEFAULT_DT);
        let max_power = self.max_power.unwrap_or(beam::DEFAULT_MAX_POWER);
        let order = self.order.unwrap_or(1.0);
        let max_angle = self.max_angle.unwrap_or(beam::DEFAULT_MAX_ANGLE);
        positive(w, "laser.w", push);
        positive(dt, "laser.dt", push);
        positive(max_power, "laser.max_power", push);
        if !order.is_finite() || !(1.0..=100.0).contains(&order) {
            push(
                "laser.order",
                format!("must be a finite number in [1, 100], got {order}"),
            );
        }
        if !max_angle.is_finite() || !(0.0..=1.4).contains(&max_angle) {
            push(
                "laser.max_angle",
                format!("must lie in [0, 1.4] rad, got {max_angle}"),
            );
        }
        let levels = self
            .power_levels
            .clone()
            .unwrap_or(PowerLevels::Count(beam::DEFAULT_POWER_LEVELS));
        levels.check("laser.power_levels", max_power, push);
        LaserFields {
            w,
            dt,
            max_power,
            order,
            max_angle,
            levels,
        }
    }
}

fn positive(v: f64, field: &str, push: &mut impl FnMut(&str, String)) {
    if !v.is_finite() || v <= 0.0 || v > MAX_MAGNITUDE {
        push(
            field,
            format!("must be a finite number in (0, {MAX_MAGNITUDE:e}], got {v}"),
        );
    }
}

/// Records what is wrong with a grid axis under `field`: fewer than 2 points, a non-finite
/// or huge value, or not strictly increasing (the first problem only).
pub(crate) fn check_axis(a: &[f64], field: &str, push: &mut impl FnMut(&str, String)) {
    if a.len() < 2 {
        push(field, format!("needs at least 2 points, got {}", a.len()));
        return;
    }
    if let Some(i) = a
        .iter()
        .position(|v| !v.is_finite() || v.abs() > MAX_MAGNITUDE)
    {
        push(
            &format!("{field}[{i}]"),
            format!(
                "must be finite and within +-{MAX_MAGNITUDE:e}, got {}",
                a[i]
            ),
        );
        return;
    }
    if let Some(i) = (1..a.len()).find(|&i| a[i] <= a[i - 1]) {
        push(
            &format!("{field}[{i}]"),
            format!(
                "axis must be strictly increasing: {} follows {}",
                a[i],
                a[i - 1]
            ),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn base() -> Value {
        json!({"grid": {"x": [0.0, 1.0, 2.0]}, "objective": [0.0, -1.0, 0.0],
               "constraint": [-0.5, -2.0, -0.5], "tissue": {"beta": 3.0, "phi": 2.0}})
    }

    fn errors(v: Value) -> Vec<FieldError> {
        let spec: ProblemSpec = match from_value(v) {
            Ok(s) => s,
            Err(e) => return e.errors,
        };
        spec.validate().err().map(|e| e.errors).unwrap_or_default()
    }

    #[test]
    fn a_good_problem_takes_the_defaults() {
        let p = from_value::<ProblemSpec>(base())
            .unwrap()
            .validate()
            .unwrap();
        assert_eq!(p.laser.w, beam::DEFAULT_W);
        assert_eq!(p.laser.power_levels.len(), 100);
        assert_eq!(p.initial, vec![0.0; 3]);
    }

    #[test]
    fn each_rule_names_its_field() {
        type Edit = Box<dyn Fn(&mut Value)>;
        let cases: Vec<(Edit, &str)> = vec![
            (
                Box::new(|v| v["objective"] = json!([0.0, 1.0])),
                "objective",
            ),
            (
                Box::new(|v| v["grid"]["x"] = json!([0.0, 0.0, 1.0])),
                "grid.x[1]",
            ),
            (Box::new(|v| v["grid"]["x"] = json!([0.0])), "grid.x"),
            (
                Box::new(|v| v["tissue"]["beta"] = json!(0.0)),
                "tissue.beta",
            ),
            (Box::new(|v| v["tissue"]["phi"] = json!(-1.0)), "tissue.phi"),
            (Box::new(|v| v["laser"] = json!({"w": -1.0})), "laser.w"),
            (Box::new(|v| v["laser"] = json!({"dt": 0.0})), "laser.dt"),
            (
                Box::new(|v| v["laser"] = json!({"max_power": 0.0})),
                "laser.max_power",
            ),
            (
                Box::new(|v| v["laser"] = json!({"order": 0.5})),
                "laser.order",
            ),
            (
                Box::new(|v| v["constraint"] = json!([0.5, -2.0, -0.5])),
                "constraint[0]",
            ),
            (
                Box::new(|v| v["objective"] = json!([0.0, "a", 0.0])),
                "objective[1]",
            ),
            (
                Box::new(|v| v["tissue"] = json!({"beta": 1.0})),
                "tissue.phi",
            ),
        ];
        for (edit, field) in cases {
            let mut v = base();
            edit(&mut v);
            let e = errors(v);
            assert!(
                e.iter().any(|e| e.field == field),
                "expected {field}, got {e:?}"
            );
        }
    }

    #[test]
    fn the_planning_floor_rises_towards_the_objective() {
        // Objective [0, -1, 0], constraint [-0.5, -2, -0.5].
        let p = from_value::<ProblemSpec>(base())
            .unwrap()
            .validate()
            .unwrap();
        assert_eq!(p.planning_floor(1.0, 0.0, 0.0), -2.0);
        assert_eq!(p.planning_floor(1.0, 0.0, 0.5), -1.5);
        assert_eq!(p.planning_floor(1.0, 0.0, 1.0), -1.0);
        let q = Point3::new(1.0, 0.0, -0.5);
        assert_eq!(p.room_above_floor(&q, 0.0), 1.5);
        assert_eq!(p.room_above_floor(&q, 1.0), 0.5);
        let below = Point3::new(1.0, 0.0, -1.2);
        assert!((p.room_above_floor(&below, 1.0) + 0.2).abs() < 1e-12);
        let violating = Point3::new(1.0, 0.0, -2.5);
        assert_eq!(p.room_above_floor(&violating, 0.0), 0.0);
        // A floor above the objective stays where it is.
        let mut v = base();
        v["constraint"] = json!([-0.5, 0.5, -0.5]);
        v["initial"] = json!([1.0, 1.0, 1.0]);
        let high = from_value::<ProblemSpec>(v).unwrap().validate().unwrap();
        assert_eq!(high.planning_floor(1.0, 0.0, 1.0), 0.5);
    }

    #[test]
    fn without_a_constraint_only_a_full_pseudo_constraint_is_a_floor() {
        let mut v = base();
        v.as_object_mut().unwrap().remove("constraint");
        let p = from_value::<ProblemSpec>(v).unwrap().validate().unwrap();
        assert_eq!(p.planning_floor(1.0, 0.0, 0.5), f64::NEG_INFINITY);
        assert_eq!(p.planning_floor(1.0, 0.0, 1.0), -1.0);
        let q = Point3::new(1.0, 0.0, -0.5);
        assert_eq!(p.room_above_floor(&q, 0.5), f64::INFINITY);
        assert_eq!(p.room_above_floor(&q, 1.0), 0.5);
    }

    #[test]
    fn a_floor_above_the_objective_is_allowed() {
        let mut v = base();
        v["constraint"] = json!([-0.5, 0.0, -0.5]);
        assert!(errors(v).is_empty());
    }

    #[test]
    fn too_many_points_is_refused_before_reading_heights() {
        let x: Vec<f64> = (0..1001).map(|i| i as f64).collect();
        let v =
            json!({"grid": {"x": x, "y": x}, "objective": [], "tissue": {"beta": 1.0, "phi": 1.0}});
        let e = errors(v);
        assert!(
            e.iter()
                .any(|e| e.field == "grid" && e.message.contains("1000000")),
            "{e:?}"
        );
    }
}
