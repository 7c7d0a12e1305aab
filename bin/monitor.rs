//! klguard-monitor: receives the plan and the per-node statistics of a run, evaluates
//! each node's verdict (SPEC 6 to 8) through the library as the statistics arrive,
//! publishes it on `klguard/<run-id>/verdict`, and at the end writes DIR/report.json:
//! complete, or partial (naming the missing nodes) when the producer died, the stream
//! ended with gaps, or a wait timed out. Every refused message is counted with the
//! node and field it concerned.
//!
//! As verdicts arrive it prints the per-node table (`klguard::report::table`: header
//! and legend once, one row per node, the summary at the end) on stderr, each line
//! marked `klguard-monitor: table ` so that the launcher prints it verbatim.

mod common;

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::Parser;
use klguard::report::table;
use klguard::report::{PlanSummary, Rejection, Report, Summary};
use klguard::scenario::Scenario;
use klguard::verdict::Verdict;
use klguard_ipc::messages::{self as msg, EOS_ABORTED};
use klguard_ipc::services::{event, leaf, qos, service_name};
use klguard_ipc::{validate, ContractError, Endpoint, Events, Role, RunId};

use common::{convert, exit, plan_wait, science, Failure};

#[derive(Parser, Debug)]
#[command(
    name = "klguard-monitor",
    about = "Evaluate a klguard run's verdicts as statistics arrive"
)]
struct Args {
    /// Run id shared by the processes of this run.
    #[arg(long, value_parser = common::run_id)]
    run_id: RunId,
    /// Scenario file (TOML): must be the one the plan was made from.
    #[arg(long)]
    scenario: PathBuf,
    /// Output directory (report.json).
    #[arg(long)]
    out: PathBuf,
    /// Give up waiting for the plan, or for the whole stream, after this long, seconds.
    #[arg(long, default_value = "120", value_parser = common::seconds)]
    timeout: Duration,
    /// Give up when no statistics arrive for this long, seconds.
    #[arg(long, default_value = "30", value_parser = common::seconds)]
    stall: Duration,
    /// When the truth simulator dies, write the partial report and wait this long for
    /// a restarted one to complete the run (0: exit at once), seconds.
    #[arg(long, default_value = "0", value_parser = common::seconds_or_zero)]
    restart_grace: Duration,
}

fn main() {
    common::init("klguard-monitor");
    let args = Args::parse();
    common::main_with(|| run(args))
}

/// How the stream ended.
enum Ending {
    Complete,
    Failed(Failure),
}

/// What the monitor has seen of the stream so far.
struct Collector {
    run: RunId,
    n: usize,
    verdicts: Vec<Option<Verdict>>,
    rejected: Vec<Rejection>,
    /// Per producer: last accepted-in-order k and messages received.
    last_k: HashMap<u64, u64>,
    received_from: HashMap<u64, u64>,
    /// Per producer: its end-of-stream marker.
    ended: HashMap<u64, msg::EndOfStream>,
    superseded: u64,
    /// Particle positions at the snapshot nodes (first valid per node).
    snapshots: BTreeMap<u64, Vec<[f64; 3]>>,
    header: msg::PlanHeader,
    evaluate_seconds: f64,
    montecarlo_seconds: Option<f64>,
}

impl Collector {
    fn reject(&mut self, e: ContractError) {
        log!("rejected: {e}");
        self.rejected.push(Rejection {
            k: e.k,
            field: e.field,
            reason: e.reason,
        });
    }

    fn received(&self) -> usize {
        self.verdicts.iter().filter(|v| v.is_some()).count()
    }

    fn missing(&self) -> Vec<usize> {
        (0..self.n)
            .filter(|&k| self.verdicts[k].is_none())
            .collect()
    }

    /// Check, order and evaluate one message; return the verdict if it is new.
    fn on_stats(&mut self, m: &msg::NodeStats, eval: &mut science::Evaluator) -> Option<Verdict> {
        if let Err(e) = validate::check_stats(m, &self.run, self.n as u64) {
            self.reject(e);
            return None;
        }
        *self.received_from.entry(m.producer_id).or_default() += 1;
        let k = m.k as usize;
        if let Some(&last) = self.last_k.get(&m.producer_id) {
            if m.k <= last {
                let reason = if self.verdicts[k].is_some() {
                    format!(
                        "duplicate: node {k} already received from producer {}",
                        m.producer_id
                    )
                } else {
                    format!(
                        "out of order: node {k} after node {last} from producer {}",
                        m.producer_id
                    )
                };
                self.reject(ContractError::new(Some(m.k), "k", reason));
                return None;
            }
        }
        self.last_k.insert(m.producer_id, m.k);
        if self.verdicts[k].is_some() {
            // A restarted producer repeats nodes an earlier one delivered: keep the first.
            self.superseded += 1;
            return None;
        }
        let t = Instant::now();
        let verdict = eval.evaluate(&convert::stats_from_message(m));
        self.evaluate_seconds += t.elapsed().as_secs_f64();
        match verdict {
            Ok(v) => {
                self.verdicts[k] = Some(v.clone());
                Some(v)
            }
            Err(e) => {
                let (field, reason) = convert::field_of(&e);
                self.reject(ContractError::new(Some(m.k), field, reason));
                None
            }
        }
    }
}

fn run(args: Args) -> Result<()> {
    let scenario = common::read_scenario(&args.scenario)?;
    let started = Instant::now();
    let ep = Endpoint::new(&args.run_id, Role::Monitor)?;
    let events = ep.events()?;
    common::announce_failure(&events, Role::Monitor, || {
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
    let stats_sub = ep.stats_subscriber()?;
    let end_sub = ep.end_subscriber()?;
    let verdict_pub = ep.verdict_publisher()?;
    let snap_sub = ep.snapshot_subscriber()?;
    events.notify(event::STATS_SUBSCRIBED)?;

    let received = plan_wait::wait_for_plan(ep, events, &plan_sub, args.timeout)?;
    drop(plan_sub);
    let h = received.header;
    if h.scenario_digest != scenario.digest() {
        return Err(Failure::new(
            exit::FAILURE,
            format!(
                "the plan of run {} was made from another scenario than {} (digests differ)",
                ep.run,
                args.scenario.display()
            ),
        )
        .into());
    }
    let (plan, chaser) = convert::plan_from_messages(&h, &received.nodes);
    let mut eval = science::Evaluator::new(&plan, scenario, &chaser)?;
    let n = plan.nodes.len();
    let mut c = Collector {
        run: ep.run.clone(),
        n,
        verdicts: vec![None; n],
        rejected: Vec::new(),
        last_k: HashMap::new(),
        received_from: HashMap::new(),
        ended: HashMap::new(),
        superseded: 0,
        snapshots: BTreeMap::new(),
        header: h,
        evaluate_seconds: 0.0,
        montecarlo_seconds: None,
    };

    let base = ReportBase {
        run_id: ep.run.to_string(),
        scenario: scenario.clone(),
        plan: PlanSummary {
            units: plan.units,
            orbit: plan.orbit.clone(),
            sdp: plan.sdp.clone(),
        },
        plan_seconds: h.plan_seconds,
        started,
        out: args.out.clone(),
        full_plan: plan.clone(),
        chaser: chaser.iter().map(|c| [c[0], c[1], c[2]]).collect(),
    };
    let ending = collect(
        ep,
        events,
        &stats_sub,
        &end_sub,
        &snap_sub,
        &verdict_pub,
        &mut eval,
        &mut c,
        args,
        &base,
    );
    let complete = matches!(ending, Ending::Complete);
    if c.superseded > 0 {
        log!(
            "{} repeated node(s) from a restarted producer ignored",
            c.superseded
        );
    }
    let report = base.write(&c, complete)?;
    common::table(&table::summary_lines(&report));
    events.notify(event::RUN_OVER)?;
    log!(
        "report written to {}: {}/{} nodes, {} rejected{}",
        args.out.join("report.json").display(),
        report.summary.nodes_received,
        n,
        report.summary.rejected.len(),
        if complete { "" } else { " (partial)" }
    );
    match ending {
        Ending::Complete => Ok(()),
        Ending::Failed(f) => Err(f.into()),
    }
}

/// What every report of this run shares.
struct ReportBase {
    run_id: String,
    scenario: Scenario,
    plan: PlanSummary,
    plan_seconds: f64,
    started: Instant,
    out: PathBuf,
    /// For the figures: the plan as received and the chaser positions.
    full_plan: klguard::steering::Plan,
    chaser: Vec<[f64; 3]>,
}

impl ReportBase {
    /// Write DIR/report.json from what has been collected so far.
    fn write(&self, c: &Collector, complete: bool) -> Result<Report> {
        let mut stage_seconds = BTreeMap::new();
        stage_seconds.insert("plan".to_string(), self.plan_seconds);
        if let Some(s) = c.montecarlo_seconds {
            stage_seconds.insert("montecarlo".to_string(), s);
        }
        stage_seconds.insert("monitor_evaluate".to_string(), c.evaluate_seconds);
        stage_seconds.insert(
            "monitor_wall".to_string(),
            self.started.elapsed().as_secs_f64(),
        );
        let nodes: Vec<Verdict> = c.verdicts.iter().flatten().cloned().collect();
        let report = Report {
            run_id: self.run_id.clone(),
            scenario: self.scenario.clone(),
            gammas: self.scenario.risk.gammas.clone(),
            plan: self.plan.clone(),
            summary: Summary {
                nodes_expected: c.n,
                nodes_received: nodes.len(),
                missing_nodes: c.missing(),
                flag_counts: convert::flag_counts(&nodes),
                rejected: c.rejected.clone(),
                stage_seconds,
                complete,
            },
            nodes,
        };
        let snapshots: Vec<(usize, Vec<[f64; 3]>)> = c
            .snapshots
            .iter()
            .map(|(k, p)| (*k as usize, p.clone()))
            .collect();
        science::write_report(&self.out, &report, &self.full_plan, &self.chaser, snapshots)?;
        Ok(report)
    }
}

#[allow(clippy::too_many_arguments)]
fn collect(
    ep: &Endpoint,
    events: &Events,
    stats_sub: &klguard_ipc::services::StatsSubscriber,
    end_sub: &klguard_ipc::services::EndSubscriber,
    snap_sub: &klguard_ipc::services::SnapshotSubscriber,
    verdict_pub: &klguard_ipc::services::VerdictPublisher,
    eval: &mut science::Evaluator,
    c: &mut Collector,
    args: &Args,
    base: &ReportBase,
) -> Ending {
    let start = Instant::now();
    let mut last_data = Instant::now();
    let mut last_liveness = Instant::now() - qos::LIVENESS_PERIOD;
    let mut truth_seen = false;
    let mut last_announce = Instant::now();
    let mut restart_deadline: Option<(Instant, String)> = None;
    let mut force_liveness = false;
    let mut grace_for_end: Option<Instant> = None;
    let mut truth_gave_up = false;
    // The per-node table's header and legend precede its first row.
    let mut table_started = false;
    loop {
        // Snapshots, statistics, then end markers: a producer sends in that order.
        while let Ok(Some(sample)) = snap_sub.receive() {
            let sh = *sample.user_header();
            match validate::check_snapshot(&sh, sample.payload(), &ep.run, &c.header) {
                Err(e) => c.reject(e),
                Ok(()) => {
                    let points = sample.payload().iter().map(|p| p.r).collect();
                    c.snapshots.entry(sh.k).or_insert(points);
                }
            }
        }
        let mut got = false;
        loop {
            let m = match stats_sub.receive() {
                Ok(Some(s)) => *s.payload(),
                Ok(None) => break,
                Err(e) => {
                    return Ending::Failed(Failure::new(
                        exit::FAILURE,
                        format!("receive on {}: {e:?}", service_name(&ep.run, leaf::STATS)),
                    ))
                }
            };
            got = true;
            if let Some(v) = c.on_stats(&m, eval) {
                if !table_started {
                    table_started = true;
                    common::table(&table::table_header());
                    common::table(&table::table_legend());
                }
                common::table(&table::table_row(
                    &v,
                    &base.plan.units,
                    &base.scenario.risk.gammas,
                ));
                let vm = convert::verdict_to_message(&ep.run, &v);
                if let Err(e) = verdict_pub.send_copy(vm) {
                    log!(
                        "node {}: verdict not delivered to every subscriber: {e:?}",
                        v.k
                    );
                }
                let _ = events.notify(event::VERDICT);
            }
        }
        if got {
            last_data = Instant::now();
            // Statistics prove a producer lived, even if its node was cleaned up
            // (iceoryx2 removes dead nodes whenever any process creates one) before
            // a liveness check saw it.
            truth_seen = true;
        } else if c.received_from.is_empty()
            && last_announce.elapsed() >= Duration::from_millis(500)
        {
            // Nothing yet: a producer that finished before we subscribed delivers its
            // history when it hears this.
            let _ = events.notify(event::STATS_SUBSCRIBED);
            last_announce = Instant::now();
        }
        while let Ok(Some(s)) = end_sub.receive() {
            let e = *s.payload();
            drop(s);
            match validate::check_end(&e, &ep.run) {
                Err(err) => c.reject(err),
                Ok(()) => {
                    let got = c.received_from.get(&e.producer_id).copied().unwrap_or(0);
                    if got != e.nodes_sent {
                        log!(
                            "producer {} sent {} statistics messages, {} arrived",
                            e.producer_id,
                            e.nodes_sent,
                            got
                        );
                    }
                    if e.status == EOS_ABORTED {
                        log!("producer {} gave up", e.producer_id);
                    }
                    c.montecarlo_seconds.get_or_insert(e.elapsed_seconds);
                    c.ended.insert(e.producer_id, e);
                }
            }
        }
        if c.received() == c.n {
            // The producer's marker (with its timing) follows its last node within
            // microseconds; wait for it briefly, for the report's stage times only.
            if c.ended.is_empty() && grace_for_end.is_none() {
                grace_for_end = Some(Instant::now() + Duration::from_millis(200));
            }
            if !c.ended.is_empty() || grace_for_end.is_some_and(|t| Instant::now() >= t) {
                return Ending::Complete;
            }
            let _ = events.wait(Duration::from_millis(20));
            continue;
        }
        if !c.ended.is_empty() && restart_deadline.is_none() {
            return Ending::Failed(Failure::new(
                exit::INCOMPLETE,
                format!(
                    "the statistics stream ended with nodes missing: {}",
                    common::ranges(&c.missing())
                ),
            ));
        }
        if force_liveness || last_liveness.elapsed() >= qos::LIVENESS_PERIOD {
            last_liveness = Instant::now();
            force_liveness = false;
            match ep.peer_state(Role::Truth) {
                Ok(t) if t.alive > 0 => {
                    truth_seen = true;
                    if restart_deadline.take().is_some() {
                        log!("a truth simulator is back; continuing the run");
                    }
                }
                Ok(t)
                    // Statistics received also prove a producer existed: its dead
                    // node may have been cleaned by another process before we looked.
                    if (t.dead > 0 || truth_seen || truth_gave_up || !c.received_from.is_empty())
                        && restart_deadline.is_none() =>
                {
                    truth_gave_up = false;
                    let why = format!(
                        "the truth simulator {} without ending its stream; missing nodes: {}",
                        if t.dead > 0 { "died" } else { "exited" },
                        common::ranges(&c.missing())
                    );
                    if args.restart_grace.is_zero() {
                        return Ending::Failed(Failure::new(exit::PEER_DIED, why));
                    }
                    // Leave the partial result on disk now, then give a restarted
                    // producer the grace period to complete the run.
                    log!(
                        "{why}; waiting up to {:.1} s for a restart",
                        args.restart_grace.as_secs_f64()
                    );
                    if let Err(e) = base.write(c, false) {
                        log!("partial report not written: {e:#}");
                    }
                    truth_seen = false;
                    restart_deadline = Some((Instant::now() + args.restart_grace, why));
                }
                Ok(_) => {}
                Err(e) => log!("liveness check failed: {e}"),
            }
            if let Some((deadline, why)) = &restart_deadline {
                if Instant::now() >= *deadline {
                    return Ending::Failed(Failure::new(exit::PEER_DIED, why.clone()));
                }
            }
        }
        let (total, stalled) = (start.elapsed(), last_data.elapsed());
        if total >= args.timeout || stalled >= args.stall {
            return Ending::Failed(Failure::new(
                exit::TIMEOUT,
                format!(
                    "timed out after {:.1} s ({:.1} s without data) waiting for statistics on {}; \
                     missing nodes: {}",
                    total.as_secs_f64(),
                    stalled.as_secs_f64(),
                    service_name(&ep.run, leaf::STATS),
                    common::ranges(&c.missing())
                ),
            ));
        }
        let wait = (args.timeout - total)
            .min(args.stall - stalled)
            .min(qos::LIVENESS_PERIOD);
        match events.wait(wait) {
            Err(e) => return Ending::Failed(Failure::new(exit::FAILURE, e.to_string())),
            // The producer said it gave up: its liveness ends the same way, but this
            // says so at once (it may linger a moment before exiting).
            Ok(ids) if ids.contains(&event::TRUTH_FAILED) && restart_deadline.is_none() => {
                force_liveness = true;
                truth_gave_up = true;
            }
            Ok(_) => {}
        }
    }
}
