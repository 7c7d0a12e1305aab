//! Planner speed: orbit correction + FOH discretization + covariance-steering
//! SDP of the paper scenario, each phase alone, the solve a run waits for before it
//! publishes the plan (its own, with the comparison solve beside it), and the SDP
//! with the two choices that matter for speed undone (full 9x9 cones; no iterative
//! refinement).
//!
//! The 9:2 NRHO (150 Sundman nodes, coupled 9x9 cones, the bridge scaling) has its
//! own group: what `klguard plan` computes (the plan with its 1e-10 sensitivity solve
//! beside it, then the preflight, the bound at every gamma and the keep-out ball at
//! every node, while the sensitivity solve goes on), and each phase alone.
//!
//! Run briefly: `cargo bench --bench planner -- --warm-up-time 1 --measurement-time 3`
//! (the NRHO alone: `cargo bench --bench planner -- nrho`).

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use klguard::preflight::check_plan;
use klguard::scenario::Scenario;
use klguard::steering::planner::{plan, plan_scenario};
use klguard::steering::reference;
use klguard::steering::sdp::{self, SdpOptions};

const PAPER: &str = include_str!("../scenarios/paper-sigma5e-6.toml");
const NRHO: &str = include_str!("../scenarios/nrho-9-2-south.toml");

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
    // What a run waits for before it publishes the plan: the plan's own solve, with
    // the comparison solve started beside it (that one ends untimed, before the next).
    g.bench_function("sdp, until the plan (the comparison beside it)", |b| {
        b.iter_custom(|iters| {
            let mut spent = std::time::Duration::ZERO;
            for _ in 0..iters {
                let t = std::time::Instant::now();
                let (mut sol, comparison) =
                    sdp::solve_deferred(black_box(&r.intervals), &p0, &pn, &opts).expect("sdp");
                spent += t.elapsed();
                comparison.expect("a comparison").attach(&mut sol);
            }
            spent
        })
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

fn nrho(c: &mut Criterion) {
    let s = Scenario::from_toml(NRHO, "nrho-9-2-south").expect("NRHO scenario");
    let r = reference(&s).expect("reference");
    let (p0, pn) = (s.p0(), s.pn());
    let alone = SdpOptions {
        sensitivity_tolerance: None,
        ..SdpOptions::default()
    };
    let sol = sdp::solve(&r.intervals, &p0, &pn, &alone).expect("sdp");
    eprintln!(
        "nrho sdp: {} iterations, assemble {:.2} ms, clarabel {:.1} ms, recover {:.2} ms",
        sol.summary.iterations,
        1e3 * sol.timing.assemble,
        1e3 * sol.timing.solver,
        1e3 * sol.timing.recover
    );
    let planned = plan_scenario(&s, &SdpOptions::default()).expect("plan");
    let chaser = planned.plan.chaser_positions();

    let mut g = c.benchmark_group("planner-nrho");
    g.sample_size(10);
    g.bench_function("klguard plan (plan + sensitivity + preflight)", |b| {
        b.iter(|| klguard::preflight::plan_run(black_box(&s)).expect("plan"))
    });
    g.bench_function("reference (orbit + Sundman nodes + FOH)", |b| {
        b.iter(|| reference(black_box(&s)).expect("reference"))
    });
    g.bench_function("sdp at 1e-8 alone", |b| {
        b.iter(|| sdp::solve(black_box(&r.intervals), &p0, &pn, &alone).expect("sdp"))
    });
    g.bench_function("sdp with the 1e-10 sensitivity solve", |b| {
        b.iter(|| {
            sdp::solve(black_box(&r.intervals), &p0, &pn, &SdpOptions::default()).expect("sdp")
        })
    });
    g.bench_function("preflight (bounds + keep-out ball at 150 nodes)", |b| {
        b.iter(|| check_plan(black_box(&planned.plan), &s, &chaser).expect("preflight"))
    });
    g.finish();
}

criterion_group!(benches, planner, nrho);
criterion_main!(benches);
