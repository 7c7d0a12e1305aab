//! How the SDP's solution moves as clarabel's tolerances tighten (the determinacy of P_k):
//! for each scenario, both scalings (one diagonal scaling from P0*; per-node bridge
//! factors, the default) at gap = feasibility tolerance 1e-8 .. 1e-12: status,
//! iterations, solve time, relaxation gap, and, against the tightest solve that
//! came back `Solved` with the bridge scaling, the largest relative change of P_k
//! (Frobenius, position and velocity in units of P0*'s sigmas) and of the final
//! relative-entropy bound (Euler and fine, smallest gamma).
//!
//! `cargo run --release --example sdp_tolerance -- scenarios/paper-sigma5e-6.toml ...`

use std::time::Instant;

use klguard::entropy::bound::bound_table;
use klguard::linalg::Mat6;
use klguard::scenario::Scenario;
use klguard::steering::planner::assemble_plan;
use klguard::steering::reference;
use klguard::steering::sdp::{self, ScalingMode, SdpOptions};
use klguard::steering::Plan;

struct Run {
    label: String,
    plan: Option<Plan>,
    line: String,
}

fn main() {
    let paths: Vec<String> = std::env::args().skip(1).collect();
    if paths.is_empty() {
        eprintln!("usage: sdp_tolerance SCENARIO.toml ...");
        std::process::exit(2);
    }
    for path in paths {
        let s = Scenario::from_file(std::path::Path::new(&path)).expect("scenario");
        let r = reference(&s).expect("reference");
        let (p0, pn) = (s.p0(), s.pn());
        let u = s.units();
        let sr = s.steering.initial_sigma_pos_km / u.lu_km;
        let sv = s.steering.initial_sigma_vel_km_s / u.vu_km_s;
        let sc = [sr, sr, sr, sv, sv, sv];
        let scaled = |p: &Mat6| Mat6::from_fn(|i, j| p[(i, j)] / (sc[i] * sc[j]));
        let mut runs = Vec::new();
        for (mode, name) in [
            (ScalingMode::Boundary, "diagonal"),
            (ScalingMode::Bridge, "bridge"),
        ] {
            for tol in [1e-8, 1e-9, 1e-10, 1e-11, 1e-12] {
                let o = SdpOptions {
                    scaling: mode,
                    tol_gap: tol,
                    tol_feas: tol,
                    sensitivity_tolerance: None,
                    ..SdpOptions::default()
                };
                let t0 = Instant::now();
                let res = sdp::solve(&r.intervals, &p0, &pn, &o);
                let secs = t0.elapsed().as_secs_f64();
                let label = format!("{name} {tol:.0e}");
                match res {
                    Ok(sol) => {
                        let sm = &sol.summary;
                        let line = format!(
                            "| {label} | Solved | {} | {secs:.2} | {:.1e} |",
                            sm.iterations, sm.relaxation_gap
                        );
                        runs.push(Run {
                            label,
                            plan: Some(assemble_plan(&r, &sol)),
                            line,
                        });
                    }
                    Err(e) => {
                        let status = match &e {
                            klguard::error::Error::Solver(f) => f
                                .status()
                                .map_or("SetupError".to_string(), |s| format!("{s:?}")),
                            other => other.to_string(),
                        };
                        let line = format!("| {label} | {status} | | {secs:.2} | |");
                        runs.push(Run {
                            label,
                            plan: None,
                            line,
                        });
                    }
                }
            }
        }
        let reference_run = runs
            .iter()
            .rev()
            .find(|r| r.label.starts_with("bridge") && r.plan.is_some())
            .expect("one bridge solve came back Solved");
        let rp = reference_run.plan.as_ref().expect("solved");
        let g = &s.risk.gammas[..1];
        let rb = bound_table(rp, g, s.risk.r0, 8).expect("bound");
        let (re, rf) = (*rb.euler[0].last().unwrap(), *rb.fine[0].last().unwrap());
        println!(
            "\n{} (reference: {}; final bound at gamma = {}: Euler {re:.6e}, fine {rf:.6e})\n",
            s.name, reference_run.label, g[0]
        );
        println!("| scaling, tolerance | status | iterations | seconds | relaxation gap | max dP/P | dR/R Euler | dR/R fine |");
        println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
        for run in &runs {
            let tail = match &run.plan {
                Some(p) => {
                    let dp = p
                        .nodes
                        .iter()
                        .zip(&rp.nodes)
                        .map(|(a, b)| scaled(&(a.cov - b.cov)).norm() / scaled(&b.cov).norm())
                        .fold(0.0, f64::max);
                    let b = bound_table(p, g, s.risk.r0, 8).expect("bound");
                    let (e, f) = (*b.euler[0].last().unwrap(), *b.fine[0].last().unwrap());
                    format!(
                        " {dp:.1e} | {:.1e} | {:.1e} |",
                        (e - re).abs() / re,
                        (f - rf).abs() / rf
                    )
                }
                None => " | | |".to_string(),
            };
            println!("{}{tail}", run.line);
        }
    }
}
