//! The per-expansion random stream: exactly `rand_chacha`'s ChaCha8 stream `k` of the
//! round's key (the same words in the same order, so plans are unchanged), made cheaply.
//! `ChaCha8Rng` keeps a 4-block (256-byte) buffer and refills all four blocks at once;
//! an expansion reads about 8 words of its stream, so cloning that generator and
//! computing four blocks per expansion cost more than the draws. [`Stream`] holds the key
//! and computes one 16-word block at a time, on demand; a chunk's streams get their first
//! blocks two at a time ([`Stream::many`]), which nearly every expansion wholly lives in.

use rand::RngCore;
use rand_chacha::ChaCha8Rng;

/// ChaCha's constant row, "expand 32-byte k".
const SIGMA: [u32; 4] = [0x6170_7865, 0x3320_646e, 0x7962_2d32, 0x6b20_6574];
/// ChaCha8: four double rounds.
const DOUBLE_ROUNDS: usize = 4;
/// Words per block.
const BLOCK: usize = 16;

/// The key of a round's generator: every expansion's stream is drawn from it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Key([u32; 8]);

impl Key {
    /// The key `rng` was seeded with (its stream and position are not used).
    pub fn of(rng: &ChaCha8Rng) -> Self {
        let seed = rng.get_seed();
        let mut k = [0u32; 8];
        for (w, b) in k.iter_mut().zip(seed.chunks_exact(4)) {
            *w = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        Key(k)
    }
}

/// Stream `stream` of a key from its first word: the same words as `ChaCha8Rng` seeded
/// with the key, after `set_stream(stream)`, from word position 0. A clone goes on from
/// the same position, the same words.
#[derive(Clone)]
pub(super) struct Stream {
    key: Key,
    nonce: u64,
    /// The block the next refill computes.
    block: u64,
    buf: [u32; BLOCK],
    /// Next word of `buf` to hand out; BLOCK when it is used up.
    idx: usize,
}

impl Stream {
    pub fn new(key: &Key, stream: u64) -> Self {
        Stream {
            key: *key,
            nonce: stream,
            block: 0,
            buf: [0; BLOCK],
            idx: BLOCK,
        }
    }

    /// The streams `first`, `first + 1`, .. of a key (as many as `out` holds), each with
    /// its first block computed: two at a time, interleaved, so that the two blocks' chains
    /// of dependent operations overlap (a block alone is latency-bound).
    pub fn many(key: &Key, first: u64, out: &mut [Stream]) {
        let fresh = |k: usize| Stream::new(key, first + k as u64);
        // A fresh stream with block 0 in hand, as its first `refill` leaves it.
        let started = |s: Stream, buf| Stream {
            buf,
            block: 1,
            idx: 0,
            ..s
        };
        let mut k = 0;
        while k + 1 < out.len() {
            let (a, b) = (fresh(k), fresh(k + 1));
            let (ba, bb) = block2(&key.0, (0, a.nonce), (0, b.nonce));
            out[k] = started(a, ba);
            out[k + 1] = started(b, bb);
            k += 2;
        }
        if k < out.len() {
            out[k] = fresh(k);
        }
    }

    #[inline(never)]
    fn refill(&mut self) {
        self.buf = block(&self.key.0, self.block, self.nonce);
        self.block = self.block.wrapping_add(1);
        self.idx = 0;
    }
}

impl RngCore for Stream {
    #[inline]
    fn next_u32(&mut self) -> u32 {
        if self.idx >= BLOCK {
            self.refill();
        }
        let w = self.buf[self.idx];
        self.idx += 1;
        w
    }

    /// Two consecutive words, the first the low half (as `rand_core`'s block generator).
    #[inline]
    fn next_u64(&mut self) -> u64 {
        let lo = u64::from(self.next_u32());
        let hi = u64::from(self.next_u32());
        (hi << 32) | lo
    }

    /// Whole words, little-endian; a partial last word is consumed (as `rand_core`).
    fn fill_bytes(&mut self, dst: &mut [u8]) {
        for chunk in dst.chunks_mut(4) {
            let w = self.next_u32().to_le_bytes();
            chunk.copy_from_slice(&w[..chunk.len()]);
        }
    }
}

/// The input state of block `ctr` of stream `nonce`: constants, key, 64-bit block counter,
/// 64-bit nonce (rand_chacha's layout).
#[inline]
fn state(key: &[u32; 8], ctr: u64, nonce: u64) -> [u32; BLOCK] {
    let mut s = [0u32; BLOCK];
    s[..4].copy_from_slice(&SIGMA);
    s[4..12].copy_from_slice(key);
    s[12] = ctr as u32;
    s[13] = (ctr >> 32) as u32;
    s[14] = nonce as u32;
    s[15] = (nonce >> 32) as u32;
    s
}

/// One ChaCha8 block.
#[inline]
fn block(key: &[u32; 8], ctr: u64, nonce: u64) -> [u32; BLOCK] {
    #[cfg(target_arch = "x86_64")]
    {
        sse2::block(&state(key, ctr, nonce))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        block_scalar(&state(key, ctr, nonce))
    }
}

/// Blocks (counter, nonce) `a` and `b` of a key, as [`block`] gives each.
#[inline]
fn block2(key: &[u32; 8], a: (u64, u64), b: (u64, u64)) -> ([u32; BLOCK], [u32; BLOCK]) {
    #[cfg(target_arch = "x86_64")]
    {
        sse2::block2(&state(key, a.0, a.1), &state(key, b.0, b.1))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        (
            block_scalar(&state(key, a.0, a.1)),
            block_scalar(&state(key, b.0, b.1)),
        )
    }
}

/// One ChaCha8 block in portable code (the reference the SIMD path is tested against).
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn block_scalar(input: &[u32; BLOCK]) -> [u32; BLOCK] {
    #[inline(always)]
    fn qr(x: &mut [u32; BLOCK], a: usize, b: usize, c: usize, d: usize) {
        x[a] = x[a].wrapping_add(x[b]);
        x[d] = (x[d] ^ x[a]).rotate_left(16);
        x[c] = x[c].wrapping_add(x[d]);
        x[b] = (x[b] ^ x[c]).rotate_left(12);
        x[a] = x[a].wrapping_add(x[b]);
        x[d] = (x[d] ^ x[a]).rotate_left(8);
        x[c] = x[c].wrapping_add(x[d]);
        x[b] = (x[b] ^ x[c]).rotate_left(7);
    }
    let mut x = *input;
    for _ in 0..DOUBLE_ROUNDS {
        qr(&mut x, 0, 4, 8, 12);
        qr(&mut x, 1, 5, 9, 13);
        qr(&mut x, 2, 6, 10, 14);
        qr(&mut x, 3, 7, 11, 15);
        qr(&mut x, 0, 5, 10, 15);
        qr(&mut x, 1, 6, 11, 12);
        qr(&mut x, 2, 7, 8, 13);
        qr(&mut x, 3, 4, 9, 14);
    }
    for (o, i) in x.iter_mut().zip(input) {
        *o = o.wrapping_add(*i);
    }
    x
}

/// Blocks with one row per SSE2 register (SSE2 is part of x86_64): one, or two interleaved.
#[cfg(target_arch = "x86_64")]
mod sse2 {
    use std::arch::x86_64::{
        __m128i, _mm_add_epi32, _mm_loadu_si128, _mm_or_si128, _mm_shuffle_epi32, _mm_slli_epi32,
        _mm_srli_epi32, _mm_storeu_si128, _mm_xor_si128,
    };

    use super::{BLOCK, DOUBLE_ROUNDS};

    macro_rules! rotl {
        ($x:expr, $n:literal) => {
            _mm_or_si128(_mm_slli_epi32::<$n>($x), _mm_srli_epi32::<{ 32 - $n }>($x))
        };
    }

    /// The four rows' quarter round, all four columns at once.
    macro_rules! quarter {
        ($a:ident, $b:ident, $c:ident, $d:ident) => {
            $a = _mm_add_epi32($a, $b);
            $d = rotl!(_mm_xor_si128($d, $a), 16);
            $c = _mm_add_epi32($c, $d);
            $b = rotl!(_mm_xor_si128($b, $c), 12);
            $a = _mm_add_epi32($a, $b);
            $d = rotl!(_mm_xor_si128($d, $a), 8);
            $c = _mm_add_epi32($c, $d);
            $b = rotl!(_mm_xor_si128($b, $c), 7);
        };
    }

    /// Diagonals into columns: row b turned by one word, c by two, d by three.
    macro_rules! diagonalize {
        ($b:ident, $c:ident, $d:ident) => {
            $b = _mm_shuffle_epi32::<0x39>($b);
            $c = _mm_shuffle_epi32::<0x4E>($c);
            $d = _mm_shuffle_epi32::<0x93>($d);
        };
    }

    /// Columns back into diagonals.
    macro_rules! undiagonalize {
        ($b:ident, $c:ident, $d:ident) => {
            $b = _mm_shuffle_epi32::<0x93>($b);
            $c = _mm_shuffle_epi32::<0x4E>($c);
            $d = _mm_shuffle_epi32::<0x39>($d);
        };
    }

    pub(super) fn block(input: &[u32; BLOCK]) -> [u32; BLOCK] {
        let mut out = [0u32; BLOCK];
        // SAFETY: SSE2 is always available on x86_64; the loads and stores are unaligned
        // ones within the two 16-word arrays.
        unsafe {
            let p = input.as_ptr() as *const __m128i;
            let (sa, sb, sc, sd) = (
                _mm_loadu_si128(p),
                _mm_loadu_si128(p.add(1)),
                _mm_loadu_si128(p.add(2)),
                _mm_loadu_si128(p.add(3)),
            );
            let (mut a, mut b, mut c, mut d) = (sa, sb, sc, sd);
            for _ in 0..DOUBLE_ROUNDS {
                // Column round, then the diagonal round.
                quarter!(a, b, c, d);
                diagonalize!(b, c, d);
                quarter!(a, b, c, d);
                undiagonalize!(b, c, d);
            }
            let q = out.as_mut_ptr() as *mut __m128i;
            _mm_storeu_si128(q, _mm_add_epi32(a, sa));
            _mm_storeu_si128(q.add(1), _mm_add_epi32(b, sb));
            _mm_storeu_si128(q.add(2), _mm_add_epi32(c, sc));
            _mm_storeu_si128(q.add(3), _mm_add_epi32(d, sd));
        }
        out
    }

    /// Two blocks, their rounds interleaved step by step: [`block`]'s operations on each.
    pub(super) fn block2(x: &[u32; BLOCK], y: &[u32; BLOCK]) -> ([u32; BLOCK], [u32; BLOCK]) {
        let (mut ox, mut oy) = ([0u32; BLOCK], [0u32; BLOCK]);
        // SAFETY: as in `block`, on four 16-word arrays.
        unsafe {
            let load = |s: &[u32; BLOCK]| {
                let p = s.as_ptr() as *const __m128i;
                (
                    _mm_loadu_si128(p),
                    _mm_loadu_si128(p.add(1)),
                    _mm_loadu_si128(p.add(2)),
                    _mm_loadu_si128(p.add(3)),
                )
            };
            let (xa, xb, xc, xd) = load(x);
            let (ya, yb, yc, yd) = load(y);
            let (mut a, mut b, mut c, mut d) = (xa, xb, xc, xd);
            let (mut e, mut f, mut g, mut h) = (ya, yb, yc, yd);
            for _ in 0..DOUBLE_ROUNDS {
                quarter!(a, b, c, d);
                quarter!(e, f, g, h);
                diagonalize!(b, c, d);
                diagonalize!(f, g, h);
                quarter!(a, b, c, d);
                quarter!(e, f, g, h);
                undiagonalize!(b, c, d);
                undiagonalize!(f, g, h);
            }
            let store = |o: &mut [u32; BLOCK], r: [__m128i; 4]| {
                let q = o.as_mut_ptr() as *mut __m128i;
                for (j, v) in r.into_iter().enumerate() {
                    _mm_storeu_si128(q.add(j), v);
                }
            };
            let add = _mm_add_epi32;
            store(&mut ox, [add(a, xa), add(b, xb), add(c, xc), add(d, xd)]);
            store(&mut oy, [add(e, ya), add(f, yb), add(g, yc), add(h, yd)]);
        }
        (ox, oy)
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};

    use super::*;

    /// Every word, and the draws the search makes, equal rand_chacha's for several seeds
    /// and streams, across block boundaries.
    #[test]
    fn streams_equal_rand_chacha() {
        for seed in [0u64, 1, 7, 0xDEAD_BEEF, u64::MAX] {
            let base = ChaCha8Rng::seed_from_u64(seed);
            let key = Key::of(&base);
            for stream in [0u64, 1, 2, 255, 1 << 33, u64::MAX] {
                let mut want = base.clone();
                want.set_stream(stream);
                let mut got = Stream::new(&key, stream);
                for i in 0..200 {
                    match i % 4 {
                        0 => assert_eq!(got.next_u32(), want.next_u32()),
                        1 => assert_eq!(got.next_u64(), want.next_u64()),
                        2 => assert_eq!(
                            got.random::<f64>().to_bits(),
                            want.random::<f64>().to_bits()
                        ),
                        _ => assert_eq!(
                            got.random_range(-0.35..=0.35f64).to_bits(),
                            want.random_range(-0.35..=0.35f64).to_bits()
                        ),
                    }
                }
                let (mut a, mut b) = ([0u8; 37], [0u8; 37]);
                got.fill_bytes(&mut a);
                want.fill_bytes(&mut b);
                assert_eq!(a, b);
                assert_eq!(got.next_u32(), want.next_u32());
            }
        }
    }

    /// Streams made two at a time hand out the words of streams made one by one.
    #[test]
    fn streams_made_together_are_the_streams_made_alone() {
        let key = Key::of(&ChaCha8Rng::seed_from_u64(5));
        for (first, n) in [(0u64, 8usize), (77, 7), (u64::MAX - 3, 3), (9, 1)] {
            let mut all: Vec<Stream> = (0..n).map(|_| Stream::new(&key, 0)).collect();
            Stream::many(&key, first, &mut all);
            for (k, got) in all.iter_mut().enumerate() {
                let mut want = Stream::new(&key, first.wrapping_add(k as u64));
                for _ in 0..40 {
                    assert_eq!(got.next_u32(), want.next_u32(), "stream {k} of {first}");
                }
            }
        }
    }

    #[test]
    fn the_portable_block_equals_the_simd_one() {
        let key = Key::of(&ChaCha8Rng::seed_from_u64(3));
        for (ctr, nonce) in [(0u64, 0u64), (1, 9), (u64::MAX, 1 << 40)] {
            let s = state(&key.0, ctr, nonce);
            assert_eq!(block_scalar(&s), block(&key.0, ctr, nonce));
        }
    }
}
