//! Special functions the sampling statistics need: digamma psi(x) and trigamma
//! psi'(x) for x > 0 (recurrence up to x >= 10, then the asymptotic series, whose
//! truncation error there is below 1e-15), and ln Gamma (from `libm`).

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
}
