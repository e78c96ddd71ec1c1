//! Entry points for the criterion benchmarks (`benches/kernels.rs`): one expansion of the
//! search on a fixed root, as the search runs it. Not part of the API.

use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::expansion::{expand, Levels};
use super::overlay::Scratch;
use super::params::{GraphParams, Settings};
use super::root::Root;
use super::sampling::PowerSampler;
use super::stream::{Key, Stream};
use super::tree::{Spare, Tree};
use crate::model::Problem;

/// A round's root and its one-node tree, ready to expand.
pub struct OneExpansion<'a> {
    root: Root<'a>,
    tree: Tree,
    prm: Settings,
    levels: Levels,
    base: Key,
    sc: Scratch,
}

impl<'a> OneExpansion<'a> {
    /// The search of `params` (overcut weight `lambda`, no lead box) on the points `pts`.
    pub fn new(
        problem: &'a Problem,
        pts: &'a [Point3<f64>],
        params: &GraphParams,
        lambda: f64,
    ) -> Self {
        let prm = params.settings(problem, lambda, 0.0);
        let root = Root::new(problem, pts, prm.eps_l);
        let tree = Tree::new(&root, root.cost(prm.lambda), &prm, Spare::default());
        let levels = Levels::new(problem, PowerSampler::new(prm.levels.clone(), prm.b));
        let mut sc = Scratch::new();
        sc.build(&tree, &root, 0);
        OneExpansion {
            root,
            tree,
            prm,
            levels,
            base: Key::of(&ChaCha8Rng::seed_from_u64(1)),
            sc,
        }
    }

    /// Expansion `k` of the root, from its own stream: whether it gave a child.
    pub fn run(&mut self, k: u64) -> bool {
        let mut rng = Stream::new(&self.base, k);
        let (tree, root, prm, levels) = (&self.tree, &self.root, &self.prm, &self.levels);
        expand(tree, root, prm, levels, &mut self.sc, 0, &mut rng).is_some()
    }
}
