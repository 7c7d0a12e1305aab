//! Reports of a run: DIR/report.json ([`json`]), DIR/nodes.csv
//! ([`csv`]), DIR/figdata.json ([`figdata`]), the figures in DIR/figures/
//! ([`figures`]) and the live per-node table for terminals ([`table`]).
//!
//! [`assemble`] makes a run's report from what the monitor collected; [`write_all`]
//! writes everything of a finished run; [`redraw`] redraws the figures
//! from the files alone (what `klguard report DIR` does).

pub mod assemble;
pub mod csv;
pub mod figdata;
pub mod figures;
pub mod json;
pub mod settings;
pub mod table;

#[cfg(test)]
mod synthetic;
#[cfg(test)]
mod tests;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::scenario::Scenario;
use crate::steering::{OrbitSummary, SdpSummary};
use crate::units::Units;
use crate::verdict::Verdict;

pub use settings::RunSettings;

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
    /// The kind of message: "statistics message", "snapshot" or "end marker" (empty
    /// in reports written before the kind was recorded).
    #[serde(default)]
    pub message: String,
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
    /// Shards of a sharded truth that did not deliver every node (absent when none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub missing_shards: Vec<MissingShard>,
    /// Of `missing_nodes`, those the truth side sent and counted as not delivered to
    /// every subscriber (a queue that stayed full: back-pressure); absent when none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lost_to_backpressure: Vec<usize>,
}

/// A shard of the truth side that did not deliver every node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MissingShard {
    /// Shard index, from 0.
    pub shard: u64,
    /// Its particles [first, end), when known.
    pub particles: Option<[u64; 2]>,
    /// What became of it: died, exited without ending its stream, ended its stream,
    /// gave up, running (when the run stopped), never seen.
    pub state: String,
    /// The nodes it did not deliver.
    pub missing_nodes: Vec<usize>,
}

impl Summary {
    /// Count of every flag over the nodes, by name (zeros included, for a stable
    /// schema).
    pub fn flag_counts(nodes: &[Verdict]) -> BTreeMap<String, usize> {
        crate::verdict::Flag::ALL
            .iter()
            .map(|f| {
                (
                    f.name().to_string(),
                    nodes.iter().filter(|v| v.flags.contains(f)).count(),
                )
            })
            .collect()
    }
}

/// DIR/report.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub run_id: String,
    /// The launch's run token (16 hex digits; empty for a report made without one):
    /// with `run_id`, which run and launch the report belongs to.
    #[serde(default)]
    pub run_token: String,
    /// The klguard that made the report: version and, when the build knew it, git
    /// commit ([`crate::version`]); empty in reports of builds that did not record it.
    #[serde(default)]
    pub klguard: crate::version::BuildInfo,
    /// The scenario as read.
    pub scenario: Scenario,
    /// The settings the run's Monte Carlo used (the command line's overrides of the
    /// scenario's `[montecarlo]`, the truth's threads); absent in reports of builds
    /// that did not record them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settings: Option<RunSettings>,
    pub gammas: Vec<f64>,
    pub plan: PlanSummary,
    pub nodes: Vec<Verdict>,
    pub summary: Summary,
}

/// File names inside a run directory.
pub const REPORT_JSON: &str = "report.json";
pub const FIGDATA_JSON: &str = "figdata.json";
pub const NODES_CSV: &str = "nodes.csv";
/// The plan as guidance writes it (the fallback input of the orbit figure).
pub const PLAN_JSON: &str = "plan.json";
pub const FIGURES_DIR: &str = "figures";
/// The plan in bincode, beside plan.json.
pub const PLAN_BIN: &str = "plan.bin";

/// What the monitor writes into a run directory (the figures directory whole).
pub const MONITOR_OUTPUTS: [&str; 4] = [REPORT_JSON, NODES_CSV, FIGDATA_JSON, FIGURES_DIR];
/// What guidance writes into a run directory.
pub const PLAN_OUTPUTS: [&str; 2] = [PLAN_JSON, PLAN_BIN];

/// Remove the outputs `names` (files or directories) an earlier run left in `dir`,
/// before this run writes any: a run that fails then never leaves another run's
/// report beside its own files. What does not exist is no error.
pub fn remove_outputs(dir: &Path, names: &[&str]) -> crate::error::Result<()> {
    for name in names {
        let p = dir.join(name);
        let r = match std::fs::symlink_metadata(&p) {
            Ok(m) if m.is_dir() => std::fs::remove_dir_all(&p),
            Ok(_) => std::fs::remove_file(&p),
            Err(_) => continue,
        };
        r.map_err(|e| {
            crate::error::Error::input(
                p.display().to_string(),
                format!("cannot remove the previous run's output: {e}"),
            )
        })?;
    }
    Ok(())
}

pub use figdata::{FigureData, Snapshot, VersionStart};
pub use figures::FigureOptions;

/// Write report.json, nodes.csv and figdata.json (when given) into `dir`, without
/// the figures (`klguard report DIR` draws them later); returns every file written.
pub fn write_files(
    dir: &Path,
    report: &Report,
    data: Option<&FigureData>,
) -> crate::error::Result<Vec<PathBuf>> {
    let mut files = vec![
        json::write_report(dir, report)?,
        csv::write_nodes_csv(dir, report)?,
    ];
    if let Some(d) = data {
        files.push(json::write_figdata(dir, d)?);
    }
    Ok(files)
}

/// Write report.json, nodes.csv, figdata.json (when given) and the figures into
/// `dir`; returns every file written.
pub fn write_all(
    dir: &Path,
    report: &Report,
    data: Option<&FigureData>,
) -> crate::error::Result<Vec<PathBuf>> {
    let mut files = write_files(dir, report, data)?;
    files.extend(figures::draw_all(
        report,
        data,
        dir,
        &FigureOptions::default(),
    )?);
    Ok(files)
}

/// report.json and figdata.json must be of one run and launch (where both say
/// which): figures drawn from two runs would look right and be wrong.
pub fn same_run(dir: &Path, report: &Report, data: &FigureData) -> crate::error::Result<()> {
    let known = |s: &str| !s.is_empty();
    let differ = |a: &str, b: &str| known(a) && known(b) && a != b;
    if differ(&report.run_id, &data.run_id) || differ(&report.run_token, &data.run_token) {
        return Err(crate::error::Error::input(
            dir.join(FIGDATA_JSON).display().to_string(),
            format!(
                "is of run {} (token {}) but {} is of run {} (token {}): the two files come \
                 from different runs; run the scenario again",
                data.run_id, data.run_token, REPORT_JSON, report.run_id, report.run_token
            ),
        ));
    }
    Ok(())
}

/// Redraw the figures of a finished run from DIR/report.json and, when present,
/// DIR/figdata.json (or, failing that, DIR/plan.json: the orbit figure without the
/// chaser and particles; with neither, the orbit figure is skipped).
pub fn redraw(dir: &Path) -> crate::error::Result<()> {
    let report = json::read_report(dir)?;
    let data = json::read_figdata(dir)?;
    if let Some(d) = &data {
        same_run(dir, &report, d)?;
    }
    figures::draw_all(&report, data.as_ref(), dir, &FigureOptions::default())?;
    Ok(())
}
