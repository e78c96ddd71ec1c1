//! The guard against tunnels (docs/model.md, "The sensor"): an angled beam at a wall moves
//! the wall's points along the beam, and can push them under the surface of healthy tissue
//! beside it. A height sensor never sees them there, so a controller reading heights would
//! go on cutting where its cuts show no effect. A cut that would leave a point it moves
//! under the visible surface and below the objective is weakened until it does not, or not
//! fired.

use super::sensor::Envelope;
use crate::model::{Cut, Problem, Surface, Tissue};

/// How far below the objective a hidden point may end before it counts, mm.
pub const TUNNEL_TOL: f64 = 1e-6;

/// Halvings of the power range when [`guard`] weakens a cut.
pub const TUNNEL_POWER_STEPS: usize = 8;

/// Whether `cut`, fired on `now` with `tissue`, leaves a point it moves under the visible
/// surface and below the objective.
pub fn tunnels(problem: &Problem, now: &Surface, cut: &Cut, tissue: &Tissue) -> bool {
    let mut after = now.clone();
    after.apply(cut, tissue, &problem.laser);
    digs(problem, now, &after)
}

/// Whether going from `now` to `after` (one cut's effect) leaves a point it moved under the
/// visible surface and below the objective.
pub fn digs(problem: &Problem, now: &Surface, after: &Surface) -> bool {
    let moved: Vec<usize> = (0..now.len())
        .filter(|&i| now.points[i] != after.points[i])
        .filter(|&i| {
            let a = &after.points[i];
            a.z < problem.zd(a.x, a.y) - TUNNEL_TOL
        })
        .collect();
    if moved.is_empty() {
        return false;
    }
    let env = Envelope::new(after, &problem.grid);
    moved.iter().any(|&i| env.hides(&after.points[i]))
}

/// `cut` where it digs no tunnel on `now` for `tissue` (the deepest-cutting of the box);
/// else the same cut at the highest power that digs none (bisection), or None where even a
/// cut at the tissue's threshold would.
pub fn guard(problem: &Problem, now: &Surface, cut: Cut, tissue: &Tissue) -> Option<Cut> {
    if !tunnels(problem, now, &cut, tissue) {
        return Some(cut);
    }
    let (mut lo, mut hi) = (tissue.phi / problem.laser.dt, cut.power);
    let mut best = None;
    for _ in 0..TUNNEL_POWER_STEPS {
        let mid = 0.5 * (lo + hi);
        let weaker = Cut { power: mid, ..cut };
        if tunnels(problem, now, &weaker, tissue) {
            hi = mid;
        } else {
            best = Some(weaker);
            lo = mid;
        }
    }
    best
}
