//! Special functions the sampling statistics need: digamma psi(x) and trigamma
//! psi'(x) for x > 0 (recurrence up to x >= 10, then the asymptotic series, whose
//! truncation error there is below 1e-15), ln Gamma (from `libm`), and Student's t
//! distribution for integer degrees of freedom (its tail in closed form,
//! Abramowitz & Stegun 26.7.3 and 26.7.4, and the quantile by bisection on it).

/// ln Gamma(x) for x > 0.
#[inline]
pub fn ln_gamma(x: f64) -> f64 {
    libm::lgamma(x)
}

/// Digamma psi(x) = d ln Gamma / dx, x > 0.
pub fn digamma(mut x: f64) -> f64 {
    let mut acc = 0.0;
    while x < 10.0 {
        acc -= 1.0 / x;
        x += 1.0;
    }
    let r = 1.0 / (x * x);
    acc + x.ln()
        - 0.5 / x
        - r * (1.0 / 12.0
            - r * (1.0 / 120.0
                - r * (1.0 / 252.0 - r * (1.0 / 240.0 - r * (1.0 / 132.0 - r * 691.0 / 32760.0)))))
}

/// Trigamma psi'(x), x > 0.
pub fn trigamma(mut x: f64) -> f64 {
    let mut acc = 0.0;
    while x < 10.0 {
        acc += 1.0 / (x * x);
        x += 1.0;
    }
    let r = 1.0 / (x * x);
    acc + 1.0 / x
        + r / 2.0
        + r / x
            * (1.0 / 6.0
                - r * (1.0 / 30.0
                    - r * (1.0 / 42.0 - r * (1.0 / 30.0 - r * (5.0 / 66.0 - r * 691.0 / 2730.0)))))
}

/// P\[T > t\] for Student's t with `nu` >= 1 degrees of freedom.
///
/// With theta = atan(t / sqrt nu), A = P[|T| < |t|] is, for odd nu,
/// 2/pi (theta + sin theta (cos theta + 2/3 cos^3 theta + ... + (2 4 ... (nu-3)) /
/// (3 5 ... (nu-2)) cos^(nu-2) theta)), and for even nu sin theta (1 + 1/2 cos^2 theta
/// + ... + (1 3 ... (nu-3)) / (2 4 ... (nu-2)) cos^(nu-2) theta).
pub fn student_t_upper_tail(t: f64, nu: u32) -> f64 {
    let nu = nu.max(1);
    let theta = (t.abs() / f64::from(nu).sqrt()).atan();
    let (s, c) = theta.sin_cos();
    let c2 = c * c;
    let a = if nu % 2 == 1 {
        let mut term = c;
        let mut sum = if nu > 1 { c } else { 0.0 };
        let mut j = 3;
        while j < nu {
            term *= c2 * f64::from(j - 1) / f64::from(j);
            sum += term;
            j += 2;
        }
        2.0 / std::f64::consts::PI * (theta + s * sum)
    } else {
        let mut term = 1.0;
        let mut sum = 1.0;
        let mut j = 2;
        while j < nu {
            term *= c2 * f64::from(j - 1) / f64::from(j);
            sum += term;
            j += 2;
        }
        s * sum
    };
    let upper = 0.5 * (1.0 - a).max(0.0);
    if t >= 0.0 {
        upper
    } else {
        1.0 - upper
    }
}

/// The t with P\[T > t\] = p for Student's t with `nu` degrees of freedom,
/// p in (0, 1/2]; bisection on the closed-form tail to 1e-12 relative.
pub fn student_t_upper_quantile(p: f64, nu: u32) -> crate::error::Result<f64> {
    if !(p > 0.0 && p <= 0.5) || nu == 0 {
        return Err(crate::error::Error::input(
            "Student t quantile",
            format!("probability {p} must be in (0, 0.5] and degrees of freedom {nu} >= 1"),
        ));
    }
    let (mut lo, mut hi) = (0.0, 1.0);
    while student_t_upper_tail(hi, nu) > p {
        lo = hi;
        hi *= 2.0;
        if hi > 1e300 {
            return Ok(f64::INFINITY);
        }
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if student_t_upper_tail(mid, nu) > p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-12 * hi {
            break;
        }
    }
    Ok(0.5 * (lo + hi))
}

#[cfg(test)]
mod tests {
    use super::*;
    const EULER_GAMMA: f64 = 0.577_215_664_901_532_9;

    #[test]
    fn known_values() {
        use std::f64::consts::PI;
        assert!((digamma(1.0) + EULER_GAMMA).abs() < 1e-14);
        assert!((digamma(0.5) + EULER_GAMMA + 2.0 * 2f64.ln()).abs() < 1e-14);
        assert!((trigamma(1.0) - PI * PI / 6.0).abs() < 1e-14);
        assert!((trigamma(0.5) - PI * PI / 2.0).abs() < 1e-13);
    }

    #[test]
    fn derivatives_of_ln_gamma_by_finite_differences() {
        for x in [0.7, 1.3, 2.5, 5.9, 6.1, 17.0, 1999.5] {
            let h = 1e-4 * x;
            let d1 = (ln_gamma(x + h) - ln_gamma(x - h)) / (2.0 * h);
            let d2 = (digamma(x + h) - digamma(x - h)) / (2.0 * h);
            assert!(
                (d1 - digamma(x)).abs() < 1e-8 * digamma(x).abs().max(1.0),
                "psi({x})"
            );
            assert!((d2 - trigamma(x)).abs() < 1e-7 * trigamma(x), "psi'({x})");
        }
    }

    #[test]
    fn student_t_against_closed_forms_and_tables() {
        // nu = 1 (Cauchy): P[T > t] = 1/2 - atan(t)/pi; nu = 2: (1 - t/sqrt(t^2+2))/2.
        for t in [-3.0, -0.5, 0.0, 0.3, 1.0, 7.0, 300.0] {
            let c = 0.5 - f64::atan(t) / std::f64::consts::PI;
            assert!((student_t_upper_tail(t, 1) - c).abs() < 1e-15, "t={t}");
            let two = 0.5 * (1.0 - t / (t * t + 2.0).sqrt());
            assert!((student_t_upper_tail(t, 2) - two).abs() < 1e-15, "t={t}");
        }
        // Quantiles from the standard tables (Fisher & Yates): t_7 at 0.975 and 0.995,
        // t_15 at 0.9995, t_30 at 0.95.
        for (p, nu, want) in [
            (0.025, 7, 2.364_624_251_6),
            (0.005, 7, 3.499_483_297_3),
            (0.0005, 15, 4.072_765_195_5),
            (0.05, 30, 1.697_260_887_1),
        ] {
            let q = student_t_upper_quantile(p, nu).unwrap();
            assert!((q - want).abs() < 1e-8, "nu={nu} p={p}: {q} vs {want}");
        }
        // Large nu tends to the normal.
        let z = crate::risk::normal::upper_quantile(1e-3);
        let q = student_t_upper_quantile(1e-3, 20_001).unwrap();
        assert!((q - z).abs() < 1e-3 && q > z, "{q} vs {z}");
        // The tail is a distribution: monotone, P[T > 0] = 1/2, symmetric.
        for nu in 1..12 {
            assert!((student_t_upper_tail(0.0, nu) - 0.5).abs() < 1e-15);
            let (a, b) = (
                student_t_upper_tail(1.3, nu),
                student_t_upper_tail(-1.3, nu),
            );
            assert!((a + b - 1.0).abs() < 1e-14 && student_t_upper_tail(1.4, nu) < a);
        }
        assert!(student_t_upper_quantile(0.7, 3).is_err());
        assert!(student_t_upper_quantile(0.1, 0).is_err());
    }
}
