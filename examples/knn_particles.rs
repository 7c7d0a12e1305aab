//! How the k-NN estimate of the non-Gaussian part J shrinks its uncertainty with the
//! number of particles: J_hat +- SE (k = 5, 8 blocks, `entropy::knn`) at chosen
//! nodes of the paper scenario at sigma = 5e-6 (its plan, seed and Monte Carlo
//! settings; the first N particles of the run, so N = 4000 is `klguard run`'s own
//! cloud), for N = 4000, 64000 and 1e6 particles, calibrated by the Gaussian twin
//! (the same draws through the linearized dynamics) and, where the table covers N
//! (at most 65536 points), by the table too. The nodes default to those nearest
//! days 4.3 and 9.1 and the last one: a 1e6-point estimate is a k-NN search of 2e6
//! points per node with its twin, so a few nodes only. Prints a Markdown table.
//!
//! `cargo run --release --example knn_particles [-- N,N,... [NODE,NODE,...]]`
//!
//! About 2 minutes of CPU on this project's machine for the defaults (the 1e6-
//! particle Monte Carlo, twice, and the 1e6-point searches dominate).

use klguard::entropy::knn::{non_gaussian, Calibration, NonGaussian};
use klguard::entropy::knn_table::MAX_POINTS;
use klguard::montecarlo::engine::{run, Cloud, McConfig};
use klguard::montecarlo::sde::Dynamics;
use klguard::scenario::{PaperCase, Scenario};
use klguard::steering::planner::plan_scenario;
use klguard::steering::sdp::SdpOptions;
use std::time::Instant;

const K: usize = 5;

fn parse_list(arg: Option<String>, default: &[usize]) -> Result<Vec<usize>, String> {
    match arg {
        None => Ok(default.to_vec()),
        Some(s) => s
            .split(',')
            .map(|v| v.trim().parse::<usize>().map_err(|e| format!("{v:?}: {e}")))
            .collect(),
    }
}

/// The clouds of the first `n` particles at `nodes`, under `dynamics`.
fn clouds(
    s: &Scenario,
    plan: &klguard::steering::Plan,
    n: usize,
    nodes: &[usize],
    dynamics: Dynamics,
) -> Result<Vec<Cloud>, Box<dyn std::error::Error>> {
    let mut cfg = McConfig::from_scenario(s);
    cfg.particles = n;
    cfg.shard = 0..n;
    cfg.cloud_cap = n;
    cfg.dynamics = dynamics;
    cfg.snapshot_nodes.clear();
    let chaser = plan.chaser_positions();
    let mut out = vec![Cloud::default(); nodes.len()];
    run(
        plan,
        &chaser,
        s.keep_out_lu(),
        &cfg,
        |r| {
            if let (Some(i), Some(c)) = (nodes.iter().position(|&k| k == r.stats.k), r.cloud) {
                out[i] = c;
            }
        },
        |_, _| {},
    )?;
    Ok(out)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let sizes = parse_list(args.next(), &[4000, 64000, 1_000_000])?;
    let s = Scenario::paper(PaperCase::Sigma5e6);
    let plan = plan_scenario(&s, &SdpOptions::default())?.plan;
    let day = plan.units.tu_days();
    let last = plan.nodes.len() - 1;
    let nearest = |d: f64| {
        (0..=last)
            .min_by(|&a, &b| {
                (plan.nodes[a].t * day - d)
                    .abs()
                    .total_cmp(&(plan.nodes[b].t * day - d).abs())
            })
            .unwrap_or(0)
    };
    let nodes = parse_list(args.next(), &[nearest(4.3), nearest(9.1), last])?;
    if let Some(&k) = nodes.iter().find(|&&k| k > last) {
        return Err(format!("node {k}: the plan has nodes 0 to {last}").into());
    }
    let mut rows: Vec<(usize, usize, NonGaussian, Option<NonGaussian>)> = Vec::new();
    for &n in &sizes {
        let t = Instant::now();
        let cloud = clouds(&s, &plan, n, &nodes, Dynamics::Nonlinear)?;
        let twin = clouds(&s, &plan, n, &nodes, Dynamics::Linearized)?;
        eprintln!(
            "N = {n}: Monte Carlo and twin {:.1} s",
            t.elapsed().as_secs_f64()
        );
        for (i, &k) in nodes.iter().enumerate() {
            let t = Instant::now();
            let what = format!("particle cloud at node {k}");
            let paired = cloud[i]
                .paired(&twin[i])
                .ok_or_else(|| format!("node {k}: the twin lacks a particle of the cloud"))?;
            let states = &cloud[i].states;
            let by_twin = non_gaussian(&what, states, K, Calibration::Twin(&paired))?;
            let by_table = (states.len() <= MAX_POINTS)
                .then(|| non_gaussian(&what, states, K, Calibration::Table))
                .transpose()?;
            eprintln!(
                "N = {n}, node {k}: {} points, {:.1} s",
                states.len(),
                t.elapsed().as_secs_f64()
            );
            rows.push((n, k, by_twin, by_table));
        }
    }
    println!("| particles | node (day) | J_hat +- SE, twin | J_hat +- SE, table |");
    println!("| ---: | ---: | ---: | ---: |");
    for &k in &nodes {
        for (n, _, tw, tb) in rows.iter().filter(|r| r.1 == k) {
            let table = tb.map_or("(beyond the table)".to_string(), |e| {
                format!("{:.4} +- {:.4}", e.kld, e.se)
            });
            println!(
                "| {n} | {k} ({:.2}) | {:.4} +- {:.4} | {table} |",
                plan.nodes[k].t * day,
                tw.kld,
                tw.se
            );
        }
    }
    Ok(())
}
