//! Exit statuses of every klguard process, and the launcher's rules for a run whose
//! children failed: when to stop the others, which failure is the likely cause, and
//! the status the launcher exits with.

use core::fmt;
use core::time::Duration;

use crate::error::IpcError;
use crate::services::Role;

/// The exit statuses (ipc/README.md section 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ExitStatus {
    /// Success.
    Ok = 0,
    /// Bad input, solver failure, I/O or IPC error.
    Failure = 1,
    /// Command-line usage error.
    Usage = 2,
    /// A peer process died; partial output was written where possible.
    PeerDied = 3,
    /// A wait timed out; partial output was written where possible.
    Timeout = 4,
    /// The statistics stream ended with nodes missing (partial report).
    Incomplete = 5,
    /// The run id is in use by another run (nothing was started or opened).
    InUse = 6,
}

impl ExitStatus {
    pub fn code(self) -> i32 {
        self as i32
    }

    /// A failure of the process itself (as opposed to a consequence of a peer's).
    pub fn is_cause(self) -> bool {
        matches!(
            self,
            ExitStatus::Failure | ExitStatus::Usage | ExitStatus::InUse
        )
    }

    pub fn from_code(code: i32) -> Option<ExitStatus> {
        [
            ExitStatus::Ok,
            ExitStatus::Failure,
            ExitStatus::Usage,
            ExitStatus::PeerDied,
            ExitStatus::Timeout,
            ExitStatus::Incomplete,
            ExitStatus::InUse,
        ]
        .into_iter()
        .find(|s| s.code() == code)
    }
}

/// A failure that carries its exit status.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    pub status: ExitStatus,
    pub message: String,
}

impl Failure {
    pub fn new(status: ExitStatus, message: impl Into<String>) -> Self {
        Failure {
            status,
            message: message.into(),
        }
    }
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Failure {}

impl From<IpcError> for Failure {
    fn from(e: IpcError) -> Self {
        Failure::new(ExitStatus::Failure, e.to_string())
    }
}

impl From<crate::claim::ClaimError> for Failure {
    fn from(e: crate::claim::ClaimError) -> Self {
        let status = match e {
            crate::claim::ClaimError::InUse { .. } => ExitStatus::InUse,
            crate::claim::ClaimError::Ipc(_) => ExitStatus::Failure,
        };
        Failure::new(status, e.to_string())
    }
}

/// How a child process ended, as its parent saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// It exited with this status.
    Code(i32),
    /// A signal ended it.
    Signal(i32),
}

impl Outcome {
    pub fn success(self) -> bool {
        self == Outcome::Code(0)
    }

    /// A likely cause of the run's failure: a signal (not sent by the launcher) or a
    /// status of the process's own failure (1, 2, 6). A 3, 4 or 5 is a consequence of
    /// another process's failure.
    pub fn is_cause(self, killed_by_launcher: bool) -> bool {
        match self {
            Outcome::Signal(_) => !killed_by_launcher,
            Outcome::Code(c) => ExitStatus::from_code(c).is_none_or(|s| s.is_cause()),
        }
    }
}

impl fmt::Display for Outcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Outcome::Code(c) => write!(f, "exit status {c}"),
            Outcome::Signal(s) => write!(f, "killed by signal {s}"),
        }
    }
}

/// How long the launcher leaves the other children after one failed before it stops
/// them. Without guidance (no plan) or the monitor (no report) the others have
/// nothing left to do when that one failed by itself, and a run whose id is in use
/// (status 6, any role) must not go on; after a failed truth simulator or a
/// consequence (3 to 5) the monitor may still be writing its partial report, and the
/// process that caused it must have the time to exit and be named.
pub fn grace_after_failure(role: Role, outcome: Outcome) -> Duration {
    const GRACE: Duration = Duration::from_secs(5);
    let in_use = outcome == Outcome::Code(ExitStatus::InUse.code());
    // A lost truth process or relay leaves the monitor a partial report to write.
    let feeds_the_monitor = matches!(role, Role::Truth | Role::Relay);
    if in_use || (!feeds_the_monitor && outcome.is_cause(false)) {
        Duration::ZERO
    } else {
        GRACE
    }
}

/// One child of the launcher at the end of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct ChildEnd {
    pub name: String,
    pub outcome: Option<Outcome>,
    /// The launcher stopped it (after another's failure or at its timeout).
    pub killed_by_launcher: bool,
}

impl ChildEnd {
    /// 0: killed by a signal of its own; 1: its own failure; 2: a consequence.
    fn rank(&self) -> u8 {
        match self.outcome {
            Some(Outcome::Signal(_)) if !self.killed_by_launcher => 0,
            Some(o) if o.is_cause(self.killed_by_launcher) => 1,
            _ => 2,
        }
    }

    fn describe(&self) -> String {
        let s = self
            .outcome
            .map_or_else(|| "no status".to_string(), |o| o.to_string());
        if self.killed_by_launcher {
            format!("{} ({s}, killed by the launcher)", self.name)
        } else {
            format!("{} ({s})", self.name)
        }
    }
}

/// The launcher's verdict on a run: None when every child succeeded, else the status
/// to exit with and the failed children, likely causes first (killed by a signal,
/// then failures of their own, then the consequences), each as
/// `name (exit status N)`. The status is the first one's, or [`ExitStatus::PeerDied`]
/// when a signal killed it.
pub fn root_cause(children: &[ChildEnd]) -> Option<(i32, Vec<String>)> {
    let mut failed: Vec<&ChildEnd> = children
        .iter()
        .filter(|c| !c.outcome.is_some_and(Outcome::success))
        .collect();
    if failed.is_empty() {
        return None;
    }
    failed.sort_by_key(|c| c.rank());
    let code = match failed[0].outcome {
        Some(Outcome::Code(c)) if failed[0].rank() > 0 => c,
        Some(Outcome::Signal(_)) if failed[0].rank() > 0 => ExitStatus::Failure.code(),
        None => ExitStatus::Failure.code(),
        _ => ExitStatus::PeerDied.code(),
    };
    Some((code, failed.iter().map(|c| c.describe()).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn child(name: &str, outcome: Option<Outcome>, killed: bool) -> ChildEnd {
        ChildEnd {
            name: name.into(),
            outcome,
            killed_by_launcher: killed,
        }
    }

    #[test]
    fn codes_round_trip_and_causes_are_1_2_6() {
        for c in 0..=6 {
            assert_eq!(ExitStatus::from_code(c).unwrap().code(), c);
        }
        assert_eq!(ExitStatus::from_code(7), None);
        let causes: Vec<i32> = (0..=6)
            .filter(|&c| ExitStatus::from_code(c).unwrap().is_cause())
            .collect();
        assert_eq!(causes, [1, 2, 6]);
        assert!(Outcome::Signal(9).is_cause(false));
        assert!(!Outcome::Signal(9).is_cause(true));
        assert!(
            Outcome::Code(101).is_cause(false),
            "a panic's status is a cause"
        );
        assert!(!Outcome::Code(3).is_cause(false));
    }

    #[test]
    fn the_others_are_stopped_at_once_only_after_guidance_or_monitor_failed_by_itself() {
        let zero = Duration::ZERO;
        assert_eq!(grace_after_failure(Role::Guidance, Outcome::Code(1)), zero);
        assert_eq!(grace_after_failure(Role::Monitor, Outcome::Signal(9)), zero);
        assert_eq!(grace_after_failure(Role::Monitor, Outcome::Code(6)), zero);
        assert_eq!(grace_after_failure(Role::Truth, Outcome::Code(6)), zero);
        assert!(grace_after_failure(Role::Truth, Outcome::Signal(9)) > zero);
        assert!(grace_after_failure(Role::Truth, Outcome::Code(1)) > zero);
        assert!(grace_after_failure(Role::Relay, Outcome::Signal(9)) > zero);
        assert!(grace_after_failure(Role::Monitor, Outcome::Code(3)) > zero);
        assert!(grace_after_failure(Role::Guidance, Outcome::Code(4)) > zero);
    }

    #[test]
    fn the_likely_cause_is_named_first_with_its_status() {
        // A killed truth: the monitor's 3 and guidance's 3 are consequences.
        let run = [
            child("klguard-monitor", Some(Outcome::Code(3)), false),
            child("klguard-guidance", Some(Outcome::Code(0)), false),
            child("klguard-truth", Some(Outcome::Signal(9)), false),
        ];
        let (code, named) = root_cause(&run).unwrap();
        assert_eq!(code, 3);
        assert_eq!(
            named,
            [
                "klguard-truth (killed by signal 9)",
                "klguard-monitor (exit status 3)"
            ]
        );
        // Guidance failed by itself; the others were stopped by the launcher.
        let run = [
            child("klguard-monitor", Some(Outcome::Signal(9)), true),
            child("klguard-guidance", Some(Outcome::Code(1)), false),
            child("klguard-truth", Some(Outcome::Code(3)), false),
        ];
        let (code, named) = root_cause(&run).unwrap();
        assert_eq!(code, 1);
        assert_eq!(named[0], "klguard-guidance (exit status 1)");
        assert_eq!(
            named[1],
            "klguard-monitor (killed by signal 9, killed by the launcher)"
        );
        // The run id in use: 6 outranks the consequences.
        let run = [
            child("klguard-monitor", Some(Outcome::Code(4)), false),
            child("klguard-truth", Some(Outcome::Code(6)), false),
        ];
        assert_eq!(root_cause(&run).unwrap().0, 6);
        // All killed by the launcher (its timeout): a failure, not a peer death.
        let run = [child("klguard-truth", Some(Outcome::Signal(9)), true)];
        assert_eq!(root_cause(&run).unwrap().0, 1);
        let ok = [child("klguard-truth", Some(Outcome::Code(0)), false)];
        assert_eq!(root_cause(&ok), None);
    }
}
