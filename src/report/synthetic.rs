//! A synthetic but well-formed run of the paper scenario, for the report's tests:
//! the reference (corrected orbit, node means, chaser) is the real one of
//! `steering::reference`, the KLD bound is the Euler recursion of `entropy::bound`
//! with the real Hessians, and the robust bounds are `risk::robust`'s B(λ) minimized
//! numerically. What is invented: the planned covariance (a smooth
//! breathing ellipse along the velocity instead of an SDP solution), the surrogate
//! KLD (sampling noise plus a fraction of the bound), the ball risk (small-ball
//! approximation: density at the chaser times the ball's volume) and the particles.

use std::collections::BTreeMap;

use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::figdata::{FigureData, Snapshot};
use super::{PlanSummary, Report, Summary};
use crate::linalg::{Mat3, Mat36, Mat6, Vec3, Vec6};
use crate::risk::robust::robust_bound;
use crate::scenario::Scenario;
use crate::steering::reference::reference;
use crate::steering::{Plan, PlanNode, PlanStatus, SdpSummary};
use crate::verdict::{Flag, Verdict};

pub(crate) const PAPER: &str = include_str!("../../scenarios/paper-sigma5e-6.toml");

fn r3(x: &Vec6) -> Vec3 {
    Vec3::new(x[0], x[1], x[2])
}

/// 0.5 erfc(x / sqrt 2): the standard normal upper tail.
fn upper_tail(x: f64) -> f64 {
    0.5 * libm::erfc(x / std::f64::consts::SQRT_2)
}

/// The robust bound and lambda* (the monitor's own function).
fn min_bound(eps: f64, r: f64) -> (f64, Option<f64>) {
    let rb = robust_bound(eps, r).expect("valid eps and R");
    (rb.bound, rb.lambda_star)
}

/// The synthetic report and figure data.
pub(crate) fn paper_run() -> (Report, FigureData) {
    let scenario = Scenario::from_toml(PAPER, "paper").expect("paper scenario");
    let refr = reference(&scenario).expect("paper reference");
    let units = refr.units;
    let sys = refr.model;
    let n = scenario.steering.nodes;
    let period = refr.orbit.period;
    let dt = period / (n - 1) as f64;
    let sigma_n = refr.sigma_n;
    let lu = units.lu_km;
    let sr0 = scenario.steering.initial_sigma_pos_km / lu;
    let sv0 = scenario.steering.initial_sigma_vel_km_s / units.vu_km_s;
    let means = refr.means.clone();
    let chaser = refr.chaser.clone();
    let cov = |k: usize| -> Mat6 {
        let s = (std::f64::consts::PI * k as f64 / (n - 1) as f64)
            .sin()
            .powi(2);
        let v = Vec3::new(means[k][3], means[k][4], 0.0).normalize();
        let nrm = Vec3::new(-v[1], v[0], 0.0);
        let (sa, sc) = (sr0 * (1.0 + 1.5 * s), sr0 * (1.0 + 0.4 * s));
        let prr = sa * sa * v * v.transpose()
            + sc * sc * nrm * nrm.transpose()
            + sr0 * sr0 * Vec3::z() * Vec3::z().transpose();
        let mut p = Mat6::zeros();
        p.fixed_view_mut::<3, 3>(0, 0).copy_from(&prr);
        p.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(Mat3::identity() * (sv0 * sv0 * (1.0 + s))));
        p
    };
    let covs: Vec<Mat6> = (0..n).map(cov).collect();

    // The Euler recursion of the bound with the real Hessians.
    let gammas = scenario.risk.gammas.clone();
    let rate = |k: usize| -> f64 {
        let h = sys.hessians(&means[k]);
        let mut s = 0.0;
        for hi in &h[3..6] {
            let hp = hi * covs[k];
            s += hp.trace().powi(2) + 2.0 * (hp * hp).trace();
        }
        s / (8.0 * sigma_n * sigma_n)
    };
    let rates: Vec<f64> = (0..n).map(rate).collect();
    let mut bound = vec![vec![0.0f64; gammas.len()]; n];
    let mut fine = vec![vec![0.0f64; gammas.len()]; n];
    for k in 0..n - 1 {
        for (j, g) in gammas.iter().enumerate() {
            let c = (1.0 + g) / std::f64::consts::SQRT_2;
            let rb = bound[k][j];
            bound[k + 1][j] = rb + dt * rates[k] * (1.0 + c * rb.sqrt());
            let rf = fine[k][j];
            let rm = 0.5 * (rates[k] + rates[k + 1]);
            fine[k + 1][j] = rf + dt * rm * (1.0 + c * rf.sqrt());
        }
    }

    let np = scenario.montecarlo.particles;
    let nf = np as f64;
    let floor = 27.0 / (2.0 * nf);
    let threshold = 55.5 / (2.0 * nf);
    let tol = scenario.risk.tolerance;
    let r_min = scenario.keep_out_lu();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    let mut nodes = Vec::with_capacity(n);
    for k in 0..n {
        let chi2: f64 = (0..27)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut rng);
                z * z
            })
            .sum();
        let sur = chi2 / (2.0 * nf) + 0.3 * bound[k][0];
        let prr = covs[k].fixed_view::<3, 3>(0, 0).into_owned();
        let d = r3(&means[k]) - r3(&chaser[k]);
        let ball = |p: &Mat3| -> f64 {
            let inv = p.try_inverse().expect("SPD");
            let m2 = d.dot(&(inv * d));
            let dens = (-0.5 * m2).exp()
                / ((2.0 * std::f64::consts::PI).powf(1.5) * p.determinant().sqrt());
            (dens * 4.0 / 3.0 * std::f64::consts::PI * r_min.powi(3)).min(1.0)
        };
        let nominal = ball(&prr);
        let dn = d.norm();
        let nh = d / dn;
        let hs = upper_tail((dn - r_min) / (nh.dot(&(prr * nh))).sqrt());
        let infl = 1.0 + 20.0 * (sur - floor).max(0.0);
        let surrogate = ball(&(prr * infl));
        let hits = (0..np).filter(|_| rng.random::<f64>() < surrogate).count();
        let p_emp = hits as f64 / nf;
        let z2 = 1.96f64 * 1.96;
        let centre = (hits as f64 + z2 / 2.0) / (nf + z2);
        let half = 1.96 / (nf + z2) * (hits as f64 * (nf - hits as f64) / nf + z2 / 4.0).sqrt();
        let ci = [(centre - half).max(0.0), (centre + half).min(1.0)];
        let (rb, ls): (Vec<f64>, Vec<Option<f64>>) =
            bound[k].iter().map(|r| min_bound(nominal, *r)).unzip();
        let (rbh, lsh): (Vec<f64>, Vec<Option<f64>>) =
            bound[k].iter().map(|r| min_bound(hs, *r)).unzip();
        // The non-Gaussian part: a fraction of the bound plus noise; unavailable at a
        // few nodes, as without a particle cloud.
        let ng_se = 1e-3;
        let ng = (!(10..13).contains(&k)).then(|| {
            let z: f64 = StandardNormal.sample(&mut rng);
            0.5 * bound[k][0] + ng_se * z
        });
        let mut flags = Vec::new();
        let bmin = bound[k].iter().copied().fold(f64::INFINITY, f64::min);
        if sur > bmin + (threshold - floor) {
            flags.push(Flag::SurrogateExceedsBound);
        }
        if nominal <= tol && rb.iter().any(|b| *b > tol) {
            flags.push(Flag::RobustBoundExceedsTolerance);
        }
        if nominal > tol {
            flags.push(Flag::NominalExceedsTolerance);
        }
        if surrogate > nominal {
            flags.push(Flag::SurrogateRiskExceedsNominal);
        }
        if ci[0] > nominal {
            flags.push(Flag::EmpiricalRiskExceedsNominal);
        }
        if ci[0] > tol {
            flags.push(Flag::EmpiricalExceedsTolerance);
        }
        let truth_se = ng.map(|_| (ng_se * ng_se + 54.0 / (4.0 * nf * nf)).sqrt());
        if let (Some(j), Some(s)) = (ng, truth_se) {
            if sur + j - 4.0 * s > bmin {
                flags.push(Flag::TruthEstimateExceedsBound);
            }
            if sur + j + 4.0 * s >= 0.8 * bmin {
                flags.push(Flag::BoundNearlyTight);
            }
        }
        nodes.push(Verdict {
            k,
            t_tu: refr.times[k],
            kld_bound: bound[k].clone(),
            kld_bound_fine: fine[k].clone(),
            kld_surrogate: sur,
            kld_floor: floor,
            kld_threshold: threshold,
            kld_nongaussian: ng,
            kld_nongaussian_se: ng.map(|_| ng_se),
            kld_truth_estimate: ng.map(|j| sur + j),
            kld_truth_estimate_se: truth_se,
            kld_nongaussian_error: None,
            kld_nongaussian_calibration: ng.map(|_| "twin".to_string()),
            risk_nominal_halfspace: hs,
            risk_nominal_ball: nominal,
            risk_surrogate_ball: surrogate,
            risk_empirical: p_emp,
            risk_empirical_ci: ci,
            risk_bound_ball: rb,
            lambda_star_ball: ls,
            risk_bound_halfspace: rbh,
            lambda_star_halfspace: lsh,
            plan_version: 0,
            replan: None,
            flags,
        });
    }

    let orbit = refr.orbit_summary();
    let sdp = SdpSummary {
        status: PlanStatus::Solved,
        iterations: 31,
        objective: 1.25e-3,
        relaxation_gap: 2e-7,
        recursion_consistency: 3e-6,
        solve_seconds: 1.5,
        p_sensitivity: None,
        p_sensitivity_skipped: None,
    };
    let plan = Plan {
        units,
        mu: sys.mu,
        sigma_n,
        orbit: orbit.clone(),
        sdp: sdp.clone(),
        nodes: (0..n)
            .map(|k| PlanNode {
                k,
                t: refr.times[k],
                mean: means[k],
                cov: covs[k],
                gain: Mat36::zeros(),
            })
            .collect(),
        chaser: refr.chaser.clone(),
    };

    // Particles at the snapshot nodes, with a curvature along track that grows in
    // time (a caricature of the nonlinear banana).
    let snapshots = scenario
        .montecarlo
        .snapshot_nodes
        .iter()
        .map(|&k| {
            let infl = 1.0 + 20.0 * (nodes[k].kld_surrogate - floor).max(0.0);
            let l = (covs[k].fixed_view::<3, 3>(0, 0) * infl)
                .into_owned()
                .cholesky()
                .expect("SPD")
                .l();
            let v = Vec3::new(means[k][3], means[k][4], 0.0).normalize();
            let nrm = Vec3::new(-v[1], v[0], 0.0);
            let kappa = 0.4 * (k as f64 / (n - 1) as f64) / sr0;
            let positions: Vec<Vec3> = (0..np)
                .map(|_| {
                    let z = Vec3::from_fn(|_, _| StandardNormal.sample(&mut rng));
                    let dr = l * z;
                    let c = nrm.dot(&dr);
                    r3(&means[k]) + dr - kappa * c * c * v
                })
                .collect();
            Snapshot::from_positions(k, &positions)
        })
        .collect();

    let flag_counts = Summary::flag_counts(&nodes);
    let report = Report {
        run_id: "synthetic-paper-sigma5e-6".into(),
        run_token: String::new(),
        klguard: crate::version::BuildInfo::current(),
        settings: None,
        gammas,
        plan: PlanSummary {
            units,
            orbit,
            sdp,
            versions: Vec::new(),
        },
        nodes,
        summary: Summary {
            nodes_expected: n,
            nodes_received: n,
            missing_nodes: vec![],
            flag_counts,
            rejected: vec![],
            stage_seconds: BTreeMap::from([
                ("plan".to_string(), 1.5),
                ("montecarlo".to_string(), 4.25),
            ]),
            complete: true,
            missing_shards: vec![],
            lost_to_backpressure: vec![],
        },
        scenario,
    };
    let data = FigureData {
        run_id: String::new(),
        run_token: String::new(),
        plan,
        chaser: super::figdata::chaser_positions(&chaser),
        versions: Vec::new(),
        snapshots,
    };
    (report, data)
}
