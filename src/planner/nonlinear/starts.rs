//! The built-in starting guesses. E = 0 is stationary (no gradient below threshold), so
//! every start has active cuts wherever the point lies above the objective.

use super::bisect;
use super::params::START_COUNT;
use super::setup::Setup;

/// Halvings of the bisection that inverts a neighbourhood's depth.
const BISECTIONS: usize = 60;

/// How one start picks its powers.
#[derive(Debug, Clone, Copy)]
enum Start {
    /// Locally uniform: at each location the power that, given to all its neighbours as
    /// well, digs this fraction of D_d there.
    Uniform(f64),
    /// Shallow active cuts at this multiple of the threshold power, wherever the point lies
    /// above the objective (as in the scipy peer).
    Shallow(f64),
}

/// The built-in starting guesses, best first (measured on the canonical scenarios).
const STARTS: [Start; START_COUNT] = [
    Start::Uniform(1.0),
    Start::Shallow(1.2),
    Start::Shallow(1.05),
    Start::Shallow(1.5),
    Start::Uniform(0.7),
];

/// Start `i` of the built-in list.
pub(super) fn start(s: &Setup, i: usize) -> Vec<f64> {
    match STARTS[i.min(START_COUNT - 1)] {
        Start::Uniform(factor) => uniform(s, factor),
        Start::Shallow(scale) => shallow(s, scale),
    }
}

/// Shallow active cuts, `scale` phi / dt, wherever the point lies above the objective.
fn shallow(s: &Setup, scale: f64) -> Vec<f64> {
    (0..s.nvar())
        .map(|k| {
            if s.dd[s.loc[k]] > 0.0 {
                (scale * s.nominal.phi / s.dt).min(s.ub[k])
            } else {
                0.0
            }
        })
        .collect()
}

/// Locally uniform: at each location the power that, given to all its neighbours as well,
/// digs `factor` D_d there (bisection on the monotone, piecewise linear depth).
fn uniform(s: &Setup, factor: f64) -> Vec<f64> {
    (0..s.nvar())
        .map(|k| {
            let j = s.loc[k];
            let want = s.dd[j] * factor;
            if want <= 0.0 {
                return 0.0;
            }
            let f = |e: f64| -> f64 {
                (s.row_ptr[j]..s.row_ptr[j + 1])
                    .map(|p| s.term(e, s.row_g[p]))
                    .sum()
            };
            let hi = s.ub[k];
            if f(hi) <= want {
                return hi;
            }
            let (a, b) = bisect(s.threshold(), hi, BISECTIONS, |m| f(m) < want);
            0.5 * (a + b)
        })
        .collect()
}
