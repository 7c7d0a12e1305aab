//! Exit statuses of every klguard process, and the launcher's rules for a run whose
//! children failed: when to stop the others ([`stop_others`]), which failure is the
//! likely cause ([`root_cause`]), and the status the launcher exits with
//! ([`run_result`]: it agrees with the monitor's report).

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
    /// Stopped by SIGHUP (128 + 1); partial output was written where possible.
    HungUp = 129,
    /// Stopped by SIGINT, Ctrl-C (128 + 2); partial output was written where possible.
    Interrupted = 130,
    /// Stopped by SIGTERM (128 + 15); partial output was written where possible.
    Terminated = 143,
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
            ExitStatus::HungUp,
            ExitStatus::Interrupted,
            ExitStatus::Terminated,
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
    pub fn is_cause(self, stopped_by_launcher: bool) -> bool {
        match self {
            Outcome::Signal(_) => !stopped_by_launcher,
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

/// What the launcher knows of its run besides how its children ended: from the run's
/// own token-bearing messages, which it subscribes to before it starts anybody.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunFacts {
    /// A plan of this launch was published (truth and monitor can do without guidance).
    pub plan_published: bool,
    /// The monitor's RUN_OVER message: its report is written.
    pub run_over: Option<RunOver>,
}

/// What the monitor's RUN_OVER message said.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunOver {
    /// Every node evaluated and the monitor about to exit 0: report.json says
    /// `complete: true`.
    pub complete: bool,
    /// The status the monitor is about to exit with.
    pub status: i32,
}

impl RunFacts {
    /// The monitor announced a complete report.
    pub fn report_complete(&self) -> bool {
        self.run_over.is_some_and(|o| o.complete && o.status == 0)
    }
}

/// When the launcher stops the other children after one failed. Stopping is SIGTERM
/// first, which they end by (dropping their iceoryx2 resources on the way: a process
/// killed while it creates a service would leave it half-created), and SIGKILL only
/// for whoever is still there [`crate::launch::STOP_GRACE`] later.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopOthers {
    /// At once: there is nothing left for them to do.
    Now,
    /// After this grace: they decide by themselves (their peer watches) within it.
    After(Duration),
    /// Not at all: the run goes on without the one that failed (its timeout stays).
    Never,
}

/// How long the others may take to end by themselves after a failure
/// ([`StopOthers::After`]).
pub const GRACE: Duration = Duration::from_secs(5);

/// The launcher's rule after a child of `role` ended with `outcome`:
///
/// - the run id in use (status 6, any role): at once, the run must not go on;
/// - guidance, once its plan is published: never (truth and monitor hold the plan and
///   complete the run without it);
/// - guidance failed by itself before publishing: at once (no plan, nothing to do);
/// - otherwise (the truth simulator, the monitor, a consequence 3 to 5, a report
///   already announced): after [`GRACE`]. The monitor writes its partial report when
///   a producer is lost; guidance and truth notice a lost monitor within a liveness
///   period and exit with a message of their own, and the process that caused it has
///   the time to exit and be named.
pub fn stop_others(role: Role, outcome: Outcome, facts: &RunFacts) -> StopOthers {
    if outcome == Outcome::Code(ExitStatus::InUse.code()) {
        StopOthers::Now
    } else if role == Role::Guidance && facts.plan_published && facts.run_over.is_none() {
        StopOthers::Never
    } else if role == Role::Guidance && outcome.is_cause(false) && facts.run_over.is_none() {
        StopOthers::Now
    } else {
        StopOthers::After(GRACE)
    }
}

/// One child of the launcher at the end of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct ChildEnd {
    pub name: String,
    pub outcome: Option<Outcome>,
    /// The launcher stopped it by its own decision (after another's failure or at its
    /// timeout: SIGTERM, and SIGKILL if it was still there after the grace), or killed
    /// it after a forwarded stop signal it did not end by.
    pub stopped_by_launcher: bool,
}

impl ChildEnd {
    /// 0: killed by a signal of its own; 1: its own failure; 2: a consequence.
    fn rank(&self) -> u8 {
        match self.outcome {
            Some(Outcome::Signal(_)) if !self.stopped_by_launcher => 0,
            Some(o) if o.is_cause(self.stopped_by_launcher) => 1,
            _ => 2,
        }
    }

    fn describe(&self) -> String {
        let s = self
            .outcome
            .map_or_else(|| "no status".to_string(), |o| o.to_string());
        if self.stopped_by_launcher {
            format!("{} ({s}, stopped by the launcher)", self.name)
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

/// The launcher's verdict on a whole run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunResult {
    /// The status to exit with.
    pub code: i32,
    /// The failed children, likely causes first (see [`root_cause`]): why the run
    /// failed, or, when `code` is 0, what failed after the report was complete.
    pub named: Vec<String>,
}

/// The run's result: the monitor's complete report is the run's success whatever
/// ended afterwards (a truth simulator killed while it lingered, guidance killed after
/// its plan went out), so the status agrees with report.json; a stop signal gives its
/// status (130, 143, 129); otherwise [`root_cause`] decides.
pub fn run_result(children: &[ChildEnd], facts: &RunFacts, stopped_by: Option<i32>) -> RunResult {
    let named = root_cause(children).map(|(_, n)| n).unwrap_or_default();
    let code = if facts.report_complete() {
        0
    } else if let Some(sig) = stopped_by {
        crate::stop::status_of(sig).code()
    } else {
        root_cause(children).map_or(0, |(c, _)| c)
    };
    RunResult { code, named }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn child(name: &str, outcome: Option<Outcome>, killed: bool) -> ChildEnd {
        ChildEnd {
            name: name.into(),
            outcome,
            stopped_by_launcher: killed,
        }
    }

    #[test]
    fn codes_round_trip_and_causes_are_1_2_6() {
        for c in (0..=6).chain([129, 130, 143]) {
            assert_eq!(ExitStatus::from_code(c).unwrap().code(), c);
        }
        assert_eq!(ExitStatus::from_code(7), None);
        assert_eq!(ExitStatus::from_code(131), None);
        let causes: Vec<i32> = (0..=6)
            .chain([129, 130, 143])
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
    fn the_others_are_stopped_at_once_only_when_there_is_nothing_left_for_them() {
        let none = RunFacts::default();
        let planned = RunFacts {
            plan_published: true,
            run_over: None,
        };
        let over = RunFacts {
            plan_published: true,
            run_over: Some(RunOver {
                complete: true,
                status: 0,
            }),
        };
        let g = |o, f: &RunFacts| stop_others(Role::Guidance, o, f);
        // Guidance before its plan: at once; after it: the run goes on.
        assert_eq!(g(Outcome::Code(1), &none), StopOthers::Now);
        assert_eq!(g(Outcome::Signal(9), &none), StopOthers::Now);
        assert_eq!(g(Outcome::Signal(9), &planned), StopOthers::Never);
        assert_eq!(g(Outcome::Code(1), &planned), StopOthers::Never);
        assert_eq!(g(Outcome::Code(4), &none), StopOthers::After(GRACE));
        assert_eq!(g(Outcome::Signal(9), &over), StopOthers::After(GRACE));
        // The run id in use: at once, whoever and whenever.
        for role in [Role::Guidance, Role::Truth, Role::Monitor] {
            assert_eq!(
                stop_others(role, Outcome::Code(6), &planned),
                StopOthers::Now
            );
        }
        // A killed monitor: guidance and truth end by themselves, with a message.
        let m = |o| stop_others(Role::Monitor, o, &planned);
        assert_eq!(m(Outcome::Signal(9)), StopOthers::After(GRACE));
        assert_eq!(m(Outcome::Code(1)), StopOthers::After(GRACE));
        // A failed truth: the monitor writes its partial report first.
        let t = |o| stop_others(Role::Truth, o, &planned);
        assert_eq!(t(Outcome::Signal(9)), StopOthers::After(GRACE));
        assert_eq!(t(Outcome::Code(1)), StopOthers::After(GRACE));
    }

    /// The status agrees with the report: a complete report is a success whatever
    /// failed after it; a stop gives the signal's status; else the root cause's.
    #[test]
    fn the_runs_status_agrees_with_the_report() {
        let killed_truth = [
            child("klguard-monitor", Some(Outcome::Code(0)), false),
            child("klguard-guidance", Some(Outcome::Code(0)), false),
            child("klguard-truth", Some(Outcome::Signal(9)), false),
        ];
        let complete = RunFacts {
            plan_published: true,
            run_over: Some(RunOver {
                complete: true,
                status: 0,
            }),
        };
        let r = run_result(&killed_truth, &complete, None);
        assert_eq!(r.code, 0);
        assert_eq!(r.named, ["klguard-truth (killed by signal 9)"]);
        // Without the monitor's word the same ends are a failure.
        assert_eq!(
            run_result(&killed_truth, &RunFacts::default(), None).code,
            3
        );
        let partial = RunFacts {
            plan_published: true,
            run_over: Some(RunOver {
                complete: false,
                status: 3,
            }),
        };
        assert_eq!(run_result(&killed_truth, &partial, None).code, 3);
        // Stopped by Ctrl-C: 130, the children's 130s named.
        let stopped = [
            child("klguard-monitor", Some(Outcome::Code(130)), false),
            child("klguard-truth", Some(Outcome::Code(130)), false),
        ];
        let r = run_result(&stopped, &partial, Some(2));
        assert_eq!(r.code, 130);
        assert_eq!(r.named.len(), 2);
        assert_eq!(run_result(&stopped, &partial, Some(15)).code, 143);
        // A stop after the report was complete changes nothing.
        assert_eq!(run_result(&stopped, &complete, Some(15)).code, 0);
        let ok = [child("klguard-truth", Some(Outcome::Code(0)), false)];
        assert_eq!(
            run_result(&ok, &RunFacts::default(), None),
            RunResult {
                code: 0,
                named: vec![]
            }
        );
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
            child("klguard-monitor", Some(Outcome::Code(143)), true),
            child("klguard-guidance", Some(Outcome::Code(1)), false),
            child("klguard-truth", Some(Outcome::Code(3)), false),
        ];
        let (code, named) = root_cause(&run).unwrap();
        assert_eq!(code, 1);
        assert_eq!(named[0], "klguard-guidance (exit status 1)");
        assert_eq!(
            named[1],
            "klguard-monitor (exit status 143, stopped by the launcher)"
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
