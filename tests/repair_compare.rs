//! A bench, not a check (ignored; docs/model.md 5.7): `replan: repair` against `full` on the
//! client plant of tests/sensor_heights.rs (two-cut, beta -6 %, phi +3 %, noise 0.01 mm),
//! graph search k_f 3000 and the nonlinear planner, fed points and heights. Prints, per
//! planner, report and mode, the mean final MSE over the seeds and each session's cuts,
//! MSE, violating points, remaining, full plans and step latency.
//!
//! `SEEDS=1,2,3,4 cargo test --release --test repair_compare -- --ignored --nocapture`;
//! env: SEEDS (1,2), PLANNERS (graph,nlp), REPORTS (points,heights), MODES (full,repair),
//! TRACE=1 (every step, the points above the objective near the angled crater's right
//! wall, and at the end every point more than 0.03 mm off the objective).

use ablation_planner::control::feedback::{self, Next, Observation};
use ablation_planner::control::sensor::Envelope;
use ablation_planner::control::{Plant, PlantSpec, ValidJob};
use ablation_planner::metrics;
use ablation_planner::planner::unsteered;
use rand::SeedableRng;
use serde_json::json;

#[path = "common/feedback.rs"]
mod fbtest;
use fbtest::job;

fn case(planner: &str, replan: &str, seed: u64) -> (ValidJob, Plant) {
    let planner = match planner {
        "graph" => json!({"kind": "graph-search", "k_f": 3000, "max_cuts": 150}),
        _ => json!({"kind": "nonlinear-opt", "max_cuts": 150}),
    };
    let v = job(json!({
        "scenario": "two-cut",
        "planner": planner,
        "control": {"mode": "feedback", "noise_std": 0.01, "replan": replan},
        "seed": seed
    }))
    .validate()
    .unwrap();
    let t = v.problem.tissue;
    let mut spec = PlantSpec::tissue(0.94 * t.beta, 1.03 * t.phi);
    spec.noise_std = Some(0.01);
    let plant = spec.resolve(&v.problem, seed).unwrap();
    (v, plant)
}

fn env(k: &str, d: &str) -> Vec<String> {
    std::env::var(k)
        .unwrap_or(d.into())
        .split(',')
        .map(|s| s.to_string())
        .collect()
}

#[test]
#[ignore = "a bench: run with --ignored --nocapture"]
fn compare() {
    let trace = std::env::var("TRACE").is_ok();
    for planner in env("PLANNERS", "graph,nlp") {
        for report in env("REPORTS", "points,heights") {
            for mode in env("MODES", "full,repair") {
                let mut sum = 0.0;
                let mut line = String::new();
                let seeds = env("SEEDS", "1,2");
                for s in &seeds {
                    let seed: u64 = s.parse().unwrap();
                    let (v, plant) = case(&planner, &mode, seed);
                    let p = &v.problem;
                    let lambda = v.planner.horizon().lambda;
                    let grid = &p.grid;
                    let start = p.initial_surface();
                    let mut truth = start.clone();
                    let t0 = std::time::Instant::now();
                    let (mut state, mut d) = unsteered(|st| feedback::begin(&v, st));
                    let mut k = 0;
                    let mut steps = Vec::new();
                    let mut fulls = 0;
                    while let Next::Cut(_) = d.next {
                        let pend = state.pending();
                        for cut in &pend {
                            truth = plant.execute(&truth, cut, k);
                            k += 1;
                        }
                        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
                        rng.set_stream(k as u64);
                        let sd = plant.noise_std;
                        let mut noise =
                            || sd * ablation_planner::control::plant::gaussian(&mut rng);
                        let observed = if report == "points" {
                            let mut s = truth.clone();
                            s.points.iter_mut().for_each(|p| p.z += noise());
                            Observation::Points(s)
                        } else {
                            let z = Envelope::new(&truth, grid)
                                .on_grid(grid)
                                .into_iter()
                                .map(|h| h.map(|h| h + noise()))
                                .collect();
                            Observation::Heights(z)
                        };
                        let t = std::time::Instant::now();
                        (state, d) = unsteered(|st| feedback::step(&v, &state, observed, st));
                        steps.push(t.elapsed().as_secs_f64());
                        fulls += usize::from(
                            state.replanned == Some(ablation_planner::control::Replan::Full),
                        );
                        if trace {
                            let m = metrics::evaluate(p, &start, &truth, lambda);
                            let believed = metrics::cost(p, &state.belief.surface(), lambda);
                            let wall: Vec<String> = truth
                                .points
                                .iter()
                                .filter(|q| q.x > 1.85 && q.x < 2.1 && q.z - p.zd(q.x, q.y) > 0.1)
                                .map(|q| {
                                    format!("({:.3},{:.2},{:+.2})", q.x, q.z, q.z - p.zd(q.x, q.y))
                                })
                                .collect();
                            eprintln!("    wall {}", wall.join(" "));
                            eprintln!(
                                "  k {k} {:?} pred {:.4} believed {:.4} true_mse {:.3e} rem {:.2} plan {} cut {:?}",
                                state.replanned, state.predicted_cost, believed, m.mse, m.remaining_pct,
                                state.plan.len(), state.next_cut
                            );
                        }
                    }
                    let m = metrics::evaluate(p, &start, &truth, lambda);
                    if trace {
                        for q in &truth.points {
                            let (zc, zd) = (p.zc(q.x, q.y), p.zd(q.x, q.y));
                            if (q.z - zd).abs() > 0.03 {
                                eprintln!(
                                    "   x {:.3} z {:.3} zd {:.3} zc {:.3} err {:+.3}",
                                    q.x,
                                    q.z,
                                    zd,
                                    zc,
                                    q.z - zd
                                );
                            }
                        }
                    }
                    steps.sort_by(f64::total_cmp);
                    let p99 = steps
                        .get(((steps.len() as f64 * 0.99).ceil() as usize).max(1) - 1)
                        .copied()
                        .unwrap_or(0.0);
                    sum += m.mse;
                    line += &format!(
                        " | s{seed}: {k} cuts mse {:.3e} viol {} rem {:.2}% fulls {fulls} p50 {:.0}ms p99 {:.0}ms tot {:.1}s",
                        m.mse, m.violating_points, m.remaining_pct,
                        1e3 * steps.get(steps.len() / 2).copied().unwrap_or(0.0), 1e3 * p99,
                        t0.elapsed().as_secs_f64()
                    );
                }
                eprintln!(
                    "RESULT {planner} {report} {mode}: mean mse {:.3e}{line}",
                    sum / seeds.len() as f64
                );
            }
        }
    }
}
