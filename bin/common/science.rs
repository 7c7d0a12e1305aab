//! The binaries' only door to the library's numerics: planning, the Monte Carlo, the
//! per-node verdict and the report writers.
//!
//! The reference (corrected orbit, chaser) and the verdict are the library's.
//! INTERIM (replaced at the merge of the SDP and Monte Carlo branches): until
//! `steering::planner` and `montecarlo::run` land on main, `plan` puts P0 and a zero
//! gain at every node and `simulate` runs open-loop particles, so that the plumbing
//! can be exercised end to end. Nothing interim may survive the merge.

use std::path::Path;

use anyhow::{bail, Result};
use klguard::dynamics::Cr3bp;
use klguard::linalg::{Mat36, Mat6, Vec3, Vec6};
use klguard::montecarlo::NodeStats;
use klguard::report::Report;
use klguard::risk::keepout::KeepOut;
use klguard::scenario::Scenario;
use klguard::steering::{Plan, PlanNode, SdpSummary};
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
    let r = klguard::dynamics::reference(s)?;
    let nodes = r
        .times
        .iter()
        .zip(&r.means)
        .enumerate()
        .map(|(k, (t, m))| PlanNode {
            k,
            t: *t,
            mean: *m,
            cov: s.p0(),
            gain: Mat36::zeros(),
        })
        .collect();
    let plan = Plan {
        units: r.units,
        mu: r.model.mu,
        sigma_n: r.sigma_n,
        orbit: r.orbit_summary(),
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
    let chaser = r
        .chaser
        .iter()
        .map(|c| std::array::from_fn(|i| c[i]))
        .collect();
    Ok(Planned { plan, chaser })
}

/// Monte Carlo settings.
#[derive(Debug, Clone)]
pub struct TruthSettings {
    pub particles: usize,
    pub seed: u64,
    pub substeps: usize,
    pub threads: usize,
    /// Nodes at which to return particle positions, and how many at most.
    pub snapshot_nodes: Vec<usize>,
    pub snapshot_cap: usize,
}

/// Particle positions at one node (LU).
pub type Positions = Vec<[f64; 3]>;

/// Run the Monte Carlo (SPEC 9); `on_node` is called once per node, in node order,
/// as soon as every particle has reached it.
#[allow(clippy::needless_range_loop)]
pub fn simulate(
    plan: &Plan,
    chaser: &[[f64; 6]],
    r_min: f64,
    cfg: &TruthSettings,
    on_node: &mut (dyn FnMut(NodeStats, Option<Positions>) -> Result<()> + Send),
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
        let snap = cfg.snapshot_nodes.contains(&k).then(|| {
            xs.iter()
                .take(cfg.snapshot_cap)
                .map(|x| [x[0], x[1], x[2]])
                .collect()
        });
        on_node(
            NodeStats {
                k,
                count: xs.len() as u64,
                mean,
                cov,
                violations_ball: vb,
                violations_halfspace: vh,
            },
            snap,
        )?;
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

/// The per-node verdict (SPEC 6 to 8): the library's monitor.
pub struct Evaluator(klguard::verdict::Monitor);

impl Evaluator {
    pub fn new(plan: &Plan, scenario: &Scenario, chaser: &[[f64; 6]]) -> Result<Self> {
        let pos: Vec<Vec3> = chaser.iter().map(|c| Vec3::new(c[0], c[1], c[2])).collect();
        Ok(Evaluator(klguard::verdict::Monitor::new(
            plan, scenario, &pos,
        )?))
    }

    /// The verdict at one node; a library error names the field it refused.
    pub fn evaluate(&self, s: &NodeStats) -> klguard::error::Result<Verdict> {
        self.0.evaluate(s)
    }
}

/// DIR/report.json (and the report engineer's other outputs once they land: nodes.csv,
/// figdata.json with the plan, chaser and particle snapshots, figures).
pub fn write_report(
    dir: &Path,
    report: &Report,
    _plan: &Plan,
    _chaser: &[[f64; 3]],
    _snapshots: Vec<(usize, Vec<[f64; 3]>)>,
) -> Result<()> {
    write_atomic(
        &dir.join("report.json"),
        &serde_json::to_vec_pretty(report)?,
    )
}

/// DIR/plan.json.
pub fn write_plan_json(dir: &Path, plan: &Plan) -> Result<()> {
    write_atomic(&dir.join("plan.json"), &serde_json::to_vec_pretty(plan)?)
}
