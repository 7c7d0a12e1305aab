//! Planner speed: orbit correction + FOH discretization + covariance-steering
//! SDP of the paper scenario, each phase alone, and the SDP with the two choices that
//! matter for speed undone (full 9x9 cones; no iterative refinement).
//!
//! Run briefly: `cargo bench --bench planner -- --warm-up-time 1 --measurement-time 3`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use klguard::scenario::Scenario;
use klguard::steering::planner::plan;
use klguard::steering::reference;
use klguard::steering::sdp::{self, SdpOptions};

const PAPER: &str = include_str!("../scenarios/paper-sigma5e-6.toml");

fn planner(c: &mut Criterion) {
    let s = Scenario::from_toml(PAPER, "paper-sigma5e-6").expect("paper scenario");
    let r = reference(&s).expect("reference");
    let (p0, pn) = (s.p0(), s.pn());
    let opts = SdpOptions::default();

    // The phase split inside one solve, printed for the record.
    let sol = sdp::solve(&r.intervals, &p0, &pn, &opts).expect("sdp");
    eprintln!(
        "sdp: {} iterations, assemble {:.2} ms, clarabel {:.1} ms, recover {:.2} ms",
        sol.summary.iterations,
        1e3 * sol.timing.assemble,
        1e3 * sol.timing.solver,
        1e3 * sol.timing.recover
    );

    let mut g = c.benchmark_group("planner");
    g.sample_size(10);
    g.bench_function("reference (orbit + FOH)", |b| {
        b.iter(|| reference(black_box(&s)).expect("reference"))
    });
    g.bench_function("sdp", |b| {
        b.iter(|| sdp::solve(black_box(&r.intervals), &p0, &pn, &opts).expect("sdp"))
    });
    g.bench_function("plan (orbit + FOH + SDP)", |b| {
        b.iter(|| plan(black_box(&s)).expect("plan"))
    });
    let full = SdpOptions {
        decouple: false,
        ..SdpOptions::default()
    };
    g.bench_function("sdp, full 9x9 cones", |b| {
        b.iter(|| sdp::solve(black_box(&r.intervals), &p0, &pn, &full).expect("sdp"))
    });
    let no_refine = SdpOptions {
        iterative_refinement: false,
        ..SdpOptions::default()
    };
    g.bench_function("sdp, no iterative refinement", |b| {
        b.iter(|| sdp::solve(black_box(&r.intervals), &p0, &pn, &no_refine).expect("sdp"))
    });
    g.finish();
}

criterion_group!(benches, planner);
criterion_main!(benches);
