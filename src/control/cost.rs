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
//!   Each start runs in parallel with its own QP workspace, so memory and time grow with
//!   `starts` (the hybrid's debulk runs one, the planner alone two).
//! - Hybrid (a graph search that debulks): the nonlinear round, then the search, which
//!   gives up after about a tenth of k_F (most children of a debulked state violate); the
//!   peak is the larger of the two, the time their sum.
//! - Feedback plans one round per decision; rounds run one after another, so the peak is
//!   one round's, whatever the number of rounds or cuts. Which round depends on
//!   `observe_every`: a one-cut decision plans as feedback (the search alone by default,
//!   only its first cut runs), a batch decision as feed-forward (the hybrid by default,
//!   every cut runs), both with the lead box widened to the identification's prior box.
//!   The 3-D default runs both kinds (single cuts until the estimate settles, then
//!   batches): the larger peak.

use serde::Serialize;

use super::{Mode, Observe, ValidJob};
use crate::model::problem::{FieldError, ValidationError};
use crate::model::Problem;
use crate::planner::graph::{Debulk, DEFAULT_K_F};
use crate::planner::nonlinear::params::{estimated_pairs, DEFAULT_STARTS};
use crate::planner::policy::{self, Execution};
use crate::planner::{hybrid, PlannerSpec};

/// 2-D graph search, bytes per node besides its checkpoints, and per footprint point.
const NODE_BYTES_2D: f64 = 100.0;
const NODE_BYTES_2D_PER_POINT: f64 = 2.0;
/// 2-D: checkpoint bytes per node and grid point (a checkpoint of n 40-byte entries every 8
/// levels: 2-D trees are deep), up to the tree's budget of 6M entries.
const CHECKPOINT_BYTES_PER_NODE_POINT: f64 = 5.0;
const CHECKPOINT_BUDGET_BYTES: f64 = 6.0e6 * 40.0;
/// 3-D graph search, bytes per node and footprint point. Fitted to one tumor-3d round
/// (footprint 21 points; peak RSS 36.6 MiB at k_F = 1e4, 91.9 MiB at 3e4, 266 MiB at 1e5
/// with the identifying lead box): since the overlay stopped copying, deeper trees cost
/// no more per node (before, 0.7 GiB at 1e5).
const NODE_BYTES_3D_PER_POINT: f64 = 140.0;
/// Seconds per node of a graph-search round (22-47 us measured, 2-D and 3-D).
const NODE_S: f64 = 45.0e-6;
/// Bytes per beam-point pair the nonlinear planner holds (its QP's matrix and factor) with
/// its default starts ([`DEFAULT_STARTS`], in parallel, a workspace each; fewer starts
/// hold proportionally less): 2-D grids give each candidate cut more pairs to couple with
/// than 3-D ones.
const PAIR_BYTES_2D: f64 = 1400.0;
const PAIR_BYTES_3D: f64 = 450.0;
/// Seconds per beam-point pair of a nonlinear round with the default starts (27-66 us
/// measured).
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
        k * nodes * NODE_BYTES_3D_PER_POINT
    } else {
        let checkpoints =
            (nodes * n * CHECKPOINT_BYTES_PER_NODE_POINT).min(CHECKPOINT_BUDGET_BYTES);
        nodes * (NODE_BYTES_2D + k * NODE_BYTES_2D_PER_POINT) + checkpoints
    };
    (bytes, nodes * NODE_S)
}

/// One nonlinear round of `starts` starts: (bytes, seconds).
fn nonlinear_round(problem: &Problem, u: f64, starts: usize) -> (f64, f64) {
    let pairs = estimated_pairs(problem, u);
    let per_pair = if problem.is_3d() {
        PAIR_BYTES_3D
    } else {
        PAIR_BYTES_2D
    };
    let share = starts.max(1) as f64 / DEFAULT_STARTS as f64;
    (pairs * per_pair * share, pairs * PAIR_S * share)
}

/// One round of `spec` planned for execution `exec`: (bytes, seconds, the field to lower).
fn round(p: &Problem, spec: &PlannerSpec, exec: Execution) -> (f64, f64, &'static str) {
    let lambda = spec.horizon().lambda;
    match spec {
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
                    let (nb, ns) = nonlinear_round(p, u, hybrid::DEBULK_STARTS);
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
            let starts = n.starts.unwrap_or(DEFAULT_STARTS);
            let (nb, ns) = nonlinear_round(p, u, starts);
            (nb, ns, "problem.grid")
        }
    }
}

/// The decisions a feedback job runs, as (spec, execution) pairs: one-cut decisions plan
/// for their first cut only, batch decisions (`observe_every` above 1, or the 3-D default
/// once settled) plan a feed-forward round. With identification the lead box is widened
/// to the prior box, the widest the credible box gets ([`super::feedback`]).
fn feedback_rounds(job: &ValidJob) -> Vec<(PlannerSpec, Execution)> {
    let spec = match &job.identify {
        Some(id) => job.planner.with_lead_robust_at_least(id.uncertainty),
        None => job.planner.clone(),
    };
    let (one, batch) = match job.observe {
        Observe::Every(1) => (true, false),
        Observe::Every(_) => (false, true),
        Observe::Settled => (true, true),
    };
    let mut out = Vec::new();
    if one {
        out.push((spec.clone(), Execution::FirstCutOnly));
    }
    if batch {
        out.push((spec, Execution::AllCuts));
    }
    out
}

/// The estimate of a validated job.
fn mib(b: u64) -> String {
    format!("{:.0} MiB", b as f64 / f64::from(1 << 20))
}

/// The job's estimate, or an error naming the field that drives its memory when it is over
/// `max_bytes` (the field to lower, with the estimate and the limit in the message). The
/// one gate the service (422) and the command line (exit status 2) share.
pub fn admit(job: &ValidJob, max_bytes: u64) -> Result<Estimate, ValidationError> {
    let e = estimate(job);
    if e.memory_bytes <= max_bytes {
        return Ok(e);
    }
    Err(ValidationError {
        errors: vec![FieldError {
            field: e.driver.to_string(),
            message: format!(
                "the job is estimated to need {} of memory at peak (and {:.0} s), over the \
                 limit of {} (--max-job-memory): lower {}",
                mib(e.memory_bytes),
                e.seconds,
                mib(max_bytes),
                e.driver
            ),
        }],
    })
}

pub fn estimate(job: &ValidJob) -> Estimate {
    let p = &job.problem;
    let (bytes, seconds, driver) = match job.mode {
        Mode::Feedforward => round(p, &job.planner, Execution::AllCuts),
        Mode::Feedback => feedback_rounds(job)
            .iter()
            .map(|(spec, exec)| round(p, spec, *exec))
            .fold(
                (0.0, 0.0, "planner.k_f"),
                |a, b| if b.0 > a.0 { b } else { a },
            ),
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

    /// A feedback job is sized by the decisions it runs: batches plan as feed-forward (the
    /// hybrid), single cuts as the search alone; the 3-D default runs both, so the larger.
    #[test]
    fn feedback_is_sized_by_the_decisions_observe_every_runs() {
        let fb = |observe: serde_json::Value| {
            est(
                json!({"scenario": "tumor-3d", "planner": {"kind": "graph-search"},
                "control": {"mode": "feedback", "observe_every": observe}}),
            )
        };
        let single = fb(json!(1));
        let batches = fb(json!(50));
        let default = fb(serde_json::Value::Null);
        let ff = est(json!({"scenario": "tumor-3d"}));
        assert!(
            batches.memory_bytes < single.memory_bytes / 2,
            "{batches:?} {single:?}"
        );
        assert_eq!(
            default.memory_bytes,
            single.memory_bytes.max(batches.memory_bytes)
        );
        // A batch is a feed-forward round, its lead box widened to the prior box: at least
        // the feed-forward hybrid's.
        assert!(
            batches.memory_bytes >= ff.memory_bytes,
            "{batches:?} {ff:?}"
        );
        assert_eq!(batches.driver, "problem.grid");
        assert_eq!(single.driver, "planner.k_f");
    }

    /// The hybrid's debulk runs one start, the nonlinear planner alone two: about half the
    /// QP memory.
    #[test]
    fn the_nonlinear_memory_follows_its_starts() {
        let base = est(json!({"scenario": "tumor-3d", "planner": {"kind": "nonlinear-opt"}}));
        let one = est(json!({"scenario": "tumor-3d",
            "planner": {"kind": "nonlinear-opt", "starts": 1}}));
        let hybrid = est(json!({"scenario": "tumor-3d"}));
        let fixed = BASE_BYTES as u64 + 10_000 * POINT_BYTES as u64;
        let (two, one_start) = (
            (base.memory_bytes - fixed) as f64,
            (one.memory_bytes - fixed) as f64,
        );
        assert!((two / one_start - 2.0).abs() < 1e-6, "{base:?} {one:?}");
        assert_eq!(hybrid.memory_bytes, one.memory_bytes);
    }

    #[test]
    fn a_3d_problem_costs_more_than_a_2d_one() {
        let flat = est(json!({"scenario": "two-cut"}));
        let tumour = est(json!({"scenario": "tumor-3d"}));
        assert!(tumour.memory_bytes > flat.memory_bytes);
    }
}
