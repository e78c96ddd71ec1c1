//! The canonical scenarios of docs/model.md section 6, built exactly as the reference builds them.

use serde::Serialize;
use serde_json::json;

use crate::model::beam::{self, Cut, Laser, Tissue};
use crate::model::problem::{heights_value, GridSpec, LaserSpec, PowerLevels, ProblemSpec};
use crate::model::{Grid, Surface};

/// A named scenario as listed by `scenario --list` and `GET /v1/scenarios`.
#[derive(Debug, Clone, Serialize)]
pub struct ScenarioInfo {
    pub name: &'static str,
    pub dims: u8,
    pub points: usize,
    pub description: &'static str,
}

pub const SCENARIOS: [ScenarioInfo; 4] = [
    ScenarioInfo {
        name: "square-well",
        dims: 2,
        points: 100,
        description: "2-D well 2 mm deep for |x| <= 3 mm; floor 0.05|x| + 0.2 mm below it",
    },
    ScenarioInfo {
        name: "sawtooth",
        dims: 2,
        points: 100,
        description: "2-D sawtooth from 1 to 2.5 mm deep, period 2 mm, for |x| <= 3 mm",
    },
    ScenarioInfo {
        name: "two-cut",
        dims: 2,
        points: 100,
        description: "2-D crater of two cuts (x=-1, vertical, 10 W; x=1, 0.3491 rad, 10 W)",
    },
    ScenarioInfo {
        name: "tumor-3d",
        dims: 3,
        points: 10_000,
        description: "3-D amorphous tumour (3 lobes, 1848 mm^3) beside a quarter-torus blood vessel, 100 x 100 grid",
    },
];

/// numpy's linspace: start + i * step, the last value exactly `stop`.
pub fn linspace(start: f64, stop: f64, n: usize) -> Vec<f64> {
    let step = (stop - start) / (n - 1) as f64;
    let mut v: Vec<f64> = (0..n).map(|i| start + i as f64 * step).collect();
    v[n - 1] = stop;
    v
}

const CONSTRAINT_A: f64 = 0.05;
const CONSTRAINT_B: f64 = 0.2;
const TUMOUR_MARGIN: f64 = 0.5;
/// (x0, y0, sx, sy, amplitude), mm; depth = max(0, sum - 1).
const LOBES: [(f64, f64, f64, f64, f64); 3] = [
    (-2.0, 1.0, 6.5, 4.8, 8.5),
    (4.0, -3.0, 3.5, 5.0, 6.0),
    (-5.0, -5.0, 3.0, 3.0, 4.0),
];
/// The two cuts whose crater is the two-cut objective.
pub const TWO_CUT_INPUTS: [Cut; 2] = [
    Cut {
        x: -1.0,
        y: 0.0,
        theta_x: 0.0,
        theta_y: 0.0,
        power: 10.0,
    },
    Cut {
        x: 1.0,
        y: 0.0,
        theta_x: 0.3491,
        theta_y: 0.0,
        power: 10.0,
    },
];

fn canonical_laser() -> LaserSpec {
    LaserSpec {
        w: Some(beam::DEFAULT_W),
        dt: Some(beam::DEFAULT_DT),
        max_power: Some(beam::DEFAULT_MAX_POWER),
        order: Some(1.0),
        power_levels: Some(PowerLevels::Count(beam::DEFAULT_POWER_LEVELS)),
        max_angle: Some(beam::DEFAULT_MAX_ANGLE),
    }
}

fn canonical_resolved_laser() -> Laser {
    Laser {
        w: beam::DEFAULT_W,
        dt: beam::DEFAULT_DT,
        max_power: beam::DEFAULT_MAX_POWER,
        order: 1.0,
        power_levels: vec![],
        max_angle: beam::DEFAULT_MAX_ANGLE,
    }
}

fn objective_2d(name: &str, xs: &[f64]) -> Option<Vec<f64>> {
    match name {
        "square-well" => Some(
            xs.iter()
                .map(|&x| if x.abs() <= 3.0 { -2.0 } else { 0.0 })
                .collect(),
        ),
        "sawtooth" => Some(
            xs.iter()
                .map(|&x| {
                    if x.abs() <= 3.0 {
                        -1.0 - 1.5 * ((x + 3.0).rem_euclid(2.0) / 2.0)
                    } else {
                        0.0
                    }
                })
                .collect(),
        ),
        "two-cut" => {
            let grid = Grid {
                x: xs.to_vec(),
                y: None,
            };
            let mut s = Surface::from_grid(&grid, &vec![0.0; xs.len()]);
            s.apply_all(
                &TWO_CUT_INPUTS,
                &Tissue::default(),
                &canonical_resolved_laser(),
            );
            // The crater's height as a function of x, resampled on the grid.
            let mut pts: Vec<(f64, f64)> = s.points.iter().map(|p| (p.x, p.z)).collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            let (px, pz): (Vec<f64>, Vec<f64>) = pts.into_iter().unzip();
            Some(
                xs.iter()
                    .map(|&x| crate::model::grid::interp1(&px, &pz, x))
                    .collect(),
            )
        }
        _ => None,
    }
}

fn tumour_depth(x: f64, y: f64) -> f64 {
    let s: f64 = LOBES
        .iter()
        .map(|&(x0, y0, sx, sy, a)| {
            a * (-(((x - x0) / sx).powi(2) + ((y - y0) / sy).powi(2)) / 2.0).exp()
        })
        .sum();
    (s - 1.0).max(0.0)
}

/// Top of the quarter-torus vessel at (x, y), or None where the vessel is not below.
fn vessel_top(x: f64, y: f64) -> Option<f64> {
    let (cx, cy, cz, major, minor) = (-2.0, 8.0, -9.0, 12.0, 2.0);
    let (dx, dy) = (x - cx, y - cy);
    let rho = dx.hypot(dy);
    let ang = dy.atan2(dx);
    let inside =
        (-std::f64::consts::FRAC_PI_2..=0.0).contains(&ang) && (rho - major).abs() <= minor;
    inside.then(|| cz + (minor * minor - (rho - major).powi(2)).max(0.0).sqrt())
}

/// The problem of a canonical scenario, or None for an unknown name.
pub fn problem(name: &str) -> Option<ProblemSpec> {
    let tissue = Tissue::default();
    if name == "tumor-3d" {
        let xs = linspace(-24.75, 24.75, 100);
        let ys = xs.clone();
        let grid = Grid {
            x: xs.clone(),
            y: Some(ys.clone()),
        };
        let mut zd = Vec::with_capacity(grid.len());
        let mut zc = Vec::with_capacity(grid.len());
        for &y in &ys {
            for &x in &xs {
                let d = -tumour_depth(x, y);
                zd.push(d);
                let floor = d - TUMOUR_MARGIN;
                zc.push(vessel_top(x, y).map_or(floor, |v| floor.max(v)));
            }
        }
        return Some(ProblemSpec {
            grid: GridSpec { x: xs, y: Some(ys) },
            initial: None,
            objective: heights_value(&grid, &zd),
            constraint: Some(heights_value(&grid, &zc)),
            tissue,
            laser: canonical_laser(),
            frame: None,
            source: None,
        });
    }
    let xs = linspace(-5.0, 5.0, 100);
    let zd = objective_2d(name, &xs)?;
    let zc: Vec<f64> = zd
        .iter()
        .zip(&xs)
        .map(|(d, x)| d - CONSTRAINT_A * x.abs() - CONSTRAINT_B)
        .collect();
    Some(ProblemSpec {
        grid: GridSpec { x: xs, y: None },
        initial: None,
        objective: json!(zd),
        constraint: Some(json!(zc)),
        tissue,
        laser: canonical_laser(),
        frame: None,
        source: None,
    })
}

pub fn names() -> impl Iterator<Item = &'static str> {
    SCENARIOS.iter().map(|s| s.name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_scenario_validates() {
        for name in names() {
            let p = problem(name).unwrap().validate().unwrap();
            assert_eq!(
                p.len(),
                SCENARIOS.iter().find(|s| s.name == name).unwrap().points
            );
        }
        assert!(problem("nope").is_none());
    }
}
