//! klguard-truth: waits for the plan on `klguard/<run-id>/plan`, runs the Monte Carlo
//! of the nonlinear SDE through the library, publishes each node's
//! statistics on `klguard/<run-id>/stats` as soon as the particles reach it, then an
//! EndOfStream on `klguard/<run-id>/end`, and stays until the monitor announces the
//! end of the run (so a late subscriber still gets the history).
//!
//! Before each node's statistics it publishes the node's particle cloud on
//! `klguard/<run-id>/cloud`: the 6-D states of the first `--cloud-points` particles
//! by index and their Gaussian twin (the same particles' random draws through the
//! linearized dynamics, a Monte Carlo of those particles run first), the input of the
//! monitor's estimate of the non-Gaussian part. Clouds are too large to keep a run's
//! worth in shared memory, so it waits up to `--cloud-wait` for the monitor to
//! subscribe before it starts.
//!
//! With `--shard I/S` it is shard I of S: it simulates only its range of the run's
//! particles (`klguard_ipc::shard::range`) and publishes each node's exact partial
//! sums on `klguard/<run-id>/shards/sums` for the monitor to merge, as the node
//! `klguard/<run-id>/truth/shard-I` (claim `claim/truth/shard-I`). Shard 0
//! publishes the clouds when its range holds all of them (the run's first
//! `--cloud-points` particles); otherwise a sharded run has none.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use clap::Parser;
use klguard::linalg::Vec3;
use klguard::montecarlo::{McConfig, McSummary, NodeReport, Segment};
use klguard::steering::Plan;
use klguard_cli::{log, progress};
use klguard_ipc::produce::Producer;
use klguard_ipc::replan::{Followed, PlanFollower};
use klguard_ipc::session::{self, Linger, Next, RunEnd};
use klguard_ipc::shard::{self, ShardOf};
use klguard_ipc::RunToken;
use klguard_ipc::{convert, Endpoint, Events, ExitStatus, Failure, Role, RunId, RunIdentity};

#[derive(Parser, Debug)]
#[command(
    name = "klguard-truth",
    version = klguard::VERSION_TEXT,
    about = "Monte Carlo truth simulator for a klguard run"
)]
struct Args {
    /// Run id shared by the processes of this run.
    #[arg(long, value_parser = klguard_ipc::args::run_id)]
    run_id: RunId,
    /// This launch's run token (default: the token of the plan that arrives).
    #[arg(long, value_parser = klguard_ipc::args::run_token)]
    run_token: Option<RunToken>,
    /// Particles (default: the plan's suggestion).
    #[arg(long, value_parser = klguard_ipc::args::particles)]
    particles: Option<u64>,
    /// Seed (default: the plan's suggestion).
    #[arg(long)]
    seed: Option<u64>,
    /// Integration steps per interval (default: the plan's suggestion).
    #[arg(long, value_parser = klguard_ipc::args::substeps)]
    substeps: Option<u64>,
    /// Be shard I of S (I from 0): simulate only that share of the particles and
    /// publish exact partial sums for the monitor to merge.
    #[arg(long, value_name = "I/S", value_parser = klguard_cli::shard_of)]
    shard: Option<ShardOf>,
    /// Worker threads (results do not depend on it; default: all cores).
    #[arg(long, value_parser = klguard_ipc::args::threads)]
    threads: Option<usize>,
    /// Particles per published cloud (the first ones by index; 0: no clouds).
    #[arg(long, default_value_t = 16384)]
    cloud_points: usize,
    /// Publish the clouds without their Gaussian twin (the monitor then calibrates
    /// by its table).
    #[arg(long)]
    no_twin: bool,
    /// Wait this long for a cloud subscriber before the Monte Carlo starts, seconds.
    #[arg(long, default_value = "5", value_parser = klguard_ipc::args::seconds_or_zero)]
    cloud_wait: Duration,
    /// Give up waiting for the plan (and for the monitor) after this long, seconds.
    #[arg(long, default_value = "60", value_parser = klguard_ipc::args::seconds)]
    timeout: Duration,
}

fn main() {
    let args = Args::parse();
    // A shard's lines say which shard it is (the launcher relays them by this name).
    klguard_cli::init_run_process(match args.shard {
        Some(s) => klguard_cli::shard_process_name(s.index),
        None => "klguard-truth",
    });
    klguard_cli::main_with(|| run(args))
}

fn run(args: Args) -> Result<()> {
    let ep = match args.shard {
        Some(s) => Endpoint::new_instance(&args.run_id, Role::Truth, &s.instance())?,
        None => Endpoint::new(&args.run_id, Role::Truth)?,
    };
    let _claim = ep.claim().map_err(Failure::from)?;
    let events = ep.events()?;
    session::announce_failure(&events, Role::Truth, || work(&args, &ep, &events))
}

fn work(args: &Args, ep: &Endpoint, events: &Events) -> Result<()> {
    let plan_sub = ep.plan_subscriber()?;
    let control = ep.control_subscriber()?;
    let received =
        session::wait_for_plan(ep, events, &plan_sub, args.run_token, args.timeout, |e| {
            log!("plan refused: {e}")
        })?;
    let h = &received.header;
    log!("plan received: {} nodes", h.node_count);
    let (plan, chaser) = convert::plan_from_messages(h, &received.nodes);
    let mut mc = McConfig::new(
        args.particles.unwrap_or(h.particles) as usize,
        args.seed.unwrap_or(h.seed),
    );
    mc.substeps = args.substeps.unwrap_or(h.substeps) as usize;
    mc.snapshot_nodes = h.snapshot_nodes[..h.snapshot_count as usize]
        .iter()
        .map(|&k| k as usize)
        .collect();
    mc.snapshot_cap = h.snapshot_cap as usize;
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .min(klguard::scenario::MAX_THREADS);
    let id = received.identity.clone();
    mc.cloud_cap = args
        .cloud_points
        .min(mc.particles)
        .min(klguard_ipc::messages::MAX_CLOUD_POINTS as usize);
    let mut producer = match args.shard {
        None => Producer::new(ep, events, id, mc.snapshot_cap)?,
        Some(s) => {
            let r = s.range(mc.particles as u64);
            if r.end - r.start < 2 {
                let why = format!(
                    "shard {s} of {} particles holds {} (each shard needs at least 2)",
                    mc.particles,
                    r.end - r.start
                );
                return Err(Failure::new(ExitStatus::Usage, why).into());
            }
            // Its share of the run's first particles, so that the shards' snapshots
            // put together are the unsharded run's.
            mc.snapshot_cap = shard::snapshot_share(&r, mc.snapshot_cap as u64) as usize;
            if mc.snapshot_cap == 0 {
                mc.snapshot_nodes.clear();
            }
            mc.shard = r.start as usize..r.end as usize;
            Producer::shard(ep, events, id, mc.snapshot_cap)?
        }
    };
    // The clouds are the run's first particles: a shard publishes them only when
    // it holds them all (shard 0 of a run not split finer than the cloud).
    if mc.cloud_cap > mc.shard.end - mc.shard.start || mc.shard.start > 0 {
        if mc.cloud_cap > 0 && mc.shard.start == 0 {
            log!(
                "no particle clouds: shard {}..{} holds fewer than the cloud's {} particles",
                mc.shard.start,
                mc.shard.end,
                mc.cloud_cap
            );
        }
        mc.cloud_cap = 0;
    }
    if mc.cloud_cap > 0 {
        producer.open_clouds(mc.cloud_cap)?;
    }
    let part = match args.shard {
        Some(s) => format!(
            " (shard {s}: particles {}..{})",
            mc.shard.start, mc.shard.end
        ),
        None => String::new(),
    };
    log!(
        "Monte Carlo: {} particles{part}, seed {}, {} substeps, {threads} threads, {} nodes",
        mc.particles,
        mc.seed,
        mc.substeps,
        plan.nodes.len()
    );
    let positions: Vec<Vec3> = chaser.iter().map(|c| Vec3::new(c[0], c[1], c[2])).collect();
    let pool = std::sync::Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?,
    );
    let twins = if mc.cloud_cap > 0 && !args.no_twin {
        let t = Instant::now();
        let twins = pool
            .install(|| klguard::montecarlo::twin_clouds(&plan, &positions, h.keep_out_lu, &mc))?;
        log!(
            "Gaussian twin of the first {} particles: {:.3} s",
            mc.cloud_cap,
            t.elapsed().as_secs_f64()
        );
        twins
    } else {
        Vec::new()
    };
    if mc.cloud_cap > 0 {
        let t = Instant::now();
        while ep.cloud_subscribers()? == 0 && t.elapsed() < args.cloud_wait {
            std::thread::sleep(Duration::from_millis(5));
        }
        if ep.cloud_subscribers()? == 0 {
            log!(
                "no subscriber to klguard/{}/cloud after {:.1} s: a monitor that joins later gets only the last clouds",
                args.run_id,
                args.cloud_wait.as_secs_f64()
            );
        }
    }
    let monitor_seen = ep.peer_state(Role::Monitor)?.alive > 0;

    // A re-plan (ipc/README.md section 13) resumes the same particles from its first
    // node with its gains: the schedule of plans grows, the run restarts and reports
    // from that node on. A sharded run has one plan version.
    let mut follower = args
        .shard
        .is_none()
        .then(|| PlanFollower::new(plan_sub, &received.identity, h.node_count));
    let mut plans = vec![plan.clone()];
    let mut twins = twins;
    let mut report_from = 0;
    let t0 = Instant::now();
    loop {
        let run = Segments {
            plans: &plans,
            report_from,
            positions: &positions,
            keep_out: h.keep_out_lu,
            mc: &mc,
            twins: &twins,
        };
        let (outcome, replan) = simulate(
            args,
            ep,
            &control,
            &received.identity,
            &mut producer,
            follower.as_mut(),
            &pool,
            &run,
            monitor_seen,
        );
        let mut replan = replan;
        if replan.is_none() {
            let elapsed = t0.elapsed().as_secs_f64();
            producer.end(outcome.as_ref().is_ok_and(Option::is_some), elapsed)?;
            let Some(summary) = outcome? else {
                log!(
                    "the monitor ended the run after {} nodes; the Monte Carlo stopped",
                    producer.sent()
                );
                return Ok(());
            };
            log_summary(&summary, &producer, elapsed);
            // Keep the stream's history for a late monitor until it is done with it,
            // and take up a re-plan that comes meanwhile.
            let linger = Linger {
                timeout: args.timeout,
                monitor_seen: monitor_seen || producer.delivered_any(),
            };
            let end = loop {
                let end = session::wait_for_run_over_or(
                    ep,
                    events,
                    &control,
                    &received.identity,
                    linger,
                    |woke| {
                        producer.redeliver(woke)?;
                        if let Some(f) = follower.as_mut() {
                            replan = f.poll(ep, |e| log!("re-plan refused: {e}"))?;
                        }
                        Ok(replan.is_some())
                    },
                    |e| log!("control message refused: {e}"),
                )?;
                // A re-plan can come as long as the monitor lives: keep lingering.
                let monitor_alive = ep.peer_state(Role::Monitor)?.alive > 0;
                if end != Some(RunEnd::TimedOut) || follower.is_none() || !monitor_alive {
                    break end;
                }
            };
            if end == Some(RunEnd::TimedOut) {
                log!(
                    "no end of run announced within {:.0} s (awaited RUN_OVER from klguard-monitor); exiting",
                    args.timeout.as_secs_f64()
                );
            }
            if replan.is_none() {
                break;
            }
        }
        let Some(f) = replan else { continue };
        log!(
            "plan version {} taken up: resuming from node {} with its gains",
            f.identity.plan_version,
            f.first
        );
        producer.take_up(f.identity.clone());
        report_from = f.first;
        plans.push(f.plan);
        if !twins.is_empty() {
            let segments = segments_of(&plans);
            twins = pool.install(|| {
                klguard::montecarlo::twin_clouds_schedule(
                    &segments,
                    report_from,
                    &positions,
                    h.keep_out_lu,
                    &mc,
                )
            })?;
        }
    }
    Ok(())
}

fn log_summary(summary: &McSummary, producer: &Producer, elapsed: f64) {
    if summary.diverged > 0 {
        log!(
            "{} of {} particles diverged (left the statistics from their first bad node on)",
            summary.diverged,
            summary.particles
        );
    }
    let lost = match producer.undelivered() {
        0 => String::new(),
        n => format!(" ({n} not delivered to every subscriber)"),
    };
    log!(
        "{} nodes published in {elapsed:.3} s{lost}",
        producer.sent()
    );
}

/// The plans of a run and what its Monte Carlo reports: the first plan, then each
/// re-plan from its first node.
struct Segments<'a> {
    plans: &'a [Plan],
    report_from: usize,
    positions: &'a [Vec3],
    keep_out: f64,
    mc: &'a McConfig,
    twins: &'a [Option<klguard::montecarlo::Cloud>],
}

fn segments_of(plans: &[Plan]) -> Vec<Segment<'_>> {
    plans
        .iter()
        .map(|plan| Segment {
            first: plan.nodes.first().map_or(0, |n| n.k),
            plan,
        })
        .collect()
}

/// Run the Monte Carlo of `run` on a thread of its own and publish its nodes as they
/// come; returns its outcome (None: the monitor ended the run) and a re-plan taken
/// up meanwhile (then the nodes from its first one are not published).
#[allow(clippy::too_many_arguments)]
fn simulate(
    args: &Args,
    ep: &Endpoint,
    control: &klguard_ipc::services::ControlSubscriber,
    base: &RunIdentity,
    producer: &mut Producer,
    mut follower: Option<&mut PlanFollower>,
    pool: &std::sync::Arc<rayon::ThreadPool>,
    run: &Segments,
    monitor_seen: bool,
) -> (Result<Option<McSummary>>, Option<Followed>) {
    let (tx, rx) = mpsc::channel();
    let mut replan: Option<Followed> = None;
    // The Monte Carlo runs on a thread of its own that is not joined when the run ends
    // early (a stop signal, a lost monitor): this thread then drops the run's ports
    // and the process exits without waiting for it.
    let outcome = (|| -> Result<Option<McSummary>> {
        let plans = run.plans.to_vec();
        let (positions, keep_out, from) = (run.positions.to_vec(), run.keep_out, run.report_from);
        let mc_run = run.mc.clone();
        let pool = std::sync::Arc::clone(pool);
        let worker = std::thread::spawn(move || {
            // Progress for the launcher's bar: at every 5 % of the nodes, or after
            // 250 ms without a line, and always the last node.
            let mut last = (Instant::now(), 0usize);
            let on_progress = |done: usize, total: usize| {
                let step = done * 20 / total.max(1);
                if done == total || step > last.1 || last.0.elapsed() >= Duration::from_millis(250)
                {
                    last = (Instant::now(), step);
                    progress("montecarlo", format_args!("{done}/{total}"));
                }
            };
            let segments = segments_of(&plans);
            pool.install(|| {
                let on_node = |rep| {
                    let _ = tx.send(rep);
                };
                klguard::montecarlo::run_schedule(
                    &segments,
                    from,
                    &positions,
                    keep_out,
                    &mc_run,
                    on_node,
                    on_progress,
                )
            })
        });
        // Publish from this thread (iceoryx2 ports stay on the thread that made them);
        // the channel closes when the worker returns.
        let mut wait = session::WorkerWait::new(monitor_seen, args.timeout);
        loop {
            if let Some(f) = follower.as_deref_mut() {
                if let Some(next) = f.poll(ep, |e| log!("re-plan refused: {e}"))? {
                    replan = Some(next);
                }
            }
            let rep: NodeReport = match wait.next(ep, control, base, &rx, producer.sent())? {
                Next::Item(rep) => rep,
                Next::Done => break,
                Next::RunOver => return Ok(None),
            };
            let k = rep.stats.k;
            // A newer plan owns the node: the resumed run sends it.
            if replan.as_ref().is_some_and(|f| k >= f.first) {
                continue;
            }
            if let Some(points) = &rep.snapshot {
                let pts: Vec<[f64; 3]> = points.iter().map(|p| [p[0], p[1], p[2]]).collect();
                if let Err(e) = producer.send_snapshot(k as u64, &pts) {
                    log!("node {k}: snapshot not delivered: {e}");
                }
            }
            if let Some(cloud) = &rep.cloud {
                let states: Vec<[f64; 6]> = cloud.states.iter().map(|x| (*x).into()).collect();
                let twin: Option<Vec<[f64; 6]>> = run
                    .twins
                    .get(k)
                    .and_then(|t| t.as_ref())
                    .and_then(|t| cloud.paired(t))
                    .map(|t| t.iter().map(|x| (*x).into()).collect());
                if let Err(e) = producer.send_cloud(k as u64, &states, twin.as_deref()) {
                    log!("node {k}: particle cloud not delivered: {e}");
                }
            }
            // The producer fills in the identity of the version it sends under.
            let (n, id) = (run.mc.particles as u64, base);
            let sent = match args.shard {
                None => {
                    producer.send_stats(convert::stats_to_message(id, producer.id(), n, &rep.stats))
                }
                Some(s) => {
                    producer.send_sums(convert::sums_to_message(id, producer.id(), s, n, &rep.sums))
                }
            };
            if let Err(e) = sent {
                log!("node {k}: statistics not delivered to every subscriber: {e}");
            }
        }
        let summary = worker
            .join()
            .map_err(|_| anyhow!("the Monte Carlo thread panicked"))?;
        Ok(Some(summary?))
    })();
    (outcome, replan)
}
