//! `reproduce`: the paper's Tables I and II with both planners (and the hybrid), printed
//! beside the paper's figures.

use super::{self as report, PAPER_TABLE_I, PAPER_TABLE_II};

/// Runs every experiment of the two tables with `seed` and prints them.
pub fn reproduce(seed: u64) {
    let bar = indicatif::ProgressBar::new(17);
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
    // Beyond the paper: the hybrid, and feedback that identifies the tissue (docs/model.md
    // 5.5), each beside the paper's row of the same planner.
    let ours = [
        ("hybrid feed-forward (default)", f64::NAN, f64::NAN, "-"),
        ("hybrid feedback", f64::NAN, f64::NAN, "-"),
        (
            "graph-search feedback + identify",
            PAPER_TABLE_II[1].1,
            PAPER_TABLE_II[1].2,
            PAPER_TABLE_II[1].3,
        ),
        (
            "nonlinear-opt feedback + identify",
            PAPER_TABLE_II[3].1,
            PAPER_TABLE_II[3].2,
            PAPER_TABLE_II[3].3,
        ),
    ];
    for (i, (label, mse, viol, rt)) in PAPER_TABLE_II.iter().chain(&ours).enumerate() {
        bar.set_message(label.to_string());
        let planner = match i {
            0 | 1 | 6 => "graph-search-alone",
            2 | 3 | 7 => "nonlinear-opt",
            _ => "graph-search-hybrid",
        };
        let mode = if i % 2 == 0 && i < 6 {
            "feedforward"
        } else {
            "feedback"
        };
        let mut job = report::paper_job("two-cut", planner, Some(mode), seed);
        // The paper's rows plan with the nominal tissue (`identify: false`); ours identify.
        if let Some(c) = job.control.as_mut() {
            c.identify = Some(i >= 6);
        }
        let r = report::run(&job);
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
    println!("Beyond the paper: graph search with its default nonlinear debulk (docs/model.md 5.4 hybrid)");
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
        "{:<33} | {:>9} {:>6} {:>8} | {:>9} {:>6} {:>5} {:>9}",
        "", "MSE", "viol%", "runtime", "MSE", "viol%", "cuts", "runtime s"
    );
    for (label, mse, viol, rt, r) in rows2 {
        // The paper has no hybrid rows; the identify rows repeat the paper's feedback row.
        let (mse, viol) = if mse.is_nan() {
            ("-".to_string(), "-".to_string())
        } else {
            (format!("{mse:.3e}"), format!("{viol:.0}"))
        };
        println!(
            "{:<33} | {:>9} {:>6} {:>8} | {:>9.3e} {:>6.1} {:>5} {:>9.2}",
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
