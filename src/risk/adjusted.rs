//! The adjusted nominal level of a relative-entropy-robust chance constraint (the
//! bound itself is the paper's (11)).
//!
//! For a law within relative entropy R of the reference, under which the violation
//! probability is eps, the worst case is
//!
//! ```text
//! q*(eps, R) = max { q in [eps, 1] : kl(q || eps) <= R },
//! kl(q || p) = q ln(q/p) + (1 - q) ln((1 - q)/(1 - p))   (Bernoulli relative entropy),
//! ```
//!
//! and q* equals the robust bound inf_lambda B(lambda) of [`crate::risk::robust`] (the
//! Donsker–Varadhan dual of the same problem; the tests check it numerically). So a
//! robust requirement q*(eps, R) <= delta is exactly eps <= eps_max(R, delta), the root
//! in (0, delta] of kl(delta || eps) = R: a nominal level adjusted for the ambiguity.
//!
//! eps_max falls like e^(-R/delta) (delta = 0.01, R = 1 gives 1.4e-46), so everything
//! here works with ln eps: a root finder with an absolute tolerance on eps would stop
//! far from the root.
//!
//! kl(q || p) for q close to p is the sum of two Bregman terms, p g(q/p - 1) +
//! (1 - p) g((p - q)/(1 - p)) with g(u) = (1 + u) ln(1 + u) - u >= 0, each summed by its
//! series where u is small: the plain formula cancels its first-order terms.

use crate::error::{Error, Result};

/// g(u) = (1 + u) ln(1 + u) - u for u >= -1, accurate to a few ulp for small |u|.
fn bregman(u: f64) -> f64 {
    if u.abs() < 1e-2 {
        // sum_{n>=2} (-1)^n u^n / (n (n - 1)); ten terms leave < 1e-20 u^2.
        let mut term = u * u;
        let mut sum = 0.0;
        for n in 2..12 {
            sum += term / (n * (n - 1)) as f64;
            term *= -u;
        }
        sum
    } else if u <= -1.0 {
        1.0
    } else {
        (1.0 + u) * u.ln_1p() - u
    }
}

/// kl(q || p) from p and its logarithm (both: a log round trip would cost p about
/// |ln p| ulp, which the near-diagonal value cannot afford).
fn kl_core(q: f64, p: f64, ln_p: f64) -> f64 {
    if p > 0.0 && (q - p).abs() <= 0.5 * p && p < 1.0 {
        // q - p is exact here (Sterbenz); q / p - 1 would not be.
        p * bregman((q - p) / p) + (1.0 - p) * bregman((p - q) / (1.0 - p))
    } else {
        let first = if q > 0.0 { q * (q.ln() - ln_p) } else { 0.0 };
        let second = if q < 1.0 {
            (1.0 - q) * ((-q).ln_1p() - (-p).ln_1p())
        } else {
            0.0
        };
        (first + second).max(0.0)
    }
}

/// kl(q || p) with p given by its logarithm (p may underflow), q in [0, 1].
pub fn kl_bernoulli_ln(q: f64, ln_p: f64) -> f64 {
    kl_core(q, ln_p.exp(), ln_p)
}

/// kl(q || p) for probabilities q, p.
pub fn kl_bernoulli(q: f64, p: f64) -> f64 {
    kl_core(q, p, p.ln())
}

fn check_radius(r: f64) -> Result<()> {
    if r.is_finite() && r >= 0.0 {
        Ok(())
    } else {
        Err(Error::input(
            "relative-entropy radius R",
            format!("{r} must be finite and >= 0"),
        ))
    }
}

/// Bisection of an increasing function on [lo, hi] (f(lo) <= 0 <= f(hi)) until the
/// interval stops shrinking.
fn bisect(mut lo: f64, mut hi: f64, f: impl Fn(f64) -> f64) -> f64 {
    for _ in 0..400 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The worst-case violation probability q*(eps, R) over the relative-entropy ball, from
/// ln eps (see the module docs). 1 when R >= ln(1/eps); eps when R = 0.
pub fn worst_case_ln(ln_eps: f64, r: f64) -> Result<f64> {
    if ln_eps.is_nan() || ln_eps > 0.0 {
        return Err(Error::input(
            "ln eps",
            format!("{ln_eps} is not the log of a probability"),
        ));
    }
    check_radius(r)?;
    if ln_eps == f64::NEG_INFINITY {
        return Ok(0.0);
    }
    if r == 0.0 {
        return Ok(ln_eps.exp());
    }
    if r >= -ln_eps {
        return Ok(1.0);
    }
    // kl(q || eps) rises from 0 at q = eps to ln(1/eps) at q = 1: bisect in ln q.
    let x = bisect(ln_eps, 0.0, |x| kl_bernoulli_ln(x.exp(), ln_eps) - r);
    Ok(x.exp())
}

/// ln eps_max(R, delta): the root in (-inf, ln delta] of kl(delta || e^l) = R, i.e.
/// the largest nominal risk whose worst case over the ball of radius R is delta.
pub fn ln_eps_max(r: f64, delta: f64) -> Result<f64> {
    check_radius(r)?;
    if !(delta.is_finite() && delta > 0.0 && delta < 1.0) {
        return Err(Error::input(
            "tolerance delta",
            format!("{delta} must be in (0, 1)"),
        ));
    }
    let ln_delta = delta.ln();
    if r == 0.0 {
        return Ok(ln_delta);
    }
    // kl(delta || e^l) >= delta (ln delta - l) + (1 - delta) ln(1 - delta), so the
    // root lies above the l where that lower bound equals R.
    let h = delta * ln_delta + (1.0 - delta) * (-delta).ln_1p();
    let lo = ((h - r) / delta).min(ln_delta);
    // kl(delta || e^l) - R decreases in l: bisect its negative.
    Ok(bisect(lo, ln_delta, |l| r - kl_bernoulli_ln(delta, l)))
}

/// d ln eps_max / dR at the root ln eps_max: -(1 - eps)/(delta - eps) (implicit
/// differentiation of kl(delta || eps) = R in ln eps).
pub fn ln_eps_max_slope(ln_eps_max: f64, delta: f64) -> f64 {
    let eps = ln_eps_max.exp();
    -(1.0 - eps) / (delta - eps)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::risk::robust::robust_bound_ln;

    #[test]
    fn kl_matches_its_definition_and_its_quadratic_limit() {
        for (q, p) in [
            (0.3f64, 0.1f64),
            (0.01, 0.5),
            (0.9, 0.2),
            (1.0, 0.25),
            (0.0, 0.25),
        ] {
            let direct: f64 = {
                let a = if q > 0.0 { q * (q / p).ln() } else { 0.0 };
                let b = if q < 1.0 {
                    (1.0 - q) * ((1.0 - q) / (1.0 - p)).ln()
                } else {
                    0.0
                };
                a + b
            };
            let got = kl_bernoulli(q, p);
            assert!(
                (got - direct).abs() < 1e-15,
                "kl({q}||{p}) {got} vs {direct}"
            );
        }
        // Near q = p: kl = t^2/(2 p (1-p)) - t^3 (1 - 2p)/(6 p^2 (1-p)^2) + O(t^4).
        for p in [1e-200f64, 1e-9, 0.01, 0.4] {
            for rel in [1e-9, 1e-6, 1e-3] {
                let q = p + rel * p;
                // The represented difference (exact by Sterbenz's lemma).
                let (t, rel) = (q - p, (q - p) / p);
                // In units of p (p^2 underflows at p = 1e-200).
                let want = p * rel * rel / (2.0 * (1.0 - p))
                    - p * rel.powi(3) * (1.0 - 2.0 * p) / (6.0 * (1.0 - p).powi(2));
                let got = kl_bernoulli(q, p);
                // The next term of the expansion is O(rel^2) relative.
                assert!(
                    ((got - want) / want).abs() < 10.0 * rel * rel + 1e-11,
                    "p={p:e} t={t:e}: {got:e} vs {want:e}"
                );
            }
        }
        // With p far below f64: ln p = -1e5.
        let got = kl_bernoulli_ln(0.01, -1e5);
        let want = 0.01 * (0.01f64.ln() + 1e5) + 0.99 * 0.99f64.ln();
        assert!(((got - want) / want).abs() < 1e-14);
    }

    #[test]
    fn worst_case_equals_the_robust_bound() {
        // q*(eps, R) = inf_lambda B(lambda) (Donsker–Varadhan duality), over eps in
        // [1e-300, 1) and R in [0, 1e3], both computed independently.
        let mut checked = 0;
        let mut worst: f64 = 0.0;
        for i in 0..=40 {
            let ln_eps = -690.0 * (i as f64 / 40.0).powi(2) - 1e-3;
            for j in 0..=40 {
                let r = if j == 0 {
                    0.0
                } else {
                    10f64.powf(-12.0 + 15.0 * j as f64 / 40.0)
                };
                let q = worst_case_ln(ln_eps, r).unwrap();
                let b = robust_bound_ln(ln_eps, r).unwrap().bound;
                let rel = (q - b).abs() / b;
                worst = worst.max(rel);
                assert!(rel < 1e-9, "ln eps {ln_eps}, R {r}: q* {q:e} vs B {b:e}");
                checked += 1;
            }
        }
        assert_eq!(checked, 41 * 41);
        eprintln!("max relative difference q* vs B: {worst:e}");
        // Beyond f64: ln eps = -1e5.
        let q = worst_case_ln(-1e5, 1.0).unwrap();
        let b = robust_bound_ln(-1e5, 1.0).unwrap().bound;
        assert!((q - b).abs() < 1e-9 * b, "{q:e} vs {b:e}");
        // The limits: R = 0 gives eps, R >= ln(1/eps) gives 1, eps = 0 gives 0.
        assert_eq!(
            worst_case_ln(0.01f64.ln(), 0.0).unwrap(),
            0.01f64.ln().exp()
        );
        assert_eq!(worst_case_ln(-2.0, 2.0).unwrap(), 1.0);
        assert_eq!(worst_case_ln(f64::NEG_INFINITY, 1.0).unwrap(), 0.0);
        assert!(worst_case_ln(0.5, 1.0).is_err() && worst_case_ln(-1.0, -1.0).is_err());
    }

    #[test]
    fn eps_max_solves_its_equation_and_inverts_the_worst_case() {
        for delta in [0.4, 0.01, 1e-4, 1e-9] {
            for r in [1e-12, 1e-8, 1e-4, 0.01, 0.1, 1.0, 5.0, 100.0, 1e3] {
                let l = ln_eps_max(r, delta).unwrap();
                assert!(l < delta.ln());
                let kl = kl_bernoulli_ln(delta, l);
                assert!(
                    ((kl - r) / r).abs() < 1e-9,
                    "delta {delta} R {r}: kl(delta||eps_max) = {kl:e}"
                );
                // The worst case of eps_max is delta (where the ball does not reach 1).
                let q = worst_case_ln(l, r).unwrap();
                assert!(((q - delta) / delta).abs() < 1e-8, "q* {q:e} vs {delta:e}");
                let b = robust_bound_ln(l, r).unwrap().bound;
                assert!(((b - delta) / delta).abs() < 1e-8, "B {b:e} vs {delta:e}");
            }
        }
        // The orders of magnitude of robust planning at delta = 0.01.
        for (r, want) in [(1.0, 1.4e-46), (0.1, 1.7e-7), (0.01, 1.6e-3)] {
            let eps = ln_eps_max(r, 0.01).unwrap().exp();
            assert!((eps / want - 1.0).abs() < 0.05, "R {r}: eps_max {eps:e}");
        }
        assert_eq!(ln_eps_max(0.0, 0.01).unwrap(), 0.01f64.ln());
        assert!(ln_eps_max(1.0, 0.0).is_err() && ln_eps_max(f64::NAN, 0.1).is_err());
    }

    #[test]
    fn eps_max_slope_matches_finite_differences() {
        for delta in [0.2, 0.01, 1e-5] {
            for r in [1e-4, 0.05, 1.0, 30.0] {
                let l = ln_eps_max(r, delta).unwrap();
                let h = 1e-6 * r;
                let fd = (ln_eps_max(r + h, delta).unwrap() - ln_eps_max(r - h, delta).unwrap())
                    / (2.0 * h);
                let got = ln_eps_max_slope(l, delta);
                assert!(
                    ((got - fd) / fd).abs() < 1e-6,
                    "delta {delta} R {r}: slope {got} vs {fd}"
                );
            }
        }
    }
}
