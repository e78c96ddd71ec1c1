//! docs/benchmarks.md quotes `ablation-planner reproduce` verbatim between two markers. The
//! cheap rows of that output (the nonlinear planner's, well under a second each) are planned
//! again here with the same jobs and compared with the quoted figures, so the document
//! cannot drift from what the code computes. The expensive rows are the same command's
//! output, pasted with these, and move with them when the plans change.

use std::path::PathBuf;

use ablation_planner::control::PlanResult;
use ablation_planner::report::{paper_job, run};

const BEGIN: &str = "<!-- reproduce: begin -->";
const END: &str = "<!-- reproduce: end -->";

/// The quoted output of `reproduce`, between the markers.
fn quoted() -> String {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("docs/benchmarks.md");
    let doc = std::fs::read_to_string(&path).expect("docs/benchmarks.md is readable");
    let start = doc
        .find(BEGIN)
        .expect("docs/benchmarks.md has the begin marker")
        + BEGIN.len();
    let len = doc[start..]
        .find(END)
        .expect("docs/benchmarks.md has the end marker");
    doc[start..start + len].to_string()
}

/// The line of `quoted` whose label (before the first `|`) is `label`.
fn row<'a>(quoted: &'a str, label: &str) -> Vec<&'a str> {
    let line = quoted
        .lines()
        .find(|l| l.split('|').next().map(str::trim) == Some(label))
        .unwrap_or_else(|| panic!("docs/benchmarks.md quotes no row {label:?}"));
    line.split('|').map(str::trim).collect()
}

/// MSE, violation percentage and cut count as `reproduce` prints them.
fn printed(r: &PlanResult) -> [String; 3] {
    [
        format!("{:.3e}", r.metrics.mse),
        format!("{:.1}", 100.0 * r.metrics.violation_fraction),
        r.cuts.len().to_string(),
    ]
}

/// The first three numbers of a column group (MSE, viol%, cuts; the runtime is not
/// compared).
fn figures(group: &str) -> [String; 3] {
    let f: Vec<&str> = group.split_whitespace().collect();
    assert!(
        f.len() >= 3,
        "a column group with fewer than 3 figures: {group:?}"
    );
    [f[0].into(), f[1].into(), f[2].into()]
}

#[test]
fn table_one_nonlinear_rows_match_the_planner() {
    let q = quoted();
    for name in ["square-well", "sawtooth", "two-cut"] {
        // name | paper GS | ours GS | paper NLP | ours NLP
        let cols = row(&q, name);
        assert_eq!(cols.len(), 5, "Table I row {name}: {cols:?}");
        let r = run(&paper_job(name, "nonlinear-opt", None, 1));
        assert_eq!(
            figures(cols[4]),
            printed(&r),
            "Table I, {name}, nonlinear: docs/benchmarks.md against the planner (re-run \
             `ablation-planner reproduce` and paste its output)"
        );
    }
}

#[test]
fn table_two_nonlinear_feed_forward_matches_the_planner() {
    let q = quoted();
    // label | paper MSE viol% runtime | ours MSE viol% cuts runtime
    let cols = row(&q, "nonlinear-opt feed-forward");
    assert_eq!(cols.len(), 3, "Table II row: {cols:?}");
    let mut job = paper_job("two-cut", "nonlinear-opt", Some("feedforward"), 1);
    if let Some(c) = job.control.as_mut() {
        c.identify = Some(false);
    }
    assert_eq!(
        figures(cols[2]),
        printed(&run(&job)),
        "Table II, nonlinear-opt feed-forward: docs/benchmarks.md against the planner"
    );
}
