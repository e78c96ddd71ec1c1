//! `bench`: side-by-side timing against the peers (`../shared/peers`, python3 with numpy and
//! scipy, when present), the default plans' throughput, and tumor-3d's time and peak memory
//! in a child process. Figures are printed, never asserted.

use std::process::ExitCode;

use super as report;

#[derive(clap::Args)]
pub struct BenchArgs {
    /// Scenario of the graph-search comparison.
    #[arg(long, default_value = "two-cut")]
    pub scenario: String,
    /// Tree size per round of the graph-search comparison.
    #[arg(long, default_value_t = 10_000)]
    pub k_f: usize,
    /// Rounds of the graph-search comparison (both sides).
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Skip the python peers.
    #[arg(long)]
    pub no_peers: bool,
    /// Skip the 3-D tumour.
    #[arg(long)]
    pub no_3d: bool,
    /// Run only the feedback sweep (identification against plants off nominal, noise, both
    /// planners, the 2-D scenarios and an unseen problem) and print its table.
    #[arg(long)]
    pub feedback_sweep: bool,
    /// Sweep: relative offsets of the plant's beta and phi from nominal, in percent.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "-20,-10,0,10,20",
        allow_hyphen_values = true
    )]
    pub sweep_offsets: Vec<f64>,
    /// Sweep: sensor noise sds, mm.
    #[arg(long, value_delimiter = ',', default_value = "0,0.01")]
    pub sweep_noise: Vec<f64>,
    /// Sweep: graph-search tree size per decision.
    #[arg(long, default_value_t = 2_000)]
    pub sweep_k_f: usize,
    /// Sweep: cut budget of every run (the nominal plans need 60-100 cuts to converge at
    /// the sweep's k_f; at 60 the comparison measured the budget, not the controller).
    #[arg(long, default_value_t = 200)]
    pub sweep_max_cuts: usize,
    /// Internal: plan tumor-3d with PLANNER in this process and print time and peak memory.
    #[arg(long, hide = true)]
    pub tumor_child: Option<String>,
}

/// Runs the benchmark and prints its figures.
pub fn bench(args: BenchArgs) -> ExitCode {
    if args.feedback_sweep {
        super::sweep::run(&super::sweep::Sweep {
            offsets: args.sweep_offsets.iter().map(|p| p / 100.0).collect(),
            noises: args.sweep_noise.clone(),
            k_f: args.sweep_k_f,
            max_cuts: args.sweep_max_cuts,
            seed: 1,
        });
        return ExitCode::SUCCESS;
    }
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
                        let job: crate::control::PlanJob =
                            crate::model::problem::from_value(j).expect("bench job");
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
                let job: crate::control::PlanJob = crate::model::problem::from_value(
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
