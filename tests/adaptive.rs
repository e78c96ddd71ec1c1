//! Adaptive robust feedback (docs/model.md 5.5): the executed cut is safe for every corner
//! of the credible box, robust feed-forward holds for plants anywhere in its box, and the
//! noise-aware stopping rule.

use ablation_planner::control::feedback::{self, Next};
use ablation_planner::control::{self, StopReason};
use ablation_planner::metrics;
use ablation_planner::model::{Cut, Problem, Surface, Tissue};
use ablation_planner::planner::unsteered;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

#[path = "common/feedback.rs"]
mod fbtest;
use fbtest::{job, new_violations};

/// Runs identifying feedback on the job's plant one cut at a time, the way a session
/// does: `each` sees every decision before its cut is executed (the state that decided
/// it, the cut, the plant's true surface, the cut's number) and may stop the run with an
/// error. Returns the plant's true surface at the end.
fn walk<E>(
    v: &control::ValidJob,
    mut each: impl FnMut(&feedback::FeedbackState, &Cut, &Surface, usize) -> Result<(), E>,
) -> Result<Surface, E> {
    let plant = v.plant.clone().expect("a plant");
    let mut truth = v.problem.initial_surface();
    let (mut state, mut d) = unsteered(|st| feedback::begin(v, st));
    let mut k = 0;
    while let Next::Cut(cut) = d.next {
        each(&state, &cut, &truth, k)?;
        let (t, observed) = plant.step(&truth, &cut, k);
        truth = t;
        k += 1;
        (state, d) = unsteered(|st| feedback::step(v, &state, observed, st));
    }
    Ok(truth)
}

/// Points of `after` below the planning floor of the default pseudo-constraint (the
/// objective, or the floor where it rises above it) that were not below it in `before`.
fn new_below_objective(p: &Problem, before: &Surface, after: &Surface) -> usize {
    let below = |x: f64, y: f64, z: f64| z < p.planning_floor(x, y, 1.0) - 1e-9;
    before
        .points
        .iter()
        .zip(&after.points)
        .filter(|(b, a)| !below(b.x, b.y, b.z) && below(a.x, a.y, a.z))
        .count()
}

/// Walks identifying feedback on `v` and checks that every executed cut, fired on the
/// surface the controller believes, violates nothing for any corner of the credible box it
/// planned against, and for the graph search (`!nonlinear`; pseudo-constraint 1) that no
/// corner overcuts the objective with it either; and that the plant's true surface never
/// goes below the floor.
fn check_corner_safety(v: &control::ValidJob, nonlinear: bool) -> Result<(), TestCaseError> {
    let p = &v.problem;
    let true_surface = walk(v, |state, cut, _truth, k| {
        let e = state.estimate().expect("identifying");
        let believed = state.belief.surface();
        for beta in e.bounds.beta {
            for phi in e.bounds.phi {
                let mut s = believed.clone();
                s.apply(cut, &Tissue { beta, phi }, &p.laser);
                prop_assert_eq!(
                    new_violations(p, &believed, &s),
                    0,
                    "cut {} {:?} on corner ({}, {})",
                    k,
                    cut,
                    beta,
                    phi
                );
                if !nonlinear {
                    prop_assert_eq!(
                        new_below_objective(p, &believed, &s),
                        0,
                        "cut {} {:?} overcuts on corner ({}, {})",
                        k,
                        cut,
                        beta,
                        phi
                    );
                }
            }
        }
        Ok(())
    })?;
    prop_assert_eq!(metrics::violating_points(p, &true_surface), 0);
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 14, ..ProptestConfig::default() })]

    /// Whatever the plant within +-20 % and the sensor noise, every cut the identifying
    /// controller decides, fired on the surface it believes, violates nothing for any
    /// corner of the credible box it planned against; and the plant's true surface never
    /// goes below the floor. On two-cut, and on the unseen problem, whose near-threshold
    /// nonlinear plans make excitation (the default) strengthen the first cuts: the
    /// excited part of a cut stops at the objective raised by the noise margin.
    #[test]
    fn the_executed_cut_is_safe_for_every_corner_of_the_credible_box(
        db in -0.2f64..0.2, dp in -0.2f64..0.2, noisy in any::<bool>(), seed in 0u64..1000,
        nonlinear in any::<bool>(), unseen in any::<bool>(),
    ) {
        let noise = if noisy { 0.01 } else { 0.0 };
        let truth = Tissue { beta: 2.995 * (1.0 + db), phi: 1.939 * (1.0 + dp) };
        let planner = if nonlinear {
            json!({"kind": "nonlinear-opt", "max_cuts": 4})
        } else {
            json!({"kind": "graph-search", "k_f": 600, "max_cuts": 4})
        };
        let mut j = json!({"scenario": "two-cut", "planner": planner, "seed": seed,
            "control": {"mode": "feedback", "identify": true,
                        "plant": {"beta": truth.beta, "phi": truth.phi, "noise_std": noise}}});
        if unseen {
            j = json!({"problem": ablation_planner::report::sweep::unseen_problem(),
                "planner": j["planner"], "seed": seed, "control": j["control"]});
        }
        let v = job(j).validate().unwrap();
        check_corner_safety(&v, nonlinear)?;
    }
}

/// Identifying graph-search feedback on a plant whose threshold is 20 % below nominal:
/// its power levels follow the estimated threshold, so it fires cuts below the nominal
/// phi (which the nominal levels, phi / dt to E_max, never offer) and keeps cutting to its
/// budget instead of stopping early with most of the shallow work undone; nothing violates.
#[test]
fn identifying_search_levels_follow_the_estimated_threshold() {
    let nominal_phi = 1.939;
    let v = job(json!({"scenario": "two-cut", "seed": 1,
        "planner": {"kind": "graph-search", "k_f": 2000, "max_cuts": 30},
        "control": {"mode": "feedback",
                    "plant": {"beta": 2.995 * 0.8, "phi": nominal_phi * 0.8, "noise_std": 0.0}}}))
    .validate()
    .unwrap();
    assert!(v.identify.is_some(), "feedback identifies by default");
    let r = feedback_run(&v);
    assert_eq!(r.stop, StopReason::MaxCuts, "{} cuts", r.cuts.len());
    assert!(
        r.cuts.iter().any(|c| c.power < nominal_phi),
        "some cut below the nominal threshold: {:?}",
        r.cuts.iter().map(|c| c.power).collect::<Vec<_>>()
    );
    assert_eq!(metrics::violating_points(&v.problem, &r.truth), 0);
}

/// The corners of the box beta, phi in [(1 - u), (1 + u)] x nominal, and `n` seeded tissues
/// drawn uniformly inside it.
fn tissues_in_box(nominal: Tissue, u: f64, n: usize, seed: u64) -> Vec<Tissue> {
    let mut out = Vec::new();
    for fb in [1.0 - u, 1.0 + u] {
        for fp in [1.0 - u, 1.0 + u] {
            out.push(Tissue {
                beta: nominal.beta * fb,
                phi: nominal.phi * fp,
            });
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..n {
        out.push(Tissue {
            beta: nominal.beta * rng.random_range(1.0 - u..=1.0 + u),
            phi: nominal.phi * rng.random_range(1.0 - u..=1.0 + u),
        });
    }
    out
}

/// `planner.robust: 0.2`: the whole open-loop plan, simulated on every corner of the box and
/// on random tissues inside it, violates nothing, with either planner (the graph search
/// alone and as the hybrid), on two scenarios; without it some plant in the box violates.
#[test]
fn robust_feedforward_holds_for_plants_anywhere_in_the_box() {
    let u = 0.2;
    for scenario in ["two-cut", "square-well"] {
        for planner in [
            json!({"kind": "graph-search", "k_f": 3000, "debulk": "none"}),
            json!({"kind": "graph-search", "k_f": 3000}),
            json!({"kind": "nonlinear-opt"}),
        ] {
            let run = |robust: Option<f64>| {
                let mut pl = planner.clone();
                if let Some(u) = robust {
                    pl["robust"] = json!(u);
                }
                let j = job(json!({"scenario": scenario, "planner": pl, "seed": 5}));
                let v = j.validate().unwrap();
                (v.problem.clone(), control::plan(&j).unwrap())
            };
            let (p, r) = run(Some(u));
            let start = p.initial_surface();
            let c0 = metrics::cost(&p, &start, 2.0);
            assert!(
                !r.cuts.is_empty() && r.metrics.cost < 0.5 * c0,
                "{scenario} {planner}: the robust plan still removes tissue: {:?}",
                r.metrics.cost
            );
            for t in tissues_in_box(p.tissue, u, 24, 11) {
                let mut s = start.clone();
                s.apply_all(&r.cuts, &t, &p.laser);
                assert_eq!(
                    metrics::violating_points(&p, &s),
                    0,
                    "{scenario} {planner}: plant {t:?}"
                );
            }
            let (_, plain) = run(None);
            let worst = p.tissue.low_corner(u);
            let mut s = start.clone();
            s.apply_all(&plain.cuts, &worst, &p.laser);
            assert!(
                metrics::violating_points(&p, &s) > 0,
                "{scenario} {planner}: without robust the low corner violates"
            );
        }
    }
}

/// The noise-aware stopping rule: a noisy identifying run stops (converged) once the gain
/// left is within what the noise explains, before its budget; its last re-plan's threshold
/// is the one docs/model.md 5.5 derives from the belief.
#[test]
fn identifying_feedback_stops_when_the_gain_is_within_the_noise() {
    // The graph search: the nonlinear planner's safe lead cuts shrink to near its
    // threshold and can go on past any budget (seed 2 did not converge in 400 cuts). Since
    // the search's levels follow the estimated threshold it finishes the plant's low-phi
    // tissue instead of stopping after ~20 cuts, so the budget is well above the ~75 cuts
    // this run takes.
    let j = job(json!({"scenario": "two-cut", "seed": 1,
        "planner": {"kind": "graph-search", "k_f": 2000, "max_cuts": 120},
        "control": {"mode": "feedback", "identify": true,
                    "plant": {"beta": 2.995 * 1.2, "phi": 1.939 * 0.8, "noise_std": 0.01}}}));
    let v = j.validate().unwrap();
    let r = feedback_run(&v);
    assert_eq!(r.stop, StopReason::Converged);
    assert!(
        r.cuts.len() < 120 && r.cuts.len() >= 5,
        "{} cuts",
        r.cuts.len()
    );
    let tau = feedback::noise_gain(&r.state.belief);
    // Every point observed at least once with sd 0.01: the threshold is of the order of
    // n sigma^2 / 2 = 5e-3, and below the noise-free bound of every point at sigma^2.
    let n = r.truth.len() as f64;
    assert!(
        tau > 0.0 && tau <= 1e-4 * (n / 2.0 + 3.0 * (1.25 * n).sqrt()),
        "{tau}"
    );
    assert_eq!(metrics::violating_points(&v.problem, &r.truth), 0);
}

fn feedback_run(v: &control::ValidJob) -> feedback::Run {
    unsteered(|st| feedback::run(v, st))
}

/// The threshold matches its derivation: over many surfaces of pure noise (already at the
/// objective), the gain a plan could show by removing the positive errors exceeds it rarely.
#[test]
fn the_noise_threshold_is_rarely_exceeded_by_pure_noise() {
    let (n, sigma) = (100, 0.01);
    let belief = feedback::Belief {
        surface: vec![[0.0; 3]; n],
        var: vec![sigma * sigma; n],
        estimator: None,
        bias: Vec::new(),
        sensed: false,
    };
    let tau = feedback::noise_gain(&belief);
    let expect = sigma * sigma * (n as f64 / 2.0 + 3.0 * (1.25 * n as f64).sqrt());
    assert!((tau - expect).abs() < 1e-12 * expect, "{tau} vs {expect}");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let trials = 4000;
    let over = (0..trials)
        .filter(|_| {
            let g: f64 = (0..n)
                .map(|_| {
                    (sigma * control::plant::gaussian(&mut rng))
                        .max(0.0)
                        .powi(2)
                })
                .sum();
            g > tau
        })
        .count();
    assert!(
        over * 100 <= trials,
        "{over} of {trials} pure-noise gains exceed it"
    );
    // An exactly known surface: no gain is noise.
    let exact = feedback::Belief::of(&Surface::from_triples(&[[0.0; 3]; 4]));
    assert_eq!(feedback::noise_gain(&exact), 0.0);
}

/// Consistency through the real loop: identifying feedback on a noisy plant (the estimator
/// fed by the loop's own measurements and beliefs), 40 seeds: the final 3-sd credible box
/// holds the true tissue in at least 95 % of the runs.
#[test]
fn the_loops_credible_box_holds_the_truth_in_95_percent_of_noisy_runs() {
    let truth = Tissue {
        beta: 2.995 * 0.9,
        phi: 1.939 * 1.08,
    };
    let mut held = 0;
    for seed in 0..40u64 {
        let v = job(json!({"scenario": "two-cut", "seed": seed,
            "planner": {"kind": "nonlinear-opt", "max_cuts": 5},
            "control": {"mode": "feedback", "identify": true,
                        "plant": {"beta": truth.beta, "phi": truth.phi, "noise_std": 0.01}}}))
        .validate()
        .unwrap();
        let r = feedback_run(&v);
        let e = r.state.estimate().expect("identifying");
        let b = e.bounds;
        if b.beta[0] <= truth.beta
            && truth.beta <= b.beta[1]
            && b.phi[0] <= truth.phi
            && truth.phi <= b.phi[1]
        {
            held += 1;
        }
        assert_eq!(
            metrics::violating_points(&v.problem, &r.truth),
            0,
            "seed {seed}"
        );
    }
    assert!(held >= 38, "held {held} of 40");
}

/// The belief's height sd is honest: over noisy identifying runs, the believed height of
/// a point lies more than 3 of its sds above the plant's true one (the direction that lets
/// a cut go below the floor) in well under 1 % of the point-steps, and the squared error in
/// sds averages about 1. The tissue estimate's error is the same for every cut a point
/// sees, so it must add up over them (docs/model.md 5.5, "Noise"); counted as independent
/// from cut to cut, sawtooth seed 3 had 3.3 % of its point-steps beyond 3 sd, a mean
/// squared error of 2.1 sd^2, and 2 violating points after 200 cuts.
#[test]
fn the_belief_height_sd_covers_its_error() {
    let (mut n, mut over, mut ss) = (0usize, 0usize, 0.0f64);
    for (scenario, seed) in [("sawtooth", 3), ("square-well", 1)] {
        let v = job(json!({"scenario": scenario, "seed": seed,
            "planner": {"kind": "nonlinear-opt", "max_cuts": 200},
            "control": {"mode": "feedback", "identify": true,
                        "plant": {"beta": 2.995 * 0.8, "phi": 1.939 * 0.8, "noise_std": 0.01}}}))
        .validate()
        .unwrap();
        let truth = walk(&v, |state, _cut, truth, _k| {
            let believed = state.belief.surface();
            for (i, q) in truth.points.iter().enumerate() {
                let sd = state.belief.var_at(i).sqrt();
                if sd > 0.0 {
                    let z = (believed.points[i].z - q.z) / sd;
                    n += 1;
                    ss += z * z;
                    over += usize::from(z > 3.0);
                }
            }
            Ok::<(), ()>(())
        })
        .unwrap();
        assert_eq!(
            metrics::violating_points(&v.problem, &truth),
            0,
            "{scenario}"
        );
    }
    let (frac, mean) = (over as f64 / n as f64, ss / n as f64);
    assert!(n > 10_000, "{n} point-steps");
    assert!(
        frac < 0.01 && mean < 1.3,
        "beyond 3 sd {frac}, mean squared {mean}"
    );
}

/// The estimate's relative error (the worse of beta and phi) and relative sd once `cuts`
/// cuts ran identifying feedback on `v`'s plant.
fn estimate_after(v: &control::ValidJob, cuts: usize) -> (f64, f64) {
    let plant = v.plant.clone().expect("a plant");
    let mut last = None;
    let stop: Result<Surface, ()> = walk(v, |state, _cut, _truth, k| {
        last = state.estimate();
        if k >= cuts {
            Err(())
        } else {
            Ok(())
        }
    });
    assert!(stop.is_err(), "the run stopped before {cuts} cuts");
    let e = last.expect("identifying");
    let t = plant.tissue;
    let err = (e.beta / t.beta - 1.0)
        .abs()
        .max((e.phi / t.phi - 1.0).abs());
    let sd = (e.beta_sd / e.beta).max(e.phi_sd / e.phi);
    (err, sd)
}

/// `control.excite` (docs/model.md 5.5, "Excitation"): the unseen problem's nonlinear
/// plans lead with near-threshold cuts (about 3 W against phi 1.94), whose rows span too
/// little delivered energy to separate 1/beta from phi/beta. With excitation (the
/// default) the first cuts are fired stronger where no tissue of the box can overcut, and
/// after 5 cuts the estimate is within 3 % of the plant with a much smaller sd; without it
/// beta is 3.4 % off (the sweep's one miss, `bench --feedback-sweep`).
#[test]
fn excitation_identifies_a_plan_of_near_threshold_cuts() {
    let run = |excite: Option<f64>| {
        let mut control = json!({"mode": "feedback", "identify": true,
            "plant": {"beta": 2.995 * 0.9, "phi": 1.939, "noise_std": 0.01}});
        if let Some(x) = excite {
            control["excite"] = json!(x);
        }
        let v = job(
            json!({"problem": ablation_planner::report::sweep::unseen_problem(),
            "planner": {"kind": "nonlinear-opt", "max_cuts": 200}, "seed": 1,
            "control": control}),
        )
        .validate()
        .unwrap();
        estimate_after(&v, 5)
    };
    let (err_off, sd_off) = run(Some(0.0));
    let (err_on, sd_on) = run(None);
    assert!(err_on <= 0.03, "excited: error {err_on} after 5 cuts");
    assert!(
        sd_on < 0.5 * sd_off,
        "excited relative sd {sd_on} against {sd_off} without"
    );
    assert!(err_off > err_on, "{err_off} without, {err_on} with");
}

/// Table II's plant without noise (the paper's condition), identifying nonlinear feedback:
/// the estimate is exact after one cut, and the run stops `converged` once the only lead
/// cut that is safe for the lead box removes nothing, instead of firing that cut at the
/// threshold to the 500-round budget. Every executed cut removes material from the
/// plant's surface.
#[test]
fn identifying_nonlinear_feedback_stops_when_its_lead_cut_removes_nothing() {
    let v = job(
        json!({"scenario": "two-cut", "seed": 1, "planner": {"kind": "nonlinear-opt"},
        "control": {"mode": "feedback", "identify": true,
                    "plant": {"beta": 2.995 * 0.95, "phi": 1.939 * 0.95}}}),
    )
    .validate()
    .unwrap();
    let plant = v.plant.clone().expect("a plant");
    let mut useless = Vec::new();
    let truth: Result<Surface, ()> = walk(&v, |_state, cut, truth, k| {
        let mut after = truth.clone();
        after.apply(cut, &plant.tissue, &v.problem.laser);
        let moved = after
            .points
            .iter()
            .zip(&truth.points)
            .any(|(a, b)| (a - b).norm() > feedback::MIN_REMOVED_DEPTH);
        if !moved {
            useless.push(k);
        }
        Ok(())
    });
    let r = feedback_run(&v);
    assert_eq!(r.stop, StopReason::Converged, "{} cuts", r.cuts.len());
    assert!(r.cuts.len() < 200, "{} cuts", r.cuts.len());
    assert!(useless.is_empty(), "cuts that removed nothing: {useless:?}");
    assert_eq!(metrics::violating_points(&v.problem, &truth.unwrap()), 0);
}

/// Excitation spreads the regressor against noise; with a noiseless sensor two rows pin
/// theta exactly, so the default `excite` changes nothing there: the same cuts as
/// `excite: 0`.
#[test]
fn excitation_is_off_without_noise() {
    let run = |excite: f64| {
        let v = job(
            json!({"problem": ablation_planner::report::sweep::unseen_problem(),
            "planner": {"kind": "graph-search", "k_f": 600, "max_cuts": 6}, "seed": 3,
            "control": {"mode": "feedback", "identify": true, "excite": excite,
                        "plant": {"beta": 2.995 * 0.9, "phi": 1.939, "noise_std": 0.0}}}),
        )
        .validate()
        .unwrap();
        feedback_run(&v).cuts
    };
    assert_eq!(run(0.01), run(0.0));
}

/// `control.excite` outside [0, 1], or without identifying feedback, is refused with the
/// field named.
#[test]
fn bad_excite_is_refused_naming_the_field() {
    for control in [
        json!({"mode": "feedback", "excite": -0.1}),
        json!({"mode": "feedback", "excite": 1.5}),
        json!({"mode": "feedback", "identify": false, "excite": 0.01}),
        json!({"mode": "feedforward", "excite": 0.01}),
    ] {
        let errs = job(json!({"scenario": "two-cut", "control": control.clone()}))
            .validate()
            .expect_err("refused")
            .errors;
        assert!(
            errs.iter().any(|f| f.field == "control.excite"),
            "{control}: {errs:?}"
        );
    }
}

/// A narrow box-shaped well (9 points, 0.63 mm wide, 0.7 mm deep) in tissue whose plant
/// has beta 5 % and phi 12 % above nominal. The nominal plan fires near-threshold cuts
/// (about 1.8 W against the plant's phi 1.97) that remove nothing from the plant, so no
/// point moves clearly and the estimator has no row: before censored points were learnt
/// from, the run repeated such cuts to its 200-cut budget with the estimate at the prior
/// and the well untouched (remaining 100 %, with and without noise). Now the points those
/// cuts reached without moving raise phi's estimate and its box's low edge, the lead cut
/// is kept safe for the box's own corner, and the run cuts the well.
#[test]
fn cuts_that_remove_nothing_teach_the_threshold() {
    let n = 96;
    let xs: Vec<f64> = (0..n)
        .map(|i| -2.85 + 6.6 * i as f64 / (n - 1) as f64)
        .collect();
    let zd: Vec<f64> = (0..n)
        .map(|i| if (52..=60).contains(&i) { -0.7 } else { 0.0 })
        .collect();
    let zc: Vec<f64> = zd.iter().map(|z| z - 0.45).collect();
    let truth = Tissue {
        beta: 3.1 * 1.05,
        phi: 1.76 * 1.12,
    };
    for noise in [0.0, 0.01] {
        for seed in [1, 2] {
            let j = job(json!({
                "problem": {"grid": {"x": xs}, "objective": zd, "constraint": zc,
                            "tissue": {"beta": 3.1, "phi": 1.76}},
                "planner": {"kind": "graph-search", "k_f": 2000, "max_cuts": 200},
                "seed": seed,
                "control": {"mode": "feedback", "identify": true,
                            "plant": {"beta": truth.beta, "phi": truth.phi, "noise_std": noise}}
            }));
            let r = control::plan(&j).unwrap();
            let m = &r.metrics;
            let what = format!("noise {noise}, seed {seed}: {m:?}");
            assert_eq!(m.violating_points, 0, "{what}");
            assert!(m.remaining_pct < 25.0, "{what}");
            let id = r.identification.as_ref().expect("identifying");
            assert!(id.bounds.contains(truth), "{what}: {id:?}");
            if noise == 0.0 {
                let err = (id.beta / truth.beta - 1.0)
                    .abs()
                    .max((id.phi / truth.phi - 1.0).abs());
                assert!(err < 1e-3, "{what}: estimate {id:?}");
            }
        }
    }
}
