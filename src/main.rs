//! The `ablation-planner` command line: `serve` (default), `simulate`, `plan`, `scenario`,
//! `reproduce`, `bench`. A thin shell over the library: read JSON, call, write JSON.

use std::io::Read;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use ablation_planner::job;
use ablation_planner::model::problem::from_json_str;
use ablation_planner::model::ValidationError;
use ablation_planner::scenario;

#[derive(Parser)]
#[command(
    name = "ablation-planner",
    version,
    about = "Planning service for robotic laser surgery"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service (the default when no subcommand is given).
    Serve(ablation_planner::service::ServeArgs),
    /// Forward model: reads {"problem" | "scenario", "cuts"} on stdin, writes points and metrics.
    Simulate,
    /// Plans a job read on stdin ({"problem" | "scenario", "planner", "control"?, "seed"?}) and
    /// writes {"cuts", "points", "metrics", "stats"}.
    Plan,
    /// Runs the paper's experiments (Tables I and II) with both planners and prints them
    /// beside the paper's figures.
    Reproduce {
        /// Seed of every run.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Side-by-side benchmark against the peers in ../shared/peers (python3 with numpy and
    /// scipy), and the 3-D tumour's time and peak memory. Prints figures and ratios.
    Bench(BenchArgs),
    /// Prints a canonical scenario's problem JSON.
    Scenario {
        /// square-well, sawtooth, two-cut or tumor-3d
        name: Option<String>,
        /// List the scenarios instead.
        #[arg(long)]
        list: bool,
    },
}

#[derive(clap::Args)]
struct BenchArgs {
    /// Scenario of the graph-search comparison.
    #[arg(long, default_value = "two-cut")]
    scenario: String,
    /// Tree size per round of the graph-search comparison.
    #[arg(long, default_value_t = 10_000)]
    k_f: usize,
    /// Rounds of the graph-search comparison (both sides).
    #[arg(long, default_value_t = 1)]
    rounds: usize,
    /// Skip the python peers.
    #[arg(long)]
    no_peers: bool,
    /// Skip the 3-D tumour.
    #[arg(long)]
    no_3d: bool,
    /// Internal: plan tumor-3d with PLANNER in this process and print time and peak memory.
    #[arg(long, hide = true)]
    tumor_child: Option<String>,
}

/// Exit status 2: the input was refused (message on stderr).
const EXIT_BAD_INPUT: u8 = 2;

fn read_stdin() -> Result<String, String> {
    let mut s = String::new();
    std::io::stdin()
        .read_to_string(&mut s)
        .map_err(|e| format!("reading stdin: {e}"))?;
    Ok(s)
}

fn bad_input(e: &ValidationError) -> ExitCode {
    eprintln!("invalid input: {e}");
    ExitCode::from(EXIT_BAD_INPUT)
}

fn print_json(v: &impl serde::Serialize) -> ExitCode {
    match serde_json::to_string(v) {
        Ok(s) => {
            println!("{s}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if !matches!(cli.command, None | Some(Command::Serve(_))) {
        // The service sets up its own logging; the other commands log warnings (RUST_LOG
        // overrides, e.g. RUST_LOG=debug shows each planning round) to stderr.
        let _ = tracing_subscriber::fmt()
            .with_env_filter(
                tracing_subscriber::EnvFilter::try_from_default_env()
                    .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
            )
            .with_writer(std::io::stderr)
            .try_init();
    }
    match cli.command {
        None => {
            // `ablation-planner` alone is `ablation-planner serve` with its defaults/env.
            let args = match Cli::try_parse_from(["ablation-planner", "serve"]) {
                Ok(Cli {
                    command: Some(Command::Serve(a)),
                }) => a,
                Ok(_) => unreachable!("parsed serve"),
                Err(e) => e.exit(),
            };
            ablation_planner::service::run(args)
        }
        Some(Command::Serve(args)) => ablation_planner::service::run(args),
        Some(Command::Simulate) => {
            let text = match read_stdin() {
                Ok(t) => t,
                Err(e) => {
                    eprintln!("{e}");
                    return ExitCode::FAILURE;
                }
            };
            let req: job::SimulateRequest = match from_json_str(&text) {
                Ok(r) => r,
                Err(e) => return bad_input(&e),
            };
            match job::simulate(&req) {
                Ok(r) => print_json(&r),
                Err(e) => bad_input(&e),
            }
        }
        Some(Command::Plan) => {
            let text = match read_stdin() {
                Ok(t) => t,
                Err(e) => {
                    eprintln!("{e}");
                    return ExitCode::FAILURE;
                }
            };
            let job = match from_json_str::<serde_json::Value>(&text)
                .and_then(ablation_planner::control::parse_job)
            {
                Ok(j) => j,
                Err(e) => return bad_input(&e),
            };
            match ablation_planner::control::plan(&job) {
                Ok(r) => print_json(&r),
                Err(e) => bad_input(&e),
            }
        }
        Some(Command::Reproduce { seed }) => {
            reproduce(seed);
            ExitCode::SUCCESS
        }
        Some(Command::Bench(args)) => bench(args),
        Some(Command::Scenario { name, list }) => {
            if list || name.is_none() {
                for s in &scenario::SCENARIOS {
                    println!(
                        "{:<12} {}-D {:>6} points  {}",
                        s.name, s.dims, s.points, s.description
                    );
                }
                return ExitCode::SUCCESS;
            }
            let name = name.unwrap_or_default();
            match scenario::problem(&name) {
                Some(p) => print_json(&p),
                None => bad_input(&ValidationError::one(
                    "name",
                    format!(
                        "unknown scenario {name:?}; known: {}",
                        scenario::names().collect::<Vec<_>>().join(", ")
                    ),
                )),
            }
        }
    }
}

fn reproduce(seed: u64) {
    use ablation_planner::report::{self, PAPER_TABLE_I, PAPER_TABLE_II};
    let bar = indicatif::ProgressBar::new(15);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg} [{elapsed}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut rows = Vec::new();
    for (name, gmse, gmin, nmse, nmin) in PAPER_TABLE_I {
        bar.set_message(format!("{name} graph-search alone"));
        let g = report::run(&report::paper_job(name, "graph-search-alone", None, seed));
        bar.inc(1);
        bar.set_message(format!("{name} nonlinear-opt"));
        let n = report::run(&report::paper_job(name, "nonlinear-opt", None, seed));
        bar.inc(1);
        bar.set_message(format!("{name} graph-search (hybrid default)"));
        let h = report::run(&report::paper_job(name, "graph-search", None, seed));
        bar.inc(1);
        rows.push((name, gmse, gmin, nmse, nmin, g, n, h));
    }
    let mut rows2 = Vec::new();
    let hybrid = [
        ("hybrid feed-forward (default)", f64::NAN, f64::NAN, "-"),
        ("hybrid feedback", f64::NAN, f64::NAN, "-"),
    ];
    for (i, (label, mse, viol, rt)) in PAPER_TABLE_II.iter().chain(&hybrid).enumerate() {
        bar.set_message(label.to_string());
        let planner = match i {
            0 | 1 => "graph-search-alone",
            2 | 3 => "nonlinear-opt",
            _ => "graph-search-hybrid",
        };
        let mode = if i % 2 == 0 {
            "feedforward"
        } else {
            "feedback"
        };
        let r = report::run(&report::paper_job("two-cut", planner, Some(mode), seed));
        bar.inc(1);
        rows2.push((label, mse, viol, rt, r));
    }
    bar.finish_and_clear();
    println!("Table I: open loop, nominal parameters (paper | ours, seed {seed})");
    println!("GS = graph search alone (debulk: none), the paper's Algorithm 1");
    println!(
        "{:<12} | {:>9} {:>8} | {:>9} {:>7} {:>5} {:>8} | {:>9} {:>8} | {:>9} {:>7} {:>5} {:>8}",
        "",
        "GS MSE",
        "GS min",
        "GS MSE",
        "viol%",
        "cuts",
        "GS s",
        "NLP MSE",
        "NLP min",
        "NLP MSE",
        "viol%",
        "cuts",
        "NLP s"
    );
    let mut hybrid_rows = Vec::new();
    for (name, gmse, gmin, nmse, nmin, g, n, h) in rows {
        hybrid_rows.push((name, h));
        println!(
            "{:<12} | {:>9.3e} {:>8} | {:>9.3e} {:>7.1} {:>5} {:>8.2} | {:>9.3e} {:>8} | {:>9.3e} {:>7.1} {:>5} {:>8.2}",
            name, gmse, gmin, g.metrics.mse, 100.0 * g.metrics.violation_fraction, g.cuts.len(),
            g.stats.runtime_s, nmse, nmin, n.metrics.mse, 100.0 * n.metrics.violation_fraction,
            n.cuts.len(), n.stats.runtime_s
        );
    }
    println!();
    println!("Beyond the paper: graph search with its default nonlinear debulk (SPEC 5.4 hybrid)");
    for (name, h) in hybrid_rows {
        println!(
            "{:<12} | MSE {:>9.3e} viol% {:>5.1} cuts {:>4} {:>7.2} s",
            name,
            h.metrics.mse,
            100.0 * h.metrics.violation_fraction,
            h.cuts.len(),
            h.stats.runtime_s
        );
    }
    println!();
    println!("Table II: two-cut, plant beta and phi 5% below nominal (paper | ours)");
    println!(
        "{:<29} | {:>9} {:>6} {:>8} | {:>9} {:>6} {:>5} {:>9}",
        "", "MSE", "viol%", "runtime", "MSE", "viol%", "cuts", "runtime s"
    );
    for (label, mse, viol, rt, r) in rows2 {
        // The paper has no hybrid rows.
        let (mse, viol) = if mse.is_nan() {
            ("-".to_string(), "-".to_string())
        } else {
            (format!("{mse:.3e}"), format!("{viol:.0}"))
        };
        println!(
            "{:<29} | {:>9} {:>6} {:>8} | {:>9.3e} {:>6.1} {:>5} {:>9.2}",
            label,
            mse,
            viol,
            rt,
            r.metrics.mse,
            100.0 * r.metrics.violation_fraction,
            r.cuts.len(),
            r.stats.runtime_s
        );
    }
}

fn bench(args: BenchArgs) -> ExitCode {
    use ablation_planner::report;
    if let Some(planner) = args.tumor_child {
        let job = report::paper_job("tumor-3d", &planner, None, 1);
        let (r, secs) = report::timed(|| report::run(&job));
        let m = &r.metrics;
        println!(
            "{}",
            serde_json::json!({"planner": planner, "seconds": secs, "cuts": r.cuts.len(),
                "nodes_expanded": r.stats.nodes_expanded, "rounds": r.stats.rounds,
                "violating_points": m.violating_points, "mse": m.mse,
                "remaining_pct": m.remaining_pct, "overcut_pct": m.overcut_pct,
                "within_1mm": m.within_1mm, "within_2mm": m.within_2mm,
                "original_volume": m.original_volume,
                "peak_rss_mib": report::peak_rss_mib()})
        );
        return ExitCode::SUCCESS;
    }
    println!(
        "benchmark on {} cores",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    if !args.no_peers {
        println!("\n== nonlinear optimisation vs scipy SLSQP (peer_nlp.py) ==");
        match report::run_peer("peer_nlp.py", &["square-well", "sawtooth", "two-cut"]) {
            Err(e) => println!("peer_nlp.py: {e}"),
            Ok(peers) => {
                for p in peers {
                    let name = p["scenario"].as_str().unwrap_or("?").to_string();
                    let ps = p["seconds"].as_f64().unwrap_or(f64::NAN);
                    let pm = p["mse"].as_f64().unwrap_or(f64::NAN);
                    println!(
                        "{name:<12} peer (one solve)   mse {pm:.4e} viol {:.3} {ps:.3}s",
                        p["violation_fraction"].as_f64().unwrap_or(f64::NAN)
                    );
                    // Like for like (one solve from the initial surface), then the full job.
                    for (label, rounds) in [("ours, one round", Some(1)), ("ours, full job", None)]
                    {
                        let mut j = serde_json::json!({"scenario": name, "seed": 1,
                            "planner": {"kind": "nonlinear-opt"}});
                        if let Some(r) = rounds {
                            j["planner"]["max_rounds"] = serde_json::json!(r);
                        }
                        let job: ablation_planner::control::PlanJob =
                            ablation_planner::model::problem::from_value(j).expect("bench job");
                        let (r, secs) = report::timed(|| report::run(&job));
                        println!(
                            "{name:<12} {label:<17} mse {:.4e} viol {:.3} {secs:.3}s | peer/ours time {:.1}x, mse ours/peer {:.3}",
                            r.metrics.mse, r.metrics.violation_fraction, ps / secs, r.metrics.mse / pm
                        );
                    }
                }
            }
        }
        println!(
            "\n== graph search vs numpy Algorithm 1 (peer_graph.py), {} k_f={} rounds={} ==",
            args.scenario, args.k_f, args.rounds
        );
        let kf = args.k_f.to_string();
        let rounds = args.rounds.to_string();
        match report::run_peer("peer_graph.py", &[&args.scenario, &kf, &rounds, "1"]) {
            Err(e) => println!("peer_graph.py: {e}"),
            Ok(peers) => {
                let p = &peers[0];
                let job: ablation_planner::control::PlanJob = ablation_planner::model::problem::from_value(
                    serde_json::json!({"scenario": args.scenario, "seed": 1,
                        "planner": {"kind": "graph-search", "debulk": "none", "k_f": args.k_f, "max_rounds": args.rounds}}),
                )
                .expect("bench job");
                let (r, secs) = report::timed(|| report::run(&job));
                let ours = r.stats.nodes_expanded as f64 / secs;
                let peer = p["expansions_per_s"].as_f64().unwrap_or(f64::NAN);
                println!(
                    "peer: {:.0} expansions/s, mse {:.4e}, {:.2}s | ours: {:.0} expansions/s, mse {:.4e}, {:.3}s | expansions/s ratio {:.0}x",
                    peer, p["mse"].as_f64().unwrap_or(f64::NAN), p["seconds"].as_f64().unwrap_or(f64::NAN),
                    ours, r.metrics.mse, secs, ours / peer
                );
            }
        }
    }
    println!("\n== default 2-D graph-search plans (k_f = 1e5 per round): hybrid, then alone ==");
    for (name, planner) in ["square-well", "sawtooth", "two-cut"]
        .into_iter()
        .flat_map(|n| [(n, "graph-search"), (n, "graph-search-alone")])
    {
        let (r, secs) = report::timed(|| report::run(&report::paper_job(name, planner, None, 1)));
        println!(
            "{name:<12} {planner:<18} mse {:.4e} viol {} cuts {} rounds {} expansions {} in {:.2}s ({:.0}/s)",
            r.metrics.mse,
            r.metrics.violating_points,
            r.cuts.len(),
            r.stats.rounds,
            r.stats.nodes_expanded,
            secs,
            r.stats.nodes_expanded as f64 / secs
        );
    }
    if !args.no_3d {
        println!("\n== tumor-3d, defaults (own process: peak memory is the plan's) ==");
        for planner in ["graph-search", "graph-search-alone", "nonlinear-opt"] {
            let exe = std::env::current_exe().unwrap_or_else(|_| "ablation-planner".into());
            match std::process::Command::new(exe)
                .args(["bench", "--tumor-child", planner])
                .output()
            {
                Ok(o) => print!("{}", String::from_utf8_lossy(&o.stdout)),
                Err(e) => println!("{planner}: {e}"),
            }
        }
    }
    ExitCode::SUCCESS
}
