//! What the four klguard binaries share, compiled once: the log prefix, the lines a
//! child writes for the launcher's live view, the way a main body ends (its exit
//! status), atomic file output, command-line value parsers, the planning call, and
//! the launcher's `--truth-cmd` ([`truth_cmd`]).
//! The rules of the contract live in `klguard_ipc`, the mathematics in `klguard`.

use std::io::Write;
use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

use klguard_ipc::{ExitStatus, Failure};

pub mod hosts;
pub mod live;
pub mod truth_cmd;

static PROCESS: OnceLock<&'static str> = OnceLock::new();

/// Set the process name used as the log prefix (once, at start) and quiet iceoryx2.
pub fn init(name: &'static str) {
    let _ = PROCESS.set(name);
    klguard_ipc::init_iceoryx_logging();
    if let Err(e) = klguard_ipc::use_iceoryx_config_from_env() {
        log!("error: {e}");
        std::process::exit(ExitStatus::Failure.code());
    }
}

/// [`init`] for a process of a run (guidance, truth, monitor): a stop signal ends its
/// waits with the signal's status, and ends it by force if it has not ended
/// [`klguard_ipc::launch::CHILD_BACKSTOP`] later (`klguard_ipc::stop`).
pub fn init_run_process(name: &'static str) {
    init(name);
    if let Err(e) = klguard_ipc::stop::install(Some(klguard_ipc::launch::CHILD_BACKSTOP)) {
        log!("stop signals not caught: {e}");
    }
}

/// Write one line to stderr; a closed stderr (a reader that went away, EPIPE) loses
/// the line, never the process.
pub fn err_line(line: std::fmt::Arguments<'_>) {
    let _ = writeln!(std::io::stderr().lock(), "{line}");
}

pub fn process_name() -> &'static str {
    PROCESS.get().copied().unwrap_or("klguard")
}

/// One plain line to stderr, prefixed by the process name.
#[macro_export]
macro_rules! log {
    ($($arg:tt)*) => {
        $crate::err_line(format_args!("{}: {}", $crate::process_name(), format_args!($($arg)*)))
    };
}

/// Set to `1` by the launcher on its children: emit `progress ...` lines for it.
pub const PROGRESS_ENV: &str = "KLGUARD_PROGRESS";

/// Whether this process reports progress to a launcher (see [`live`]).
pub fn progress_wanted() -> bool {
    static WANTED: OnceLock<bool> = OnceLock::new();
    *WANTED.get_or_init(|| std::env::var_os(PROGRESS_ENV).is_some_and(|v| v == "1"))
}

/// One progress line for the launcher: `<process>: progress <task> <what>`, where
/// `what` is `start`, `end` or `<done>/<total>`. Nothing unless the launcher asked.
pub fn progress(task: &str, what: std::fmt::Arguments<'_>) {
    if progress_wanted() {
        err_line(format_args!("{}: progress {task} {what}", process_name()));
    }
}

/// Marker of the monitor's table lines: the launcher prints what follows it verbatim
/// (without the process prefix), so the table keeps its 80 columns.
pub const TABLE_MARK: &str = "table ";

/// Lines of the monitor's per-node table (one or several, `\n`-separated).
pub fn table(text: &str) {
    let mut err = std::io::stderr().lock();
    for line in text.lines() {
        let _ = writeln!(err, "{}: {TABLE_MARK}{line}", process_name());
    }
}

/// Run a main body: log the error chain once and exit with its status (a
/// [`Failure`]'s, [`ExitStatus::Failure`] otherwise).
pub fn main_with(body: impl FnOnce() -> anyhow::Result<()>) -> ! {
    match body() {
        Ok(()) => std::process::exit(ExitStatus::Ok.code()),
        Err(e) => {
            let code = e
                .downcast_ref::<Failure>()
                .map_or(ExitStatus::Failure, |f| f.status)
                .code();
            log!("error: {e:#}");
            std::process::exit(code)
        }
    }
}

/// Write a file atomically (the library's rule: a temporary sibling, synced, renamed).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    Ok(klguard::report::json::write_atomic(path, bytes)?)
}

/// Longest duration a command-line option takes: a year.
const MAX_SECONDS: f64 = 365.0 * 86400.0;

fn parse_seconds(s: &str, zero_ok: bool) -> Result<Duration, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if v.is_finite() && (v > 0.0 || (zero_ok && v == 0.0)) && v <= MAX_SECONDS {
        Ok(Duration::from_secs_f64(v))
    } else {
        let least = if zero_ok { "0" } else { "more than 0" };
        Err(format!(
            "`{s}` must be a number of seconds from {least} to {MAX_SECONDS:.0} (a year)"
        ))
    }
}

/// Parse a duration given in seconds on the command line.
pub fn seconds(s: &str) -> Result<Duration, String> {
    parse_seconds(s, false)
}

/// Parse a duration in seconds that may be zero.
pub fn seconds_or_zero(s: &str) -> Result<Duration, String> {
    parse_seconds(s, true)
}

/// Parse and validate a run id on the command line.
pub fn run_id(s: &str) -> Result<klguard_ipc::RunId, String> {
    klguard_ipc::RunId::new(s).map_err(|e| e.to_string())
}

/// Parse a run token (16 hex digits) on the command line.
pub fn run_token(s: &str) -> Result<klguard_ipc::RunToken, String> {
    s.parse()
        .map_err(|e: klguard_ipc::ContractError| e.to_string())
}

/// The process name of truth shard `i`, `klguard-truth[i]` (its log prefix and the
/// launcher's name for it). Made once per shard and kept for the process's life.
pub fn shard_process_name(i: u64) -> &'static str {
    Box::leak(format!("klguard-truth[{i}]").into_boxed_str())
}

/// Parse a shard `I/S` on the command line.
pub fn shard_of(s: &str) -> Result<klguard_ipc::shard::ShardOf, String> {
    s.parse().map_err(|e: klguard_ipc::ContractError| e.reason)
}

/// Parse a shard count on the command line (1 to the contract's most).
pub fn shard_count(s: &str) -> Result<u64, String> {
    let n: u64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    klguard_ipc::shard::ShardOf::new(0, n)
        .map(|_| n)
        .map_err(|e| e.reason)
}

/// Parse a particle count on the command line (the scenario's limits).
pub fn particles(s: &str) -> Result<u64, String> {
    let n: u64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    klguard::scenario::check_particles("--particles", n).map_err(|e| e.to_string())?;
    Ok(n)
}

/// Parse a substep count on the command line.
pub fn substeps(s: &str) -> Result<u64, String> {
    let n: u64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    klguard::scenario::check_substeps("--substeps", n).map_err(|e| e.to_string())?;
    Ok(n)
}

/// Parse a worker thread count on the command line.
pub fn threads(s: &str) -> Result<usize, String> {
    let n: u64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    klguard::scenario::check_threads("--threads", n).map_err(|e| e.to_string())?;
    Ok(n as usize)
}

/// Read and validate a scenario, as an error naming the field.
pub fn read_scenario(path: &Path) -> anyhow::Result<klguard::scenario::Scenario> {
    Ok(klguard::scenario::Scenario::from_file(path)?)
}

/// Read and validate a scenario for a run with these particles and substeps (the
/// scenario's when not given), and refuse it when its estimated memory exceeds what
/// the machine has available.
pub fn read_scenario_for_run(
    path: &Path,
    particles: Option<u64>,
    substeps: Option<u64>,
) -> anyhow::Result<klguard::scenario::Scenario> {
    let s = read_scenario(path)?;
    let p = particles.unwrap_or(s.montecarlo.particles as u64);
    let st = substeps.unwrap_or(s.montecarlo.substeps as u64);
    if let Some(avail) = available_memory() {
        s.check_memory(p, st, avail)?;
    }
    Ok(s)
}

/// The memory the machine has available (Linux `MemAvailable`), bytes.
pub fn available_memory() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024.0)
}

/// A plan with the chaser's state at every node (as the contract's arrays), and the
/// robust iterations, if any.
pub struct Planned {
    pub plan: klguard::steering::Plan,
    pub chaser: Vec<[f64; 6]>,
    pub robust: Option<klguard::steering::robust::RobustReport>,
}

/// Plan the run: corrected orbit, FOH, covariance-steering SDP (the KL-robust plan
/// when the scenario has an enabled `[robust]` section), and the chaser's state at
/// each node; then the checks that need the plan (a finite bound, an evaluable
/// keep-out ball: `klguard::preflight`).
pub fn plan(s: &klguard::scenario::Scenario) -> anyhow::Result<Planned> {
    use klguard::steering::sdp::SdpOptions;
    let planned = klguard::steering::planner::plan_scenario(s, &SdpOptions::default()).map_err(
        |e| match e {
            // The solver cannot say which input made the problem unsolvable; the
            // targets are what a user sets and can relax, so name them.
            klguard::error::Error::Solver { .. } => anyhow::Error::new(e).context(format!(
                "the steering targets (steering.target_sigma_pos_km = {}, \
                 steering.target_sigma_vel_km_s = {}, with noise.sigma_km_s32 = {}) \
                 could not be met",
                klguard::scenario::num(s.steering.target_sigma_pos_km),
                klguard::scenario::num(s.steering.target_sigma_vel_km_s),
                klguard::scenario::num(s.noise.sigma_km_s32)
            )),
            // The robust requirement names its node and the smallest reachable bound.
            klguard::error::Error::Scenario { .. } | klguard::error::Error::Robust(_) => e.into(),
            // The orbit correction and the integrations start from these inputs.
            other => anyhow::Error::new(other).context(format!(
                "planning from reference.initial_state = {:?}, reference.period_tu = {} \
                 (steering.nodes = {}) failed",
                s.reference.initial_state,
                klguard::scenario::num(s.reference.period_tu),
                s.steering.nodes
            )),
        },
    )?;
    if let Some(r) = &planned.robust {
        log!(
            "robust plan: {} iteration(s), {}; control energy {:.3} x the Gaussian plan's; \
             robust bound at gamma = {} at most {:e} over {} node(s)",
            r.iterations.len() - 1,
            r.stop.summary(),
            r.energy / r.gaussian_energy,
            r.gamma,
            r.tolerance,
            r.nodes.len()
        );
    }
    let plan = planned.plan;
    let chaser: Vec<[f64; 6]> = plan
        .chaser
        .iter()
        .map(|c| std::array::from_fn(|i| c[i]))
        .collect();
    let positions: Vec<klguard::linalg::Vec3> = chaser
        .iter()
        .map(|c| klguard::linalg::Vec3::new(c[0], c[1], c[2]))
        .collect();
    klguard::preflight::check_plan(&plan, s, &positions)?;
    Ok(Planned {
        plan,
        chaser,
        robust: planned.robust,
    })
}

/// DIR/plan.json (the klguard that made it under the key `klguard`, the plan, and the
/// robust iterations beside it when there are) and DIR/plan.bin (the plan alone).
pub fn write_plan(dir: &Path, planned: &Planned) -> anyhow::Result<()> {
    let file = klguard::steering::planner::PlanFile {
        plan: &planned.plan,
        robust: planned.robust.as_ref(),
    };
    write_atomic(&dir.join("plan.json"), &file.to_json()?)?;
    write_atomic(
        &dir.join(klguard::report::PLAN_BIN),
        &planned.plan.to_bincode(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_are_bounded() {
        assert_eq!(seconds("1.5").unwrap(), Duration::from_millis(1500));
        for bad in ["0", "-1", "nan", "inf", "1e19", "1e30", "x"] {
            assert!(seconds(bad).is_err(), "{bad}");
        }
        assert_eq!(seconds_or_zero("0").unwrap(), Duration::ZERO);
        assert!(seconds_or_zero("1e19").is_err());
    }

    #[test]
    fn atomic_writes_replace_the_file_and_leave_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a/report.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(p.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["report.json"]);
    }
}
