//! A session fed heights by an outside client (docs/model.md, "The sensor"): the height map
//! is the visible surface, not the points, and angled graph-search cuts move points
//! sideways; the controller must read it as safely and as well as the points themselves.

use ablation_planner::control::{Plant, PlantSpec};
use ablation_planner::metrics;
use serde_json::json;

#[path = "common/feedback.rs"]
mod fbtest;
use fbtest::{drive, job, Report};

/// The job a client drives (no plant of its own: the client fires the cuts) and the
/// client's tissue, beta -6 % and phi +3 % of nominal, with noise 0.01 mm.
fn two_cut_graph(seed: u64) -> (ablation_planner::control::ValidJob, Plant) {
    let v = job(json!({
        "scenario": "two-cut",
        "planner": {"kind": "graph-search", "k_f": 3000, "max_cuts": 150},
        "control": {"mode": "feedback", "noise_std": 0.01},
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

#[test]
fn a_graph_search_session_fed_heights_is_as_safe_and_as_good_as_one_fed_points() {
    for seed in [1, 2] {
        let (v, plant) = two_cut_graph(seed);
        let p = &v.problem;
        let start = p.initial_surface();
        let lambda = v.planner.horizon().lambda;
        let points = drive(&v, &plant, Report::Points, seed);
        let heights = drive(&v, &plant, Report::Heights { drop_every: 0 }, seed);
        // A sensor that misses every 7th height: no information there, still safe.
        let gaps = drive(&v, &plant, Report::Heights { drop_every: 7 }, seed);
        let mg = metrics::evaluate(p, &start, &gaps.truth, lambda);
        assert_eq!(mg.violating_points, 0, "seed {seed}: heights with nulls");
        let mp = metrics::evaluate(p, &start, &points.truth, lambda);
        let mh = metrics::evaluate(p, &start, &heights.truth, lambda);
        eprintln!(
            "seed {seed}: points {} cuts mse {:.3e} viol {}; heights {} cuts mse {:.3e} viol {}; with nulls {} cuts mse {:.3e}",
            points.cuts, mp.mse, mp.violating_points, heights.cuts, mh.mse, mh.violating_points,
            gaps.cuts, mg.mse
        );
        assert_eq!(mp.violating_points, 0);
        assert_eq!(mh.violating_points, 0, "seed {seed}: fed heights");
        assert!(
            mh.mse <= 1.5 * mp.mse,
            "seed {seed}: MSE fed heights {:.3e}, fed points {:.3e}",
            mh.mse,
            mp.mse
        );
    }
}

/// Batches (every cut of a plan, as 3-D feedback executes them) keep the tunnel guard when
/// the belief is read from heights: an angled cut that pushes a crater's wall under the
/// healthy surface beside it, below the objective, is weakened until it digs none, or
/// left out; without heights the batch keeps it (the floor alone allows it).
#[test]
fn a_batch_read_from_heights_digs_no_tunnel() {
    use ablation_planner::control::{feedback, tunnel};
    use ablation_planner::model::Cut;
    let (v, _) = two_cut_graph(1);
    let p = &v.problem;
    // The objective's own two cuts: the crater's right wall leans at 0.35 rad.
    let mut now = p.initial_surface();
    now.apply(&Cut::vertical(-1.0, 0.0, 10.0), &p.tissue, &p.laser);
    let lean = Cut {
        x: 1.0,
        y: 0.0,
        theta_x: 0.3491,
        theta_y: 0.0,
        power: 10.0,
    };
    now.apply(&lean, &p.tissue, &p.laser);
    // More beams along that wall push its points on, under the healthy surface beside it.
    let candidates = (0..=11).flat_map(|i| {
        [(0.4, 4.0), (0.5, 6.0), (0.6, 4.0), (0.6, 6.0), (0.6, 8.0)].map(|(t, power)| Cut {
            x: 0.9 + 0.1 * i as f64,
            y: 0.0,
            theta_x: t,
            theta_y: 0.0,
            power,
        })
    });
    let digs = |s: &ablation_planner::model::Surface, kept: &[Cut]| {
        let mut s = s.clone();
        kept.iter().any(|k| {
            let d = tunnel::tunnels(p, &s, k, &p.tissue);
            s.apply(k, &p.tissue, &p.laser);
            d
        })
    };
    let mut guarded = 0;
    for c in candidates {
        // The floor alone keeps (or weakens) the cut, and what it keeps digs a tunnel.
        if !digs(
            &now,
            &feedback::safe_batch(p, &now, &[c, c], &p.tissue, 2, false),
        ) {
            continue;
        }
        guarded += 1;
        let kept = feedback::safe_batch(p, &now, &[c, c], &p.tissue, 2, true);
        assert!(!digs(&now, &kept), "{c:?}: {kept:?} digs a tunnel");
    }
    assert!(guarded > 0, "some floor-safe cut digs a tunnel");
}
