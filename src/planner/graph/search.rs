//! One round of the search: batches of expansions on the round's team (`team`) until the
//! tree holds k_F nodes, the target cost is reached, the round gives up, or the caller
//! cancels; then the path to the lowest-cost node.
//!
//! Determinism: expansion k of a round draws everything, its node first, from ChaCha
//! stream k of the round's seed; the nodes of a batch are drawn from the tree as it stood
//! before the batch, and children are inserted in expansion order. The batch size depends
//! on k_F and the dimension only. So the same job and seed give the same plan for any
//! thread count.

use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::expansion::{expand, Levels};
use super::overlay::{first_root_draw, SCRATCH};
use super::params::Settings;
use super::root::Root;
use super::sampling::PowerSampler;
use super::stream::{Key, Stream};
use super::team::{with_team, Team};
use super::tree::{Child, SpareCell, Tree};
use crate::metrics;
use crate::model::{Problem, Surface};
use crate::planner::{Progress, RoundPlan, Steering};

/// A round gives up after this many expansions per node of k_F: nearly every child then
/// violates the floor, and more draws would not fill the tree.
const GIVE_UP_FACTOR: u64 = 20;
/// Expansions whose nodes one thread draws at once ([`expand_batch`]): eight independent
/// descents and path walks keep eight cache misses in flight. Execution only: the plan is
/// the same for any value.
const CHUNK: usize = 8;

/// Where a round starts: the nominal state, and for a robust round the low corner's.
#[derive(Clone, Copy)]
pub(super) struct Start<'a> {
    pub state: &'a Surface,
    /// The same points after the same cuts on the robust box's low corner.
    pub shadow: Option<&'a [Point3<f64>]>,
}

/// Plans one round from `start` (Algorithm 1 until the tree holds k_F nodes or the target
/// cost is reached) and returns the path to the lowest-cost node. The round's tree is
/// built in the allocations `spare` holds, and leaves its own there.
#[allow(clippy::too_many_arguments)]
pub(super) fn plan_round(
    problem: &Problem,
    start: Start,
    prm: &Settings,
    seed: u64,
    round: usize,
    steer: &Steering,
    done: Progress,
    spare: &SpareCell,
) -> RoundPlan {
    // On a pool worker: the round's thread runs as the pool's threads do (the service lowers
    // their priority), and its team's helpers, spawned from it, inherit that.
    rayon::scope(|_| {
        with_team(|team| run_round(problem, start, prm, seed, round, steer, done, spare, team))
    })
}

/// [`plan_round`]'s body, run on a pool worker with its team.
#[allow(clippy::too_many_arguments)]
pub(super) fn run_round(
    problem: &Problem,
    start: Start,
    prm: &Settings,
    seed: u64,
    round: usize,
    steer: &Steering,
    done: Progress,
    spare: &SpareCell,
    team: &Team,
) -> RoundPlan {
    let state = start.state;
    let n = state.points.len();
    let root = Root::new(problem, &state.points, prm.eps_l);
    let root_cost = root.cost(prm.lambda);
    let levels = Levels::new(problem, PowerSampler::new(prm.levels.clone(), prm.b));
    let mut tree = Tree::new(&root, root_cost, prm, spare.take());

    let base = Key::of(&ChaCha8Rng::seed_from_u64(round_seed(seed, round)));
    let bsize = batch_size(prm.k_f, problem.is_3d());
    let cap = (prm.k_f as u64).saturating_mul(GIVE_UP_FACTOR);
    let mut expansions: u64 = 0;
    // Only 3-D batches share out their expansions (`expand_batch`; 2-D needs no counter)
    // and read ahead (`draw_chunk`; a 2-D checkpoint's bits are a word or two, in cache).
    let three_d = problem.is_3d();
    let mut claims = Claims::new(if three_d { bsize.max(1) } else { 0 });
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
            three_d,
        };
        let children = expand_batch(team, &mut claims, &tree, &root, prm, &levels, &batch);
        expansions += b as u64;
        tree.insert(prm, children);
        (steer.progress)(&Progress {
            round: done.round,
            nodes_expanded: done.nodes_expanded + expansions,
            best_cost: tree.best_node().cost,
            cuts: done.cuts + tree.best_node().depth as usize,
        });
    }
    let plan = best_plan(problem, state, &tree, &root, prm, expansions);
    spare.put(tree.into_spare());
    plan
}

/// A batch of expansions: the round's key, how many, the number of the first, and
/// the round's low-corner start (robust rounds).
struct Batch<'a> {
    base: &'a Key,
    len: usize,
    first: u64,
    shadow: Option<&'a [Point3<f64>]>,
    /// 3-D: a thread out of chunks takes the others' unclaimed expansions, and a chunk
    /// touches the checkpoint word of its first root position draws.
    three_d: bool,
}

/// A claim counter on a cache line of its own: the threads of a batch bump the counters
/// of different chunks, and counters side by side would bounce one line between cores.
#[repr(align(128))]
struct Counter(AtomicUsize);

/// Who takes what in a batch, kept for the round (reset between batches): the next chunk
/// to draw, and per chunk its next unclaimed expansion.
struct Claims {
    next_chunk: Counter,
    next: Vec<Counter>,
}

impl Claims {
    fn new(batch: usize) -> Self {
        let counter = || Counter(AtomicUsize::new(0));
        Claims {
            next_chunk: counter(),
            next: (0..batch.div_ceil(CHUNK)).map(|_| counter()).collect(),
        }
    }

    /// Claims the next expansion of chunk `c` (of `len`), if one is left.
    fn claim(&self, c: usize, len: usize) -> Option<usize> {
        let j = self.next[c].0.fetch_add(1, Ordering::Relaxed);
        (j < len).then_some(j)
    }

    /// Every chunk and expansion unclaimed again, for the next batch.
    fn reset(&mut self) {
        *self.next_chunk.0.get_mut() = 0;
        for c in &mut self.next {
            *c.0.get_mut() = 0;
        }
    }
}

/// Runs a batch's expansions on the team and returns the children in expansion order
/// (numbered from `first`). Expansion k draws its node, then everything else, from its
/// own stream; the nodes come from the tree as it stood before the batch.
///
/// A thread claims a chunk of [`CHUNK`] expansions and draws their nodes at once (their
/// cache misses overlap), then runs them. In 3-D it claims the chunk's
/// expansions one by one, and a thread that finds no chunk left takes those still
/// unclaimed in the others, drawing each one's node itself (the same first word of the
/// same stream, so the same node): a batch then ends about an expansion after its last
/// chunk is drawn, not a chunk. A tumor-3d batch is 4 chunks of expansions that differ
/// tenfold in cost (a rejected cut against an accepted one), and the threads waited on
/// each other about 10 % of a round; a 2-D batch is 20 to 32 chunks of cheaper
/// expansions, where an atomic claim each cost more than the wait it saved.
fn expand_batch(
    team: &Team,
    claims: &mut Claims,
    tree: &Tree,
    root: &Root,
    prm: &Settings,
    levels: &Levels,
    batch: &Batch,
) -> Vec<(u64, Child)> {
    let first = batch.first;
    let chunks = batch.len.div_ceil(CHUNK);
    let span = |c: usize| c * CHUNK..((c + 1) * CHUNK).min(batch.len);
    let shadow = batch.shadow.zip(prm.robust_tissue.as_ref());
    let cl = &*claims;
    // Without stealing, task t runs chunk t whole and touches no counter. With it, as many
    // workers as chunks and at least two, so that a batch of one chunk (3-D with k_F under
    // 9,216: batches of 8) is still shared; a worker that starts after every expansion is
    // claimed finds nothing to do.
    let workers = if batch.three_d { chunks.max(2) } else { chunks };
    let mut children: Vec<(u64, Child)> = team
        .map(workers, |t| {
            let mut out = Vec::new();
            SCRATCH.with(|cell| {
                let mut sc = cell.borrow_mut();
                let mut one = |k: usize, node: usize, rng: &mut Stream| {
                    let node = node as u32;
                    sc.prepare(tree, root, node, shadow);
                    if let Some(child) = expand(tree, root, prm, levels, &mut sc, node, rng) {
                        out.push((first + k as u64, child));
                    }
                };
                let mut mine = Some(t);
                loop {
                    let c = if batch.three_d {
                        cl.next_chunk.0.fetch_add(1, Ordering::Relaxed)
                    } else {
                        mine.take().unwrap_or(chunks)
                    };
                    if c >= chunks {
                        break;
                    }
                    let ks = span(c);
                    let (mut all, nodes) = draw_chunk(tree, root, batch, ks.clone());
                    let rngs = &mut all[..ks.len()];
                    if batch.three_d {
                        while let Some(j) = cl.claim(c, ks.len()) {
                            one(ks.start + j, nodes[j], &mut rngs[j]);
                        }
                    } else {
                        for (j, rng) in rngs.iter_mut().enumerate() {
                            one(ks.start + j, nodes[j], rng);
                        }
                    }
                }
                if !batch.three_d {
                    return;
                }
                // The other chunks' expansions still unclaimed.
                for c in 0..chunks {
                    let ks = span(c);
                    while let Some(j) = cl.claim(c, ks.len()) {
                        let k = ks.start + j;
                        let (mut rng, node) = draw_chunk(tree, root, batch, k..k + 1);
                        one(k, node[0], &mut rng[0]);
                    }
                }
            });
            out
        })
        .into_iter()
        .flatten()
        .collect();
    if batch.three_d {
        claims.reset();
    }
    // Each worker's children are in its order of claims; the keys are distinct.
    children.sort_unstable_by_key(|c| c.0);
    children
}

/// The streams of a batch's expansions `ks` (at most [`CHUNK`]) and their nodes, each the
/// first word of its stream (the streams' first blocks computed two at a time): drawn
/// together, so that the independent descents and trail loads overlap their cache misses;
/// and in 3-D, as much a miss, the word of each node's checkpoint that says whether its
/// first root position draw is refused (most positions are drawn from the root, and the
/// checkpoints are too many to stay in cache). On the stack; the slots past `ks.len()` are
/// unused.
fn draw_chunk(
    tree: &Tree,
    root: &Root,
    batch: &Batch,
    ks: Range<usize>,
) -> ([Stream; CHUNK], [usize; CHUNK]) {
    let n = ks.len();
    let first = batch.first + ks.start as u64;
    let mut all: [Stream; CHUNK] =
        std::array::from_fn(|j| Stream::new(batch.base, first + j as u64));
    Stream::many(batch.base, first, &mut all[..n]);
    let mut nodes = [0usize; CHUNK];
    let mut us = [0.0f64; CHUNK];
    for (u, rng) in us.iter_mut().zip(&mut all[..n]) {
        *u = rng.random::<f64>();
    }
    tree.fen.sample_many(&us[..n], &mut nodes[..n]);
    let mut cps = [0u32; CHUNK];
    tree.warm(&nodes[..n], &mut cps[..n]);
    if !batch.three_d {
        return (all, nodes);
    }
    let mut first = [None; CHUNK];
    for ((f, rng), &node) in first.iter_mut().zip(&all[..n]).zip(&nodes[..n]) {
        *f = tree
            .sums
            .get(node)
            .and_then(|&sums| first_root_draw(root, sums, rng));
    }
    tree.warm_holds(&cps[..n], &first[..n]);
    (all, nodes)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::graph::params::GraphParams;
    use crate::planner::graph::team::team_of;
    use crate::planner::unsteered;

    /// Round `r` (seed 7) of tumor-3d from its initial state at `k_f`, on a team of
    /// `threads` that shares with no other round (so the helpers take part whatever else
    /// the test binary runs), built in `spare`.
    fn tumor_round(k_f: usize, threads: usize, r: usize, spare: &SpareCell) -> RoundPlan {
        let p: Problem = crate::scenario::problem("tumor-3d")
            .unwrap()
            .validate()
            .unwrap();
        let s = p.initial_surface();
        let params = GraphParams {
            k_f: Some(k_f),
            ..GraphParams::default()
        };
        let prm = params.settings(&p, 2.0, 0.0);
        let start = Start {
            state: &s,
            shadow: None,
        };
        unsteered(|steer| {
            team_of(threads, false, |team| {
                let done = Progress::default();
                run_round(&p, start, &prm, 7, r, steer, done, spare, team)
            })
        })
    }

    /// A 3-D round on teams of 1, 2 and 3 threads: the same plan. k_F 20,000 makes
    /// batches of 19, three chunks, the last one short, so threads steal; k_F 6,000 makes
    /// batches of one chunk, shared by two workers.
    #[test]
    fn a_3d_round_is_the_same_on_teams_of_any_width() {
        for k_f in [20_000, 6_000] {
            let round = |threads: usize| tumor_round(k_f, threads, 1, &SpareCell::default());
            let one = round(1);
            assert!(one.work >= 3 * 19, "k_F {k_f}: {} expansions", one.work);
            for threads in [2, 3] {
                let other = round(threads);
                assert_eq!(one.cuts, other.cuts, "k_F {k_f}, {threads} threads");
                assert_eq!(one.work, other.work, "k_F {k_f}, {threads} threads");
                assert_eq!(one.cost.to_bits(), other.cost.to_bits());
            }
        }
    }

    /// A round built in the allocations an earlier round left (the next round of the same
    /// search) plans exactly what a round in fresh ones does, and leaves them again.
    #[test]
    fn a_round_in_a_spare_plans_what_a_fresh_one_does() {
        let kept = SpareCell::default();
        tumor_round(6_000, 2, 1, &kept);
        let held = kept.take();
        assert!(held.held() > 0, "the first round left no allocations");
        kept.put(held);
        let reused = tumor_round(6_000, 2, 2, &kept);
        let fresh = tumor_round(6_000, 2, 2, &SpareCell::default());
        assert_eq!(reused.cuts, fresh.cuts);
        assert_eq!(reused.work, fresh.work);
        assert_eq!(reused.cost.to_bits(), fresh.cost.to_bits());
        // Left again, and a clone of the search (the hybrid's) shares it.
        assert!(kept.clone().take().held() > 0);
        assert_eq!(kept.take().held(), 0);
    }
}
