//! Tests of the whole Monte Carlo run: reproducibility across threads and shards,
//! convergence in the step, consistency with the linearized covariance,
//! violation counts and divergence handling.

use super::engine::{merge_shards, run, McConfig, NodeReport};
use super::openloop::OpenLoop;
use super::sde::{interval_stages, linear_maps, Dynamics};
use super::NodeSums;
use crate::dynamics::Cr3bp;
use crate::linalg::{Mat36, Mat6, Vec3};
use crate::scenario::Scenario;
use crate::steering::closed_loop;
use crate::steering::planner::plan_with;
use crate::steering::sdp::SdpOptions;
use crate::steering::Plan;

const PAPER: &str = include_str!("../../scenarios/paper-sigma5e-6.toml");

/// The real plan of the paper scenario (sigma = 5e-6), its chaser positions, keep-out
/// radius and Monte Carlo substeps, solved once for all the tests that need it.
fn real_plan() -> &'static (Plan, Vec<Vec3>, f64, usize) {
    static PLAN: std::sync::OnceLock<(Plan, Vec<Vec3>, f64, usize)> = std::sync::OnceLock::new();
    PLAN.get_or_init(|| {
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        let (plan, r, _) = plan_with(&sc, &SdpOptions::default()).unwrap();
        let chaser = r
            .chaser
            .iter()
            .map(|c| Vec3::new(c[0], c[1], c[2]))
            .collect();
        (plan, chaser, sc.keep_out_lu(), sc.montecarlo.substeps)
    })
}

fn paper_plan(substeps: usize) -> Plan {
    let sc = Scenario::from_toml(PAPER, "paper").unwrap();
    OpenLoop::from_scenario(&sc, substeps).plan().unwrap()
}

/// A chaser 1.5 initial position sigmas off the reference along x, keep-out radius
/// one initial sigma: violations are neither rare nor certain.
fn chaser(plan: &Plan) -> (Vec<Vec3>, f64) {
    let r0 = plan.nodes[0].cov[(0, 0)].sqrt();
    let c = plan
        .nodes
        .iter()
        .map(|n| Vec3::new(n.mean[0] + 1.5 * r0, n.mean[1], n.mean[2]))
        .collect();
    (c, r0)
}

/// A varying, nonzero feedback so that the gain interpolation is exercised.
fn with_gains(mut plan: Plan) -> Plan {
    for n in &mut plan.nodes {
        let s = 0.5 + 0.3 * (n.k as f64 * 0.1).sin();
        n.gain = Mat36::from_fn(|i, j| {
            if j == i {
                -s
            } else if j == i + 3 {
                -0.5 * s
            } else {
                0.0
            }
        });
    }
    plan
}

fn collect(plan: &Plan, cfg: &McConfig) -> (Vec<NodeReport>, super::McSummary) {
    let (c, r) = chaser(plan);
    collect_with(plan, &c, r, cfg)
}

fn collect_with(
    plan: &Plan,
    c: &[Vec3],
    r: f64,
    cfg: &McConfig,
) -> (Vec<NodeReport>, super::McSummary) {
    let mut out = Vec::new();
    let mut progress = Vec::new();
    let s = run(
        plan,
        c,
        r,
        cfg,
        |r| out.push(r),
        |d, t| progress.push((d, t)),
    )
    .unwrap();
    assert_eq!(out.len(), plan.nodes.len());
    assert_eq!(progress.last(), Some(&(plan.nodes.len(), plan.nodes.len())));
    assert!(out
        .iter()
        .enumerate()
        .all(|(k, r)| r.stats.k == k && r.sums.k == k));
    (out, s)
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn threads_and_shards_give_bit_identical_results() {
    let plan = with_gains(paper_plan(8));
    let mut cfg = McConfig::new(1000, 42);
    cfg.snapshot_nodes = vec![0, 74, 149];
    let (one, _) = in_pool(1, || collect(&plan, &cfg));
    let (two, _) = in_pool(2, || collect(&plan, &cfg));
    assert_eq!(one, two, "1 vs 2 threads");
    // The AVX2+FMA and the portable builds of the step compute the same operations.
    let mut portable = cfg.clone();
    portable.simd = false;
    let (p, _) = in_pool(2, || collect(&plan, &portable));
    assert_eq!(one, p, "AVX2 vs portable");

    let sums = |cuts: &[usize]| -> Vec<Vec<NodeSums>> {
        cuts.windows(2)
            .map(|w| {
                let mut c = cfg.clone();
                c.shard = w[0]..w[1];
                collect(&plan, &c).0.into_iter().map(|r| r.sums).collect()
            })
            .collect()
    };
    let whole: Vec<NodeSums> = one.iter().map(|r| r.sums).collect();
    let ab = merge_shards(&sums(&[0, 389, 1000])).unwrap();
    let three = in_pool(2, || merge_shards(&sums(&[0, 333, 667, 1000])).unwrap());
    assert_eq!(ab, whole, "shard A + shard B = whole");
    assert_eq!(three, whole, "3 shards = 1");
    for (s, r) in three.iter().zip(&one) {
        assert_eq!(s.stats().unwrap(), r.stats, "stats from merged sums");
    }
    // The statistics are not degenerate: particles spread and the counts move.
    assert!(one[149].stats.cov[(0, 0)] > 0.0);
    assert!(one.iter().any(|r| r.stats.violations_ball > 0));
    assert_eq!(one[74].snapshot.as_ref().map(Vec::len), Some(1000));
}

#[test]
fn the_planar_feedback_of_the_real_plan_gives_the_bits_of_the_full_product() {
    // The paper's plan (a planar reference) has gains that are exactly zero
    // outside the in-plane and out-of-plane blocks, so the run takes the planar
    // kernel; against a run that multiplies the whole gain: the same reports to the
    // bit (sums, snapshots, clouds).
    let (plan, chaser, r_min, substeps) = real_plan();
    for n in &plan.nodes {
        for i in 0..3 {
            for j in 0..6 {
                if !super::sde::IN_BLOCK[i][j] {
                    assert_eq!(n.gain[(i, j)], 0.0, "node {} gain ({i}, {j})", n.k);
                }
            }
        }
    }
    let mut cfg = McConfig::new(3000, 11);
    cfg.substeps = *substeps;
    cfg.snapshot_nodes = vec![0, 74, 149];
    cfg.cloud_cap = 500;
    let whole = [super::engine::Segment { first: 0, plan }];
    let reports = |planar: bool| {
        let mut out = Vec::new();
        super::engine::run_with(
            &whole,
            0,
            chaser,
            *r_min,
            &cfg,
            planar,
            |r| out.push(r),
            |_, _| {},
        )
        .unwrap();
        out
    };
    let (fast, full) = (reports(true), reports(false));
    assert_eq!(fast, full);
    let bits = |r: &[NodeReport]| -> Vec<u64> {
        r.iter()
            .flat_map(|n| {
                let cloud = n.cloud.iter().flat_map(|c| c.states.iter().flatten());
                let snap = n.snapshot.iter().flatten().flatten();
                cloud.chain(snap).map(|v| v.to_bits()).collect::<Vec<_>>()
            })
            .collect()
    };
    assert_eq!(bits(&fast), bits(&full));
    assert_eq!(fast[149].cloud.as_ref().map(|c| c.states.len()), Some(500));
}

/// Largest |difference| / standard error of the means and covariance entries over
/// all nodes, the standard errors from the covariance `se_cov` and the Wishart variance
/// var(S_ij) = (P_ii P_jj + P_ij^2) / (N - 1).
fn max_z(
    a: &[NodeReport],
    b: impl Fn(usize) -> (crate::linalg::Vec6, Mat6),
    se_cov: impl Fn(usize) -> Mat6,
) -> (f64, f64) {
    let (mut zm, mut zc) = (0.0f64, 0.0f64);
    for (k, r) in a.iter().enumerate() {
        let p = se_cov(k);
        let n = r.stats.count as f64;
        let (mb, cb) = b(k);
        for i in 0..6 {
            zm = zm.max((r.stats.mean[i] - mb[i]).abs() / (p[(i, i)] / n).sqrt());
            for j in 0..6 {
                let se = ((p[(i, i)] * p[(j, j)] + p[(i, j)] * p[(i, j)]) / (n - 1.0)).sqrt();
                zc = zc.max((r.stats.cov[(i, j)] - cb[(i, j)]).abs() / se);
            }
        }
    }
    (zm, zc)
}

/// Max step-halving change on the real plan, nonlinear dynamics, same Brownian paths:
/// `s` substeps whose increments are the sums of two draws against `2 s` substeps of
/// one draw each, in standard errors of the finer run.
fn halving_change(n: usize, seed: u64, s: usize) -> ((f64, f64), Vec<NodeReport>) {
    let (plan, c, r_min, _) = real_plan();
    let mut coarse = McConfig::new(n, seed);
    coarse.substeps = s;
    coarse.brownian_refine = 2;
    let mut fine = coarse.clone();
    fine.substeps = 2 * s;
    fine.brownian_refine = 1;
    let (a, _) = collect_with(plan, c, *r_min, &coarse);
    let (f, _) = collect_with(plan, c, *r_min, &fine);
    let z = max_z(
        &a,
        |k| (f[k].stats.mean, f[k].stats.cov),
        |k| f[k].stats.cov,
    );
    (z, f)
}

#[test]
fn halving_the_scenario_step_changes_the_moments_far_less_than_sampling_error() {
    // The scenario's step (4 substeps per interval) on the real plan of the paper
    // scenario, N = 4000 as in the paper.
    let (plan, c, r_min, substeps) = real_plan();
    let ((zm, zc), f) = halving_change(4000, 7, *substeps);
    // "Far less": under 5 % of a standard error at every node (measured at 4 -> 8
    // substeps: 0.00 % for the means, 0.09 % for the covariances; see the scenario
    // files).
    eprintln!(
        "halving {substeps} -> {}: means {zm} SE, cov {zc} SE",
        2 * substeps
    );
    assert!(
        zm < 0.05 && zc < 0.05,
        "step halving moved means by {zm} SE, covariances by {zc} SE"
    );
    // The comparison sees the step error: one halving coarser the covariances'
    // change is larger by more than first order in h would make it (measured
    // 0.34 % at 2 -> 4 substeps, 3.8 times the 4 -> 8 change; the means' change is
    // at the rounding level at 4 -> 8).
    let ((cm, cc), _) = halving_change(4000, 7, substeps / 2);
    eprintln!(
        "halving {} -> {substeps}: means {cm} SE, cov {cc} SE",
        substeps / 2
    );
    assert!(cm > zm && cc > 2.5 * zc, "{cm} {cc} vs {zm} {zc}");
    // And the check can fail: different seeds differ by order one standard error.
    let mut other = McConfig::new(4000, 8);
    other.substeps = 2 * substeps;
    let (o, _) = collect_with(plan, c, *r_min, &other);
    let (om, oc) = max_z(
        &o,
        |k| (f[k].stats.mean, f[k].stats.cov),
        |k| f[k].stats.cov,
    );
    eprintln!("other seed: {om} {oc}");
    assert!(
        om > 1.0 && oc > 1.0,
        "independent runs differ by {om}, {oc} SE"
    );
}

#[test]
fn the_step_converges_pathwise_faster_than_first_order() {
    // Strong order, on the real plan with the nonlinear dynamics: the same
    // Brownian paths and bridge areas at 2, 4 and 16 substeps (increments and areas
    // of the finest run composed into the coarser ones), each particle's state
    // against its 16-substep state, in planned standard deviations. First order
    // would halve the error per halving of the step; the bridge areas make it 1.5
    // or better (measured: a factor of about 4, the drift's RK4 and the noise's
    // second-order terms left).
    let (plan, c, r_min, _) = real_plan();
    let n = 256usize;
    let clouds = |s: usize| {
        let mut cfg = McConfig::new(n, 11);
        cfg.substeps = s;
        cfg.brownian_refine = 16 / s;
        cfg.cloud_cap = n;
        let (out, _) = collect_with(plan, c, *r_min, &cfg);
        out.into_iter()
            .map(|r| r.cloud.expect("clouds asked for").states)
            .collect::<Vec<_>>()
    };
    let (c2, c4, c16) = (clouds(2), clouds(4), clouds(16));
    let rms = |a: &[Vec<crate::linalg::Vec6>]| {
        let mut worst = 0.0f64;
        for (k, (x, y)) in a.iter().zip(&c16).enumerate() {
            assert_eq!(x.len(), n);
            let sd: [f64; 6] = std::array::from_fn(|i| plan.nodes[k].cov[(i, i)].sqrt());
            let ss: f64 = x
                .iter()
                .zip(y)
                .map(|(p, q)| (0..6).map(|i| ((p[i] - q[i]) / sd[i]).powi(2)).sum::<f64>())
                .sum();
            worst = worst.max((ss / (6 * n) as f64).sqrt());
        }
        worst
    };
    let (e2, e4) = (rms(&c2), rms(&c4));
    eprintln!(
        "pathwise rms against 16 substeps: {e2:e} (2), {e4:e} (4), ratio {}",
        e2 / e4
    );
    assert!(e2 / e4 > 2.5, "the error fell by {} per halving", e2 / e4);
    // Small in absolute terms too: the 4-substep paths within 1e-4 of a standard
    // deviation of the 16-substep ones.
    assert!(e4 < 1e-4, "{e4}");
}

/// The covariance the discrete scheme itself propagates under the linearized
/// dynamics, built from the model's Jacobian ([`super::sde::linear_maps`]): per
/// substep d' = R d + W_g g + W_a a, g = sigma_n dW (cov sigma_n^2 h I3) and
/// a = sigma_n I the bridge area (cov sigma_n^2 h^3 / 12 I3, independent of g).
fn scheme_covariance(plan: &Plan, substeps: usize) -> Vec<Mat6> {
    let model = Cr3bp::new(plan.mu);
    let s2 = plan.sigma_n * plan.sigma_n;
    let mut p = plan.nodes[0].cov;
    let mut out = vec![p];
    let mut st = Vec::new();
    for w in plan.nodes.windows(2) {
        let h = (w[1].t - w[0].t) / substeps as f64;
        interval_stages(
            &model, &w[0].mean, &w[0].gain, &w[1].gain, substeps, h, &mut st,
        );
        for sub in &st {
            let m = linear_maps(&model, sub, h);
            p = m.r * p * m.r.transpose()
                + m.wg * m.wg.transpose() * (s2 * h)
                + m.wa * m.wa.transpose() * (s2 * h * h * h / 12.0);
        }
        out.push(p);
    }
    out
}

#[test]
fn linearized_monte_carlo_reproduces_the_planned_covariances() {
    let plan = paper_plan(8);
    let mut cfg = McConfig::new(4000, 2026);
    cfg.dynamics = Dynamics::Linearized;
    let (mc, _) = collect(&plan, &cfg);

    // The discretization mismatch, quantified: the scheme's exact covariance
    // against the covariance ODE, in Wishart standard errors for N = 4000.
    let sch = scheme_covariance(&plan, 8);
    let n = 4000.0;
    let mut mismatch = 0.0f64;
    for (k, node) in plan.nodes.iter().enumerate() {
        let p = node.cov;
        for i in 0..6 {
            for j in 0..6 {
                let se = ((p[(i, i)] * p[(j, j)] + p[(i, j)] * p[(i, j)]) / (n - 1.0)).sqrt();
                mismatch = mismatch.max((sch[k][(i, j)] - p[(i, j)]).abs() / se);
            }
        }
    }
    eprintln!("mismatch {mismatch} SE");
    assert!(mismatch < 1e-3, "scheme vs covariance ODE: {mismatch} SE");

    // Sampling error only: each entry within 5 standard errors of the plan (3150
    // correlated comparisons; even independent ones exceed 5 SE with p < 2e-3),
    // plus the mismatch.
    let (zm, zc) = max_z(
        &mc,
        |k| (plan.nodes[k].mean, plan.nodes[k].cov),
        |k| plan.nodes[k].cov,
    );
    eprintln!("linearized: means {zm} SE, cov {zc} SE");
    assert!(zm < 5.0, "means off the plan by {zm} SE");
    assert!(zc < 5.0 + mismatch, "covariances off the plan by {zc} SE");
    // Not suspiciously good either: real sampling noise shows up.
    assert!(zc > 1.0 && zm > 1.0);
}

/// Largest |a - b| / se over nodes and entries, se the Wishart standard error for
/// N = `n` draws from the plan's P_k.
fn max_cov_se(plan: &Plan, a: &[Mat6], b: &[Mat6], n: f64) -> f64 {
    let mut z = 0.0f64;
    for (k, node) in plan.nodes.iter().enumerate() {
        let p = node.cov;
        for i in 0..6 {
            for j in 0..6 {
                let se = ((p[(i, i)] * p[(j, j)] + p[(i, j)] * p[(i, j)]) / (n - 1.0)).sqrt();
                z = z.max((a[k][(i, j)] - b[k][(i, j)]).abs() / se);
            }
        }
    }
    z
}

#[test]
fn linearized_monte_carlo_on_the_real_plan_reproduces_the_causal_covariance() {
    // The consistency check on the guidance plan. Three covariances:
    // - P_k(SDP), the plan's, which assumes the first-order-hold control between
    //   u_k = K_k (x_k - mu_k) and u_{k+1};
    // - P_k(causal), what the realizable u = K(t)(x - mu(t)) gives under the
    //   linearized dynamics (closed-loop Lyapunov ODE, `steering::closed_loop`);
    // - P_k(scheme), what the engine's discrete step propagates exactly.
    let (plan, c, r_min, substeps) = real_plan();
    let n = 4000usize;
    let causal = closed_loop::covariances(plan, 32).unwrap();
    let scheme = scheme_covariance(plan, *substeps);
    let sdp: Vec<Mat6> = plan.nodes.iter().map(|nd| nd.cov).collect();

    // The discretization mismatch, quantified (also in relative Frobenius norm:
    // 1.5e-3, and 3.6e-3 for sigma = 1e-6, where it is 0.35 SE).
    let (rel, at) = closed_loop::relative_mismatch(plan, &causal).unwrap();
    let mismatch = max_cov_se(plan, &causal, &sdp, n as f64);
    let step = max_cov_se(plan, &scheme, &causal, n as f64);
    eprintln!(
        "causal vs SDP: {rel:e} relative (node {at}), {mismatch} SE; scheme vs causal {step} SE"
    );
    // Real but below the sampling error of 4000 particles (0.21 SE measured); the
    // engine's own step error is far smaller still.
    assert!(mismatch > 0.02 && mismatch < 1.0, "{mismatch} SE");
    assert!(step < 0.01, "scheme vs closed-loop ODE: {step} SE");
    // Deterministically, the engine's scheme realizes the causal policy, not the
    // first-order hold: it is 100 times closer to P(causal) than to P(SDP).
    let off = max_cov_se(plan, &scheme, &sdp, n as f64);
    assert!(
        step < 0.05 * off,
        "scheme: {step} SE from causal, {off} SE from SDP"
    );

    let mut cfg = McConfig::new(n, 2027);
    cfg.substeps = *substeps;
    cfg.dynamics = Dynamics::Linearized;
    let (mc, _) = collect_with(plan, c, *r_min, &cfg);
    // Sampling error only: each entry within 5 standard errors (3150 correlated
    // comparisons; even independent ones exceed 5 SE with p < 2e-3) of the causal
    // covariance, plus the scheme's step error.
    let (zm, zc) = max_z(&mc, |k| (plan.nodes[k].mean, causal[k]), |k| causal[k]);
    eprintln!("linearized vs causal: means {zm} SE, cov {zc} SE");
    assert!(zm < 5.0, "means off the reference by {zm} SE");
    assert!(
        zc < 5.0 + step,
        "covariances off the causal ones by {zc} SE"
    );
    // And of the plan's, within sampling error plus the quantified mismatch.
    let (_, zs) = max_z(&mc, |k| (plan.nodes[k].mean, sdp[k]), |k| sdp[k]);
    eprintln!("linearized vs SDP: cov {zs} SE");
    assert!(
        zs < 5.0 + step + mismatch,
        "covariances off the plan by {zs} SE"
    );
    // Not suspiciously good either: real sampling noise shows up.
    assert!(zc > 1.0 && zm > 1.0);
}

/// Standard normal CDF.
fn phi(x: f64) -> f64 {
    0.5 * libm::erfc(-x / std::f64::consts::SQRT_2)
}

#[test]
fn violation_counts_match_the_gaussian_and_the_snapshots() {
    // Linearized dynamics: positions are exactly Gaussian N(mu_k, P_k), so the
    // half-space violation probability is Phi((r_min - d) / sqrt(n^T P n)) with d the
    // distance from the mean to the chaser (the tangent plane faces the mean).
    let plan = paper_plan(8);
    let (c, r_min) = chaser(&plan);
    let n = 4000usize;
    let mut cfg = McConfig::new(n, 11);
    cfg.dynamics = Dynamics::Linearized;
    cfg.snapshot_nodes = vec![0, 40, 100, 149];
    cfg.snapshot_cap = n;
    let (mc, _) = collect(&plan, &cfg);
    for r in &mc {
        let node = &plan.nodes[r.stats.k];
        let m = Vec3::new(node.mean[0], node.mean[1], node.mean[2]);
        let d = m - c[r.stats.k];
        let u = d / d.norm();
        let prr = node.cov.fixed_view::<3, 3>(0, 0);
        let p = phi((r_min - d.norm()) / (u.transpose() * prr * u)[0].sqrt());
        let se = (p * (1.0 - p) / n as f64).sqrt();
        let frac = r.stats.violations_halfspace as f64 / n as f64;
        assert!(
            (frac - p).abs() < 5.0 * se + 1e-12,
            "node {}: {frac} vs {p}",
            r.stats.k
        );
        assert!(r.stats.violations_ball <= r.stats.violations_halfspace);
        if let Some(pos) = &r.snapshot {
            let ball = pos
                .iter()
                .filter(|x| (*x - c[r.stats.k]).norm() <= r_min)
                .count();
            assert_eq!(ball as u64, r.stats.violations_ball, "node {}", r.stats.k);
        }
    }
    assert!(mc[0].stats.violations_halfspace > 100);
}

#[test]
fn out_of_range_particles_are_counted_as_diverged_not_averaged() {
    // Make node 5's planned x-sigma 2^-20 of the true spread: particles beyond one
    // true sigma in x are then beyond 2^20 planned sigmas, i.e. diverged, a
    // fraction 2 Phi(-1) = 0.3173 of them.
    let mut plan = paper_plan(8);
    let (c, r_min) = chaser(&plan);
    let mut cfg = McConfig::new(4000, 5);
    cfg.dynamics = Dynamics::Linearized;
    let (good, _) = collect(&plan, &cfg);
    let true_var = good[5].stats.cov[(0, 0)];
    plan.nodes[5].cov[(0, 0)] = true_var / (1u64 << 40) as f64;
    let mut out = Vec::new();
    let s = run(&plan, &c, r_min, &cfg, |r| out.push(r), |_, _| {}).unwrap();
    let frac = s.diverged as f64 / 4000.0;
    let p = 2.0 * phi(-1.0);
    assert!(
        (frac - p).abs() < 5.0 * (p * (1.0 - p) / 4000.0).sqrt(),
        "{frac}"
    );
    assert_eq!(out[4].sums.diverged, 0);
    assert_eq!(out[5].sums.diverged, s.diverged);
    assert_eq!(out[149].sums.count + s.diverged, 4000);
    assert!(s.divergences.iter().all(|d| d.node == 5));
    assert!(out
        .iter()
        .all(|r| r.stats.cov.iter().all(|v| v.is_finite())));
}

#[test]
fn bad_input_is_refused_with_its_name() {
    let plan = paper_plan(2);
    let (c, r) = chaser(&plan);
    let cfg = McConfig::new(100, 1);
    let err = |plan: &Plan, c: &[Vec3], r: f64, cfg: &McConfig| {
        run(plan, c, r, cfg, |_| {}, |_, _| {})
            .unwrap_err()
            .to_string()
    };
    assert!(err(&plan, &c, r, &McConfig::new(0, 1)).contains("particles"));
    assert!(err(&plan, &c[1..], r, &cfg).contains("chaser"));
    assert!(err(&plan, &c, f64::NAN, &cfg).contains("r_min"));
    let mut bad = cfg.clone();
    bad.snapshot_nodes = vec![150];
    assert!(err(&plan, &c, r, &bad).contains("snapshot_nodes"));
    bad = cfg.clone();
    bad.shard = 50..101;
    assert!(err(&plan, &c, r, &bad).contains("shard"));
    let mut p = plan.clone();
    p.nodes[3].cov[(2, 2)] = f64::NAN;
    assert!(err(&p, &c, r, &cfg).contains("plan.nodes[3].cov"));
    p = plan.clone();
    p.nodes[0].cov[(0, 1)] = 1.0;
    p.nodes[0].cov[(1, 0)] = 1.0;
    assert!(err(&p, &c, r, &cfg).contains("plan.nodes[0].cov"));
    p = plan.clone();
    p.nodes[7].t = p.nodes[6].t;
    assert!(err(&p, &c, r, &cfg).contains("plan.nodes[7].t"));
}

/// The plan with its initial covariance (and every node's) scaled by s^2 and its
/// noise by s: the cloud shrinks by s about the same reference and feedback.
fn shrunk(plan: &Plan, s: f64) -> Plan {
    let mut p = plan.clone();
    for n in &mut p.nodes {
        n.cov *= s * s;
    }
    p.sigma_n *= s;
    p
}

#[test]
fn a_linearized_run_with_the_same_seed_is_the_twin_cloud() {
    // Common random numbers: a particle's k-th deviate depends on (seed, particle,
    // k) only, not on the dynamics, so a run with `Dynamics::Linearized` and the
    // same seed, on the shard of the cloud's particles alone, propagates the same
    // initial draws and Brownian increments. Particle by particle the two clouds
    // then differ by the nonlinearity alone, whose leading term is quadratic in the
    // deviation from the reference: relative to the cloud's spread the gap is
    // proportional to the cloud's size, so shrinking the initial covariance and the
    // noise tenfold shrinks it tenfold. Clouds of different draws differ by the
    // spread itself at any size (sqrt(2) of it in rms; with 2000 particles the
    // sampling error of that ratio is about 2 %).
    let (plan, c, r_min, substeps) = real_plan();
    let (n, cap) = (4000, 2000);
    let clouds = |plan: &Plan, seed: u64, dynamics: Dynamics, shard: std::ops::Range<usize>| {
        let mut cfg = McConfig::new(n, seed);
        cfg.substeps = *substeps;
        cfg.dynamics = dynamics;
        cfg.cloud_cap = cap;
        cfg.shard = shard;
        let (out, s) = collect_with(plan, c, *r_min, &cfg);
        assert_eq!(s.diverged, 0);
        out.into_iter()
            .map(|r| r.cloud.unwrap())
            .collect::<Vec<_>>()
    };
    // rms over particles of |a - b| (positions), over the rms distance from a's mean.
    let rms_gap = |a: &super::Cloud, b: &super::Cloud| {
        let pos = |c: &super::Cloud| -> Vec<Vec3> {
            c.states
                .iter()
                .map(|x| x.fixed_rows::<3>(0).into_owned())
                .collect()
        };
        let (a, b) = (pos(a), pos(b));
        let mean = a.iter().sum::<Vec3>() / a.len() as f64;
        let spread = a.iter().map(|x| (x - mean).norm_squared()).sum::<f64>();
        let gap = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).norm_squared())
            .sum::<f64>();
        (gap / spread).sqrt()
    };
    let gaps = |plan: &Plan| {
        let nonlinear = clouds(plan, 3, Dynamics::Nonlinear, 0..n);
        let twin = clouds(plan, 3, Dynamics::Linearized, 0..cap);
        let other = clouds(plan, 4, Dynamics::Linearized, 0..cap);
        assert_eq!(nonlinear[0], twin[0], "the same initial draws");
        (1..nonlinear.len())
            .map(|k| {
                assert_eq!(nonlinear[k].index, twin[k].index, "node {k}");
                assert_eq!(twin[k].index.len(), cap, "node {k}");
                let o = rms_gap(&nonlinear[k], &other[k]);
                assert!(
                    (o - std::f64::consts::SQRT_2).abs() < 0.2,
                    "node {k}: other seed {o}"
                );
                rms_gap(&nonlinear[k], &twin[k])
            })
            .collect::<Vec<_>>()
    };
    let full = gaps(plan);
    let small = gaps(&shrunk(plan, 0.1));
    let worst = full.iter().cloned().fold(0.0, f64::max);
    eprintln!("largest twin gap: {worst:.4} of the spread at full size");
    assert!(worst < 0.5, "the twin differs by {worst} of the spread");
    // Where the gap is not tiny, its ratio is the size ratio up to the cubic
    // terms (of the order of the gap itself relative to the quadratic ones).
    let ratios: Vec<(usize, f64)> = (full.iter().zip(&small).enumerate())
        .filter(|(_, (f, _))| **f > 1e-3)
        .map(|(k, (f, s))| (k + 1, f / s))
        .collect();
    let (lo, hi) = ratios
        .iter()
        .fold((f64::MAX, 0.0f64), |(l, h), r| (l.min(r.1), h.max(r.1)));
    eprintln!(
        "gap ratio, size 1 over size 0.1: {lo:.2} to {hi:.2} over {} nodes",
        ratios.len()
    );
    assert!(
        ratios.len() > 100,
        "the gap is too small to measure at most nodes"
    );
    for (k, ratio) in ratios {
        assert!((8.0..12.5).contains(&ratio), "node {k}: gap ratio {ratio}");
    }
}

#[test]
fn the_scheme_covariance_converges_at_third_order() {
    // The covariance the scheme propagates (linearized dynamics, real plan)
    // against the closed-loop Lyapunov ODE, in Wishart standard errors of a
    // million-particle run: the second-order noise terms make the error fall 8
    // times per halving (third order; 4 times without them, second order).
    let (plan, _, _, _) = real_plan();
    let causal = closed_loop::covariances(plan, 64).unwrap();
    let e: Vec<f64> = [1, 2, 4]
        .iter()
        .map(|&s| max_cov_se(plan, &scheme_covariance(plan, s), &causal, 1e6))
        .collect();
    eprintln!("scheme vs closed-loop ODE, SE at N = 1e6: {e:?}");
    assert!(e[0] / e[1] > 6.5 && e[1] / e[2] > 6.5, "{e:?}");
    // Small at one substep already: below 2 % of a million-particle standard error.
    assert!(e[0] < 0.02, "{e:?}");
}
