//! klguard-monitor: receives the plan and the per-node statistics of a run, evaluates
//! each node's verdict through the library as the statistics arrive,
//! publishes it on `klguard/<run-id>/verdict`, and at the end writes DIR/report.json:
//! complete, or partial (naming the missing nodes) when the producer died, the stream
//! ended with gaps, or a wait timed out. Every refused message is counted with the
//! node and field it concerned. Then it announces the end of the run.
//!
//! Particle clouds go to the k-NN estimates off the collect loop
//! (`klguard_ipc::estimates`): a node's verdict is published, and its table row
//! printed, once its estimate is attached, in the order the nodes were accepted. A
//! node whose statistics arrive without its cloud (a simulator that publishes none)
//! has the non-Gaussian part unavailable (null in report.json, with the reason).
//!
//! As verdicts arrive it prints the per-node table (`klguard::report::table`: header
//! and legend once, one row per node, the summary at the end) on stderr, each line
//! marked `klguard-monitor: table ` so that the launcher prints it verbatim.
//!
//! With `--shards S` the truth side is S shard processes: the monitor takes their
//! exact partial sums from `klguard/<run-id>/shards/sums`, merges a node once every
//! shard has delivered it (the statistics of an unsharded run, bit for bit) and names
//! in the report any shard that is missing or lost, with its nodes.
//!
//! Unsharded, with `[replan]`, it takes up each plan version guidance publishes and
//! evaluates that version's nodes against it (`klguard_ipc::evaluate`).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::Parser;
use klguard::linalg::Vec3;
use klguard::report::table;
use klguard::scenario::Scenario;
use klguard::verdict::Verdict;
use klguard_cli::log;
use klguard_ipc::assemble::Assembler;
use klguard_ipc::collect::{self, Limits, Ports};
use klguard_ipc::evaluate::{self, Evaluator};
use klguard_ipc::replan::Watch;
use klguard_ipc::{convert, session, Endpoint, Event, Events, ExitStatus, Failure};
use klguard_ipc::{Role, RunId, RunToken};

#[derive(Parser, Debug)]
#[command(
    name = "klguard-monitor",
    version = klguard::VERSION_TEXT,
    about = "Evaluate a klguard run's verdicts as statistics arrive"
)]
struct Args {
    /// Run id shared by the processes of this run.
    #[arg(long, value_parser = klguard_ipc::args::run_id)]
    run_id: RunId,
    /// This launch's run token (default: the token of the plan that arrives).
    #[arg(long, value_parser = klguard_ipc::args::run_token)]
    run_token: Option<RunToken>,
    /// Scenario file (TOML): must be the one the plan was made from.
    #[arg(long)]
    scenario: PathBuf,
    /// Output directory (report.json).
    #[arg(long)]
    out: PathBuf,
    /// Give up waiting for the plan, or for the whole stream, after this long, seconds.
    #[arg(long, default_value = "120", value_parser = klguard_ipc::args::seconds)]
    timeout: Duration,
    /// Give up when no statistics arrive for this long, seconds.
    #[arg(long, default_value = "30", value_parser = klguard_ipc::args::seconds)]
    stall: Duration,
    /// When the truth simulator dies, write the partial report and wait this long for
    /// a restarted one to complete the run (0: exit at once), seconds.
    #[arg(long, default_value = "0", value_parser = klguard_ipc::args::seconds_or_zero)]
    restart_grace: Duration,
    /// The truth side is this many shard processes (`klguard-truth --shard I/S`)
    /// sending exact partial sums; without it, one producer sending moments.
    #[arg(long, value_parser = klguard_ipc::args::shard_count)]
    shards: Option<u64>,
    /// The truth simulator's threads per process, as the launcher chose them
    /// (recorded in report.json; unknown without it).
    #[arg(long, value_parser = klguard_ipc::args::threads)]
    truth_threads: Option<usize>,
    /// Threads of the k-NN estimates (default: all cores).
    #[arg(long)]
    knn_threads: Option<usize>,
}

fn main() {
    klguard_cli::init_run_process("klguard-monitor");
    let args = Args::parse();
    klguard_cli::main_with(|| run(args))
}

fn run(args: Args) -> Result<()> {
    let scenario = Scenario::from_file(&args.scenario)?;
    let started = Instant::now();
    let ep = Endpoint::new(&args.run_id, Role::Monitor)?;
    let _claim = ep.claim().map_err(Failure::from)?;
    klguard::report::remove_outputs(&args.out, &klguard::report::MONITOR_OUTPUTS)?;
    let events = ep.events()?;
    session::announce_failure(&events, Role::Monitor, || {
        monitor(&args, &scenario, started, &ep, &events)
    })
}

fn monitor(
    args: &Args,
    scenario: &Scenario,
    started: Instant,
    ep: &Endpoint,
    events: &Events,
) -> Result<()> {
    // Subscribe to everything first, so nothing can be missed while we wait.
    let plan_sub = ep.plan_subscriber()?;
    let ports = match args.shards {
        Some(_) => Ports::sharded(ep)?,
        None => Ports::new(ep)?,
    };
    let clouds = ep.cloud_subscriber()?;
    let verdicts = ep.verdict_publisher()?;
    let control = ep.control_publisher()?;
    events.notify(Event::StatsSubscribed)?;
    let received =
        session::wait_for_plan(ep, events, &plan_sub, args.run_token, args.timeout, |e| {
            log!("plan refused: {e}")
        })?;
    let (h, run) = (received.header, received.identity);
    log!(
        "plan received: {} nodes (run token {})",
        h.node_count,
        run.token
    );
    if h.scenario_digest != scenario.digest() {
        return Err(Failure::new(
            ExitStatus::Failure,
            format!(
                "the plan of run {} was made from another scenario than {} (digests differ)",
                ep.run,
                args.scenario.display()
            ),
        )
        .into());
    }
    let (plan, chaser) = convert::plan_from_messages(&h, &received.nodes);
    let positions: Vec<Vec3> = chaser.iter().map(|c| Vec3::new(c[0], c[1], c[2])).collect();
    let evaluated = evaluate::Run {
        scenario,
        plan: &plan,
        chaser: &positions,
        identity: &run,
        out: &args.out,
        plan_seconds: h.plan_seconds,
        started,
        truth_threads: args.truth_threads.map(|t| t as u64),
        // Re-plans follow the single producer's stream (ipc/README.md section 13).
        watch: match args.shards {
            None => Watch::from_scenario(scenario, h.node_count as usize),
            Some(_) => None,
        },
    };
    let to = evaluate::Ports {
        clouds: &clouds,
        verdicts: &verdicts,
        events,
    };
    let table = Table {
        started: false,
        units: plan.units,
        gammas: &scenario.risk.gammas,
    };
    let mut sink = Evaluator::new(evaluated, to, args.knn_threads, table)?;
    let mut asm = match args.shards {
        Some(n) => Assembler::sharded(run.clone(), h, n),
        None => Assembler::new(run.clone(), h),
    };
    let limit = sink.max_replans();
    asm.allow_replans(limit);
    let ports = match limit {
        0 => ports,
        _ => ports.with_plan(plan_sub),
    };
    let limits = Limits {
        timeout: args.timeout,
        stall: args.stall,
        restart_grace: args.restart_grace,
    };
    let ending = collect::collect(ep, events, &ports, &mut asm, limits, &mut sink);
    // The estimates still running: the report waits for them, unless a stop signal
    // ended the run (then it takes those that are done, and no figures).
    let stopped = klguard_ipc::stop::requested().is_some();
    let report = sink.finish(&asm, ending.is_ok(), stopped)?;
    klguard_cli::table(&table::summary_lines(&report));
    let status = ending
        .as_ref()
        .map_or_else(|f| f.status, |()| ExitStatus::Ok);
    let n = asm.node_count();
    // The report is written: its `complete` is this process's status, whatever the
    // announcement's fate (guidance and truth then find the monitor gone).
    if let Err(e) = session::announce_run_over(&control, events, &run, status, n, asm.accepted()) {
        log!("the end of the run could not be announced: {e}");
    }
    log!(
        "report written to {}: {}/{n} nodes, {} rejected{}",
        args.out.join("report.json").display(),
        report.summary.nodes_received,
        report.summary.rejected.len(),
        if ending.is_ok() { "" } else { " (partial)" }
    );
    Ok(ending?)
}

/// The per-node table on stderr, for the launcher to print verbatim: its header and
/// legend before the first row.
struct Table<'a> {
    started: bool,
    units: klguard::units::Units,
    gammas: &'a [f64],
}

impl evaluate::Show for Table<'_> {
    fn verdict(&mut self, v: &Verdict) {
        if !self.started {
            self.started = true;
            klguard_cli::table(&table::table_header());
            klguard_cli::table(&table::table_legend());
        }
        klguard_cli::table(&table::table_row(v, &self.units, self.gammas));
    }

    fn note(&mut self, what: &str) {
        log!("{what}");
    }
}
