//! Speed of the Monte Carlo truth engine.
//!
//! - `paper_4000`: the paper's run, 4000 particles over the 149 intervals of the
//!   150-node plan, nonlinear dynamics, at the scenario's step (4 RK4 substeps per
//!   interval: halving it moves every node's moments by at most 0.09 % of their
//!   standard error at N = 4000 on the real plan, `examples/mc_step_check.rs`) and
//!   at 8.
//! - `million_9_intervals`: a million particles over the first 9 intervals, the
//!   per-particle-substep cost at scale (a full run is 149/9 times this).
//! - `million_149_intervals`: the whole revolution at a million particles and the
//!   one substep of `scenarios/paper-scale.toml`, the scenario for runs of that size
//!   (ten runs of about 3.5 s each on two free cores; with the noise terms beyond
//!   the kicks, one substep is more converged at a million particles than 4 were
//!   with the kicks alone: `src/montecarlo/sde.rs`). On 2026-12-18 at 05:34 (load
//!   1.4 to 1.7): 3.50 s [3.44, 3.56]; at 05:56, in a slower half hour, 4.43 s
//!   [4.21, 4.66].
//!
//! The step draws six deviates per particle-substep (three increments, three
//! bridge areas), so the cost per particle-substep is higher than with three; the
//! figures below that predate the areas are per substep of three deviates.
//! The plan is the open-loop plan of the paper scenario (zero gains): zero outside
//! the in-plane and out-of-plane blocks, so the step multiplies the gain's two
//! blocks (10 of 18 entries), as it does for the paper's real plans (planar
//! reference); it never skips the feedback itself.
//!
//! Measured on this 2-core AMD EPYC, shared with other jobs. With the ziggurat
//! deviates (table entries read as aligned pairs), the planar feedback and the
//! tally's joint lane loops: a million particles x 149 x 4 in 12.7 to 13.5 s CPU,
//! 21 to 23 ns per particle-substep (15.2 to 19.1 s wall at load 6.8 to 7.4;
//! criterion 21.9 s at load 6.7 to 8), peak RSS 90 MB; the paper run 69.7 ms at
//! load 7.4. With the earlier Box–Muller step and the full feedback (load average
//! 13 to 17 during the runs, so wall times are inflated several times; CPU times
//! from `time -v` are the better guide):
//! - a million particles x 149 x 4: 15.6 s CPU, 26 ns per particle-substep (64.6 s
//!   wall at load 15, the run getting a quarter of the machine; criterion median
//!   63.0 s at load 16 to 17); on two free cores about 8 s; peak RSS 97 MB (about
//!   97 bytes per particle: state, eight-lane streams, flags);
//! - the paper run, 4000 particles x 149 x 4: criterion median 113 ms at load 14
//!   (its 2.4e6 particle-substeps are about 62 ms of CPU at 26 ns each).
//!
//! Where the time goes, measured by taking parts out of the step (one-shot mode,
//! 1e5 particles, CPU time at load 9 to 15, so to about 10 %): the RK4 arithmetic
//! about 45 %, the three normal deviates about 30 %, the node tally 12 %, the
//! gravity's 8 square roots and 8 divisions about 15 % (29.5 ns with them, 25 ns
//! without). Blocks of 16 or 4 lanes are slower than 8 (1.88 s and 2.33 s of CPU
//! against 1.76 s). The step is bound by the throughput of the two multiply-add
//! pipes, not by latency: `llvm-mca -mcpu=znver3` on the AVX2 build's loop bodies
//! puts an RK4 substep of one block (8 particles: about 250 vector fma and
//! multiplies, 16 square roots and 16 divisions, the last two on the second
//! multiply pipe) at 430 cycles with pipes 0 and 1 the bottleneck, one Box–Muller
//! pair of 8 lanes at 110 to 130 (1.5 pairs per particle-substep); per particle and
//! substep the feedback K(t) x alone is 72 of the RK4's 140 multiplies and fmas.
//! Interleaving the stages of two blocks (twice the independent work in flight)
//! measured no faster.
//!
//! One-shot mode for wall time and peak memory of a full run:
//! `KLGUARD_MC_ONESHOT=1000000 /usr/bin/time -v target/release/deps/montecarlo-*`
//! runs the whole plan once with that many particles and prints the timing and a
//! digest of every node's exact sums, equal for two builds with the same Monte
//! Carlo bits (`KLGUARD_MC_SUBSTEPS=2` sets the step, default 8).

use std::hint::black_box;
use std::time::Instant;

use criterion::{Criterion, Throughput};
use klguard::linalg::Vec3;
use klguard::montecarlo::openloop::OpenLoop;
use klguard::montecarlo::{run, McConfig};
use klguard::scenario::Scenario;
use klguard::steering::Plan;

const PAPER: &str = include_str!("../scenarios/paper-sigma5e-6.toml");
const SCALE: &str = include_str!("../scenarios/paper-scale.toml");

fn setup() -> (Plan, Vec<Vec3>, f64) {
    let sc = Scenario::from_toml(PAPER, "paper").expect("the paper scenario parses");
    let plan = OpenLoop::from_scenario(&sc, 8)
        .plan()
        .expect("open-loop plan");
    let r_min = sc.keep_out_lu();
    // A chaser 10 keep-out radii off the reference: some work in the violation test.
    let chaser = plan
        .nodes
        .iter()
        .map(|n| Vec3::new(n.mean[0] + 10.0 * r_min, n.mean[1], n.mean[2]))
        .collect();
    (plan, chaser, r_min)
}

fn once(plan: &Plan, chaser: &[Vec3], r_min: f64, cfg: &McConfig) -> u64 {
    let mut last = 0u64;
    let s = run(
        plan,
        chaser,
        r_min,
        cfg,
        |r| last = r.stats.count,
        |_, _| {},
    )
    .expect("the benchmark run succeeds");
    black_box(s.particle_substeps + last)
}

fn bench(c: &mut Criterion) {
    let (plan, chaser, r_min) = setup();
    let mut g = c.benchmark_group("paper_4000");
    g.sample_size(10);
    let scenario_substeps = Scenario::from_toml(PAPER, "paper")
        .expect("the paper scenario parses")
        .montecarlo
        .substeps;
    for substeps in [scenario_substeps, 8] {
        let mut cfg = McConfig::new(4000, 20261213);
        cfg.substeps = substeps;
        g.throughput(Throughput::Elements((4000 * 149 * substeps) as u64));
        g.bench_function(format!("substeps_{substeps}"), |b| {
            b.iter(|| once(&plan, &chaser, r_min, &cfg))
        });
    }
    g.finish();

    let mut short = plan.clone();
    short.nodes.truncate(10);
    let mut g = c.benchmark_group("million_9_intervals");
    g.sample_size(10);
    let cfg = McConfig::new(1_000_000, 20261213);
    g.throughput(Throughput::Elements(1_000_000 * 9 * 8));
    g.bench_function("substeps_8", |b| {
        b.iter(|| once(&short, &chaser[..10], r_min, &cfg))
    });
    g.finish();

    // The whole revolution at a million particles and the scale scenario's step:
    // ten runs of several seconds each (`--bench montecarlo million_149` alone).
    let scale_substeps = Scenario::from_toml(SCALE, "paper-scale")
        .expect("the scale scenario parses")
        .montecarlo
        .substeps;
    let mut g = c.benchmark_group("million_149_intervals");
    g.sample_size(10);
    let mut cfg = McConfig::new(1_000_000, 20261213);
    cfg.substeps = scale_substeps;
    g.throughput(Throughput::Elements(
        (1_000_000 * 149 * scale_substeps) as u64,
    ));
    g.bench_function(format!("substeps_{scale_substeps}"), |b| {
        b.iter(|| once(&plan, &chaser, r_min, &cfg))
    });
    g.finish();
}

fn main() {
    if let Some(n) = std::env::var("KLGUARD_MC_ONESHOT")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        let (plan, chaser, r_min) = setup();
        let mut cfg = McConfig::new(n, 20261213);
        cfg.substeps = std::env::var("KLGUARD_MC_SUBSTEPS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(cfg.substeps);
        // A digest of every node's exact sums (FNV-1a over their integers), so two
        // builds can be shown to give the same Monte Carlo bits.
        let mut digest = 0xcbf2_9ce4_8422_2325u64;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                digest = (digest ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
            }
        };
        let t = Instant::now();
        let summary = run(
            &plan,
            &chaser,
            r_min,
            &cfg,
            |r| {
                let m = &r.sums;
                for v in [
                    m.k as u64,
                    m.count,
                    m.diverged,
                    m.violations_ball,
                    m.violations_halfspace,
                ] {
                    eat(&v.to_le_bytes());
                }
                for v in m.sum.iter().chain(&m.sum_outer) {
                    eat(&v.to_le_bytes());
                }
            },
            |_, _| {},
        )
        .expect("the one-shot run succeeds");
        let s = t.elapsed().as_secs_f64();
        println!(
            "{n} particles, 149 intervals x {} substeps: {s:.3} s, {:.1} ns per particle-substep ({} threads); sums digest {digest:016x}",
            cfg.substeps,
            s * 1e9 / summary.particle_substeps as f64,
            rayon::current_num_threads()
        );
        return;
    }
    let mut c = Criterion::default().configure_from_args();
    bench(&mut c);
    c.final_summary();
}
