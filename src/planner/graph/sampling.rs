//! The sampling weights of Algorithm 1 and the structures that draw from them quickly:
//! nodes through a Fenwick tree, power levels in O(log L) from geometric prefix sums.

use super::params::DEFAULT_A;
use crate::model::kernel::power_for_depth;
use crate::model::Tissue;

/// Weight given to a node whose power would overflow (a = 64 on a large cost gap): far
/// above any finite weight, with room left to sum many of them.
const OVERFLOW_WEIGHT: f64 = f64::MAX / 1e6;
/// Above this exponent range b (E_max - E_0) the geometric prefix sums lose their
/// precision (exp underflows); the sampler then computes every weight directly.
const MAX_PREFIX_EXPONENT: f64 = 600.0;

/// Node weight (max C* - C*_i)^a + eps_n.
#[inline]
pub fn node_weight(c_max: f64, c: f64, a: f64, eps_n: f64) -> f64 {
    let d = (c_max - c).max(0.0);
    // The default exponent by multiplication, far cheaper than powf.
    let w = if a == DEFAULT_A {
        let d2 = d * d;
        d2 * d2 * d2
    } else {
        d.powf(a)
    };
    if w.is_finite() {
        w + eps_n
    } else {
        OVERFLOW_WEIGHT
    }
}

/// Position weight max(0, e)^2 + eps_L: the tissue still to remove at a point.
#[inline]
pub fn position_weight(e: f64, eps_l: f64) -> f64 {
    let u = e.max(0.0);
    u * u + eps_l
}

/// E_p: the power that cuts a point with error `e` exactly to the objective with a
/// vertical cut centred on it, (beta |e| + phi) / dt.
#[inline]
pub fn ideal_power(e: f64, beta: f64, phi: f64, dt: f64) -> f64 {
    power_for_depth(&Tissue { beta, phi }, dt, 1.0, e.abs())
}

/// Draws power levels with weight exp(b (max E - |E_k - E_p|)) in O(log L): weights fall
/// off geometrically on both sides of E_p, so prefix sums of exp(-b (E_k - E_0)) and
/// exp(-b (E_max - E_k)) give each side's mass and inverse with two exponentials.
#[derive(Debug, Clone)]
pub struct PowerSampler {
    levels: Vec<f64>,
    b: f64,
    q: Vec<f64>,
    qsuf: Vec<f64>,
    r: Vec<f64>,
    rpre: Vec<f64>,
    direct: bool,
    /// (levels - 1) / (E_max - E_0) for evenly spaced levels: where E_p falls among
    /// them is then a guess and a step rather than a binary search.
    inv_step: Option<f64>,
}

impl PowerSampler {
    pub fn new(levels: Vec<f64>, b: f64) -> Self {
        let l = levels.len();
        let (e0, emax) = (levels[0], levels[l - 1]);
        let direct = b * (emax - e0) > MAX_PREFIX_EXPONENT;
        let q: Vec<f64> = levels.iter().map(|e| (-b * (e - e0)).exp()).collect();
        let r: Vec<f64> = levels.iter().map(|e| (-b * (emax - e)).exp()).collect();
        let mut qsuf = vec![0.0; l + 1];
        for k in (0..l).rev() {
            qsuf[k] = qsuf[k + 1] + q[k];
        }
        let mut rpre = vec![0.0; l + 1];
        for k in 0..l {
            rpre[k + 1] = rpre[k] + r[k];
        }
        let inv_step = (l >= 2 && emax > e0)
            .then(|| {
                let h = (emax - e0) / (l - 1) as f64;
                levels
                    .windows(2)
                    .all(|p| ((p[1] - p[0]) - h).abs() <= 1e-9 * h)
                    .then_some(1.0 / h)
            })
            .flatten();
        PowerSampler {
            inv_step,
            levels,
            b,
            q,
            qsuf,
            r,
            rpre,
            direct,
        }
    }

    /// The exact weights of every level for E_p = `ep`, as docs/model.md writes them.
    #[cfg(test)]
    pub fn weights(&self, ep: f64) -> Vec<f64> {
        let emax = self.levels[self.levels.len() - 1];
        self.levels
            .iter()
            .map(|e| (self.b * (emax - (e - ep).abs())).exp())
            .collect()
    }

    /// Level drawn for E_p = `ep` with `u` uniform in [0, 1).
    pub fn sample(&self, ep: f64, u: f64) -> f64 {
        self.levels[self.sample_index(ep, u)]
    }

    /// The levels, in increasing order.
    pub fn levels(&self) -> &[f64] {
        &self.levels
    }

    /// How many levels lie below `ep`, as `levels.partition_point(|&e| e < ep)`.
    #[inline]
    fn count_below(&self, ep: f64) -> usize {
        let v = &self.levels[..];
        let Some(inv) = self.inv_step else {
            return v.partition_point(|&e| e < ep);
        };
        let l = v.len();
        let g = ((ep - v[0]) * inv).ceil();
        let mut a = if g > 0.0 { (g as usize).min(l) } else { 0 };
        // The guess is off by rounding at most; the monotone search's answer from any start.
        while a > 0 && v[a - 1] >= ep {
            a -= 1;
        }
        while a < l && v[a] < ep {
            a += 1;
        }
        a
    }

    /// Index of the level [`PowerSampler::sample`] draws for the same `ep` and `u`.
    pub fn sample_index(&self, ep: f64, u: f64) -> usize {
        let l = self.levels.len();
        if l == 1 {
            return 0;
        }
        if self.direct {
            let w: Vec<f64> = self
                .levels
                .iter()
                .map(|e| (-self.b * (e - ep).abs()).exp())
                .collect();
            return pick(&w, u);
        }
        let a = self.count_below(ep);
        let (sa, fa) = if a < l {
            let f = (-self.b * (self.levels[a] - ep)).exp();
            (f * self.qsuf[a] / self.q[a], f)
        } else {
            (0.0, 0.0)
        };
        let (sb, fb) = if a > 0 {
            let f = (-self.b * (ep - self.levels[a - 1])).exp();
            (f * self.rpre[a] / self.r[a - 1], f)
        } else {
            (0.0, 0.0)
        };
        let total = sa + sb;
        if !(total > 0.0 && total.is_finite()) {
            return a.min(l - 1);
        }
        let u = u * total;
        if u < sb {
            let target = u / fb * self.r[a - 1];
            let k = self.rpre[1..=a].partition_point(|&c| c <= target);
            k.min(a - 1)
        } else {
            let target = (u - sb) / fa * self.q[a];
            let thr = self.qsuf[a] - target;
            let k = a + self.qsuf[a + 1..=l].partition_point(|&c| c >= thr);
            k.min(l - 1)
        }
    }
}

/// Index drawn from non-negative weights `w` with `u` uniform in [0, 1).
fn pick(w: &[f64], u: f64) -> usize {
    let total: f64 = w.iter().sum();
    let mut t = u * total;
    for (i, &x) in w.iter().enumerate() {
        if t < x {
            return i;
        }
        t -= x;
    }
    w.len() - 1
}

/// Fenwick tree of node weights: draw a node in O(log N), add one in O(log N).
#[derive(Debug, Clone, Default)]
pub struct Fenwick {
    tree: Vec<f64>,
    len: usize,
    total: f64,
}

impl Fenwick {
    pub fn from_weights(w: &[f64]) -> Self {
        Fenwick::build(w, w.len().next_power_of_two().max(1))
    }

    /// O(cap) construction: each slot passes its sum on to its Fenwick parent.
    fn build(leaves: &[f64], cap: usize) -> Self {
        let mut tree = vec![0.0; cap + 1];
        for (i, &x) in leaves.iter().enumerate() {
            tree[i + 1] += x;
            let j = (i + 1) + ((i + 1) & (i + 1).wrapping_neg());
            if j <= cap {
                let v = tree[i + 1];
                tree[j] += v;
            }
        }
        for i in leaves.len() + 1..=cap {
            let j = i + (i & i.wrapping_neg());
            if j <= cap {
                let v = tree[i];
                tree[j] += v;
            }
        }
        Fenwick {
            tree,
            len: leaves.len(),
            total: leaves.iter().sum(),
        }
    }

    pub fn push(&mut self, w: f64) {
        let cap = self.tree.len() - 1;
        if self.len == cap {
            let leaves: Vec<f64> = (0..self.len).map(|i| self.get(i)).collect();
            *self = Fenwick::build(&leaves, cap * 2);
        }
        let mut i = self.len + 1;
        while i < self.tree.len() {
            self.tree[i] += w;
            i += i & i.wrapping_neg();
        }
        self.len += 1;
        self.total += w;
    }

    fn prefix(&self, mut i: usize) -> f64 {
        let mut s = 0.0;
        while i > 0 {
            s += self.tree[i];
            i -= i & i.wrapping_neg();
        }
        s
    }

    fn get(&self, i: usize) -> f64 {
        self.prefix(i + 1) - self.prefix(i)
    }

    /// The index whose cumulative weight first exceeds `u * total` for each `u` of `us`
    /// (u in [0, 1)), into `out`: the descents in lockstep, one level of every draw before
    /// the next, so that their loads, independent, are in flight together (in a 10^5-node
    /// tree the lower levels miss the caches). Each level's choice is a coin flip to the
    /// branch predictor, so it is made without a branch: the same comparisons and
    /// subtractions, masked rather than jumped over.
    pub fn sample_many(&self, us: &[f64], out: &mut [usize]) {
        const MAX: usize = 16;
        for (us, out) in us.chunks(MAX).zip(out.chunks_mut(MAX)) {
            let n = us.len();
            let mut t = [0.0f64; MAX];
            let mut pos = [0usize; MAX];
            for (t, &u) in t.iter_mut().zip(us) {
                *t = u * self.total;
            }
            let tree = &self.tree[..];
            let mut step = (tree.len() - 1).next_power_of_two();
            while step > 0 {
                for (t, pos) in t[..n].iter_mut().zip(&mut pos[..n]) {
                    if let Some(&v) = tree.get(*pos + step) {
                        // All ones when the level is taken: t - 0.0 is t, bit for bit
                        // (t >= 0).
                        let mask = 0u64.wrapping_sub(u64::from(v <= *t));
                        *t -= f64::from_bits(v.to_bits() & mask);
                        *pos += step & mask as usize;
                    }
                }
                step >>= 1;
            }
            for (o, &p) in out.iter_mut().zip(&pos[..n]) {
                *o = p.min(self.len.saturating_sub(1));
            }
        }
    }

    pub fn total(&self) -> f64 {
        self.total
    }

    /// Index whose cumulative weight first exceeds `u * total`, u in [0, 1): one draw, the
    /// plain descent that [`Fenwick::sample_many`] is tested against (the search draws
    /// only through that).
    #[cfg(test)]
    pub fn sample(&self, u: f64) -> usize {
        let mut t = u * self.total;
        let mut pos = 0;
        let mut step = (self.tree.len() - 1).next_power_of_two();
        while step > 0 {
            let nxt = pos + step;
            if nxt < self.tree.len() && self.tree[nxt] <= t {
                t -= self.tree[nxt];
                pos = nxt;
            }
            step >>= 1;
        }
        pos.min(self.len.saturating_sub(1))
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn power_sampler_matches_the_weights() {
        let levels = crate::model::Laser::default_levels(1.939, 1.0, 11.07, 100);
        let s = PowerSampler::new(levels.clone(), 0.5);
        for ep in [0.5, 1.939, 4.3, 7.77, 11.07, 15.0] {
            let w = s.weights(ep);
            let total: f64 = w.iter().sum();
            let m = 200_000;
            let mut counts = vec![0usize; levels.len()];
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            for _ in 0..m {
                let e = s.sample(ep, rng.random::<f64>());
                let k = levels.iter().position(|&l| l == e).unwrap();
                counts[k] += 1;
            }
            for k in 0..levels.len() {
                let p = w[k] / total;
                let sd = (p * (1.0 - p) / m as f64).sqrt();
                let got = counts[k] as f64 / m as f64;
                assert!(
                    (got - p).abs() < 5.0 * sd + 1e-4,
                    "ep {ep} level {k}: {got} vs {p}"
                );
            }
        }
    }

    #[test]
    fn the_level_guess_equals_the_binary_search() {
        let even = crate::model::Laser::default_levels(1.939, 1.0, 11.07, 100);
        for levels in [
            even.clone(),
            vec![1.0, 2.0, 4.0, 8.0],
            vec![3.0],
            even[..2].to_vec(),
        ] {
            let s = PowerSampler::new(levels.clone(), 0.5);
            let mut eps: Vec<f64> = levels
                .iter()
                .flat_map(|&e| [e, e.next_up(), e.next_down()])
                .collect();
            eps.extend((0..2000).map(|k| -1.0 + k as f64 * 0.0071));
            eps.extend([f64::NAN, f64::INFINITY, f64::NEG_INFINITY]);
            for ep in eps {
                assert_eq!(
                    s.count_below(ep),
                    levels.partition_point(|&e| e < ep),
                    "{ep}"
                );
            }
        }
    }

    #[test]
    fn lockstep_draws_are_the_single_draws() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for n in [1usize, 2, 7, 64, 1000, 4097] {
            let w: Vec<f64> = (0..n)
                .map(|i| {
                    if i % 5 == 0 {
                        0.0
                    } else {
                        rng.random::<f64>().powi(6)
                    }
                })
                .collect();
            let mut f = Fenwick::from_weights(&w[..1]);
            for &x in &w[1..] {
                f.push(x);
            }
            // Boundaries exactly, then uniform draws, in runs of every length up to 40.
            let mut us: Vec<f64> = vec![0.0, 0.5, 1.0 - f64::EPSILON];
            us.extend((0..37).map(|_| rng.random::<f64>()));
            for len in 1..=us.len() {
                let mut out = vec![usize::MAX; len];
                f.sample_many(&us[..len], &mut out);
                for (u, o) in us[..len].iter().zip(&out) {
                    assert_eq!(*o, f.sample(*u), "n {n} u {u}");
                }
            }
        }
    }

    #[test]
    fn fenwick_draws_in_proportion_and_grows() {
        let mut f = Fenwick::from_weights(&[1.0]);
        let w = [1.0, 0.0, 3.0, 0.5, 2.5, 0.0, 1.0];
        for &x in &w[1..] {
            f.push(x);
        }
        assert!((f.total() - 8.0).abs() < 1e-12);
        let mut counts = [0usize; 7];
        let m = 80_000;
        for i in 0..m {
            counts[f.sample((i as f64 + 0.5) / m as f64)] += 1;
        }
        for k in 0..7 {
            assert!(
                (counts[k] as f64 / m as f64 - w[k] / 8.0).abs() < 1e-3,
                "{k}: {counts:?}"
            );
        }
    }

    #[test]
    fn node_weights_follow_the_spec() {
        assert_eq!(node_weight(10.0, 10.0, 6.0, 1e-6), 1e-6);
        assert!((node_weight(10.0, 8.0, 6.0, 1e-6) - (64.0 + 1e-6)).abs() < 1e-12);
        assert!((node_weight(3.0, 1.0, 2.5, 0.0) - 2f64.powf(2.5)).abs() < 1e-12);
        assert_eq!(position_weight(-1.0, 1e-8), 1e-8);
        assert!((position_weight(0.5, 1e-8) - 0.25 - 1e-8).abs() < 1e-15);
    }
}
