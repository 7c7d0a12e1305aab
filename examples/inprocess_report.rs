//! The whole pipeline in one process, with the library only (no IPC): plan the
//! scenario, run the Monte Carlo, evaluate every node and write the report directory
//! (report.json, nodes.csv, figdata.json, figures/).
//!
//!     cargo run --release --example inprocess_report -- scenarios/paper-sigma5e-6.toml /tmp/r
//!
//! `klguard run` does the same across three processes; this is the shortest path
//! from a scenario to the figures, and a worked example of the library's API.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use klguard::linalg::Vec3;
use klguard::montecarlo::engine::{run, McConfig};
use klguard::report::{self, csv::flag_name, FigureData, PlanSummary, Report, Snapshot, Summary};
use klguard::scenario::Scenario;
use klguard::steering::planner::plan;
use klguard::steering::reference;
use klguard::verdict::Monitor;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let (Some(scenario), Some(out)) = (args.next(), args.next()) else {
        return Err("usage: inprocess_report SCENARIO.toml OUT_DIR".into());
    };
    let out = PathBuf::from(out);
    let s = Scenario::from_file(std::path::Path::new(&scenario))?;
    let mut stages = BTreeMap::new();

    let t = Instant::now();
    let plan = plan(&s)?;
    stages.insert("plan".to_string(), t.elapsed().as_secs_f64());
    let chaser: Vec<Vec3> = reference(&s)?
        .chaser
        .iter()
        .map(|x| Vec3::new(x[0], x[1], x[2]))
        .collect();

    let t = Instant::now();
    let monitor = Monitor::new(&plan, &s, &chaser)?;
    let mut cfg = McConfig::new(s.montecarlo.particles, s.montecarlo.seed);
    cfg.substeps = s.montecarlo.substeps;
    cfg.snapshot_nodes = s.montecarlo.snapshot_nodes.clone();
    let mut verdicts = Vec::new();
    let mut snapshots = Vec::new();
    let mut failure = None;
    println!("{}", report::table::table_header());
    run(
        &plan,
        &chaser,
        s.keep_out_lu(),
        &cfg,
        |node| {
            if let Some(p) = &node.snapshot {
                snapshots.push(Snapshot::from_positions(node.stats.k, p));
            }
            match monitor.evaluate(&node.stats) {
                Ok(v) => {
                    println!(
                        "{}",
                        report::table::table_row(&v, &plan.units, &s.risk.gammas)
                    );
                    verdicts.push(v);
                }
                Err(e) => failure = Some(e),
            }
        },
        |_, _| {},
    )?;
    if let Some(e) = failure {
        return Err(e.into());
    }
    stages.insert("montecarlo+monitor".to_string(), t.elapsed().as_secs_f64());

    let mut flag_counts = BTreeMap::new();
    for v in &verdicts {
        for f in &v.flags {
            *flag_counts.entry(flag_name(*f).to_string()).or_insert(0) += 1;
        }
    }
    let n = plan.nodes.len();
    let report = Report {
        run_id: format!("inprocess-{}", s.name),
        gammas: s.risk.gammas.clone(),
        plan: PlanSummary {
            units: plan.units,
            orbit: plan.orbit.clone(),
            sdp: plan.sdp.clone(),
        },
        summary: Summary {
            nodes_expected: n,
            nodes_received: verdicts.len(),
            missing_nodes: vec![],
            flag_counts,
            rejected: vec![],
            stage_seconds: stages,
            complete: verdicts.len() == n,
        },
        nodes: verdicts,
        scenario: s,
    };
    let data = FigureData {
        chaser: chaser.iter().map(|c| [c[0], c[1], c[2]]).collect(),
        plan,
        snapshots,
    };
    let t = Instant::now();
    let files = report::write_all(&out, &report, Some(&data))?;
    println!("{}", report::table::table_legend());
    println!("{}", report::table::summary_lines(&report));
    println!(
        "wrote {} files into {} in {:.2} s",
        files.len(),
        out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
