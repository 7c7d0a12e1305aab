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

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use klguard_cli::{live, log};
use klguard_ipc::launch::truth_cmd::{self, TruthCommand};
use klguard_ipc::launch::{self, ChildSpec};
use klguard_ipc::{Endpoint, ExitStatus, Failure, Role, RunId, RunToken};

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
    #[arg(long, value_parser = klguard_ipc::args::particles)]
    particles: Option<u64>,
    /// Monte Carlo seed (default: the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Truth simulator threads (default: all cores).
    #[arg(long, value_parser = klguard_ipc::args::threads)]
    threads: Option<usize>,
    /// Run id (default: generated from the scenario name, pid and time).
    #[arg(long, value_parser = klguard_ipc::args::run_id)]
    run_id: Option<RunId>,
    /// Kill everything and fail after this long, seconds.
    #[arg(long, default_value = "300", value_parser = klguard_ipc::args::seconds)]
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
    let scenario = klguard::preflight::read_for_run(scenario_path, args.particles, None)?;
    let run = args
        .run_id
        .clone()
        .unwrap_or_else(|| RunId::generate(&scenario.name));
    let token = RunToken::generate().to_string();
    // A simulator of the user's is found before anything is claimed or started.
    let foreign_truth = match &args.truth_cmd {
        Some(cmd) => Some(foreign_truth(cmd, &run, &token, scenario_path, out)?),
        None => None,
    };
    // The run id is ours for the run's life, or the run does not start.
    let ep = Endpoint::new(&run, Role::Launcher)?;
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
        let env = vec![(
            klguard_ipc::progress::PROGRESS_ENV.to_string(),
            "1".to_string(),
        )];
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
    let done = launch::supervise(specs, timeout, |spec| Box::new(view.relay(spec.name)))?;
    let wall = started.elapsed().as_secs_f64();
    done.outcome(run.as_str(), timeout)?;
    log!(
        "run {run} complete in {wall:.2} s: {}",
        out.join("report.json").display()
    );
    Ok(())
}
