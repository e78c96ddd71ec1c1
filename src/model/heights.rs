//! Height arrays as users send them (1-D in 2-D, rows `z[iy][ix]` in 3-D), read into
//! row-major order with every bad element named, and written back in the same shape.

use serde_json::Value;

use super::grid::Grid;
use super::problem::{FieldError, ValidationError, MAX_MAGNITUDE, VIOLATION_TOL};

/// Records the first grid point where the constraint lies above the initial surface (and
/// how many do): the start would already violate it.
pub(super) fn check_start_above(
    c: &[f64],
    initial: &[f64],
    nx: usize,
    is3: bool,
    errs: &mut Vec<FieldError>,
) {
    let mut bad = 0usize;
    let mut first = None;
    for k in 0..c.len() {
        if c[k] > initial[k] + VIOLATION_TOL {
            bad += 1;
            first.get_or_insert(k);
        }
    }
    if let Some(k) = first {
        let at = index_name("constraint", k, nx, is3);
        errs.push(FieldError {
            field: at,
            message: format!(
                "constraint {} lies above the initial surface {} ({bad} grid point(s) do): the start would already violate it",
                c[k], initial[k]
            ),
        });
    }
}

fn index_name(name: &str, k: usize, nx: usize, is3: bool) -> String {
    if is3 {
        format!("{name}[{}][{}]", k / nx, k % nx)
    } else {
        format!("{name}[{k}]")
    }
}

/// Reads a height array of the grid's shape into row-major order, recording each problem.
pub(super) fn heights(
    v: &Value,
    name: &str,
    nx: usize,
    ny: usize,
    is3: bool,
    errs: &mut Vec<FieldError>,
) -> Vec<f64> {
    read(v, name, (nx, ny, is3), false, errs)
}

/// [`heights`], with `null` read as NaN where `nulls` allows it (a measurement's missing
/// height).
fn read(
    v: &Value,
    name: &str,
    (nx, ny, is3): (usize, usize, bool),
    nulls: bool,
    errs: &mut Vec<FieldError>,
) -> Vec<f64> {
    let mut out = Vec::with_capacity(nx * ny);
    let mut err = |f: String, m: String| {
        errs.push(FieldError {
            field: f,
            message: m,
        })
    };
    let Some(rows) = v.as_array() else {
        err(
            name.into(),
            format!(
                "must be an array of {}",
                if is3 { "rows" } else { "numbers" }
            ),
        );
        return out;
    };
    let number = |x: &Value, f: String, err: &mut dyn FnMut(String, String)| -> f64 {
        if nulls && x.is_null() {
            return f64::NAN;
        }
        match x.as_f64() {
            Some(z) if z.is_finite() && z.abs() <= MAX_MAGNITUDE => z,
            Some(z) => {
                err(
                    f,
                    format!("must be finite and within +-{MAX_MAGNITUDE:e}, got {z}"),
                );
                f64::NAN
            }
            None if nulls => {
                err(f, format!("must be a number or null (not seen), got {x}"));
                f64::NAN
            }
            None => {
                err(f, format!("must be a number, got {x}"));
                f64::NAN
            }
        }
    };
    if !is3 {
        if rows.len() != nx {
            err(
                name.into(),
                format!("has {} values but grid.x has {nx}", rows.len()),
            );
            return out;
        }
        for (i, x) in rows.iter().enumerate() {
            out.push(number(x, format!("{name}[{i}]"), &mut err));
        }
    } else {
        if rows.len() != ny {
            err(
                name.into(),
                format!("has {} rows but grid.y has {ny}", rows.len()),
            );
            return out;
        }
        for (iy, row) in rows.iter().enumerate() {
            let Some(row) = row.as_array() else {
                err(
                    format!("{name}[{iy}]"),
                    "must be an array (one row of z[iy][ix])".into(),
                );
                continue;
            };
            if row.len() != nx {
                err(
                    format!("{name}[{iy}]"),
                    format!("has {} values but grid.x has {nx}", row.len()),
                );
                continue;
            }
            for (ix, x) in row.iter().enumerate() {
                out.push(number(x, format!("{name}[{iy}][{ix}]"), &mut err));
            }
        }
    }
    if errs.iter().any(|e| e.field.starts_with(name)) {
        out.clear();
    }
    out
}

/// Height rows of a problem for JSON output: 1-D in 2-D, `z[iy][ix]` in 3-D.
pub fn heights_value(grid: &Grid, z: &[f64]) -> Value {
    if grid.is_3d() {
        Value::Array(z.chunks(grid.nx()).map(|r| serde_json::json!(r)).collect())
    } else {
        serde_json::json!(z)
    }
}

/// Reads measured heights on `grid` (a session's observation) by the rules of the problem's
/// own height arrays; in 3-D one row-major array of every point is taken as well as rows.
/// A `null` is a height the sensor did not see (None); at least one must be a number.
pub fn parse_heights(
    grid: &Grid,
    v: &Value,
    field: &str,
) -> Result<Vec<Option<f64>>, ValidationError> {
    let (nx, ny, is3) = (grid.nx(), grid.ny(), grid.is_3d());
    let flat = v
        .as_array()
        .filter(|a| is3 && !a.first().is_some_and(Value::is_array));
    let mut errors = Vec::new();
    let z = match flat {
        Some(a) if a.len() != nx * ny => {
            return Err(ValidationError::one(
                field,
                format!(
                    "has {} values but the grid has {} points (row-major)",
                    a.len(),
                    nx * ny
                ),
            ))
        }
        Some(_) => read(v, field, (nx * ny, 1, false), true, &mut errors),
        None => read(v, field, (nx, ny, is3), true, &mut errors),
    };
    if !errors.is_empty() {
        return Err(ValidationError { errors });
    }
    if z.iter().all(|h| h.is_nan()) {
        return Err(ValidationError::one(
            field,
            "every height is null: a measurement must see at least one",
        ));
    }
    Ok(z.into_iter().map(|h| (!h.is_nan()).then_some(h)).collect())
}
