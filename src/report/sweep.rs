//! `bench --feedback-sweep`: identifying feedback against plants off nominal in beta and phi,
//! with and without sensor noise, both planners, on the 2-D scenarios and on a problem no
//! fixture holds (an asymmetric two-lobe basin). Prints one row per run: violating points
//! of the plant's true surface, MSE, MSE over the same planner's nominal MSE (feedback on the
//! exact nominal plant, no noise, no identification: `identify: false`, the same planner,
//! budget and seed), and the estimate's relative error once 5 cuts have been executed.
//! Figures are printed, never asserted.

use serde_json::{json, Value};

use super as report;
use crate::control::PlanResult;
use crate::model::problem::from_value;

/// What the sweep runs.
pub struct Sweep {
    /// Relative offsets of the plant's beta and phi from nominal (each, independently).
    pub offsets: Vec<f64>,
    pub noises: Vec<f64>,
    /// Graph search tree size per decision.
    pub k_f: usize,
    /// Cut budget of every run.
    pub max_cuts: usize,
    pub seed: u64,
}

/// The 2-D problem no fixture holds: 80 points on [-4.5, 4.5], a deep lobe at x = 0.7 and a
/// shallow narrow one at x = -2.2, the floor 0.3 mm below the objective.
pub fn unseen_problem() -> Value {
    let n = 80;
    let xs: Vec<f64> = (0..n)
        .map(|i| -4.5 + 9.0 * i as f64 / (n - 1) as f64)
        .collect();
    let zd: Vec<f64> = xs
        .iter()
        .map(|x| {
            let a = -1.6 * (-((x - 0.7) / 1.8).powi(2)).exp();
            let b = -0.6 * (-((x + 2.2) / 0.8).powi(2)).exp();
            let d = a + b;
            // Keep far tissue untouched: below 0.05 mm deep, the objective is the surface.
            if d > -0.05 {
                0.0
            } else {
                d
            }
        })
        .collect();
    let zc: Vec<f64> = zd.iter().map(|z| z - 0.3).collect();
    json!({"grid": {"x": xs}, "objective": zd, "constraint": zc,
           "tissue": {"beta": 2.995, "phi": 1.939}})
}

fn planner(kind: &str, k_f: usize, max_cuts: usize) -> Value {
    match kind {
        "graph-search" => json!({"kind": "graph-search", "k_f": k_f, "max_cuts": max_cuts}),
        _ => json!({"kind": "nonlinear-opt", "max_cuts": max_cuts}),
    }
}

fn with_problem(mut job: Value, name: &str) -> Value {
    if name == "unseen" {
        job["problem"] = unseen_problem();
    } else {
        job["scenario"] = json!(name);
    }
    job
}

fn run_json(job: Value) -> PlanResult {
    report::run(&from_value(job).expect("a well-formed sweep job"))
}

/// Runs the sweep and prints its table.
pub fn run(s: &Sweep) {
    let scenarios = ["square-well", "sawtooth", "two-cut", "unseen"];
    let planners = ["graph-search", "nonlinear-opt"];
    let (b0, p0) = (2.995, 1.939);
    println!(
        "feedback sweep: identify on, graph k_f {}, max_cuts {}, seed {}; offsets {:?}, noise {:?}",
        s.k_f, s.max_cuts, s.seed, s.offsets, s.noises
    );
    println!(
        "{:<12} {:<13} {:>6} {:>6} {:>6} | {:>4} {:>5} {:>10} {:>8} {:>9} {:>7}",
        "scenario",
        "planner",
        "dbeta",
        "dphi",
        "noise",
        "viol",
        "cuts",
        "MSE",
        "MSE/nom",
        "err@5",
        "s"
    );
    let mut worst = (0usize, 0.0f64, 0.0f64);
    for sc in scenarios {
        for pl in planners {
            let pj = planner(pl, s.k_f, s.max_cuts);
            let nominal = run_json(with_problem(
                json!({"planner": pj, "seed": s.seed,
                       "control": {"mode": "feedback", "identify": false}}),
                sc,
            ));
            let nom = nominal.metrics.mse;
            println!(
                "{:<12} {:<13} {:>6} {:>6} {:>6} | {:>4} {:>5} {:>10.3e} {:>8} {:>9} {:>7.1}",
                sc,
                pl,
                "nom",
                "nom",
                "0",
                nominal.metrics.violating_points,
                nominal.cuts.len(),
                nom,
                "1.00",
                "-",
                nominal.stats.runtime_s
            );
            for &db in &s.offsets {
                for &dp in &s.offsets {
                    for &noise in &s.noises {
                        let (beta, phi) = (b0 * (1.0 + db), p0 * (1.0 + dp));
                        let job = with_problem(
                            json!({"planner": pj, "seed": s.seed,
                                   "control": {"mode": "feedback", "identify": true,
                                       "plant": {"beta": beta, "phi": phi, "noise_std": noise}}}),
                            sc,
                        );
                        let r = run_json(job);
                        let err5 = r.identification.as_ref().and_then(|id| {
                            let h = id.history.iter().find(|h| h.cuts == 5)?;
                            Some((h.beta / beta - 1.0).abs().max((h.phi / phi - 1.0).abs()))
                        });
                        let m = &r.metrics;
                        let ratio = m.mse / nom.max(f64::MIN_POSITIVE);
                        worst.0 = worst.0.max(m.violating_points);
                        worst.1 = worst.1.max(ratio);
                        worst.2 = worst.2.max(err5.unwrap_or(0.0));
                        println!(
                            "{:<12} {:<13} {:>+6.0} {:>+6.0} {:>6} | {:>4} {:>5} {:>10.3e} {:>8.2} {:>9} {:>7.1}",
                            sc,
                            pl,
                            100.0 * db,
                            100.0 * dp,
                            noise,
                            m.violating_points,
                            r.cuts.len(),
                            m.mse,
                            ratio,
                            err5.map_or("-".to_string(), |e| format!("{:.2}%", 100.0 * e)),
                            r.stats.runtime_s
                        );
                    }
                }
            }
        }
    }
    println!(
        "worst: {} violating points, MSE / nominal {:.2}, estimate error after 5 cuts {:.2}%",
        worst.0,
        worst.1,
        100.0 * worst.2
    );
}
