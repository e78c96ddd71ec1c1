use super::*;
use nalgebra::Point3;

fn grid2(n: usize) -> Grid {
    Grid {
        x: (0..n).map(|i| i as f64).collect(),
        y: None,
    }
}

#[test]
fn the_envelope_of_an_unfolded_line_is_the_line_itself() {
    let g = grid2(5);
    let s = Surface::from_grid(&g, &[0.0, -1.0, -2.0, -1.0, 0.0]);
    let env = Envelope::new(&s, &g);
    assert_eq!(
        env.on_grid(&g),
        vec![Some(0.0), Some(-1.0), Some(-2.0), Some(-1.0), Some(0.0)]
    );
    assert_eq!(env.at(1.5, 0.0), Some(-1.5));
    assert!(s.points.iter().all(|p| !env.hides(p)));
}

#[test]
fn a_point_pushed_under_its_neighbours_is_hidden_and_the_top_is_theirs() {
    let g = grid2(4);
    // Point 2 pushed sideways under the segment from point 0 to point 1 (a tunnel).
    let mut s = Surface::from_grid(&g, &[0.0, 0.0, 0.0, 0.0]);
    s.points[2] = Point3::new(0.5, 0.0, -3.0);
    let env = Envelope::new(&s, &g);
    assert!(env.hides(&s.points[2]));
    assert_eq!(env.at(0.5, 0.0), Some(0.0));
    // Column 2 is still covered by the fold from point 2 back to point 3.
    assert!(env.at(2.0, 0.0).is_some_and(|z| z < 0.0));
}

#[test]
fn the_envelope_in_3d_interpolates_the_cells() {
    let g = Grid {
        x: vec![0.0, 1.0, 2.0],
        y: Some(vec![0.0, 1.0]),
    };
    let s = Surface::from_grid(&g, &[0.0, -1.0, 0.0, 0.0, -1.0, 0.0]);
    let env = Envelope::new(&s, &g);
    assert_eq!(env.at(0.5, 0.5), Some(-0.5));
    assert_eq!(
        env.on_grid(&g),
        s.points.iter().map(|p| Some(p.z)).collect::<Vec<_>>()
    );
}
