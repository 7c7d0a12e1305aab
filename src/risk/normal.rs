//! The standard normal distribution (the cdf of the paper's (14)): density, upper tail Q(z) = Phi(-z)
//! through `erfc` (never 1 - Phi, which loses every digit past z ≈ 8), its logarithm
//! valid far beyond the underflow of Q (z > 37.5), and the quantile function.
//!
//! Accuracy: `libm::erfc` is accurate to a few ulp over its whole range, so
//! `upper_tail` is accurate to ~1e-15 relative down to its underflow near z = 38.
//! `ln_upper_tail` switches to the asymptotic (Laplace) series for z > 30, where the
//! truncation error after ten terms is below 1e-16 relative.

use std::f64::consts::{FRAC_1_SQRT_2, PI};

/// ln sqrt(2 pi).
pub const LN_SQRT_2PI: f64 = 0.918_938_533_204_672_8;

/// Density phi(z).
#[inline]
pub fn pdf(z: f64) -> f64 {
    (-0.5 * z * z).exp() / (2.0 * PI).sqrt()
}

/// Upper tail Q(z) = P\[Z > z\] = Phi(-z) = erfc(z / sqrt 2) / 2.
#[inline]
pub fn upper_tail(z: f64) -> f64 {
    0.5 * libm::erfc(z * FRAC_1_SQRT_2)
}

/// Distribution function Phi(z) = Q(-z).
#[inline]
pub fn cdf(z: f64) -> f64 {
    upper_tail(-z)
}

/// ln Q(z), finite for every finite z (Q underflows past z ≈ 38; its log does not).
pub fn ln_upper_tail(z: f64) -> f64 {
    if z < 30.0 {
        let q = upper_tail(z);
        if z < -5.0 {
            // Q close to 1: ln(1 - Phi(z)) with Phi(z) tiny.
            (-cdf(z)).ln_1p()
        } else {
            q.ln()
        }
    } else {
        // Q(z) = phi(z)/z * sum_k (-1)^k (2k-1)!! / z^{2k}; at z >= 30 ten terms
        // leave an error below 19!!/30^20 ≈ 2e-22 relative.
        let z2 = z * z;
        let mut term = 1.0;
        let mut sum = 1.0;
        for k in 1..=10 {
            term *= -((2 * k - 1) as f64) / z2;
            sum += term;
        }
        -0.5 * z2 - z.ln() - LN_SQRT_2PI + sum.ln()
    }
}

/// Quantile: the z with Q(z) = p, for p in (0, 1). Acklam's rational approximation
/// (relative error 1.15e-9) refined by two Halley steps on Q itself, which brings it
/// to ~1e-15 over the whole range.
pub fn upper_quantile(p: f64) -> f64 {
    debug_assert!(p > 0.0 && p < 1.0);
    // Acklam works with the lower probability; Q(z) = p  <=>  Phi(-z) = p.
    let z0 = -acklam(p);
    let mut z = z0;
    for _ in 0..2 {
        // f(z) = Q(z) - p, f' = -phi(z), f'' = z phi(z). Work relative to p.
        let q = upper_tail(z);
        let d = pdf(z);
        if d <= 0.0 || !d.is_finite() {
            break;
        }
        let e = (q - p) / d; // Newton step is +e (since f' = -phi)
        z += e / (1.0 - 0.5 * z * e);
    }
    z
}

/// Mills' ratio Q(z) / phi(z) for z >= 0, without forming either factor where they
/// underflow (z >= 30: the asymptotic series of [`ln_upper_tail`]).
pub fn mills_ratio(z: f64) -> f64 {
    if z < 30.0 {
        upper_tail(z) / pdf(z)
    } else {
        let z2 = z * z;
        let mut term = 1.0;
        let mut sum = 1.0;
        for k in 1..=10 {
            term *= -((2 * k - 1) as f64) / z2;
            sum += term;
        }
        sum / z
    }
}

/// The z with ln Q(z) = `ln_p`, for ln p < 0: the quantile of probabilities far below
/// the smallest f64 (a robust constraint's adjusted level can be e^-1000). Where p is
/// representable this is [`upper_quantile`]; below, Newton's method on ln Q, whose
/// slope -phi(z)/Q(z) is computed in logs, from the asymptote z^2 = -2 ln p - ln(-4 pi
/// ln p); five steps reach full precision.
pub fn upper_quantile_ln(ln_p: f64) -> f64 {
    debug_assert!(ln_p < 0.0);
    if ln_p > -690.0 {
        return upper_quantile(ln_p.exp());
    }
    let mut z = (-2.0 * ln_p - (-4.0 * PI * ln_p).ln()).sqrt();
    for _ in 0..8 {
        let lq = ln_upper_tail(z);
        let slope = -(-0.5 * z * z - LN_SQRT_2PI - lq).exp();
        let step = (lq - ln_p) / slope;
        z -= step;
        if step.abs() <= 1e-16 * z {
            break;
        }
    }
    z
}

/// Acklam's approximation of Phi^{-1}(p).
fn acklam(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let pl = 0.02425;
    if p < pl {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - pl {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        let q = (-2.0 * (1.0 - p).ln()).sqrt();
        -(((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Asymptotic series of Q(z) with `terms` corrections (independent of erfc).
    fn series(z: f64, terms: usize) -> f64 {
        let z2 = z * z;
        let (mut t, mut s) = (1.0, 1.0);
        for k in 1..=terms {
            t *= -((2 * k - 1) as f64) / z2;
            s += t;
        }
        pdf(z) / z * s
    }

    #[test]
    fn tail_matches_asymptotic_series_out_to_37() {
        // For z >= 10 the series truncated at 12 terms errs by < 23!!/10^24 ≈ 3e-13.
        let mut z = 10.0;
        while z <= 37.0 {
            let q = upper_tail(z);
            let s = series(z, 12);
            assert!(q > 0.0, "Q({z}) underflowed");
            assert!(
                ((q - s) / s).abs() < 1e-12,
                "z={z}: erfc {q:e} vs series {s:e}"
            );
            z += 0.5;
        }
    }

    #[test]
    fn tail_known_values_and_symmetry() {
        // Q(1.959963984540054) = 0.025, Q(0) = 1/2, Q(-z) = 1 - Q(z).
        assert!((upper_tail(1.959_963_984_540_054) - 0.025).abs() < 1e-15);
        assert_eq!(upper_tail(0.0), 0.5);
        for z in [0.3, 1.0, 2.5, 4.0] {
            assert!((upper_tail(-z) + upper_tail(z) - 1.0).abs() < 1e-15);
        }
    }

    #[test]
    fn log_tail_is_continuous_and_matches_beyond_underflow() {
        // Both branches agree where both are valid (Q itself representable, z >= 30).
        for z in [30.0, 31.0, 35.0] {
            let a = upper_tail(z).ln();
            let b = ln_upper_tail(z);
            assert!(((a - b) / a).abs() < 1e-14, "z={z}: {a} vs {b}");
        }
        // Where Q underflows, compare with five terms of the series in log form
        // (at z >= 40 the next term is below 1e-13 of the sum).
        for z in [40.0, 100.0, 1e3, 1e5] {
            let z2: f64 = z * z;
            let want = -0.5 * z2 - z.ln() - LN_SQRT_2PI
                + (1.0 - 1.0 / z2 + 3.0 / (z2 * z2) - 15.0 / (z2 * z2 * z2)
                    + 105.0 / (z2 * z2 * z2 * z2))
                    .ln();
            let got = ln_upper_tail(z);
            assert!(
                ((got - want) / want).abs() < 1e-14,
                "z={z}: {got} vs {want}"
            );
        }
        // Lower side: ln Q(-10) = ln(1 - Q(10)).
        assert!((ln_upper_tail(-10.0) - (-upper_tail(10.0))).abs() < 1e-30);
    }

    #[test]
    fn mills_ratio_is_continuous_and_tends_to_one_over_z() {
        // Across the switch the two forms agree to the accuracy of erfc there (the
        // libm crate's erfc(21.2) is good to a few 1e-11 relative; the series, ten
        // terms at z = 30, to 1e-20).
        let (a, b) = (mills_ratio(30.0 - 1e-9), mills_ratio(30.0));
        assert!(((a - b) / b).abs() < 1e-10, "{a} {b}");
        for z in [1e3, 1e8, 1e15] {
            assert!((mills_ratio(z) * z - 1.0).abs() < 2.0 / (z * z));
        }
        assert!((mills_ratio(0.0) - 0.5 * (2.0 * PI).sqrt()).abs() < 1e-15);
    }

    #[test]
    fn log_quantile_inverts_the_log_tail_beyond_underflow() {
        for ln_p in [
            -1e-3, -0.7, -5.0, -100.0, -689.0, -691.0, -750.0, -1e4, -1e6,
        ] {
            let z = upper_quantile_ln(ln_p);
            let back = ln_upper_tail(z);
            assert!(
                ((back - ln_p) / ln_p).abs() < 1e-13,
                "ln p={ln_p}: z={z} ln Q(z)={back}"
            );
        }
        // Continuous across the switch to Newton's method.
        let (a, b) = (
            upper_quantile_ln(-689.999_999),
            upper_quantile_ln(-690.000_001),
        );
        assert!(b > a && b - a < 1e-6, "{a} {b}");
    }

    #[test]
    fn quantile_inverts_tail() {
        for p in [
            1e-300,
            1e-100,
            1e-12,
            1e-3,
            0.025,
            0.3,
            0.5,
            0.7,
            0.99,
            1.0 - 1e-9,
        ] {
            let z = upper_quantile(p);
            let back = upper_tail(z);
            assert!(
                ((back - p) / p).abs() < 1e-12,
                "p={p:e}: z={z} Q(z)={back:e}"
            );
        }
    }
}
