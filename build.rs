//! Links the system OpenBLAS (BLAS + LAPACK) that clarabel's PSD cones call, after
//! checking that it is installed, so that a missing package is a sentence and not a
//! linker error; and records the git commit being built (`KLGUARD_GIT_COMMIT`, read
//! by `klguard::build_info`) when git and a repository are there: without them the
//! build goes on and the commit is unknown.

use std::path::Path;
use std::process::Command;

/// Asks the C compiler where it would find `lib`; it echoes the bare name when it
/// finds nothing.
fn found(lib: &str) -> bool {
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".to_string());
    match Command::new(cc)
        .arg(format!("-print-file-name={lib}"))
        .output()
    {
        Ok(out) => {
            let p = String::from_utf8_lossy(&out.stdout).trim().to_string();
            Path::new(&p).is_absolute() && Path::new(&p).exists()
        }
        // No compiler to ask: let the linker speak.
        Err(_) => true,
    }
}

/// `git <args>` in the package's directory, its trimmed output when it succeeds.
fn git(args: &[&str]) -> Option<String> {
    let dir = std::env::var_os("CARGO_MANIFEST_DIR")?;
    let out = Command::new("git")
        .args(args)
        .current_dir(dir)
        .output()
        .ok()?;
    let text = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (out.status.success() && !text.is_empty()).then_some(text)
}

/// The commit HEAD names, and a rebuild whenever HEAD moves (the files that say where
/// it points; only existing ones, since a missing path would rerun this every build).
fn git_commit() {
    let version = std::env::var("CARGO_PKG_VERSION").unwrap_or_default();
    let Some(commit) = git(&["rev-parse", "HEAD"]) else {
        println!("cargo:rustc-env=KLGUARD_VERSION_TEXT={version}");
        return;
    };
    let mut watched = vec![git(&["rev-parse", "--git-path", "HEAD"])];
    if let Some(branch) = git(&["rev-parse", "--symbolic-full-name", "HEAD"]) {
        watched.push(git(&["rev-parse", "--git-path", &branch]));
    }
    watched.push(git(&["rev-parse", "--git-path", "packed-refs"]));
    let dir = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default();
    for path in watched.into_iter().flatten() {
        let full = Path::new(&dir).join(&path);
        if full.exists() {
            println!("cargo:rerun-if-changed={}", full.display());
        }
    }
    println!("cargo:rustc-env=KLGUARD_GIT_COMMIT={commit}");
    println!("cargo:rustc-env=KLGUARD_VERSION_TEXT={version} (git commit {commit})");
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=CC");
    git_commit();
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() != Ok("linux") {
        return;
    }
    let mut missing = Vec::new();
    if !found("libopenblas.so") {
        missing.push("libopenblas.so (Debian/Ubuntu package: libopenblas-dev)");
    }
    if !missing.is_empty() {
        panic!(
            "\n\nklguard links the system BLAS/LAPACK for clarabel's semidefinite cones, and \
             these libraries are missing:\n  - {}\nInstall them with:\n  \
             sudo apt-get install -y libopenblas-dev fonts-dejavu-core\n\n",
            missing.join("\n  - ")
        );
    }
    // clarabel's blas-sys / lapack-sys declare the Fortran symbols; OpenBLAS has both.
    println!("cargo:rustc-link-lib=dylib=openblas");
}
