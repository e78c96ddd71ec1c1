//! Unit tests of the estimator.

use super::censored::*;
use super::*;
use crate::control::Plant;
use crate::model::Problem;
use crate::scenario;

fn two_cut() -> Problem {
    scenario::problem("two-cut").unwrap().validate().unwrap()
}

/// Fires `cuts` on a plant and feeds the estimator, as the feedback loop does.
fn identify(truth: Tissue, noise: f64, seed: u64, cuts: &[Cut], sensor: bool) -> Estimator {
    let p = two_cut();
    let plant = Plant {
        tissue: truth,
        laser: p.laser.clone(),
        noise_std: noise,
        seed,
        ..Plant::nominal(&p, seed)
    };
    let mut est = Estimator::new(p.tissue, 0.2, sensor.then_some(noise));
    let mut t = p.initial_surface();
    let mut seen = t.clone();
    for (k, c) in cuts.iter().enumerate() {
        let (t2, obs) = plant.step(&t, c, k);
        let rel = if k == 0 { 0.0 } else { 1.0 };
        est.observe_cut(&seen, &obs, c, &p.laser, rel);
        t = t2;
        seen = obs;
    }
    est
}

fn cuts() -> Vec<Cut> {
    (0..6)
        .map(|i| Cut {
            x: -2.0 + 0.8 * i as f64,
            y: 0.0,
            theta_x: if i % 2 == 0 { 0.0 } else { 0.2 },
            theta_y: 0.0,
            power: 4.0 + 1.2 * i as f64,
        })
        .collect()
}

#[test]
fn a_noiseless_plant_is_identified_exactly() {
    let truth = Tissue {
        beta: 2.995 * 0.85,
        phi: 1.939 * 1.12,
    };
    let e = identify(truth, 0.0, 1, &cuts(), true).estimate();
    assert!(e.rows > 20, "{e:?}");
    assert!((e.beta - truth.beta).abs() < 1e-4 * truth.beta, "{e:?}");
    assert!((e.phi - truth.phi).abs() < 1e-4 * truth.phi, "{e:?}");
    assert!(e.bounds.contains(truth));
}

#[test]
fn without_data_the_box_is_the_prior_box() {
    let p = two_cut();
    let e = Estimator::new(p.tissue, 0.2, None).estimate();
    assert_eq!(e.bounds, TissueBox::around(p.tissue, 0.2));
    assert!((e.beta - p.tissue.beta).abs() < 1e-12);
    assert_eq!(e.rows, 0);
}

#[test]
fn the_credible_box_holds_the_truth_on_noisy_plants() {
    let truth = Tissue {
        beta: 2.995 * 0.95,
        phi: 1.939 * 0.95,
    };
    for sensor in [true, false] {
        let mut held = 0;
        for seed in 0..40 {
            let e = identify(truth, 0.01, seed, &cuts(), sensor).estimate();
            if e.bounds.contains(truth) {
                held += 1;
            }
            assert!(e.noise_sd > 0.0);
        }
        assert!(held >= 38, "sensor sd known: {sensor}; held {held} of 40");
    }
}

#[test]
fn log_ndtr_matches_the_normal_cdf_into_its_tails() {
    for (x, want) in [
        (0.0, 0.5_f64),
        (-1.0, 0.158_655_253_931_457_05),
        (1.0, 0.841_344_746_068_542_9),
        (-10.0, 7.619_853_024_160_527e-24),
        (-40.0, 3.655_893_540_915_9e-350_f64.max(f64::MIN_POSITIVE)),
    ] {
        if want <= f64::MIN_POSITIVE {
            // ln Phi(-40) = -804.608...: finite, where Phi itself underflows.
            assert!(
                (log_ndtr(x) + 804.608_442_013_754).abs() < 1e-4,
                "{}",
                log_ndtr(x)
            );
            continue;
        }
        let got = log_ndtr(x);
        assert!(
            (got - want.ln()).abs() < 2e-7,
            "x {x}: {got} against {}",
            want.ln()
        );
    }
}

#[test]
fn far_from_the_clip_a_censored_point_is_a_linear_row() {
    // Prior s ~ N(0.5, 0.01), the point moved 0.45 deep (c = -1), sd 0.01: the
    // posterior along s is the linear one.
    let (m, v) = clipped_posterior(0.5, 0.01, -1.0, -0.45, 0.01).unwrap();
    let v_lin = 1.0 / (1.0 / 0.01 + 1.0 / 1e-4);
    let m_lin = v_lin * (0.5 / 0.01 + 0.45 / 1e-4);
    assert!(
        (m - m_lin).abs() < 1e-9 && (v - v_lin).abs() < 1e-12,
        "{m} {v}"
    );
}

#[test]
fn a_point_that_did_not_move_puts_s_below_the_clip() {
    // The prior expects a 0.03 mm cut, the sensor saw none: s moves below 0, its
    // variance shrinks.
    let (m, v) = clipped_posterior(0.03, 0.04, -1.0, 0.0, 0.01).unwrap();
    assert!(m < 0.0 && v < 0.04, "{m} {v}");
    // A noiseless sensor: the posterior is the prior cut at s <= 0.
    let (m0, _) = clipped_posterior(0.03, 0.04, -1.0, 0.0, MIN_NOISE_SD).unwrap();
    let sv = 0.2_f64;
    let x = -0.03 / sv;
    let lam = (log_normal_pdf(x, 0.0, 1.0) - log_ndtr(x)).exp();
    assert!((m0 - (0.03 - sv * lam)).abs() < 1e-4, "{m0}");
}

/// Cuts fired with their peak delivered energy 6 % above the nominal threshold, on a
/// plant whose threshold is 15 % above it, remove nothing: no row. The points they
/// reached teach the estimator that phi is above that energy, and the box keeps the
/// truth (before censored points were used, the estimate stayed at nominal phi).
#[test]
fn cuts_that_remove_nothing_raise_phi() {
    let p = two_cut();
    let nominal = p.tissue;
    let truth = Tissue {
        beta: nominal.beta,
        phi: nominal.phi * 1.15,
    };
    let probe = Cut {
        x: 0.0,
        y: 0.0,
        theta_x: 0.0,
        theta_y: 0.0,
        power: 1.0,
    };
    let per_watt = CutKernel::new(&probe, &Tissue::default(), &p.laser).delivered_at_distance(0.0);
    let power = 1.06 * nominal.phi / per_watt;
    let cuts: Vec<Cut> = [-1.5, -0.5, 0.5]
        .iter()
        .map(|&x| Cut { x, power, ..probe })
        .collect();
    let e = identify(truth, 0.0, 1, &cuts, true).estimate();
    assert_eq!(e.rows, 0, "{e:?}");
    assert!(e.phi >= 1.05 * nominal.phi, "{e:?}");
    assert!(e.bounds.phi.lo >= 1.05 * nominal.phi, "{e:?}");
    assert!(e.bounds.contains(truth), "{e:?}");
    let mut held = 0;
    for seed in 0..40 {
        let e = identify(truth, 0.01, seed, &cuts, true).estimate();
        assert!(e.phi > nominal.phi, "seed {seed}: {e:?}");
        held += usize::from(e.bounds.contains(truth));
    }
    assert!(held >= 38, "held {held} of 40");
}

/// [`identify`] with the shape identified too, on a plant whose spot is `w_rel` of the
/// laser's and whose crater has order `order`.
fn identify_shape(truth: Tissue, w_rel: f64, order: f64, noise: f64, seed: u64) -> Estimator {
    let p = two_cut();
    let mut laser = p.laser.clone();
    laser.w *= w_rel;
    laser.order = order;
    let plant = Plant {
        tissue: truth,
        laser,
        noise_std: noise,
        seed,
        ..Plant::nominal(&p, seed)
    };
    let mut est = Estimator::new(p.tissue, 0.2, Some(noise)).with_shapes(&p.laser);
    let mut t = p.initial_surface();
    let mut seen = t.clone();
    for (k, c) in cuts().iter().enumerate() {
        let (t2, obs) = plant.step(&t, c, k);
        let rel = if k == 0 { 0.0 } else { 1.0 };
        est.observe_cut(&seen, &obs, c, &p.laser, rel);
        t = t2;
        seen = obs;
    }
    est
}

#[test]
fn a_tighter_spot_is_recovered_within_3_percent_on_a_noiseless_plant() {
    let p = two_cut();
    let truth = Tissue {
        beta: p.tissue.beta * 0.95,
        phi: p.tissue.phi * 0.95,
    };
    for w_rel in [0.92, 0.85, 0.93, 1.1] {
        let e = identify_shape(truth, w_rel, 1.0, 0.0, 1).estimate();
        let s = e.shape.expect("shape identified");
        let w = p.laser.w * w_rel;
        assert!((s.w - w).abs() <= 0.03 * w, "w_rel {w_rel}: {s:?}");
        assert!(
            s.w_box.lo <= w + 0.02 * w && s.w_box.hi >= w - 0.02 * w,
            "{s:?}"
        );
        assert!((e.beta - truth.beta).abs() < 0.05 * truth.beta, "{e:?}");
    }
}

#[test]
fn a_flat_top_crater_is_told_from_a_gaussian_one() {
    let p = two_cut();
    let e = identify_shape(p.tissue, 1.0, 2.0, 0.0, 1).estimate();
    let s = e.shape.expect("shape identified");
    assert_eq!(s.order, 2.0, "{s:?}");
    assert!((s.w - p.laser.w).abs() <= 0.03 * p.laser.w, "{s:?}");
}

/// In class, the shape identification keeps the laser's shape and the estimate of beta
/// and phi is the one without it, bit for bit.
#[test]
fn an_in_class_plant_keeps_the_lasers_shape() {
    let p = two_cut();
    let truth = Tissue {
        beta: p.tissue.beta * 0.95,
        phi: p.tissue.phi * 0.97,
    };
    let mut kept = 0;
    for seed in 0..20 {
        let with = identify_shape(truth, 1.0, 1.0, 0.01, seed);
        let without = identify(truth, 0.01, seed, &cuts(), true);
        kept += usize::from(!with.shape_rejected());
        if !with.shape_rejected() {
            let (a, b) = (with.estimate(), without.estimate());
            assert_eq!((a.beta, a.phi, a.bounds), (b.beta, b.phi, b.bounds));
        }
    }
    assert!(kept >= 19, "kept the laser's shape in {kept} of 20");
}
