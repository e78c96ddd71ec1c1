//! The tree and the overlay: on a hand-built two-node tree, and over real expansions.

use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::overlay::Scratch;
use super::params::{GraphParams, Settings};
use super::root::{Guide, Root};
use super::sampling::{node_weight, position_weight, Fenwick};
use super::stream::{Key, Stream};
use super::tree::{
    next_tree_id, Checkpoint, Child, Entry, Link, Node, Spare, Trail, Tree, CHECKPOINT_EVERY,
    LONG_TRAIL, NO_CHECKPOINT,
};
use crate::model::spatial::BucketGrid;
use crate::model::{Cut, Problem, Surface};

fn small_problem() -> Problem {
    let spec = serde_json::json!({"grid": {"x": [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]},
        "objective": [0.0, -0.3, -1.0, -0.8, -0.1, 0.0],
        "tissue": {"beta": 2.995, "phi": 1.939}});
    crate::model::problem::from_value::<crate::model::ProblemSpec>(spec)
        .unwrap()
        .validate()
        .unwrap()
}

/// A root, one child that moved points 2 and 3, and the tree holding both.
fn small_tree(p: &Problem, s: &Surface, c_child: f64) -> (Vec<f64>, Tree, Root<'static>) {
    let pts: &'static [Point3<f64>] = Box::leak(s.points.clone().into_boxed_slice());
    let p: &'static Problem = Box::leak(Box::new(p.clone()));
    let e: Vec<f64> = pts.iter().map(|q| q.z - p.zd(q.x, q.y)).collect();
    let w: Vec<f64> = e.iter().map(|&x| position_weight(x, 1e-8)).collect();
    let mut cum = vec![0.0];
    for x in &w {
        cum.push(cum.last().unwrap() + x);
    }
    let root = Root {
        problem: p,
        pts,
        e: e.clone(),
        guide: Guide::new(&cum),
        cum,
        w,
        index: BucketGrid::new(pts, false),
        z_max: 0.0,
        shared_grid: false,
        bucket: Vec::new(),
        bucket_box: Vec::new(),
    };
    let moved = [(2usize, -0.9), (3usize, -0.2)];
    let entries: Vec<Entry> = moved
        .iter()
        .map(|&(i, z)| {
            let pos = Point3::new(pts[i].x, 0.0, z);
            Entry {
                pos,
                e: z - p.zd(pos.x, 0.0),
                idx: i as u32,
            }
        })
        .collect();
    let mut child_e = e.clone();
    for en in &entries {
        child_e[en.idx as usize] = en.e;
    }
    let c0 = 10.0;
    // The child's sums over its overlay, the two moved points.
    let sums1 = (
        entries.iter().map(|en| position_weight(en.e, 1e-8)).sum(),
        entries.iter().map(|en| root.w[en.idx as usize]).sum(),
    );
    let tree = Tree {
        id: next_tree_id(),
        nodes: vec![
            Node {
                cut: Cut::vertical(0.0, 0.0, 0.0),
                cost: c0,
                depth: 0,
            },
            Node {
                cut: Cut::vertical(1.0, 0.0, 5.0),
                cost: c_child,
                depth: 1,
            },
        ],
        links: vec![
            Link {
                parent: 0,
                start: 0,
                len: 0,
                cp: NO_CHECKPOINT,
            },
            Link {
                parent: 0,
                start: 0,
                len: 2,
                cp: NO_CHECKPOINT,
            },
        ],
        trails: vec![Trail::ROOT, Trail::ROOT.child(0, 2, NO_CHECKPOINT)],
        entry_idx: entries.iter().map(|en| en.idx).collect(),
        entries,
        checkpoints: vec![],
        sums: vec![(0.0, 0.0), sums1],
        checkpoint_entries: 0,
        fen: Fenwick::from_weights(&[
            node_weight(c0, c0, 6.0, 1e-6),
            node_weight(c0, c_child, 6.0, 1e-6),
        ]),
        c_max: c0,
        best: 1,
        drift: 0.0,
        z_min: -0.9,
        bucket_low: Vec::new(),
        bucket_drift: Vec::new(),
    };
    (child_e, tree, root)
}

#[test]
fn positions_are_drawn_with_the_nodes_own_weights() {
    let p = small_problem();
    let s = p.initial_surface();
    let (child_e, tree, root) = small_tree(&p, &s, 7.5);
    let want: Vec<f64> = child_e.iter().map(|&x| position_weight(x, 1e-8)).collect();
    let total: f64 = want.iter().sum();
    let mut sc = Scratch::new();
    sc.build(&tree, &root, 1);
    let mut rng = Stream::new(&Key::of(&ChaCha8Rng::seed_from_u64(3)), 0);
    let m = 100_000;
    let mut counts = [0usize; 6];
    for _ in 0..m {
        let (pos, e) = sc.sample_position(&tree, &root, 1e-8, &mut rng);
        let i = (pos.x / 0.5).round() as usize;
        assert_eq!(e, child_e[i], "the node's error, not the root's");
        counts[i] += 1;
    }
    for i in 0..6 {
        let pi = want[i] / total;
        let got = counts[i] as f64 / m as f64;
        assert!((got - pi).abs() < 0.01, "point {i}: {got} vs {pi}");
    }
}

#[test]
fn nodes_are_drawn_with_weight_max_cost_gap_to_the_a() {
    let p = small_problem();
    let s = p.initial_surface();
    let (_, mut tree, root) = small_tree(&p, &s, 7.5);
    let prm = GraphParams::default().settings(&p, 2.0, 0.05);
    // Add a child worse than the root: it becomes C_max and every weight is rebuilt.
    let sums = tree.sums[1];
    let leaf = |power: f64, cost: f64| {
        Child::new(
            &root,
            &tree,
            1,
            Cut::vertical(2.0, 0.0, power),
            cost,
            vec![],
            None,
            sums,
        )
    };
    let (worse, better) = (leaf(9.0, 11.0), leaf(3.0, 7.0));
    tree.insert(&prm, vec![(0, worse), (1, better)]);
    assert_eq!(tree.c_max, 11.0);
    assert_eq!(tree.best, 3);
    let costs = [10.0, 7.5, 11.0, 7.0];
    let w: Vec<f64> = costs
        .iter()
        .map(|&c| (11.0f64 - c).powi(6) + 1e-6)
        .collect();
    let total: f64 = w.iter().sum();
    let m = 200_000;
    let mut counts = [0usize; 4];
    for i in 0..m {
        counts[tree.fen.sample((i as f64 + 0.5) / m as f64)] += 1;
    }
    for k in 0..4 {
        assert!(
            (counts[k] as f64 / m as f64 - w[k] / total).abs() < 1e-3,
            "{k}: {counts:?}"
        );
    }
}

#[test]
fn a_guided_root_draw_equals_the_binary_search() {
    let p = small_problem();
    let s = p.initial_surface();
    let (_, _, root) = small_tree(&p, &s, 7.5);
    let total = root.cum[root.cum.len() - 1];
    let n = root.pts.len();
    let mut vs: Vec<f64> = root
        .cum
        .iter()
        .flat_map(|&c| [c, c.next_up(), c.next_down()])
        .collect();
    vs.extend((0..5000).map(|k| total * k as f64 / 5000.0));
    for v in vs.into_iter().filter(|v| *v >= 0.0) {
        let want = root.cum[1..].partition_point(|&c| c <= v).min(n - 1);
        assert_eq!(root.draw(v), want, "{v}");
    }
}

#[test]
fn a_checkpoint_index_finds_exactly_its_points() {
    for n in [1usize, 63, 64, 65, 300] {
        let entries: Vec<Entry> = (0..n)
            .rev()
            .filter(|i| i % 3 != 1)
            .map(|i| Entry {
                pos: Point3::new(i as f64, 0.0, -(i as f64)),
                e: i as f64,
                idx: i as u32,
            })
            .collect();
        let cp = Checkpoint::new(entries, n);
        for i in 0..n + 70 {
            match cp.find(i) {
                Some(en) => {
                    assert!(i < n && i % 3 != 1 && en.idx as usize == i && en.e == i as f64)
                }
                None => assert!(i >= n || i % 3 == 1, "n {n}: point {i} missed"),
            }
        }
    }
}

#[test]
fn the_3d_bucket_bounds_keep_every_point_a_cut_moves() {
    let p: Problem = crate::scenario::problem("tumor-3d")
        .unwrap()
        .validate()
        .unwrap();
    let s = p.initial_surface();
    let pts: &'static [Point3<f64>] = Box::leak(s.points.clone().into_boxed_slice());
    let p: &'static Problem = Box::leak(Box::new(p));
    let root = Root::new(p, pts, 1e-8);
    let prm = GraphParams::default().settings(p, 2.0, 0.0);
    let mut tree = Tree::new(&root, root.cost(2.0), &prm, Spare::default());
    // A child that moved a patch of points down and sideways: the bounds must follow it.
    let entries: Vec<Entry> = (0..pts.len())
        .filter(|&i| (pts[i].x - 1.0).abs() < 2.0 && (pts[i].y + 2.0).abs() < 2.0)
        .map(|i| {
            let q = pts[i];
            let pos = Point3::new(q.x + 0.4, q.y - 0.3, q.z - 3.0);
            Entry {
                pos,
                e: pos.z - p.zd(pos.x, pos.y),
                idx: i as u32,
            }
        })
        .collect();
    let moved = entries.clone();
    let sums = (
        entries
            .iter()
            .map(|en| position_weight(en.e, prm.eps_l))
            .sum(),
        entries.iter().map(|en| root.w[en.idx as usize]).sum(),
    );
    let cut = Cut::vertical(1.0, -2.0, 9.0);
    let child = Child::new(&root, &tree, 0, cut, 1.0, entries, None, sums);
    tree.insert(&prm, vec![(0, child)]);
    let mut state: Vec<Point3<f64>> = pts.to_vec();
    for en in &moved {
        state[en.idx as usize] = en.pos;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    use rand::Rng;
    let mut hits = 0;
    for _ in 0..400 {
        let cut = Cut {
            x: rng.random_range(-3.0..5.0),
            y: rng.random_range(-6.0..2.0),
            theta_x: rng.random_range(-0.35..0.35),
            theta_y: rng.random_range(-0.35..0.35),
            power: rng.random_range(2.0..11.07),
        };
        let k = crate::model::beam::CutKernel::new(&cut, &p.tissue, &p.laser);
        let (tx, ty) = (cut.theta_x.tan(), cut.theta_y.tan());
        let lim = k.radius * (1.0 + tx * tx + ty * ty).sqrt() + 1e-9;
        for (i, q) in state.iter().enumerate() {
            if k.displaced(q).is_some() {
                hits += 1;
                let b = root.bucket[i] as usize;
                assert!(
                    tree.may_reach(&root, b, (cut.x, cut.y), (tx, ty), lim),
                    "{cut:?} point {i}"
                );
            }
        }
    }
    assert!(hits > 1000, "{hits}");
}

/// Grows a tree of a few thousand real expansions (checkpoints and all) for each of a 2-D
/// and a 3-D scenario, and hands it to `check` with its root, settings and a scratch.
fn with_grown_trees(check: impl Fn(&str, &mut Tree, &Root, &Settings, &mut Scratch)) {
    use super::expansion::{expand, Levels};
    use super::sampling::PowerSampler;
    use rand::Rng;
    for (name, expansions) in [("two-cut", 20_000u64), ("tumor-3d", 6_000)] {
        let p: Problem = crate::scenario::problem(name).unwrap().validate().unwrap();
        let s = p.initial_surface();
        let prm = GraphParams::default().settings(&p, 2.0, 0.0);
        let root = Root::new(&p, &s.points, prm.eps_l);
        let levels = Levels::new(&p, PowerSampler::new(prm.levels.clone(), prm.b));
        let mut tree = Tree::new(&root, root.cost(prm.lambda), &prm, Spare::default());
        let key = Key::of(&ChaCha8Rng::seed_from_u64(11));
        let mut sc = Scratch::new();
        for k in 0..expansions {
            let mut rng = Stream::new(&key, k);
            let mut node = [0usize];
            tree.fen.sample_many(&[rng.random::<f64>()], &mut node);
            let node = node[0] as u32;
            sc.prepare(&tree, &root, node, None);
            if let Some(c) = expand(&tree, &root, &prm, &levels, &mut sc, node, &mut rng) {
                tree.insert(&prm, vec![(k, c)]);
            }
        }
        assert!(tree.nodes.len() > 200, "{name}: {} nodes", tree.nodes.len());
        assert!(
            !tree.checkpoints.is_empty(),
            "{name}: no checkpoint was made"
        );
        check(name, &mut tree, &root, &prm, &mut sc);
    }
}

/// Every node's sums, carried from its parent's as the child is made, are the sums of a
/// walk over its whole overlay (what the first build of a node used to compute).
#[test]
fn carried_sums_are_the_sums_over_each_overlay() {
    with_grown_trees(|name, tree, root, prm, sc| {
        let tree = &*tree;
        for node in 0..tree.nodes.len() {
            sc.build(tree, root, node as u32);
            let (mut in_t, mut rw) = (0.0, 0.0);
            for en in sc.overlay(tree) {
                in_t += position_weight(en.e, prm.eps_l);
                rw += root.w[en.idx as usize];
            }
            let (got_in, got_rw) = tree.sums[node];
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()));
            assert!(
                close(got_in, in_t),
                "{name} node {node}: {got_in} vs {in_t}"
            );
            assert!(close(got_rw, rw), "{name} node {node}: {got_rw} vs {rw}");
        }
    });
}

/// Each node's trail is what the walk up its links meets: its diffs and its ancestors'
/// up to the nearest checkpoint, in that order, and that checkpoint (NO_CHECKPOINT when
/// the walk reaches the root); a trail marked long is one that does not fit.
#[test]
fn a_trail_is_the_walk_up_the_links() {
    with_grown_trees(|name, tree, _, _, _| {
        let mut kept = 0;
        for node in 0..tree.nodes.len() {
            let mut diffs = Vec::new();
            let cp = tree.walk_links(node as u32, |s, len| diffs.push((s, len)));
            let t = &tree.trails[node];
            match t.diffs() {
                Some(d) => {
                    assert_eq!(d, &diffs[..], "{name} node {node}");
                    assert_eq!(t.cp, cp, "{name} node {node}");
                    kept += 1;
                }
                None => assert!(diffs.len() >= CHECKPOINT_EVERY as usize, "{name} {node}"),
            }
        }
        assert!(kept > tree.nodes.len() / 2, "{name}: {kept} trails kept");
    });
}

/// A build from each node's trail gives the overlay a build walking up the links gives
/// (what a trail too long to keep falls back on): the same entries in the same order; and
/// the checkpoint `warm` reports for a node is the one its build took, either way.
#[test]
fn a_build_from_a_trail_is_a_build_from_the_links() {
    with_grown_trees(|name, tree, root, _, sc| {
        let overlays = |tree: &Tree, sc: &mut Scratch| -> Vec<Vec<(u32, u64)>> {
            (0..tree.nodes.len() as u32)
                .map(|node| {
                    sc.build(tree, root, node);
                    let mut cps = [0u32];
                    tree.warm(&[node as usize], &mut cps);
                    assert_eq!(cps[0], sc.cp, "{name} node {node}");
                    let all = sc.overlay(tree).map(|en| (en.idx, en.e.to_bits()));
                    all.collect()
                })
                .collect()
        };
        let by_trail = overlays(tree, sc);
        for t in &mut tree.trails {
            t.n = LONG_TRAIL;
        }
        let by_links = overlays(tree, sc);
        assert!(by_trail.iter().any(|o| o.len() > 10), "{name}: no overlay");
        assert!(by_trail == by_links, "{name}: the builds differ");
    });
}

/// A trail grows by one diff a level, resets at a checkpoint, and past
/// CHECKPOINT_EVERY - 1 diffs is marked long, as are its children's.
#[test]
fn a_trail_too_long_to_keep_is_marked_so() {
    // Below checkpoint 5: every trail ends there, the long ones too (`warm` reads it).
    let mut t = Trail::ROOT.child(0, 4, 5);
    assert_eq!((t.cp, t.diffs()), (5, Some(&[][..])));
    for level in 1..CHECKPOINT_EVERY {
        t = t.child(level * 10, level, NO_CHECKPOINT);
        let d = t.diffs().expect("fits");
        assert_eq!(d.len(), level as usize);
        assert_eq!(d[0], (level * 10, level));
        assert_eq!(d[d.len() - 1], (10, 1));
    }
    let long = t.child(99, 1, NO_CHECKPOINT);
    assert!(long.diffs().is_none());
    let below = long.child(5, 5, NO_CHECKPOINT);
    assert!(below.diffs().is_none());
    assert_eq!((t.cp, long.cp, below.cp), (5, 5, 5));
    let reset = long.child(7, 3, 4);
    assert_eq!((reset.cp, reset.diffs()), (4, Some(&[][..])));
    assert_eq!(
        reset.child(8, 2, NO_CHECKPOINT).diffs(),
        Some(&[(8, 2)][..])
    );
}
