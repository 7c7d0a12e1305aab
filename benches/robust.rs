//! Robust planning speed: the KL-robust plan of `scenarios/paper-robust.toml` (the
//! paper scenario, tangent half-space, gamma = 10, delta = 0.01, conjunction window)
//! from the scenario to the accepted plan (orbit, FOH, Gaussian SDP, the robust
//! iterations), and the same with the ball constraint and with the coupled blocks.
//!
//! Run briefly: `cargo bench --bench robust -- --warm-up-time 1 --measurement-time 20`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use klguard::scenario::{RobustConstraint, Scenario};
use klguard::steering::planner::plan_scenario;
use klguard::steering::sdp::SdpOptions;

const ROBUST: &str = include_str!("../scenarios/paper-robust.toml");

fn robust(c: &mut Criterion) {
    let s = Scenario::from_toml(ROBUST, "paper-robust").expect("robust scenario");
    let opts = SdpOptions::default();
    let mut ball = s.clone();
    ball.robust.as_mut().expect("robust").constraint = RobustConstraint::Ball;
    let mut coupled = s.clone();
    coupled.robust.as_mut().expect("robust").keep_blocks = false;
    // The iterations of each, printed for the record.
    for (name, sc) in [("halfspace", &s), ("ball", &ball), ("coupled", &coupled)] {
        let p = plan_scenario(sc, &opts).expect("robust plan");
        let r = p.robust.expect("report");
        let solves: Vec<String> = r
            .iterations
            .iter()
            .map(|it| format!("{}:{:.2}s", it.sdp_iterations, it.solve_seconds))
            .collect();
        eprintln!(
            "{name}: {} robust iterations ({}), energy x {:.3}, SDP iterations:time {}",
            r.iterations.len() - 1,
            r.stop.summary(),
            r.energy / r.gaussian_energy,
            solves.join(" ")
        );
    }

    let mut g = c.benchmark_group("robust");
    g.sample_size(10);
    g.bench_function("paper-robust plan (halfspace, gamma 10, delta 0.01)", |b| {
        b.iter(|| plan_scenario(black_box(&s), &opts).expect("robust plan"))
    });
    g.bench_function("paper-robust plan, ball constraint", |b| {
        b.iter(|| plan_scenario(black_box(&ball), &opts).expect("robust plan"))
    });
    g.bench_function("paper-robust plan, coupled blocks", |b| {
        b.iter(|| plan_scenario(black_box(&coupled), &opts).expect("robust plan"))
    });
    g.finish();
}

criterion_group!(benches, robust);
criterion_main!(benches);
