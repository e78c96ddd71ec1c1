//! `bench`: side-by-side timing against the peers (`../shared/peers`, python3 with numpy and
//! scipy, when present), the default plans' throughput, and tumor-3d's time and peak memory
//! in a child process. Figures are printed, never asserted.

use std::process::ExitCode;

use super as report;

#[derive(clap::Args)]
pub struct BenchArgs {
    /// `bench sessions`: step latency of feedback sessions (see [`super::sessions`]).
    #[command(subcommand)]
    pub what: Option<BenchWhat>,
    /// Scenario of the graph-search comparison.
    #[arg(long, default_value = "two-cut")]
    pub scenario: String,
    /// Tree size per round of the graph-search comparison.
    #[arg(long, default_value_t = 10_000)]
    pub k_f: usize,
    /// Rounds of the graph-search comparison (both sides).
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Skip the python peers (with `--graph-only`: time our side alone).
    #[arg(long)]
    pub no_peers: bool,
    /// Skip the 3-D tumour.
    #[arg(long)]
    pub no_3d: bool,
    /// Run only the feedback sweep (identification against plants off nominal, noise, both
    /// planners, the 2-D scenarios and an unseen problem) and print its table.
    #[arg(long)]
    pub feedback_sweep: bool,
    /// Run only the out-of-class sweep (crater shapes the model does not assume: the spot
    /// off by -20..+20 %, orders 1.5 and 2; both planners, the 2-D scenarios) and print it.
    #[arg(long)]
    pub out_of_class: bool,
    /// Out-of-class sweep: cut budget of every run.
    #[arg(long, default_value_t = 60)]
    pub out_of_class_max_cuts: usize,
    /// Run only tumor-3d in identifying feedback against the mismatched plant (beta 10 % and phi
    /// 8 % below nominal, noise 0.01 mm), graph search defaults, `observe_every` at its 3-D
    /// default, and print time, violations, remaining, overcut and the estimate.
    #[arg(long)]
    pub feedback_3d: bool,
    /// Run only tumor-3d in identifying feedback against a plant outside the model (issue
    /// 30's case): the spot 10 % tighter than the laser's and a softer core (beta -12 %, phi
    /// -10 % in the box x in [-8, 6], y in [-7, 6] around the tumour; nominal elsewhere),
    /// noise 0.01 mm, graph search defaults; printed as `--feedback-3d` prints.
    #[arg(long)]
    pub out_of_class_3d: bool,
    /// With `--feedback-3d`: `control.observe_every` (default: the 3-D default).
    #[arg(long)]
    pub observe_every: Option<usize>,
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
    /// Sweep: seeds of every row. With more than one, a row prints the mean MSE over the
    /// seeds against the nominal plans' mean over the same seeds (a single seed's ratio
    /// compares two draws of the search), the violating points summed and the worst
    /// estimate error.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub sweep_seeds: Vec<u64>,
    /// Sweep: scenarios (square-well, sawtooth, two-cut, unseen).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "square-well,sawtooth,two-cut,unseen"
    )]
    pub sweep_scenarios: Vec<String>,
    /// Sweep: planners (graph-search, nonlinear-opt).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "graph-search,nonlinear-opt"
    )]
    pub sweep_planners: Vec<String>,
    /// Runs of each side of the nonlinear comparison, interleaved (peer, ours, peer, ...);
    /// the best and the median of each side are printed, and their ratios.
    #[arg(long, default_value_t = 3)]
    pub nlp_reps: usize,
    /// Run only the nonlinear comparison against SLSQP and print it.
    #[arg(long)]
    pub nlp_only: bool,
    /// Runs of each side of the graph-search comparison, interleaved (peer, ours, peer,
    /// ...); with more than one, the best and the median of each side's expansions/s and
    /// their ratios are printed too.
    #[arg(long, default_value_t = 1)]
    pub graph_reps: usize,
    /// Timed runs of our side per rep of the graph-search comparison; the rep reports their
    /// median. Ours takes about 0.15 s against the peer's two minutes, so one run of ours
    /// measures the host's noise in that instant as much as the search.
    #[arg(long, default_value_t = 7)]
    pub graph_ours_runs: usize,
    /// Run only the graph-search comparison against peer_graph.py and print it.
    #[arg(long)]
    pub graph_only: bool,
    /// Internal: plan tumor-3d with PLANNER in this process and print time and peak memory.
    #[arg(long, hide = true)]
    pub tumor_child: Option<String>,
}

/// A benchmark of its own, beside the peers' comparison.
#[derive(clap::Subcommand)]
pub enum BenchWhat {
    /// Session step latency and final MSE, `replan` full against repair, and N robots at once.
    Sessions(super::sessions::SessionsArgs),
}

/// `bench --feedback-3d`: the 3-D closed-loop target (a mismatched, noisy plant), printed;
/// with `out_of_class`, issue 30's plant outside the model (a tighter spot, a softer core).
fn feedback_3d(observe_every: Option<usize>, out_of_class: bool) {
    let t = crate::model::Tissue::default();
    let (beta, phi, plant) = if out_of_class {
        let w = crate::model::beam::DEFAULT_W;
        let plant = serde_json::json!({"beta": t.beta, "phi": t.phi, "w": 0.9 * w,
            "noise_std": 0.01, "patches": [{"x": [-8.0, 6.0], "y": [-7.0, 6.0],
            "beta": 0.88 * t.beta, "phi": 0.90 * t.phi}]});
        (t.beta, t.phi, plant)
    } else {
        let (beta, phi) = (t.beta * 0.90, t.phi * 0.92);
        (
            beta,
            phi,
            serde_json::json!({"beta": beta, "phi": phi, "noise_std": 0.01}),
        )
    };
    let mut j = serde_json::json!({"scenario": "tumor-3d", "planner": {"kind": "graph-search"},
        "control": {"mode": "feedback", "identify": true, "plant": plant}, "seed": 1});
    if let Some(n) = observe_every {
        j["control"]["observe_every"] = serde_json::json!(n);
    }
    println!("== tumor-3d feedback + identification, plant {plant} ==");
    println!("{j}");
    let job: crate::control::PlanJob = crate::model::problem::from_value(j).expect("bench job");
    let (r, secs) = report::timed(|| report::run(&job));
    let m = &r.metrics;
    let observations = r.identification.as_ref().map_or(0, |i| i.history.len());
    println!(
        "seconds {secs:.1} | cuts {} | observations {observations} | decisions {} | stop {:?} | violating {} | remaining {:.2} % | overcut {:.2} % | within 1 mm {:.1} % | mse {:.3e}",
        r.cuts.len(), r.stats.rounds, r.stats.stop_reason, m.violating_points, m.remaining_pct,
        m.overcut_pct, 100.0 * m.within_1mm, m.mse
    );
    if let Some(id) = &r.identification {
        println!(
            "estimate beta {:.4} ({:+.2} % of the plant's) sd {:.1e}, phi {:.4} ({:+.2} %) sd {:.1e}; box beta [{:.4}, {:.4}] phi [{:.4}, {:.4}]",
            id.beta, 100.0 * (id.beta / beta - 1.0), id.beta_sd, id.phi,
            100.0 * (id.phi / phi - 1.0), id.phi_sd, id.bounds.beta.lo, id.bounds.beta.hi,
            id.bounds.phi.lo, id.bounds.phi.hi
        );
        let shown: Vec<String> = id
            .history
            .iter()
            .take(8)
            .map(|h| format!("{}: beta {:.4} phi {:.4}", h.cuts, h.beta, h.phi))
            .collect();
        println!("first observations (cuts: estimate): {}", shown.join("; "));
        if let Some(sh) = &id.shape {
            println!(
                "shape w {:.4} (box [{:.4}, {:.4}]) order {:.1}",
                sh.w, sh.w_box.lo, sh.w_box.hi, sh.order
            );
        }
    }
    if let Some(c) = &r.model_check {
        println!(
            "model check {:?}: statistic {:.3} threshold {:.3} since step {}",
            c.status, c.statistic, c.threshold, c.since_step
        );
    }
}

/// Runs the benchmark and prints its figures.
pub fn bench(args: BenchArgs) -> ExitCode {
    if let Some(BenchWhat::Sessions(a)) = &args.what {
        return match super::sessions::run(a) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("bench sessions: {e}");
                ExitCode::from(2)
            }
        };
    }
    if args.out_of_class {
        super::out_of_class::run(args.sweep_k_f, args.out_of_class_max_cuts);
        return ExitCode::SUCCESS;
    }
    if args.feedback_sweep {
        match super::sweep::run(&super::sweep::Sweep {
            offsets: args.sweep_offsets.iter().map(|p| p / 100.0).collect(),
            noises: args.sweep_noise.clone(),
            k_f: args.sweep_k_f,
            max_cuts: args.sweep_max_cuts,
            seeds: args.sweep_seeds.clone(),
            scenarios: args.sweep_scenarios.clone(),
            planners: args.sweep_planners.clone(),
        }) {
            Ok(()) => return ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("bench: {e}");
                return ExitCode::from(2);
            }
        }
    }
    if args.nlp_only {
        nlp_vs_slsqp(args.nlp_reps.max(1));
        return ExitCode::SUCCESS;
    }
    if args.graph_only {
        graph_vs_numpy(&args);
        return ExitCode::SUCCESS;
    }
    if args.feedback_3d || args.out_of_class_3d {
        feedback_3d(args.observe_every, args.out_of_class_3d);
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
        nlp_vs_slsqp(args.nlp_reps.max(1));
        graph_vs_numpy(&args);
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

/// The search alone against the numpy Algorithm 1 (peer_graph.py), like for like (no
/// debulking, the beam aimed through the point's (x, y) at z = 0, the floor itself):
/// `graph_reps` runs of each side, interleaved so that both see the same load.
fn graph_vs_numpy(args: &BenchArgs) {
    println!(
        "\n== graph search vs numpy Algorithm 1 (peer_graph.py), {} k_f={} rounds={} ==",
        args.scenario, args.k_f, args.rounds
    );
    let kf = args.k_f.to_string();
    let rounds = args.rounds.to_string();
    let job: crate::control::PlanJob = match crate::model::problem::from_value(
        serde_json::json!({"scenario": args.scenario, "seed": 1,
            "planner": {"kind": "graph-search", "debulk": "none", "aim": "plane",
                "pseudo_constraint": 0, "k_f": args.k_f, "max_rounds": args.rounds}}),
    ) {
        Ok(job) => job,
        Err(e) => {
            println!("graph comparison: {e}");
            return;
        }
    };
    let reps = args.graph_reps.max(1);
    let (mut peer_rate, mut our_rate) = (Vec::new(), Vec::new());
    for _ in 0..reps {
        // With --no-peers, our side alone (the peer's line is left out).
        let p = if args.no_peers {
            serde_json::Value::Null
        } else {
            match report::run_peer("peer_graph.py", &[&args.scenario, &kf, &rounds, "1"]) {
                Err(e) => {
                    println!("peer_graph.py: {e}");
                    return;
                }
                Ok(mut peers) if !peers.is_empty() => peers.swap_remove(0),
                Ok(_) => {
                    println!("peer_graph.py printed nothing");
                    return;
                }
            }
        };
        let runs = args.graph_ours_runs.max(1);
        let (r, first) = report::timed(|| report::run(&job));
        let mut times = vec![first];
        for _ in 1..runs {
            times.push(report::timed(|| report::run(&job)).1);
        }
        let (best, secs) = best_median(&mut times);
        let ours = r.stats.nodes_expanded as f64 / secs;
        if args.no_peers {
            println!(
                "ours (median of {runs}): {ours:.0} expansions/s, mse {:.4e}, {secs:.3}s (best {best:.3}s)",
                r.metrics.mse
            );
            continue;
        }
        let peer = p["expansions_per_s"].as_f64().unwrap_or(f64::NAN);
        println!(
            "peer: {:.0} expansions/s, mse {:.4e}, {:.2}s | ours (median of {runs}): {:.0} expansions/s, mse {:.4e}, {:.3}s | expansions/s ratio {:.0}x",
            peer, p["mse"].as_f64().unwrap_or(f64::NAN), p["seconds"].as_f64().unwrap_or(f64::NAN),
            ours, r.metrics.mse, secs, ours / peer
        );
        peer_rate.push(peer);
        our_rate.push(ours);
    }
    if reps > 1 && !args.no_peers {
        // Rates: the best is the largest.
        let (pb, pm) = best_median(&mut peer_rate.iter().map(|x| -x).collect::<Vec<_>>());
        let (ob, om) = best_median(&mut our_rate.iter().map(|x| -x).collect::<Vec<_>>());
        println!(
            "best: peer {:.0}, ours {:.0} expansions/s, ratio {:.0}x | median: peer {:.0}, ours {:.0}, ratio {:.0}x",
            -pb, -ob, ob / pb, -pm, -om, om / pm
        );
    }
}

/// BLAS thread variables the nonlinear peer runs with unless the caller set them: one
/// thread. On this size (100 x 100) threading gains nothing, and on a loaded machine
/// OpenBLAS's spinning threads made the peer's time drift by 10x between runs; one thread
/// is also the peer's fastest, so the ratio is conservative.
const PEER_BLAS_THREADS: [&str; 3] = ["OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"];

/// Best and median of a list of seconds.
fn best_median(v: &mut [f64]) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let med = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    (v[0], med)
}

/// One nonlinear round (and the full job) against scipy SLSQP on each 2-D scenario: `reps`
/// runs of each side, interleaved so that both see the same load, best and median.
fn nlp_vs_slsqp(reps: usize) {
    let envs: Vec<(&str, &str)> = PEER_BLAS_THREADS
        .iter()
        .filter(|v| std::env::var_os(v).is_none())
        .map(|v| (*v, "1"))
        .collect();
    println!(
        "\n== nonlinear optimisation vs scipy SLSQP (peer_nlp.py{}), {reps} runs each side, interleaved ==",
        if envs.is_empty() { "" } else { ", BLAS on 1 thread" }
    );
    for name in ["square-well", "sawtooth", "two-cut"] {
        let mut peer_s = Vec::new();
        let mut peer = None;
        let mut ours: [(Vec<f64>, Option<crate::control::PlanResult>); 2] =
            [(Vec::new(), None), (Vec::new(), None)];
        for _ in 0..reps {
            match report::run_peer_with("peer_nlp.py", &[name], &envs) {
                Err(e) => {
                    println!("peer_nlp.py: {e}");
                    return;
                }
                Ok(mut p) if !p.is_empty() => {
                    let p = p.swap_remove(0);
                    peer_s.push(p["seconds"].as_f64().unwrap_or(f64::NAN));
                    peer = Some(p);
                }
                Ok(_) => {
                    println!("peer_nlp.py printed nothing");
                    return;
                }
            }
            // Like for like (one solve from the initial surface), then the full job.
            for (i, rounds) in [Some(1), None].into_iter().enumerate() {
                let mut j = serde_json::json!({"scenario": name, "seed": 1,
                    "planner": {"kind": "nonlinear-opt"}});
                if let Some(r) = rounds {
                    j["planner"]["max_rounds"] = serde_json::json!(r);
                }
                let job: crate::control::PlanJob =
                    crate::model::problem::from_value(j).expect("bench job");
                let (r, secs) = report::timed(|| report::run(&job));
                ours[i].0.push(secs);
                ours[i].1 = Some(r);
            }
        }
        let Some(p) = peer else { return };
        let (pb, pmed) = best_median(&mut peer_s);
        let pm = p["mse"].as_f64().unwrap_or(f64::NAN);
        println!(
            "{name:<12} peer (one solve)   mse {pm:.4e} viol {:.3} best {pb:.3}s median {pmed:.3}s",
            p["violation_fraction"].as_f64().unwrap_or(f64::NAN)
        );
        for ((times, r), label) in ours.iter_mut().zip(["ours, one round", "ours, full job"]) {
            let Some(r) = r else { continue };
            let (ob, omed) = best_median(times);
            println!(
                "{name:<12} {label:<17} mse {:.4e} viol {:.3} best {ob:.4}s median {omed:.4}s | peer/ours time best {:.1}x median {:.1}x, mse ours/peer {:.3}",
                r.metrics.mse, r.metrics.violation_fraction, pb / ob, pmed / omed, r.metrics.mse / pm
            );
        }
    }
}
