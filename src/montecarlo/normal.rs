//! Standard normal deviates for [`LANES`] particles at once: the Box–Muller
//! transform of the particles' own xoshiro256++ words ([`super::rng`]), with the
//! logarithm, sine and cosine written as polynomials so that every line is a loop
//! over lanes that the compiler vectorizes.
//!
//! Box–Muller (Box and Muller, Ann. Math. Statist. 29, 1958): for U uniform on
//! (0, 1] and Theta uniform on the circle, independent, R = sqrt(-2 ln U) has
//! P(R > t) = exp(-t^2 / 2), so (R sin Theta, R cos Theta) are two independent
//! standard normal deviates. Here
//!
//! - U = 1 - j 2^-52 from the top 52 bits j of one word (values 2^-52 ... 1, so
//!   R <= sqrt(104 ln 2) = 8.49; the law of R is exact up to the 2^-52 steps of U,
//!   and P(|Z| > 8.49) = 2e-17 is all that the cap removes);
//! - Theta = (pi / 2) (q + g) from a second word: the quadrant q from its top two
//!   bits, g uniform on [-1/2, 1/2) from the next 52 (the four quadrants' centred
//!   quarter-turns tile the circle once).
//!
//! Accuracy, all in f64 with only correctly rounded operations (+, x, fma, /,
//! sqrt) and bit manipulation, so the AVX2 and the portable builds give the same
//! bits (tests compare with the standard library's `ln`, `sin`, `cos`):
//! - ln U: U = 2^e m with m in [sqrt(1/2), sqrt(2)), s = (m - 1) / (m + 1),
//!   ln m = 2 atanh s summed to s^21 (truncation below 3e-19 of ln m), ln 2 split
//!   in two so e ln 2 is exact: within 2 ulp of the correctly rounded value;
//! - sin(pi g / 2) and cos(pi g / 2) for |g| <= 1/2: their Taylor series to
//!   degree 17 and 16 (truncation below 1e-19 and 3e-18): within 2 ulp.
//!
//! Each particle consumes its words in pairs, two deviates per pair, in a fixed
//! order whatever the dynamics, thread or shard: its k-th deviate is a function of
//! (seed, particle, k) only. An odd number of deviates leaves the second of the
//! last pair as a spare, used first by the next call ([`Normals::fill`]).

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
/// (-1)^k (pi/2)^(2k+1) / (2k+1)!, k = 0..8: sin(pi g / 2) = g S(g^2).
const SIN: [f64; 9] = [
    std::f64::consts::FRAC_PI_2,
    -0.645_964_097_506_246_3,
    0.079_692_626_246_167_05,
    -0.004_681_754_135_318_688,
    0.000_160_441_184_787_359_83,
    -3.598_843_235_212_085e-6,
    5.692_172_921_967_927e-8,
    -6.688_035_109_811_468e-10,
    6.066_935_731_106_195_5e-12,
];
/// (-1)^k (pi/2)^(2k) / (2k)!, k = 0..8: cos(pi g / 2) = C(g^2).
const COS: [f64; 9] = [
    1.0,
    -1.233_700_550_136_169_7,
    0.253_669_507_901_048_03,
    -0.020_863_480_763_352_96,
    0.000_919_260_274_839_426_6,
    -2.520_204_237_306_060_7e-5,
    4.710_874_778_818_172e-7,
    -6.386_603_083_791_852e-9,
    6.565_963_114_979_473e-11,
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

/// (sin(pi g / 2), cos(pi g / 2)) for |g| <= 1/2.
#[inline(always)]
pub fn sin_cos_quarter(g: f64) -> (f64, f64) {
    let g2 = g * g;
    (g * poly(&SIN, g2), poly(&COS, g2))
}

/// Two independent standard normal deviates from two uniform 64-bit words.
#[inline(always)]
pub fn box_muller(a: u64, b: u64) -> (f64, f64) {
    // U = 2 - [1, 2) in steps of 2^-52: (0, 1], exact.
    let u = 2.0 - f64::from_bits((a >> 12) | ONE_BITS);
    let r = (-2.0 * ln_unit(u)).sqrt();
    let g = f64::from_bits(((b >> 10) & MANTISSA) | ONE_BITS) - 1.5;
    let (s, c) = sin_cos_quarter(g);
    // Rotate (s, c) by q quarter-turns: sin(q pi/2 + phi), cos(q pi/2 + phi) are
    // (s, c), (c, -s), (-s, -c), (-c, s) for q = 0..3.
    let q = b >> 62;
    let (x, y) = if q & 1 == 0 { (s, c) } else { (c, s) };
    let sign_sin = (q >> 1) << 63;
    let sign_cos = ((q ^ (q >> 1)) & 1) << 63;
    (
        f64::from_bits((r * x).to_bits() ^ sign_sin),
        f64::from_bits((r * y).to_bits() ^ sign_cos),
    )
}

/// Standard normal deviates of [`LANES`] particles, one per lane per row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normals {
    streams: Streams,
    /// The second deviates of the last pair, when a call used only the first.
    spare: [f64; LANES],
    has_spare: bool,
}

impl Normals {
    /// The deviates of particles `first`, `first + 1`, ... of a run seeded `seed`.
    pub fn new(seed: u64, first: u64) -> Self {
        Normals {
            streams: Streams::new(seed, first),
            spare: [0.0; LANES],
            has_spare: false,
        }
    }

    /// Two rows of fresh deviates (one Box–Muller pair per lane).
    pub fn pair(&mut self) -> ([f64; LANES], [f64; LANES]) {
        let mut rows = [[0.0; LANES]; 2];
        self.fill(&mut rows);
        (rows[0], rows[1])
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

    /// [`Normals::fill`] in the portable build (software fma where the CPU has
    /// none: slow, for comparisons).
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

    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // one line per lane vectorizes
    fn pair_with<const AVX2: bool>(&mut self) -> ([f64; LANES], [f64; LANES]) {
        let (a, b) = (self.words::<AVX2>(), self.words::<AVX2>());
        let mut z1 = [0.0; LANES];
        let mut z2 = [0.0; LANES];
        for l in 0..LANES {
            (z1[l], z2[l]) = box_muller(a[l], b[l]);
        }
        (z1, z2)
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

    /// [`Normals::fill`] in one build, for callers that are themselves compiled
    /// for AVX2 (`AVX2 = true` only there: it uses AVX2 instructions unchecked).
    #[inline(always)]
    pub(crate) fn fill_with<const AVX2: bool>(&mut self, rows: &mut [[f64; LANES]]) {
        let rest = match rows.split_first_mut() {
            Some((first, tail)) if self.has_spare => {
                *first = self.spare;
                self.has_spare = false;
                tail
            }
            _ => rows,
        };
        let mut pairs = rest.chunks_exact_mut(2);
        for p in &mut pairs {
            (p[0], p[1]) = self.pair_with::<AVX2>();
        }
        if let [last] = pairs.into_remainder() {
            (*last, self.spare) = self.pair_with::<AVX2>();
            self.has_spare = true;
        }
    }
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
    fn sin_and_cos_are_within_two_ulp_of_the_standard_library() {
        // std's sin and cos at phi = fl(pi g / 2), corrected to first order for the
        // rounding of phi (delta = pi g / 2 - phi from an fma and the low part of
        // pi / 2), so the reference is within an ulp of the true values.
        const FRAC_PI_2_LO: f64 = 6.123_233_995_736_766e-17;
        let (mut ws, mut wc) = (0.0f64, 0.0f64);
        for i in -50_000i64..=50_000 {
            let g = i as f64 / 100_000.0;
            let (s, c) = sin_cos_quarter(g);
            let phi = std::f64::consts::FRAC_PI_2 * g;
            let delta = std::f64::consts::FRAC_PI_2.mul_add(g, -phi) + FRAC_PI_2_LO * g;
            if g != 0.0 {
                ws = ws.max(ulps(s, phi.sin() + phi.cos() * delta));
            }
            wc = wc.max(ulps(c, phi.cos() - phi.sin() * delta));
        }
        assert_eq!(sin_cos_quarter(0.0), (0.0, 1.0));
        assert!(ws <= 2.0 && wc <= 2.0, "sin {ws} ulp, cos {wc} ulp");
        eprintln!("sin: worst {ws:.2} ulp, cos: worst {wc:.2} ulp");
    }

    #[test]
    fn box_muller_rotates_to_the_right_quadrant() {
        // Against the textbook formula with std's functions: R = sqrt(-2 ln U),
        // angle (pi/2)(q + g), for words covering all quadrants and both ends of U.
        let mut x = 12345u64;
        for _ in 0..20_000 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let a = x;
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let b = x;
            let (z1, z2) = box_muller(a, b);
            let u = 2.0 - f64::from_bits((a >> 12) | ONE_BITS);
            let g = f64::from_bits(((b >> 10) & MANTISSA) | ONE_BITS) - 1.5;
            let theta = std::f64::consts::FRAC_PI_2 * ((b >> 62) as f64 + g);
            let r = (-2.0 * u.ln()).sqrt();
            assert!((z1 - r * theta.sin()).abs() < 1e-14 * (1.0 + r), "{a} {b}");
            assert!((z2 - r * theta.cos()).abs() < 1e-14 * (1.0 + r), "{a} {b}");
        }
        // The extremes of U: the largest radius and zero.
        let (z1, z2) = box_muller(u64::MAX, 0);
        assert!((z1.hypot(z2) - (104.0 * std::f64::consts::LN_2).sqrt()).abs() < 1e-14);
        let (z1, z2) = box_muller(0, 1 << 62);
        assert_eq!(z1.hypot(z2), 0.0);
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
    fn both_builds_draw_the_same_deviates() {
        let mut a = Normals::new(11, 0);
        let mut b = a;
        for _ in 0..2000 {
            let (mut x, mut y) = ([[0.0; LANES]; 3], [[0.0; LANES]; 3]);
            a.fill(&mut x);
            b.fill_portable(&mut y);
            assert_eq!(x, y);
        }
    }

    #[test]
    fn fill_serves_each_lane_its_deviates_in_order_across_calls() {
        // Rows requested 3 at a time (the kicks), 1 at a time and 6 at a time must
        // all be the one sequence of pairs: z1, z2 of pair 1, z1, z2 of pair 2, ...
        let mut pairs = Normals::new(3, 40);
        let mut want = Vec::new();
        for _ in 0..12 {
            let (a, b) = pairs.pair();
            want.push(a);
            want.push(b);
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
