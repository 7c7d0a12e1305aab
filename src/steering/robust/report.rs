//! What robust planning reports (in plan.json, beside the plan): the settings, every
//! iteration (the relative-entropy bound R, the adjusted level eps_max, the nominal
//! risk and the robust bound at the constrained nodes, the active nodes, the control
//! energy), why it stopped, and the robust bound of the accepted plan at every node.

use serde::{Deserialize, Serialize};

use crate::scenario::RobustConstraint;

/// One iteration: iteration 0 is the Gaussian plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobustIteration {
    pub iteration: usize,
    /// Expected control energy of this iteration's plan, normalized units.
    pub energy: f64,
    /// Interior-point iterations and wall time of its SDP.
    pub sdp_iterations: u32,
    pub solve_seconds: f64,
    /// The largest robust bound over the constrained nodes, and where.
    pub max_bound: f64,
    pub worst_node: usize,
    /// At the constrained nodes (the report's `nodes`, in order): R of this plan.
    pub r: Vec<f64>,
    /// ln eps_max the rows of this iteration were built for (iteration 0: that of the
    /// Gaussian plan's R at delta).
    pub ln_eps_max: Vec<f64>,
    /// ln of the nominal risk of this plan.
    pub ln_risk: Vec<f64>,
    /// The robust bound min_lambda B(lambda) of this plan.
    pub bound: Vec<f64>,
    /// Nodes whose bound is within 1 % of delta (binding).
    pub active: Vec<usize>,
}

/// Why the iteration stopped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum StopReason {
    /// Every constrained node meets delta; the energy changed by less than `tolerance`.
    Converged {
        tolerance: f64,
        energy_change: f64,
        detail: String,
    },
    /// The iteration limit; the accepted iteration meets delta.
    IterationLimit {
        iterations: usize,
        accepted: usize,
        detail: String,
    },
}

impl StopReason {
    /// A few words for a log line.
    pub fn summary(&self) -> String {
        match self {
            StopReason::Converged { energy_change, .. } => {
                format!("converged (energy change {energy_change:.1e})")
            }
            StopReason::IterationLimit {
                iterations,
                accepted,
                ..
            } => format!("iteration limit {iterations} (iteration {accepted} accepted)"),
        }
    }
}

/// The accepted plan at one node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeBound {
    pub k: usize,
    /// Relative-entropy bound at the design gamma (Euler, as the monitor).
    pub r: f64,
    /// ln eps_max(R, delta): the nominal level the robust bound allows here.
    pub ln_eps_max: f64,
    /// ln of the nominal risk (of the scenario's constraint kind).
    pub ln_risk: f64,
    /// min(inf_lambda B(lambda), 1).
    pub bound: f64,
    /// Whether the node is constrained.
    pub constrained: bool,
}

/// The whole report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobustReport {
    /// The design gamma.
    pub gamma: f64,
    /// delta.
    pub tolerance: f64,
    /// delta (1 - design margin): what the linearized rows aim at.
    pub design_tolerance: f64,
    pub constraint: RobustConstraint,
    /// The conjunction window's radius, when the nodes are the window.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub window_sigma: Option<f64>,
    /// The constrained nodes.
    pub nodes: Vec<usize>,
    /// Control energy of the Gaussian plan and of the accepted one, normalized units.
    pub gaussian_energy: f64,
    pub energy: f64,
    pub iterations: Vec<RobustIteration>,
    pub stop: StopReason,
    /// The accepted plan, node by node.
    pub final_nodes: Vec<NodeBound>,
    /// Wall time of the robust iterations (after the Gaussian solve), seconds.
    pub seconds: f64,
}

impl RobustReport {
    /// Unconstrained nodes whose robust bound exceeds delta.
    pub fn unprotected(&self) -> Vec<usize> {
        self.final_nodes
            .iter()
            .filter(|n| !n.constrained && n.bound > self.tolerance)
            .map(|n| n.k)
            .collect()
    }
}
