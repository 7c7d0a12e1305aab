//! klguard-truth: waits for the plan on `klguard/<run-id>/plan`, runs the Monte Carlo
//! of the nonlinear SDE (SPEC 9) through the library, publishes each node's
//! statistics on `klguard/<run-id>/stats` as soon as the particles reach it, then an
//! EndOfStream on `klguard/<run-id>/end`, and stays until the monitor announces the
//! end of the run (so late subscribers still get the history).

mod common;

use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use clap::Parser;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::PortFactory as _;
use klguard_ipc::messages::{
    EndOfStream, SnapshotHeader, SnapshotPoint, EOS_ABORTED, EOS_COMPLETE,
};
use klguard_ipc::services::{
    event, leaf, qos, service_name, EndPublisher, SnapshotPublisher, StatsPublisher,
};
use klguard_ipc::{Endpoint, Events, Role, RunId};

use common::{convert, exit, plan_wait, science, Failure};

#[derive(Parser, Debug)]
#[command(
    name = "klguard-truth",
    about = "Monte Carlo truth simulator for a klguard run"
)]
struct Args {
    /// Run id shared by the processes of this run.
    #[arg(long, value_parser = common::run_id)]
    run_id: RunId,
    /// Particles (default: the plan's suggestion).
    #[arg(long)]
    particles: Option<u64>,
    /// Seed (default: the plan's suggestion).
    #[arg(long)]
    seed: Option<u64>,
    /// Integration steps per interval (default: the plan's suggestion).
    #[arg(long)]
    substeps: Option<u64>,
    /// Worker threads (results do not depend on it).
    #[arg(long, default_value_t = default_threads())]
    threads: usize,
    /// Give up waiting for the plan (and for the monitor) after this long, seconds.
    #[arg(long, default_value = "60", value_parser = common::seconds)]
    timeout: Duration,
}

fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn main() {
    common::init("klguard-truth");
    let args = Args::parse();
    common::main_with(|| run(args))
}

fn run(args: Args) -> Result<()> {
    let ep = Endpoint::new(&args.run_id, Role::Truth)?;
    let events = ep.events()?;
    common::announce_failure(&events, Role::Truth, || work(&args, &ep, &events))
}

fn work(args: &Args, ep: &Endpoint, events: &Events) -> Result<()> {
    let plan_sub = ep.plan_subscriber()?;
    let stats_pub = ep.stats_publisher()?;
    let end_pub = ep.end_publisher()?;
    // Unique per producer instance: a restarted simulator gets a new one.
    let producer_id = ((std::process::id() as u64) << 32)
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos() as u64);

    let received = plan_wait::wait_for_plan(ep, events, &plan_sub, args.timeout)?;
    drop(plan_sub);
    let h = received.header;
    let (plan, chaser) = convert::plan_from_messages(&h, &received.nodes);
    let cfg = science::TruthSettings {
        particles: args.particles.unwrap_or(h.particles) as usize,
        seed: args.seed.unwrap_or(h.seed),
        substeps: args.substeps.unwrap_or(h.substeps) as usize,
        threads: args.threads.max(1),
        snapshot_nodes: h.snapshot_nodes[..h.snapshot_count as usize]
            .iter()
            .map(|&k| k as usize)
            .collect(),
        snapshot_cap: h.snapshot_cap as usize,
    };
    let snap_pub = ep.snapshot_publisher(cfg.snapshot_cap)?;
    let n = plan.nodes.len();
    if n > qos::STREAM_DEPTH {
        // Beyond the history depth a late monitor would miss the first nodes: wait
        // for its subscriber before producing anything.
        wait_for_subscriber(ep, events, args.timeout)?;
    }
    log!(
        "Monte Carlo: {} particles, seed {}, {} substeps, {} threads, {} nodes",
        cfg.particles,
        cfg.seed,
        cfg.substeps,
        cfg.threads,
        n
    );

    // Whether the monitor was ever seen alive: if it dies while we simulate and
    // somebody else (any new iceoryx2 node) cleans its dead node before linger looks,
    // linger would otherwise take it for a monitor not yet started and wait it out.
    let mut monitor_seen = ep.peer_state(Role::Monitor)?.alive > 0;
    let mut last_check = Instant::now();
    let t0 = Instant::now();
    let (tx, rx) = mpsc::channel();
    let mut sent = 0u64;
    let mut undelivered = 0u64;
    // A subscriber took our statistics: a monitor was there, even if its node is
    // cleaned up (iceoryx2 removes dead nodes whenever a node is created) before a
    // liveness check sees it.
    let mut delivered_any = false;
    let outcome = std::thread::scope(|s| {
        let (plan, chaser, cfg) = (&plan, &chaser, &cfg);
        let worker = s.spawn(move || {
            // Progress for the launcher's bar: at every 5 % of the nodes, or after
            // 250 ms without a line, and always the last node (a few dozen lines).
            let mut last_progress = (Instant::now(), 0usize);
            science::simulate(
                plan,
                chaser,
                h.keep_out_lu,
                cfg,
                &mut |st, snap| {
                    tx.send((st, snap))
                        .map_err(|_| anyhow!("the publishing thread has stopped"))
                },
                &mut |done, total| {
                    let step = done * 20 / total.max(1);
                    if done == total
                        || step > last_progress.1
                        || last_progress.0.elapsed() >= Duration::from_millis(250)
                    {
                        last_progress = (Instant::now(), step);
                        common::progress("montecarlo", format_args!("{done}/{total}"));
                    }
                },
            )
        });
        // Publish from this thread (iceoryx2 ports stay on the thread that made them).
        // The channel closes when the worker returns.
        loop {
            let st = match rx.recv_timeout(args.timeout) {
                Ok(st) => st,
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    return Err(Failure::new(
                        exit::TIMEOUT,
                        format!(
                        "no node finished by the Monte Carlo within {:.0} s (after {sent} nodes)",
                        args.timeout.as_secs_f64()
                    ),
                    )
                    .into())
                }
            };
            let (st, snap) = st;
            if let Some(points) = snap {
                // Before the node's statistics: a monitor that has every node has
                // every snapshot too.
                if let Err(e) = send_snapshot(&snap_pub, &ep.run, producer_id, st.k, &points) {
                    log!("node {}: snapshot not delivered: {e:#}", st.k);
                }
            }
            let m = convert::stats_to_message(&ep.run, producer_id, cfg.particles as u64, &st);
            match stats_pub.send_copy(m) {
                Ok(n) => delivered_any |= n > 0,
                Err(e) => {
                    undelivered += 1;
                    log!(
                        "node {}: statistics not delivered to every subscriber: {e:?}",
                        st.k
                    );
                }
            }
            sent += 1;
            events.notify(event::STATS)?;
            if !monitor_seen && last_check.elapsed() >= qos::LIVENESS_PERIOD {
                last_check = Instant::now();
                monitor_seen = ep.peer_state(Role::Monitor).is_ok_and(|m| m.alive > 0);
            }
        }
        worker
            .join()
            .map_err(|_| anyhow!("the Monte Carlo thread panicked"))?
    });
    let elapsed = t0.elapsed().as_secs_f64();

    let mut eos = EndOfStream::zeroed();
    eos.run_id = ep.run.to_bytes();
    eos.producer_id = producer_id;
    eos.nodes_sent = sent;
    eos.status = if outcome.is_ok() {
        EOS_COMPLETE
    } else {
        EOS_ABORTED
    };
    eos.elapsed_seconds = elapsed;
    end_pub.send_copy(eos)?;
    events.notify(event::END_OF_STREAM)?;
    let summary = outcome?;
    if summary.diverged > 0 {
        log!(
            "{} of {} particles diverged (left the statistics from their first bad node on)",
            summary.diverged,
            summary.particles
        );
    }
    log!(
        "{sent} nodes published in {elapsed:.3} s{}",
        if undelivered > 0 {
            format!(" ({undelivered} not delivered to every subscriber)")
        } else {
            String::new()
        }
    );
    linger(
        ep,
        events,
        &stats_pub,
        &end_pub,
        args.timeout,
        monitor_seen || delivered_any,
    )
}

/// Publish the particle positions of node k.
fn send_snapshot(
    publisher: &SnapshotPublisher,
    run: &RunId,
    producer_id: u64,
    k: usize,
    points: &[[f64; 3]],
) -> Result<()> {
    let mut sample = publisher.loan_slice_uninit(points.len())?;
    *sample.user_header_mut() = SnapshotHeader {
        run_id: run.to_bytes(),
        producer_id,
        k: k as u64,
        count: points.len() as u64,
    };
    let sample = sample.write_from_fn(|i| SnapshotPoint { r: points[i] });
    sample.send()?;
    Ok(())
}

/// Wait until the stats service has a subscriber (the monitor).
fn wait_for_subscriber(ep: &Endpoint, events: &Events, timeout: Duration) -> Result<()> {
    let start = Instant::now();
    let service = ep.stats_service()?;
    while service.dynamic_config().number_of_subscribers() == 0 {
        let elapsed = start.elapsed();
        if elapsed >= timeout {
            return Err(Failure::new(
                exit::TIMEOUT,
                format!(
                    "timed out after {:.1} s waiting for a subscriber on {} (is klguard-monitor running?)",
                    elapsed.as_secs_f64(),
                    service_name(&ep.run, leaf::STATS)
                ),
            )
            .into());
        }
        if events
            .wait((timeout - elapsed).min(qos::LIVENESS_PERIOD))?
            .contains(&event::MONITOR_FAILED)
        {
            return Err(Failure::new(exit::PEER_DIED, "klguard-monitor gave up").into());
        }
    }
    Ok(())
}

/// Keep the stream's history available until the monitor is done with it: a
/// subscriber that arrives now gets the history only when this publisher updates its
/// connections, which it does on every wake-up (STATS_SUBSCRIBED above all).
fn linger(
    ep: &Endpoint,
    events: &Events,
    stats_pub: &StatsPublisher,
    end_pub: &EndPublisher,
    timeout: Duration,
    monitor_seen: bool,
) -> Result<()> {
    let start = Instant::now();
    let mut monitor_seen = monitor_seen;
    loop {
        stats_pub.update_connections()?;
        end_pub.update_connections()?;
        let m = ep.peer_state(Role::Monitor)?;
        if m.alive > 0 {
            monitor_seen = true;
        } else if events.drain()?.contains(&event::RUN_OVER) {
            // A monitor that has just announced the end may look dead while it exits.
            return Ok(());
        } else if m.dead > 0 {
            return Err(Failure::new(
                exit::PEER_DIED,
                "klguard-monitor died before announcing the end of the run",
            )
            .into());
        } else if monitor_seen {
            // Gone: fine only if it announced the end of the run (see guidance).
            if events.drain()?.contains(&event::RUN_OVER) {
                return Ok(());
            }
            return Err(Failure::new(
                exit::PEER_DIED,
                "klguard-monitor is gone (killed or exited) before announcing the end of the run",
            )
            .into());
        }
        let elapsed = start.elapsed();
        if elapsed >= timeout {
            log!(
                "no end of run announced within {:.0} s (awaited RUN_OVER from klguard-monitor); exiting",
                timeout.as_secs_f64()
            );
            return Ok(());
        }
        let ids = events.wait((timeout - elapsed).min(qos::LIVENESS_PERIOD))?;
        if ids.contains(&event::RUN_OVER) {
            return Ok(());
        }
        if ids.contains(&event::MONITOR_FAILED) {
            return Err(Failure::new(exit::PEER_DIED, "klguard-monitor gave up").into());
        }
        if ids.contains(&event::STATS_SUBSCRIBED) {
            // A late subscriber: deliver the history now and wake it.
            stats_pub.update_connections()?;
            end_pub.update_connections()?;
            events.notify(event::END_OF_STREAM)?;
        }
    }
}
