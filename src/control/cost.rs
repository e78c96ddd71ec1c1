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
//!   moved (40-byte entries, about the crater's footprint) and, every 8 levels, a checkpoint
//!   of the whole overlay (n points, at most 6M entries in all). Time: expansions (about 12
//!   per node) times the cost of one, which grows with the footprint.
//! - Nonlinear: one variable per candidate cut, the QP's matrix holding every beam-point
//!   pair (bounded by the planner's own `max_pairs` check): memory and time grow with the
//!   pairs, time faster (n^2 to n^2.5 in README's table).
//! - Hybrid (a graph search that debulks): the nonlinear round, then the search; the peak
//!   is the larger of the two, the time their sum.
//! - Feedback plans one round per cut; rounds run one after another, so the peak is one
//!   round's, whatever the number of rounds or cuts.

use serde::Serialize;

use super::{Mode, ValidJob};
use crate::model::Problem;
use crate::planner::graph::{Debulk, DEFAULT_K_F};
use crate::planner::nonlinear::params::estimated_pairs;
use crate::planner::policy::{self, Execution};
use crate::planner::{hybrid, PlannerSpec};

/// Bytes of one tree entry (a moved point: position, error, index).
const ENTRY_BYTES: f64 = 40.0;
/// Bytes of one tree node besides its entries (the node, its weight, its children list).
const NODE_BYTES: f64 = 96.0;
/// Checkpoint entries a round may hold (the tree's own budget).
const CHECKPOINT_ENTRIES: f64 = 6.0e6;
/// Levels between checkpoints.
const CHECKPOINT_EVERY: f64 = 8.0;
/// Expansions per node kept (most children violate the floor and are dropped).
const EXPANSIONS_PER_NODE: f64 = 12.0;
/// Seconds of one expansion per point of the crater's footprint (README: about 0.8 us on
/// two-cut, whose footprint is a few points).
const EXPANSION_S_PER_POINT: f64 = 0.15e-6;
/// Bytes per beam-point pair the nonlinear planner holds (matrix entries, their index and
/// the QP's factor).
const PAIR_BYTES: f64 = 160.0;
/// Seconds per beam-point pair and trust-region step, times the steps of a round.
const PAIR_S: f64 = 2.5e-6;
/// Bytes per grid point that any plan holds (problem, surfaces, metrics, the result).
const POINT_BYTES: f64 = 600.0;
/// What a plan holds whatever its size (buffers, thread stacks of the pool).
const BASE_BYTES: f64 = 4.0 * 1024.0 * 1024.0;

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
    let checkpoints = (nodes / CHECKPOINT_EVERY * n).min(CHECKPOINT_ENTRIES);
    let bytes = nodes * (NODE_BYTES + k * ENTRY_BYTES) + checkpoints * ENTRY_BYTES;
    let seconds = nodes * EXPANSIONS_PER_NODE * EXPANSION_S_PER_POINT * (k + 4.0);
    (bytes, seconds)
}

/// One nonlinear round: (bytes, seconds).
fn nonlinear_round(problem: &Problem, u: f64) -> (f64, f64) {
    let pairs = estimated_pairs(problem, u);
    let candidates = problem.len() as f64;
    (pairs * PAIR_BYTES, pairs * PAIR_S * candidates.sqrt())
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
            let (gb, gs) = graph_round(p, k_f, lead);
            match policy::debulk(g, p, lambda, lead, exec) {
                Debulk::None => (gb, gs, "planner.k_f"),
                Debulk::NonlinearOpt => {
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
