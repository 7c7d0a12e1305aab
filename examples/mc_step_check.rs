//! The measurements behind the Monte Carlo step size and its consistency with the
//! plan, on the real plans of both paper scenarios:
//!
//! 1. the discretization mismatch between the SDP's P_k (first-order-hold control)
//!    and the covariance the causal policy u = K(t)(x - mu(t)) produces under the
//!    linearized dynamics ([`klguard::steering::closed_loop`]);
//! 2. the change of every node's mean and covariance when the step is halved, on the
//!    same Brownian paths (s substeps whose increments sum two draws against 2s
//!    substeps of one draw), nonlinear dynamics, in standard errors of the finer run,
//!    at N = 4000 and at a larger N (default 64000, first argument), for the
//!    coarse substep counts s given as the second argument (default 1,2,4,8);
//! 3. the drift's own truncation error without the noise: the means of noise-free
//!    particles at s substeps against 8 s, in standard errors of a million-particle
//!    run (a bias, so it grows as sqrt(N) in standard errors; RK4 at 4 substeps:
//!    0.01 % and 0.03 % for the two scenarios).
//!
//! `cargo run --release --example mc_step_check [-- N_LARGE [S,S,...]]`

use klguard::linalg::{Mat6, Vec3};
use klguard::montecarlo::{run, McConfig, NodeStats};
use klguard::scenario::Scenario;
use klguard::steering::closed_loop::{covariances, relative_mismatch};
use klguard::steering::planner::plan_with;
use klguard::steering::sdp::SdpOptions;
use klguard::steering::Plan;

const SCENARIOS: [(&str, &str); 2] = [
    (
        "paper-sigma5e-6",
        include_str!("../scenarios/paper-sigma5e-6.toml"),
    ),
    (
        "paper-sigma1e-6",
        include_str!("../scenarios/paper-sigma1e-6.toml"),
    ),
];

/// Wishart standard error of entry (i, j) of a sample covariance of n draws from P.
fn se_cov(p: &Mat6, i: usize, j: usize, n: f64) -> f64 {
    ((p[(i, i)] * p[(j, j)] + p[(i, j)] * p[(i, j)]) / (n - 1.0)).sqrt()
}

/// Largest |a - b| over nodes and entries in standard errors of b: (means, covariances).
fn max_z(a: &[NodeStats], b: &[NodeStats]) -> (f64, f64) {
    let (mut zm, mut zc) = (0.0f64, 0.0f64);
    for (x, y) in a.iter().zip(b) {
        let n = y.count as f64;
        for i in 0..6 {
            let se = (y.cov[(i, i)] / n).sqrt();
            zm = zm.max((x.mean[i] - y.mean[i]).abs() / se);
            for j in 0..6 {
                zc = zc.max((x.cov[(i, j)] - y.cov[(i, j)]).abs() / se_cov(&y.cov, i, j, n));
            }
        }
    }
    (zm, zc)
}

fn stats(plan: &Plan, chaser: &[Vec3], r_min: f64, cfg: &McConfig) -> Vec<NodeStats> {
    let mut out = Vec::with_capacity(plan.nodes.len());
    let s = run(plan, chaser, r_min, cfg, |r| out.push(r.stats), |_, _| {})
        .expect("the Monte Carlo run succeeds");
    assert_eq!(s.diverged, 0, "diverged particles");
    out
}

fn main() {
    let n_large: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(64_000);
    let s_list: Vec<usize> = std::env::args()
        .nth(2)
        .map(|a| a.split(',').filter_map(|v| v.parse().ok()).collect())
        .unwrap_or_else(|| vec![1, 2, 4, 8]);
    for (name, text) in SCENARIOS {
        let sc = Scenario::from_toml(text, name).expect("scenario parses");
        let (plan, r, _) = plan_with(&sc, &SdpOptions::default()).expect("plan solves");
        let chaser: Vec<Vec3> = r
            .chaser
            .iter()
            .map(|c| Vec3::new(c[0], c[1], c[2]))
            .collect();
        let r_min = sc.keep_out_lu();

        println!("== {name}: SDP {:?}", plan.sdp);
        let c32 = covariances(&plan, 32).expect("closed-loop covariance");
        let c64 = covariances(&plan, 64).expect("closed-loop covariance");
        let conv = c32
            .iter()
            .zip(&c64)
            .map(|(a, b)| (a - b).norm() / b.norm())
            .fold(0.0f64, f64::max);
        let (rel, k) = relative_mismatch(&plan, &c64).expect("same length");
        let n = 4000.0;
        let (mut se_units, mut at) = (0.0f64, (0, 0, 0));
        let mut white = 0.0f64;
        let mut kl = 0.0f64;
        for (k, (node, pc)) in plan.nodes.iter().zip(&c64).enumerate() {
            for i in 0..6 {
                for j in 0..6 {
                    let z = (pc[(i, j)] - node.cov[(i, j)]).abs() / se_cov(&node.cov, i, j, n);
                    if z > se_units {
                        se_units = z;
                        at = (k, i, j);
                    }
                }
            }
            let l = node.cov.cholesky().expect("P_k is SPD").l();
            let li = l.try_inverse().expect("L invertible");
            let w = li * pc * li.transpose();
            let ev = ((w + w.transpose()) * 0.5).symmetric_eigen().eigenvalues;
            white = white.max(ev.iter().map(|e| (e - 1.0).abs()).fold(0.0, f64::max));
            // KL(N(0, Pc) || N(0, P)) = (sum over eigenvalues of W of l - 1 - ln l) / 2.
            kl = kl.max(0.5 * ev.iter().map(|l| l - 1.0 - l.ln()).sum::<f64>());
        }
        println!(
            "causal vs SDP covariance: max_k ||Pc - P||_F/||P||_F = {rel:.3e} (node {k}); \
             max entry {se_units:.3} Wishart SE at N = 4000 (node {}, entry ({}, {})); \
             max_k |eig(P^-1/2 Pc P^-1/2) - 1| = {white:.3e}; max_k KL(N(0, Pc) || N(0, P)) = \
             {kl:.2e}; RK4 32 vs 64 steps {conv:.1e}",
            at.0, at.1, at.2
        );

        // The drift's own truncation error, without the noise (whose pathwise
        // error dominates the halving above): noise-free particles from the same
        // initial draws, s substeps against 8 s, the means' difference in standard
        // errors of a million-particle run (the difference is deterministic, so
        // 4000 particles measure it).
        let mut quiet = plan.clone();
        quiet.sigma_n = 0.0;
        let se_1e6 = |k: usize, i: usize| (plan.nodes[k].cov[(i, i)] / 1e6).sqrt();
        let mut line = String::from("drift bias of the means without noise, in SE at N = 1e6:");
        for &s in &s_list {
            let mut coarse = McConfig::new(4000, 9);
            coarse.substeps = s;
            let mut fine = coarse.clone();
            fine.substeps = 8 * s;
            let a = stats(&quiet, &chaser, r_min, &coarse);
            let b = stats(&quiet, &chaser, r_min, &fine);
            let mut z = 0.0f64;
            for (k, (x, y)) in a.iter().zip(&b).enumerate() {
                for i in 0..6 {
                    z = z.max((x.mean[i] - y.mean[i]).abs() / se_1e6(k, i));
                }
            }
            line += &format!(" s = {s}: {z:.4};");
        }
        println!("{line}");

        println!(
            "step halving, nonlinear, same Brownian paths (max over nodes, SE of the finer run):"
        );
        println!("  s -> 2s | N = 4000: means, cov | N = {n_large}: means, cov");
        for &s in &s_list {
            let mut line = format!("  {s} -> {:<2}", 2 * s);
            for (particles, seed) in [(4000usize, 7u64), (n_large, 8)] {
                let mut coarse = McConfig::new(particles, seed);
                coarse.substeps = s;
                coarse.brownian_refine = 2;
                let mut fine = coarse.clone();
                fine.substeps = 2 * s;
                fine.brownian_refine = 1;
                let a = stats(&plan, &chaser, r_min, &coarse);
                let b = stats(&plan, &chaser, r_min, &fine);
                let (zm, zc) = max_z(&a, &b);
                line += &format!(" | {zm:.4}, {zc:.4}");
            }
            println!("{line}");
        }
    }
}
