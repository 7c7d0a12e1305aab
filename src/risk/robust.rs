//! The distributionally robust risk bound (the paper's (11) and, for a half-space
//! under a Gaussian reference, (14); by the Donsker–Varadhan formula (10)): for any
//! law within relative entropy R (nats) of the reference, whose violation probability
//! is eps_hat,
//!
//! ```text
//! P[violation] <= inf_{lambda > 0} B(lambda),
//! B(lambda) = ( log1p(eps_hat * expm1(lambda)) + R ) / lambda.
//! ```
//!
//! This is the paper's 1 + (ln(1 - (1 - e^-lambda)(1 - eps_hat)) + R)/lambda rewritten
//! so that nothing cancels. The minimum over lambda is also the exact worst case over
//! the KL ball, max { q : kl(q || eps_hat) <= R }.
//!
//! Everything is computed from l = ln eps_hat, so eps_hat far below the smallest f64
//! (a keep-out ball thousands of sigmas away) still gives a meaningful bound:
//! log1p(eps expm1(lambda)) = softplus(l + ln expm1(lambda)).
//!
//! Minimizer: B'(lambda) = (psi(lambda) - R)/lambda^2 with psi = lambda h' - h and
//! h(lambda) = ln(1 - eps + eps e^lambda). h is convex (h'' > 0), so psi' = lambda h''
//! is positive: psi rises monotonically from 0 (lambda -> 0) to ln(1/eps) (lambda -> inf), and
//! B is quasi-convex with a unique stationary point iff 0 < R < ln(1/eps). We bracket
//! the root of psi(lambda) = R in ln(lambda) and bisect to full precision (no
//! derivative is needed and bisection cannot diverge).
//!
//! Edge cases (where the paper's "unique minimizer" does not exist): R = 0 gives
//! eps_hat, approached as lambda -> 0 (the limit (15); lambda* reported as 0);
//! R >= ln(1/eps) gives no finite minimizer: bound 1, lambda* `None`;
//! eps_hat = 0 exactly (l = -inf) gives bound 0 approached as lambda -> inf
//! (lambda* `None`): a law absolutely continuous w.r.t. the reference cannot put
//! mass where the reference has none.

use crate::error::{Error, Result};

/// The robust bound and its minimizer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustBound {
    /// min(inf_lambda B(lambda), 1).
    pub bound: f64,
    /// The minimizing lambda; `None` when the infimum is not attained at finite lambda.
    pub lambda_star: Option<f64>,
}

/// softplus(y) = ln(1 + e^y), stable for every y.
#[inline]
fn softplus(y: f64) -> f64 {
    if y > 0.0 {
        y + (-y).exp().ln_1p()
    } else {
        y.exp().ln_1p()
    }
}

/// ln(expm1(lambda)) for lambda > 0, without overflow.
#[inline]
fn ln_expm1(lambda: f64) -> f64 {
    if lambda > 1.0 {
        lambda + (-(-lambda).exp()).ln_1p()
    } else {
        lambda.exp_m1().ln()
    }
}

/// h(lambda) = log1p(eps expm1(lambda)) from l = ln eps.
#[inline]
fn h(l: f64, lambda: f64) -> f64 {
    softplus(l + ln_expm1(lambda))
}

/// B(lambda) from l = ln eps_hat (not clamped to 1).
#[inline]
pub fn bound_at(ln_eps: f64, r: f64, lambda: f64) -> f64 {
    (h(ln_eps, lambda) + r) / lambda
}

/// psi(lambda) = lambda h'(lambda) - h(lambda), increasing from 0 to -l.
#[inline]
fn psi(l: f64, ln1m_eps: f64, lambda: f64) -> f64 {
    // h' = eps e^lambda / (1 - eps + eps e^lambda) = sigmoid(lambda + l - ln(1 - eps)).
    let y = lambda + l - ln1m_eps;
    let hp = if y > 0.0 {
        1.0 / (1.0 + (-y).exp())
    } else {
        let e = y.exp();
        e / (1.0 + e)
    };
    lambda * hp - h(l, lambda)
}

/// inf over lambda > 0 of B(lambda), clamped to 1, and its minimizer, from ln eps_hat.
pub fn robust_bound_ln(ln_eps: f64, r: f64) -> Result<RobustBound> {
    if ln_eps.is_nan() || ln_eps > 0.0 {
        return Err(Error::input(
            "ln eps_hat",
            format!("{ln_eps} is not the log of a probability"),
        ));
    }
    if !(r.is_finite() && r >= 0.0) {
        return Err(Error::input(
            "relative-entropy radius R",
            format!("{r} must be finite and >= 0"),
        ));
    }
    if ln_eps == f64::NEG_INFINITY {
        return Ok(RobustBound {
            bound: 0.0,
            lambda_star: None,
        });
    }
    if r == 0.0 {
        return Ok(RobustBound {
            bound: ln_eps.exp(),
            lambda_star: Some(0.0),
        });
    }
    if r >= -ln_eps {
        return Ok(RobustBound {
            bound: 1.0,
            lambda_star: None,
        });
    }
    let eps = ln_eps.exp();
    let ln1m = (-eps).ln_1p();
    // Bracket the root of psi = R in ln(lambda). Small lambda: psi ≈ eps(1-eps) lambda^2/2;
    // large lambda: psi ≈ -l - (1-eps) e^{-(lambda+l)} (lambda+1).
    let f = |ll: f64| psi(ln_eps, ln1m, ll.exp()) - r;
    let mut lo = 0.0_f64;
    let mut hi = 0.0_f64;
    if f(0.0) < 0.0 {
        hi = 1.0;
        while f(hi) < 0.0 && hi < 30.0 {
            lo = hi;
            hi += 1.0;
        }
        if f(hi) < 0.0 {
            // psi saturates below R within f64 resolution of -l: no usable minimizer.
            return Ok(RobustBound {
                bound: 1.0,
                lambda_star: None,
            });
        }
    } else {
        lo = -1.0;
        while f(lo) >= 0.0 {
            hi = lo;
            lo *= 2.0;
            if lo < -1500.0 {
                break;
            }
        }
    }
    // Bisection in ln(lambda) to a relative lambda width of 1e-13.
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi || hi - lo < 1e-13 {
            break;
        }
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let lambda = (0.5 * (lo + hi)).exp();
    let b = bound_at(ln_eps, r, lambda);
    // B(lambda*) >= eps always; guard rounding at the flat minimum.
    let b = b.max(eps).min(1.0);
    Ok(RobustBound {
        bound: b,
        lambda_star: Some(lambda),
    })
}

/// inf over lambda > 0 of B(lambda), clamped to 1, from eps_hat in [0, 1] and the
/// relative-entropy radius `r` >= 0 (nats; the monitor passes the KLD bound of
/// [`crate::entropy::bound`] at the node). For eps_hat below ~1e-300 use
/// [`robust_bound_ln`] with ln eps_hat.
///
/// ```
/// use klguard::risk::robust::robust_bound;
/// let (eps, r) = (1e-3, 0.5);
/// let b = robust_bound(eps, r)?;
/// // The minimum is the worst case over the KL ball: kl(bound || eps) = R.
/// let q = b.bound;
/// let kl = q * (q / eps).ln() + (1.0 - q) * ((1.0 - q) / (1.0 - eps)).ln();
/// assert!((kl - r).abs() < 1e-9, "kl = {kl}");
/// assert!(b.lambda_star.unwrap() > 0.0);
/// // No ambiguity: the nominal risk itself; too much: no finite lambda*, bound 1.
/// assert_eq!(robust_bound(eps, 0.0)?.bound, eps);
/// let wide = robust_bound(eps, 10.0)?;
/// assert_eq!((wide.bound, wide.lambda_star), (1.0, None));
/// # Ok::<(), klguard::Error>(())
/// ```
pub fn robust_bound(eps_hat: f64, r: f64) -> Result<RobustBound> {
    if !(0.0..=1.0).contains(&eps_hat) {
        return Err(Error::input(
            "eps_hat",
            format!("{eps_hat} must be a probability in [0, 1]"),
        ));
    }
    if r == 0.0 {
        // Exactly eps_hat (the log round trip would perturb the last digit).
        return Ok(RobustBound {
            bound: eps_hat,
            lambda_star: Some(0.0),
        });
    }
    robust_bound_ln(eps_hat.ln(), r)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force: the minimum of B over a log-spaced grid of lambda, in the naive form
    /// where it is representable, else the log form.
    fn scan(ln_eps: f64, r: f64) -> (f64, f64) {
        let mut best = (f64::INFINITY, 0.0);
        let n = 20_000;
        for i in 0..=n {
            let lambda = 10f64.powf(-12.0 + 17.0 * i as f64 / n as f64);
            let b = bound_at(ln_eps, r, lambda);
            if b < best.0 {
                best = (b, lambda);
            }
        }
        best
    }

    #[test]
    fn log_form_equals_paper_form_where_both_are_accurate() {
        // Paper: 1 + (ln(1 - (1 - e^-l)(1 - eps)) + R)/l.
        for (eps, r, l) in [(0.3f64, 0.1, 2.0f64), (0.01, 0.5, 5.0), (0.2, 1.0, 0.7)] {
            let paper: f64 = 1.0 + ((1.0 - (1.0 - (-l).exp()) * (1.0 - eps)).ln() + r) / l;
            let ours = bound_at(eps.ln(), r, l);
            assert!((paper - ours).abs() < 1e-14, "{paper} vs {ours}");
        }
    }

    #[test]
    fn minimizer_matches_brute_force_scan() {
        let mut checked = 0;
        for &ln_eps in &[
            -1e-3,
            -0.1,
            -1.0,
            -5.0,
            -(1e-4f64.ln().abs()),
            -50.0,
            -300.0,
            -690.7,
        ] {
            for &r in &[1e-12, 1e-6, 1e-3, 0.01, 0.1, 1.0, 3.0, 30.0, 300.0, 1e3] {
                let rb = robust_bound_ln(ln_eps, r).unwrap();
                if r >= -ln_eps {
                    assert_eq!(rb.bound, 1.0);
                    assert_eq!(rb.lambda_star, None);
                    continue;
                }
                let (bmin, _) = scan(ln_eps, r);
                let lam = rb.lambda_star.unwrap();
                // Never above the grid minimum (beyond rounding), never below the true
                // infimum (it is a value of B).
                assert!(
                    rb.bound <= bmin.min(1.0) * (1.0 + 1e-9),
                    "l={ln_eps} R={r}: {} > scan {bmin}",
                    rb.bound
                );
                assert!(
                    (bound_at(ln_eps, r, lam).min(1.0) - rb.bound).abs()
                        <= 1e-12 * rb.bound.max(ln_eps.exp())
                );
                // Stationary: B at lambda*(1 ± 1e-3) is not lower.
                for f in [0.999, 1.001] {
                    assert!(bound_at(ln_eps, r, lam * f) >= rb.bound * (1.0 - 1e-12));
                }
                checked += 1;
            }
        }
        assert!(checked > 30, "only {checked} finite-minimizer cases");
    }

    #[test]
    fn edge_cases() {
        // R = 0: eps itself, lambda* = 0 (the limit).
        for eps in [1e-300, 1e-4, 0.5, 0.999_999] {
            let rb = robust_bound(eps, 0.0).unwrap();
            assert_eq!(rb.bound, eps);
            assert_eq!(rb.lambda_star, Some(0.0));
        }
        // R >= ln(1/eps): 1, no minimizer.
        let rb = robust_bound(0.01, (100f64).ln()).unwrap();
        assert_eq!((rb.bound, rb.lambda_star), (1.0, None));
        let rb = robust_bound(1e-300, 1e3).unwrap();
        assert_eq!((rb.bound, rb.lambda_star), (1.0, None));
        // eps = 1: bound 1.
        assert_eq!(robust_bound(1.0, 0.5).unwrap().bound, 1.0);
        // eps = 0: 0.
        assert_eq!(robust_bound(0.0, 5.0).unwrap().bound, 0.0);
        // Small R: B ≈ eps + sqrt(2 eps (1 - eps) R) (second-order expansion in lambda).
        let (eps, r): (f64, f64) = (0.01, 1e-10);
        let want = eps + (2.0 * eps * (1.0 - eps) * r).sqrt();
        let got = robust_bound(eps, r).unwrap().bound;
        assert!(
            ((got - want) / (want - eps)).abs() < 1e-3,
            "{got} vs {want}"
        );
        // eps = 1e-300 with moderate R: finite, in (eps, 1).
        let rb = robust_bound(1e-300, 10.0).unwrap();
        assert!(rb.bound > 1e-300 && rb.bound < 1.0 && rb.lambda_star.unwrap() > 1.0);
        // Far beyond f64: ln eps = -1e5 still gives a bound ≈ R / ln(1/eps) scale.
        let rb = robust_bound_ln(-1e5, 1.0).unwrap();
        assert!(rb.bound > 0.0 && rb.bound < 1e-4, "{rb:?}");
        // Bad input.
        assert!(robust_bound(f64::NAN, 1.0).is_err());
        assert!(robust_bound(0.1, -1.0).is_err());
        assert!(robust_bound(0.1, f64::INFINITY).is_err());
        assert!(robust_bound(1.5, 1.0).is_err());
    }

    #[test]
    fn monotone_in_r_and_eps() {
        let rs: Vec<f64> = (0..=60)
            .map(|i| 10f64.powf(-12.0 + 15.0 * i as f64 / 60.0))
            .collect();
        for ln_eps in [-690.0, -100.0, -9.2, -2.0, -0.01] {
            let mut prev = 0.0;
            for &r in &rs {
                let b = robust_bound_ln(ln_eps, r).unwrap().bound;
                assert!(
                    b >= prev * (1.0 - 1e-12),
                    "not monotone in R at l={ln_eps} R={r}"
                );
                assert!(b >= ln_eps.exp() * (1.0 - 1e-12));
                prev = b;
            }
        }
        for r in [1e-9, 1e-3, 0.1, 2.0, 100.0] {
            let mut prev = 0.0;
            for i in 0..=60 {
                let ln_eps = -690.0 + 690.0 * i as f64 / 60.0 - 1e-6;
                let b = robust_bound_ln(ln_eps, r).unwrap().bound;
                assert!(
                    b >= prev * (1.0 - 1e-12),
                    "not monotone in eps at R={r} l={ln_eps}"
                );
                prev = b;
            }
        }
    }
}
