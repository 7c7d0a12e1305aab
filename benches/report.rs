//! Report timings on the paper scenario (sigma = 5e-6): the five figures in PNG and
//! SVG (what `klguard report DIR` costs), report.json, nodes.csv and one table row.
//! The setup plans the scenario and runs the Monte Carlo and the monitor once.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;

use klguard::linalg::Vec3;
use klguard::montecarlo::engine::{run, McConfig};
use klguard::report::{
    csv, figures, json, table, FigureData, FigureOptions, PlanSummary, Report, Snapshot, Summary,
};
use klguard::scenario::Scenario;
use klguard::steering::planner::plan;
use klguard::verdict::Monitor;

const PAPER: &str = include_str!("../scenarios/paper-sigma5e-6.toml");

fn paper_run() -> (Report, FigureData) {
    let s = Scenario::from_toml(PAPER, "paper").expect("paper scenario");
    let plan = plan(&s).expect("plan");
    let chaser: Vec<Vec3> = plan.chaser_positions();
    let monitor = Monitor::new(&plan, &s, &chaser).expect("monitor");
    let cfg = McConfig::from_scenario(&s);
    let (mut nodes, mut snapshots) = (Vec::new(), Vec::new());
    run(
        &plan,
        &chaser,
        s.keep_out_lu(),
        &cfg,
        |n| {
            if let Some(p) = &n.snapshot {
                snapshots.push(Snapshot::from_positions(n.stats.k, p));
            }
            nodes.push(monitor.evaluate(&n.stats, None).expect("verdict"));
        },
        |_, _| {},
    )
    .expect("monte carlo");
    let report = Report {
        run_id: "bench".into(),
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
            nodes_expected: nodes.len(),
            nodes_received: nodes.len(),
            complete: true,
            ..Summary::default()
        },
        nodes,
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
    (report, data)
}

fn bench_report(c: &mut Criterion) {
    let (report, data) = paper_run();
    let dir = tempfile::tempdir().expect("tempdir");
    let opts = FigureOptions::default();
    c.bench_function("report_figures_paper", |b| {
        b.iter(|| {
            figures::draw_all(black_box(&report), Some(&data), dir.path(), &opts).expect("figures")
        })
    });
    c.bench_function("report_json_write", |b| {
        b.iter(|| json::write_report(dir.path(), black_box(&report)).expect("json"))
    });
    c.bench_function("report_nodes_csv", |b| {
        b.iter(|| csv::to_csv(black_box(&report)).expect("csv"))
    });
    let v = &report.nodes[127];
    c.bench_function("report_table_row", |b| {
        b.iter(|| table::table_row(black_box(v), &report.plan.units, &report.gammas))
    });
}

criterion_group!(benches, bench_report);
criterion_main!(benches);
