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
    /// Run shards of another host's run here: this host's relay, connected to that
    /// host's, and the shard processes.
    Remote {
        /// The run id of the run (as given to `klguard run --run-id`).
        #[arg(long, value_parser = klguard_ipc::args::run_id)]
        run_id: RunId,
        /// A shard to run here, I/S (repeatable).
        #[arg(long = "shard", value_name = "I/S", required = true, value_parser = klguard_ipc::args::shard_of)]
        shards: Vec<klguard_ipc::shard::ShardOf>,
        /// The zenoh endpoint of the run's host relay, e.g. tcp/10.0.0.1:7447.
        #[arg(long, required = true)]
        connect: Vec<String>,
        /// Give up reaching it after this long, seconds.
        #[arg(long, default_value = "30", value_parser = klguard_ipc::args::seconds)]
        connect_timeout: Duration,
        /// Threads of each shard (default: the cores shared among the shards).
        #[arg(long)]
        threads: Option<usize>,
        /// Kill everything and fail after this long, seconds.
        #[arg(long, default_value = "3600", value_parser = klguard_ipc::args::seconds)]
        timeout: Duration,
    },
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
        Cmd::Remote {
            run_id,
            shards,
            connect,
            connect_timeout,
            threads,
            timeout,
        } => remote(
            &run_id,
            &shards,
            &connect,
            connect_timeout,
            threads,
            timeout,
        ),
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
    /// Split the Monte Carlo over this many truth processes, each a share of the
    /// particles, merged exactly by the monitor (same report as one process).
    #[arg(long, value_parser = klguard_ipc::args::shard_count)]
    shards: Option<u64>,
    /// These shards run on other hosts (`klguard remote`), joined through the
    /// relay over zenoh; the others run here (comma-separated indices).
    #[arg(long, value_delimiter = ',', requires = "shards")]
    remote_shards: Vec<u64>,
    /// Where this host's relay listens for the remote hosts, e.g.
    /// tcp/0.0.0.0:7447 (repeatable).
    #[arg(long, requires = "remote_shards")]
    listen: Vec<String>,
    /// Run the remote shards on this machine, in a second iceoryx2 domain joined
    /// only through zenoh on 127.0.0.1 (the cross-host path, on one host).
    #[arg(long, requires = "remote_shards", conflicts_with = "listen")]
    loopback: bool,
    /// Kill everything and fail after this long, seconds.
    #[arg(long, default_value = "300", value_parser = klguard_ipc::args::seconds)]
    timeout: Duration,
    /// Start this truth simulator instead of klguard-truth: a command line, split as a
    /// shell would but run without one; $KLGUARD_RUN_ID, $KLGUARD_RUN_TOKEN,
    /// $KLGUARD_SCENARIO and $KLGUARD_OUT in it are replaced by the run's values (they
    /// are in its environment too).
    #[arg(long, value_name = "COMMAND", value_parser = TruthCommand::parse, conflicts_with_all = ["threads", "shards"])]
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

/// How the truth side of a run is made up.
struct Truth {
    threads: Option<usize>,
    shards: Option<u64>,
    /// Shards run on other hosts (or, with `loopback`, in a second domain here).
    remote: Vec<u64>,
    listen: Vec<String>,
    loopback: bool,
    /// Particles per cloud, from the home host's truth (remote shards send none).
    cloud_points: usize,
}

/// Shard processes `shards` of `count`, with `threads` each.
fn shard_specs(
    shards: &[u64],
    count: u64,
    ident: &[String],
    threads: usize,
    cloud_points: usize,
    env: &[(String, String)],
) -> Result<Vec<ChildSpec>> {
    let program = sibling("klguard-truth")?;
    Ok(shards
        .iter()
        .map(|&i| {
            let mut args = ident.to_vec();
            args.extend(["--shard".into(), format!("{i}/{count}")]);
            args.extend(["--threads".into(), threads.to_string()]);
            args.extend(["--cloud-points".into(), cloud_points.to_string()]);
            ChildSpec {
                name: klguard_ipc::shard::process_name(i),
                role: Role::Truth,
                program: program.clone(),
                args,
                env: env.to_vec(),
            }
        })
        .collect())
}

/// The threads of each of `n` shards sharing this machine, unless given.
fn threads_each(given: Option<usize>, n: usize) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    given.unwrap_or((cores / n.max(1)).max(1))
}

/// A relay process (`home` or `remote`).
fn relay_spec(
    name: &'static str,
    args: Vec<String>,
    env: &[(String, String)],
) -> Result<ChildSpec> {
    Ok(ChildSpec {
        name,
        role: Role::Relay,
        program: sibling("klguard-relay")?,
        args,
        env: env.to_vec(),
    })
}

impl Truth {
    /// The truth processes: one, or one per local shard (each with its share of the
    /// cores unless the threads are given); with remote shards, the home relay, and
    /// in the loopback mode the remote side in `domain`.
    fn specs(
        &self,
        ident: &[String],
        env: &[(String, String)],
        domain: Option<&klguard_cli::hosts::Domain>,
    ) -> Result<Vec<ChildSpec>> {
        let Some(n) = self.shards else {
            let mut args = ident.to_vec();
            args.extend(["--cloud-points".into(), self.cloud_points.to_string()]);
            if let Some(t) = self.threads {
                args.extend(["--threads".into(), t.to_string()]);
            }
            return Ok(vec![ChildSpec {
                name: "klguard-truth",
                role: Role::Truth,
                program: sibling("klguard-truth")?,
                args,
                env: env.to_vec(),
            }]);
        };
        if let Some(&bad) = self.remote.iter().find(|&&i| i >= n) {
            bail!("--remote-shards: shard {bad} is not one of the {n} shards (0..{n})");
        }
        let local: Vec<u64> = (0..n).filter(|i| !self.remote.contains(i)).collect();
        let here = if self.loopback {
            n as usize
        } else {
            local.len()
        };
        let threads = threads_each(self.threads, here);
        let mut specs = shard_specs(&local, n, ident, threads, self.cloud_points, env)?;
        if self.remote.is_empty() {
            return Ok(specs);
        }
        let port = match domain {
            Some(_) => Some(klguard_cli::hosts::free_loopback_port()?),
            None => None,
        };
        let listen: Vec<String> = match port {
            Some(p) => vec![format!("tcp/127.0.0.1:{p}")],
            None if self.listen.is_empty() => {
                bail!("--remote-shards needs --listen tcp/HOST:PORT (or --loopback)")
            }
            None => self.listen.clone(),
        };
        let mut args: Vec<String> = vec!["home".into()];
        args.extend(ident.iter().cloned());
        for l in &listen {
            args.extend(["--listen".into(), l.clone()]);
        }
        specs.push(relay_spec("klguard-relay", args, env)?);
        if let Some(d) = domain {
            // The remote host, simulated: its own iceoryx2 world, zenoh only.
            let mut env = env.to_vec();
            env.push(d.env());
            let run_id = ident[..2].to_vec();
            let mut args: Vec<String> = vec!["remote".into()];
            args.extend(run_id.iter().cloned());
            for &i in &self.remote {
                args.extend(["--shard".into(), format!("{i}/{n}")]);
            }
            args.extend(["--connect".into(), listen[0].clone()]);
            specs.push(relay_spec("klguard-relay[remote]", args, &env)?);
            specs.extend(shard_specs(&self.remote, n, &run_id, threads, 0, &env)?);
        }
        Ok(specs)
    }
}

/// `klguard remote`: this host's relay and shard processes of another host's run.
fn remote(
    run: &RunId,
    shards: &[klguard_ipc::shard::ShardOf],
    connect: &[String],
    connect_timeout: Duration,
    threads: Option<usize>,
    timeout: Duration,
) -> Result<()> {
    let count = shards[0].count;
    if let Some(s) = shards.iter().find(|s| s.count != count) {
        bail!("--shard {s}: all shards must be of the same count ({count})");
    }
    let ident = ["--run-id".to_string(), run.to_string()];
    let env = vec![(
        klguard_ipc::progress::PROGRESS_ENV.to_string(),
        "1".to_string(),
    )];
    let mut args: Vec<String> = vec!["remote".into()];
    args.extend(ident.iter().cloned());
    for s in shards {
        args.extend(["--shard".into(), s.to_string()]);
    }
    for c in connect {
        args.extend(["--connect".into(), c.clone()]);
    }
    args.extend([
        "--connect-timeout".into(),
        connect_timeout.as_secs_f64().to_string(),
    ]);
    let mut specs = vec![relay_spec("klguard-relay[remote]", args, &env)?];
    let indices: Vec<u64> = shards.iter().map(|s| s.index).collect();
    let threads = threads_each(threads, indices.len());
    // Clouds stay on the home host's shared memory: remote shards send none.
    specs.extend(shard_specs(&indices, count, &ident, threads, 0, &env)?);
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
    // The run may take as long as the launcher allows (a large Monte Carlo outlasts
    // the processes' own defaults).
    let secs = timeout.as_secs_f64().to_string();
    guidance.extend(["--linger".into(), secs.clone()]);
    let truth = Truth {
        threads: args.threads,
        shards: args.shards,
        remote: args.remote_shards.clone(),
        listen: args.listen.clone(),
        loopback: args.loopback,
        // The clouds the monitor's k-NN estimate uses (`[monitor] knn_points`).
        cloud_points: scenario.monitor.knn_points,
    };
    let mut monitor: Vec<String> = ident.to_vec();
    monitor.extend(["--scenario".into(), scenario_arg, "--out".into(), out_arg]);
    monitor.extend(["--timeout".into(), secs]);
    if let Some(n) = truth.shards {
        monitor.extend(["--shards".into(), n.to_string()]);
    }
    let env = vec![(
        klguard_ipc::progress::PROGRESS_ENV.to_string(),
        "1".to_string(),
    )];
    let mut specs = Vec::new();
    for (name, role, args) in [
        ("klguard-monitor", Role::Monitor, monitor),
        ("klguard-guidance", Role::Guidance, guidance),
    ] {
        let program = sibling(name)?;
        specs.push(ChildSpec {
            name,
            role,
            program,
            args,
            env: env.clone(),
        });
    }
    // The second domain's directory (its config file) lives as long as the run.
    let domain = match truth.loopback {
        true => Some(klguard_cli::hosts::Domain::new()?),
        false => None,
    };
    match foreign_truth {
        Some(spec) => specs.push(spec),
        None => specs.extend(truth.specs(&ident, &env, domain.as_ref())?),
    }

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
