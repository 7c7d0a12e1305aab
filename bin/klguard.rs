//! klguard: the launcher. `klguard run` starts klguard-guidance, klguard-truth and
//! klguard-monitor as separate processes on a fresh run id, relays their logs, and
//! exits non-zero naming the process that failed; `klguard plan` only plans (no IPC);
//! `klguard report DIR` redraws a finished run's figures.
//!
//! The live view (progress bars on a terminal, plain lines otherwise, the monitor's
//! per-node table in both) is the launcher's alone: see [`live`].

mod common;
mod live;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use klguard_ipc::runid::RUN_ID_MAX;
use klguard_ipc::RunId;

use common::{exit, science, Failure};

#[derive(Parser, Debug)]
#[command(
    name = "klguard",
    about = "Relative-entropy monitor for covariance-steering plans"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Plan, simulate and monitor a scenario: three processes over iceoryx2.
    Run {
        /// Scenario file (TOML).
        #[arg(long)]
        scenario: PathBuf,
        /// Output directory (plan.json, plan.bin, report.json).
        #[arg(long)]
        out: PathBuf,
        /// Monte Carlo particles (default: the scenario's).
        #[arg(long)]
        particles: Option<u64>,
        /// Monte Carlo seed (default: the scenario's).
        #[arg(long)]
        seed: Option<u64>,
        /// Truth simulator threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Run id (default: generated from the scenario name, pid and time).
        #[arg(long, value_parser = common::run_id)]
        run_id: Option<RunId>,
        /// Kill everything and fail after this long, seconds.
        #[arg(long, default_value = "300", value_parser = common::seconds)]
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
    common::init("klguard");
    let cli = Cli::parse();
    common::main_with(|| match cli.cmd {
        Cmd::Plan { scenario, out } => {
            let s = common::read_scenario(&scenario)?;
            let planned = science::plan(&s)?;
            science::write_plan_json(&out, &planned)?;
            common::write_atomic(&out.join("plan.bin"), &planned.plan.to_bincode())?;
            log!(
                "plan written to {} and plan.bin (SDP status {})",
                out.join("plan.json").display(),
                planned.plan.sdp.status
            );
            Ok(())
        }
        Cmd::Report { dir } => {
            science::redraw(&dir)?;
            log!("figures redrawn in {}", dir.join("figures").display());
            Ok(())
        }
        Cmd::Run {
            scenario,
            out,
            particles,
            seed,
            threads,
            run_id,
            timeout,
        } => run(&scenario, &out, particles, seed, threads, run_id, timeout),
    })
}

/// `<scenario name>-<pid>-<time>`, restricted to the run-id alphabet.
fn generate_run_id(name: &str) -> Result<RunId> {
    let clean: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .take(RUN_ID_MAX - 24)
        .collect();
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() % 1_000_000_000_000);
    Ok(RunId::new(&format!("{clean}-{}-{t}", std::process::id()))?)
}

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

struct Proc {
    name: &'static str,
    child: Child,
    status: Option<ExitStatus>,
    killed: bool,
}

/// Relay a child's stderr line by line through the live view (see [`live`]); report
/// on `done` when the stream closes (the child exited).
fn relay(
    name: &'static str,
    idx: usize,
    stream: impl std::io::Read,
    done: mpsc::Sender<usize>,
    view: live::View,
) {
    let mut r = view.relay(name);
    for line in BufReader::new(stream).lines() {
        let Ok(line) = line else { break };
        r.line(&line);
    }
    r.close();
    let _ = done.send(idx);
}

fn describe(s: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit status {c}"),
        (None, Some(sig)) => format!("killed by signal {sig}"),
        _ => "unknown status".into(),
    }
}

fn run(
    scenario_path: &Path,
    out: &Path,
    particles: Option<u64>,
    seed: Option<u64>,
    threads: Option<usize>,
    run_id: Option<RunId>,
    timeout: Duration,
) -> Result<()> {
    let scenario = common::read_scenario(scenario_path)?;
    let run = match run_id {
        Some(r) => r,
        None => generate_run_id(&scenario.name)?,
    };
    std::fs::create_dir_all(out).with_context(|| format!("create {}", out.display()))?;
    let started = Instant::now();
    log!(
        "run {run}: {} -> {}",
        scenario_path.display(),
        out.display()
    );

    let rid = run.to_string();
    let mut guidance = vec![
        "--scenario".into(),
        scenario_path.display().to_string(),
        "--run-id".into(),
        rid.clone(),
        "--out".into(),
        out.display().to_string(),
    ];
    if let Some(p) = particles {
        guidance.extend(["--particles".into(), p.to_string()]);
    }
    if let Some(s) = seed {
        guidance.extend(["--seed".into(), s.to_string()]);
    }
    let mut truth = vec!["--run-id".to_string(), rid.clone()];
    if let Some(t) = threads {
        truth.extend(["--threads".into(), t.to_string()]);
    }
    let monitor = vec![
        "--run-id".to_string(),
        rid.clone(),
        "--scenario".into(),
        scenario_path.display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    let specs: [(&'static str, Vec<String>); 3] = [
        ("klguard-monitor", monitor),
        ("klguard-guidance", guidance),
        ("klguard-truth", truth),
    ];

    let view = live::View::detect();
    let (done_tx, done_rx) = mpsc::channel();
    let mut procs: Vec<Proc> = Vec::new();
    for (idx, (name, argv)) in specs.into_iter().enumerate() {
        let path = sibling(name)?;
        let spawned = Command::new(&path)
            .args(&argv)
            .env(common::PROGRESS_ENV, "1")
            .stdin(Stdio::null())
            .stdout(Stdio::inherit())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("start {}", path.display()));
        let mut child = match spawned {
            Ok(c) => c,
            Err(e) => {
                for p in &mut procs {
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                }
                return Err(e);
            }
        };
        let stderr = child.stderr.take().expect("piped stderr");
        let tx = done_tx.clone();
        let view = view.clone();
        std::thread::spawn(move || relay(name, idx, stderr, tx, view));
        procs.push(Proc {
            name,
            child,
            status: None,
            killed: false,
        });
    }
    drop(done_tx);

    // Wait for the children; after the first failure stop the others (after a grace
    // period when the monitor may still write a partial report).
    const GRACE: Duration = Duration::from_secs(5);
    let deadline = started + timeout;
    let mut kill_at = deadline;
    let mut timed_out = false;
    // Whose stderr has been relayed to the end.
    let mut relayed = vec![false; procs.len()];
    while procs.iter().any(|p| p.status.is_none()) {
        let now = Instant::now();
        if now >= kill_at {
            timed_out = kill_at == deadline;
            for p in procs.iter_mut().filter(|p| p.status.is_none()) {
                let _ = p.child.kill();
                p.killed = true;
                p.status = p.child.wait().ok();
            }
            break;
        }
        match done_rx.recv_timeout(kill_at - now) {
            Ok(idx) => {
                relayed[idx] = true;
                let p = &mut procs[idx];
                let st = p
                    .child
                    .wait()
                    .with_context(|| format!("wait for {}", p.name))?;
                if !st.success() {
                    // Without guidance (no plan) or the monitor (no report) the others
                    // have nothing left to do; a failed truth simulator leaves the
                    // monitor its partial report to write.
                    // A status 3 to 5 is a consequence of another's failure: leave
                    // that one the time to exit (and be named) on its own.
                    use std::os::unix::process::ExitStatusExt;
                    let cause = st.signal().is_some()
                        || matches!(st.code(), Some(exit::FAILURE) | Some(exit::USAGE));
                    let grace = if p.name != "klguard-truth" && cause {
                        Duration::ZERO
                    } else {
                        GRACE
                    };
                    kill_at = kill_at.min(Instant::now() + grace);
                }
                p.status = Some(st);
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                // Every stderr closed: reap whoever is left.
                for p in procs.iter_mut().filter(|p| p.status.is_none()) {
                    p.status = p.child.wait().ok();
                }
            }
        }
    }

    // Let the relays of children stopped above reach the end of their streams (a
    // killed child's stderr closes with it), so that their last lines come before the
    // launcher's verdict; bounded, in case a grandchild holds a stream open.
    let drain_until = Instant::now() + Duration::from_secs(2);
    while relayed.iter().any(|r| !r) {
        let now = Instant::now();
        if now >= drain_until {
            break;
        }
        match done_rx.recv_timeout(drain_until - now) {
            Ok(idx) => relayed[idx] = true,
            Err(_) => break,
        }
    }

    let wall = started.elapsed().as_secs_f64();
    if timed_out {
        let waiting: Vec<&str> = procs.iter().filter(|p| p.killed).map(|p| p.name).collect();
        return Err(Failure::new(
            exit::TIMEOUT,
            format!(
                "run {run} timed out after {:.0} s waiting for {}",
                timeout.as_secs_f64(),
                waiting.join(", ")
            ),
        )
        .into());
    }
    // Name the failures, likely causes first: killed by a signal, then plain failures
    // (status 1 or 2), then the consequences (3 peer died, 4 timeout, 5 incomplete).
    let rank = |p: &Proc| -> u8 {
        use std::os::unix::process::ExitStatusExt;
        match p.status {
            Some(s) if s.signal().is_some() && !p.killed => 0,
            Some(s) if matches!(s.code(), Some(exit::FAILURE) | Some(exit::USAGE)) => 1,
            _ => 2,
        }
    };
    let mut failed: Vec<(&Proc, u8)> = procs
        .iter()
        .filter(|p| !p.status.is_some_and(|s| s.success()))
        .map(|p| (p, rank(p)))
        .collect();
    if failed.is_empty() {
        log!(
            "run {run} complete in {wall:.2} s: {}",
            out.join("report.json").display()
        );
        return Ok(());
    }
    failed.sort_by_key(|(_, r)| *r);
    let what: Vec<String> = failed
        .iter()
        .map(|(p, _)| {
            let s = p.status.as_ref().map_or("no status".into(), describe);
            if p.killed {
                format!("{} ({s}, killed by the launcher)", p.name)
            } else {
                format!("{} ({s})", p.name)
            }
        })
        .collect();
    let code = if failed[0].1 == 0 {
        exit::PEER_DIED
    } else {
        failed[0]
            .0
            .status
            .and_then(|s| s.code())
            .unwrap_or(exit::FAILURE)
    };
    Err(Failure::new(code, format!("run {run} failed: {}", what.join("; "))).into())
}
