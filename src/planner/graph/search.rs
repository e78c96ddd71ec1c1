//! One round of the search: batches of expansions on rayon until the tree holds k_F nodes,
//! the target cost is reached, the round gives up, or the caller cancels; then the path to
//! the lowest-cost node.
//!
//! Determinism: expansion k of a round draws everything, its node first, from ChaCha
//! stream k of the round's seed; the nodes of a batch are drawn from the tree as it stood
//! before the batch, and children are inserted in expansion order. The batch size depends
//! on k_F and the dimension only. So the same job and seed give the same plan for any
//! thread count.

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::expansion::{expand, Levels};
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

/// Expansion k of a batch: the node drawn and its stream right after that draw.
type Draw = (u32, ChaCha8Rng);
/// (node, k): a batch's expansions in the order they run, grouped by node.
type Key = (u32, u32);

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
    // On a pool worker, a batch's fork and join go by work stealing; from outside the pool
    // each of them would be injected and waited for on a latch.
    rayon::scope(|_| run_round(problem, start, prm, seed, round, steer, done))
}

/// [`plan_round`]'s body, run on a pool worker.
fn run_round(
    problem: &Problem,
    start: Start,
    prm: &Settings,
    seed: u64,
    round: usize,
    steer: &Steering,
    done: Progress,
) -> RoundPlan {
    let state = start.state;
    let n = state.points.len();
    let root = Root::new(problem, &state.points, prm.eps_l);
    let root_cost = root.cost(prm.lambda);
    let levels = Levels::new(problem, PowerSampler::new(prm.levels.clone(), prm.b));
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
        let (draws, order) = draw_nodes(&tree.fen, &base, expansions, b);
        let batch = Batch {
            draws: &draws,
            order: &order,
            first: expansions,
            shadow: start.shadow,
        };
        let children = expand_batch(&tree, &root, prm, &levels, &batch);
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
/// the expansion then goes on drawing from), and the expansions sorted by node and then
/// number. Only the small keys are sorted: a stream is copied once more, by its expansion.
fn draw_nodes(fen: &Fenwick, base: &ChaCha8Rng, first: u64, b: usize) -> (Vec<Draw>, Vec<Key>) {
    let draws: Vec<Draw> = (0..b as u64)
        .into_par_iter()
        .map(|k| {
            let mut rng = base.clone();
            rng.set_stream(first + k);
            (fen.sample(rng.random::<f64>()) as u32, rng)
        })
        .collect();
    let mut order: Vec<Key> = draws
        .iter()
        .enumerate()
        .map(|(k, d)| (d.0, k as u32))
        .collect();
    order.sort_unstable();
    (draws, order)
}

/// A batch of expansions: the nodes drawn, their order, the number of the first, and the
/// round's low-corner start (robust rounds).
struct Batch<'a> {
    draws: &'a [Draw],
    order: &'a [Key],
    first: u64,
    shadow: Option<&'a [Point3<f64>]>,
}

/// Runs a batch's expansions in parallel, one overlay build per chunk of the same node,
/// and returns the children in expansion order (numbered from `first`).
fn expand_batch(
    tree: &Tree,
    root: &Root,
    prm: &Settings,
    levels: &Levels,
    batch: &Batch,
) -> Vec<(u64, Child)> {
    let (draws, first) = (batch.draws, batch.first);
    let per_chunk: Vec<Vec<(u32, Child)>> = chunks(batch.order)
        .into_par_iter()
        .map(|chunk| {
            SCRATCH.with(|cell| {
                let mut sc = cell.borrow_mut();
                sc.build(tree, root, chunk[0].0, prm.eps_l);
                if let (Some(lo), Some(sh)) = (&prm.robust_tissue, batch.shadow) {
                    sc.build_shadow(tree, root.problem, sh, chunk[0].0, lo);
                }
                // Most expansions add no child: allocate only for one that does.
                let mut out = Vec::new();
                for &(node, k) in chunk {
                    let mut rng = draws[k as usize].1.clone();
                    if let Some(c) = expand(tree, root, prm, levels, &mut sc, node, &mut rng) {
                        out.push((k, c));
                    }
                }
                out
            })
        })
        .collect();
    let mut slots: Vec<Option<Child>> = (0..draws.len()).map(|_| None).collect();
    for (k, c) in per_chunk.into_iter().flatten() {
        slots[k as usize] = Some(c);
    }
    slots
        .into_iter()
        .zip(first..)
        .filter_map(|(c, k)| Some((k, c?)))
        .collect()
}

/// Splits sorted keys into runs of the same node, at most CHUNK long.
fn chunks(order: &[Key]) -> Vec<&[Key]> {
    let mut out: Vec<&[Key]> = Vec::new();
    let mut rest = order;
    while !rest.is_empty() {
        let mut t = 1;
        while t < rest.len() && t < CHUNK && rest[t].0 == rest[0].0 {
            t += 1;
        }
        let (head, tail) = rest.split_at(t);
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
