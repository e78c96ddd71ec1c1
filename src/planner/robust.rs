//! Robust feed-forward (docs/model.md 5.5): an open-loop plan whose every cut keeps the
//! floor for every tissue of a box, beta and phi in [(1 - u), 1] x nominal. Depth grows as
//! beta and phi shrink, so the box's low corner is the worst case; the planners keep, beside
//! the nominal state, the *shadow*: the same points after the same cuts on the low corner,
//! and accept a cut only if the shadow still respects the floor.
//!
//! [`safe_prefix`] is the check every robust plan passes: the feed-forward loop applies it to
//! each round's plan (whatever the planner), so the guarantee holds over many rounds, and the
//! hybrid applies it to its debulk. The graph search also keeps the shadow inside its tree
//! ([`super::graph`]), so that it searches among safe cuts rather than being cut short.

use crate::model::{Cut, Problem, Surface, Tissue};

/// The longest prefix of `cuts` that, applied in order to `shadow` on the tissue `worst`,
/// moves no point that respected the floor below it, nor one that did not deeper. Returns
/// its length and the shadow after it.
pub fn safe_prefix(
    problem: &Problem,
    shadow: &Surface,
    cuts: &[Cut],
    worst: &Tissue,
) -> (usize, Surface) {
    let mut now = shadow.clone();
    for (k, c) in cuts.iter().enumerate() {
        let mut next = now.clone();
        next.apply(c, worst, &problem.laser);
        if !respects(problem, &now, &next) {
            return (k, now);
        }
        now = next;
    }
    (cuts.len(), now)
}

/// No point that respected the floor violates it, and no point that already did (a shadow
/// that started below the floor) moved deeper.
pub fn respects(problem: &Problem, before: &Surface, after: &Surface) -> bool {
    before.points.iter().zip(&after.points).all(|(b, a)| {
        if problem.violates(b.x, b.y, b.z) {
            a.z >= b.z
        } else {
            !problem.violates(a.x, a.y, a.z)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_prefix_stops_at_the_first_cut_that_breaks_the_floor_on_the_low_corner() {
        let p = crate::scenario::problem("square-well")
            .unwrap()
            .validate()
            .unwrap();
        let start = p.initial_surface();
        let worst = p.tissue.low_corner(0.2);
        // 4 W cuts at one spot: the low corner digs (4 - 1.551) / 2.396 = 1.02 mm per cut at
        // the centre, so the third passes the floor, 2.2 mm down there.
        let cuts = vec![Cut::vertical(0.0, 0.0, 4.0); 6];
        let (k, shadow) = safe_prefix(&p, &start, &cuts, &worst);
        assert_eq!(k, 2);
        assert_eq!(crate::metrics::violating_points(&p, &shadow), 0);
        let mut deeper = shadow.clone();
        deeper.apply(&cuts[k], &worst, &p.laser);
        assert!(crate::metrics::violating_points(&p, &deeper) > 0);
        assert_eq!(safe_prefix(&p, &start, &[], &worst).0, 0);
    }
}
