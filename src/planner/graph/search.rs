//! One round of the search: batches of expansions on rayon until the tree holds k_F nodes,
//! the target cost is reached, the round gives up, or the caller cancels; then the path to
//! the lowest-cost node.
//!
//! Determinism: expansion k of a round draws everything, its node first, from ChaCha
//! stream k of the round's seed; the nodes of a batch are drawn from the tree as it stood
//! before the batch, and children are inserted in expansion order. The batch size depends
//! on k_F and the dimension only. So the same job and seed give the same plan for any
//! thread count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::expansion::expand;
use super::overlay::SCRATCH;
use super::params::Settings;
use super::sampling::{Fenwick, PowerSampler};
use super::tree::{Child, Root, Tree};
use crate::metrics;
use crate::model::{Problem, Surface};
use crate::planner::{Progress, RoundPlan, Steering};

/// Expansions sharing one overlay build (same node, consecutive in the batch).
const CHUNK: usize = 16;
/// A round gives up after this many expansions per node of k_F: nearly every child then
/// violates the floor, and more draws would not fill the tree.
const GIVE_UP_FACTOR: u64 = 20;

/// One expansion of a batch: the node drawn, the expansion's number and its stream.
type Pick = (u32, u64, ChaCha8Rng);

/// Plans one round from `state` (Algorithm 1 until the tree holds k_F nodes or the target
/// cost is reached) and returns the path to the lowest-cost node.
pub(super) fn plan_round(
    problem: &Problem,
    state: &Surface,
    prm: &Settings,
    seed: u64,
    round: usize,
    steer: &Steering,
    done: Progress,
) -> RoundPlan {
    let n = state.points.len();
    let root = Root::new(problem, &state.points, prm.eps_l);
    let root_cost = root.cost(prm.lambda);
    let power = PowerSampler::new(prm.levels.clone(), prm.b);
    let mut tree = Tree::new(&root, root_cost, prm);

    let base = ChaCha8Rng::seed_from_u64(round_seed(seed, round));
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
        let mut picks = draw_nodes(&tree.fen, &base, expansions, b);
        let children = expand_batch(&tree, &root, prm, &power, &mut picks);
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

/// The nodes of expansions `first..first + b`, each drawn first from its own stream (which
/// the expansion then goes on drawing from), sorted by node and then expansion.
fn draw_nodes(fen: &Fenwick, base: &ChaCha8Rng, first: u64, b: usize) -> Vec<Pick> {
    let mut picks: Vec<Pick> = (0..b as u64)
        .into_par_iter()
        .map(|k| {
            let id = first + k;
            let mut rng = base.clone();
            rng.set_stream(id);
            (fen.sample(rng.random::<f64>()) as u32, id, rng)
        })
        .collect();
    picks.sort_by_key(|p| (p.0, p.1));
    picks
}

/// Runs a batch's expansions in parallel, one overlay build per chunk of the same node,
/// and returns the children in expansion order.
fn expand_batch(
    tree: &Tree,
    root: &Root,
    prm: &Settings,
    power: &PowerSampler,
    picks: &mut [Pick],
) -> Vec<(u64, Child)> {
    let mut children: Vec<(u64, Child)> = chunks(picks)
        .into_par_iter()
        .flat_map_iter(|chunk| {
            SCRATCH.with(|cell| {
                let mut sc = cell.borrow_mut();
                sc.build(tree, root, chunk[0].0, prm.eps_l);
                let mut out = Vec::with_capacity(chunk.len());
                for (node, k, rng) in chunk.iter_mut() {
                    if let Some(c) = expand(tree, root, prm, power, &mut sc, *node, rng) {
                        out.push((*k, c));
                    }
                }
                out
            })
        })
        .collect();
    children.sort_by_key(|(k, _)| *k);
    children
}

/// Splits sorted picks into runs of the same node, at most CHUNK long.
fn chunks(picks: &mut [Pick]) -> Vec<&mut [Pick]> {
    let mut out: Vec<&mut [Pick]> = Vec::new();
    let mut rest: &mut [Pick] = picks;
    while !rest.is_empty() {
        let mut t = 1;
        while t < rest.len() && t < CHUNK && rest[t].0 == rest[0].0 {
            t += 1;
        }
        let (head, tail) = rest.split_at_mut(t);
        out.push(head);
        rest = tail;
    }
    out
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
            sc.build(tree, root, tree.best, prm.eps_l);
            for en in &sc.t {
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
