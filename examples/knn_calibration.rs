//! Makes the table of `entropy::knn_table`: the mean and spread of the raw k-NN
//! estimate J_raw over exactly Gaussian clouds, for n = round(8 * 2^(j/4)) points
//! (j = 0..=52) and k = 1..=10, each from `REPLICAS` seeded clouds. Prints Rust.
//!
//!     cargo run --release --example knn_calibration > src/entropy/knn_table_data.rs
//!
//! About 10 minutes on 2 cores (the 65536-point clouds dominate).

use klguard::entropy::knn::{mean_log_radii, raw_from_radii, whiten, MAX_K};
use klguard::entropy::knn_table::{grid_n, GRID};
use klguard::linalg::Vec6;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

const REPLICAS: usize = 100;
const KMAX: usize = 10;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    assert_eq!(MAX_K, KMAX);
    let mut bias = Vec::new();
    let mut spread = Vec::new();
    for j in 0..GRID {
        let n = grid_n(j);
        let kmax = KMAX.min(n - 2);
        let mut sum = [0.0; KMAX];
        let mut sum2 = [0.0; KMAX];
        for r in 0..REPLICAS {
            let mut rng =
                Xoshiro256PlusPlus::seed_from_u64(0x6b6e_6e00_0000 + (j as u64) * 1000 + r as u64);
            let cloud: Vec<Vec6> = (0..n)
                .map(|_| Vec6::from_fn(|_, _| StandardNormal.sample(&mut rng)))
                .collect();
            let w = whiten("calibration cloud", &cloud)?;
            let raw = raw_from_radii(
                6,
                n,
                &mean_log_radii("calibration cloud", &w, kmax, 0)?,
                kmax,
            );
            for k in 0..kmax {
                sum[k] += raw[k];
                sum2[k] += raw[k] * raw[k];
            }
        }
        let rf = REPLICAS as f64;
        let mut b = [f64::NAN; KMAX];
        let mut s = [f64::NAN; KMAX];
        for k in 0..kmax {
            let m = sum[k] / rf;
            b[k] = m;
            s[k] = ((sum2[k] - rf * m * m) / (rf - 1.0)).max(0.0).sqrt();
        }
        eprintln!("n = {n}: b(k=5) = {:.5}, sd {:.5}", b[4], s[4]);
        bias.push(b);
        spread.push(s);
    }
    let fmt = |rows: &[[f64; KMAX]]| -> String {
        rows.iter()
            .enumerate()
            .map(|(j, r)| {
                let cells: Vec<String> = r
                    .iter()
                    .map(|v| {
                        if v.is_nan() {
                            "f64::NAN".to_string()
                        } else {
                            format!("{v:.6e}")
                        }
                    })
                    .collect();
                format!("    // n = {}\n    [{}],\n", grid_n(j), cells.join(", "))
            })
            .collect()
    };
    println!("// Made by `cargo run --release --example knn_calibration`; see knn_table.rs.");
    println!();
    println!("/// Replicas behind each entry.");
    println!("pub const REPLICAS: usize = {REPLICAS};");
    println!();
    println!("/// Mean of J_raw over Gaussian clouds, by grid point and k - 1 (NaN: n < k + 2).");
    println!("#[rustfmt::skip]");
    println!("const BIAS: [[f64; 10]; GRID] = [\n{}];", fmt(&bias));
    println!();
    println!("/// Standard deviation of one J_raw over Gaussian clouds, same layout.");
    println!("#[rustfmt::skip]");
    println!("const SPREAD: [[f64; 10]; GRID] = [\n{}];", fmt(&spread));
    Ok(())
}
