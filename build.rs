//! Links the system OpenBLAS (BLAS + LAPACK) that clarabel's PSD cones call, after
//! checking that it is installed, so that a missing package is a sentence and not a
//! linker error.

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

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=CC");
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
