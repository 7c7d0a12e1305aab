//! Runs over several hosts, as the launcher starts them: the relays (klguard-relay,
//! the only program that speaks zenoh), and for the loopback mode a second iceoryx2
//! world on this machine (another file prefix and root path, as on another host),
//! joined to this one only through zenoh on 127.0.0.1.

use std::path::PathBuf;

use anyhow::{Context, Result};

/// A second iceoryx2 world: a config file with its own `[global] prefix` and
/// `root-path`, which its processes are pointed at by `KLGUARD_ICEORYX2_CONFIG`.
/// Dropping it removes its directory and the shared-memory files of its prefix.
pub struct Domain {
    dir: tempfile::TempDir,
    prefix: String,
}

impl Domain {
    pub fn new() -> Result<Self> {
        let dir = tempfile::Builder::new()
            .prefix("klguard-domain-")
            .tempdir()
            .context("create a directory for the second iceoryx2 domain")?;
        let prefix = format!("kgd{}_", std::process::id());
        let root = dir.path().join("iceoryx2");
        let text = format!(
            "[global]\nroot-path = \"{}/\"\nprefix = \"{prefix}\"\n",
            root.display()
        );
        std::fs::write(dir.path().join("iceoryx2.toml"), text)
            .context("write the second domain's iceoryx2 config")?;
        Ok(Domain { dir, prefix })
    }

    /// The environment that puts a process in this domain.
    pub fn env(&self) -> (String, String) {
        let path: PathBuf = self.dir.path().join("iceoryx2.toml");
        (
            klguard_ipc::ICEORYX2_CONFIG_ENV.to_string(),
            path.display().to_string(),
        )
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        // Only this domain's own files (its prefix is this launcher's).
        if let Ok(rd) = std::fs::read_dir("/dev/shm") {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

/// A TCP port on 127.0.0.1 free at the time of asking (for the loopback relay).
pub fn free_loopback_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("find a free port on 127.0.0.1")?;
    Ok(l.local_addr()?.port())
}
