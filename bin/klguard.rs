//! klguard: the launcher. `klguard run` claims the run id, starts klguard-guidance,
//! klguard-truth (or the user's simulator, `--truth-cmd`: `klguard_cli::truth_cmd`)
//! and klguard-monitor as separate processes on it with a fresh run token, relays
//! their logs, and exits non-zero naming the process that failed (the rule is
//! `klguard_ipc::exit`); `klguard plan` only plans (no IPC); `klguard report
//! DIR` redraws a finished run's figures.
//!
//! The live view (progress bars on a terminal, plain lines otherwise, the monitor's
//! per-node table in both) is the launcher's alone: see `klguard_cli::live`. It reads
//! the children's progress and table lines from their stderr, which it relays anyway:
//! the solve has no service to watch, and the table is the monitor's own rendering.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use klguard_cli::truth_cmd::{self, TruthCommand};
use klguard_cli::{live, log};
use klguard_ipc::launch::{self, ChildSpec};
use klguard_ipc::{exit, Endpoint, ExitStatus, Failure, Role, RunId, RunToken};

#[derive(Parser, Debug)]
#[command(
    name = "klguard",
    version = klguard::VERSION_TEXT,
    about = "Relative-entropy monitor for covariance-steering plans"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Plan, simulate and monitor a scenario: three processes over iceoryx2.
    Run(RunArgs),
    /// Only plan: write DIR/plan.json and DIR/plan.bin (no processes, no IPC).
    Plan {
        #[arg(long)]
        scenario: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Redraw the figures of a finished run from DIR/report.json and DIR/figdata.json.
    Report {
        /// The run's output directory.
        dir: PathBuf,
    },
}

fn main() {
    klguard_cli::init("klguard");
    let cli = Cli::parse();
    klguard_cli::main_with(|| match cli.cmd {
        Cmd::Plan { scenario, out } => {
            let s = klguard_cli::read_scenario_for_run(&scenario, None, None)?;
            let planned = klguard_cli::plan(&s)?;
            klguard_cli::write_plan(&out, &planned)?;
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
    })
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Scenario file (TOML).
    #[arg(long)]
    scenario: PathBuf,
    /// Output directory (plan.json, plan.bin, report.json).
    #[arg(long)]
    out: PathBuf,
    /// Monte Carlo particles (default: the scenario's).
    #[arg(long, value_parser = klguard_cli::particles)]
    particles: Option<u64>,
    /// Monte Carlo seed (default: the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Truth simulator threads (default: all cores).
    #[arg(long, value_parser = klguard_cli::threads)]
    threads: Option<usize>,
    /// Run id (default: generated from the scenario name, pid and time).
    #[arg(long, value_parser = klguard_cli::run_id)]
    run_id: Option<RunId>,
    /// Kill everything and fail after this long, seconds.
    #[arg(long, default_value = "300", value_parser = klguard_cli::seconds)]
    timeout: Duration,
    /// Start this truth simulator instead of klguard-truth: a command line, split as a
    /// shell would but run without one; $KLGUARD_RUN_ID, $KLGUARD_RUN_TOKEN,
    /// $KLGUARD_SCENARIO and $KLGUARD_OUT in it are replaced by the run's values (they
    /// are in its environment too).
    #[arg(long, value_name = "COMMAND", value_parser = TruthCommand::parse, conflicts_with = "threads")]
    truth_cmd: Option<TruthCommand>,
}

/// A sibling executable of this one (the binaries are installed side by side).
fn sibling(name: &str) -> Result<PathBuf> {
    let me = std::env::current_exe().context("locate the klguard executable")?;
    let p = me
        .parent()
        .map(|d| d.join(name))
        .context("the klguard executable has no directory")?;
    if !p.is_file() {
        bail!(
            "{name} not found next to {} (looked for {})",
            me.display(),
            p.display()
        );
    }
    Ok(p)
}

/// The truth simulator of `--truth-cmd`, ready to start (its program found).
fn foreign_truth(
    cmd: &TruthCommand,
    run: &RunId,
    token: &str,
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
    let scenario = klguard_cli::read_scenario_for_run(scenario_path, args.particles, None)?;
    let run = args
        .run_id
        .clone()
        .unwrap_or_else(|| RunId::generate(&scenario.name));
    let token_value = RunToken::generate();
    let token = token_value.to_string();
    // A simulator of the user's is found before anything is claimed or started.
    let foreign_truth = match &args.truth_cmd {
        Some(cmd) => Some(foreign_truth(cmd, &run, &token, scenario_path, out)?),
        None => None,
    };
    // The run id is ours for the run's life, or the run does not start. Ctrl-C and
    // SIGTERM from now on are forwarded to the children (`klguard_ipc::launch`).
    klguard_ipc::stop::install(None)?;
    let ep = Endpoint::new(&run, Role::Launcher)?;
    // What killed processes of an earlier launch on this id left (a fast-failing
    // loop of runs must not make the id unusable).
    ep.clean_dead_nodes()?;
    let _claim = ep.claim().map_err(Failure::from)?;
    std::fs::create_dir_all(out).with_context(|| format!("create {}", out.display()))?;
    let started = Instant::now();
    log!(
        "run {run} (token {token}): {} -> {}",
        scenario_path.display(),
        out.display()
    );
    let (scenario_arg, out_arg) = (
        scenario_path.display().to_string(),
        out.display().to_string(),
    );
    let ident = [
        "--run-id".to_string(),
        run.to_string(),
        "--run-token".into(),
        token,
    ];
    let mut guidance: Vec<String> = ident.to_vec();
    guidance.extend([
        "--scenario".into(),
        scenario_arg.clone(),
        "--out".into(),
        out_arg.clone(),
    ]);
    if let Some(p) = args.particles {
        guidance.extend(["--particles".into(), p.to_string()]);
    }
    if let Some(s) = args.seed {
        guidance.extend(["--seed".into(), s.to_string()]);
    }
    let mut truth: Vec<String> = ident.to_vec();
    // The clouds the monitor's k-NN estimate uses (`[monitor] knn_points`).
    truth.extend([
        "--cloud-points".into(),
        scenario.monitor.knn_points.to_string(),
    ]);
    if let Some(t) = args.threads {
        truth.extend(["--threads".into(), t.to_string()]);
    }
    let mut monitor: Vec<String> = ident.to_vec();
    monitor.extend(["--scenario".into(), scenario_arg, "--out".into(), out_arg]);
    let mut specs = Vec::new();
    for (name, role, args) in [
        ("klguard-monitor", Role::Monitor, monitor),
        ("klguard-guidance", Role::Guidance, guidance),
        ("klguard-truth", Role::Truth, truth),
    ] {
        if role == Role::Truth && foreign_truth.is_some() {
            continue;
        }
        let env = vec![(klguard_cli::PROGRESS_ENV.to_string(), "1".to_string())];
        let program = sibling(name)?;
        specs.push(ChildSpec {
            name,
            role,
            program,
            args,
            env,
        });
    }
    specs.extend(foreign_truth);

    let view = live::View::detect();
    let mut messages = launch::RunMessages::open(&ep, token_value)?;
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
    if let Ok(n @ 1..) = ep.clean_dead_nodes() {
        log!("removed the stale iceoryx2 resources of {n} killed process(es) of run {run}");
    }
    let wall = started.elapsed().as_secs_f64();
    let result = exit::run_result(&done.ends, &done.facts, done.stopped_by);
    if let Some(sig) = done.stopped_by.filter(|_| result.code != 0) {
        let what = format!(
            "run {run} stopped by {}{}",
            klguard_ipc::stop::name(sig),
            match done.facts.run_over {
                Some(_) => format!(
                    "; the monitor's partial report is in {}",
                    out.join("report.json").display()
                ),
                None => String::new(),
            }
        );
        let status = klguard_ipc::stop::status_of(sig);
        return Err(Failure::new(status, what).into());
    }
    if done.timed_out && result.code != 0 {
        let waiting: Vec<&str> = done
            .ends
            .iter()
            .filter(|c| c.killed_by_launcher)
            .map(|c| c.name.as_str())
            .collect();
        let what = format!(
            "run {run} timed out after {:.0} s waiting for {}",
            timeout.as_secs_f64(),
            waiting.join(", ")
        );
        return Err(Failure::new(ExitStatus::Timeout, what).into());
    }
    match result.code {
        0 => {
            if !result.named.is_empty() {
                log!(
                    "after the complete report: {} (the run's result stands)",
                    result.named.join("; ")
                );
            }
            log!(
                "run {run} complete in {wall:.2} s: {}",
                out.join("report.json").display()
            );
            Ok(())
        }
        code => {
            let status = ExitStatus::from_code(code).unwrap_or(ExitStatus::Failure);
            let message = format!("run {run} failed: {}", result.named.join("; "));
            Err(Failure::new(status, message).into())
        }
    }
}
