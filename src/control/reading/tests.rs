use super::*;
use crate::control::{sensor::Observation, PlanJob, Plant};

fn job(identify: bool) -> ValidJob {
    let j: PlanJob = serde_json::from_value(serde_json::json!({
        "scenario": "two-cut",
        "control": {"mode": "feedback", "identify": identify, "noise_std": 0.01}
    }))
    .unwrap();
    j.validate().unwrap()
}

/// Angled cuts that fold the surface: the second pushes points of the first crater's wall
/// sideways, under the surface beside it.
fn folding_cuts() -> Vec<Cut> {
    vec![
        Cut {
            x: 0.0,
            y: 0.0,
            theta_x: 0.0,
            theta_y: 0.0,
            power: 12.0,
        },
        Cut {
            x: 0.6,
            y: 0.0,
            theta_x: 0.6,
            theta_y: 0.0,
            power: 12.0,
        },
    ]
}

fn heights(plant: &Plant, truth: &Surface) -> Vec<Option<f64>> {
    match plant.observe(truth, 0) {
        Observation::Heights(z) => z,
        Observation::Points(_) => panic!("a height sensor"),
    }
}

#[test]
fn heights_of_an_exact_model_give_back_the_points_even_those_out_of_sight() {
    let j = job(false);
    let mut plant = Plant::nominal(&j.problem, 1);
    plant.sensor.dropout = 1e-12; // heights, with nothing dropped
    let mut truth = j.problem.initial_surface();
    let mut b = Belief::of(&truth);
    for (k, c) in folding_cuts().iter().enumerate() {
        truth = plant.execute(&truth, c, k);
        let z = heights(&plant, &truth);
        b = read_heights(&j, &b, std::slice::from_ref(c), &z, |_, _| unreachable!()).0;
    }
    let env = Envelope::new(&truth, &j.problem.grid);
    let hidden = truth.points.iter().filter(|p| env.hides(p)).count();
    assert!(hidden > 0, "the cuts fold the surface");
    for (a, t) in b.surface.iter().zip(truth.to_triples()) {
        for d in 0..3 {
            assert!((a[d] - t[d]).abs() < 1e-9, "{a:?} against {t:?}");
        }
    }
    assert!(b.sensed);
}

#[test]
fn a_missing_height_is_no_information() {
    let j = job(false);
    let plant = Plant::nominal(&j.problem, 1);
    let start = j.problem.initial_surface();
    let cut = Cut::vertical(0.0, 0.0, 12.0);
    let truth = plant.execute(&start, &cut, 0);
    // The sensor says 1 mm too deep everywhere, and misses point 20.
    let mut z: Vec<Option<f64>> = truth.points.iter().map(|p| Some(p.z - 1.0)).collect();
    z[20] = None;
    let b = read_heights(&j, &Belief::of(&start), &[cut], &z, |_, _| unreachable!()).0;
    assert!(
        (b.surface[20][2] - truth.points[20].z).abs() < 1e-12,
        "as predicted"
    );
    assert!((b.surface[10][2] - (truth.points[10].z - 1.0)).abs() < 1e-12);
}

#[test]
fn an_identifying_belief_learns_from_the_seen_points_only() {
    let j = job(true);
    let (s, _) = crate::planner::unsteered(|st| crate::control::feedback::begin(&j, st));
    let start = j.problem.initial_surface();
    let cut = Cut::vertical(0.0, 0.0, 12.0);
    let truth = Plant::nominal(&j.problem, 1).execute(&start, &cut, 0);
    let z: Vec<Option<f64>> = truth
        .points
        .iter()
        .enumerate()
        .map(|(i, p)| (i % 2 == 0).then_some(p.z))
        .collect();
    let b = read_heights(
        &j,
        &s.belief,
        &[cut],
        &z,
        crate::control::feedback::fired_on,
    )
    .0;
    assert!(b.estimator.is_some());
    assert!(b.surface.iter().all(|p| p[2].is_finite()));
    assert!(b.var.iter().all(|v| v.is_finite()));
}

/// The model check reads a height map: an exact model's heights give innovations of
/// about 0 at the nodes the cut reached; an isolated 0.5 mm spike is refused by the gate
/// and then counts as not seen (the belief keeps the prediction there).
#[test]
fn heights_reach_the_model_check_and_the_gate_at_the_nodes() {
    let j = job(true);
    let s = crate::planner::unsteered(|st| crate::control::feedback::begin(&j, st)).0;
    let cut = Cut::vertical(0.0, 0.0, 10.0);
    let est = s.belief.estimator.clone().expect("identifying");
    let predicted = s.belief.predict(&cut, &est, &est.laser(&j.problem.laser));
    let exact: Vec<Option<f64>> =
        Envelope::new(&predicted.surface(), &j.problem.grid).on_grid(&j.problem.grid);
    let run = |z: &[Option<f64>]| {
        read_heights(&j, &s.belief, &[cut], z, crate::control::feedback::fired_on)
    };
    let (_, inn) = run(&exact);
    assert!(inn.points > 0, "the cut reached nodes: {inn:?}");
    assert!(inn.nis / (inn.points as f64) < 1e-6, "{inn:?}");
    assert_eq!(inn.gated, 0);

    let mut spiked = exact.clone();
    let k = spiked.len() / 3;
    spiked[k] = spiked[k].map(|z| z + 0.5);
    let (b, inn) = run(&spiked);
    assert_eq!(inn.gated, 1, "{inn:?}");
    assert!(
        (b.surface[k][2] - predicted.surface[k][2]).abs() < 0.05,
        "the spike moved the belief: {} against {}",
        b.surface[k][2],
        predicted.surface[k][2]
    );
}
