//! Reports: report.json, nodes.csv and figures of a finished run.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::scenario::Scenario;
use crate::steering::{OrbitSummary, SdpSummary};
use crate::units::Units;
use crate::verdict::Verdict;

/// The plan's summary as it appears in report.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanSummary {
    pub units: Units,
    pub orbit: OrbitSummary,
    pub sdp: SdpSummary,
}

/// A message the monitor refused, counted in the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rejection {
    /// Node index the message claimed (None when unreadable).
    pub k: Option<u64>,
    /// The field that was wrong.
    pub field: String,
    /// What was wrong with it.
    pub reason: String,
}

/// The run's totals.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub nodes_expected: usize,
    pub nodes_received: usize,
    /// Nodes for which no valid statistics arrived.
    #[serde(default)]
    pub missing_nodes: Vec<usize>,
    /// Count of each flag over the nodes.
    pub flag_counts: BTreeMap<String, usize>,
    /// Messages refused, with the reason.
    #[serde(default)]
    pub rejected: Vec<Rejection>,
    /// Wall time of each stage (plan, montecarlo, monitor, ...), seconds.
    pub stage_seconds: BTreeMap<String, f64>,
    /// Whether the run completed (false: a peer died or timed out; see `missing_nodes`).
    #[serde(default)]
    pub complete: bool,
}

/// DIR/report.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub run_id: String,
    /// The scenario as read.
    pub scenario: Scenario,
    pub gammas: Vec<f64>,
    pub plan: PlanSummary,
    pub nodes: Vec<Verdict>,
    pub summary: Summary,
}
