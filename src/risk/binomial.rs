//! The empirical violation fraction of the particles and its binomial confidence
//! interval.
//!
//! Wilson score interval: the set of p for which |k/n - p| <= z sqrt(p(1-p)/n), with
//! z the two-sided normal quantile at the stated confidence. Chosen over the Wald
//! interval because it stays inside [0, 1] and has near-nominal coverage for the tiny
//! fractions a collision risk produces (k = 0 gives [0, z^2/(n + z^2)], not [0, 0]).
//! Clopper-Pearson would be exact-conservative but needs the inverse beta function.

use super::normal;
use crate::error::{Error, Result};

/// Wilson interval [low, high] for k successes in n trials at confidence 1 - alpha.
pub fn wilson_interval(k: u64, n: u64, alpha: f64) -> Result<[f64; 2]> {
    if n == 0 || k > n {
        return Err(Error::input(
            "binomial interval",
            format!("need 0 <= k <= n and n > 0, got k = {k}, n = {n}"),
        ));
    }
    if !(alpha > 0.0 && alpha < 1.0) {
        return Err(Error::input(
            "binomial interval",
            format!("alpha = {alpha} must be in (0, 1)"),
        ));
    }
    let z = normal::upper_quantile(0.5 * alpha);
    let nf = n as f64;
    let p = k as f64 / nf;
    let z2 = z * z;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = z * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt() / denom;
    let lo = if k == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if k == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    Ok([lo, hi])
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn wilson_closed_form_value() {
        // k = 10, n = 100, 95%: the textbook interval [0.0552, 0.1744].
        let [lo, hi] = wilson_interval(10, 100, 0.05).unwrap();
        assert!(
            (lo - 0.05523).abs() < 5e-5 && (hi - 0.17437).abs() < 5e-5,
            "{lo} {hi}"
        );
        let [lo, hi] = wilson_interval(0, 4000, 1e-3).unwrap();
        let z2 = normal::upper_quantile(5e-4).powi(2);
        assert_eq!(lo, 0.0);
        assert!((hi - z2 / (4000.0 + z2)).abs() < 1e-15);
        assert!(wilson_interval(5, 0, 0.05).is_err() && wilson_interval(5, 4, 0.05).is_err());
    }

    #[test]
    fn coverage_is_close_to_nominal() {
        // 4000 seeded binomial experiments at p = 0.02, n = 1000, 95%: coverage within
        // 4 binomial standard errors of 0.95 (Wilson is known to be within ~1% here).
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let (p, n, reps) = (0.02, 1000u64, 4000);
        let mut covered = 0;
        for _ in 0..reps {
            let k = (0..n).filter(|_| rng.random::<f64>() < p).count() as u64;
            let [lo, hi] = wilson_interval(k, n, 0.05).unwrap();
            if lo <= p && p <= hi {
                covered += 1;
            }
        }
        let c = covered as f64 / reps as f64;
        let se = (0.95 * 0.05 / reps as f64).sqrt();
        assert!((c - 0.95).abs() < 4.0 * se + 0.01, "coverage {c}");
    }
}
