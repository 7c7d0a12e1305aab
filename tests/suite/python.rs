//! The Python interpreter for the tests that run the Python peer of the IPC contract
//! (`examples/python_truth/`): one that imports `iceoryx2` 0.10 (the version of the
//! Rust side, whose shared-memory layouts it must match) and `numpy`.
//!
//! Looked for in this order: `KLGUARD_PYTHON` if set (it must have both; no fallback,
//! so a wrong setting is reported, not bypassed); `python3` if it has both; otherwise a
//! venv the suite makes once under the target directory (`target/tmp/klguard-py`, the
//! packages of [`PACKAGES`]) and reuses afterwards. Several test binaries or threads
//! asking at once make it once: the first takes a lock file, the others wait for it.
//! Making it needs the package index (PyPI) once; without it the tests fail naming
//! what to do.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::harness;

/// What the suite's venv holds.
pub const PACKAGES: [&str; 2] = ["iceoryx2==0.10.0", "numpy"];

/// `examples/python_truth/` of the repository.
pub fn example_dir() -> PathBuf {
    crate::support::repo().join("examples/python_truth")
}

/// The interpreter the tests use; panics saying why there is none. The calling test
/// then holds the suite's one-at-a-time lock to its end: its Python processes (and
/// the making of the venv) do not compete with a timed test for the cores.
pub fn require() -> String {
    harness::serial_for_this_test();
    static FOUND: OnceLock<Result<String, String>> = OnceLock::new();
    FOUND
        .get_or_init(find)
        .clone()
        .unwrap_or_else(|e| panic!("{e}"))
}

fn find() -> Result<String, String> {
    if let Ok(py) = std::env::var("KLGUARD_PYTHON") {
        return probe(&py)
            .map(|()| py)
            .map_err(|e| format!("KLGUARD_PYTHON: {e}"));
    }
    if probe("python3").is_ok() {
        return Ok("python3".into());
    }
    venv(&Path::new(env!("CARGO_TARGET_TMPDIR")).join("klguard-py"))
}

/// Ok if `py` runs and imports iceoryx2 0.10.x and numpy; else what is wrong.
fn probe(py: &str) -> Result<(), String> {
    let script = r#"
import importlib, importlib.metadata
missing = []
for name in ("iceoryx2", "numpy"):
    try:
        importlib.import_module(name)
    except Exception as e:
        missing.append(f"{name} ({type(e).__name__}: {e})")
if missing:
    print("MISSING " + "; ".join(missing))
else:
    print("VERSION " + importlib.metadata.version("iceoryx2"))
"#;
    let out = Command::new(py)
        .arg("-c")
        .arg(script)
        .output()
        .map_err(|e| format!("cannot run the Python interpreter `{py}` ({e})"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("").trim();
    if let Some(m) = line.strip_prefix("MISSING ") {
        return Err(format!(
            "the Python interpreter `{py}` lacks a required package: {m}; install them with \
             `{py} -m pip install {}`",
            PACKAGES.join(" ")
        ));
    }
    let Some(version) = line.strip_prefix("VERSION ") else {
        return Err(format!(
            "probing `{py}` failed ({}): {text}{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        ));
    };
    if !version.starts_with("0.10.") {
        return Err(format!(
            "`{py}` has iceoryx2 {version}, but the Rust side uses 0.10 (shared-memory \
             layouts differ between versions): `{py} -m pip install iceoryx2==0.10.0`"
        ));
    }
    Ok(())
}

/// The venv at `dir`, made now unless a complete one is there; its interpreter.
fn venv(dir: &Path) -> Result<String, String> {
    let py = dir.join("bin/python");
    let pys = py.display().to_string();
    // Written last, naming what was installed: a venv cut short (or of other packages)
    // is made again.
    let ready = dir.join("klguard-ready");
    let want = PACKAGES.join(" ");
    std::fs::create_dir_all(dir.parent().unwrap()).map_err(|e| e.to_string())?;
    let lock_path = dir.with_extension("lock");
    let lock = std::fs::File::create(&lock_path)
        .map_err(|e| format!("create {}: {e}", lock_path.display()))?;
    // Held until this function returns (the file's lock goes with the handle).
    lock.lock()
        .map_err(|e| format!("lock {}: {e}", lock_path.display()))?;
    if std::fs::read_to_string(&ready).is_ok_and(|s| s == want) && probe(&pys).is_ok() {
        return Ok(pys);
    }
    let _ = std::fs::remove_dir_all(dir);
    // Straight to stderr, past the test harness's capture: the wait is worth a line.
    let _ = writeln!(
        std::io::stderr(),
        "making the tests' Python venv {} ({want}), once",
        dir.display()
    );
    let made = Command::new("python3")
        .args(["-m", "venv"])
        .arg(dir)
        .output()
        .map_err(|e| {
            format!(
                "no Python interpreter with iceoryx2 0.10 and numpy was found, and \
                 `python3 -m venv` cannot run ({e}): install python3 and python3-venv, or \
                 set KLGUARD_PYTHON to an interpreter with `{want}`"
            )
        })?;
    if !made.status.success() {
        return Err(format!(
            "`python3 -m venv {}` failed ({}): {}; on Debian install python3-venv, or set \
             KLGUARD_PYTHON to an interpreter with `{want}`",
            dir.display(),
            made.status,
            String::from_utf8_lossy(&made.stderr).trim()
        ));
    }
    // Bounded retries: an unreachable index fails in about a minute, not after pip's
    // default 5 retries of 15 s per request.
    let pip = Command::new(&py)
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
            "--no-input",
            "--timeout",
            "20",
            "--retries",
            "2",
        ])
        .args(PACKAGES)
        .output()
        .map_err(|e| format!("cannot run {pys} -m pip: {e}"))?;
    if !pip.status.success() {
        let err = String::from_utf8_lossy(&pip.stderr);
        let tail: Vec<&str> = err.lines().rev().take(6).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        return Err(format!(
            "installing `{want}` into the tests' venv {} failed ({}): is the package index \
             (PyPI) reachable? The venv is made once, then reused; or set KLGUARD_PYTHON to \
             an interpreter that has these packages. pip said:\n{}",
            dir.display(),
            pip.status,
            tail.join("\n")
        ));
    }
    probe(&pys)?;
    std::fs::write(&ready, &want).map_err(|e| format!("write {}: {e}", ready.display()))?;
    Ok(pys)
}
