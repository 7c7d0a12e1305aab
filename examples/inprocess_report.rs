//! The whole pipeline in one process, with the library only (no IPC): plan the
//! scenario (KL-robustly if it has a `[robust]` section), run the Monte Carlo,
//! evaluate every node (with the k-NN estimate of the non-Gaussian part on each
//! node's particle cloud) and write the report directory
//! (report.json, nodes.csv, figdata.json, figures/).
//!
//!     cargo run --release --example inprocess_report -- scenarios/paper-sigma5e-6.toml /tmp/r
//!
//! Options after the two paths: `--particles N`, `--knn-points M` (the scenario's
//! `[monitor] knn_points`), `--table` (calibrate by the table instead of the Gaussian
//! twin cloud).
//!
//! The twin: the first M particles' random draws through the linearized dynamics
//! (a Monte Carlo of M particles with the same seed, run first), an exactly Gaussian
//! cloud that shares their noise (common random numbers, `entropy::knn`). The k-NN
//! estimates run on their own thread pool while the Monte Carlo streams the nodes, so
//! the stream never waits for them.
//!
//! `klguard run` does the same across three processes (the clouds travel over the
//! `cloud` service); this is the shortest path from a scenario to the figures, and a
//! worked example of the library's API.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{mpsc, Arc};
use std::time::Instant;

use klguard::linalg::Vec3;
use klguard::montecarlo::engine::{run, McConfig};
use klguard::montecarlo::{twin_clouds, Cloud};
use klguard::report::{self, FigureData, PlanSummary, Report, Snapshot, Summary};
use klguard::scenario::Scenario;
use klguard::steering::planner::plan_scenario;
use klguard::steering::sdp::SdpOptions;
use klguard::verdict::{Monitor, NodeCloud, Verdict};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(scenario), Some(out)) = (args.first(), args.get(1)) else {
        return Err(
            "usage: inprocess_report SCENARIO.toml OUT_DIR [--particles N] [--knn-points M] [--table]"
                .into(),
        );
    };
    let out = PathBuf::from(out);
    let mut s = Scenario::from_file(std::path::Path::new(scenario))?;
    let mut twin = true;
    let mut rest = args[2..].iter();
    while let Some(a) = rest.next() {
        let mut num = || -> Result<usize, Box<dyn std::error::Error>> {
            Ok(rest.next().ok_or(format!("{a} needs a number"))?.parse()?)
        };
        match a.as_str() {
            "--particles" => s.montecarlo.particles = num()?,
            "--knn-points" => s.monitor.knn_points = num()?,
            "--table" => twin = false,
            other => return Err(format!("unknown option {other}").into()),
        }
    }
    s.validate()?;
    let mut stages = BTreeMap::new();

    let t = Instant::now();
    // The Gaussian plan, or the KL-robust one when the scenario has a [robust] section.
    let plan = plan_scenario(&s, &SdpOptions::default())?.plan;
    stages.insert("plan".to_string(), t.elapsed().as_secs_f64());
    let chaser: Vec<Vec3> = plan.chaser_positions();

    let monitor = Arc::new(Monitor::new(&plan, &s, &chaser)?);
    let mut cfg = McConfig::from_scenario(&s);
    cfg.cloud_cap = s.monitor.knn_cloud(s.montecarlo.particles);

    // The twin clouds: the first M particles through the linearized dynamics.
    let t = Instant::now();
    let mut twins: Vec<Option<Arc<Cloud>>> = vec![None; plan.nodes.len()];
    if twin && cfg.cloud_cap > 1 {
        twins = twin_clouds(&plan, &chaser, s.keep_out_lu(), &cfg)?
            .into_iter()
            .map(|c| c.map(Arc::new))
            .collect();
        stages.insert("twin".to_string(), t.elapsed().as_secs_f64());
    }

    // Each node's verdict on the k-NN pool; the Monte Carlo only hands its cloud over.
    let t = Instant::now();
    let knn_pool = rayon::ThreadPoolBuilder::new().build()?;
    let (tx, rx) = mpsc::channel::<klguard::error::Result<Verdict>>();
    let mut snapshots = Vec::new();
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
            let monitor = Arc::clone(&monitor);
            let tx = tx.clone();
            let twin = twins[node.stats.k].clone();
            knn_pool.spawn(move || {
                let paired = node
                    .cloud
                    .as_ref()
                    .zip(twin.as_deref())
                    .and_then(|(c, t)| c.paired(t));
                let nc = node.cloud.as_ref().map(|c| NodeCloud {
                    states: &c.states,
                    twin: paired.as_deref(),
                });
                let _ = tx.send(monitor.evaluate(&node.stats, nc));
            });
        },
        |_, _| {},
    )?;
    stages.insert("montecarlo".to_string(), t.elapsed().as_secs_f64());
    drop(tx);
    let mut verdicts = rx.into_iter().collect::<klguard::error::Result<Vec<_>>>()?;
    verdicts.sort_by_key(|v| v.k);
    stages.insert("montecarlo+monitor".to_string(), t.elapsed().as_secs_f64());
    for v in &verdicts {
        println!(
            "{}",
            report::table::table_row(v, &plan.units, &s.risk.gammas)
        );
    }

    let n = plan.nodes.len();
    let report = Report {
        run_id: format!("inprocess-{}", s.name),
        run_token: String::new(),
        klguard: klguard::BuildInfo::current(),
        settings: None,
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
            flag_counts: Summary::flag_counts(&verdicts),
            rejected: vec![],
            stage_seconds: stages,
            complete: verdicts.len() == n,
            missing_shards: vec![],
            lost_to_backpressure: vec![],
        },
        nodes: verdicts,
        scenario: s,
    };
    let data = FigureData {
        run_id: String::new(),
        run_token: String::new(),
        chaser: chaser.iter().map(|c| [c[0], c[1], c[2]]).collect(),
        plan,
        versions: Vec::new(),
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
