//! The Gaussian bias b(n, k) of the k-NN estimate J_raw ([`super::knn`]): its mean over
//! exactly Gaussian clouds of n points in 6 dimensions, whitened by their own moments
//! (it depends on n and k only, see [`super::knn`]).
//!
//! The table holds b and the spread sd of one estimate at n = round(8 * 2^(j/4)),
//! j = 0..=52 (8 to 65536 points, a quarter octave apart), k = 1..=10, each the mean of
//! [`REPLICAS`] independent seeded clouds, so its own standard error is sd / 10. It
//! was made by
//!
//! ```text
//! cargo run --release --example knn_calibration > src/entropy/knn_table_data.rs
//! ```
//!
//! and `knn_table_matches_fresh_gaussian_clouds` (below) checks it off the grid
//! against new clouds. Between grid points b is interpolated linearly in ln n
//! (b changes by at most 0.02 per quarter octave, at the smallest n; the
//! interpolation error is below the table's own).

use crate::error::{Error, Result};

include!("knn_table_data.rs");

/// Points of the largest cloud in the table.
pub const MAX_POINTS: usize = 65536;

/// The grid's n for index j.
pub fn grid_n(j: usize) -> usize {
    (8.0 * 2f64.powf(j as f64 / 4.0)).round() as usize
}

/// Grid points of the table.
pub const GRID: usize = 53;

fn lookup(table: &[[f64; 10]; GRID], n: usize, k: usize, what: &str) -> Result<f64> {
    if !(1..=10).contains(&k) {
        return Err(Error::input(what, format!("k = {k} is not in 1..=10")));
    }
    if !(grid_n(0)..=MAX_POINTS).contains(&n) || n < k + 2 {
        return Err(Error::input(
            what,
            format!(
                "no calibration for {n} points with k = {k}: the table covers {} to {MAX_POINTS} \
                 points, and at least k + 2",
                grid_n(0).max(k + 2)
            ),
        ));
    }
    // j = 4 log2(n / 8), bracketed by the grid.
    let x = 4.0 * (n as f64 / 8.0).log2();
    let j = (x.floor() as usize).min(GRID - 2);
    let (n0, n1) = (grid_n(j) as f64, grid_n(j + 1) as f64);
    let (b0, b1) = (table[j][k - 1], table[j + 1][k - 1]);
    let w = ((n as f64).ln() - n0.ln()) / (n1.ln() - n0.ln());
    let v = if w <= 0.0 {
        b0
    } else if w >= 1.0 {
        b1
    } else if b0.is_nan() {
        // Below the first valid grid point for this k: the next one.
        b1
    } else {
        b0 + w * (b1 - b0)
    };
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Error::input(
            what,
            format!("no calibration for {n} points with k = {k}"),
        ))
    }
}

/// b(n, k): the mean of J_raw over exactly Gaussian clouds of n points.
pub fn gaussian_bias(n: usize, k: usize) -> Result<f64> {
    lookup(&BIAS, n, k, "k-NN calibration")
}

/// The spread (standard deviation) of one J_raw over exactly Gaussian clouds.
pub fn gaussian_spread(n: usize, k: usize) -> Result<f64> {
    lookup(&SPREAD, n, k, "k-NN calibration")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::entropy::knn::{mean_log_radii, raw_from_radii, whiten};
    use crate::linalg::Vec6;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn knn_table_matches_fresh_gaussian_clouds() {
        assert_eq!(REPLICAS, 100);
        assert_eq!((grid_n(0), grid_n(GRID - 1)), (8, MAX_POINTS));
        // Off the grid, new seeds: the mean of 40 raw estimates agrees with the
        // interpolated table within 4 combined standard errors (the replicas' and the
        // table's own, a tenth of the spread), for several k; the spread within 40%.
        for n in [300usize, 1500] {
            let reps = 40;
            let mut raws = Vec::new();
            for r in 0..reps {
                let mut rng = Xoshiro256PlusPlus::seed_from_u64(0xfeed_0000 + (n * 100 + r) as u64);
                let c: Vec<Vec6> = (0..n)
                    .map(|_| Vec6::from_fn(|_, _| StandardNormal.sample(&mut rng)))
                    .collect();
                let w = whiten("c", &c).unwrap();
                raws.push(raw_from_radii(
                    6,
                    n,
                    &mean_log_radii("c", &w, 10, 0).unwrap(),
                    10,
                ));
            }
            for k in [1usize, 5, 10] {
                let v: Vec<f64> = raws.iter().map(|r| r[k - 1]).collect();
                let m = v.iter().sum::<f64>() / reps as f64;
                let sd =
                    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (reps - 1) as f64).sqrt();
                let (b, s) = (gaussian_bias(n, k).unwrap(), gaussian_spread(n, k).unwrap());
                let se = (sd * sd / reps as f64 + s * s / REPLICAS as f64).sqrt();
                assert!(
                    (m - b).abs() < 4.0 * se,
                    "n={n} k={k}: {m} vs table {b} (se {se})"
                );
                assert!(
                    (sd / s - 1.0).abs() < 0.4,
                    "n={n} k={k}: spread {sd} vs table {s}"
                );
            }
        }
    }

    #[test]
    fn the_table_refuses_what_it_does_not_cover() {
        assert!(gaussian_bias(7, 5).is_err());
        assert!(gaussian_bias(MAX_POINTS + 1, 5).is_err());
        assert!(gaussian_bias(10, 10).is_err());
        assert!(gaussian_bias(1000, 0).is_err() && gaussian_bias(1000, 11).is_err());
        // Exactly on the grid, the entry itself.
        assert_eq!(gaussian_bias(grid_n(20), 5).unwrap(), BIAS[20][4]);
        assert_eq!(gaussian_bias(MAX_POINTS, 3).unwrap(), BIAS[GRID - 1][2]);
        // Between grid points, between the entries.
        let (a, b) = (BIAS[30][4], BIAS[31][4]);
        let mid = gaussian_bias((grid_n(30) + grid_n(31)) / 2, 5).unwrap();
        assert!(mid >= a.min(b) && mid <= a.max(b));
    }
}
