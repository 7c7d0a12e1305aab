//! klguard-guidance: plans the run (SPEC 3 to 5) through the library, writes
//! DIR/plan.json and DIR/plan.bin, publishes the plan on `klguard/<run-id>/plan` and
//! keeps it available to late joiners until the monitor announces the end of the run,
//! the monitor dies, or `--linger` passes.

mod common;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use iceoryx2::port::update_connections::UpdateConnections;
use klguard_ipc::services::{event, qos};
use klguard_ipc::{validate, Endpoint, Role, RunId};

use common::{convert, exit, science, Failure};

#[derive(Parser, Debug)]
#[command(
    name = "klguard-guidance",
    about = "Plan a run and publish the plan over iceoryx2"
)]
struct Args {
    /// Scenario file (TOML).
    #[arg(long)]
    scenario: PathBuf,
    /// Run id shared by the processes of this run.
    #[arg(long, value_parser = common::run_id)]
    run_id: RunId,
    /// Output directory (plan.json, plan.bin).
    #[arg(long)]
    out: PathBuf,
    /// Particles to suggest to the truth side (default: the scenario's).
    #[arg(long)]
    particles: Option<u64>,
    /// Seed to suggest to the truth side (default: the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Keep serving the plan at most this long, seconds.
    #[arg(long, default_value = "120", value_parser = common::seconds)]
    linger: Duration,
}

fn main() {
    common::init("klguard-guidance");
    let args = Args::parse();
    common::main_with(|| run(args))
}

fn run(args: Args) -> Result<()> {
    let scenario = common::read_scenario(&args.scenario)?;
    let ep = Endpoint::new(&args.run_id, Role::Guidance)?;
    let events = ep.events()?;
    common::announce_failure(&events, Role::Guidance, || {
        publish_and_serve(&args, &scenario, &ep, &events)
    })
}

fn publish_and_serve(
    args: &Args,
    scenario: &klguard::scenario::Scenario,
    ep: &Endpoint,
    events: &klguard_ipc::Events,
) -> Result<()> {
    let publisher = ep.plan_publisher(scenario.steering.nodes)?;
    // Seen alive before planning: a monitor that dies and is cleaned by another
    // process before serve's first check still counts as gone, not as not yet come.
    let monitor_seen = ep.peer_state(Role::Monitor)?.alive > 0;
    log!(
        "run {}: planning {} ({} nodes)",
        ep.run,
        scenario.name,
        scenario.steering.nodes
    );

    let t0 = Instant::now();
    common::progress("solve", format_args!("start"));
    let planned = science::plan(scenario);
    common::progress("solve", format_args!("end"));
    let planned = planned?;
    let plan_seconds = t0.elapsed().as_secs_f64();
    log!(
        "plan: SDP status {}, {} iterations, {:.3} s",
        planned.plan.sdp.status,
        planned.plan.sdp.iterations,
        plan_seconds
    );
    science::write_plan_json(&args.out, &planned)?;
    common::write_atomic(&args.out.join("plan.bin"), &planned.plan.to_bincode())?;

    let sugg = convert::Suggestions {
        particles: args
            .particles
            .unwrap_or(scenario.montecarlo.particles as u64),
        seed: args.seed.unwrap_or(scenario.montecarlo.seed),
        substeps: scenario.montecarlo.substeps as u64,
    };
    let (header, nodes) = convert::plan_to_messages(
        &ep.run,
        scenario,
        &planned.plan,
        &planned.chaser,
        sugg,
        plan_seconds,
    )?;
    // Never publish what a consumer would have to reject.
    validate::check_plan(&header, &nodes, &ep.run).context("the plan breaks the IPC contract")?;

    let mut sample = publisher.loan_slice_uninit(nodes.len())?;
    *sample.user_header_mut() = header;
    let sample = sample.write_from_fn(|i| nodes[i]);
    let delivered = sample.send()?;
    events.notify(event::PLAN_PUBLISHED)?;
    log!(
        "plan published ({} nodes, {} subscriber(s) connected)",
        nodes.len(),
        delivered
    );

    serve(ep, events, &publisher, args.linger, monitor_seen)
}

/// Deliver the plan's history to every new subscriber until the run is over.
fn serve(
    ep: &Endpoint,
    events: &klguard_ipc::Events,
    publisher: &klguard_ipc::services::PlanPublisher,
    linger: Duration,
    mut monitor_seen: bool,
) -> Result<()> {
    let start = Instant::now();
    let mut last_liveness = Instant::now();
    monitor_seen |= ep.peer_state(Role::Monitor)?.alive > 0;
    loop {
        let elapsed = start.elapsed();
        if elapsed >= linger {
            log!(
                "no end of run announced within {:.0} s (awaited RUN_OVER from klguard-monitor); \
                 stopping to serve the plan",
                linger.as_secs_f64()
            );
            return Ok(());
        }
        let ids = events.wait((linger - elapsed).min(qos::LIVENESS_PERIOD))?;
        if ids.contains(&event::RUN_OVER) {
            log!("run over");
            return Ok(());
        }
        if ids.contains(&event::MONITOR_FAILED) {
            return Err(Failure::new(exit::PEER_DIED, "klguard-monitor gave up").into());
        }
        monitor_seen |= from_monitor(&ids);
        // Any wake-up (a PLAN_REQUEST above all) may mean a new subscriber: connect to
        // it and deliver the history. Cheap when nothing changed.
        publisher.update_connections()?;
        if ids.contains(&event::PLAN_REQUEST) {
            events.notify(event::PLAN_PUBLISHED)?;
        }
        if last_liveness.elapsed() >= qos::LIVENESS_PERIOD {
            last_liveness = Instant::now();
            let m = ep.peer_state(Role::Monitor)?;
            if m.alive > 0 {
                monitor_seen = true;
                continue;
            }
            let pending = events.drain()?;
            monitor_seen |= from_monitor(&pending);
            if pending.contains(&event::RUN_OVER) {
                // A monitor that has just announced the end may look dead while it exits.
                log!("run over");
                return Ok(());
            } else if m.dead > 0 {
                return Err(Failure::new(
                    exit::PEER_DIED,
                    "klguard-monitor died before announcing the end of the run",
                )
                .into());
            } else if monitor_seen {
                // Gone: fine if it announced the end of the run (the event precedes
                // its exit), a dead peer otherwise (a killed node that another
                // process cleaned looks the same as one that exited).
                if events.drain()?.contains(&event::RUN_OVER) {
                    log!("run over");
                    return Ok(());
                }
                return Err(Failure::new(
                    exit::PEER_DIED,
                    "klguard-monitor is gone (killed or exited) before announcing the end of the run",
                )
                .into());
            }
        }
    }
}

/// Events only the monitor sends (a stats subscription, a verdict): it exists, even if
/// its node is cleaned up (iceoryx2 removes dead nodes whenever any process creates a
/// node) before a liveness check sees it.
fn from_monitor(ids: &[usize]) -> bool {
    ids.iter()
        .any(|&i| i == event::STATS_SUBSCRIBED || i == event::VERDICT)
}
