//! klguard: the launcher. `klguard run` claims the run id, starts klguard-guidance,
//! klguard-truth (or the user's simulator, `--truth-cmd`: `klguard_ipc::launch::truth_cmd`)
//! and klguard-monitor as separate processes on it with a fresh run token, relays
//! their logs, and exits non-zero naming the process that failed (the rule is
//! `klguard_ipc::exit`); `klguard plan` only plans (no IPC); `klguard report
//! DIR` redraws a finished run's figures.
//!
//! The live view (progress bars on a terminal, plain lines otherwise, the monitor's
//! per-node table in both) is the launcher's alone: see `klguard_cli::live`. It reads
//! the children's progress and table lines from their stderr, which it relays anyway:
//! the solve has no service to watch, and the table is the monitor's own rendering.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use klguard_cli::{live, log};
use klguard_ipc::launch::truth_cmd::{self, TruthCommand};
use klguard_ipc::launch::{self, plan, ChildSpec};
use klguard_ipc::{Endpoint, ExitStatus, Failure, Role, RunId, RunToken};

mod launcher_args;
use launcher_args::{Cli, Cmd, RunArgs};

fn main() {
    klguard_cli::init("klguard");
    let cli = Cli::parse();
    klguard_cli::main_with(|| match cli.cmd {
        Cmd::Plan { scenario, out } => {
            let s = klguard::preflight::read_for_run(&scenario, None, None)?;
            let planned = klguard_cli::plan(&s)?;
            planned.write(&out)?;
            log!(
                "plan written to {} and plan.bin (SDP status {})",
                out.join("plan.json").display(),
                planned.plan.sdp.status
            );
            Ok(())
        }
        Cmd::Report { dir } => {
            klguard::report::redraw(&dir)?;
            log!("figures redrawn in {}", dir.join("figures").display());
            Ok(())
        }
        Cmd::Run(args) => run(&args),
        Cmd::Remote {
            run_id,
            shards,
            connect,
            connect_timeout,
            threads,
            timeout,
        } => {
            let r = plan::Remote {
                run: &run_id,
                shards: &shards,
                connect: &connect,
                connect_timeout,
                threads,
            };
            remote(&r, timeout)
        }
    })
}

/// `klguard remote`: this host's relay and shard processes of another host's run.
fn remote(r: &plan::Remote, timeout: Duration) -> Result<()> {
    let programs = plan::Programs::beside_current_exe()?;
    let specs = plan::remote_children(&programs, r, plan::cores())?;
    programs.check(&specs)?;
    let (run, connect) = (r.run, r.connect);
    let indices: Vec<u64> = r.shards.iter().map(|s| s.index).collect();
    let count = r.shards[0].count;
    log!("run {run}: shard(s) {indices:?} of {count} here, home relay at {connect:?}");
    let view = live::View::detect();
    // This host sees none of the run's token-bearing messages: its children's ends
    // and a stop signal are all it goes by.
    let watch = launch::Watch {
        facts: klguard_ipc::exit::RunFacts::default,
        stop: klguard_ipc::stop::requested,
    };
    let done = launch::supervise(
        specs,
        timeout,
        |spec| Box::new(view.relay(spec.name)),
        watch,
    )?;
    match klguard_ipc::exit::root_cause(&done.ends) {
        None => {
            log!("run {run}: the shards here are done");
            Ok(())
        }
        Some((code, named)) => {
            let status = ExitStatus::from_code(code).unwrap_or(ExitStatus::Failure);
            Err(Failure::new(status, format!("run {run} (remote): {}", named.join("; "))).into())
        }
    }
}

/// The truth simulator of `--truth-cmd`, ready to start (its program found).
fn foreign_truth(
    cmd: &TruthCommand,
    run: &RunId,
    token: RunToken,
    scenario: &Path,
    out: &Path,
) -> Result<ChildSpec> {
    let values = truth_cmd::Values {
        run_id: run.to_string(),
        run_token: token.to_string(),
        scenario: std::path::absolute(scenario)?,
        out: std::path::absolute(out)?,
    };
    let spec = cmd
        .child(&values)
        .map_err(|e| Failure::new(ExitStatus::Usage, format!("--truth-cmd: {e}")))?;
    log!(
        "truth simulator: `{}` (as {}, program {}), in place of klguard-truth",
        cmd.text(),
        truth_cmd::NAME,
        spec.program.display()
    );
    Ok(spec)
}

fn run(args: &RunArgs) -> Result<()> {
    let (scenario_path, out, timeout) = (&args.scenario, &args.out, args.timeout);
    let scenario = klguard::preflight::read_for_run(scenario_path, args.particles, None)?;
    let run = args
        .run_id
        .clone()
        .unwrap_or_else(|| RunId::generate(&scenario.name));
    let token = RunToken::generate();
    // A simulator of the user's is found before anything is claimed or started.
    let foreign_truth = match &args.truth_cmd {
        Some(cmd) => Some(foreign_truth(cmd, &run, token, scenario_path, out)?),
        None => None,
    };
    // The run id is ours for the run's life, or the run does not start. Ctrl-C and
    // SIGTERM from now on are forwarded to the children (`klguard_ipc::launch`).
    klguard_ipc::stop::install(None)?;
    let ep = Endpoint::new(&run, Role::Launcher)?;
    // What killed processes of an earlier launch on this id left (a fast-failing
    // loop of runs must not make the id unusable).
    if let Some(line) = ep.clean_run()?.describe(&run) {
        log!("{line}");
    }
    let _claim = ep.claim().map_err(Failure::from)?;
    std::fs::create_dir_all(out).with_context(|| format!("create {}", out.display()))?;
    let started = Instant::now();
    log!(
        "run {run} (token {token}): {} -> {}",
        scenario_path.display(),
        out.display()
    );
    let programs = plan::Programs::beside_current_exe()?;
    // The second domain's directory (its config file) lives as long as the run.
    let domain = args.loopback.then(plan::Domain::new).transpose()?;
    let truth = plan::Truth {
        threads: args.threads,
        shards: args.shards,
        remote: args.remote_shards.clone(),
        listen: args.listen.clone(),
        loopback: domain.as_ref().map(plan::Domain::loopback).transpose()?,
        // The clouds the monitor's k-NN estimate uses (`[monitor] knn_points`).
        cloud_points: scenario.monitor.knn_points,
    };
    let launch_plan = plan::Run {
        run: &run,
        token,
        scenario: scenario_path,
        out,
        particles: args.particles,
        seed: args.seed,
        timeout,
    };
    let own_truth = foreign_truth.is_none().then_some(&truth);
    let mut specs = plan::run_children(&programs, &launch_plan, own_truth, plan::cores())?;
    programs.check(&specs)?;
    specs.extend(foreign_truth);

    let view = live::View::detect();
    let mut messages = launch::RunMessages::open(&ep, token)?;
    let watch = launch::Watch {
        facts: || messages.poll(),
        stop: klguard_ipc::stop::requested,
    };
    let done = launch::supervise(
        specs,
        timeout,
        |spec| Box::new(view.relay(spec.name)),
        watch,
    )?;
    // What a child killed before it could drop its ports left of the run.
    if let Some(line) = ep.clean_run().ok().and_then(|c| c.describe(&run)) {
        log!("{line}");
    }
    let wall = started.elapsed().as_secs_f64();
    let report = out.join("report.json");
    let after = done.outcome(run.as_str(), timeout, &report)?;
    if !after.is_empty() {
        log!(
            "after the complete report: {} (the run's result stands)",
            after.join("; ")
        );
    }
    log!("run {run} complete in {wall:.2} s: {}", report.display());
    Ok(())
}
