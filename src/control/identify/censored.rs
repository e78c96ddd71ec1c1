//! The clipped-Gaussian algebra of censored points: the exact posterior along one direction
//! of theta when the observed depth is clipped at 0, and the normal cdf in log form.

/// Mean and variance of s given `y = c max(0, s) + N(0, sd^2)` and the prior s ~ N(mu, v):
/// a mixture of the prior cut to s <= 0 (where y is pure noise) and the linear posterior
/// cut to s > 0, weighted by their evidence. None when the numbers degenerate.
pub(super) fn clipped_posterior(mu: f64, v: f64, c: f64, y: f64, sd: f64) -> Option<(f64, f64)> {
    if !(v > 0.0 && sd > 0.0) {
        return None;
    }
    let r = sd * sd;
    // s <= 0: evidence N(y; 0, r) Phi(-mu / sqrt v).
    let sv = v.sqrt();
    let lw_lo = log_normal_pdf(y, 0.0, r) + log_ndtr(-mu / sv);
    let (m_lo, v_lo) = truncated(mu, v, false);
    // s > 0: N(s; mu, v) N(y; c s, r) = N(y; c mu, r + c^2 v) N(s; m2, v2).
    let v2 = 1.0 / (1.0 / v + c * c / r);
    let m2 = v2 * (mu / v + c * y / r);
    let lw_hi = log_normal_pdf(y, c * mu, r + c * c * v) + log_ndtr(m2 / v2.sqrt());
    let (m_hi, v_hi) = truncated(m2, v2, true);
    let top = lw_lo.max(lw_hi);
    if !top.is_finite() {
        return None;
    }
    let (w_lo, w_hi) = ((lw_lo - top).exp(), (lw_hi - top).exp());
    let (p_lo, p_hi) = (w_lo / (w_lo + w_hi), w_hi / (w_lo + w_hi));
    let mean = p_lo * m_lo + p_hi * m_hi;
    let second = p_lo * (v_lo + m_lo * m_lo) + p_hi * (v_hi + m_hi * m_hi);
    let var = second - mean * mean;
    (mean.is_finite() && var.is_finite()).then_some((mean, var.max(0.0)))
}

/// Mean and variance of N(m, v) cut to s > 0 (`above`) or s <= 0.
pub(super) fn truncated(m: f64, v: f64, above: bool) -> (f64, f64) {
    let sv = v.sqrt();
    // x: the standardised distance of the mean inside the kept half-line.
    let x = if above { m / sv } else { -m / sv };
    // Inverse Mills ratio phi(x) / Phi(x), from logs so that deep tails stay finite.
    let lam = (log_normal_pdf(x, 0.0, 1.0) - log_ndtr(x)).exp();
    let shift = sv * lam;
    let var = (v * (1.0 - x * lam - lam * lam)).max(0.0);
    (if above { m + shift } else { m - shift }, var)
}

pub(super) fn log_normal_pdf(x: f64, m: f64, var: f64) -> f64 {
    -0.5 * ((x - m) * (x - m) / var + (2.0 * std::f64::consts::PI * var).ln())
}

/// ln Phi(x), the standard normal cdf, accurate in the lower tail: Phi(x) = erfc(-x/sqrt 2)/2
/// with erfc in Chebyshev form t exp(-z^2 + P(t)) (fractional error under 1.2e-7).
pub(super) fn log_ndtr(x: f64) -> f64 {
    let z = -x / std::f64::consts::SQRT_2;
    if z > 0.0 {
        log_erfc_pos(z) - std::f64::consts::LN_2
    } else {
        // Phi(x) = 1 - erfc(-z)/2 for x >= 0.
        (-0.5 * log_erfc_pos(-z).exp()).ln_1p()
    }
}

/// ln erfc(z) for z >= 0.
fn log_erfc_pos(z: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    t.ln() - z * z + poly
}
