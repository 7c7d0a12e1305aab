//! Shared plumbing of the klguard binaries: logging, exit codes, file output,
//! conversions between the library's types and the IPC contract, and waiting for the
//! plan. No mathematics here: [`science`] is the only door to the library's numerics.
#![allow(dead_code)]

pub mod convert;
pub mod plan_wait;
pub mod science;

use std::io::Write;
use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

static PROCESS: OnceLock<&'static str> = OnceLock::new();

/// Set the process name used as the log prefix (once, at start) and quiet iceoryx2.
pub fn init(name: &'static str) {
    let _ = PROCESS.set(name);
    klguard_ipc::init_iceoryx_logging();
}

pub fn process_name() -> &'static str {
    PROCESS.get().copied().unwrap_or("klguard")
}

/// One plain line to stderr, prefixed by the process name.
#[macro_export]
macro_rules! log {
    ($($arg:tt)*) => {
        eprintln!("{}: {}", $crate::common::process_name(), format_args!($($arg)*))
    };
}

/// Set to `1` by the launcher on its children: emit `progress ...` lines for it.
pub const PROGRESS_ENV: &str = "KLGUARD_PROGRESS";

/// Whether this process reports progress to a launcher (see the launcher's docs).
pub fn progress_wanted() -> bool {
    static WANTED: OnceLock<bool> = OnceLock::new();
    *WANTED.get_or_init(|| std::env::var_os(PROGRESS_ENV).is_some_and(|v| v == "1"))
}

/// One progress line for the launcher: `<process>: progress <task> <what>`, where
/// `what` is `start`, `end` or `<done>/<total>`. Nothing unless the launcher asked.
pub fn progress(task: &str, what: std::fmt::Arguments<'_>) {
    if progress_wanted() {
        eprintln!("{}: progress {task} {what}", process_name());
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

/// Exit statuses shared by the binaries (documented in ipc/README.md).
pub mod exit {
    /// Success.
    pub const OK: i32 = 0;
    /// Bad input, solver failure, I/O or IPC error.
    pub const FAILURE: i32 = 1;
    /// Command-line usage error (clap).
    pub const USAGE: i32 = 2;
    /// A peer process died; partial output was written where possible.
    pub const PEER_DIED: i32 = 3;
    /// A wait timed out; partial output was written where possible.
    pub const TIMEOUT: i32 = 4;
    /// The statistics stream ended with nodes missing.
    pub const INCOMPLETE: i32 = 5;
}

/// A failure that carries its exit status.
#[derive(Debug)]
pub struct Failure {
    pub code: i32,
    pub message: String,
}

impl Failure {
    pub fn new(code: i32, message: impl Into<String>) -> Self {
        Failure {
            code,
            message: message.into(),
        }
    }
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Failure {}

/// Run a main body: log the error chain once and exit with its status.
pub fn main_with(body: impl FnOnce() -> anyhow::Result<()>) -> ! {
    match body() {
        Ok(()) => std::process::exit(exit::OK),
        Err(e) => {
            let code = e
                .downcast_ref::<Failure>()
                .map(|f| f.code)
                .unwrap_or(exit::FAILURE);
            log!("error: {e:#}");
            std::process::exit(code)
        }
    }
}

/// Run `body`; if it fails, tell the run (this role's FAILED event) before returning
/// the error, so that peers waiting on this process stop at once.
pub fn announce_failure(
    events: &klguard_ipc::Events,
    role: klguard_ipc::Role,
    body: impl FnOnce() -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let r = body();
    if r.is_err() {
        if let Some(id) = klguard_ipc::services::event::failed(role) {
            let _ = events.notify(id);
        }
    }
    r
}

/// Write a file atomically (temporary file in the same directory, then rename), so a
/// crash never leaves a half-written output.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    use anyhow::Context as _;
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("create directory {}", dir.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("out"),
        std::process::id()
    ));
    {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("create {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("write {}", tmp.display()))?;
        f.sync_all().ok();
    }
    std::fs::rename(&tmp, path).with_context(|| format!("rename into {}", path.display()))?;
    Ok(())
}

/// Parse a duration given in seconds on the command line.
pub fn seconds(s: &str) -> Result<Duration, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if v.is_finite() && v > 0.0 {
        Ok(Duration::from_secs_f64(v))
    } else {
        Err(format!("`{s}` must be a positive number of seconds"))
    }
}

/// Parse a duration in seconds that may be zero.
pub fn seconds_or_zero(s: &str) -> Result<Duration, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if v.is_finite() && v >= 0.0 {
        Ok(Duration::from_secs_f64(v))
    } else {
        Err(format!("`{s}` must be a number of seconds >= 0"))
    }
}

/// Parse and validate a run id on the command line.
pub fn run_id(s: &str) -> Result<klguard_ipc::RunId, String> {
    klguard_ipc::RunId::new(s).map_err(|e| e.to_string())
}

/// Read and validate a scenario, as an error naming the field.
pub fn read_scenario(path: &Path) -> anyhow::Result<klguard::scenario::Scenario> {
    Ok(klguard::scenario::Scenario::from_file(path)?)
}

/// Node indices as compact ranges: [0, 1, 2, 5, 7, 8] -> "0-2, 5, 7-8".
pub fn ranges(ks: &[usize]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < ks.len() {
        let mut j = i;
        while j + 1 < ks.len() && ks[j + 1] == ks[j] + 1 {
            j += 1;
        }
        out.push(if i == j {
            ks[i].to_string()
        } else {
            format!("{}-{}", ks[i], ks[j])
        });
        i = j + 1;
    }
    if out.is_empty() {
        "none".into()
    } else {
        out.join(", ")
    }
}
