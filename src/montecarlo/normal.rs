//! Standard normal deviates for [`LANES`] particles at once: the ziggurat method of
//! Marsaglia and Tsang ("The ziggurat method for generating random variables",
//! J. Stat. Softw. 5(8), 2000) on the particles' own xoshiro256++ words
//! ([`super::rng`]), with the layer index and the uniform from disjoint bits of the
//! word (Doornik, "An improved ziggurat method to generate normal random samples",
//! 2005), vectorized over the lanes.
//!
//! The density f(x) = exp(-x^2 / 2) is covered by N = 1024 layers of equal area V:
//! the base layer (the rectangle [0, x_1] x [0, f(x_1)] plus the tail beyond x_1 = R),
//! and rectangles [0, x_i] x [f(x_i), f(x_{i+1})], i = 1..N-1, with x_{i+1} =
//! f^-1(V / x_i + f(x_i)) and x_N = 0; x_0 = V / f(R) is the width the base layer
//! would have as a rectangle, and R (4.0388 here) is found by bisection so that the
//! top layer closes with area V (the published R for 128 and 256 layers is
//! reproduced, a test checks it). One deviate from one word w:
//!
//! - i = the low 10 bits of w, u = 2 m - 3 uniform on [-1, 1) from the top 52 bits
//!   (m in [1, 2) in steps of 2^-52), x = u x_i;
//! - |x| < x_{i+1}: x lies inside the density in every layer's core, accepted (all
//!   but 0.4 % of the words, a test checks it; 1.5 % with 256 layers, whose wedge
//!   tests cost a tenth of the run): a multiply and a compare, the two table
//!   entries (x_i, x_{i+1}) read as one aligned pair per lane;
//! - otherwise, lane by lane: in the base layer a deviate of the tail (Marsaglia's
//!   method: a = ln(U1) / R, b = ln(U2) until -2 b >= a^2, then R - a with the sign
//!   of u); in the others x with probability (f(x) - f(x_i)) / (f(x_{i+1}) - f(x_i))
//!   (the wedge test, one more word), else a fresh word and layer.
//!
//! The result is exactly normal up to the 2^-52 granularity of the uniforms (no
//! cap: the tail reaches R + 52 ln 2 / R). The tables are computed once, with
//! `libm` (software exp, log and erfc: the same bits on every host), V from R as
//! R f(R) + the tail's area; the logarithms of the tail are [`ln_unit`].
//! Every operation is correctly rounded (+, x, /, sqrt, fma) or integer, so the
//! AVX2 and the portable builds give the same bits.
//!
//! Each particle draws its deviates from its own stream, one word per deviate plus
//! the rare words of a rejection taken from the same lane only, in a fixed order
//! whatever the dynamics, thread or shard: its k-th deviate is a function of
//! (seed, particle, k) only, and the lanes of a block never share a word.
//!
//! `ln_unit`: ln U for U in (0, 1]: U = 2^e m with m in [sqrt(1/2), sqrt(2)),
//! s = (m - 1) / (m + 1), ln m = 2 atanh s summed to s^21 (truncation below 3e-19 of
//! ln m), ln 2 split in two so e ln 2 is exact: within 2 ulp of the correctly
//! rounded value (a test compares it with the standard library's).

use std::sync::LazyLock;

use crate::montecarlo::rng::Streams;
use crate::montecarlo::sde::LANES;

/// The bits of 1.0 (exponent of [1, 2), zero mantissa).
const ONE_BITS: u64 = 0x3ff0_0000_0000_0000;
/// The 52 mantissa bits.
const MANTISSA: u64 = (1 << 52) - 1;
/// The bits of sqrt(2) rounded down: mantissas above it are halved.
const SQRT2_BITS: u64 = 0x3ff6_a09e_667f_3bcc;
/// 2^52 as f64 bits, to read a small integer off a mantissa.
const TWO52_BITS: u64 = 0x4330_0000_0000_0000;
const TWO52: f64 = 4_503_599_627_370_496.0;
/// ln 2 = LN2_HI + LN2_LO, LN2_HI with 32 trailing zero bits (e LN2_HI is exact).
const LN2_HI: f64 = 6.931_471_803_691_238e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;

/// 2 / (2k + 1), k = 1..10: 2 atanh(s) = 2 s + s R(s^2), R(z) = sum_k 2 z^k / (2k + 1).
const ATANH: [f64; 10] = [
    2.0 / 3.0,
    2.0 / 5.0,
    2.0 / 7.0,
    2.0 / 9.0,
    2.0 / 11.0,
    2.0 / 13.0,
    2.0 / 15.0,
    2.0 / 17.0,
    2.0 / 19.0,
    2.0 / 21.0,
];
/// sum_k c[k] x^k for 7 or 8 terms (c[7] = 0 for 7) by Estrin's scheme: the
/// pairs c[2i] + c[2i+1] x, then those pairwise with x^2, then with x^4: Horner's
/// terms in a dependency chain of depth 3 instead of 8 (the polynomials' latency,
/// not their arithmetic, bounded the deviates' cost). Written out, so that it is
/// straight-line code wherever it is inlined.
#[inline(always)]
fn estrin8(c: &[f64], x: f64) -> f64 {
    let at = |k: usize| c.get(k).copied().unwrap_or(0.0);
    let x2 = x * x;
    let p0 = at(1).mul_add(x, at(0));
    let p1 = at(3).mul_add(x, at(2));
    let p2 = at(5).mul_add(x, at(4));
    let p3 = if c.len() > 7 {
        at(7).mul_add(x, at(6))
    } else {
        at(6)
    };
    let q0 = p1.mul_add(x2, p0);
    let q1 = p3.mul_add(x2, p2);
    q1.mul_add(x2 * x2, q0)
}

/// sum_k c[k] x^k for 9 or 10 terms: the two leading terms by Horner's rule (their
/// roundings are the ones that reach the result) and the rest by [`estrin8`].
#[inline(always)]
fn poly(c: &[f64], x: f64) -> f64 {
    debug_assert!((9..=10).contains(&c.len()));
    x.mul_add(x.mul_add(estrin8(&c[2..], x), c[1]), c[0])
}

/// ln u for u in (0, 1] (normal numbers; garbage for other inputs).
#[inline(always)]
pub fn ln_unit(u: f64) -> f64 {
    let bits = u.to_bits();
    // u = 2^(E - 1023) m, m in [1, 2); then m in [sqrt(1/2), sqrt(2)) by halving.
    let halve = (bits & MANTISSA) > (SQRT2_BITS & MANTISSA);
    let m_bits = (bits & MANTISSA)
        | if halve {
            ONE_BITS - (1 << 52)
        } else {
            ONE_BITS
        };
    // E read off as an integer in the mantissa of 2^52 + E (exact, no int-to-float
    // conversion, which AVX2 lacks for 64-bit lanes).
    let e = f64::from_bits(TWO52_BITS | (bits >> 52)) - (TWO52 + 1023.0)
        + if halve { 1.0 } else { 0.0 };
    let f = f64::from_bits(m_bits) - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    // ln(1 + f) = 2s + s R = f - s (f - R), since 2s = f - s f: f is exact and the
    // rounded correction is at most a fifth of the result.
    let r = z * poly(&ATANH, z);
    let ln_m = (-s).mul_add(f - r, f);
    e.mul_add(LN2_HI, e.mul_add(LN2_LO, ln_m))
}

/// Layers of the ziggurat (a power of two: the index is the word's low bits).
const LAYERS: usize = 1024;
/// Mask of the layer index.
const LAYER_BITS: u64 = LAYERS as u64 - 1;

/// The layers' right edges x_0..x_N and the density at them (N = 1024).
#[derive(Debug)]
pub struct Ziggurat {
    /// x_i; x_0 = V / f(R) (the base layer), x_1 = R where the tail begins, x_N = 0.
    pub x: [f64; LAYERS + 1],
    /// f(x_i) = exp(-x_i^2 / 2); f(x_0) is not used, f(x_N) = 1.
    pub f: [f64; LAYERS + 1],
    /// The layers' common area V.
    pub area: f64,
    /// (x_i, x_{i+1}) for i = 0..N-1: the quick test's two entries in one load.
    pub pairs: [Pair; LAYERS],
}

/// Two consecutive entries of the layer table, aligned for one 16-byte load.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(16))]
pub struct Pair(pub [f64; 2]);

/// exp(-x^2 / 2).
fn density(x: f64) -> f64 {
    libm::exp(-0.5 * x * x)
}

/// The area of the base layer for a tail from `r`: R f(R) plus the tail's area.
fn base_area(r: f64) -> f64 {
    r * density(r) + (0.5 * std::f64::consts::PI).sqrt() * libm::erfc(r / std::f64::consts::SQRT_2)
}

/// x_1..x_{n-1} of `n` layers of equal area from x_1 = `r` into `x`, and the
/// top layer's area minus V; None when the layers reach the top before n - 1 (r too
/// small).
fn build(r: f64, n: usize, x: &mut [f64]) -> Option<f64> {
    let v = base_area(r);
    x[1] = r;
    for i in 1..n - 1 {
        let q = v / x[i] + density(x[i]);
        if q >= 1.0 {
            return None;
        }
        x[i + 1] = libm::sqrt(-2.0 * libm::log(q));
    }
    Some(x[n - 1] * (1.0 - density(x[n - 1])) - v)
}

/// The tail's start R for which `n` layers of equal area close at the top (the top
/// layer's area is V), by bisection (the top layer grows with R).
pub fn tail_start(n: usize) -> f64 {
    let mut x = vec![0.0; n + 1];
    let (mut lo, mut hi) = (2.0f64, 6.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        match build(mid, n, &mut x) {
            Some(g) if g > 0.0 => hi = mid,
            _ => lo = mid,
        }
    }
    hi
}

impl Ziggurat {
    fn new() -> Self {
        let r = tail_start(LAYERS);
        let area = base_area(r);
        let mut x = [0.0; LAYERS + 1];
        // Some for the bisection's upper end (its top layer is at least V).
        let _ = build(r, LAYERS, &mut x);
        x[0] = area / density(r);
        x[LAYERS] = 0.0;
        let f = x.map(density);
        let pairs = std::array::from_fn(|i| Pair([x[i], x[i + 1]]));
        Ziggurat { x, f, area, pairs }
    }
}

/// The tables, computed on first use.
pub static TABLES: LazyLock<Ziggurat> = LazyLock::new(Ziggurat::new);

/// The quick test of one word: (x, accepted).
#[inline(always)]
fn quick(t: &Ziggurat, w: u64) -> (f64, bool) {
    let i = (w & LAYER_BITS) as usize;
    let m = f64::from_bits((w >> 12) | ONE_BITS);
    let x = (m + m - 3.0) * t.x[i];
    (x, x.abs() < t.x[i + 1])
}

/// A uniform on (0, 1] from the top 52 bits of a word: 2 - [1, 2), exact.
#[inline(always)]
fn unit_open(w: u64) -> f64 {
    2.0 - f64::from_bits((w >> 12) | ONE_BITS)
}

/// Standard normal deviates of [`LANES`] particles, one per lane per row.
#[derive(Debug, Clone, Copy)]
pub struct Normals {
    streams: Streams,
    tables: &'static Ziggurat,
}

impl PartialEq for Normals {
    fn eq(&self, other: &Self) -> bool {
        self.streams == other.streams
    }
}

impl Normals {
    /// The deviates of particles `first`, `first + 1`, ... of a run seeded `seed`.
    pub fn new(seed: u64, first: u64) -> Self {
        Normals {
            streams: Streams::new(seed, first),
            tables: &TABLES,
        }
    }

    /// Fill `rows` with each lane's next deviates, in the lane's order: `rows[k][l]`
    /// is the k-th of lane l's next deviates. With AVX2 and FMA when the CPU has
    /// them (the same deviates either way).
    pub fn fill(&mut self, rows: &mut [[f64; LANES]]) {
        #[cfg(target_arch = "x86_64")]
        if crate::montecarlo::engine::avx2_available() {
            // SAFETY: the running CPU reports AVX2 and FMA.
            unsafe { self.fill_avx2(rows) };
            return;
        }
        self.fill_portable(rows);
    }

    /// [`Normals::fill`] in the portable build.
    pub fn fill_portable(&mut self, rows: &mut [[f64; LANES]]) {
        self.fill_with::<false>(rows);
    }

    /// [`Normals::fill`] with AVX2 and FMA instructions.
    ///
    /// # Safety
    ///
    /// The CPU must have AVX2 and FMA (`is_x86_feature_detected!`).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub fn fill_avx2(&mut self, rows: &mut [[f64; LANES]]) {
        self.fill_with::<true>(rows);
    }

    /// [`Normals::fill`] in one build, for callers that are themselves compiled
    /// for AVX2 (`AVX2 = true` only there: it uses AVX2 instructions unchecked).
    #[inline(always)]
    pub(crate) fn fill_with<const AVX2: bool>(&mut self, rows: &mut [[f64; LANES]]) {
        for row in rows {
            self.row::<AVX2>(row);
        }
    }

    /// One deviate per lane: the quick test on all lanes, the rest lane by lane.
    #[inline(always)]
    fn row<const AVX2: bool>(&mut self, out: &mut [f64; LANES]) {
        let w = self.words::<AVX2>();
        let t = self.tables;
        let mut accepted = 0u32;
        #[cfg(target_arch = "x86_64")]
        if AVX2 {
            // SAFETY: AVX2 = true only in code compiled for and running with AVX2.
            accepted = unsafe { quick_avx2(t, &w, out) };
        }
        if !AVX2 {
            for (l, (o, &wl)) in out.iter_mut().zip(&w).enumerate() {
                let (x, ok) = quick(t, wl);
                *o = x;
                accepted |= u32::from(ok) << l;
            }
        }
        if accepted != (1 << LANES) - 1 {
            for (l, o) in out.iter_mut().enumerate() {
                if accepted & (1 << l) == 0 {
                    *o = self.rejected(l, w[l]);
                }
            }
        }
    }

    /// Lane `l`'s deviate when the quick test refused its word `w`: the tail or
    /// the wedge test, and fresh words of the lane's stream until one is accepted.
    #[cold]
    #[inline(never)]
    fn rejected(&mut self, l: usize, mut w: u64) -> f64 {
        let t = self.tables;
        loop {
            let i = (w & LAYER_BITS) as usize;
            let (x, ok) = quick(t, w);
            if ok {
                return x;
            }
            if i == 0 {
                return self.tail(l, x < 0.0);
            }
            let v = f64::from_bits((self.streams.next_lane(l) >> 12) | ONE_BITS) - 1.0;
            if t.f[i] + v * (t.f[i + 1] - t.f[i]) < density(x) {
                return x;
            }
            w = self.streams.next_lane(l);
        }
    }

    /// A deviate beyond R = x_1 (negative when `negative`), from lane `l`'s words.
    fn tail(&mut self, l: usize, negative: bool) -> f64 {
        let r = self.tables.x[1];
        loop {
            let a = ln_unit(unit_open(self.streams.next_lane(l))) / r;
            let b = ln_unit(unit_open(self.streams.next_lane(l)));
            if -2.0 * b >= a * a {
                return if negative { a - r } else { r - a };
            }
        }
    }

    #[inline(always)]
    fn words<const AVX2: bool>(&mut self) -> [u64; LANES] {
        #[cfg(target_arch = "x86_64")]
        if AVX2 {
            // SAFETY: AVX2 = true is instantiated only in code compiled for and
            // running with AVX2 (`fill_avx2` and the engine's AVX2 build of the
            // step, both reached only after checking the CPU).
            return unsafe { self.streams.next_avx2() };
        }
        self.streams.next_lanes()
    }
}

/// [`quick`] on all lanes in AVX2 instructions (the table entries read as pairs
/// and transposed, four lanes at a time); returns the accepted lanes as bits.
///
/// # Safety
///
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn quick_avx2(t: &Ziggurat, w: &[u64; LANES], out: &mut [f64; LANES]) -> u32 {
    use std::arch::x86_64::*;
    let mut accepted = 0u32;
    for h in (0..LANES).step_by(4) {
        // SAFETY: four u64 / f64 at lane h of arrays of LANES (h + 4 <= LANES); the
        // pairs are indexed with bounds checks (indices below LAYERS) and aligned
        // to 16 bytes for the aligned loads.
        unsafe {
            let wv = _mm256_loadu_si256(w.as_ptr().add(h).cast::<__m256i>());
            let m = _mm256_castsi256_pd(_mm256_or_si256(
                _mm256_srli_epi64::<12>(wv),
                _mm256_set1_epi64x(ONE_BITS as i64),
            ));
            let u = _mm256_sub_pd(_mm256_add_pd(m, m), _mm256_set1_pd(3.0));
            // The pairs (x_i, x_{i+1}) of the four lanes, one 16-byte load each,
            // transposed: four loads and three shuffles cost less than two
            // gathers on this machine's AMD EPYC (3 to 8 % of the run).
            let pair = |l: usize| {
                let k = (w[h + l] & LAYER_BITS) as usize;
                _mm_load_pd(t.pairs[k].0.as_ptr())
            };
            let ac = _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(pair(0)), pair(2));
            let bd = _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(pair(1)), pair(3));
            let xi = _mm256_unpacklo_pd(ac, bd);
            let next = _mm256_unpackhi_pd(ac, bd);
            let x = _mm256_mul_pd(u, xi);
            let abs = _mm256_andnot_pd(_mm256_set1_pd(-0.0), x);
            let ok = _mm256_cmp_pd::<_CMP_LT_OQ>(abs, next);
            _mm256_storeu_pd(out.as_mut_ptr().add(h), x);
            accepted |= (_mm256_movemask_pd(ok) as u32) << h;
        }
    }
    accepted
}

#[cfg(test)]
mod tests {
    use super::*;

    /// |a - b| in units of the spacing of f64 at b.
    fn ulps(a: f64, b: f64) -> f64 {
        let spacing = f64::from_bits(b.abs().to_bits() + 1) - b.abs();
        (a - b).abs() / spacing
    }

    /// A small LCG for test inputs.
    fn lcg(x: &mut u64) -> u64 {
        *x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        *x
    }

    #[test]
    fn ln_is_within_two_ulp_of_the_standard_library() {
        // Independent check: std's ln (glibc's, correctly rounded in practice) on
        // every binade of (0, 1] that U reaches, random mantissas and the powers of
        // two, and around the points where the reduction switches (sqrt(1/2),
        // sqrt(2) / 2 ... and 1).
        let mut worst = 0.0f64;
        let mut check = |u: f64| worst = worst.max(ulps(ln_unit(u), u.ln()));
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for e in 0..=52 {
            let binade = 0.5f64.powi(e + 1);
            check(2.0 * binade);
            for _ in 0..4000 {
                check(f64::from_bits((lcg(&mut x) >> 12) | ONE_BITS) * binade);
            }
        }
        for c in [std::f64::consts::FRAC_1_SQRT_2, 1.0] {
            for d in -50i64..=0 {
                check(f64::from_bits((c.to_bits() as i64 + d) as u64));
            }
        }
        assert_eq!(ln_unit(1.0), 0.0);
        assert!(worst <= 2.0, "ln: {worst} ulp");
        eprintln!("ln: worst {worst:.2} ulp");
    }

    #[test]
    fn estrin_sums_the_same_polynomial_as_horner() {
        // Integer coefficients and argument: every operation is exact, so the
        // schemes must agree to the bit, for each length used.
        let c: [f64; 10] = std::array::from_fn(|k| (k as f64 - 4.0) * 3.0 + 1.0);
        let horner = |c: &[f64], x: f64| c.iter().rev().fold(0.0, |a, &ck| a * x + ck);
        for x in [-3.0, -1.0, 0.0, 2.0] {
            for n in [7, 8] {
                assert_eq!(estrin8(&c[..n], x), horner(&c[..n], x), "{n} terms at {x}");
            }
            for n in [9, 10] {
                assert_eq!(poly(&c[..n], x), horner(&c[..n], x), "{n} terms at {x}");
            }
        }
    }

    #[test]
    fn the_tail_start_is_marsaglia_and_tsangs_and_the_layers_have_equal_areas() {
        // The bisection against the published values of R for 128 and 256 layers
        // (Marsaglia and Tsang 2000).
        assert!((tail_start(128) - 3.442_619_855_899).abs() < 1e-11);
        assert!((tail_start(256) - 3.654_152_885_361_009).abs() < 1e-12);
        // Layers 1..N-2 built to area V, the top layer [0, x_{N-1}] x
        // [f(x_{N-1}), 1] closed by R. The base layer, the rectangle under f(R)
        // plus the tail, against the tail's area by the trapezoid rule (not libm's
        // erfc).
        let t = &*TABLES;
        let (v, r) = (t.area, t.x[1]);
        eprintln!("{LAYERS} layers: R = {r}, V = {v:e}");
        for i in 1..LAYERS {
            let a = t.x[i] * (t.f[i + 1] - t.f[i]);
            assert!((a - v).abs() < 1e-11 * v, "layer {i}: area {a} vs {v}");
            assert!(t.x[i + 1] < t.x[i], "layer {i}");
        }
        assert_eq!((t.x[LAYERS], t.f[LAYERS]), (0.0, 1.0));
        // Out to R + 12 (the rest is below 1e-40), step 6e-5: error below 1e-12.
        let n = 200_000;
        let dx = 12.0 / n as f64;
        let tail: f64 = (0..=n)
            .map(|k| {
                let w = if k == 0 || k == n { 0.5 } else { 1.0 };
                w * density(r + k as f64 * dx)
            })
            .sum::<f64>()
            * dx;
        assert!((r * t.f[1] + tail - v).abs() < 1e-8 * v, "base layer");
        assert!((t.x[0] * t.f[1] - v).abs() < 1e-15 * v);
        // The share of words the quick test accepts, sum over the layers of
        // x_{i+1} / x_i / 256, against the share of 2^22 xoshiro words it accepts
        // (binomial standard error 6e-5).
        let quick_share: f64 =
            (0..LAYERS).map(|i| t.x[i + 1] / t.x[i]).sum::<f64>() / LAYERS as f64;
        let mut words = Streams::new(1, 0);
        let n = 1u64 << 22;
        let mut accepted = 0u64;
        for _ in 0..n / LANES as u64 {
            for w in words.next_lanes() {
                accepted += u64::from(quick(t, w).1);
            }
        }
        let share = accepted as f64 / n as f64;
        let se = (quick_share * (1.0 - quick_share) / n as f64).sqrt();
        eprintln!("quick test: accepts {quick_share:.5} of the words, {share:.5} sampled");
        assert!(
            (share - quick_share).abs() < 5.0 * se,
            "{share} vs {quick_share}"
        );
    }

    #[test]
    fn both_builds_draw_the_same_deviates() {
        // 96000 deviates: about 1400 go through the wedge or the tail.
        let mut a = Normals::new(11, 0);
        let mut b = a;
        for _ in 0..4000 {
            let (mut x, mut y) = ([[0.0; LANES]; 3], [[0.0; LANES]; 3]);
            a.fill(&mut x);
            b.fill_portable(&mut y);
            assert_eq!(x, y);
        }
        assert_eq!(a, b);
    }

    #[test]
    fn a_particle_draws_the_same_deviates_in_any_lane() {
        // Particle 12 in lane 0 of one block and lane 3 of another, over 20000
        // deviates (about 300 of its own rejections, and its neighbours' at other
        // rows): the same sequence, so a rejection takes words from its lane only.
        let (mut a, mut b) = (Normals::new(7, 12), Normals::new(7, 9));
        let mut other_lanes_differ = 0;
        for _ in 0..20_000 {
            let (mut x, mut y) = ([[0.0; LANES]; 1], [[0.0; LANES]; 1]);
            a.fill(&mut x);
            b.fill_portable(&mut y);
            assert_eq!(x[0][0].to_bits(), y[0][3].to_bits());
            other_lanes_differ += usize::from(x[0][1] != y[0][1]);
        }
        // Lane 1 holds particles 13 and 10: different streams.
        assert!(other_lanes_differ > 19_900);
    }

    #[test]
    fn fill_serves_each_lane_its_deviates_in_order_across_calls() {
        // Rows requested 3 at a time (the kicks), 1 at a time and 6 at a time must
        // all be the one sequence of rows.
        let mut one = Normals::new(3, 40);
        let mut want = Vec::new();
        for _ in 0..600 {
            let mut row = [[0.0; LANES]; 1];
            one.fill(&mut row);
            want.push(row[0]);
        }
        for chunk in [3usize, 1, 6] {
            let mut n = Normals::new(3, 40);
            let mut got = Vec::new();
            while got.len() < want.len() {
                let mut rows = vec![[0.0; LANES]; chunk];
                n.fill(&mut rows);
                got.extend(rows);
            }
            assert_eq!(got, want, "chunks of {chunk}");
        }
    }
}
