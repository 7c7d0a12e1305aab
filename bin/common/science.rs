//! The binaries' only door to the library's numerics: planning, the Monte Carlo, the
//! per-node verdict and the report writers.
//!
//! INTERIM (replaced at the merge of the library branches): until `steering::planner`,
//! `montecarlo::run`, `verdict::Monitor` and the report writers land on main, these
//! functions compute a crude stand-in (uncorrected orbit, constant covariance, zero
//! gain, open-loop particles, a surrogate-only verdict) so that the plumbing can be
//! exercised end to end. Nothing here may survive the merge.

use std::path::Path;

use anyhow::{bail, Result};
use klguard::dynamics::Cr3bp;
use klguard::linalg::{Mat36, Mat6, Vec3, Vec6};
use klguard::montecarlo::NodeStats;
use klguard::report::Report;
use klguard::risk::keepout::KeepOut;
use klguard::scenario::Scenario;
use klguard::steering::{OrbitSummary, Plan, PlanNode, SdpSummary};
use klguard::verdict::Verdict;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use super::write_atomic;

/// A plan with the chaser's state at every node.
pub struct Planned {
    pub plan: Plan,
    pub chaser: Vec<[f64; 6]>,
}

fn rk4(m: &Cr3bp, x: &Vec6, h: f64) -> Vec6 {
    let k1 = m.drift(x);
    let k2 = m.drift(&(x + 0.5 * h * k1));
    let k3 = m.drift(&(x + 0.5 * h * k2));
    let k4 = m.drift(&(x + h * k3));
    x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
}

/// Plan the run (SPEC 3 to 5).
pub fn plan(s: &Scenario) -> Result<Planned> {
    let m = Cr3bp::new(s.system.mu);
    let n = s.steering.nodes;
    let period = s.reference.period_tu;
    let dt = period / (n - 1) as f64;
    let mut x = Vec6::from_column_slice(&s.reference.initial_state);
    let mut nodes = Vec::with_capacity(n);
    let offset = s.chaser.miss_km[1] / s.units().lu_km;
    let mut chaser = Vec::with_capacity(n);
    for k in 0..n {
        nodes.push(PlanNode {
            k,
            t: k as f64 * dt,
            mean: x,
            cov: s.p0(),
            gain: Mat36::zeros(),
        });
        chaser.push([x[0] + offset, x[1], x[2], x[3], x[4], x[5]]);
        for _ in 0..20 {
            x = rk4(&m, &x, dt / 20.0);
        }
    }
    let plan = Plan {
        units: s.units(),
        mu: s.system.mu,
        sigma_n: s.sigma_n(),
        orbit: OrbitSummary {
            x0: s.reference.initial_state,
            vy0: s.reference.initial_state[4],
            period_tu: period,
            closure_error_uncorrected: 0.0,
            closure_error: 0.0,
            jacobi: 0.0,
        },
        sdp: SdpSummary {
            status: "Interim".into(),
            iterations: 0,
            objective: 0.0,
            relaxation_gap: 0.0,
            recursion_consistency: 0.0,
            solve_seconds: 0.0,
        },
        nodes,
    };
    Ok(Planned { plan, chaser })
}

/// Monte Carlo settings.
#[derive(Debug, Clone, Copy)]
pub struct TruthSettings {
    pub particles: usize,
    pub seed: u64,
    pub substeps: usize,
    pub threads: usize,
}

/// Run the Monte Carlo (SPEC 9); `on_node` is called once per node, in node order,
/// as soon as every particle has reached it.
#[allow(clippy::needless_range_loop)]
pub fn simulate(
    plan: &Plan,
    chaser: &[[f64; 6]],
    r_min: f64,
    cfg: &TruthSettings,
    on_node: &mut dyn FnMut(NodeStats) -> Result<()>,
) -> Result<()> {
    if cfg.particles < 2 {
        bail!("particles = {}: need at least 2", cfg.particles);
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.threads)
        .build()?;
    let m = Cr3bp::new(plan.mu);
    let p0 = plan.nodes[0].cov;
    let l = p0
        .cholesky()
        .ok_or_else(|| anyhow::anyhow!("P0 not positive definite"))?
        .l();
    let mu0 = plan.nodes[0].mean;
    let mut xs: Vec<Vec6> = (0..cfg.particles)
        .map(|i| {
            let mut rng =
                rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(cfg.seed ^ (i as u64) << 1);
            let z = Vec6::from_fn(|_, _| StandardNormal.sample(&mut rng));
            mu0 + l * z
        })
        .collect();
    for k in 0..plan.nodes.len() {
        let c = chaser[k];
        let ko = KeepOut {
            center: Vec3::new(c[0], c[1], c[2]),
            radius: r_min,
        };
        let n = xs.len() as f64;
        let mean = xs.iter().fold(Vec6::zeros(), |a, x| a + x) / n;
        let cov = xs.iter().fold(Mat6::zeros(), |a, x| {
            a + (x - mean) * (x - mean).transpose()
        }) / (n - 1.0);
        let hs = ko.tangent_halfspace(&plan.nodes[k].mean.fixed_rows::<3>(0).into());
        let mut vb = 0;
        let mut vh = 0;
        for x in &xs {
            let r: Vec3 = x.fixed_rows::<3>(0).into();
            vb += ko.violates_ball(&r) as u64;
            vh += hs.is_some_and(|h| h.violates(&r)) as u64;
        }
        on_node(NodeStats {
            k,
            count: xs.len() as u64,
            mean,
            cov,
            violations_ball: vb,
            violations_halfspace: vh,
        })?;
        if k + 1 < plan.nodes.len() {
            let h = (plan.nodes[k + 1].t - plan.nodes[k].t) / cfg.substeps as f64;
            let sub = cfg.substeps;
            pool.install(|| {
                xs.par_iter_mut().for_each(|x| {
                    for _ in 0..sub {
                        *x = rk4(&m, x, h);
                    }
                })
            });
        }
    }
    Ok(())
}

/// The per-node verdict (SPEC 6 to 8).
pub struct Evaluator {
    plan: Plan,
    gammas: usize,
}

impl Evaluator {
    pub fn new(plan: &Plan, scenario: &Scenario, _chaser: &[[f64; 6]]) -> Result<Self> {
        Ok(Evaluator {
            plan: plan.clone(),
            gammas: scenario.risk.gammas.len(),
        })
    }

    pub fn evaluate(&mut self, s: &NodeStats) -> Result<Verdict> {
        let node = &self.plan.nodes[s.k];
        let pinv = node
            .cov
            .try_inverse()
            .ok_or_else(|| anyhow::anyhow!("plan covariance at node {} singular", s.k))?;
        let d = node.mean - s.mean;
        let kld = 0.5
            * ((node.cov.determinant() / s.cov.determinant()).ln()
                + (pinv * s.cov).trace()
                + (d.transpose() * pinv * d)[0]
                - 6.0);
        let g = self.gammas;
        Ok(Verdict {
            k: s.k,
            t_tu: node.t,
            kld_bound: vec![0.0; g],
            kld_bound_fine: vec![0.0; g],
            kld_surrogate: kld,
            kld_floor: 0.0,
            kld_threshold: 0.0,
            risk_nominal_halfspace: 0.0,
            risk_nominal_ball: 0.0,
            risk_surrogate_ball: 0.0,
            risk_empirical: s.violations_ball as f64 / s.count as f64,
            risk_empirical_ci: [0.0, 1.0],
            risk_bound_ball: vec![0.0; g],
            lambda_star_ball: vec![None; g],
            risk_bound_halfspace: vec![0.0; g],
            flags: vec![],
        })
    }
}

/// DIR/report.json (and the report engineer's other outputs once they land).
pub fn write_report(dir: &Path, report: &Report) -> Result<()> {
    write_atomic(
        &dir.join("report.json"),
        &serde_json::to_vec_pretty(report)?,
    )
}

/// DIR/plan.json.
pub fn write_plan_json(dir: &Path, plan: &Plan) -> Result<()> {
    write_atomic(&dir.join("plan.json"), &serde_json::to_vec_pretty(plan)?)
}
