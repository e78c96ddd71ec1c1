//! Sizing a job before it runs: its peak memory and the time of one planning round, from
//! the sizes that drive them (grid points, the crater's footprint in points, k_F, the
//! planner, 2-D or 3-D, the control mode). The service refuses work over its memory limit
//! with this estimate, before the job is queued.
//!
//! The model is README's "Cost model" section in code; its constants were measured
//! (peak RSS of `ablation-planner plan` less the process's own baseline, README's tables
//! and the table in that section). It is meant to be right within a factor of about two and
//! on the high side; it is a gate, not a promise.
//!
//! - Graph search: the tree of one round holds k_F nodes; each keeps the points its cut
//!   moved (about the crater's footprint) and, every 8 levels, a checkpoint of the whole
//!   overlay (n points, at most 6M entries in all). 2-D trees are deep, so there the
//!   checkpoints dominate (about 5 n bytes per node); 3-D trees are shallow at first and
//!   cost more per node once deeper. Time: about 45 us per node.
//! - Nonlinear: one variable per candidate cut, the QP's matrix holding every beam-point
//!   pair (bounded by the planner's own `max_pairs` check): memory and time grow with the
//!   pairs (n^2 on a 2-D grid of fixed extent).
//! - Hybrid (a graph search that debulks): the nonlinear round, then the search, which
//!   gives up after about a tenth of k_F (most children of a debulked state violate); the
//!   peak is the larger of the two, the time their sum.
//! - Feedback plans one round per cut; rounds run one after another, so the peak is one
//!   round's, whatever the number of rounds or cuts.

use serde::Serialize;

use super::{Mode, ValidJob};
use crate::model::Problem;
use crate::planner::graph::{Debulk, DEFAULT_K_F};
use crate::planner::nonlinear::params::estimated_pairs;
use crate::planner::policy::{self, Execution};
use crate::planner::{hybrid, PlannerSpec};

/// 2-D graph search, bytes per node besides its checkpoints, and per footprint point.
const NODE_BYTES_2D: f64 = 100.0;
const NODE_BYTES_2D_PER_POINT: f64 = 2.0;
/// 2-D: checkpoint bytes per node and grid point (a checkpoint of n 40-byte entries every 8
/// levels: 2-D trees are deep), up to the tree's budget of 6M entries.
const CHECKPOINT_BYTES_PER_NODE_POINT: f64 = 5.0;
const CHECKPOINT_BUDGET_BYTES: f64 = 6.0e6 * 40.0;
/// 3-D graph search, bytes per node and footprint point: the first 1e4 nodes, then every
/// node after them (deeper trees keep checkpoints too). Fitted to tumor-3d (footprint 21
/// points): 37 MiB at k_F = 1e4, 0.7 GiB at 1e5.
const NODE_BYTES_3D_PER_POINT: f64 = 140.0;
const NODE_BYTES_3D_PER_POINT_DEEP: f64 = 380.0;
const SHALLOW_NODES_3D: f64 = 1.0e4;
/// Seconds per node of a graph-search round (22-47 us measured, 2-D and 3-D).
const NODE_S: f64 = 45.0e-6;
/// Bytes per beam-point pair the nonlinear planner holds (its QP's matrix and factor):
/// 2-D grids give each candidate cut more pairs to couple with than 3-D ones.
const PAIR_BYTES_2D: f64 = 1400.0;
const PAIR_BYTES_3D: f64 = 450.0;
/// Seconds per beam-point pair of a nonlinear round (27-66 us measured).
const PAIR_S: f64 = 60.0e-6;
/// Share of k_F a search grows after a debulk before it gives up (most children of the
/// debulked state violate): measured, the hybrid's peak is the nonlinear round's (tumor-3d
/// default 78 MiB against 0.7 GiB for the search alone at the same k_F).
const HYBRID_TREE_SHARE: f64 = 0.1;
/// Bytes per grid point that any plan holds (problem, surfaces, metrics, the result).
const POINT_BYTES: f64 = 600.0;
/// The process's own resident memory whatever the job (measured: 7.9 MiB for a tiny one).
const BASE_BYTES: f64 = 8.0 * 1024.0 * 1024.0;

/// What a job is estimated to cost.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Estimate {
    /// Peak memory of the plan, bytes.
    pub memory_bytes: u64,
    /// Time of one planning round on one core, s (a feed-forward plan runs rounds until it
    /// converges, a feedback plan one per cut).
    pub seconds: f64,
    /// The request field that drives the memory most: the one to lower when it is too much.
    #[serde(skip)]
    pub driver: &'static str,
}

/// Points one crater covers at most (the box count of the planner's reach).
fn footprint(problem: &Problem, u: f64) -> f64 {
    (estimated_pairs(problem, u) / problem.len().max(1) as f64).max(1.0)
}

/// One graph-search round of k_F nodes: (bytes, seconds).
fn graph_round(problem: &Problem, k_f: usize, lead: f64) -> (f64, f64) {
    let n = problem.len() as f64;
    let k = footprint(problem, lead);
    let nodes = k_f as f64;
    let bytes = if problem.is_3d() {
        let shallow = nodes.min(SHALLOW_NODES_3D);
        k * (shallow * NODE_BYTES_3D_PER_POINT + (nodes - shallow) * NODE_BYTES_3D_PER_POINT_DEEP)
    } else {
        let checkpoints =
            (nodes * n * CHECKPOINT_BYTES_PER_NODE_POINT).min(CHECKPOINT_BUDGET_BYTES);
        nodes * (NODE_BYTES_2D + k * NODE_BYTES_2D_PER_POINT) + checkpoints
    };
    (bytes, nodes * NODE_S)
}

/// One nonlinear round: (bytes, seconds).
fn nonlinear_round(problem: &Problem, u: f64) -> (f64, f64) {
    let pairs = estimated_pairs(problem, u);
    let per_pair = if problem.is_3d() {
        PAIR_BYTES_3D
    } else {
        PAIR_BYTES_2D
    };
    (pairs * per_pair, pairs * PAIR_S)
}

/// The estimate of a validated job.
pub fn estimate(job: &ValidJob) -> Estimate {
    let p = &job.problem;
    let exec = match job.mode {
        Mode::Feedforward => Execution::AllCuts,
        Mode::Feedback => Execution::FirstCutOnly,
    };
    let lambda = job.planner.horizon().lambda;
    let (bytes, seconds, driver) = match &job.planner {
        PlannerSpec::GraphSearch(g) => {
            let lead = policy::lead_robust(g.lead_robust, exec);
            let k_f = g.k_f.unwrap_or(DEFAULT_K_F);
            match policy::debulk(g, p, lambda, lead, exec) {
                Debulk::None => {
                    let (gb, gs) = graph_round(p, k_f, lead);
                    (gb, gs, "planner.k_f")
                }
                Debulk::NonlinearOpt => {
                    let share = (k_f as f64 * HYBRID_TREE_SHARE).ceil() as usize;
                    let (gb, gs) = graph_round(p, share, lead);
                    let nlp = hybrid::debulk_params(g, lambda, Some(lead));
                    let u = nlp.robust.unwrap_or(0.0).max(lead);
                    let (nb, ns) = nonlinear_round(p, u);
                    if nb > gb {
                        (nb, gs + ns, "problem.grid")
                    } else {
                        (gb, gs + ns, "planner.k_f")
                    }
                }
            }
        }
        PlannerSpec::NonlinearOpt(n) => {
            let lead = policy::lead_robust(n.lead_robust, exec);
            let u = n.robust.unwrap_or(0.0).max(lead);
            let (nb, ns) = nonlinear_round(p, u);
            (nb, ns, "problem.grid")
        }
    };
    let total = BASE_BYTES + p.len() as f64 * POINT_BYTES + bytes;
    Estimate {
        memory_bytes: total.min(u64::MAX as f64) as u64,
        seconds,
        driver,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::PlanJob;
    use crate::model::problem::from_value;
    use serde_json::json;

    fn est(v: serde_json::Value) -> Estimate {
        let job: PlanJob = from_value(v).unwrap();
        estimate(&job.validate().unwrap())
    }

    #[test]
    fn memory_grows_with_k_f_and_names_it() {
        let small = est(json!({"scenario": "two-cut",
            "planner": {"kind": "graph-search", "k_f": 1000, "debulk": "none"}}));
        let big = est(json!({"scenario": "two-cut",
            "planner": {"kind": "graph-search", "k_f": 1000000, "debulk": "none"}}));
        assert!(big.memory_bytes > 10 * (small.memory_bytes - BASE_BYTES as u64));
        assert!(big.seconds > 100.0 * small.seconds);
        assert_eq!(big.driver, "planner.k_f");
    }

    #[test]
    fn a_3d_problem_costs_more_than_a_2d_one() {
        let flat = est(json!({"scenario": "two-cut"}));
        let tumour = est(json!({"scenario": "tumor-3d"}));
        assert!(tumour.memory_bytes > flat.memory_bytes);
    }
}
