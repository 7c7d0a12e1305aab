//! What the four klguard binaries share, compiled once: the log prefix, the lines a
//! child writes for the launcher's live view, the way a main body ends (its exit
//! status), and the planning call's log line. The rules of the contract (and the
//! command-line value parsers, `klguard_ipc::args`) live in `klguard_ipc`, the
//! mathematics and the run's checks (`klguard::preflight`) in `klguard`.

use std::io::Write;
use std::sync::OnceLock;

use klguard_ipc::{progress, ExitStatus, Failure};

pub mod live;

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

/// [`init`] for a process of a run (guidance, truth, monitor): freed buffers stay in
/// the process ([`klguard_ipc::keep_freed_memory`]); a stop signal ends its
/// waits with the signal's status, and ends it by force if it has not ended
/// [`klguard_ipc::launch::CHILD_BACKSTOP`] later (`klguard_ipc::stop`).
pub fn init_run_process(name: &'static str) {
    klguard_ipc::keep_freed_memory();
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

/// Whether this process reports progress to a launcher
/// (`klguard_ipc::progress::PROGRESS_ENV`).
pub fn progress_wanted() -> bool {
    static WANTED: OnceLock<bool> = OnceLock::new();
    *WANTED.get_or_init(|| std::env::var_os(progress::PROGRESS_ENV).is_some_and(|v| v == "1"))
}

/// One progress line for the launcher (`klguard_ipc::progress::progress_line`), where
/// `what` is `start`, `end` or `<done>/<total>`. Nothing unless the launcher asked.
pub fn progress(task: &str, what: std::fmt::Arguments<'_>) {
    if progress_wanted() {
        err_line(format_args!(
            "{}",
            progress::progress_line(process_name(), task, what)
        ));
    }
}

/// Lines of the monitor's per-node table (one or several, `\n`-separated), marked for
/// the launcher to print verbatim.
pub fn table(text: &str) {
    let mut err = std::io::stderr().lock();
    for line in text.lines() {
        let _ = writeln!(err, "{}", progress::table_line(process_name(), line));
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

/// Plan a run (`klguard::preflight::plan_run`) and log the robust iterations, if any.
pub fn plan(
    s: &klguard::scenario::Scenario,
) -> anyhow::Result<klguard::steering::planner::Planned> {
    let (planned, comparison) = plan_deferred(s)?;
    Ok(planned.joined(comparison))
}

/// [`plan`] without waiting for the SDP's comparison solve
/// (`klguard::preflight::plan_run_deferred`).
pub fn plan_deferred(
    s: &klguard::scenario::Scenario,
) -> anyhow::Result<(
    klguard::steering::planner::Planned,
    Option<klguard::steering::sdp::Comparison>,
)> {
    let (planned, comparison) = klguard::preflight::plan_run_deferred(s)?;
    if let Some(r) = &planned.robust {
        log!("robust plan: {}", r.summary());
    }
    Ok((planned, comparison))
}
