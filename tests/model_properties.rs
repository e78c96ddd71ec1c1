//! Property tests of the point-ablation model's invariants (docs/model.md section 3).

use ablation_planner::model::beam::{Laser, Tissue};
use ablation_planner::model::{Cut, Grid, Surface};
use proptest::prelude::*;

fn laser(order: f64) -> Laser {
    Laser {
        w: 0.966,
        dt: 1.0,
        max_power: 11.07,
        order,
        power_levels: vec![],
        max_angle: 0.35,
    }
}

/// A random 2-D or 3-D surface on a small uneven grid around the origin.
fn surface() -> impl Strategy<Value = Surface> {
    (any::<bool>(), prop::collection::vec(-1.5f64..0.5, 64)).prop_map(|(three_d, z)| {
        let xs: Vec<f64> = (0..8)
            .map(|i| -2.0 + 0.55 * i as f64 + 0.03 * (i * i) as f64)
            .collect();
        let grid = if three_d {
            Grid {
                x: xs.clone(),
                y: Some(xs),
            }
        } else {
            Grid {
                x: (0..64).map(|i| -3.0 + 6.0 * i as f64 / 63.0).collect(),
                y: None,
            }
        };
        Surface::from_grid(&grid, &z[..grid.len()])
    })
}

fn vertical_cut() -> impl Strategy<Value = Cut> {
    (-1.5f64..1.5, -1.5f64..1.5, 0.0f64..11.07).prop_map(|(x, y, p)| Cut::vertical(x, y, p))
}

fn angled_cut() -> impl Strategy<Value = Cut> {
    (
        -1.5f64..1.5,
        -1.5f64..1.5,
        -0.35f64..0.35,
        -0.35f64..0.35,
        2.0f64..11.07,
    )
        .prop_map(|(x, y, tx, ty, power)| Cut {
            x,
            y,
            theta_x: tx,
            theta_y: ty,
            power,
        })
}

fn max_diff(a: &Surface, b: &Surface) -> f64 {
    a.points
        .iter()
        .zip(&b.points)
        .map(|(p, q)| (p - q).norm())
        .fold(0.0, f64::max)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn vertical_cuts_commute(s in surface(), a in vertical_cut(), b in vertical_cut(),
                             order in 1.0f64..3.0) {
        let (t, l) = (Tissue::default(), laser(order));
        let mut ab = s.clone();
        ab.apply_all(&[a, b], &t, &l);
        let mut ba = s.clone();
        ba.apply_all(&[b, a], &t, &l);
        prop_assert!(max_diff(&ab, &ba) < 1e-12);
    }

    #[test]
    fn a_cut_at_or_below_threshold_changes_nothing(s in surface(), c in angled_cut(), f in 0.0f64..=1.0) {
        let t = Tissue::default();
        let l = laser(1.0);
        let cut = Cut { power: f * t.phi / l.dt, ..c };
        let mut after = s.clone();
        after.apply(&cut, &t, &l);
        prop_assert_eq!(after, s);
    }

    #[test]
    fn depth_never_increases_with_beta_or_phi(s in surface(), c in angled_cut(),
                                              vs in prop::collection::vec(vertical_cut(), 1..4),
                                              db in 0.0f64..2.0, dp in 0.0f64..1.0) {
        let t = Tissue::default();
        let harder = Tissue { beta: t.beta + db, phi: t.phi + dp };
        let l = laser(1.0);
        // One cut at any angle: each point moves along e by a depth that is monotone in both.
        let depth_along = |tissue: &Tissue| {
            let mut a = s.clone();
            a.apply(&c, tissue, &l);
            a.points.iter().zip(&s.points).map(|(p, q)| (p - q).norm()).collect::<Vec<_>>()
        };
        for (soft, hard) in depth_along(&t).iter().zip(depth_along(&harder)) {
            prop_assert!(hard <= soft + 1e-12);
        }
        // A sequence of vertical cuts: every point ends at least as high.
        let run = |tissue: &Tissue| { let mut a = s.clone(); a.apply_all(&vs, tissue, &l); a };
        for (soft, hard) in run(&t).points.iter().zip(&run(&harder).points) {
            prop_assert!(hard.z >= soft.z - 1e-12);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(100))]

    /// Overlapping cuts tilted opposite ways give different craters in the two orders.
    #[test]
    fn angled_cuts_in_general_do_not_commute(x in -0.5f64..0.5, dx in 0.2f64..0.6,
                                             t1 in 0.15f64..0.35, t2 in 0.15f64..0.35,
                                             p1 in 8.0f64..11.07, p2 in 8.0f64..11.07) {
        let grid = Grid { x: (0..100).map(|i| -5.0 + 10.0 * i as f64 / 99.0).collect(), y: None };
        let s = Surface::from_grid(&grid, &[0.0; 100]);
        let (t, l) = (Tissue::default(), laser(1.0));
        let a = Cut { x, y: 0.0, theta_x: t1, theta_y: 0.0, power: p1 };
        let b = Cut { x: x + dx, y: 0.0, theta_x: -t2, theta_y: 0.0, power: p2 };
        let mut ab = s.clone();
        ab.apply_all(&[a, b], &t, &l);
        let mut ba = s.clone();
        ba.apply_all(&[b, a], &t, &l);
        prop_assert!(max_diff(&ab, &ba) > 1e-6, "commuted: {}", max_diff(&ab, &ba));
    }
}
