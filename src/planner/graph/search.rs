//! One round of the search: batches of expansions on the round's team (`team`) until the
//! tree holds k_F nodes, the target cost is reached, the round gives up, or the caller
//! cancels; then the path to the lowest-cost node.
//!
//! Determinism: expansion k of a round draws everything, its node first, from ChaCha
//! stream k of the round's seed; the nodes of a batch are drawn from the tree as it stood
//! before the batch, and children are inserted in expansion order. The batch size depends
//! on k_F and the dimension only. So the same job and seed give the same plan for any
//! thread count.

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::expansion::{expand, Levels};
use super::overlay::SCRATCH;
use super::params::Settings;
use super::sampling::PowerSampler;
use super::stream::{Key, Stream};
use super::team::{with_team, Team};
use super::tree::{Child, Root, Tree};
use crate::metrics;
use crate::model::{Problem, Surface};
use crate::planner::{Progress, RoundPlan, Steering};

/// A round gives up after this many expansions per node of k_F: nearly every child then
/// violates the floor, and more draws would not fill the tree.
const GIVE_UP_FACTOR: u64 = 20;
/// Expansions a team's task runs: one expansion is about a microsecond, and a smaller task
/// costs more in hand-overs than it does in work. Execution only: the plan is the same for
/// any value.
const CHUNK: usize = 8;

/// Where a round starts: the nominal state, and for a robust round the low corner's.
#[derive(Clone, Copy)]
pub(super) struct Start<'a> {
    pub state: &'a Surface,
    /// The same points after the same cuts on the robust box's low corner.
    pub shadow: Option<&'a [Point3<f64>]>,
}

/// Plans one round from `start` (Algorithm 1 until the tree holds k_F nodes or the target
/// cost is reached) and returns the path to the lowest-cost node.
pub(super) fn plan_round(
    problem: &Problem,
    start: Start,
    prm: &Settings,
    seed: u64,
    round: usize,
    steer: &Steering,
    done: Progress,
) -> RoundPlan {
    // On a pool worker: the round's thread runs as the pool's threads do (the service lowers
    // their priority), and its team's helpers, spawned from it, inherit that.
    rayon::scope(|_| {
        with_team(|team| run_round(problem, start, prm, seed, round, steer, done, team))
    })
}

/// [`plan_round`]'s body, run on a pool worker with its team.
#[allow(clippy::too_many_arguments)]
fn run_round(
    problem: &Problem,
    start: Start,
    prm: &Settings,
    seed: u64,
    round: usize,
    steer: &Steering,
    done: Progress,
    team: &Team,
) -> RoundPlan {
    let state = start.state;
    let n = state.points.len();
    let root = Root::new(problem, &state.points, prm.eps_l);
    let root_cost = root.cost(prm.lambda);
    let levels = Levels::new(problem, PowerSampler::new(prm.levels.clone(), prm.b));
    let mut tree = Tree::new(&root, root_cost, prm);

    let base = Key::of(&ChaCha8Rng::seed_from_u64(round_seed(seed, round)));
    let bsize = batch_size(prm.k_f, problem.is_3d());
    let cap = (prm.k_f as u64).saturating_mul(GIVE_UP_FACTOR);
    let mut expansions: u64 = 0;
    while tree.nodes.len() < prm.k_f
        && expansions < cap
        && tree.best_node().cost > prm.target_cost
        && !steer.cancelled()
        && n > 0
    {
        let b = bsize.min(prm.k_f - tree.nodes.len()).max(1);
        let batch = Batch {
            base: &base,
            len: b,
            first: expansions,
            shadow: start.shadow,
        };
        let children = expand_batch(team, &tree, &root, prm, &levels, &batch);
        expansions += b as u64;
        tree.insert(&root, prm, children);
        (steer.progress)(&Progress {
            round: done.round,
            nodes_expanded: done.nodes_expanded + expansions,
            best_cost: tree.best_node().cost,
            cuts: done.cuts + tree.best_node().depth as usize,
        });
    }
    best_plan(problem, state, &tree, &root, prm, expansions)
}

/// A batch of expansions: the round's key, how many, the number of the first, and
/// the round's low-corner start (robust rounds).
struct Batch<'a> {
    base: &'a Key,
    len: usize,
    first: u64,
    shadow: Option<&'a [Point3<f64>]>,
}

/// Runs a batch's expansions on the team and returns the children in expansion order
/// (numbered from `first`). Expansion k draws its node, then everything else, from its
/// own stream; the nodes come from the tree as it stood before the batch.
fn expand_batch(
    team: &Team,
    tree: &Tree,
    root: &Root,
    prm: &Settings,
    levels: &Levels,
    batch: &Batch,
) -> Vec<(u64, Child)> {
    let first = batch.first;
    // Kept in expansion order: the team returns the chunks in order, and each chunk returns
    // its children in order.
    let chunks = batch.len.div_ceil(CHUNK);
    team.map(chunks, |c| {
        let ks = c * CHUNK..((c + 1) * CHUNK).min(batch.len);
        // The chunk's node draws first, all at once: each is the first word of its
        // expansion's stream, and the descents, independent, overlap their cache misses.
        // On the stack (a chunk's streams were a heap allocation per chunk); the slots
        // past a short chunk's end are never drawn from.
        let mut all: [Stream; CHUNK] =
            std::array::from_fn(|j| Stream::new(batch.base, first + (ks.start + j) as u64));
        let rngs = &mut all[..ks.len()];
        let mut nodes = [0usize; CHUNK];
        let mut us = [0.0f64; CHUNK];
        for (u, rng) in us.iter_mut().zip(rngs.iter_mut()) {
            *u = rng.random::<f64>();
        }
        tree.fen
            .sample_many(&us[..rngs.len()], &mut nodes[..rngs.len()]);
        tree.warm(&nodes[..rngs.len()]);
        let mut out = Vec::new();
        SCRATCH.with(|cell| {
            let mut sc = cell.borrow_mut();
            let shadow = batch.shadow.zip(prm.robust_tissue.as_ref());
            for ((k, rng), &node) in ks.zip(rngs.iter_mut()).zip(&nodes) {
                let node = node as u32;
                sc.prepare(tree, root, node, shadow);
                if let Some(child) = expand(tree, root, prm, levels, &mut sc, node, rng) {
                    out.push((first + k as u64, child));
                }
            }
        });
        out
    })
    .into_iter()
    .flatten()
    .collect()
}

/// The round's result: the path to the best node and the state it reaches.
fn best_plan(
    problem: &Problem,
    state: &Surface,
    tree: &Tree,
    root: &Root,
    prm: &Settings,
    expansions: u64,
) -> RoundPlan {
    let cuts = tree.path(tree.best);
    let mut out = state.clone();
    if tree.best != 0 {
        SCRATCH.with(|cell| {
            let mut sc = cell.borrow_mut();
            sc.build(tree, root, tree.best);
            for en in sc.overlay(tree) {
                out.points[en.idx as usize] = en.pos;
            }
        });
    }
    let cost = metrics::cost(problem, &out, prm.lambda);
    RoundPlan {
        cuts,
        state: out,
        cost,
        work: expansions,
    }
}

/// Seed of round `round` of a job seeded `seed` (splitmix64 of both).
fn round_seed(seed: u64, round: usize) -> u64 {
    let mut z = seed ^ (round as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Expansions per batch: a function of k_F and the dimension only, never of the thread
/// count. A batch cannot build on its own children, so smaller batches search deeper; 3-D
/// expansions cost enough that small batches still keep both cores busy.
fn batch_size(k_f: usize, three_d: bool) -> usize {
    let rule = if three_d { BATCH_3D } else { BATCH_2D };
    (k_f / rule.per).clamp(rule.min, rule.max)
}

/// A batch of k_F / `per` expansions, clamped to `min..=max`.
struct BatchRule {
    per: usize,
    min: usize,
    max: usize,
}

const BATCH_2D: BatchRule = BatchRule {
    per: 64,
    min: 16,
    max: 256,
};
const BATCH_3D: BatchRule = BatchRule {
    per: 1024,
    min: 8,
    max: 32,
};
