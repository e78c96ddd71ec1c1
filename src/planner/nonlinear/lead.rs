//! The round's cuts as they leave the planner: the lead cut (the one feedback executes
//! before re-planning) chosen so that it alone is safe for the lead box, the order, and
//! the final check on the forward model.

use super::bisect;
use super::params::Settings;
use super::setup::Setup;
use super::solve::{solve_from, Shared};
use crate::model::kernel::power_for_depth;
use crate::model::{Cut, Problem, Surface, Tissue};

/// A location's safe power sits this far (relative) below the closed form's bound.
const SAFE_POWER_MARGIN: f64 = 1e-9;
/// A lowered lead cut must stay this far (relative) above the threshold to count as a cut.
const THRESHOLD_MARGIN: f64 = 1e-9;
/// Halvings when lowering a lead cut until it is safe alone.
const LEAD_BISECTIONS: usize = 50;
/// Halvings of the scale when the forward model disagrees with the planner's.
const BACKOFF_BISECTIONS: usize = 40;

/// The cut at variable `k` with power `power`.
fn cut_of(s: &Setup, k: usize, power: f64) -> Cut {
    let (x, y) = s.xy[s.loc[k]];
    Cut::vertical(x, y, power)
}

/// The variables that are cuts, in descending power (ties by index).
fn descending(s: &Setup, e: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..s.nvar()).filter(|&k| s.is_cut(e[k])).collect();
    order.sort_by(|&a, &b| e[b].total_cmp(&e[a]).then(a.cmp(&b)));
    order
}

/// Chooses the lead cut for the box of uncertainty u: every cut fired alone on the state
/// must respect the floor for the box's low corner.
pub(super) struct Lead<'a> {
    problem: &'a Problem,
    state: &'a Surface,
    s: &'a Setup,
    /// The box's low corner, the tissue that cuts deepest.
    tissue: Tissue,
    /// Largest power each location may fire alone under the box.
    e_safe: Vec<f64>,
}

impl<'a> Lead<'a> {
    pub fn new(problem: &'a Problem, state: &'a Surface, s: &'a Setup, u: f64) -> Self {
        let tissue = problem.lead_tissue(u);
        // Every pair's worst-case depth within the room its point has above the true floor
        // (closed form; the forward model confirms the choice).
        let room: Vec<f64> = state
            .points
            .iter()
            .map(|q| problem.room_above_floor(q, 0.0).max(0.0))
            .collect();
        let e_safe: Vec<f64> = (0..s.nvar())
            .map(|k| {
                (s.col_ptr[k]..s.col_ptr[k + 1])
                    .map(|p| {
                        let (j, g) = (s.col_pt[p] as usize, s.col_g[p]);
                        power_for_depth(&tissue, s.dt, g, room[j])
                    })
                    .fold(f64::INFINITY, f64::min)
                    * (1.0 - SAFE_POWER_MARGIN)
            })
            .collect();
        Lead {
            problem,
            state,
            s,
            tissue,
            e_safe,
        }
    }

    /// Whether the cut at `k` with `power`, fired alone on the state, is safe for the box.
    fn alone_safe(&self, k: usize, power: f64) -> bool {
        let mut next = self.state.clone();
        next.apply(&cut_of(self.s, k, power), &self.tissue, &self.problem.laser);
        safe(self.problem, self.state, &next)
    }

    fn qualifies(&self, e: &[f64], k: usize) -> bool {
        e[k] <= self.e_safe[k] && self.alone_safe(k, e[k])
    }

    /// The lead cut: the biggest cut that qualifies as it is. When none does, the biggest
    /// one that can stay a cut is lowered until it is safe alone and the others are
    /// re-optimised around it (one more warm-started run, which updates `e`). (Lowering
    /// the one that needs the least lowering instead measured no better.) None when no cut
    /// can be made safe alone.
    pub fn choose(&self, e: &mut Vec<f64>, cfg: &Settings, shared: &Shared) -> Option<usize> {
        let s = self.s;
        let order = descending(s, e);
        let lead = order.iter().copied().find(|&k| self.qualifies(e, k));
        if lead.is_some() {
            return lead;
        }
        let threshold = s.threshold() * (1.0 + THRESHOLD_MARGIN);
        let k0 = order
            .iter()
            .copied()
            .find(|&k| self.e_safe[k] > threshold)?;
        let power = self.lowered(k0);
        if !(power > threshold && self.alone_safe(k0, power)) {
            return None;
        }
        let mut capped = s.clone();
        capped.ub[k0] = power;
        let mut e0 = e.clone();
        e0[k0] = power;
        *e = solve_from(&capped, e0, cfg.max_iter, cfg.tol, shared).0;
        if s.is_cut(e[k0]) {
            Some(k0)
        } else {
            descending(s, e).into_iter().find(|&k| self.qualifies(e, k))
        }
    }

    /// The power of `k0`'s cut lowered from its safe bound until it is safe alone.
    fn lowered(&self, k0: usize) -> f64 {
        let power = self.e_safe[k0];
        if self.alone_safe(k0, power) {
            return power;
        }
        bisect(self.s.threshold(), power, LEAD_BISECTIONS, |mid| {
            self.alone_safe(k0, mid)
        })
        .0
    }
}

/// The execution order: descending power, the lead cut (if any) first.
pub(super) fn order(s: &Setup, e: &[f64], lead: Option<usize>) -> Vec<usize> {
    let mut order = descending(s, e);
    if let Some(k) = lead {
        if let Some(i) = order.iter().position(|&q| q == k) {
            order.remove(i);
            order.insert(0, k);
        }
    }
    order
}

/// The cuts in `order` as the forward model accepts them: safe on the nominal tissue and,
/// with a robust box `u`, on its worst corner. Should the forward model disagree with the
/// planner's (it should not), every power is scaled down until it agrees; scaling keeps
/// the lead cut safe alone (depth is monotone in power). None if even that fails.
pub(super) fn safe_cuts(
    problem: &Problem,
    state: &Surface,
    s: &Setup,
    e: &[f64],
    order: &[usize],
    u: f64,
) -> Option<Vec<Cut>> {
    let cuts_at = |scale: f64| -> Vec<Cut> {
        order
            .iter()
            .map(|&k| cut_of(s, k, e[k] * scale))
            .filter(|c| s.is_cut(c.power))
            .collect()
    };
    let worst = problem.lead_tissue(u);
    let passes = |cuts: &[Cut]| {
        safe(
            problem,
            state,
            &simulate(problem, state, cuts, &problem.tissue),
        ) && (u == 0.0 || safe(problem, state, &simulate(problem, state, cuts, &worst)))
    };
    let cuts = cuts_at(1.0);
    if passes(&cuts) {
        return Some(cuts);
    }
    let (lo, _) = bisect(0.0, 1.0, BACKOFF_BISECTIONS, |mid| passes(&cuts_at(mid)));
    let cuts = cuts_at(lo);
    passes(&cuts).then_some(cuts)
}

/// The state after `cuts` on `tissue`.
pub(super) fn simulate(
    problem: &Problem,
    state: &Surface,
    cuts: &[Cut],
    tissue: &Tissue,
) -> Surface {
    let mut next = state.clone();
    next.apply_all(cuts, tissue, &problem.laser);
    next
}

/// No point that respected the floor violates it, and no point that already violated it
/// moved deeper.
fn safe(problem: &Problem, before: &Surface, after: &Surface) -> bool {
    before.points.iter().zip(&after.points).all(|(b, a)| {
        if problem.violates(b.x, b.y, b.z) {
            a.z >= b.z
        } else {
            !problem.violates(a.x, a.y, a.z)
        }
    })
}
