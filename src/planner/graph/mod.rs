//! Random-tree graph search (docs/model.md 5.2, paper Algorithm 1), built to scale to 3-D.
//!
//! The algorithm is the paper's: pick a node with weight (max C* - C*_i)^a + eps_n, a laser
//! position among its points with weight max(0, e)^2 + eps_L, a tilt uniformly in
//! [-theta_max, theta_max] (two tilts in 3-D), a power level with weight
//! exp(b (max E - |E_k - E_p|)), simulate, keep the child unless it violates the floor.
//! What makes it fast:
//! - a cut moves only the points within its finite crater radius, so a node stores just
//!   the points its cut moved (a *diff*, `tree`); a node's state is the root plus the
//!   diffs on its path, marked in a per-thread overlay (stamp array, `overlay`) when the
//!   node is expanded. The overlay copies no entry: each point's slot refers to the
//!   tree's entry with its latest position; the checkpoint a build reaches (every 8
//!   levels) is not stamped but looked up through its own index of the points it holds, and
//!   the diffs to stamp come from the node's trail (one cache line, not a walk of parent
//!   links). A node's total position weight (and the root's over the same points) is
//!   carried from its parent's into the tree, so a draw walks the overlay only up to the
//!   point it lands on;
//! - a child's cost is its parent's plus the change over the moved points (`expansion`);
//! - the candidate points of a cut come from a bucket grid of the root's points
//!   ([`crate::model::spatial`]), widened by the largest sideways drift any point has taken
//!   in this tree; in 3-D each bucket also knows the heights and drift its points have in
//!   the tree, so a bucket the tilted axis cannot come near at those heights is skipped;
//! - expansions run in batches (`search`) on the round's team (`team`): the round's thread
//!   and helpers that stay with it for the round, spinning briefly between batches rather
//!   than forking and joining on rayon per batch of a few dozen expansions; each
//!   expansion draws its node in its own task, from the tree as it stood before the
//!   batch, and expansion k of a round draws from its own ChaCha stream (seed, round, k),
//!   so the same job and seed give the same plan for any thread count. The stream is
//!   computed one 16-word block at a time (`stream`; a chunk's first blocks two at a
//!   time), the same words as rand_chacha's ChaCha8Rng, which would compute four blocks
//!   for the ~8 words an expansion reads;
//! - the hot lookups take no binary search: a guide table for the root's position draw,
//!   a guess from the even spacing of the power levels, the objective and floor inlined
//!   on a shared 2-D grid; a cut's walk skips points whose horizontal offset already puts
//!   them outside the crater, and stops at its first violating point. Before the walk the
//!   point the beam was aimed at, the one it moves deepest, gets the walk's floor test:
//!   most late cuts overcut it and are dropped without a walk, with the same outcome.
//!
//! Two small departures from the paper, both documented in the API: a cut that moves no
//! point (power at or below threshold) adds no node, and a round gives up after
//! `20 k_F` expansions if nearly every child violates the constraint.

#[doc(hidden)]
pub mod bench;
mod expansion;
mod overlay;
pub mod params;
mod root;
pub mod sampling;
mod search;
mod stream;
mod team;
mod tree;

#[cfg(test)]
mod tests;

pub use params::{
    resolve_levels, Aim, Debulk, GraphParams, Settings, DEFAULT_A, DEFAULT_B, DEFAULT_EPS_L,
    DEFAULT_EPS_N, DEFAULT_K_F, DEFAULT_PSEUDO_CONSTRAINT, MAX_K_F,
};
pub use sampling::{ideal_power, node_weight, position_weight, Fenwick, PowerSampler};

use super::{Planner, Progress, RoundPlan, Steering};
use crate::model::{Problem, Surface};

/// The graph search as a planner: the request's parameters with the overcut weight and the
/// lead box decided ([`crate::planner::policy`]). `params.lead_robust` and `params.debulk`
/// are the request's and are not read here; the hybrid is [`crate::planner::Hybrid`].
#[derive(Debug, Clone, PartialEq)]
pub struct GraphSearch {
    params: GraphParams,
    lambda: f64,
    lead_robust: f64,
    /// The last round's tree allocations, for the next round.
    spare: tree::SpareCell,
}

impl GraphSearch {
    pub fn new(params: GraphParams, lambda: f64, lead_robust: f64) -> Self {
        GraphSearch {
            params,
            lambda,
            lead_robust,
            spare: tree::SpareCell::default(),
        }
    }

    /// The same search with another lead box, sharing its spare allocations: the next
    /// round of either builds in what the last round of either left.
    pub fn with_lead_robust(&self, lead_robust: f64) -> Self {
        GraphSearch {
            lead_robust,
            ..self.clone()
        }
    }

    pub fn params(&self) -> &GraphParams {
        &self.params
    }

    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    pub fn lead_robust(&self) -> f64 {
        self.lead_robust
    }
}

impl Planner for GraphSearch {
    fn plan_round(
        &self,
        problem: &Problem,
        state: &Surface,
        seed: u64,
        round: usize,
        steer: &Steering,
        done_so_far: Progress,
    ) -> RoundPlan {
        // A robust round on its own starts from a state it knows exactly: the low corner's
        // state is this one.
        self.plan_round_shadowed(problem, state, state, seed, round, steer, done_so_far)
    }

    fn plan_round_shadowed(
        &self,
        problem: &Problem,
        state: &Surface,
        shadow: &Surface,
        seed: u64,
        round: usize,
        steer: &Steering,
        done_so_far: Progress,
    ) -> RoundPlan {
        let settings = self.params.settings(problem, self.lambda, self.lead_robust);
        let shadow = settings.robust_tissue.map(|_| shadow.points.as_slice());
        let start = search::Start { state, shadow };
        search::plan_round(
            problem,
            start,
            &settings,
            seed,
            round,
            steer,
            done_so_far,
            &self.spare,
        )
    }
}
