//! The planners' hot kernels, one call each, so that a regression shows in numbers
//! (`cargo bench`): one graph-search expansion, one cut simulated on a surface, one
//! nonlinear QP step. Whole-plan figures beside the peers come from `ablation-planner bench`.

use std::hint::black_box;
use std::time::Duration;

use ablation_planner::metrics::DEFAULT_LAMBDA;
use ablation_planner::model::{Cut, Problem};
use ablation_planner::planner::graph::bench::OneExpansion;
use ablation_planner::planner::graph::{Aim, Debulk, GraphParams};
use ablation_planner::planner::nonlinear::bench::OneQpStep;
use ablation_planner::planner::nonlinear::params::NlpParams;
use ablation_planner::scenario;
use criterion::{criterion_group, criterion_main, Criterion};

fn problem(name: &str) -> Problem {
    scenario::problem(name)
        .and_then(|spec| spec.validate().ok())
        .unwrap_or_else(|| panic!("scenario {name}"))
}

/// The paper's search: no debulking, aim at the plane, no pseudo-constraint.
fn paper_search() -> GraphParams {
    GraphParams {
        debulk: Some(Debulk::None),
        aim: Some(Aim::Plane),
        pseudo_constraint: Some(0.0),
        ..GraphParams::default()
    }
}

fn expansion(c: &mut Criterion) {
    for name in ["two-cut", "tumor-3d"] {
        let p = problem(name);
        let state = p.initial_surface();
        let mut one = OneExpansion::new(&p, &state.points, &paper_search(), DEFAULT_LAMBDA);
        let mut k = 0u64;
        c.bench_function(&format!("graph expansion of the root, {name}"), |b| {
            b.iter(|| {
                k += 1;
                black_box(one.run(k))
            })
        });
    }
}

fn cut_simulation(c: &mut Criterion) {
    for name in ["two-cut", "tumor-3d"] {
        let p = problem(name);
        let state = p.initial_surface();
        let cut = Cut {
            x: 0.3,
            y: 0.0,
            theta_x: 0.1,
            theta_y: 0.0,
            power: 0.5 * p.laser.max_power,
        };
        c.bench_function(&format!("one cut simulated on the surface, {name}"), |b| {
            b.iter_batched_ref(
                || state.clone(),
                |s| s.apply(black_box(&cut), &p.tissue, &p.laser),
                criterion::BatchSize::LargeInput,
            )
        });
    }
}

fn qp_step(c: &mut Criterion) {
    for name in ["two-cut", "sawtooth"] {
        let p = problem(name);
        let one = OneQpStep::new(
            &p,
            &p.initial_surface(),
            &NlpParams::default(),
            DEFAULT_LAMBDA,
        );
        c.bench_function(
            &format!("nonlinear QP step, {name} ({} powers)", one.nvar()),
            |b| b.iter(|| black_box(one.run())),
        );
    }
}

criterion_group! {
    name = kernels;
    config = Criterion::default()
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    targets = expansion, cut_simulation, qp_step
}
criterion_main!(kernels);
