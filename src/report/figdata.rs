//! DIR/figdata.json: what the figures need beyond report.json — the plan (reference
//! means and planned covariances), the chaser's track and particle positions at a few
//! nodes. All in normalized units (LU), rotating frame.
//!
//! The monitor writes it next to report.json so that `klguard report DIR` can redraw
//! every figure from files alone.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::linalg::{Vec3, Vec6};
use crate::steering::Plan;

/// Particle positions at one node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    /// Node index.
    pub k: usize,
    /// Particle positions [x, y, z], LU (rotating frame, barycentric).
    pub positions: Vec<[f64; 3]>,
}

/// Where a plan version after the first starts in a re-planned run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct VersionStart {
    /// The plan version, from 1.
    pub version: usize,
    /// Its first node: the version is flown from here to the next one's first node.
    pub first: usize,
}

/// Input of the orbit figure (`fig1_orbit`, the paper's Fig. 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FigureData {
    /// The run and launch the data belongs to (as in report.json; empty when not
    /// known, e.g. the data rebuilt from plan.json).
    #[serde(default)]
    pub run_id: String,
    #[serde(default)]
    pub run_token: String,
    /// The plan flown: per node time, reference mean and planned covariance, each
    /// node from the plan version in force there (the first plan up to the first
    /// re-plan's first node, then each re-plan from its first node on).
    pub plan: Plan,
    /// The re-plans flown, in version order (absent for a run of one plan).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub versions: Vec<VersionStart>,
    /// Chaser position per node, LU (barycentric); empty when there is no chaser.
    #[serde(default)]
    pub chaser: Vec<[f64; 3]>,
    /// Particle positions at a few nodes, in increasing node order.
    #[serde(default)]
    pub snapshots: Vec<Snapshot>,
}

impl Snapshot {
    /// A snapshot from particle positions (LU), e.g. a Monte Carlo node's `snapshot`.
    pub fn from_positions(k: usize, positions: &[Vec3]) -> Self {
        Snapshot {
            k,
            positions: positions.iter().map(|p| [p[0], p[1], p[2]]).collect(),
        }
    }
}

/// The plan flown through the first plan `first` and its re-plans `tails` (nodes
/// f..N-1 of each, in version order; `steering::replan::flown`), with the re-plans'
/// first nodes: what [`FigureData`]'s `plan` and `versions` hold.
pub fn flown(first: &Plan, tails: &[Plan]) -> Result<(Plan, Vec<VersionStart>)> {
    let chain: Vec<&Plan> = std::iter::once(first).chain(tails).collect();
    let plan = crate::steering::replan::flown(&chain)?;
    let versions = tails
        .iter()
        .enumerate()
        .map(|(i, t)| VersionStart {
            version: i + 1,
            first: t.nodes.first().map_or(0, |n| n.k),
        })
        .collect();
    Ok((plan, versions))
}

/// Chaser positions (LU) from its states at the nodes.
pub fn chaser_positions(states: &[Vec6]) -> Vec<[f64; 3]> {
    states.iter().map(|x| [x[0], x[1], x[2]]).collect()
}

/// Largest |coordinate| of a position the figures accept, LU (a thousand Earth–Moon
/// distances: nothing of a cislunar run is there, and the figures' arithmetic, in
/// km and squared, stays finite).
pub const MAX_POSITION_LU: f64 = 1e3;

fn finite3(what: impl FnOnce() -> String, p: &[f64; 3]) -> Result<()> {
    if !p.iter().all(|v| v.is_finite()) {
        Err(Error::input(what(), format!("{p:?} is not finite")))
    } else if p.iter().any(|v| v.abs() > MAX_POSITION_LU) {
        Err(Error::input(
            what(),
            format!("{p:?} lies beyond {MAX_POSITION_LU:e} LU of the barycentre"),
        ))
    } else {
        Ok(())
    }
}

impl FigureData {
    /// Check sizes and finiteness; names the first bad entry.
    pub fn validate(&self) -> Result<()> {
        let n = self.plan.nodes.len();
        if n == 0 {
            return Err(Error::input("figdata.plan.nodes", "is empty"));
        }
        for (i, node) in self.plan.nodes.iter().enumerate() {
            if !node.t.is_finite()
                || node.mean.iter().any(|v| !v.is_finite())
                || node.cov.iter().any(|v| !v.is_finite())
            {
                return Err(Error::input(
                    format!("figdata.plan.nodes[{i}]"),
                    "time, mean or covariance is not finite",
                ));
            }
            finite3(
                || format!("figdata.plan.nodes[{i}].mean"),
                &[node.mean[0], node.mean[1], node.mean[2]],
            )?;
        }
        if !self.chaser.is_empty() && self.chaser.len() != n {
            return Err(Error::input(
                "figdata.chaser",
                format!("has {} positions for {n} plan nodes", self.chaser.len()),
            ));
        }
        for (i, p) in self.chaser.iter().enumerate() {
            finite3(|| format!("figdata.chaser[{i}]"), p)?;
        }
        let mut after = 0;
        for (i, v) in self.versions.iter().enumerate() {
            if v.version != i + 1 || v.first <= after || v.first >= n {
                return Err(Error::input(
                    format!("figdata.versions[{i}]"),
                    format!(
                        "version {} from node {}: must be version {} from a node after {after} \
                         and before {n}",
                        v.version,
                        v.first,
                        i + 1
                    ),
                ));
            }
            after = v.first;
        }
        for (s, snap) in self.snapshots.iter().enumerate() {
            if snap.k >= n {
                return Err(Error::input(
                    format!("figdata.snapshots[{s}].k"),
                    format!("node {} is beyond the plan's {n} nodes", snap.k),
                ));
            }
            for (i, p) in snap.positions.iter().enumerate() {
                finite3(|| format!("figdata.snapshots[{s}].positions[{i}]"), p)?;
            }
        }
        Ok(())
    }
}
