//! Finding the Python interpreter for the tests that run the Python peer of the IPC
//! contract (`examples/python_truth/`): `KLGUARD_PYTHON`, default `python3`, which
//! must import `iceoryx2` 0.10 (the version of the Rust side) and `numpy`.

use std::path::PathBuf;
use std::process::Command;

/// The interpreter the tests use.
pub fn interpreter() -> String {
    std::env::var("KLGUARD_PYTHON").unwrap_or_else(|_| "python3".to_string())
}

/// `examples/python_truth/` of this crate.
pub fn example_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../examples/python_truth")
}

/// Panic with a message naming what is missing unless the interpreter imports
/// `iceoryx2` 0.10.x and `numpy`.
pub fn require() -> String {
    let py = interpreter();
    let probe = r#"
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
    let out = Command::new(&py)
        .arg("-c")
        .arg(probe)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run the Python interpreter `{py}` ({e}); set KLGUARD_PYTHON to a python3 \
             with `pip install iceoryx2==0.10.0 numpy`"
            )
        });
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("").trim();
    if let Some(m) = line.strip_prefix("MISSING ") {
        panic!(
            "the Python interpreter `{py}` lacks a required package: {m}; install it with \
             `{py} -m pip install iceoryx2==0.10.0 numpy` or point KLGUARD_PYTHON at one that has it"
        );
    }
    let version = line.strip_prefix("VERSION ").unwrap_or_else(|| {
        panic!(
            "probing `{py}` failed (status {:?}): {}{}",
            out.status,
            text,
            String::from_utf8_lossy(&out.stderr)
        )
    });
    assert!(
        version.starts_with("0.10."),
        "`{py}` has iceoryx2 {version}, but the Rust side uses 0.10 (shared-memory layouts \
         differ between versions): `{py} -m pip install iceoryx2==0.10.0`"
    );
    py
}
