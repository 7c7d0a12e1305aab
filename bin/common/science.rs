//! The binaries' only door to the library's numerics: planning, the Monte Carlo, the
//! per-node verdict and the report writers. Thin: each function calls the library and
//! converts between its types and what the binaries pass around.

use std::path::Path;

use anyhow::Result;
use klguard::linalg::Vec3;
use klguard::montecarlo::{McConfig, McSummary, NodeStats};
use klguard::report::{FigureData, Report, Snapshot};
use klguard::scenario::Scenario;
use klguard::steering::robust::RobustReport;
use klguard::steering::sdp::SdpOptions;
use klguard::steering::Plan;
use klguard::verdict::Verdict;

use super::write_atomic;

/// A plan with the chaser's state at every node (and the robust iterations, if any).
pub struct Planned {
    pub plan: Plan,
    pub chaser: Vec<[f64; 6]>,
    pub robust: Option<RobustReport>,
}

/// Plan the run (SPEC 3 to 5, and 14 with a `[robust]` section): corrected orbit,
/// FOH, covariance-steering SDP, and the chaser's state at each node.
pub fn plan(s: &Scenario) -> Result<Planned> {
    let planned = klguard::steering::planner::plan_scenario(s, &SdpOptions::default()).map_err(
        |e| match e {
            // The solver cannot say which input made the problem unsolvable; the
            // targets are what a user sets and can relax, so name them.
            klguard::error::Error::Solver { .. } => anyhow::Error::new(e).context(format!(
                "the steering targets (steering.target_sigma_pos_km = {}, \
                 steering.target_sigma_vel_km_s = {}, with noise.sigma_km_s32 = {}) \
                 could not be met",
                s.steering.target_sigma_pos_km,
                s.steering.target_sigma_vel_km_s,
                s.noise.sigma_km_s32
            )),
            other => other.into(),
        },
    )?;
    if let Some(r) = &planned.robust {
        crate::log!(
            "robust plan: {} iteration(s), {}; control energy {:.3} x the Gaussian plan's; \
             robust bound at gamma = {} at most {:e} over {} node(s)",
            r.iterations.len() - 1,
            r.stop.summary(),
            r.energy / r.gaussian_energy,
            r.gamma,
            r.tolerance,
            r.nodes.len()
        );
    }
    let chaser = planned
        .reference
        .chaser
        .iter()
        .map(|c| std::array::from_fn(|i| c[i]))
        .collect();
    Ok(Planned {
        plan: planned.plan,
        chaser,
        robust: planned.robust,
    })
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

/// Run the Monte Carlo (SPEC 9) on `threads` threads (the statistics do not depend
/// on it); `on_node` is called once per node, in node order, as soon as every
/// particle has reached it, then `on_progress(done, total)`. The first error of
/// `on_node` is returned after the run.
pub fn simulate(
    plan: &Plan,
    chaser: &[[f64; 6]],
    r_min: f64,
    cfg: &TruthSettings,
    on_node: &mut (dyn FnMut(NodeStats, Option<Positions>) -> Result<()> + Send),
    on_progress: &mut (dyn FnMut(usize, usize) + Send),
) -> Result<McSummary> {
    let pos: Vec<Vec3> = chaser.iter().map(|c| Vec3::new(c[0], c[1], c[2])).collect();
    let mut mc = McConfig::new(cfg.particles, cfg.seed);
    mc.substeps = cfg.substeps;
    mc.snapshot_nodes = cfg.snapshot_nodes.clone();
    mc.snapshot_cap = cfg.snapshot_cap;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.threads)
        .build()?;
    let mut failed: Option<anyhow::Error> = None;
    let summary = pool.install(|| {
        klguard::montecarlo::run(
            plan,
            &pos,
            r_min,
            &mc,
            |rep| {
                if failed.is_none() {
                    let snap = rep
                        .snapshot
                        .map(|v| v.iter().map(|p| [p[0], p[1], p[2]]).collect());
                    if let Err(e) = on_node(rep.stats, snap) {
                        failed = Some(e);
                    }
                }
            },
            on_progress,
        )
    })?;
    match failed {
        Some(e) => Err(e),
        None => Ok(summary),
    }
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

/// DIR/report.json, nodes.csv, figdata.json (the plan, the chaser track and the
/// particle snapshots) and the figures, through the report writers.
pub fn write_report(
    dir: &Path,
    report: &Report,
    plan: &Plan,
    chaser: &[[f64; 3]],
    snapshots: Vec<(usize, Vec<[f64; 3]>)>,
) -> Result<()> {
    let data = FigureData {
        plan: plan.clone(),
        chaser: chaser.to_vec(),
        snapshots: snapshots
            .into_iter()
            .map(|(k, positions)| Snapshot { k, positions })
            .collect(),
    };
    klguard::report::write_all(dir, report, Some(&data))?;
    Ok(())
}

/// Redraw the figures of a finished run.
pub fn redraw(dir: &Path) -> Result<()> {
    klguard::report::redraw(dir)?;
    Ok(())
}

/// DIR/plan.json: the plan, and the robust iterations beside it when there are.
pub fn write_plan_json(dir: &Path, planned: &Planned) -> Result<()> {
    let file = klguard::steering::planner::PlanFile {
        plan: &planned.plan,
        robust: planned.robust.as_ref(),
    };
    write_atomic(&dir.join("plan.json"), &serde_json::to_vec_pretty(&file)?)
}
