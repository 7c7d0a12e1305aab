//! The surrogate truth (the paper's (54)-(55)): the Gaussian relative entropy (nats)
//! of the Monte Carlo moments from the reference, with mu_MC the sample mean and P_MC
//! the unbiased sample covariance of N particles at a node and (mu, P) the plan's,
//!
//! ```text
//! R_MC = 1/2 ( ln det P - ln det P_MC + tr(P^-1 P_MC) + (mu - mu_MC)^T P^-1 (mu - mu_MC) - n ),
//! ```
//!
//! (with the "- n" the paper drops: without it a law's divergence from itself would
//! be n/2; n = 6), computed from Cholesky factors (log-dets from
//! their diagonals, the trace and the quadratic form by triangular solves, no explicit
//! inverse), and the exact law of R_MC when the N particles are exact draws of the
//! reference (the null hypothesis of the monitor).
//!
//! # The null distribution, exactly
//!
//! With m = N - 1, (N-1) P_MC ~ Wishart(P, m) independent of mu_MC ~ N(mu, P/N).
//! Whitening by P and the Bartlett decomposition m W = T T^T (T lower triangular,
//! T_ii^2 ~ chi^2_{m-i+1}, T_ij ~ N(0,1) below the diagonal, all independent) give
//!
//! ```text
//! R_MC = 1/2 sum_{i=1..n} (X_i/m - ln(X_i/m) - 1) + Y/(2m) + Z/(2N),
//! X_i ~ chi^2_{m-i+1},  Y ~ chi^2_{n(n-1)/2},  Z ~ chi^2_n,  all independent,
//! ```
//!
//! whatever mu and P are. Its mean (the floor) is exact in digammas:
//!
//! ```text
//! E[R_MC] = 1/2 ( n ln(m/2) - sum_i psi((m-i+1)/2) + n/N ),
//! ```
//!
//! which expands to (n + n(n+1)/2)/(2N) + O(N^-2), the usual approximation (3.37e-3
//! for n = 6, N = 4000; the exact value differs by under 1%). Its cumulant generating
//! function is also closed form (each X-term: E[X^a e^{bX}] is a Gamma integral), so
//! the tail P\[R_MC > x\] is computed by the Lugannani–Rice saddlepoint approximation,
//! which is far more accurate in the tail than the asymptotic 2N R_MC ~ chi^2 with
//! n + n(n+1)/2 degrees of freedom (that one ignores the skew of the ln det term at
//! finite N).
//!
//! # Decision rule
//!
//! "The surrogate exceeds the bound beyond sampling noise" at per-node false-alarm
//! rate alpha: R_MC > Rbar + q_{1-alpha}, with q_{1-alpha} the upper alpha quantile of
//! the null law above. When the particles are exact draws of the reference the
//! probability of a flag is at most alpha for every Rbar >= 0 (exactly alpha at
//! Rbar = 0); for a truth at divergence R <= Rbar the estimator is, to first order,
//! R plus the same sampling noise, so the rate stays near alpha.

use nalgebra::{Cholesky, Const, SMatrix, SVector};

use super::special::{digamma, ln_gamma, trigamma};
use crate::error::{Error, Result};
use crate::risk::normal;
use crate::scenario::MAX_PARTICLES;

/// Relative symmetry tolerance for covariance inputs.
pub const SYMMETRY_TOL: f64 = 1e-9;

/// Check a covariance (finite, symmetric to a relative tolerance, positive definite)
/// and return the Cholesky factor of its symmetric part. `what` names it in errors.
pub fn spd_cholesky<const D: usize>(
    what: &str,
    cov: &SMatrix<f64, D, D>,
) -> Result<Cholesky<f64, Const<D>>> {
    if let Some((i, j)) = (0..D)
        .flat_map(|i| (0..D).map(move |j| (i, j)))
        .find(|&(i, j)| !cov[(i, j)].is_finite())
    {
        return Err(Error::input(
            what,
            format!("entry ({i},{j}) = {} is not finite", cov[(i, j)]),
        ));
    }
    let scale = cov.abs().max();
    let asym = (cov - cov.transpose()).abs().max();
    if asym > SYMMETRY_TOL * scale {
        return Err(Error::input(
            what,
            format!("not symmetric: max |C - C^T| = {asym:e} exceeds {SYMMETRY_TOL:e} x max |C| = {scale:e}"),
        ));
    }
    let sym = 0.5 * (cov + cov.transpose());
    Cholesky::new(sym).ok_or_else(|| Error::input(what, "not positive definite (Cholesky failed)"))
}

/// KL( N(mean_q, L_q L_q^T) || N(mean_p, L_p L_p^T) ) from Cholesky factors.
pub fn gaussian_kld_chol<const D: usize>(
    mean_q: &SVector<f64, D>,
    chol_q: &Cholesky<f64, Const<D>>,
    mean_p: &SVector<f64, D>,
    chol_p: &Cholesky<f64, Const<D>>,
) -> f64 {
    let lp = chol_p.l_dirty();
    let lq = chol_q.l_dirty();
    let mut ln_det_ratio = 0.0; // ln det P - ln det Q
    for i in 0..D {
        ln_det_ratio += 2.0 * (lp[(i, i)].ln() - lq[(i, i)].ln());
    }
    // tr(P^-1 Q) = || L_p^-1 L_q ||_F^2 (only the lower triangles are meaningful).
    let lq_low = lq.lower_triangle();
    let lp_low = lp.lower_triangle();
    let m = lp_low
        .solve_lower_triangular(&lq_low)
        .unwrap_or_else(|| SMatrix::<f64, D, D>::from_element(f64::INFINITY));
    let tr = m.norm_squared();
    let dm = mean_p - mean_q;
    let w = lp_low
        .solve_lower_triangular(&dm)
        .unwrap_or_else(|| SVector::<f64, D>::from_element(f64::INFINITY));
    let r = 0.5 * (ln_det_ratio + tr + w.norm_squared() - D as f64);
    // Rounding can leave -1e-16 for identical arguments: the divergence is >= 0.
    r.max(0.0)
}

/// KL( N(mean_q, cov_q) || N(mean_p, cov_p) ), validating both covariances.
pub fn gaussian_kld<const D: usize>(
    mean_q: &SVector<f64, D>,
    cov_q: &SMatrix<f64, D, D>,
    mean_p: &SVector<f64, D>,
    cov_p: &SMatrix<f64, D, D>,
) -> Result<f64> {
    let cq = spd_cholesky("covariance of the first Gaussian", cov_q)?;
    let cp = spd_cholesky("covariance of the reference Gaussian", cov_p)?;
    if !(mean_q.iter().all(|v| v.is_finite()) && mean_p.iter().all(|v| v.is_finite())) {
        return Err(Error::input("Gaussian KLD", "a mean is not finite"));
    }
    Ok(gaussian_kld_chol(mean_q, &cq, mean_p, &cp))
}

/// The approximate floor (n + n(n+1)/2) / (2N).
pub fn floor_approx(dim: usize, count: u64) -> f64 {
    let n = dim as f64;
    (n + n * (n + 1.0) / 2.0) / (2.0 * count as f64)
}

/// The exact law of R_MC for `count` exact draws in `dim` dimensions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NullLaw {
    pub dim: usize,
    pub count: u64,
}

impl NullLaw {
    /// Needs count > dim (so that P_MC is nonsingular), dim >= 1, and count at most
    /// [`MAX_PARTICLES`] (the documented maximum, up to which the law is tested).
    pub fn new(dim: usize, count: u64) -> Result<Self> {
        if dim == 0 || count <= dim as u64 {
            return Err(Error::input(
                "surrogate null law",
                format!("need count > dim >= 1 for a nonsingular sample covariance, got count = {count}, dim = {dim}"),
            ));
        }
        if count > MAX_PARTICLES as u64 {
            return Err(Error::input(
                "surrogate null law",
                format!("count {count} exceeds the most particles a run may have, {MAX_PARTICLES}"),
            ));
        }
        Ok(NullLaw { dim, count })
    }

    fn m(&self) -> f64 {
        (self.count - 1) as f64
    }

    /// Exact E\[R_MC\] (the floor).
    pub fn mean(&self) -> f64 {
        self.cgf_d1(0.0)
    }

    /// Exact Var\[R_MC\].
    pub fn variance(&self) -> f64 {
        self.cgf_d2(0.0)
    }

    /// Upper end of the CGF's domain: s < m - n + 1.
    fn s_max(&self) -> f64 {
        self.m() - self.dim as f64 + 1.0
    }

    /// K(s) = ln E[e^{s R_MC}].
    pub fn cgf(&self, s: f64) -> f64 {
        let (m, n, nn) = (self.m(), self.dim as f64, self.count as f64);
        let mut k = 0.0;
        for i in 1..=self.dim {
            let kk = m - i as f64 + 1.0;
            k += -0.5 * s + 0.5 * s * (m / 2.0).ln() + ln_gamma(0.5 * (kk - s))
                - ln_gamma(0.5 * kk)
                - 0.5 * (kk - s) * (-s / m).ln_1p();
        }
        let dy = n * (n - 1.0) / 2.0;
        k - 0.5 * dy * (-s / m).ln_1p() - 0.5 * n * (-s / nn).ln_1p()
    }

    fn cgf_d1(&self, s: f64) -> f64 {
        let (m, n, nn) = (self.m(), self.dim as f64, self.count as f64);
        let mut k = 0.0;
        for i in 1..=self.dim {
            let kk = m - i as f64 + 1.0;
            k += -0.5 + 0.5 * (m / 2.0).ln() - 0.5 * digamma(0.5 * (kk - s))
                + 0.5 * (-s / m).ln_1p()
                + 0.5 * (kk - s) / (m - s);
        }
        let dy = n * (n - 1.0) / 2.0;
        k + 0.5 * dy / (m - s) + 0.5 * n / (nn - s)
    }

    fn cgf_d2(&self, s: f64) -> f64 {
        let (m, n, nn) = (self.m(), self.dim as f64, self.count as f64);
        let mut k = 0.0;
        for i in 1..=self.dim {
            let kk = m - i as f64 + 1.0;
            k += 0.25 * trigamma(0.5 * (kk - s)) - 0.5 / (m - s)
                + 0.5 * (kk - m) / ((m - s) * (m - s));
        }
        let dy = n * (n - 1.0) / 2.0;
        k + 0.5 * dy / ((m - s) * (m - s)) + 0.5 * n / ((nn - s) * (nn - s))
    }

    /// Lugannani–Rice tail at the saddlepoint s: (x, P[R_MC > x]) with x = K'(s).
    fn tail_at(&self, s: f64) -> (f64, f64) {
        let x = self.cgf_d1(s);
        let sd = self.variance().sqrt();
        if let Some(p) = self.lugannani_rice(s, x, sd) {
            return (x, p);
        }
        // Near the mean the formula is 0/0 (and w^2 = 2(sx - K) cancels); interpolate
        // linearly between the saddlepoints at w ≈ ±0.02, where it is well conditioned.
        // Where even those cancel (rounding in K at very large counts) the law is
        // normal to within its skew, and the normal tail is used.
        let h = 2e-2 / sd;
        let ends = [-h, h].map(|e| {
            let xe = self.cgf_d1(e);
            self.lugannani_rice(e, xe, sd)
                .unwrap_or_else(|| normal::upper_tail((xe - self.mean()) / sd))
        });
        (x, ends[0] + (ends[1] - ends[0]) * (s + h) / (2.0 * h))
    }

    /// The Lugannani–Rice formula at saddlepoint s (x = K'(s)); None where it is
    /// ill-conditioned (s within 0.02 standard deviations of 0, or w^2 <= 0).
    fn lugannani_rice(&self, s: f64, x: f64, sd: f64) -> Option<f64> {
        let w2 = 2.0 * (s * x - self.cgf(s));
        if s.abs() * sd < 2e-2 || w2.is_nan() || w2 <= 0.0 {
            return None;
        }
        let w = s.signum() * w2.sqrt();
        let u = s * self.cgf_d2(s).sqrt();
        let p = normal::upper_tail(w) + normal::pdf(w) * (1.0 / u - 1.0 / w);
        p.is_finite().then(|| p.clamp(0.0, 1.0))
    }

    /// P\[R_MC > x\] (saddlepoint).
    pub fn tail(&self, x: f64) -> f64 {
        if x <= 0.0 {
            return 1.0;
        }
        // Solve K'(s) = x: K' is increasing on (-inf, s_max), K'(s) -> 0 as s -> -inf.
        let (mut lo, mut hi) = (-1.0, 0.5 * self.s_max());
        while self.cgf_d1(lo) > x {
            lo *= 2.0;
        }
        while self.cgf_d1(hi) < x {
            hi = 0.5 * (hi + self.s_max());
        }
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if self.cgf_d1(mid) < x {
                lo = mid;
            } else {
                hi = mid;
            }
            if hi - lo < 1e-12 * hi.abs().max(1.0) {
                break;
            }
        }
        self.tail_at(0.5 * (lo + hi)).1
    }

    /// The x with P\[R_MC > x\] = alpha, alpha in (0, 1/2].
    pub fn upper_quantile(&self, alpha: f64) -> Result<f64> {
        if !(alpha > 0.0 && alpha <= 0.5) {
            return Err(Error::input(
                "false-alarm rate",
                format!("{alpha} must be in (0, 0.5]"),
            ));
        }
        // The tail at the saddlepoint decreases with s; bisect in s in [~0, s_max).
        let (mut lo, mut hi) = (0.0, 0.5 * self.s_max());
        while self.tail_at(hi).1 > alpha {
            hi = 0.5 * (hi + self.s_max());
            if self.s_max() - hi < 1e-9 {
                break;
            }
        }
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if self.tail_at(mid).1 > alpha {
                lo = mid;
            } else {
                hi = mid;
            }
            if hi - lo < 1e-13 * hi.max(1e-300) {
                break;
            }
        }
        Ok(self.cgf_d1(0.5 * (lo + hi)))
    }
}

/// The monitor's rule: does the surrogate exceed `bound` beyond sampling noise, at
/// per-node false-alarm rate alpha? `q` is `NullLaw::upper_quantile(alpha)`.
#[inline]
pub fn exceeds_beyond_noise(r_mc: f64, bound: f64, q: f64) -> bool {
    r_mc > bound + q
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::{Mat6, Vec6};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn reference() -> (Vec6, Mat6) {
        let a = Mat6::from_fn(|i, j| {
            ((i * 7 + j * 3) % 5) as f64 * 0.1 + if i == j { 1.0 } else { 0.0 }
        });
        let p = a * a.transpose() * 1e-4;
        (Vec6::new(0.8, 0.01, -0.02, 0.1, 0.5, 0.0), p)
    }

    /// One replica: sample mean and unbiased covariance of `n` draws.
    fn moments(rng: &mut Xoshiro256PlusPlus, mean: &Vec6, l: &Mat6, n: usize) -> (Vec6, Mat6) {
        let mut s1 = Vec6::zeros();
        let mut s2 = Mat6::zeros();
        let mut xs = Vec::with_capacity(n);
        for _ in 0..n {
            let z = Vec6::from_fn(|_, _| StandardNormal.sample(rng));
            let x = mean + l * z;
            s1 += x;
            xs.push(x);
        }
        let m = s1 / n as f64;
        for x in &xs {
            let d = x - m;
            s2 += d * d.transpose();
        }
        (m, s2 / (n - 1) as f64)
    }

    #[test]
    fn kld_closed_form_cases() {
        let (mu, p) = reference();
        // Identical: 0 (the "- n" term matters: without it this would be 3).
        assert!(gaussian_kld(&mu, &p, &mu, &p).unwrap().abs() < 1e-12);
        // Scaled covariance c P, same mean: n/2 (c - 1 - ln c).
        let c = 1.7;
        let want = 3.0 * (c - 1.0 - f64::ln(c));
        assert!((gaussian_kld(&mu, &(p * c), &mu, &p).unwrap() - want).abs() < 1e-12);
        // Shifted mean: d^T P^-1 d / 2 against an explicit inverse.
        let d = Vec6::new(1e-2, 0.0, 3e-3, 0.0, -1e-2, 2e-3);
        let want = 0.5 * d.dot(&(p.try_inverse().unwrap() * d));
        assert!((gaussian_kld(&(mu + d), &p, &mu, &p).unwrap() - want).abs() < 1e-10 * want);
        // General: against the explicit-inverse formula.
        let q = p * 0.8 + Mat6::from_diagonal_element(2e-5);
        let pi = p.try_inverse().unwrap();
        let want = 0.5
            * (p.determinant().ln() - q.determinant().ln() + (pi * q).trace() + d.dot(&(pi * d))
                - 6.0);
        assert!((gaussian_kld(&(mu + d), &q, &mu, &p).unwrap() - want).abs() < 1e-9 * want);
    }

    #[test]
    fn bad_covariances_are_named() {
        let (mu, p) = reference();
        let mut asym = p;
        asym[(0, 1)] *= 1.01;
        let e = gaussian_kld(&mu, &asym, &mu, &p).unwrap_err().to_string();
        assert!(
            e.contains("first Gaussian") && e.contains("symmetric"),
            "{e}"
        );
        let mut neg = p;
        neg[(2, 2)] = -1.0;
        let e = gaussian_kld(&mu, &p, &mu, &neg).unwrap_err().to_string();
        assert!(
            e.contains("reference") && e.contains("positive definite"),
            "{e}"
        );
        let mut nan = p;
        nan[(3, 3)] = f64::NAN;
        assert!(gaussian_kld(&mu, &nan, &mu, &p)
            .unwrap_err()
            .to_string()
            .contains("(3,3)"));
    }

    #[test]
    fn exact_floor_expands_to_the_spec_approximation() {
        for n in [1000u64, 4000, 100_000] {
            let law = NullLaw::new(6, n).unwrap();
            let (exact, approx) = (law.mean(), floor_approx(6, n));
            // The difference is O(N^-2): relative O(1/N) with a modest constant.
            assert!(
                ((exact - approx) / approx).abs() < 20.0 / n as f64,
                "N={n}: {exact} vs {approx}"
            );
        }
        assert!((floor_approx(6, 4000) - 3.375e-3).abs() < 1e-12);
        // Variance approaches the chi^2_27 value 2*27/(2N)^2.
        let law = NullLaw::new(6, 100_000).unwrap();
        let want = 54.0 / (2e5f64 * 2e5);
        assert!(((law.variance() - want) / want).abs() < 2e-3);
    }

    /// Up to the most particles a run may have, the exact law stays a proper law
    /// (finite, monotone tail, no recursion in its ill-conditioned corners) and meets
    /// its large-N limit: 2 N R_MC -> chi^2 with n + n(n+1)/2 = 27 degrees of freedom,
    /// whose 0.999 quantile is 55.4760 (statistical tables). Beyond the maximum the law
    /// is refused by name.
    #[test]
    fn the_law_holds_up_to_the_most_particles_and_refuses_more() {
        let chi2_27_999 = 55.4760;
        for (n, tol) in [(1_000_000u64, 2e-2), (MAX_PARTICLES as u64, 2e-3)] {
            let law = NullLaw::new(6, n).unwrap();
            let q = law.upper_quantile(1e-3).unwrap();
            let want = chi2_27_999 / (2.0 * n as f64);
            assert!(((q - want) / want).abs() < tol, "N={n}: {q:e} vs {want:e}");
            let (lo, mid, hi) = (law.tail(0.5 * q), law.tail(q), law.tail(2.0 * q));
            assert!(lo > mid && mid > hi && hi >= 0.0, "N={n}: {lo} {mid} {hi}");
            assert!((mid - 1e-3).abs() < 1e-5, "N={n}: tail at q = {mid}");
            // Right at the mean the formula is 0/0: interpolated, still a probability.
            let at_mean = law.tail(law.mean());
            assert!(at_mean > 0.3 && at_mean < 0.7, "N={n}: {at_mean}");
        }
        for n in [MAX_PARTICLES as u64 + 1, 10_000_000_000_000_000] {
            let e = NullLaw::new(6, n).unwrap_err().to_string();
            assert!(e.contains(&MAX_PARTICLES.to_string()), "{e}");
        }
    }

    /// R_MC of `reps` independent replicas of `n` exact draws from the reference, with
    /// the exact null law for `n`.
    fn replicas(seed: u64, reps: usize, n: usize) -> (NullLaw, Vec<f64>) {
        let (mu, p) = reference();
        let l = p.cholesky().unwrap().l();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let law = NullLaw::new(6, n as u64).unwrap();
        let rs = (0..reps)
            .map(|_| {
                let (m, c) = moments(&mut rng, &mu, &l, n);
                gaussian_kld(&m, &c, &mu, &p).unwrap()
            })
            .collect();
        (law, rs)
    }

    #[test]
    fn floor_and_spread_match_sampling() {
        // 400 replicas of 4000 exact draws: the mean of R_MC matches the exact floor
        // within 4 standard errors; the sample variance matches the exact one within
        // 25% (its own relative standard error is ~ sqrt(2/400) ≈ 7%).
        let (reps, n) = (400, 4000);
        let (law, rs) = replicas(2026, reps, n);
        let mean = rs.iter().sum::<f64>() / reps as f64;
        let var = rs.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (reps - 1) as f64;
        let se = (var / reps as f64).sqrt();
        assert!(
            (mean - law.mean()).abs() < 4.0 * se,
            "mean {mean} vs floor {} (se {se})",
            law.mean()
        );
        assert!(
            ((var - law.variance()) / law.variance()).abs() < 0.25,
            "var {var} vs {}",
            law.variance()
        );
    }

    #[test]
    fn false_alarm_rate_of_the_rule_is_as_stated() {
        // 20000 replicas of N = 100 draws (small N: the law is skewed, where the
        // chi^2 asymptotics would be off). Flags against bound 0 at alpha = 0.05 and
        // 0.01 must number alpha * reps within 4 binomial standard deviations.
        let (reps, n) = (20_000, 100);
        let (law, rs) = replicas(99, reps, n);
        for alpha in [0.05, 0.01] {
            let q = law.upper_quantile(alpha).unwrap();
            let flags = rs
                .iter()
                .filter(|&&r| exceeds_beyond_noise(r, 0.0, q))
                .count() as f64;
            let sd = (reps as f64 * alpha * (1.0 - alpha)).sqrt();
            assert!(
                (flags - alpha * reps as f64).abs() < 4.0 * sd,
                "alpha={alpha}: {flags} flags (q={q})"
            );
        }
        // The tail at the quantile is alpha (inversion consistency).
        let q = law.upper_quantile(1e-3).unwrap();
        assert!((law.tail(q) - 1e-3).abs() < 1e-9);
    }

    #[test]
    fn tail_is_monotone_and_a_probability() {
        let law = NullLaw::new(6, 4000).unwrap();
        let mut prev = 1.0;
        for i in 0..200 {
            let x = law.mean() * (0.2 + 0.05 * i as f64);
            let t = law.tail(x);
            assert!((0.0..=1.0).contains(&t) && t <= prev + 1e-12, "x={x} t={t}");
            prev = t;
        }
        assert!(NullLaw::new(6, 6).is_err());
    }
}
