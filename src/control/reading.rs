//! How the feedback controller reads a height map into its belief (docs/model.md, "The
//! sensor"). A height map is the visible top of the surface, not the Lagrangian points:
//! after angled cuts a point sits where the model moved it, which need not be over its grid
//! node, and a point that a cut pushed under the surface is not seen at all.
//!
//! So the belief is first predicted through the executed cuts (the model says where each
//! point went), then each point that lies on the predicted visible surface is fused with
//! the measured height at its own (x, y); a point under it keeps the model's position (it
//! still counts for safety), only never above what the sensor saw there; a missing height
//! tells nothing. The tissue estimator learns from the same seen points.
//!
//! The model check reads the same map: at each node, the measured height against the
//! visible top the prediction (before the measurement) puts there, normalised by the sd the
//! controller expects of the point that started on that node. The outlier gate refuses
//! isolated spikes of those node innovations, and a refused height counts as not seen.

use super::belief::Belief;
use super::identify::{Estimator, MIN_NOISE_SD};
use super::model_check::{self, Innovations};
use super::sensor::{Envelope, VISIBLE_TOL};
use super::ValidJob;
use crate::model::grid::{Field, Grid};
use crate::model::{Cut, Laser, Surface};

/// The belief after the executed `cuts` and the heights `z` measured on the problem's grid
/// (row-major; None: not seen), and the innovations the model check records.
pub fn read_heights(
    job: &ValidJob,
    before: &Belief,
    cuts: &[Cut],
    z: &[Option<f64>],
    fired_on: impl Fn(&Estimator, &Belief) -> (Surface, f64),
) -> (Belief, Innovations) {
    let p = &job.problem;
    let laser = &p.laser;
    let (prior, inn, z) = check_heights(job, before, cuts, z);
    let z = &z[..];
    let mut out = match &before.estimator {
        None => prior,
        Some(est) => {
            let mut est = est.clone();
            // Where the current estimate puts the points: which of them the sensor saw.
            let predicted = prior.surface();
            let seen = seen_heights(&predicted, &p.grid, z).0;
            let (on, rel) = fired_on(&est, before);
            let (b, o) = seen_subset(&on, &predicted, &seen);
            match cuts {
                [cut] => est.observe_cut(&b, &o, cut, laser, rel),
                _ => est.observe_batch(&b, &o, cuts, laser, rel),
            };
            let mut b = predict(before, cuts, &est, &est.laser(laser));
            b.estimator = Some(est);
            b
        }
    };
    let sensor = out
        .estimator
        .as_ref()
        .map_or(0.0, |e| e.estimate().noise_sd);
    let seen = fuse_heights(&mut out, &p.grid, z, sensor);
    if let Some(est) = &mut out.estimator {
        // The next cut's rows difference against what was seen, else against the belief.
        let mut s = Surface::from_triples(&out.surface);
        for (q, m) in s.points.iter_mut().zip(&seen) {
            if let Some(m) = m {
                q.z = *m;
            }
        }
        est.remember(&s);
    }
    out.sensed = true;
    (out, inn)
}

/// The prediction through `cuts` before the measurement (with the estimate and the crater
/// shape in use, or the nominal model), the model check's innovations of the heights `z`
/// against its visible top, and the heights with the gate's refusals taken out.
fn check_heights(
    job: &ValidJob,
    before: &Belief,
    cuts: &[Cut],
    z: &[Option<f64>],
) -> (Belief, Innovations, Vec<Option<f64>>) {
    let p = &job.problem;
    let (prior, est, shaped, sensor) = match &before.estimator {
        None => {
            let mut b = before.clone();
            let mut s = b.surface();
            s.apply_all(cuts, &p.tissue, &p.laser);
            b.surface = s.to_triples();
            let sensor = job.plant.as_ref().map_or(0.0, |pl| pl.noise_std);
            (b, None, p.laser.clone(), sensor.max(MIN_NOISE_SD))
        }
        Some(e) => {
            let shaped = e.laser(&p.laser);
            let b = predict(before, cuts, e, &shaped);
            (b, Some(e), shaped, e.estimate().noise_sd)
        }
    };
    let (sd, reached) = model_check::expected(before, &prior, cuts, est, p.tissue, &shaped, sensor);
    let top = Envelope::new(&prior.surface(), &p.grid).on_grid(&p.grid);
    let r: Vec<f64> = top
        .iter()
        .zip(z)
        .map(|(t, m)| match (t, m) {
            (Some(t), Some(m)) => m - t,
            _ => f64::NAN,
        })
        .collect();
    // As for points: without identification the check only reports (nothing is refused).
    let gated = match est {
        Some(_) => model_check::gate_residuals(&r, &sd),
        None => vec![false; r.len()],
    };
    let inn = model_check::innovations_of(&r, &sd, &reached, &gated);
    let z = z
        .iter()
        .zip(&gated)
        .map(|(m, g)| if *g { None } else { *m })
        .collect();
    (prior, inn, z)
}

fn predict(before: &Belief, cuts: &[Cut], est: &Estimator, laser: &Laser) -> Belief {
    match cuts {
        [cut] => before.predict(cut, est, laser),
        _ => before.predict_batch(cuts, est, laser),
    }
}

/// Whether (x, y) lies on the grid's footprint (the sensor's field of view).
fn in_view(grid: &Grid, x: f64, y: f64) -> bool {
    let inside = |a: &[f64], v: f64| {
        a.first().is_some_and(|&lo| v >= lo) && a.last().is_some_and(|&hi| v <= hi)
    };
    inside(&grid.x, x) && grid.y.as_ref().is_none_or(|ys| inside(ys, y))
}

/// What the heights `z` say of each point of `s` (the predicted surface): the measured
/// height at a point on the visible surface, in view, where the heights around it were all
/// seen; None elsewhere. And, for a point under the visible surface, the highest it can be:
/// the measured top above it.
///
/// The sensor measures the visible top at the grid's nodes, while the points sit where the
/// cuts moved them, between nodes: so the innovation (measured minus predicted top) is
/// taken at the nodes and interpolated to each point. An exact prediction gives the points
/// back exactly; a point on its node reads the height measured there.
pub fn seen_heights(
    s: &Surface,
    grid: &Grid,
    z: &[Option<f64>],
) -> (Vec<Option<f64>>, Vec<Option<f64>>) {
    let env = Envelope::new(s, grid);
    let innovation: Vec<f64> = env
        .on_grid(grid)
        .iter()
        .zip(z)
        .map(|(top, m)| match (top, m) {
            (Some(t), Some(m)) => m - t,
            _ => f64::NAN,
        })
        .collect();
    let innovation = Field::new(grid, innovation);
    let (mut seen, mut cap) = (vec![None; s.len()], vec![None; s.len()]);
    for (i, q) in s.points.iter().enumerate() {
        if !in_view(grid, q.x, q.y) {
            continue;
        }
        let d = innovation.at(q.x, q.y);
        if !d.is_finite() {
            continue;
        }
        match env.at(q.x, q.y) {
            Some(top) if top > q.z + VISIBLE_TOL => cap[i] = Some(top + d),
            _ => seen[i] = Some(q.z + d),
        }
    }
    (seen, cap)
}

/// The points of `before` and `after` where `seen` has a height (`after`'s z set to it):
/// the estimator's rows are point for point, and an unseen point gives none.
fn seen_subset(before: &Surface, after: &Surface, seen: &[Option<f64>]) -> (Surface, Surface) {
    let (mut b, mut a) = (Vec::new(), Vec::new());
    for ((p, q), m) in before.points.iter().zip(&after.points).zip(seen) {
        if let Some(m) = m {
            b.push(*p);
            a.push(nalgebra::Point3::new(q.x, q.y, *m));
        }
    }
    (Surface { points: b }, Surface { points: a })
}

/// Fuses the measured heights into the predicted belief `b` (sensor sd `sd`, 0: exact):
/// each visible point's z with the height measured at its (x, y), a variance-weighted
/// mean; a hidden point is only kept at or below what was measured above it. x and y stay
/// where the model put them. Returns the heights seen at the points (before fusion).
fn fuse_heights(b: &mut Belief, grid: &Grid, z: &[Option<f64>], sd: f64) -> Vec<Option<f64>> {
    let s = b.surface();
    let (seen, cap) = seen_heights(&s, grid, z);
    let r = sd * sd;
    if r > 0.0 {
        b.sized();
    }
    for (i, q) in s.points.iter().enumerate() {
        if let Some(top) = cap[i] {
            b.surface[i][2] = q.z.min(top);
        }
        let Some(m) = seen[i] else { continue };
        if r <= 0.0 {
            b.surface[i][2] = m;
            if let Some(v) = b.var.get_mut(i) {
                *v = 0.0;
            }
            if let Some(v) = b.bias.get_mut(i) {
                *v = 0.0;
            }
            continue;
        }
        let v = b.var_at(i);
        b.surface[i][2] = (q.z * r + m * v) / (v + r);
        b.var[i] = v * r / (v + r);
        b.bias[i] = b.bias_at(i) * r / (v + r);
    }
    seen
}

#[cfg(test)]
#[path = "reading/tests.rs"]
mod tests;
