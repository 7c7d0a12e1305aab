//! A run's report from what the monitor collected: the verdicts it accepted, the
//! messages it refused, the nodes it lacks and the stage times; and the
//! figure data of the run (the plan, the chaser track, the particle snapshots).

use std::collections::BTreeMap;

use crate::report::{FigureData, MissingShard, PlanSummary, Rejection, Report, Snapshot, Summary};
use crate::scenario::Scenario;
use crate::steering::Plan;
use crate::verdict::Verdict;

/// What the monitor collected of one run.
#[derive(Debug, Clone)]
pub struct Collected {
    pub run_id: String,
    pub run_token: String,
    /// The settings the Monte Carlo used, when known.
    pub settings: Option<super::RunSettings>,
    /// Nodes of the plan.
    pub nodes_expected: usize,
    /// The accepted verdicts, in node order.
    pub verdicts: Vec<Verdict>,
    pub missing_nodes: Vec<usize>,
    pub rejected: Vec<Rejection>,
    /// Shards that did not deliver every node (sharded truth only).
    pub missing_shards: Vec<MissingShard>,
    /// Missing nodes lost to back-pressure.
    pub lost_to_backpressure: Vec<usize>,
    pub stage_seconds: BTreeMap<String, f64>,
    pub complete: bool,
}

/// The report of a run planned by `plan` from `scenario`.
pub fn assemble(scenario: &Scenario, plan: &Plan, c: Collected) -> Report {
    Report {
        run_id: c.run_id,
        run_token: c.run_token,
        klguard: crate::version::BuildInfo::current(),
        scenario: scenario.clone(),
        settings: c.settings,
        gammas: scenario.risk.gammas.clone(),
        plan: PlanSummary {
            units: plan.units,
            orbit: plan.orbit.clone(),
            sdp: plan.sdp.clone(),
        },
        summary: Summary {
            nodes_expected: c.nodes_expected,
            nodes_received: c.verdicts.len(),
            missing_nodes: c.missing_nodes,
            flag_counts: Summary::flag_counts(&c.verdicts),
            rejected: c.rejected,
            stage_seconds: c.stage_seconds,
            complete: c.complete,
            missing_shards: c.missing_shards,
            lost_to_backpressure: c.lost_to_backpressure,
        },
        nodes: c.verdicts,
    }
}

/// The figure data of a run: the plan, the chaser positions, the snapshots
/// (node, particle positions).
pub fn figure_data(
    plan: &Plan,
    chaser: &[[f64; 3]],
    snapshots: impl IntoIterator<Item = (usize, Vec<[f64; 3]>)>,
) -> FigureData {
    FigureData {
        run_id: String::new(),
        run_token: String::new(),
        plan: plan.clone(),
        chaser: chaser.to_vec(),
        versions: Vec::new(),
        snapshots: snapshots
            .into_iter()
            .map(|(k, positions)| Snapshot { k, positions })
            .collect(),
    }
}
