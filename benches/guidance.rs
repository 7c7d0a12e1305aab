//! Guidance timings on the paper scenario: the DRO correction, the FOH
//! discretization (149 intervals) and the whole reference (orbit + FOH + chaser).
//! The SDP bench is added beside these.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;

use klguard::dynamics::orbit::correct_symmetric;
use klguard::dynamics::Cr3bp;
use klguard::linalg::Vec6;
use klguard::scenario::Scenario;
use klguard::steering::foh::discretize;
use klguard::steering::nodes::uniform_times;
use klguard::steering::reference;

const PAPER: &str = include_str!("../scenarios/paper-sigma5e-6.toml");

fn bench_orbit_foh(c: &mut Criterion) {
    let s = Scenario::from_toml(PAPER, "paper").expect("paper scenario");
    let m = Cr3bp::new(s.system.mu);
    let guess = Vec6::from_column_slice(&s.reference.initial_state);
    let t = s.reference.period_tu;
    c.bench_function("orbit_correction", |b| {
        b.iter(|| correct_symmetric(&m, black_box(&guess), black_box(t)).expect("corrects"))
    });
    let o = correct_symmetric(&m, &guess, t).expect("corrects");
    let times = uniform_times(o.period, s.steering.nodes);
    let sigma_n = s.sigma_n();
    c.bench_function("foh_discretize_150", |b| {
        b.iter(|| discretize(&m, black_box(&o.x0), black_box(&times), sigma_n).expect("foh"))
    });
    c.bench_function("reference_paper", |b| {
        b.iter(|| reference(black_box(&s)).expect("reference"))
    });
}

criterion_group!(benches, bench_orbit_foh);
criterion_main!(benches);
