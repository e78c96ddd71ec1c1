use super::*;

fn signed_area(l: &[(i64, i64)]) -> i64 {
    let n = l.len();
    (0..n)
        .map(|i| l[i].0 * l[(i + 1) % n].1 - l[(i + 1) % n].0 * l[i].1)
        .sum::<i64>()
}

/// Even-odd membership of pixel centre (c, r) in the loops.
fn inside(loops: &[Vec<(i64, i64)>], c: usize, r: usize) -> bool {
    let (x, y) = (c as f64 + 0.5, r as f64 + 0.5);
    let mut odd = false;
    for l in loops {
        for i in 0..l.len() {
            let (a, b) = (l[i], l[(i + 1) % l.len()]);
            let (ay, by) = (a.1 as f64, b.1 as f64);
            if (ay > y) != (by > y) {
                let xi = a.0 as f64 + (y - ay) * (b.0 - a.0) as f64 / (by - ay);
                if x < xi {
                    odd = !odd;
                }
            }
        }
    }
    odd
}

fn check(mask: &[bool], w: usize, h: usize) -> Vec<Vec<(i64, i64)>> {
    let loops = trace(mask, w, h);
    let area: i64 = loops.iter().map(|l| signed_area(l)).sum();
    assert_eq!(
        area,
        2 * mask.iter().filter(|&&m| m).count() as i64,
        "{loops:?}"
    );
    for r in 0..h {
        for c in 0..w {
            assert_eq!(
                inside(&loops, c, r),
                mask[c + w * r],
                "pixel ({c}, {r}) {loops:?}"
            );
        }
    }
    loops
}

#[test]
fn one_pixel_is_one_counter_clockwise_square() {
    let loops = check(&[true], 1, 1);
    assert_eq!(loops, vec![vec![(0, 0), (1, 0), (1, 1), (0, 1)]]);
}

#[test]
fn a_ring_is_an_outer_loop_and_a_hole() {
    let mut m = vec![true; 9];
    m[4] = false;
    let loops = check(&m, 3, 3);
    assert_eq!(loops.len(), 2);
    let mut areas: Vec<i64> = loops.iter().map(|l| signed_area(l)).collect();
    areas.sort();
    assert_eq!(areas, vec![-2, 18]);
}

#[test]
fn pixels_meeting_at_a_corner_give_two_loops() {
    let loops = check(&[true, false, false, true], 2, 2);
    assert_eq!(loops.len(), 2);
    assert!(loops.iter().all(|l| l.len() == 4));
}

#[test]
fn random_masks_trace_to_their_pixels() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for _ in 0..50 {
        let (w, h) = (rng.random_range(1..12), rng.random_range(1..12));
        let m: Vec<bool> = (0..w * h).map(|_| rng.random_bool(0.45)).collect();
        check(&m, w, h);
    }
}

#[test]
fn planes_continue_at_the_source_spacing() {
    let p = SourcePlanes {
        normal: [0.0, 0.0, 1.0],
        offsets: vec![1.0, 2.0, 3.0],
    };
    let o = plane_offsets(&p, -0.5, 5.2, 0.7).unwrap();
    assert_eq!(o, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    let single = SourcePlanes {
        normal: [0.0, 0.0, 1.0],
        offsets: vec![0.0],
    };
    assert_eq!(
        plane_offsets(&single, 0.0, 1.0, 0.5).unwrap(),
        vec![0.0, 0.5, 1.0]
    );
}
