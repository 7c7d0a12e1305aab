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

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::Parser;
use klguard::linalg::Vec3;
use klguard::report::{assemble, table, Report};
use klguard::scenario::Scenario;
use klguard::steering::Plan;
use klguard::verdict::{Monitor, Verdict};
use klguard_cli::log;
use klguard_ipc::assemble::Assembler;
use klguard_ipc::collect::{self, Limits, Ports, Sink};
use klguard_ipc::estimates::Estimates;
use klguard_ipc::replan::Watch;
use klguard_ipc::services::{CloudSubscriber, VerdictPublisher};
use klguard_ipc::versions::PlanVersions;
use klguard_ipc::{convert, session, ContractError, Endpoint, Event, Events, ExitStatus};
use klguard_ipc::{Failure, NodeStats, Role, RunId, RunIdentity, RunToken, ShardSums};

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
    #[arg(long, value_parser = klguard_cli::shard_count)]
    shards: Option<u64>,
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
    let eval = Arc::new(Monitor::new(&plan, scenario, &positions)?);
    let knn_on = scenario.monitor.knn_points > 0;
    // Re-plans follow the single producer's stream (ipc/README.md section 13).
    let watch = match args.shards {
        None => Watch::from_scenario(scenario, h.node_count as usize),
        Some(_) => None,
    };
    let limit = watch.as_ref().map_or(0, Watch::max_replans);
    let mut sink = Evaluator {
        knn: Estimates::new(Arc::clone(&eval), knn_on, args.knn_threads)?,
        knn_wait_seconds: 0.0,
        evals: vec![Arc::clone(&eval)],
        versions: PlanVersions::new(h.node_count, limit),
        watch,
        due: None,
        reasons: Vec::new(),
        eval,
        clouds: &clouds,
        args,
        scenario,
        plan: &plan,
        chaser: positions.iter().map(|c| [c[0], c[1], c[2]]).collect(),
        plan_seconds: h.plan_seconds,
        started,
        verdicts: &verdicts,
        events,
        run: &run,
        table_started: false,
        evaluate_seconds: 0.0,
    };
    let mut asm = match args.shards {
        Some(n) => Assembler::sharded(run.clone(), h, n),
        None => Assembler::new(run.clone(), h),
    };
    asm.allow_replans(limit);
    let ports = if limit > 0 {
        ports.with_plan(plan_sub)
    } else {
        ports
    };
    let limits = Limits {
        timeout: args.timeout,
        stall: args.stall,
        restart_grace: args.restart_grace,
    };
    let ending = collect::collect(ep, events, &ports, &mut asm, limits, &mut sink);
    // The estimates still running: the report waits for them, unless a stop signal
    // ended the run (then it takes those that are done, and no figures: `klguard
    // report DIR` draws them from the files).
    let stopped = klguard_ipc::stop::requested().is_some();
    let t = Instant::now();
    sink.drain_clouds();
    for v in sink.knn.poll(!stopped) {
        sink.publish(&v);
    }
    sink.knn_wait_seconds = t.elapsed().as_secs_f64();
    if asm.superseded() > 0 {
        log!(
            "{} repeated node(s) from a restarted producer ignored",
            asm.superseded()
        );
    }
    for r in &sink.reasons {
        log!("re-planned: {r}");
    }
    let report = sink.write(&asm, ending.is_ok(), !stopped)?;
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

/// The monitor's side of the stream: evaluate, print the table, publish verdicts;
/// and the report of what was assembled so far.
struct Evaluator<'a> {
    /// The monitor of the newest plan version, and of every version by number.
    eval: Arc<Monitor>,
    evals: Vec<Arc<Monitor>>,
    versions: PlanVersions,
    /// When to expect a re-plan, the first node of one now expected, and the
    /// reasons of the re-plans so far.
    watch: Option<Watch>,
    due: Option<u64>,
    reasons: Vec<klguard::steering::replan::Reason>,
    knn: Estimates,
    /// Seconds spent waiting for the last estimates after the stream ended.
    knn_wait_seconds: f64,
    clouds: &'a CloudSubscriber,
    args: &'a Args,
    scenario: &'a Scenario,
    plan: &'a Plan,
    chaser: Vec<[f64; 3]>,
    plan_seconds: f64,
    started: Instant,
    verdicts: &'a VerdictPublisher,
    events: &'a Events,
    run: &'a RunIdentity,
    /// The table's header and legend precede its first row.
    table_started: bool,
    evaluate_seconds: f64,
}

impl Evaluator<'_> {
    fn write(&self, asm: &Assembler<Verdict>, complete: bool, figures: bool) -> Result<Report> {
        let wall = self.started.elapsed().as_secs_f64();
        let mut stage_seconds = BTreeMap::from([
            ("plan".to_string(), self.plan_seconds),
            ("monitor_evaluate".to_string(), self.evaluate_seconds),
            ("monitor_knn".to_string(), self.knn.seconds),
            ("monitor_knn_wait".to_string(), self.knn_wait_seconds),
            ("monitor_wall".to_string(), wall),
        ]);
        if let Some(e) = asm.first_end() {
            stage_seconds.insert("montecarlo".to_string(), e.elapsed_seconds);
        }
        let collected = assemble::Collected {
            run_id: self.args.run_id.to_string(),
            run_token: self.run.token.to_string(),
            nodes_expected: asm.node_count(),
            verdicts: asm.results().map(|v| self.knn.complete(v)).collect(),
            missing_nodes: asm.missing(),
            rejected: asm
                .rejected()
                .iter()
                .chain(self.knn.rejected())
                .map(convert::rejection)
                .collect(),
            missing_shards: asm
                .shard_gaps()
                .into_iter()
                .map(|g| klguard::report::MissingShard {
                    shard: g.shard,
                    particles: g.particles.map(|(a, b)| [a, b]),
                    state: g.state.to_string(),
                    missing_nodes: g.missing,
                })
                .collect(),
            stage_seconds,
            complete,
        };
        let report = assemble::assemble(self.scenario, self.plan, collected);
        let snaps = asm.snapshots().into_iter().map(|(k, p)| (k as usize, p));
        let mut data = assemble::figure_data(self.plan, &self.chaser, snaps);
        (data.run_id, data.run_token) = (report.run_id.clone(), report.run_token.clone());
        if figures {
            klguard::report::write_all(&self.args.out, &report, Some(&data))?;
        } else {
            klguard::report::write_files(&self.args.out, &report, Some(&data))?;
        }
        Ok(report)
    }
}

impl Evaluator<'_> {
    /// Take every cloud waiting on the service.
    fn drain_clouds(&mut self) {
        self.knn
            .drain_versions(self.clouds, self.run, &self.versions, &mut |what| {
                log!("{what}")
            });
    }

    /// Publish the verdicts whose estimate has finished, in acceptance order.
    fn publish_ready(&mut self) {
        for v in self.knn.poll(false) {
            self.publish(&v);
        }
    }

    fn publish(&mut self, v: &Verdict) {
        if !self.table_started {
            self.table_started = true;
            klguard_cli::table(&table::table_header());
            klguard_cli::table(&table::table_legend());
        }
        klguard_cli::table(&table::table_row(
            v,
            &self.plan.units,
            &self.scenario.risk.gammas,
        ));
        let id = RunIdentity {
            plan_version: v.plan_version as u64,
            ..self.run.clone()
        };
        if let Err(e) = self.verdicts.send_copy(convert::verdict_to_message(&id, v)) {
            log!(
                "node {}: verdict not delivered to every subscriber: {e:?}",
                v.k
            );
        }
        let _ = self.events.notify(Event::Verdict);
        // Guidance runs the same rule on this verdict: a re-plan from its node follows.
        if let Some(why) = self
            .watch
            .as_mut()
            .and_then(|w| w.offer(id.plan_version, v))
        {
            log!("re-plan expected: {why}");
            self.due = Some(why.node() as u64);
            self.reasons.push(why);
        }
    }
}

impl Evaluator<'_> {
    /// Evaluate a node's statistics from `producer` (the producer whose cloud may
    /// go with them) and hand its cloud, if one came, to the k-NN workers.
    fn evaluate_node(
        &mut self,
        t: Instant,
        stats: klguard::montecarlo::NodeStats,
        producer: u64,
        version: usize,
    ) -> Result<Verdict, ContractError> {
        self.drain_clouds();
        self.publish_ready();
        let eval = self.evals.get(version).unwrap_or(&self.eval);
        let v = eval.evaluate(&stats, None);
        self.evaluate_seconds += t.elapsed().as_secs_f64();
        let v = v.map_err(|e| convert::evaluation_refused(stats.k as u64, &e))?;
        Ok(self.knn.start(v, producer, stats.count))
    }
}

impl Sink<Verdict> for Evaluator<'_> {
    fn evaluate(&mut self, m: &NodeStats) -> Result<Verdict, ContractError> {
        let t = Instant::now();
        let version = m.plan_version as usize;
        self.evaluate_node(t, convert::stats_from_message(m), m.producer_id, version)
    }

    fn evaluate_sums(&mut self, parts: &[ShardSums]) -> Result<Verdict, ContractError> {
        let t = Instant::now();
        let k = parts.first().map_or(0, |p| p.k);
        let node = self
            .plan
            .nodes
            .get(k as usize)
            .ok_or_else(|| ContractError::new(Some(k), "k", "beyond the plan's nodes"))?;
        let stats = convert::merged_stats(parts, node)?;
        // The cloud (the run's first particles) comes from shard 0 when it holds them.
        let first = parts.iter().find(|p| p.shard == 0);
        let knn_points = self.scenario.monitor.knn_points as u64;
        if let Some(p) = first.filter(|p| p.end - p.first < knn_points.min(p.particles)) {
            self.knn.no_cloud(k as usize, || {
                format!(
                    "no particle cloud of node {k}: shard 0 holds particles {}..{}, fewer than \
                     the cloud's first {} (a sharded run has clouds only when shard 0 holds \
                     them all)",
                    p.first,
                    p.end,
                    knn_points.min(p.particles)
                )
            });
        }
        let first = first.map_or(u64::MAX, |p| p.producer_id);
        self.evaluate_node(t, stats, first, 0)
    }

    fn accepted(&mut self, v: &Verdict) {
        self.knn.accepted(v.k);
        self.publish_ready();
    }

    fn note(&mut self, what: &str) {
        log!("{what}");
    }

    fn partial(&mut self, asm: &Assembler<Verdict>) {
        if let Err(e) = self.write(asm, false, true) {
            log!("partial report not written: {e:#}");
        }
    }

    fn replanned(
        &mut self,
        id: &RunIdentity,
        h: &klguard_ipc::PlanHeader,
        nodes: &[klguard_ipc::PlanNode],
    ) -> Result<(), Failure> {
        let (tail, chaser) = convert::plan_from_messages(h, nodes);
        let first = tail.nodes.first().map_or(0, |n| n.k);
        let positions: Vec<Vec3> = chaser.iter().map(|c| Vec3::new(c[0], c[1], c[2])).collect();
        let reason = self
            .reasons
            .iter()
            .rev()
            .find(|r| r.node() == first)
            .map(ToString::to_string);
        let version = id.plan_version as usize;
        let eval = Monitor::tail(&tail, self.scenario, &positions, h.r0)
            .map_err(|e| {
                Failure::new(
                    ExitStatus::Failure,
                    format!("plan version {version} from node {first}: {e}"),
                )
            })?
            .versioned(version, reason);
        let _ = self.versions.admit(id.plan_version, first as u64);
        self.eval = Arc::new(eval);
        self.evals.push(Arc::clone(&self.eval));
        self.knn
            .reopen(first..self.plan.nodes.len(), Arc::clone(&self.eval));
        if let Some(w) = self.watch.as_mut() {
            w.taken_up(id.plan_version, first as u64);
        }
        Ok(())
    }

    fn poll(&mut self) -> Option<u64> {
        self.publish_ready();
        self.due.take()
    }

    fn settled(&mut self) -> bool {
        self.publish_ready();
        self.knn.settled()
    }
}
