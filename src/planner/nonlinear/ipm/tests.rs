//! Unit tests of the interior-point solver: small problems with known answers, and
//! random ones against clarabel.

use super::*;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SupportedConeT};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn a_box_constrained_least_squares_hits_its_bound() {
    // min (x0 - 2)^2 + (x1 + 1)^2, 0 <= x <= 1: x = (1, 0).
    let mut qp = Qp::new(2);
    qp.p = vec![2.0, 0.0, 0.0, 2.0];
    qp.q = vec![-4.0, 2.0];
    qp.c0 = 5.0;
    qp.up = vec![1.0, 1.0];
    let x = solve(&qp).unwrap();
    assert!((x[0] - 1.0).abs() < 1e-7 && x[1].abs() < 1e-7, "{x:?}");
}

/// A random QP shaped like a sub-problem: least squares in d (md steps, some columns
/// empty), a box with some sides at 0, lifted terms t >= 0, t >= a d_k + b, and capped
/// rows `c^T d + sum t <= h` feasible at d = 0.
fn random_qp(seed: u64) -> Qp {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let md = rng.random_range(1..14usize);
    let nr = rng.random_range(1..24usize);
    let mut qp = Qp::new(md);
    for _ in 0..nr {
        let row: Vec<f64> = (0..md)
            .map(|_| {
                if rng.random_bool(0.4) {
                    rng.random_range(0.0..1.0)
                } else {
                    0.0
                }
            })
            .collect();
        let res: f64 = rng.random_range(-1.0..1.0);
        qp.c0 += res * res;
        for a in 0..md {
            qp.q[a] += 2.0 * res * row[a];
            for b in 0..md {
                qp.p[a * md + b] += 2.0 * row[a] * row[b];
            }
        }
    }
    for c in 0..md {
        qp.p[c * md + c] += 2e-9;
        // One side at 0 (a power at 0 or at its bound), never both.
        let (a, b) = (rng.random_range(0.01..2.0), rng.random_range(0.01..2.0));
        (qp.up[c], qp.dn[c]) = match rng.random_range(0..5) {
            0 => (0.0, b),
            1 => (a, 0.0),
            _ => (a, b),
        };
    }
    for _ in 0..rng.random_range(0..4usize) {
        let mut at_zero = 0.0;
        for _ in 0..rng.random_range(0..5usize) {
            let k = rng.random_range(0..md);
            let b: f64 = rng.random_range(-1.0..0.5);
            qp.lift(k, rng.random_range(0.1..1.0), b);
            at_zero += b.max(0.0);
        }
        for c in 0..md {
            if rng.random_bool(0.3) {
                qp.cap_entry(c, rng.random_range(0.0..1.0));
            }
        }
        let slack = if rng.random_bool(0.3) {
            0.0
        } else {
            rng.random_range(0.0..1.0)
        };
        qp.close_cap(at_zero + slack);
    }
    qp
}

fn objective(qp: &Qp, d: &[f64]) -> f64 {
    let md = qp.md;
    let pd: Vec<f64> = (0..md)
        .map(|i| dot(&qp.p[i * md..(i + 1) * md], d))
        .collect();
    0.5 * dot(d, &pd) + dot(&qp.q, d) + qp.c0
}

/// Worst violation of the steps d, with each lifted term at its least feasible value.
fn worst_violation(qp: &Qp, d: &[f64]) -> f64 {
    let t: Vec<f64> = (0..qp.nt())
        .map(|q| (qp.lift_a[q] * d[qp.lift_k[q]] + qp.lift_b[q]).max(0.0))
        .collect();
    let x: Vec<f64> = d.iter().chain(&t).copied().collect();
    let mut gx = vec![0.0; qp.rows()];
    qp.g_mul(&x, &mut gx);
    gx.iter()
        .zip(&qp.h())
        .fold(0.0f64, |m, (a, b)| m.max(a - b))
}

/// Clarabel on the same QP, as a general one: the steps.
fn clarabel(qp: &Qp) -> Vec<f64> {
    let (n, md, m) = (qp.n(), qp.md, qp.rows());
    let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..md {
        for j in i..md {
            if qp.p[i * md + j] != 0.0 {
                pi.push(i);
                pj.push(j);
                pv.push(qp.p[i * md + j]);
            }
        }
    }
    let pm = CscMatrix::new_from_triplets(n, n, pi, pj, pv);
    // G column by column, from G e_c.
    let (mut ai, mut aj, mut av) = (Vec::new(), Vec::new(), Vec::new());
    let mut y = vec![0.0; m];
    for c in 0..n {
        let mut e = vec![0.0; n];
        e[c] = 1.0;
        qp.g_mul(&e, &mut y);
        for (r, &v) in y.iter().enumerate() {
            if v != 0.0 {
                ai.push(r);
                aj.push(c);
                av.push(v);
            }
        }
    }
    let a = CscMatrix::new_from_triplets(m, n, ai, aj, av);
    let mut q = qp.q.clone();
    q.resize(n, 0.0);
    let cones = [SupportedConeT::NonnegativeConeT(m)];
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .build()
        .unwrap();
    let mut solver = DefaultSolver::new(&pm, &q, &a, &qp.h(), &cones, settings).unwrap();
    solver.solve();
    solver.solution.x[..md].to_vec()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]
    /// On random sub-problem-shaped QPs the interior point reaches Clarabel's optimum
    /// (to the solvers' tolerance) at a feasible point.
    #[test]
    fn random_sub_problems_match_clarabel(seed in any::<u64>()) {
        let qp = random_qp(seed);
        // Non-convergence falls back to Clarabel; its rate is checked below.
        let x = solve(&qp);
        prop_assume!(x.is_some());
        let x = x.unwrap_or_default();
        let y = clarabel(&qp);
        let (fx, fy) = (objective(&qp, &x), objective(&qp, &y));
        let viol = worst_violation(&qp, &x);
        prop_assert!(viol <= 1e-7, "violation {viol}");
        prop_assert!((fx - fy).abs() <= 1e-6 * fy.abs().max(1.0), "ipm {fx} clarabel {fy}");
    }
}

/// The interior point converges on most random instances (353 of these 400, many of
/// them degenerate: a capped row with no room at d = 0 has no interior); the rest fall
/// back to Clarabel. On the canonical 2-D rounds it never fell back.
#[test]
fn the_interior_point_converges_on_most_instances() {
    let ok = (0..400u64)
        .filter(|&i| solve(&random_qp(i)).is_some())
        .count();
    assert!(ok >= 340, "{ok} of 400");
}
