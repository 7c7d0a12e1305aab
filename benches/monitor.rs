//! Monitor speed: one node's verdict (all gammas, exact ball probability included),
//! the per-plan precomputation (bounds by both integrations, keep-out geometry,
//! nominal and robust risks) for the paper's 150 nodes, and the k-NN estimate of the
//! non-Gaussian part of one node's cloud (4000 and 16384 particles, calibrated by
//! the table or by a Gaussian twin; the run's cost is 150 times one node's) and its
//! k-NN search alone (the whole cloud, one of its 8 blocks).
//!
//! The 9:2 NRHO's solved plan adds the case where the keep-out quadrature is
//! expensive (a covariance stretched to 15 km by 30 m at perilune against a 5 km
//! ball 40 km away): the per-plan precomputation and the verdict at perilune.
//!
//! The paper's plan is synthetic (node means from RK4 of the CR3BP drift over one period,
//! constant P0, zero gains), which exercises exactly the same code as a solved plan.

use criterion::{criterion_group, criterion_main, Criterion};
use klguard::dynamics::Cr3bp;
use klguard::entropy::bound::rk4_drift;
use klguard::entropy::knn::{non_gaussian, whiten, Calibration};
use klguard::entropy::neighbours::{nearest_sq_distances, tree_nearest_sq_distances_of};
use klguard::entropy::scan;
use klguard::linalg::{Mat36, Mat6, Vec3, Vec6};
use klguard::montecarlo::NodeStats;
use klguard::scenario::Scenario;
use klguard::steering::{OrbitSummary, Plan, PlanNode, PlanStatus, SdpSummary};
use klguard::verdict::Monitor;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::hint::black_box;

const PAPER: &str = include_str!("../scenarios/paper-sigma5e-6.toml");

fn plan(sc: &Scenario) -> Plan {
    let model = Cr3bp::new(sc.system.mu);
    let n = sc.steering.nodes;
    let dt = sc.reference.period_tu / (n - 1) as f64;
    let mut x = Vec6::from_column_slice(&sc.reference.initial_state);
    let mut nodes = Vec::with_capacity(n);
    for k in 0..n {
        nodes.push(PlanNode {
            k,
            t: k as f64 * dt,
            mean: x,
            cov: sc.p0(),
            gain: Mat36::zeros(),
        });
        for _ in 0..20 {
            x = rk4_drift(&model, &x, dt / 20.0);
        }
    }
    Plan {
        units: sc.units(),
        mu: sc.system.mu,
        sigma_n: sc.sigma_n(),
        orbit: OrbitSummary {
            x0: sc.reference.initial_state,
            vy0: sc.reference.initial_state[4],
            period_tu: sc.reference.period_tu,
            closure_error_uncorrected: 0.0,
            closure_error: 0.0,
            jacobi: 0.0,
        },
        sdp: SdpSummary {
            status: PlanStatus::Synthetic,
            iterations: 0,
            objective: 0.0,
            relaxation_gap: 0.0,
            recursion_consistency: 0.0,
            solve_seconds: 0.0,
            p_sensitivity: None,
            p_sensitivity_skipped: None,
        },
        nodes,
        chaser: Vec::new(),
    }
}

/// Chaser 1500 km off the reference at node 127 (0.85 T), drifting 300 km per node.
fn chaser(plan: &Plan, lu_km: f64) -> Vec<Vec3> {
    plan.nodes
        .iter()
        .map(|nd| {
            let v = Vec3::new(nd.mean[3], nd.mean[4], 0.0);
            let nrm = Vec3::z().cross(&v).normalize();
            let gap = 1500.0 + 300.0 * (nd.k as f64 - 127.0).abs();
            Vec3::new(nd.mean[0], nd.mean[1], nd.mean[2]) + nrm * gap / lu_km
        })
        .collect()
}

fn benches(c: &mut Criterion) {
    let sc = Scenario::from_toml(PAPER, "paper").unwrap();
    let plan = plan(&sc);
    let ch = chaser(&plan, sc.units().lu_km);
    let monitor = Monitor::new(&plan, &sc, &ch).unwrap();

    // Statistics near the conjunction and far from it (moments slightly off the plan).
    for (label, k) in [("conjunction_node", 127usize), ("far_node", 40)] {
        let nd = &plan.nodes[k];
        let stats = NodeStats {
            k,
            count: 4000,
            mean: nd.mean + Vec6::new(1e-4, -5e-5, 2e-5, 1e-6, 0.0, 0.0),
            cov: nd.cov * 1.05 + Mat6::from_diagonal_element(1e-12),
            violations_ball: 1,
            violations_halfspace: 3,
        };
        monitor.evaluate(&stats, None).unwrap();
        c.bench_function(&format!("verdict_one_node_{label}"), |b| {
            b.iter(|| monitor.evaluate(black_box(&stats), None).unwrap())
        });
    }
    // The pieces of one verdict.
    for (label, k) in [("conjunction_node", 127usize), ("far_node", 40)] {
        let nd = &plan.nodes[k];
        let ko = monitor.keepout(k).unwrap();
        let r = Vec3::new(nd.mean[0], nd.mean[1], nd.mean[2]);
        let prr = nd.cov.fixed_view::<3, 3>(0, 0).into_owned();
        c.bench_function(&format!("ball_probability_{label}"), |b| {
            b.iter(|| {
                klguard::risk::ball::ball_probability(black_box(&r), &prr, &ko.center, ko.radius)
                    .unwrap()
            })
        });
        let lp = klguard::risk::ball::ball_probability(&r, &prr, &ko.center, ko.radius)
            .unwrap()
            .ln_p;
        c.bench_function(&format!("robust_bound_{label}"), |b| {
            b.iter(|| klguard::risk::robust::robust_bound_ln(black_box(lp), 7e-3).unwrap())
        });
    }
    c.bench_function("monitor_new_150_nodes", |b| {
        b.iter(|| Monitor::new(black_box(&plan), &sc, &ch).unwrap())
    });

    // The k-NN estimate on a bent Gaussian cloud (a mildly non-Gaussian map of the
    // twin's draws), as at mid-revolution.
    let mut g = c.benchmark_group("knn");
    g.sample_size(10);
    for m in [4000usize, 16384] {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(9);
        let twin: Vec<Vec6> = (0..m)
            .map(|_| Vec6::from_fn(|_, _| StandardNormal.sample(&mut rng)))
            .collect();
        let cloud: Vec<Vec6> = twin
            .iter()
            .map(|z| {
                let mut w = *z;
                w[1] += 0.2 * z[0] * z[0];
                w
            })
            .collect();
        // The exact k-NN search alone (6 nearest, the point itself excluded), on the
        // whitened cloud, and on one of the 8 blocks.
        let white = whiten("c", &cloud).unwrap();
        g.bench_function(format!("neighbours_{m}"), |b| {
            b.iter(|| nearest_sq_distances(black_box(&white), 5))
        });
        // The three exact searches the estimate chooses between, the first quarter
        // of the cloud the queries (as the estimate takes them).
        g.bench_function(format!("tree_quarter_{m}"), |b| {
            b.iter(|| tree_nearest_sq_distances_of(black_box(&white), m / 4, 5))
        });
        g.bench_function(format!("scan_quarter_{m}"), |b| {
            b.iter(|| scan::nearest_sq_distances_of(black_box(&white), m / 4, 5))
        });
        g.bench_function(format!("pruned_quarter_{m}"), |b| {
            b.iter(|| scan::pruned_nearest_sq_distances_of(black_box(&white), m / 4, 5))
        });
        let block = whiten("c", &cloud[..m / 8]).unwrap();
        g.bench_function(format!("neighbours_block_of_{m}"), |b| {
            b.iter(|| nearest_sq_distances(black_box(&block), 5))
        });
        g.bench_function(format!("non_gaussian_table_{m}"), |b| {
            b.iter(|| non_gaussian("c", black_box(&cloud), 5, Calibration::Table).unwrap())
        });
        g.bench_function(format!("non_gaussian_twin_{m}"), |b| {
            b.iter(|| non_gaussian("c", black_box(&cloud), 5, Calibration::Twin(&twin)).unwrap())
        });
    }
    g.finish();
}

fn nrho(c: &mut Criterion) {
    let text = include_str!("../scenarios/nrho-9-2-south.toml");
    let sc = Scenario::from_toml(text, "nrho-9-2-south").unwrap();
    let plan = klguard::steering::planner::plan(&sc).unwrap();
    let ch = plan.chaser_positions();
    let monitor = Monitor::new(&plan, &sc, &ch).unwrap();
    let mut g = c.benchmark_group("monitor-nrho");
    g.sample_size(10);
    g.bench_function("monitor_new_150_nodes", |b| {
        b.iter(|| Monitor::new(black_box(&plan), &sc, &ch).unwrap())
    });
    // At perilune (node 75), moments slightly off the plan's.
    let nd = &plan.nodes[75];
    let stats = NodeStats {
        k: 75,
        count: 4000,
        mean: nd.mean + Vec6::new(2e-8, -1e-8, 1e-8, 0.0, 0.0, 0.0),
        cov: nd.cov * 1.05,
        violations_ball: 40,
        violations_halfspace: 60,
    };
    g.bench_function("verdict_perilune_node", |b| {
        b.iter(|| monitor.evaluate(black_box(&stats), None).unwrap())
    });
    g.finish();
}

criterion_group!(monitor_benches, benches, nrho);
criterion_main!(monitor_benches);
