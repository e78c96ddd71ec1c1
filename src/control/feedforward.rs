//! Feed-forward control (docs/model.md, "Receding horizon"): plan on the nominal model from
//! the predicted state, round after round, until a round gains less than eps_c of the
//! initial C* or a budget is spent; then execute every planned cut, without correction, on
//! the plant (the nominal model when the job names none).
//!
//! With `planner.robust: u` (either planner) the loop also carries the state the box's low
//! corner reaches (the *shadow*, [`crate::planner::robust`]): each round plans with it and
//! keeps only the prefix of its cuts that leaves the shadow above the floor, so the whole
//! open-loop plan, not just each round, is safe for every tissue in the box. A round whose
//! first cut is unsafe ends the plan (converged: no safe cut is left).

use super::{StopReason, ValidJob};
use crate::metrics;
use crate::model::{Cut, Surface};
use crate::planner::policy::{self, Execution};
use crate::planner::robust;
use crate::planner::{Progress, Steering};

/// What a feed-forward run did.
pub struct Run {
    pub cuts: Vec<Cut>,
    /// The plant's surface after every cut.
    pub truth: Surface,
    pub rounds: usize,
    pub work: u64,
    pub stop: StopReason,
}

/// Plans round after round on the nominal model, then executes the plan on the plant.
pub fn run(job: &ValidJob, steer: &Steering) -> Run {
    let p = &job.problem;
    let h = job.planner.horizon();
    let planner = policy::resolve(&job.planner, p, Execution::AllCuts);
    let start = p.initial_surface();
    let c0 = metrics::cost(p, &start, h.lambda);
    let mut progress = Progress {
        round: 0,
        nodes_expanded: 0,
        best_cost: c0,
        cuts: 0,
    };
    let mut cuts: Vec<Cut> = Vec::new();
    let mut state = start.clone();
    let mut cost = c0;
    let worst = job.planner.robust().map(|u| p.tissue.low_corner(u));
    let mut shadow = start.clone();
    let stop = loop {
        if steer.cancelled() {
            break StopReason::stopped(steer);
        }
        if progress.round >= h.max_rounds {
            break StopReason::MaxRounds;
        }
        progress.round += 1;
        let mut r = planner.plan_round_shadowed(
            p,
            &state,
            &shadow,
            job.seed,
            progress.round,
            steer,
            progress,
        );
        if let Some(w) = &worst {
            let (k, _) = robust::safe_prefix(p, &shadow, &r.cuts, w);
            if k < r.cuts.len() {
                r.cuts.truncate(k);
                r.state = state.clone();
                r.state.apply_all(&r.cuts, &p.tissue, &p.laser);
                r.cost = metrics::cost(p, &r.state, h.lambda);
            }
        }
        progress.nodes_expanded += r.work;
        let improvement = cost - r.cost;
        if !r.cuts.is_empty() && r.cost <= cost {
            let room = h.max_cuts - cuts.len();
            if let Some(w) = &worst {
                let kept = &r.cuts[..r.cuts.len().min(room)];
                shadow.apply_all(kept, w, &p.laser);
            }
            if r.cuts.len() > room {
                // Keep the first `room` cuts and re-simulate the state they reach.
                cuts.extend_from_slice(&r.cuts[..room]);
                state.apply_all(&r.cuts[..room], &p.tissue, &p.laser);
                cost = metrics::cost(p, &state, h.lambda);
            } else {
                cuts.extend_from_slice(&r.cuts);
                state = r.state;
                cost = r.cost;
            }
        }
        progress.best_cost = cost;
        progress.cuts = cuts.len();
        tracing::debug!(
            round = progress.round,
            cuts = cuts.len(),
            added = r.cuts.len(),
            cost,
            improvement,
            work = r.work,
            "feed-forward round"
        );
        (steer.progress)(&progress);
        if steer.cancelled() {
            break StopReason::stopped(steer);
        }
        if cuts.len() >= h.max_cuts {
            break StopReason::MaxCuts;
        }
        if improvement < h.eps_c * c0 {
            break StopReason::Converged;
        }
    };
    // The planner holds its last round's allocations (a tumor-3d search, hundreds of MB).
    drop(planner);
    let truth = match &job.plant {
        None => state,
        Some(plant) => cuts
            .iter()
            .enumerate()
            .fold(start, |s, (k, c)| plant.execute(&s, c, k)),
    };
    Run {
        cuts,
        truth,
        rounds: progress.round,
        work: progress.nodes_expanded,
        stop,
    }
}
