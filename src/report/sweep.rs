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
    /// Seeds of every row: a row's figures are over all of them.
    pub seeds: Vec<u64>,
    /// Scenario names ([`SCENARIOS`]).
    pub scenarios: Vec<String>,
    /// Planner kinds ([`PLANNERS`]).
    pub planners: Vec<String>,
}

/// The scenarios the sweep knows: the canonical 2-D ones and [`unseen_problem`].
pub const SCENARIOS: [&str; 4] = ["square-well", "sawtooth", "two-cut", "unseen"];
/// The planners the sweep runs.
pub const PLANNERS: [&str; 2] = ["graph-search", "nonlinear-opt"];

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

/// One row's figures over the sweep's seeds.
struct Row {
    violating: usize,
    cuts: f64,
    mse: f64,
    /// The worst estimate error once 5 cuts ran (None without identification history).
    err5: Option<f64>,
    seconds: f64,
}

/// Runs `job` once per seed and sums the figures (MSE and cuts as means).
fn run_row(job: &Value, seeds: &[u64], truth: Option<(f64, f64)>) -> Row {
    let mut row = Row {
        violating: 0,
        cuts: 0.0,
        mse: 0.0,
        err5: None,
        seconds: 0.0,
    };
    for &seed in seeds {
        let mut j = job.clone();
        j["seed"] = json!(seed);
        let r = run_json(j);
        row.violating += r.metrics.violating_points;
        row.cuts += r.cuts.len() as f64 / seeds.len() as f64;
        row.mse += r.metrics.mse / seeds.len() as f64;
        row.seconds += r.stats.runtime_s;
        if let (Some((beta, phi)), Some(id)) = (truth, r.identification.as_ref()) {
            if let Some(h) = id.history.iter().find(|h| h.cuts == 5) {
                let e = (h.beta / beta - 1.0).abs().max((h.phi / phi - 1.0).abs());
                row.err5 = Some(row.err5.map_or(e, |w: f64| w.max(e)));
            }
        }
    }
    row
}

/// Runs the sweep and prints its table; refuses scenario or planner names it does not know.
pub fn run(s: &Sweep) -> Result<(), String> {
    for sc in &s.scenarios {
        if !SCENARIOS.contains(&sc.as_str()) {
            return Err(format!(
                "unknown sweep scenario {sc:?}; known: {SCENARIOS:?}"
            ));
        }
    }
    for pl in &s.planners {
        if !PLANNERS.contains(&pl.as_str()) {
            return Err(format!("unknown sweep planner {pl:?}; known: {PLANNERS:?}"));
        }
    }
    if s.seeds.is_empty() {
        return Err("the sweep needs at least one seed".into());
    }
    let (b0, p0) = (2.995, 1.939);
    println!(
        "feedback sweep: identify on, graph k_f {}, max_cuts {}, seeds {:?}; offsets {:?}, noise {:?}",
        s.k_f, s.max_cuts, s.seeds, s.offsets, s.noises
    );
    if s.seeds.len() > 1 {
        println!(
            "(each row over {} seeds: mean MSE, MSE/nom = mean over mean of the nominal plans on the same seeds, viol summed, err@5 the worst, s summed)",
            s.seeds.len()
        );
    }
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
    for sc in &s.scenarios {
        for pl in &s.planners {
            let pj = planner(pl, s.k_f, s.max_cuts);
            let nominal = run_row(
                &with_problem(
                    json!({"planner": pj, "control": {"mode": "feedback", "identify": false}}),
                    sc,
                ),
                &s.seeds,
                None,
            );
            let nom = nominal.mse;
            println!(
                "{:<12} {:<13} {:>6} {:>6} {:>6} | {:>4} {:>5.0} {:>10.3e} {:>8} {:>9} {:>7.1}",
                sc,
                pl,
                "nom",
                "nom",
                "0",
                nominal.violating,
                nominal.cuts,
                nom,
                "1.00",
                "-",
                nominal.seconds
            );
            for &db in &s.offsets {
                for &dp in &s.offsets {
                    for &noise in &s.noises {
                        let (beta, phi) = (b0 * (1.0 + db), p0 * (1.0 + dp));
                        let job = with_problem(
                            json!({"planner": pj,
                                   "control": {"mode": "feedback", "identify": true,
                                       "plant": {"beta": beta, "phi": phi, "noise_std": noise}}}),
                            sc,
                        );
                        let r = run_row(&job, &s.seeds, Some((beta, phi)));
                        let ratio = r.mse / nom.max(f64::MIN_POSITIVE);
                        worst.0 = worst.0.max(r.violating);
                        worst.1 = worst.1.max(ratio);
                        worst.2 = worst.2.max(r.err5.unwrap_or(0.0));
                        println!(
                            "{:<12} {:<13} {:>+6.0} {:>+6.0} {:>6} | {:>4} {:>5.0} {:>10.3e} {:>8.2} {:>9} {:>7.1}",
                            sc,
                            pl,
                            100.0 * db,
                            100.0 * dp,
                            noise,
                            r.violating,
                            r.cuts,
                            r.mse,
                            ratio,
                            r.err5.map_or("-".to_string(), |e| format!("{:.2}%", 100.0 * e)),
                            r.seconds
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
    Ok(())
}
