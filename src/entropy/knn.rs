//! The non-Gaussian part of the truth from particles (beyond the paper, whose
//! surrogate (54)-(55) is Gaussian; see [`crate::entropy`]): for a cloud of M
//! particles with empirical law pi and N_pi the Gaussian of pi's moments,
//!
//! ```text
//! J = KL(pi || N_pi) = H(N_pi) - H(pi) >= 0,
//! ```
//!
//! estimated on the cloud whitened by its own sample mean and unbiased covariance
//! (Y = L^-1 (X - mean), L L^T = P: J is affine invariant, N_pi becomes N(0, I_6)
//! and neighbours become meaningful across position and velocity scales) with the
//! Kozachenko–Leonenko k-nearest-neighbour entropy
//!
//! ```text
//! H_hat = psi(M) - psi(k) + ln V_6 + (6/Q) sum_{i<Q} ln r_ik,    V_6 = pi^3 / 6,
//! J_raw = 3 ln(2 pi e) - H_hat,
//! ```
//!
//! r_ik the distance from particle i to its k-th nearest other particle among all M
//! (an exact search, [`super::neighbours`]: a screened scan or a k-d tree, queried
//! in parallel; the sum runs in particle order, so the result is the same bits
//! whatever the thread count), for the first Q = M / [`QUERY_SHARE`] particles only ([`queries`]). The
//! particles are independent and exchangeable, so every term ln r_ik has the same
//! expectation and the mean over the first Q has that of the mean over all M: the
//! estimate keeps the resolution of M points (and its calibration, below) at a
//! quarter of the search. Its spread grows: measured on the paper scenario's clouds
//! at M = 4000 with the twin (40 seeds, every tenth node), by a factor 1.0 to 1.4
//! beyond node 60, where J is large, and up to 2 before, where it is below 0.01; the
//! standard error below grows with it, and stays honest (its root mean square
//! within 15 % of the seeds' spread beyond node 60, against 25 to 30 % low with
//! every particle a query).
//!
//! # Calibration
//!
//! J_raw is biased: for exactly Gaussian clouds its mean b(M, k) is far from 0 in six
//! dimensions (0.066 at M = 4000, k = 5) and not monotone in M. After whitening the
//! k-NN radii of a Gaussian cloud do not depend on its mean or covariance (the
//! whitened cloud is C^-1 (Z - Zbar) up to a rotation, Z standard normal), so b
//! depends on M and k only. Two calibrations, J_hat = J_raw - c:
//!
//! - [`Calibration::Table`]: c = b(M, k) from the table of
//!   [`super::knn_table`], measured once on exactly Gaussian clouds by a documented
//!   command and checked by a test (its own error is a tenth of one estimate's
//!   spread).
//! - [`Calibration::Twin`]: c = J_raw of a twin cloud that is exactly Gaussian and
//!   shares the particles' random draws (the linearized-dynamics Monte Carlo with the
//!   same seed, same particle indices): its expectation is b(M, k) as well, and its
//!   estimator noise is nearly the particles' own, so the difference cancels most of
//!   it (common random numbers). Measured on the paper scenario at M = 4000, every
//!   particle a query (the same run, each calibration): the standard error drops by
//!   a median factor of 14 over the first third of the revolution and of 2.2 over the
//!   rest, where the clouds differ most; it costs a second estimate and a Monte
//!   Carlo of M particles under the linearized dynamics. Without a twin, the table.
//!
//! The calibration removes the estimator's Gaussian bias; for a non-Gaussian cloud
//! the estimator keeps a bias of its own, of either sign, which shrinks as M grows
//! (a k-NN ball of 4000 whitened points has radius about 1: structure finer than
//! that is smoothed away). Measured at M = 4000, every particle a query: a product
//! of Laplace laws reads 0.428 for J = 0.434, a product of t_5 laws 0.298 for 0.281;
//! the standard error does not include this bias.
//!
//! # Standard error
//!
//! From [`BLOCKS`] disjoint sub-blocks of consecutive particles, each calibrated on
//! its own (whitened by its own moments, its first [`queries`] the queries; with the
//! twin, paired with the same block of the twin): se = sd(block estimates) /
//! sqrt(BLOCKS), with BLOCKS - 1 degrees of freedom. This takes the spread of one M-point estimate as 1/BLOCKS of that of an
//! M/BLOCKS-point one; measured on Gaussian clouds the product sd * sqrt(M) falls
//! by about 10% from M = 500 to 4000, so the error is slightly overstated. (A
//! bootstrap would repeat particles, whose zero distances break the k-NN radii.)
//!
//! # Bad input
//!
//! Non-finite states, fewer than BLOCKS (k + 2) particles (each block needs k + 2
//! for a neighbour beyond the k-th and 8 for a nonsingular covariance), duplicated
//! particles (a zero distance), a singular covariance (a constant coordinate, a
//! cloud on a hyperplane), a twin of another size: errors that name the cloud and
//! what was wrong. Never a silent zero.

use nalgebra::{SMatrix, SVector};
use rayon::prelude::*;

use super::special::{digamma, ln_gamma, student_t_upper_quantile};
use crate::error::{Error, Result};
use crate::linalg::Vec6;

/// Largest k the estimator (and its calibration table) supports.
pub const MAX_K: usize = 10;

/// Disjoint sub-blocks of the standard error.
pub const BLOCKS: usize = 8;

/// One particle in QUERY_SHARE is a query of the k-NN sum: the first ones.
pub const QUERY_SHARE: usize = 4;

/// The queries of a cloud of n particles: its first n / [`QUERY_SHARE`], at least one.
pub fn queries(n: usize) -> usize {
    (n / QUERY_SHARE).max(1)
}

/// Smallest correlation pivot accepted before a covariance counts as singular.
const MIN_PIVOT: f64 = 1e-6;

/// ln of the volume of the unit ball in d dimensions.
pub fn ln_unit_ball(d: usize) -> f64 {
    let d = d as f64;
    0.5 * d * std::f64::consts::PI.ln() - ln_gamma(0.5 * d + 1.0)
}

/// Entropy of the standard normal in d dimensions, d/2 ln(2 pi e).
pub fn gaussian_entropy(d: usize) -> f64 {
    0.5 * d as f64 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln()
}

/// The cloud whitened by its own sample mean and unbiased covariance. `what` names
/// the cloud in errors.
pub fn whiten<const D: usize>(what: &str, points: &[SVector<f64, D>]) -> Result<Vec<[f64; D]>> {
    let n = points.len();
    if let Some(i) = points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
        return Err(Error::input(
            what,
            format!("particle {i} is not finite: {:?}", points[i].as_slice()),
        ));
    }
    if n < D + 2 {
        return Err(Error::input(
            what,
            format!(
                "{n} particles; a nonsingular covariance in {D} dimensions needs at least {}",
                D + 2
            ),
        ));
    }
    let mean = points.iter().fold(SVector::<f64, D>::zeros(), |a, p| a + p) / n as f64;
    let mut cov = SMatrix::<f64, D, D>::zeros();
    for p in points {
        let d = p - mean;
        cov += d * d.transpose();
    }
    cov /= (n - 1) as f64;
    // Singularity is judged on the correlation matrix: its Cholesky pivots are the
    // fractions of each coordinate's spread that the previous ones leave unexplained.
    let sd = SVector::<f64, D>::from_fn(|i, _| cov[(i, i)].sqrt());
    if let Some(i) = (0..D).find(|&i| sd[i].is_nan() || sd[i] <= 0.0) {
        return Err(Error::input(
            what,
            format!("singular covariance: coordinate {i} is the same for every particle"),
        ));
    }
    let corr = SMatrix::<f64, D, D>::from_fn(|i, j| cov[(i, j)] / (sd[i] * sd[j]));
    let pivot_error = |p: f64| {
        Error::input(
            what,
            format!(
                "singular covariance: the particles lie on (or within {MIN_PIVOT:e} of) a \
                 hyperplane (smallest correlation pivot {p:e})"
            ),
        )
    };
    let l = nalgebra::Cholesky::new(corr)
        .ok_or_else(|| pivot_error(0.0))?
        .l();
    let min_pivot = (0..D).map(|i| l[(i, i)]).fold(f64::INFINITY, f64::min);
    if min_pivot.is_nan() || min_pivot < MIN_PIVOT {
        return Err(pivot_error(min_pivot));
    }
    let cols: [[f64; D]; D] = std::array::from_fn(|i| std::array::from_fn(|j| l[(j, i)]));
    Ok(points
        .iter()
        .map(|p| {
            let z = (p - mean).component_div(&sd);
            forward_substitute(&cols, std::array::from_fn(|i| z[i]))
        })
        .collect())
}

/// L^-1 z for a lower-triangular L given by its columns (`cols[i][j]` = L_ji, nonzero
/// diagonal), by forward substitution in the order of operations of nalgebra's
/// `solve_lower_triangular` (each solved coordinate c_i = b_i / L_ii, then
/// b_j = -c_i L_ji + b_j below it), so with the same bits, unrolled for a fixed D.
// The update is written with nalgebra's operands in nalgebra's order.
#[allow(clippy::assign_op_pattern)]
fn forward_substitute<const D: usize>(cols: &[[f64; D]; D], z: [f64; D]) -> [f64; D] {
    let mut b = z;
    for i in 0..D {
        let c = b[i] / cols[i][i];
        b[i] = c;
        for j in i + 1..D {
            b[j] = -c * cols[i][j] + b[j];
        }
    }
    b
}

/// The mean over the points of ln r_ik for k = 1..=kmax (entries past kmax are 0).
/// `offset` is added to point indices in errors (the block's first particle).
pub fn mean_log_radii<const D: usize>(
    what: &str,
    white: &[[f64; D]],
    kmax: usize,
    offset: usize,
) -> Result<[f64; MAX_K]> {
    mean_log_radii_of(what, white, white.len(), kmax, offset)
}

/// As [`mean_log_radii`], the mean over the first `queries` points only (their
/// radii still among all the points).
pub fn mean_log_radii_of<const D: usize>(
    what: &str,
    white: &[[f64; D]],
    queries: usize,
    kmax: usize,
    offset: usize,
) -> Result<[f64; MAX_K]> {
    mean_log_radii_from(what, white, queries, kmax, offset, 0)
}

/// [`mean_log_radii_of`] for k = from + 1..=kmax only (the entries before are 0):
/// the estimate needs only its own k, and the logarithms are most of the cost
/// after the search. Each entry is the same sum in the same order, so the same bits.
fn mean_log_radii_from<const D: usize>(
    what: &str,
    white: &[[f64; D]],
    queries: usize,
    kmax: usize,
    offset: usize,
    from: usize,
) -> Result<[f64; MAX_K]> {
    let n = white.len();
    let q = queries.clamp(1, n.max(1));
    check_k(what, kmax)?;
    if n < kmax + 2 {
        return Err(Error::input(
            what,
            format!("{n} particles; the k-NN estimate with k = {kmax} needs at least k + 2"),
        ));
    }
    // The point itself excluded: entry j is the (j+1)-th nearest other point
    // (duplicates included).
    let mut sum = [0.0; MAX_K];
    for (i, d2) in super::neighbours::nearest_sq_distances_of(white, q, kmax)
        .iter()
        .enumerate()
    {
        // ln of the nearest distance is finite exactly when 0 < d2 < inf.
        if !(d2[0] > 0.0 && d2[0].is_finite()) {
            return Err(Error::input(
                what,
                format!(
                    "particle {} is duplicated (zero distance to its nearest neighbour)",
                    offset + i
                ),
            ));
        }
        for j in from..kmax {
            sum[j] += 0.5 * d2[j].ln();
        }
    }
    for s in sum.iter_mut().take(kmax) {
        *s /= q as f64;
    }
    Ok(sum)
}

/// J_raw = H(N(0, I_d)) - H_hat for k = 1..=kmax from the mean log radii of n
/// whitened points (entries past kmax are 0).
pub fn raw_from_radii(d: usize, n: usize, mean_ln_r: &[f64; MAX_K], kmax: usize) -> [f64; MAX_K] {
    let mut out = [0.0; MAX_K];
    let base = gaussian_entropy(d) - digamma(n as f64) - ln_unit_ball(d);
    for k in 1..=kmax.min(MAX_K) {
        out[k - 1] = base + digamma(k as f64) - d as f64 * mean_ln_r[k - 1];
    }
    out
}

/// An error naming a particle whose state repeats another's exactly (a zero k-NN
/// distance wherever it is a query or a neighbour of one), for finite states. Equal
/// states have equal bit patterns once -0 is read as +0: the particles go, in index
/// order, into an open-addressing table keyed by a 64-bit hash of those bits, and a
/// particle is compared whole only with the earlier ones of equal hash. O(n), a small
/// part of a search (a sort of the hashes took a tenth of it). The first particle
/// that finds its state already in the table is the repeat of lowest index; it is
/// named with the first particle of that state.
fn check_distinct(what: &str, points: &[Vec6]) -> Result<()> {
    let hash = |p: &Vec6| {
        p.iter().fold(0x243f_6a88_85a3_08d3_u64, |h, &v| {
            // + 0.0 turns -0 into +0, which compares equal to it.
            (h.rotate_left(23) ^ (v + 0.0).to_bits()).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        })
    };
    // At most half full, so a probe sequence is short; the top bits of the
    // multiplicative hash pick the slot.
    let bits = (2 * points.len())
        .max(16)
        .next_power_of_two()
        .trailing_zeros();
    let mask = (1usize << bits) - 1;
    const EMPTY: u32 = u32::MAX;
    let mut table = vec![(0u64, EMPTY); mask + 1];
    for (i, p) in points.iter().enumerate() {
        let h = hash(p);
        let mut slot = (h >> (64 - bits)) as usize;
        loop {
            let (hs, a) = table[slot];
            if a == EMPTY {
                table[slot] = (h, i as u32);
                break;
            }
            if hs == h && points[a as usize] == *p {
                return Err(Error::input(
                    what,
                    format!(
                        "particle {i} is duplicated (zero distance to its nearest neighbour, \
                         particle {a})"
                    ),
                ));
            }
            slot = (slot + 1) & mask;
        }
    }
    Ok(())
}

fn check_k(what: &str, k: usize) -> Result<()> {
    if (1..=MAX_K).contains(&k) {
        Ok(())
    } else {
        Err(Error::input(
            what,
            format!("k = {k} must be in 1..={MAX_K}"),
        ))
    }
}

/// The uncalibrated estimate J_raw of a cloud for one k, its first
/// [`queries`] particles the queries; `offset` is the index of its first particle
/// (for errors).
pub fn raw_kld<const D: usize>(
    what: &str,
    points: &[SVector<f64, D>],
    k: usize,
    offset: usize,
) -> Result<f64> {
    check_k(what, k)?;
    let white = whiten(what, points)?;
    let r = mean_log_radii_from(what, &white, queries(points.len()), k, offset, k - 1)?;
    Ok(raw_from_radii(D, points.len(), &r, k)[k - 1])
}

/// How the estimator's Gaussian bias is removed.
#[derive(Debug, Clone, Copy)]
pub enum Calibration<'a> {
    /// The measured bias b(M, k) of exactly Gaussian clouds.
    Table,
    /// An exactly Gaussian twin of the cloud from the same random draws, particle for
    /// particle (same length and order).
    Twin(&'a [Vec6]),
}

/// Which calibration an estimate used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CalibrationKind {
    Table,
    Twin,
}

impl CalibrationKind {
    /// The name reports give it: `table` or `twin`.
    pub fn name(self) -> &'static str {
        match self {
            CalibrationKind::Table => "table",
            CalibrationKind::Twin => "twin",
        }
    }
}

/// The estimate of J = KL(pi || N_pi) for one cloud.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NonGaussian {
    /// J_hat = J_raw - c (nats); slightly negative values are sampling noise.
    pub kld: f64,
    /// Its standard error (nats), from the sub-blocks.
    pub se: f64,
    /// Degrees of freedom of `se` (BLOCKS - 1).
    pub dof: u32,
    /// J_raw of the whole cloud.
    pub raw: f64,
    /// The calibration c subtracted.
    pub calibration: f64,
    pub kind: CalibrationKind,
    /// Particles used.
    pub points: usize,
    pub k: usize,
}

impl NonGaussian {
    /// The upper (1 - p) quantile of the estimate's Student-t error: J lies below
    /// kld + t se with probability 1 - p (and above kld - t se likewise).
    pub fn t_quantile(&self, p: f64) -> Result<f64> {
        student_t_upper_quantile(p, self.dof)
    }
}

/// Smallest cloud the estimator takes for a given k.
pub fn min_points(k: usize) -> usize {
    BLOCKS * (k + 2).max(8)
}

/// Estimate J for a cloud of 6-D states (k-NN with `k`, calibrated by `cal`).
/// `what` names the cloud in errors (e.g. "particle cloud at node 12").
pub fn non_gaussian(
    what: &str,
    cloud: &[Vec6],
    k: usize,
    cal: Calibration<'_>,
) -> Result<NonGaussian> {
    check_k(what, k)?;
    let m = cloud.len();
    if m < min_points(k) {
        return Err(Error::input(
            what,
            format!(
                "{m} particles; the estimate with k = {k} needs at least {} ({BLOCKS} blocks \
                 of {})",
                min_points(k),
                (k + 2).max(8)
            ),
        ));
    }
    let twin_what = format!("{what} (Gaussian twin)");
    if let Calibration::Twin(t) = cal {
        if t.len() != m {
            return Err(Error::input(
                &twin_what,
                format!("{} particles for the cloud's {m}", t.len()),
            ));
        }
    }
    // Not every particle is a query: a repeated one is found here, not by its radius.
    // Non-finite states are named first, as the whitening names them.
    let finite = |c: &[Vec6]| c.iter().all(|p| p.iter().all(|v| v.is_finite()));
    if finite(cloud) {
        check_distinct(what, cloud)?;
    }
    if let Calibration::Twin(t) = cal {
        if finite(t) && t != cloud {
            check_distinct(&twin_what, t)?;
        }
    }
    // The whole cloud and the blocks: independent estimates, computed in parallel.
    let bounds: Vec<(usize, usize)> = (0..BLOCKS)
        .map(|b| (b * m / BLOCKS, (b + 1) * m / BLOCKS))
        .collect();
    let ranges: Vec<(usize, usize)> = std::iter::once((0, m)).chain(bounds).collect();
    // A twin identical to the cloud (the first node, before any dynamics) calibrates
    // each estimate to exactly 0: its estimates are the cloud's own, not recomputed.
    let same = matches!(cal, Calibration::Twin(t) if t == cloud);
    let est: Vec<Result<(f64, f64)>> = ranges
        .par_iter()
        .map(|&(a, b)| {
            let raw = raw_kld(what, &cloud[a..b], k, a)?;
            let c = match cal {
                Calibration::Table => super::knn_table::gaussian_bias(b - a, k)?,
                Calibration::Twin(_) if same => raw,
                Calibration::Twin(t) => raw_kld(&twin_what, &t[a..b], k, a)?,
            };
            Ok((raw, c))
        })
        .collect();
    let mut est = est.into_iter();
    let (raw, calibration) = est.next().unwrap_or(Ok((0.0, 0.0)))?;
    let blocks: Vec<f64> = est
        .map(|r| r.map(|(raw, c)| raw - c))
        .collect::<Result<_>>()?;
    let mean = blocks.iter().sum::<f64>() / BLOCKS as f64;
    let var = blocks.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (BLOCKS - 1) as f64;
    Ok(NonGaussian {
        kld: raw - calibration,
        se: (var / BLOCKS as f64).sqrt(),
        dof: (BLOCKS - 1) as u32,
        raw,
        calibration,
        kind: match cal {
            Calibration::Table => CalibrationKind::Table,
            Calibration::Twin(_) => CalibrationKind::Twin,
        },
        points: m,
        k,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::entropy::special::ln_gamma;
    use rand::{RngExt, SeedableRng};
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// The duplicate check against the pairwise definition: on clouds drawn from a
    /// few lattice values (many repeats, zeros of either sign), the repeat of lowest
    /// index and the first particle of its state, or none.
    #[test]
    fn duplicates_are_found_as_the_pairwise_comparison_finds_them() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(41);
        for trial in 0..200 {
            let n = rng.random_range(2..400);
            let levels = rng.random_range(2..7);
            let pts: Vec<Vec6> = (0..n)
                .map(|_| {
                    Vec6::from_fn(|_, _| {
                        let v = f64::from(rng.random_range(0..levels)) - 1.0;
                        if v == 0.0 && rng.random_range(0..2) == 1 {
                            -0.0
                        } else {
                            v
                        }
                    })
                })
                .collect();
            let expected = (1..n).find_map(|b| (0..b).find(|&a| pts[a] == pts[b]).map(|a| (b, a)));
            let got = check_distinct("cloud", &pts);
            match expected {
                None => assert!(got.is_ok(), "trial {trial}: {got:?}"),
                Some((b, a)) => {
                    let e = got.expect_err("a repeat").to_string();
                    let want = format!("particle {b} is duplicated");
                    let first = format!("particle {a})");
                    assert!(
                        e.contains(&want) && e.contains(&first),
                        "trial {trial}: {e}"
                    );
                }
            }
        }
    }

    /// A fixed, badly scaled, correlated linear map (position ~1e-3, velocity ~1e-5):
    /// whitening must undo it.
    fn mix(z: &Vec6) -> Vec6 {
        let a = SMatrix::<f64, 6, 6>::from_fn(|i, j| {
            if i >= j {
                1.0 + (i + j) as f64 * 0.2
            } else {
                0.1 * (j - i) as f64
            }
        });
        let s = Vec6::new(1e-3, 1e-3, 1e-3, 1e-5, 1e-5, 1e-5);
        (a * z).component_mul(&s) + Vec6::new(0.8, 0.0, 0.0, 0.0, 0.5, 0.0)
    }

    fn cloud(seed: u64, n: usize, coord: impl Fn(&mut Xoshiro256PlusPlus) -> f64) -> Vec<Vec6> {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..n)
            .map(|_| mix(&Vec6::from_fn(|_, _| coord(&mut rng))))
            .collect()
    }

    fn normal(r: &mut Xoshiro256PlusPlus) -> f64 {
        StandardNormal.sample(r)
    }

    /// Unit-variance Laplace: b = 1/sqrt 2.
    fn laplace(r: &mut Xoshiro256PlusPlus) -> f64 {
        let u: f64 = r.random::<f64>() - 0.5;
        -std::f64::consts::FRAC_1_SQRT_2 * u.signum() * (1.0 - 2.0 * u.abs()).ln()
    }

    /// Student t with 5 degrees of freedom.
    fn student5(r: &mut Xoshiro256PlusPlus) -> f64 {
        let z: f64 = StandardNormal.sample(r);
        let chi2: f64 = (0..5)
            .map(|_| {
                let g: f64 = StandardNormal.sample(r);
                g * g
            })
            .sum();
        z / (chi2 / 5.0).sqrt()
    }

    fn mean_sd(v: &[f64]) -> (f64, f64) {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
        (m, var.sqrt())
    }

    #[test]
    fn gaussian_clouds_give_zero_within_the_reported_standard_error() {
        // 30 clouds of 1500 exact Gaussian draws (correlated, badly scaled): the mean
        // estimate is 0 within 4 of its standard errors, and the reported standard
        // error is honest: its mean square matches the replicas' variance within the
        // sampling error of 30 variances (and of the 8-block estimates), a factor 1.6.
        let est: Vec<NonGaussian> = (0..30)
            .map(|s| {
                non_gaussian(
                    "cloud",
                    &cloud(100 + s, 1500, normal),
                    5,
                    Calibration::Table,
                )
                .unwrap()
            })
            .collect();
        let j: Vec<f64> = est.iter().map(|e| e.kld).collect();
        let (m, sd) = mean_sd(&j);
        assert!(
            m.abs() < 4.0 * sd / (j.len() as f64).sqrt(),
            "mean {m}, sd {sd}"
        );
        let ms_se = est.iter().map(|e| e.se * e.se).sum::<f64>() / est.len() as f64;
        let ratio = ms_se.sqrt() / sd;
        assert!(
            (0.6..1.6).contains(&ratio),
            "reported se {} vs spread {sd}",
            ms_se.sqrt()
        );
        // Without the calibration the estimate would be visibly off: b(1500, 5) > 0.05.
        assert!(est[0].calibration > 0.05, "{}", est[0].calibration);
        assert_eq!((est[0].points, est[0].dof, est[0].k), (1500, 7, 5));
    }

    /// The mean estimate over `reps` clouds and its standard error.
    fn replicas(reps: u64, n: usize, coord: fn(&mut Xoshiro256PlusPlus) -> f64) -> (f64, f64) {
        let j: Vec<f64> = (0..reps)
            .map(|s| {
                non_gaussian("cloud", &cloud(500 + s, n, coord), 5, Calibration::Table)
                    .unwrap()
                    .kld
            })
            .collect();
        let (m, sd) = mean_sd(&j);
        (m, sd / (reps as f64).sqrt())
    }

    #[test]
    fn product_laws_match_their_closed_form_negentropy() {
        let h_gauss = 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln();
        // Laplace, unit variance: h = 1 + ln(2b), b = 1/sqrt 2.
        let laplace_j = 6.0 * (h_gauss - 1.0 - std::f64::consts::SQRT_2.ln());
        // Student t_5: h = 3 (psi(3) - psi(5/2)) + ln(sqrt 5 B(5/2, 1/2)), variance 5/3.
        let nu: f64 = 5.0;
        let ln_beta = ln_gamma(nu / 2.0) + ln_gamma(0.5) - ln_gamma((nu + 1.0) / 2.0);
        let h_t = (nu + 1.0) / 2.0 * (digamma((nu + 1.0) / 2.0) - digamma(nu / 2.0))
            + 0.5 * nu.ln()
            + ln_beta;
        let t_j = 6.0 * (h_gauss + 0.5 * (nu / (nu - 2.0)).ln() - h_t);
        assert!(
            (laplace_j - 0.4338).abs() < 1e-3 && (t_j - 0.2811).abs() < 1e-3,
            "{laplace_j} {t_j}"
        );
        // The calibration removes the Gaussian bias only: for a non-Gaussian law the
        // estimator keeps a bias of its own, of either sign, which shrinks as the cloud
        // grows. Measured (mean of 4 clouds of 4000, every particle a query): Laplace
        // 0.428 (J = 0.434), t_5 0.298 (J = 0.281); both within 10% of J. For the
        // Laplace product the error at 1000 particles (0.40) is larger than at 4000.
        for (name, coord, want) in [
            (
                "Laplace",
                laplace as fn(&mut Xoshiro256PlusPlus) -> f64,
                laplace_j,
            ),
            ("t_5", student5, t_j),
        ] {
            let (big, se) = replicas(4, 4000, coord);
            assert!(
                (big - want).abs() < 0.1 * want + 3.0 * se,
                "{name}: {big} ± {se} vs {want}"
            );
            if name == "Laplace" {
                let (small, _) = replicas(6, 1000, coord);
                assert!(
                    (want - big).abs() < (want - small).abs(),
                    "the error must shrink with M ({small} at 1000, {big} at 4000, J = {want})"
                );
            }
        }
    }

    #[test]
    fn the_estimate_is_affine_invariant() {
        // A rotated, sheared and shifted Laplace product has the same J: the whitened
        // clouds differ by a rotation only, so the radii agree to rounding.
        let base = cloud(7, 1200, laplace);
        let q = nalgebra::QR::new(SMatrix::<f64, 6, 6>::from_fn(|i, j| {
            ((i * 5 + j * 3) % 7) as f64 - 3.0 + if i == j { 4.0 } else { 0.0 }
        }))
        .q();
        let moved: Vec<Vec6> = base
            .iter()
            .map(|x| q * (x * 1e3) + Vec6::repeat(2.0))
            .collect();
        let a = non_gaussian("a", &base, 5, Calibration::Table).unwrap();
        let b = non_gaussian("b", &moved, 5, Calibration::Table).unwrap();
        assert!(
            (a.kld - b.kld).abs() < 1e-9 && (a.se - b.se).abs() < 1e-9,
            "{a:?} {b:?}"
        );
        assert!(a.kld > 0.2, "{a:?}");
    }

    #[test]
    fn a_gaussian_twin_from_the_same_draws_cancels_most_of_the_noise() {
        // The cloud: a mildly non-Gaussian map of Gaussian draws Z; the twin: Z itself
        // (mixed the same way). Its estimate agrees with the table's within their
        // errors, with a standard error at least twice smaller (a variance cut by
        // three quarters); an identical twin gives exactly 0. With a quarter of the
        // particles as queries, 2000 of them put this bend at 2.6 standard errors
        // (0.072 +- 0.028), 4000 beyond 3.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let z: Vec<Vec6> = (0..4000)
            .map(|_| Vec6::from_fn(|_, _| normal(&mut rng)))
            .collect();
        let bend = |v: &Vec6| {
            let mut w = *v;
            w[1] += 0.3 * v[0] * v[0];
            w[4] += 0.2 * v[3] * v[0];
            mix(&w)
        };
        let x: Vec<Vec6> = z.iter().map(bend).collect();
        let twin: Vec<Vec6> = z.iter().map(mix).collect();
        let t = non_gaussian("x", &x, 5, Calibration::Twin(&twin)).unwrap();
        let b = non_gaussian("x", &x, 5, Calibration::Table).unwrap();
        assert_eq!(t.kind, CalibrationKind::Twin);
        assert!(t.se < b.se / 2.0, "twin se {} vs table se {}", t.se, b.se);
        assert!(
            (t.kld - b.kld).abs() < 3.0 * b.se.hypot(t.se),
            "{t:?} vs {b:?}"
        );
        assert!(t.kld > 3.0 * t.se, "{t:?}");
        let same = non_gaussian("z", &twin, 5, Calibration::Twin(&twin)).unwrap();
        assert_eq!((same.kld, same.se), (0.0, 0.0));
    }

    #[test]
    fn with_a_twin_the_reported_standard_error_matches_the_spread_over_seeds() {
        // 24 bent clouds of 2000 Gaussian draws, each with its twin (the draws mixed
        // alone): the root mean square of the reported standard error matches the
        // replicas' spread within the sampling error of 24 variances and of the
        // 8-block estimates, a factor 1.6, as for the table above.
        let bend = |v: &Vec6| {
            let mut w = *v;
            w[1] += 0.3 * v[0] * v[0];
            mix(&w)
        };
        let est: Vec<NonGaussian> = (0..24)
            .map(|s| {
                let mut rng = Xoshiro256PlusPlus::seed_from_u64(700 + s);
                let z: Vec<Vec6> = (0..2000)
                    .map(|_| Vec6::from_fn(|_, _| normal(&mut rng)))
                    .collect();
                let x: Vec<Vec6> = z.iter().map(bend).collect();
                let twin: Vec<Vec6> = z.iter().map(mix).collect();
                non_gaussian("x", &x, 5, Calibration::Twin(&twin)).unwrap()
            })
            .collect();
        let j: Vec<f64> = est.iter().map(|e| e.kld).collect();
        let (m, sd) = mean_sd(&j);
        let rms_se = (est.iter().map(|e| e.se * e.se).sum::<f64>() / est.len() as f64).sqrt();
        assert!(
            (0.6..1.6).contains(&(rms_se / sd)),
            "reported se {rms_se} vs spread {sd} (mean {m})"
        );
        assert!(m > 4.0 * sd / (j.len() as f64).sqrt(), "mean {m}, sd {sd}");
    }

    #[test]
    fn the_forward_substitution_is_nalgebras_to_the_bit() {
        // Random well- and ill-conditioned lower-triangular factors and right-hand
        // sides over many magnitudes: every solution bit for bit that of nalgebra's
        // generic triangular solve.
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(21);
        let mut checked = 0;
        for _ in 0..2000 {
            let scale = 10f64.powi(rng.random_range(-8..8));
            let l = SMatrix::<f64, 6, 6>::from_fn(|i, j| match i.cmp(&j) {
                std::cmp::Ordering::Less => 0.0,
                std::cmp::Ordering::Equal => 1e-6 + rng.random::<f64>(),
                std::cmp::Ordering::Greater => normal(&mut rng),
            });
            let z = Vec6::from_fn(|_, _| scale * normal(&mut rng));
            let want = l.solve_lower_triangular(&z).unwrap();
            let cols: [[f64; 6]; 6] = std::array::from_fn(|i| std::array::from_fn(|j| l[(j, i)]));
            let got = forward_substitute(&cols, std::array::from_fn(|i| z[i]));
            for i in 0..6 {
                assert_eq!(got[i].to_bits(), want[i].to_bits(), "{l} {z}");
            }
            checked += 1;
        }
        assert_eq!(checked, 2000);
        // And the whitened clouds themselves, against the same solve applied to the
        // cloud's own factor: whiten's output for the correlated, badly scaled cloud.
        let c = cloud(4, 3000, laplace);
        let w = whiten("c", &c).unwrap();
        let n = c.len() as f64;
        let mean = c.iter().fold(Vec6::zeros(), |a, p| a + p) / n;
        let mut cov = SMatrix::<f64, 6, 6>::zeros();
        for p in &c {
            let d = p - mean;
            cov += d * d.transpose();
        }
        cov /= n - 1.0;
        let sd = Vec6::from_fn(|i, _| cov[(i, i)].sqrt());
        let corr = SMatrix::<f64, 6, 6>::from_fn(|i, j| cov[(i, j)] / (sd[i] * sd[j]));
        let l = nalgebra::Cholesky::new(corr).unwrap().l();
        for (p, y) in c.iter().zip(&w) {
            let want = l
                .solve_lower_triangular(&(p - mean).component_div(&sd))
                .unwrap();
            for i in 0..6 {
                assert_eq!(y[i].to_bits(), want[i].to_bits());
            }
        }
    }

    #[test]
    fn the_radius_of_one_k_alone_is_the_all_k_mean_to_the_bit() {
        // The scan (4000 points) and the tree (16384), the first quarter the queries:
        // the k-th mean taken alone equals the k-th of all k's means, bit for bit, and
        // the earlier entries are left 0.
        for n in [4000, 16384] {
            let white = whiten("c", &cloud(91, n, laplace)).unwrap();
            let q = queries(n);
            let all = mean_log_radii_of("c", &white, q, 5, 0).unwrap();
            for k in 1..=5 {
                let alone = mean_log_radii_from("c", &white, q, k, 0, k - 1).unwrap();
                assert_eq!(alone[k - 1].to_bits(), all[k - 1].to_bits(), "n {n}, k {k}");
                assert!(alone[..k - 1].iter().all(|&r| r == 0.0));
            }
        }
        // A repeated query point is named alike by both.
        let mut pts = cloud(92, 400, normal);
        pts[7] = pts[3];
        let white = whiten("c", &pts).unwrap();
        let e1 = mean_log_radii_of("c", &white, 100, 5, 10)
            .unwrap_err()
            .to_string();
        let e2 = mean_log_radii_from("c", &white, 100, 5, 10, 4)
            .unwrap_err()
            .to_string();
        assert_eq!(e1, e2);
        assert!(e1.contains("particle 13 is duplicated"), "{e1}");
    }

    #[test]
    fn the_estimate_is_the_same_bits_whatever_the_thread_count() {
        let c = cloud(11, 3000, student5);
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| non_gaussian("c", &c, 4, Calibration::Table).unwrap())
        };
        let one = run(1);
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
    }

    #[test]
    fn bad_clouds_are_errors_that_name_the_cloud_and_the_fault() {
        let good = cloud(5, 400, normal);
        assert!(non_gaussian("cloud at node 4", &good, 5, Calibration::Table).is_ok());
        let err = |c: &[Vec6], cal: Calibration<'_>| {
            non_gaussian("cloud at node 4", c, 5, cal)
                .unwrap_err()
                .to_string()
        };
        let mut nan = good.clone();
        nan[17][3] = f64::NAN;
        let e = err(&nan, Calibration::Table);
        assert!(
            e.contains("cloud at node 4") && e.contains("particle 17") && e.contains("not finite"),
            "{e}"
        );
        let mut inf = good.clone();
        inf[250][0] = f64::INFINITY;
        assert!(err(&inf, Calibration::Table).contains("particle 250"));
        let e = err(&good[..60], Calibration::Table);
        assert!(
            e.contains("60 particles") && e.contains("at least 64"),
            "{e}"
        );
        let mut dup = good.clone();
        dup[301] = dup[300];
        let e = err(&dup, Calibration::Table);
        assert!(
            e.contains("duplicated") && e.contains("particle 301") && e.contains("particle 300"),
            "{e}"
        );
        // Of several repeats the lowest is named; -0 repeats +0.
        let mut dups = good.clone();
        dups[390] = dups[12];
        dups[200] = dups[3];
        dups[350] = dups[3];
        dups[120][4] = 0.0;
        dups[77] = dups[120];
        dups[77][4] = -0.0;
        let e = err(&dups, Calibration::Table);
        assert!(
            e.contains("particle 120 is duplicated") && e.contains("particle 77)"),
            "{e}"
        );
        dups[120] = good[120];
        let e = err(&dups, Calibration::Table);
        assert!(
            e.contains("particle 200 is duplicated") && e.contains("particle 3)"),
            "{e}"
        );
        let mut flat = good.clone();
        for p in &mut flat {
            p[2] = 0.25;
        }
        let e = err(&flat, Calibration::Table);
        assert!(
            e.contains("singular covariance") && e.contains("coordinate 2"),
            "{e}"
        );
        let plane: Vec<Vec6> = good
            .iter()
            .map(|p| {
                let mut q = *p;
                q[5] = 2.0 * p[0] - p[1];
                q
            })
            .collect();
        assert!(err(&plane, Calibration::Table).contains("hyperplane"));
        let e = err(&good, Calibration::Twin(&good[..399]));
        assert!(e.contains("Gaussian twin") && e.contains("399"), "{e}");
        let mut bad_twin = good.clone();
        bad_twin[9][1] = f64::NAN;
        let e = err(&good, Calibration::Twin(&bad_twin));
        assert!(
            e.contains("Gaussian twin") && e.contains("particle 9"),
            "{e}"
        );
        assert!(non_gaussian("c", &good, 0, Calibration::Table).is_err());
        assert!(non_gaussian("c", &good, MAX_K + 1, Calibration::Table).is_err());
    }
}
