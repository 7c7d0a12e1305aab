//! klguard-truth: waits for the plan on `klguard/<run-id>/plan`, runs the Monte Carlo
//! of the nonlinear SDE through the library, publishes each node's
//! statistics on `klguard/<run-id>/stats` as soon as the particles reach it, then an
//! EndOfStream on `klguard/<run-id>/end`, and stays until the monitor announces the
//! end of the run (so a late subscriber still gets the history).
//!
//! Before each node's statistics it publishes the node's particle cloud on
//! `klguard/<run-id>/cloud`: the 6-D states of the first `--cloud-points` particles
//! by index and their Gaussian twin (the same particles' random draws through the
//! linearized dynamics, a Monte Carlo of those particles that runs beside the run's
//! own), the input of the monitor's estimate of the non-Gaussian part. Clouds are too large to keep a run's
//! worth in shared memory, so it waits up to `--cloud-wait` for the monitor to
//! subscribe before it starts.
//!
//! With `--shard I/S` it is shard I of S: it simulates only its range of the run's
//! particles (`klguard_ipc::shard::range`) and publishes each node's exact partial
//! sums on `klguard/<run-id>/shards/sums` for the monitor to merge, as the node
//! `klguard/<run-id>/truth/shard-I` (claim `claim/truth/shard-I`). Shard 0
//! publishes the clouds when its range holds all of them (the run's first
//! `--cloud-points` particles); otherwise a sharded run has none.
//!
//! Unsharded, it takes up each re-plan guidance publishes (`klguard_ipc::simulate`):
//! the same particles resume from the re-plan's first node with its gains.

use std::time::Duration;

use anyhow::Result;
use clap::Parser;
use klguard::linalg::Vec3;
use klguard_cli::{log, progress};
use klguard_ipc::produce::Producer;
use klguard_ipc::replan::PlanFollower;
use klguard_ipc::session;
use klguard_ipc::shard::ShardOf;
use klguard_ipc::{convert, simulate, Endpoint, Events, Failure, Role, RunId, RunToken};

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
    #[arg(long, value_name = "I/S", value_parser = klguard_ipc::args::shard_of)]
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
        Some(s) => klguard_ipc::shard::process_name(s.index),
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
    // The normal deviates' tables, built while the plan is being solved rather than
    // when the Monte Carlo starts (a few milliseconds of libm).
    std::sync::LazyLock::force(&klguard::montecarlo::normal::TABLES);
    let received =
        session::wait_for_plan(ep, events, &plan_sub, args.run_token, args.timeout, |e| {
            log!("plan refused: {e}")
        })?;
    let h = &received.header;
    log!("plan received: {} nodes", h.node_count);
    let (plan, chaser) = convert::plan_from_messages(h, &received.nodes);
    let options = simulate::Options {
        particles: args.particles,
        seed: args.seed,
        substeps: args.substeps,
        shard: args.shard,
        cloud_points: args.cloud_points,
    };
    let (mc, no_clouds) = simulate::config(h, &options)?;
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .min(klguard::scenario::MAX_THREADS);
    let id = received.identity.clone();
    let mut producer = match args.shard {
        None => Producer::new(ep, events, id, mc.snapshot_cap)?,
        Some(_) => Producer::shard(ep, events, id, mc.snapshot_cap)?,
    };
    if let Some(why) = no_clouds {
        log!("{why}");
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
    let twin = mc.cloud_cap > 0 && !args.no_twin;
    if mc.cloud_cap > 0 && !simulate::wait_for_cloud_subscriber(ep, args.cloud_wait)? {
        log!(
            "no subscriber to klguard/{}/cloud after {:.1} s: a monitor that joins later gets only the last clouds",
            args.run_id,
            args.cloud_wait.as_secs_f64()
        );
    }
    let monitor_seen = ep.peer_state(Role::Monitor)?.alive > 0;

    // Re-plans follow the single producer's stream (ipc/README.md section 13).
    let follower = args
        .shard
        .is_none()
        .then(|| PlanFollower::new(plan_sub, &received.identity, h.node_count));
    let sim = simulate::Simulation {
        ep,
        events,
        control: &control,
        identity: &received.identity,
        shard: args.shard,
        positions: &positions,
        keep_out: h.keep_out_lu,
        mc: &mc,
        pool,
        monitor_seen,
        timeout: args.timeout,
    };
    // Progress for the launcher's bar.
    let progress =
        |done: usize, total: usize| progress("montecarlo", format_args!("{done}/{total}"));
    let note = |what: &str| log!("{what}");
    Ok(simulate::serve(
        &sim,
        plan,
        twin,
        follower,
        &mut producer,
        progress,
        &note,
    )?)
}
