//! Which klguard made an output: the crate's version and, when the build knew it, the
//! git commit it was built from (read by `build.rs` with `git rev-parse HEAD`; a build
//! without git or outside a repository records none). Uncommitted changes are not
//! recorded. report.json and plan.json carry a [`BuildInfo`] under the key `klguard`,
//! and every binary's `--version` prints [`VERSION_TEXT`].

use serde::{Deserialize, Serialize};

/// The crate's version (Cargo.toml).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// The git commit the library was built from (40 hex digits), when the build knew it.
pub const GIT_COMMIT: Option<&str> = option_env!("KLGUARD_GIT_COMMIT");

/// `0.1.0 (git commit <hash>)`, or the bare version when the commit is unknown.
pub const VERSION_TEXT: &str = env!("KLGUARD_VERSION_TEXT");

/// The version and commit an output was made by.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct BuildInfo {
    /// The crate's version.
    pub version: String,
    /// The git commit, `None` when the build did not know it.
    pub commit: Option<String>,
}

impl BuildInfo {
    /// The build this code belongs to.
    ///
    /// ```
    /// let b = klguard::BuildInfo::current();
    /// assert_eq!(b.version, env!("CARGO_PKG_VERSION"));
    /// assert!(klguard::VERSION_TEXT.starts_with(&b.version));
    /// ```
    pub fn current() -> Self {
        BuildInfo {
            version: VERSION.to_string(),
            commit: GIT_COMMIT.map(str::to_string),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_version_text_names_the_version_and_the_commit_it_knows() {
        let b = BuildInfo::current();
        assert_eq!(b.version, VERSION);
        match &b.commit {
            Some(c) => {
                assert_eq!(c.len(), 40, "{c}");
                assert!(c.bytes().all(|x| x.is_ascii_hexdigit()), "{c}");
                assert_eq!(VERSION_TEXT, format!("{VERSION} (git commit {c})"));
            }
            None => assert_eq!(VERSION_TEXT, VERSION),
        }
        // Where git can say which commit this is, it is the one recorded (cargo
        // rebuilds when HEAD moves).
        let head = std::process::Command::new("git")
            .args(["rev-parse", "HEAD"])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output();
        if let Ok(out) = head {
            if out.status.success() {
                let head = String::from_utf8_lossy(&out.stdout).trim().to_string();
                assert_eq!(b.commit.as_deref(), Some(head.as_str()));
            }
        }
    }
}
