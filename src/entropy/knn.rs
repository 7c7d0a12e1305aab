//! The non-Gaussian part of the divergence from particles (SPEC 8):
//! KL(pi || N_pi) = H(N_pi) - H(pi), with H(pi) by the Kozachenko–Leonenko k-nearest-
//! neighbour estimator on whitened particles,
//!
//! ```text
//! H_hat = psi(N) - psi(k) + ln V_d + (d/N) sum_i ln eps_i,
//! ```
//!
//! eps_i the Euclidean distance from particle i to its k-th neighbour and V_d the
//! volume of the unit d-ball. Whitening by the particles' own mean and (unbiased)
//! covariance makes N_pi the standard normal, H(N_pi) = d/2 ln(2 pi e), and leaves the
//! divergence unchanged (it is affine invariant); it also makes Euclidean neighbours
//! meaningful when position and velocity scales differ by orders of magnitude.
//!
//! Choices: brute-force neighbour search (O(N^2 d), parallel over query points with
//! rayon; each query's result depends only on the data, so the output is identical
//! whatever the thread count); at most `max_points` particles, taken by a fixed
//! stride (deterministic subsampling).
//!
//! Bias: the estimator is unbiased only asymptotically; in d = 6 with N = 2000,
//! k = 4 it reads about +0.057 nats on exactly Gaussian data (spread 0.013). We
//! therefore report a Gaussian-calibrated estimate: the raw value minus the raw value
//! on N seeded standard-normal draws (fixed seed, so deterministic). This removes the
//! bias where it matters most (near Gaussianity) and leaves the spread roughly
//! sqrt 2 larger; the calibrated estimate can be slightly negative. Near boundaries
//! (compact supports) the estimator keeps a bias of its own (see the tests).

use nalgebra::SVector;
use rayon::prelude::*;

use super::special::{digamma, ln_gamma};
use crate::error::{Error, Result};

/// Largest supported k.
pub const MAX_K: usize = 32;

/// The k-NN estimate and its ingredients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KnnEstimate {
    /// KL(pi || N_pi) estimate (nats), Gaussian-calibrated: `kld_raw - calibration`.
    pub kld: f64,
    /// The uncorrected Kozachenko–Leonenko value H(N_pi) - H_hat.
    pub kld_raw: f64,
    /// The raw estimate on seeded standard-normal draws of the same size.
    pub calibration: f64,
    /// Kozachenko–Leonenko entropy of the whitened particles.
    pub entropy: f64,
    /// Entropy of the standard normal in d dimensions.
    pub gaussian_entropy: f64,
    /// Particles used (after subsampling).
    pub points: usize,
    pub k: usize,
}

/// Seed of the calibration draws.
const CALIBRATION_SEED: u64 = 0x6b6c_6775_6172_6400;

/// Estimate KL(pi || N_pi) from particles (Gaussian-calibrated).
pub fn non_gaussian_kld<const D: usize>(
    particles: &[SVector<f64, D>],
    k: usize,
    max_points: usize,
) -> Result<KnnEstimate> {
    let raw = raw_kld(particles, k, max_points)?;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(CALIBRATION_SEED);
    let cal: Vec<SVector<f64, D>> = (0..raw.points)
        .map(|_| SVector::<f64, D>::from_fn(|_, _| StandardNormal.sample(&mut rng)))
        .collect();
    let c = raw_kld(&cal, k, raw.points)?;
    Ok(KnnEstimate {
        kld: raw.kld_raw - c.kld_raw,
        calibration: c.kld_raw,
        ..raw
    })
}

/// The uncalibrated estimate.
pub fn raw_kld<const D: usize>(
    particles: &[SVector<f64, D>],
    k: usize,
    max_points: usize,
) -> Result<KnnEstimate> {
    if !(1..=MAX_K).contains(&k) {
        return Err(Error::input(
            "k-NN entropy",
            format!("k = {k} must be in 1..={MAX_K}"),
        ));
    }
    let stride = particles.len().div_ceil(max_points.max(1)).max(1);
    let pts: Vec<SVector<f64, D>> = particles.iter().step_by(stride).copied().collect();
    let n = pts.len();
    if n < (k + 1).max(D + 2) {
        return Err(Error::input(
            "k-NN entropy",
            format!(
                "{n} particles after subsampling; need more than k = {k} and the dimension {D} + 1"
            ),
        ));
    }
    if let Some(i) = pts.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(Error::input(
            "k-NN entropy",
            format!("particle {} is not finite", i * stride),
        ));
    }
    // Whitening.
    let mean = pts.iter().fold(SVector::<f64, D>::zeros(), |a, p| a + p) / n as f64;
    let mut cov = nalgebra::SMatrix::<f64, D, D>::zeros();
    for p in &pts {
        let d = p - mean;
        cov += d * d.transpose();
    }
    cov /= (n - 1) as f64;
    let chol = nalgebra::Cholesky::new(cov)
        .ok_or_else(|| Error::input("k-NN entropy", "particle covariance is singular"))?;
    let l = chol.l();
    let white: Vec<SVector<f64, D>> = pts
        .iter()
        .map(|p| {
            l.solve_lower_triangular(&(p - mean))
                .unwrap_or_else(SVector::zeros)
        })
        .collect();

    let ln_eps: Vec<f64> = white
        .par_iter()
        .enumerate()
        .map(|(i, x)| {
            // The k smallest squared distances, kept sorted ascending.
            let mut best = [f64::INFINITY; MAX_K];
            for (j, y) in white.iter().enumerate() {
                if i == j {
                    continue;
                }
                let d2 = (x - y).norm_squared();
                if d2 < best[k - 1] {
                    let mut pos = k - 1;
                    while pos > 0 && best[pos - 1] > d2 {
                        best[pos] = best[pos - 1];
                        pos -= 1;
                    }
                    best[pos] = d2;
                }
            }
            0.5 * best[k - 1].ln()
        })
        .collect();
    if let Some(i) = ln_eps.iter().position(|v| !v.is_finite()) {
        return Err(Error::input(
            "k-NN entropy",
            format!(
                "particle {} has {k} or more exact duplicates (zero neighbour distance)",
                i * stride
            ),
        ));
    }
    let d = D as f64;
    let ln_vd = 0.5 * d * std::f64::consts::PI.ln() - ln_gamma(0.5 * d + 1.0);
    let mean_ln = ln_eps.iter().sum::<f64>() / n as f64;
    let entropy = digamma(n as f64) - digamma(k as f64) + ln_vd + d * mean_ln;
    let gaussian_entropy = 0.5 * d * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln();
    let raw = gaussian_entropy - entropy;
    Ok(KnnEstimate {
        kld: raw,
        kld_raw: raw,
        calibration: 0.0,
        entropy,
        gaussian_entropy,
        points: n,
        k,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    type V6 = SVector<f64, 6>;

    fn gaussian(seed: u64, n: usize) -> Vec<V6> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        // Correlated, badly scaled (position ~1e-3, velocity ~1e-5): whitening matters.
        let a = nalgebra::SMatrix::<f64, 6, 6>::from_fn(|i, j| {
            if i >= j {
                1.0 + (i + j) as f64 * 0.2
            } else {
                0.0
            }
        });
        let s = V6::new(1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5);
        (0..n)
            .map(|_| {
                let z = V6::from_fn(|_, _| StandardNormal.sample(&mut rng));
                (a * z).component_mul(&s)
            })
            .collect()
    }

    #[test]
    fn gaussian_particles_give_zero_within_the_spread() {
        // 12 independent replicas: their calibrated mean must be within 3 combined
        // standard errors of 0 (the replicas' own, and the calibration draw's, whose
        // spread equals the replicas' spread since it is the same estimator).
        let ests: Vec<KnnEstimate> = (0..12)
            .map(|s| non_gaussian_kld(&gaussian(100 + s, 2000), 4, 4000).unwrap())
            .collect();
        let reps: Vec<f64> = ests.iter().map(|e| e.kld).collect();
        let m = reps.iter().sum::<f64>() / reps.len() as f64;
        let sd =
            (reps.iter().map(|r| (r - m).powi(2)).sum::<f64>() / (reps.len() - 1) as f64).sqrt();
        let se = (sd * sd / reps.len() as f64 + sd * sd).sqrt();
        assert!(m.abs() < 3.0 * se, "mean {m}, se {se}");
        // The uncalibrated estimator is visibly biased in 6-D: the calibration matters.
        assert!(
            ests[0].calibration > 0.02,
            "raw bias {}",
            ests[0].calibration
        );
        assert!(sd < 0.05, "spread {sd}");
    }

    /// The calibrated estimate and its spread over `reps` seeded replicas.
    fn replicas<const D: usize>(
        mut draw: impl FnMut(u64) -> Vec<SVector<f64, D>>,
        reps: u64,
    ) -> (f64, f64) {
        let v: Vec<f64> = (0..reps)
            .map(|s| non_gaussian_kld(&draw(s), 4, 4000).unwrap().kld)
            .collect();
        let m = v.iter().sum::<f64>() / reps as f64;
        let sd = (v.iter().map(|r| (r - m).powi(2)).sum::<f64>() / (reps - 1) as f64).sqrt();
        (m, sd)
    }

    #[test]
    fn laplace_product_matches_its_known_divergence() {
        // Independent Laplace coordinates (unit variance: b = 1/sqrt 2, entropy
        // 1 + ln(2b) each), d = 6: KL = 6 (ln(2 pi e)/2 - 1 - ln sqrt 2) ≈ 0.434.
        let b = std::f64::consts::FRAC_1_SQRT_2;
        let want = 6.0
            * (0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln()
                - 1.0
                - (2.0 * b).ln());
        let (m, sd) = replicas::<6>(
            |s| {
                let mut rng = Xoshiro256PlusPlus::seed_from_u64(500 + s);
                (0..3000)
                    .map(|_| {
                        SVector::<f64, 6>::from_fn(|i, _| {
                            let u: f64 = rng.random::<f64>() - 0.5;
                            -b * u.signum() * (1.0 - 2.0 * u.abs()).ln() * (1.0 + i as f64)
                        })
                    })
                    .collect()
            },
            4,
        );
        assert!((m - want).abs() < 3.0 * sd + 0.05, "{m} ± {sd} vs {want}");
    }

    #[test]
    fn uniform_box_matches_its_known_divergence() {
        // Uniform on a box, d = 2: whitened it is uniform on [-sqrt3, sqrt3]^2 with
        // entropy 2 ln(2 sqrt 3); KL = 2 (ln(2 pi e)/2 - ln(2 sqrt 3)) ≈ 0.353. (In 6-D
        // the box's faces bias the estimator badly at these N; in 2-D the bias is small.)
        let want = 2.0
            * (0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln()
                - (2.0 * 3f64.sqrt()).ln());
        let (m, sd) = replicas::<2>(
            |s| {
                let mut rng = Xoshiro256PlusPlus::seed_from_u64(900 + s);
                (0..4000)
                    .map(|_| {
                        SVector::<f64, 2>::new(rng.random::<f64>() - 0.5, 3.0 * rng.random::<f64>())
                    })
                    .collect()
            },
            4,
        );
        assert!((m - want).abs() < 3.0 * sd + 0.03, "{m} ± {sd} vs {want}");
    }

    #[test]
    fn deterministic_subsampling_and_errors() {
        let pts = gaussian(1, 3000);
        let a = non_gaussian_kld(&pts, 3, 1000).unwrap();
        let b = non_gaussian_kld(&pts, 3, 1000).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.points, 1000);
        assert!(non_gaussian_kld(&pts[..5], 3, 1000).is_err());
        assert!(non_gaussian_kld(&pts, 0, 1000).is_err());
        let dup = vec![pts[0]; 50];
        assert!(non_gaussian_kld(&dup, 3, 1000).is_err());
    }
}
