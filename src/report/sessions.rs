//! `bench sessions`: how long a robot waits for its next cut. Each case drives whole
//! feedback sessions with a client-side plant (the simulator runs on the client's side and
//! hands the step its observation) and prints the step latency (p50, p99, max) and the
//! final MSE and violating points, for each `replan` mode side by side. The single-robot
//! figures call the library's step directly; the concurrent figure runs the HTTP service on
//! 127.0.0.1:0 and has N robots post observations at once. Figures are printed, never
//! asserted.

use std::sync::Arc;
use std::time::Instant;

use serde_json::{json, Value};

use crate::control::feedback::{self, Next};
use crate::control::sensor::Observation;
use crate::control::{PlanJob, ValidJob};
use crate::metrics;
use crate::model::problem::from_value;
use crate::model::Tissue;
use crate::planner::unsteered;

#[derive(clap::Args, Debug, Clone)]
pub struct SessionsArgs {
    /// Cases: 2d-graph (two-cut, graph search defaults, plant 5 % low), 2d-nlp (the same,
    /// nonlinear planner), tumor-3d (graph search defaults, plant 8 % low).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "2d-graph,2d-nlp,tumor-3d"
    )]
    pub cases: Vec<String>,
    /// `replan` modes to compare.
    #[arg(long, value_delimiter = ',', default_value = "full,repair")]
    pub replan: Vec<String>,
    /// Seeds: one session per seed and case and mode.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub seeds: Vec<u64>,
    /// Cut budget of every session (the planner's `max_cuts`); default the planner's.
    #[arg(long)]
    pub max_cuts: Option<usize>,
    /// Robots stepping 2-D graph-search sessions at once over HTTP (0: skip).
    #[arg(long, default_value_t = 20)]
    pub robots: usize,
    /// Steps each concurrent robot posts (or fewer, where its session ends).
    #[arg(long, default_value_t = 10)]
    pub robot_steps: usize,
    /// `replan` mode of the concurrent robots.
    #[arg(long, default_value = "repair")]
    pub robot_replan: String,
}

/// Sensor noise of every case, mm.
const NOISE: f64 = 0.01;

/// The job of a case (sessions are feedback jobs): scenario, planner and plant.
pub fn case_job(case: &str, replan: &str, seed: u64, max_cuts: Option<usize>) -> Option<Value> {
    let t = Tissue::default();
    let (scenario, kind, low) = match case {
        "2d-graph" => ("two-cut", "graph-search", 0.95),
        "2d-nlp" => ("two-cut", "nonlinear-opt", 0.95),
        "tumor-3d" => ("tumor-3d", "graph-search", 0.92),
        _ => return None,
    };
    let mut planner = json!({"kind": kind});
    if let Some(n) = max_cuts {
        planner["max_cuts"] = json!(n);
    }
    let control = json!({"mode": "feedback", "replan": replan,
        "plant": {"beta": t.beta * low, "phi": t.phi * low, "noise_std": NOISE}});
    Some(json!({"scenario": scenario, "planner": planner, "control": control, "seed": seed}))
}

/// Latencies, s, and the end of one session.
struct Driven {
    create_s: f64,
    steps_s: Vec<f64>,
    mse: f64,
    violating: usize,
    remaining_pct: f64,
    full_plans: usize,
}

/// One session driven to its end through [`feedback::begin`] and [`feedback::step`], the
/// plant executing each answered batch and measuring, as `Sessions::advance` does.
fn drive(job: &ValidJob) -> Driven {
    let p = &job.problem;
    let plant = job.plant.clone().expect("bench jobs have a plant");
    let start = p.initial_surface();
    let mut truth = start.clone();
    let t0 = Instant::now();
    let (mut state, mut d) = unsteered(|s| feedback::begin(job, s));
    let create_s = t0.elapsed().as_secs_f64();
    let mut steps_s = Vec::new();
    let mut cuts = 0;
    let mut full_plans = 0;
    while let Next::Cut(_) = d.next {
        for c in state.pending() {
            truth = plant.execute(&truth, &c, cuts);
            cuts += 1;
        }
        let observed = plant.observe(&truth, cuts - 1);
        let t = Instant::now();
        (state, d) = unsteered(|s| feedback::step(job, &state, observed, s));
        steps_s.push(t.elapsed().as_secs_f64());
        full_plans += usize::from(state.replanned == Some(crate::control::Replan::Full));
    }
    let m = metrics::evaluate(p, &start, &truth, job.planner.horizon().lambda);
    Driven {
        create_s,
        steps_s,
        mse: m.mse,
        violating: m.violating_points,
        remaining_pct: m.remaining_pct,
        full_plans,
    }
}

/// The q-quantile (0..=1) of `v`, nearest rank; 0 when empty.
pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let i = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1;
    s[i]
}

fn ms(s: f64) -> String {
    format!("{:.1}", 1e3 * s)
}

/// Runs the benchmark and prints its tables.
pub fn run(args: &SessionsArgs) -> Result<(), String> {
    println!(
        "| case | replan | sessions | steps | full plans | create s (mean) | step p50 ms | step p99 ms | step max ms | MSE (mean) | remaining % (mean) | violating (sum) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for case in &args.cases {
        for replan in &args.replan {
            let mut all = Vec::new();
            let (mut create, mut mse, mut rem, mut viol, mut fulls) = (0.0, 0.0, 0.0, 0, 0);
            for &seed in &args.seeds {
                let j = case_job(case, replan, seed, args.max_cuts)
                    .ok_or_else(|| format!("unknown case {case:?}"))?;
                let job: PlanJob = from_value(j).map_err(|e| e.to_string())?;
                let job = job.validate().map_err(|e| e.to_string())?;
                let r = drive(&job);
                create += r.create_s;
                mse += r.mse;
                rem += r.remaining_pct;
                viol += r.violating;
                fulls += r.full_plans;
                all.extend(r.steps_s);
            }
            let n = args.seeds.len().max(1) as f64;
            println!(
                "| {case} | {replan} | {} | {} | {fulls} | {:.2} | {} | {} | {} | {:.3e} | {:.2} | {viol} |",
                args.seeds.len(),
                all.len(),
                create / n,
                ms(quantile(&all, 0.5)),
                ms(quantile(&all, 0.99)),
                ms(quantile(&all, 1.0)),
                mse / n,
                rem / n,
            );
        }
    }
    if args.robots > 0 {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .map_err(|e| e.to_string())?;
        rt.block_on(robots(args))?;
    }
    Ok(())
}

/// N robots at once, each with its own session and plant, posting observations over HTTP.
async fn robots(args: &SessionsArgs) -> Result<(), String> {
    let dir = std::env::temp_dir().join(format!("ablation-bench-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .map_err(|e| e.to_string())?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let cfg = crate::service::Config::new(&dir);
    let server = tokio::spawn(crate::service::serve(listener, cfg, async move {
        let _ = rx.await;
    }));
    let t0 = Instant::now();
    // Every robot creates its session, then all step at once: the step latencies are those
    // of robots stepping together, not of steps queued behind other robots' first plans.
    let ready = Arc::new(tokio::sync::Barrier::new(args.robots));
    let mut tasks = Vec::new();
    for r in 0..args.robots {
        let seed = 1 + r as u64;
        let steps = args.robot_steps;
        let replan = args.robot_replan.clone();
        let ready = ready.clone();
        tasks.push(tokio::spawn(async move {
            robot(addr, seed, &replan, steps, &ready).await
        }));
    }
    let (mut lat, mut create, mut fulls) = (Vec::new(), Vec::new(), 0);
    for t in tasks {
        let (c, l, f) = t.await.map_err(|e| e.to_string())??;
        create.push(c);
        lat.extend(l);
        fulls += f;
    }
    let wall = t0.elapsed().as_secs_f64();
    let _ = tx.send(());
    let _ = server.await;
    let _ = std::fs::remove_dir_all(&dir);
    println!();
    println!("| robots (HTTP, 2d-graph, replan {}) | steps | full plans | create p50 s | create max s | step p50 ms | step p99 ms | step max ms | wall s |", args.robot_replan);
    println!("|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {} | {fulls} | {:.2} | {:.2} | {} | {} | {} | {wall:.1} |",
        args.robots,
        lat.len(),
        quantile(&create, 0.5),
        quantile(&create, 1.0),
        ms(quantile(&lat, 0.5)),
        ms(quantile(&lat, 0.99)),
        ms(quantile(&lat, 1.0)),
    );
    Ok(())
}

/// One robot: create a session without a plant, wait for every robot to have one, then run
/// the plant here and post what it measures. Returns the creation time and each step's
/// latency, s.
async fn robot(
    addr: std::net::SocketAddr,
    seed: u64,
    replan: &str,
    steps: usize,
    ready: &tokio::sync::Barrier,
) -> Result<(f64, Vec<f64>, usize), String> {
    let j = case_job("2d-graph", replan, seed, None).ok_or("no case")?;
    let job: PlanJob = from_value(j.clone()).map_err(|e| e.to_string())?;
    let valid = Arc::new(job.validate().map_err(|e| e.to_string())?);
    let plant = valid.plant.clone().ok_or("no plant")?;
    let body = json!({"scenario": j["scenario"], "planner": j["planner"],
        "seed": seed, "noise_std": NOISE, "replan": replan});
    let t = Instant::now();
    let created = post(addr, "/v1/sessions", &body).await;
    let create = t.elapsed().as_secs_f64();
    // A robot whose session failed still reaches the barrier, so that the others go on.
    ready.wait().await;
    let mut s = created?;
    let id = s["id"].as_str().ok_or("no session id")?.to_string();
    let mut truth = valid.problem.initial_surface();
    let mut cuts = 0;
    let (mut lat, mut fulls) = (Vec::new(), 0);
    for _ in 0..steps {
        let pending: Vec<crate::model::Cut> = match (s.get("next_cuts"), s.get("next_cut")) {
            (Some(v), _) if v.as_array().is_some_and(|a| !a.is_empty()) => {
                serde_json::from_value(v.clone()).map_err(|e| e.to_string())?
            }
            (_, Some(v)) if !v.is_null() => {
                vec![serde_json::from_value(v.clone()).map_err(|e| e.to_string())?]
            }
            _ => break,
        };
        for c in &pending {
            truth = plant.execute(&truth, c, cuts);
            cuts += 1;
        }
        let observed = plant.observe(&truth, cuts - 1);
        let obs = match observed {
            Observation::Points(s) => json!({"points": s.to_triples(), "step": cuts}),
            Observation::Heights(z) => json!({"heights": z, "step": cuts}),
        };
        let t = Instant::now();
        s = post(addr, &format!("/v1/sessions/{id}/observations"), &obs).await?;
        lat.push(t.elapsed().as_secs_f64());
        fulls += usize::from(s["replanned"] == "full");
    }
    Ok((create, lat, fulls))
}

/// A minimal HTTP/1.1 POST of JSON (one connection per request): the benchmark needs no
/// client library.
async fn post(addr: std::net::SocketAddr, path: &str, body: &Value) -> Result<Value, String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let b = body.to_string();
    let mut c = tokio::net::TcpStream::connect(addr)
        .await
        .map_err(|e| e.to_string())?;
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        b.len()
    );
    c.write_all(head.as_bytes())
        .await
        .map_err(|e| e.to_string())?;
    c.write_all(b.as_bytes()).await.map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    c.read_to_end(&mut out).await.map_err(|e| e.to_string())?;
    let text = String::from_utf8_lossy(&out);
    let (head, rest) = text.split_once("\r\n\r\n").ok_or("no HTTP head")?;
    let status = head.split_whitespace().nth(1).unwrap_or("");
    if !status.starts_with('2') {
        return Err(format!("POST {path}: {status}: {rest}"));
    }
    serde_json::from_str(rest).map_err(|e| format!("POST {path}: {e}: {rest}"))
}
