//! klguard-guidance: plans the run through the library, writes DIR/plan.json and
//! DIR/plan.bin and publishes the plan on `klguard/<run-id>/plan` as soon as it is
//! solved, writes plan.json again once the SDP's comparison solve (its determinacy,
//! in plan.json only) has ended (and each re-plan's `DIR/plan-v<v>.json` and
//! `DIR/plan-v<v>.bin`), and keeps the plan available to late joiners until the
//! monitor announces the end of the run, the monitor is gone, or `--linger` passes.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use klguard_cli::{log, progress};
use klguard_ipc::replan::Replanner;
use klguard_ipc::services::leaf;
use klguard_ipc::session::{self, RunEnd};
use klguard_ipc::{convert, validate, Endpoint, Event, Events, Role, RunId, RunIdentity};
use klguard_ipc::{Failure, RunToken};

#[derive(Parser, Debug)]
#[command(
    name = "klguard-guidance",
    version = klguard::VERSION_TEXT,
    about = "Plan a run and publish the plan over iceoryx2"
)]
struct Args {
    /// Scenario file (TOML).
    #[arg(long)]
    scenario: PathBuf,
    /// Run id shared by the processes of this run.
    #[arg(long, value_parser = klguard_ipc::args::run_id)]
    run_id: RunId,
    /// This launch's run token, 16 hex digits (default: a fresh random one).
    #[arg(long, value_parser = klguard_ipc::args::run_token)]
    run_token: Option<RunToken>,
    /// Output directory (plan.json, plan.bin).
    #[arg(long)]
    out: PathBuf,
    /// Particles to suggest to the truth side (default: the scenario's).
    #[arg(long, value_parser = klguard_ipc::args::particles)]
    particles: Option<u64>,
    /// Seed to suggest to the truth side (default: the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// The truth simulator's threads per process, as the launcher chose them (recorded
    /// in plan.json; unknown without it).
    #[arg(long, value_parser = klguard_ipc::args::threads)]
    truth_threads: Option<usize>,
    /// Keep serving the plan at most this long, seconds.
    #[arg(long, default_value = "120", value_parser = klguard_ipc::args::seconds)]
    linger: Duration,
}

fn main() {
    klguard_cli::init_run_process("klguard-guidance");
    let args = Args::parse();
    klguard_cli::main_with(|| run(args))
}

fn run(args: Args) -> Result<()> {
    let scenario = klguard::preflight::read_for_run(&args.scenario, args.particles, None)?;
    let ep = Endpoint::new(&args.run_id, Role::Guidance)?;
    let _claim = ep.claim().map_err(Failure::from)?;
    klguard::report::remove_outputs(&args.out, &klguard::report::PLAN_OUTPUTS)?;
    let versions: Vec<String> = (1..=klguard::scenario::MAX_REPLANS)
        .flat_map(klguard::steering::replan::version_files)
        .collect();
    let versions: Vec<&str> = versions.iter().map(String::as_str).collect();
    klguard::report::remove_outputs(&args.out, &versions)?;
    let events = ep.events()?;
    session::announce_failure(&events, Role::Guidance, || {
        publish_and_serve(&args, &scenario, &ep, &events)
    })
}

fn publish_and_serve(
    args: &Args,
    scenario: &klguard::scenario::Scenario,
    ep: &Endpoint,
    events: &Events,
) -> Result<()> {
    let run = RunIdentity {
        id: ep.run.clone(),
        token: args.run_token.unwrap_or_else(RunToken::generate),
        plan_version: 0,
    };
    let publisher = ep.plan_publisher(scenario.steering.nodes)?;
    let control = ep.control_subscriber()?;
    // Seen alive before planning: a monitor that dies and is cleaned by another
    // process before the first look of the wait below still counts as gone.
    let monitor_seen = ep.peer_state(Role::Monitor)?.alive > 0;
    log!(
        "run {} (token {}): planning {} ({} nodes)",
        run.id,
        run.token,
        scenario.name,
        scenario.steering.nodes
    );

    let t0 = Instant::now();
    progress("solve", format_args!("start"));
    let to_plan = scenario.clone();
    let planned = klguard_ipc::stop::unless_stopped("planning", move || {
        klguard_cli::plan_deferred(&to_plan)
    })?;
    progress("solve", format_args!("end"));
    let (mut planned, comparison) = planned?;
    let plan_seconds = t0.elapsed().as_secs_f64();
    log!(
        "plan: SDP status {}, {} iterations, {plan_seconds:.3} s",
        planned.plan.sdp.status,
        planned.plan.sdp.iterations,
    );
    // The truth's run as the library configures it from the scenario, with the
    // command line's particles and seed.
    let mc = klguard::montecarlo::McConfig::from_scenario(scenario);
    let sugg = convert::Suggestions {
        particles: args.particles.unwrap_or(mc.particles as u64),
        seed: args.seed.unwrap_or(mc.seed),
        substeps: mc.substeps as u64,
    };
    let settings = klguard::report::RunSettings::new(
        run.token.to_string(),
        sugg.particles,
        sugg.seed,
        sugg.substeps,
        args.truth_threads.map(|t| t as u64),
    );
    // plan.json before the plan goes out, for whoever reads it once the plan has
    // arrived; while the comparison solve runs it says so, and it is written again
    // with the measure.
    if let Some(c) = &comparison {
        planned.mark_sensitivity_pending(c);
    }
    planned.write_run(&args.out, Some(&settings))?;
    let chaser: Vec<[f64; 6]> = planned.plan.chaser.iter().map(|&c| c.into()).collect();
    let (header, nodes) =
        convert::plan_to_messages(&run, scenario, &planned.plan, &chaser, sugg, plan_seconds)?;
    // Never publish what a consumer would have to reject.
    validate::check_plan(&header, &nodes, &run.id, Some(run.token))
        .context("the plan breaks the IPC contract")?;
    let delivered = ep.send_plan(&publisher, header, &nodes)?;
    log!(
        "plan published ({} nodes, {delivered} subscriber(s) connected)",
        nodes.len()
    );
    events.notify(Event::PlanPublished)?;
    // With `[replan]`, the monitor's verdicts may ask for a re-plan (ipc/README.md
    // section 13): read them while serving the plan (subscribed at once, so that no
    // verdict sent meanwhile is missed).
    let mut replanner = Replanner::new(ep, scenario, &planned.reference, &run, sugg)?;
    // The plan went out before its comparison solve ended (the run need not wait for
    // it): plan.json gets the measure.
    if let Some(c) = comparison {
        planned.attach_unless_stopped(c, Duration::from_millis(50), || {
            klguard_ipc::stop::requested().map(|sig| format!("the run was stopped (signal {sig})"))
        });
        planned.write_run(&args.out, Some(&settings))?;
    }

    let end = session::wait_for_run_over(
        ep,
        events,
        &control,
        &run,
        session::Linger {
            timeout: args.linger,
            monitor_seen,
        },
        |woke| {
            // Any wake-up (a PLAN_REQUEST above all) may mean a new subscriber:
            // connect to it, which delivers the history. Cheap when nothing changed.
            session::update_connections(ep, &publisher, leaf::PLAN)?;
            if woke.contains(&Event::PlanRequest) {
                events.notify(Event::PlanPublished)?;
            }
            let refused = |e: &klguard_ipc::ContractError| log!("message refused: {e}");
            if let Some(rp) = replanner
                .as_mut()
                .map(|r| r.poll(ep, refused))
                .transpose()?
            {
                let Some(rp) = rp else { return Ok(()) };
                log!("re-planning: {}", rp.reason);
                if let Some(r) = &rp.replanned.robust {
                    log!("robust re-plan: {}", r.summary());
                }
                let version = rp.header.plan_version as usize;
                rp.replanned
                    .write_version(&args.out, version, &rp.reason.to_string(), Some(&settings))
                    .map_err(|e| {
                        Failure::new(
                            klguard_ipc::ExitStatus::Failure,
                            format!("plan version {version} not written: {e}"),
                        )
                    })?;
                let delivered = ep.send_plan(&publisher, rp.header, &rp.nodes)?;
                log!(
                    "plan version {} from node {} published to {delivered} subscriber(s) \
                     ({:.3} s, R = {:e} nats there)",
                    rp.header.plan_version,
                    rp.replanned.first,
                    rp.seconds,
                    rp.replanned.r0
                );
                events.notify(Event::PlanPublished)?;
            }
            Ok(())
        },
        |e| log!("control message refused: {e}"),
    )?;
    match end {
        RunEnd::Over => log!("run over"),
        RunEnd::TimedOut => log!(
            "no end of run announced within {:.0} s (awaited RUN_OVER from klguard-monitor); \
             stopping to serve the plan",
            args.linger.as_secs_f64()
        ),
    }
    Ok(())
}
