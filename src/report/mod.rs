//! Reports: [`reproduce`] (the paper's experiments beside ours) and [`bench`] (side-by-side
//! timing against the peers in `../shared/peers`), and the helpers both use. Figures are
//! printed, never asserted.

pub mod bench;
pub mod out_of_class;
pub mod reproduce;
pub mod sessions;
pub mod sweep;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use serde_json::{json, Value};

use crate::control::{self, PlanJob, PlanResult};
use crate::model::problem::from_value;

/// The paper's Table I: (scenario, graph MSE, graph minutes, NLP MSE, NLP minutes).
pub const PAPER_TABLE_I: [(&str, f64, f64, f64, &str); 3] = [
    ("square-well", 1.49e-2, 13.7, 1.72e-2, "<1"),
    ("sawtooth", 1.14e-2, 18.6, 1.84e-2, "<1"),
    ("two-cut", 24.5e-5, 15.2, 2.63e-5, "<1"),
];
/// The paper's Table II (two-cut, plant 5% off): (column, MSE, % violation, runtime).
pub const PAPER_TABLE_II: [(&str, f64, f64, &str); 4] = [
    ("graph-search feed-forward", 52.8e-4, 42.0, "14 min"),
    ("graph-search feedback", 4.06e-4, 14.0, "62 min"),
    ("nonlinear-opt feed-forward", 88.2e-4, 58.0, "<1 min"),
    ("nonlinear-opt feedback", 1.54e-4, 0.0, "60 min"),
];

/// The planner object of a report planner name: `graph-search` (the defaults: in
/// feed-forward the hybrid with a nonlinear debulk, in feedback the search alone),
/// `graph-search-alone` (the paper's Algorithm 1 alone, `debulk: none`),
/// `graph-search-hybrid` (`debulk: nonlinear-opt` in every mode) or `nonlinear-opt`.
pub fn planner_json(planner: &str) -> Value {
    match planner {
        "graph-search-alone" => json!({"kind": "graph-search", "debulk": "none"}),
        "graph-search-hybrid" => json!({"kind": "graph-search", "debulk": "nonlinear-opt"}),
        kind => json!({"kind": kind}),
    }
}

/// The job a reproduction runs: defaults everywhere but the scenario, planner and control.
pub fn paper_job(scenario: &str, planner: &str, control: Option<&str>, seed: u64) -> PlanJob {
    let mut j = json!({"scenario": scenario, "planner": planner_json(planner), "seed": seed});
    if let Some(mode) = control {
        j["control"] = json!({"mode": mode, "plant": {"beta": 2.995 * 0.95, "phi": 1.939 * 0.95}});
    }
    from_value(j).expect("a well-formed built-in job")
}

/// Runs a job and returns its result (the built-in jobs always validate).
pub fn run(job: &PlanJob) -> PlanResult {
    control::plan(job).expect("a valid built-in job")
}

/// Where `shared/` lies: `ABLATION_SHARED_DIR`, else `../shared` beside the current
/// directory or beside the crate.
pub fn shared_dir() -> PathBuf {
    if let Ok(d) = std::env::var("ABLATION_SHARED_DIR") {
        return PathBuf::from(d);
    }
    for c in [
        PathBuf::from("../shared"),
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"),
    ] {
        if c.join("peers").is_dir() {
            return c;
        }
    }
    PathBuf::from("../shared")
}

/// Runs a peer script and returns its JSON lines; says so when the peers are not here.
pub fn run_peer(script: &str, args: &[&str]) -> Result<Vec<Value>, String> {
    run_peer_with(script, args, &[])
}

/// [`run_peer`] with extra environment variables for the script.
pub fn run_peer_with(
    script: &str,
    args: &[&str],
    envs: &[(&str, &str)],
) -> Result<Vec<Value>, String> {
    let path = shared_dir().join("peers").join(script);
    if !path.is_file() {
        return Err(format!(
            "{} is not here, so this comparison is skipped (the peers come with the \
             project's shared/ folder beside the checkout, or set ABLATION_SHARED_DIR)",
            path.display()
        ));
    }
    let out = Command::new("python3")
        .arg(&path)
        .args(args)
        .envs(envs.iter().copied())
        .output()
        .map_err(|e| format!("cannot run python3 {}: {e}", path.display()))?;
    if !out.status.success() {
        return Err(format!(
            "{} failed: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ));
    }
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).map_err(|e| format!("peer output {l:?}: {e}")))
        .collect()
}

/// Peak resident memory of this process (VmHWM), MiB, where /proc tells.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Seconds a closure takes, with its value.
pub fn timed<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let v = f();
    (v, t.elapsed().as_secs_f64())
}
