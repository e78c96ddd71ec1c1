//! `bench --out-of-class`: identifying feedback against plants whose crater shape differs
//! from the laser's (spot w off by -20 % to +20 %, super-Gaussian order 1.5 and 2), beta
//! and phi 5 % below nominal, noise 0.01 mm, both planners, the canonical 2-D scenarios,
//! small budgets. One row per run: violating points of the true surface, MSE against the
//! same planner's nominal feedback (exact plant, `identify: false`, same budget and seed),
//! the model check's last status and its first mismatch (observation), and the shape the
//! estimator ended with. Then the worst row of each target. Figures are printed, never
//! asserted.

use serde_json::json;

use crate::control::{feedback, PlanJob, ValidJob};
use crate::metrics;
use crate::model::problem::from_value;
use crate::planner::unsteered;

/// The plants of the sweep: (label, w relative to the laser's, order).
pub const PLANTS: [(&str, f64, f64); 6] = [
    ("w -20%", 0.8, 1.0),
    ("w -10%", 0.9, 1.0),
    ("w +10%", 1.1, 1.0),
    ("w +20%", 1.2, 1.0),
    ("P 1.5", 1.0, 1.5),
    ("P 2", 1.0, 2.0),
];
const SCENARIOS: [&str; 3] = ["two-cut", "square-well", "sawtooth"];
const PLANNERS: [&str; 2] = ["nonlinear-opt", "graph-search"];

fn job(
    scenario: &str,
    planner: &str,
    control: serde_json::Value,
    k_f: usize,
    cuts: usize,
) -> ValidJob {
    let planner = match planner {
        "graph-search" => json!({"kind": "graph-search", "k_f": k_f, "max_cuts": cuts}),
        _ => json!({"kind": "nonlinear-opt", "max_cuts": cuts}),
    };
    let j: PlanJob = from_value(json!({"scenario": scenario, "planner": planner,
        "control": control, "seed": 1}))
    .expect("a well-formed sweep job");
    j.validate().expect("a valid sweep job")
}

struct Row {
    label: String,
    violating: usize,
    ratio: f64,
    first: Option<usize>,
}

/// Runs the sweep and prints its table.
pub fn run(k_f: usize, max_cuts: usize) {
    println!("== out-of-class plants: beta -5 %, phi -5 %, noise 0.01 mm, k_f {k_f}, max_cuts {max_cuts}, seed 1 ==");
    println!(
        "{:<12} {:<14} {:<7} {:>5} {:>10} {:>7} {:>10} {:>6} {:>7} {:>6} {:>5}",
        "scenario", "planner", "plant", "viol", "mse", "ratio", "check", "first", "cuts", "w", "P"
    );
    let mut rows = Vec::new();
    for scenario in SCENARIOS {
        for planner in PLANNERS {
            let nominal = job(
                scenario,
                planner,
                json!({"mode": "feedback", "identify": false}),
                k_f,
                max_cuts,
            );
            let base = unsteered(|s| crate::control::run_plan(&nominal, s))
                .metrics
                .mse;
            for (label, w_rel, order) in PLANTS {
                let w = nominal.problem.laser.w * w_rel;
                let mut v = job(
                    scenario,
                    planner,
                    json!({"mode": "feedback",
                           "plant": {"beta": 2.995 * 0.95, "phi": 1.939 * 0.95, "w": w,
                                     "noise_std": 0.01}}),
                    k_f,
                    max_cuts,
                );
                if let Some(p) = &mut v.plant {
                    p.laser.order = order;
                }
                let r = unsteered(|s| feedback::run(&v, s));
                let p = &v.problem;
                let m = metrics::evaluate(p, &p.initial_surface(), &r.truth, 2.0);
                let ratio = m.mse / base.max(5e-4 / 3.0);
                let shape = r.identification.as_ref().and_then(|i| i.shape);
                println!(
                    "{:<12} {:<14} {:<7} {:>5} {:>10.3e} {:>7.2} {:>10} {:>6} {:>7} {:>6.3} {:>5.1}",
                    scenario,
                    planner,
                    label,
                    m.violating_points,
                    m.mse,
                    ratio,
                    format!("{:?}", r.model_check.status).to_lowercase(),
                    r.first_mismatch.map_or("never".into(), |k| k.to_string()),
                    r.cuts.len(),
                    shape.map_or(f64::NAN, |s| s.w),
                    shape.map_or(f64::NAN, |s| s.order),
                );
                rows.push(Row {
                    label: format!("{scenario} {planner} {label}"),
                    violating: m.violating_points,
                    ratio,
                    first: r.first_mismatch,
                });
            }
        }
    }
    println!("-- worst rows (targets: 0 violating; MSE <= 3x nominal or 5e-4; mismatch within 10 cuts) --");
    if let Some(r) = rows.iter().max_by_key(|r| r.violating) {
        println!("violating points: {} ({})", r.violating, r.label);
    }
    if let Some(r) = rows.iter().max_by(|a, b| a.ratio.total_cmp(&b.ratio)) {
        println!("MSE ratio: {:.2} ({})", r.ratio, r.label);
    }
    if let Some(r) = rows.iter().max_by_key(|r| r.first.unwrap_or(usize::MAX)) {
        let f = r.first.map_or("never".into(), |k| k.to_string());
        println!("first mismatch: {f} ({})", r.label);
    }
}
