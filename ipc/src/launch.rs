//! The launcher's watch over the processes of a run: start them with their stderr
//! piped (each line handed to a [`LineSink`] as it comes), wait for them, and after
//! the first failure stop the others as [`crate::exit::stop_others`] says, from what
//! the run's messages told ([`crate::exit::RunFacts`], polled at least every
//! [`qos::LIVENESS_PERIOD`]); at the overall timeout stop everybody.
//!
//! Stopping a child is always a signal it handles first: SIGTERM when the launcher
//! decides (a failure, the timeout), the launcher's own stop signal (Ctrl-C, SIGTERM,
//! SIGHUP) forwarded as it came. The child ends by itself, the monitor with its
//! partial report, every process dropping its iceoryx2 resources (one SIGKILLed while
//! it creates a service would leave the service half-created for the next run of the
//! id); whoever is still there [`STOP_GRACE`] later is killed. Each child asks the kernel
//! for a SIGTERM when the launcher dies (`PR_SET_PDEATHSIG`): a SIGKILLed launcher
//! leaves no orphans, they end as if stopped. What the run's outcome is comes from
//! [`crate::exit::run_result`].
//! Which children a run has is [`plan`]'s; a user's own truth simulator becomes one
//! of them through [`truth_cmd`].

use core::time::Duration;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Instant;

use crate::error::IpcError;
use crate::exit::{
    stop_others, ChildEnd, ExitStatus, Failure, Outcome, RunFacts, RunOver, StopOthers,
};
use crate::runid::{RunIdentity, RunToken};
use crate::services::{qos, ControlSubscriber, Endpoint, PlanSubscriber, Role};
use crate::{session, validate};

/// How long the children have, after a forwarded stop, before they are killed (they
/// end by themselves within [`crate::stop`]'s backstop, which is shorter).
pub const STOP_GRACE: Duration = Duration::from_millis(1800);

/// How long a child lets itself be after a stop signal before it exits by force
/// (the backstop of [`crate::stop::install`]): shorter than [`STOP_GRACE`].
pub const CHILD_BACKSTOP: Duration = Duration::from_millis(1500);

pub mod plan;
pub mod truth_cmd;

/// Where a child's stderr lines go.
pub trait LineSink: Send + 'static {
    fn line(&mut self, line: &str);
    /// The stream closed (the child exited).
    fn close(&mut self);
}

/// One process to start.
#[derive(Debug, Clone)]
pub struct ChildSpec {
    pub name: &'static str,
    pub role: Role,
    pub program: PathBuf,
    pub args: Vec<String>,
    pub env: Vec<(String, String)>,
}

/// How the children ended.
#[derive(Debug, Clone)]
pub struct Supervised {
    pub ends: Vec<ChildEnd>,
    /// The overall timeout stopped them.
    pub timed_out: bool,
    /// What the run's messages said, at the end.
    pub facts: RunFacts,
    /// The stop signal forwarded to the children, if one came.
    pub stopped_by: Option<i32>,
}

/// What the supervisor asks of the run while it waits.
pub struct Watch<F, S> {
    /// What the run's messages say now.
    pub facts: F,
    /// A stop signal received by the launcher, if any.
    pub stop: S,
}

impl Supervised {
    /// The run's outcome as the launcher exits with it ([`crate::exit::run_result`]):
    /// Ok with what failed after the complete report (nothing, usually); after a stop
    /// signal, its status (130, 143, 129) naming where the partial report is; after
    /// the overall `timeout`, [`ExitStatus::Timeout`] naming whom it was waiting for;
    /// else the root cause's status, the failed children named, likely causes first.
    /// `run` names the run and `report` its report.json in the messages.
    pub fn outcome(
        &self,
        run: &str,
        timeout: Duration,
        report: &std::path::Path,
    ) -> Result<Vec<String>, Failure> {
        let result = crate::exit::run_result(&self.ends, &self.facts, self.stopped_by);
        if let Some(sig) = self.stopped_by.filter(|_| result.code != 0) {
            let partial = match self.facts.run_over {
                Some(_) => format!("; the monitor's partial report is in {}", report.display()),
                None => String::new(),
            };
            let what = format!("run {run} stopped by {}{partial}", crate::stop::name(sig));
            return Err(Failure::new(crate::stop::status_of(sig), what));
        }
        if self.timed_out && result.code != 0 {
            let waiting: Vec<&str> = self
                .ends
                .iter()
                .filter(|c| c.stopped_by_launcher)
                .map(|c| c.name.as_str())
                .collect();
            let what = format!(
                "run {run} timed out after {:.0} s waiting for {}",
                timeout.as_secs_f64(),
                waiting.join(", ")
            );
            return Err(Failure::new(ExitStatus::Timeout, what));
        }
        match result.code {
            0 => Ok(result.named),
            code => {
                let status = ExitStatus::from_code(code).unwrap_or(ExitStatus::Failure);
                let message = format!("run {run} failed: {}", result.named.join("; "));
                Err(Failure::new(status, message))
            }
        }
    }
}

struct Running {
    spec: ChildSpec,
    child: Child,
    outcome: Option<Option<Outcome>>,
    /// The launcher asked it to stop (SIGTERM) by a decision of its own.
    stopped: bool,
    /// The launcher SIGKILLed it (still running after the grace).
    killed: bool,
}

/// Send `sig` to every child still running; `own`: by the launcher's own decision
/// (after a failure, at the timeout), not a stop signal of the launcher's forwarded.
fn terminate(procs: &mut [Running], sig: i32, own: bool) {
    for p in procs.iter_mut().filter(|p| p.outcome.is_none()) {
        signal(&p.child, sig);
        p.stopped |= own;
    }
}

fn outcome_of(s: &std::process::ExitStatus) -> Option<Outcome> {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => Some(Outcome::Code(c)),
        (None, Some(sig)) => Some(Outcome::Signal(sig)),
        _ => None,
    }
}

/// A child that gets SIGTERM when its parent (this thread's process) dies.
fn command_dying_with_parent(spec: &ChildSpec) -> Command {
    let mut cmd = Command::new(&spec.program);
    cmd.args(&spec.args)
        .envs(spec.env.iter().map(|(k, v)| (k, v)))
        .stdin(Stdio::null())
        .stdout(Stdio::inherit())
        .stderr(Stdio::piped());
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: between fork and exec only async-signal-safe calls: prctl(2) and
    // getppid(2). If the parent died before the prctl, the child is already an orphan:
    // the spawn fails instead of running one.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != parent {
                return Err(std::io::Error::other("the launcher died"));
            }
            Ok(())
        });
    }
    cmd
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on a child not yet reaped (its pid cannot be reused).
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

/// Start every child (if one cannot be started, the ones already running are
/// killed and the error returned), relay their stderr, and wait as the module docs
/// say.
pub fn supervise(
    specs: Vec<ChildSpec>,
    timeout: Duration,
    mut sink: impl FnMut(&ChildSpec) -> Box<dyn LineSink>,
    mut watch: Watch<impl FnMut() -> RunFacts, impl Fn() -> Option<i32>>,
) -> std::io::Result<Supervised> {
    let started = Instant::now();
    let (done_tx, done_rx) = mpsc::channel();
    let mut procs: Vec<Running> = Vec::new();
    for (idx, spec) in specs.into_iter().enumerate() {
        let mut child = match command_dying_with_parent(&spec).spawn() {
            Ok(c) => c,
            Err(e) => {
                for p in &mut procs {
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                }
                let what = format!("start {}: {e}", spec.program.display());
                return Err(std::io::Error::new(e.kind(), what));
            }
        };
        let stderr = child.stderr.take().expect("piped stderr");
        let tx = done_tx.clone();
        let mut out = sink(&spec);
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                out.line(&line);
            }
            out.close();
            let _ = tx.send(idx);
        });
        procs.push(Running {
            spec,
            child,
            outcome: None,
            stopped: false,
            killed: false,
        });
    }
    drop(done_tx);

    let deadline = started + timeout;
    // When the launcher stops, by its own decision, the children still running
    // (SIGTERM), and when it kills whoever is still there after the grace.
    let mut stop_at = deadline;
    let mut kill_at: Option<Instant> = None;
    let mut timed_out = false;
    let mut stopped_by = None;
    // Whose stderr has been relayed to the end.
    let mut relayed = vec![false; procs.len()];
    while procs.iter().any(|p| p.outcome.is_none()) {
        // Read the run's messages as they come (the watch remembers what it saw).
        (watch.facts)();
        if let (None, Some(sig)) = (stopped_by, (watch.stop)()) {
            stopped_by = Some(sig);
            terminate(&mut procs, sig, false);
            let grace_end = Instant::now() + STOP_GRACE;
            kill_at = Some(kill_at.map_or(grace_end, |k| k.min(grace_end)));
        }
        let now = Instant::now();
        if kill_at.is_none() && now >= stop_at {
            timed_out = stop_at == deadline;
            terminate(&mut procs, libc::SIGTERM, true);
            kill_at = Some(now + STOP_GRACE);
        }
        if kill_at.is_some_and(|at| now >= at) {
            for p in procs.iter_mut().filter(|p| p.outcome.is_none()) {
                let _ = p.child.kill();
                p.killed = true;
                p.outcome = Some(p.child.wait().ok().as_ref().and_then(outcome_of));
            }
            break;
        }
        let wake = kill_at.unwrap_or(stop_at);
        match done_rx.recv_timeout(
            wake.saturating_duration_since(now)
                .min(qos::LIVENESS_PERIOD),
        ) {
            Ok(idx) => {
                relayed[idx] = true;
                let facts = (watch.facts)();
                let p = &mut procs[idx];
                let o = p.child.wait()?;
                let o = outcome_of(&o);
                if let Some(failed) = o.filter(|o| !o.success()) {
                    match stop_others(p.spec.role, failed, &facts) {
                        StopOthers::Now => stop_at = stop_at.min(Instant::now()),
                        StopOthers::After(grace) => stop_at = stop_at.min(Instant::now() + grace),
                        StopOthers::Never => {}
                    }
                }
                p.outcome = Some(o);
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                // Every stderr closed: reap whoever is left.
                for p in procs.iter_mut().filter(|p| p.outcome.is_none()) {
                    p.outcome = Some(p.child.wait().ok().as_ref().and_then(outcome_of));
                }
            }
        }
    }
    let facts = (watch.facts)();
    // Let the relays of the children stopped above reach the end of their streams (a
    // killed child's stderr closes with it), so that their last lines come before the
    // launcher's verdict; bounded, in case a grandchild holds a stream open (shortly
    // after a stop: the launcher itself must be gone within 2 s of it).
    let drain = match stopped_by {
        Some(_) => Duration::from_millis(150),
        None => Duration::from_secs(2),
    };
    let drain_until = Instant::now() + drain;
    while relayed.iter().any(|r| !r) {
        let now = Instant::now();
        match done_rx.recv_timeout(drain_until.saturating_duration_since(now)) {
            Ok(idx) => relayed[idx] = true,
            Err(_) => break,
        }
    }
    let ends = procs
        .into_iter()
        .map(|p| ChildEnd {
            name: p.spec.name.to_string(),
            outcome: p.outcome.flatten(),
            stopped_by_launcher: p.stopped || p.killed,
        })
        .collect();
    Ok(Supervised {
        ends,
        timed_out,
        facts,
        stopped_by,
    })
}

/// The launcher's view of its run's messages ([`RunFacts`]): a plan with this
/// launch's token, and the monitor's RUN_OVER message. Open it before the children
/// start, so that nothing they send is missed.
pub struct RunMessages<'a> {
    ep: &'a Endpoint,
    plan: PlanSubscriber,
    control: ControlSubscriber,
    run: RunIdentity,
    facts: RunFacts,
}

impl<'a> RunMessages<'a> {
    pub fn open(ep: &'a Endpoint, token: RunToken) -> Result<Self, IpcError> {
        Ok(RunMessages {
            ep,
            plan: ep.plan_subscriber()?,
            control: ep.control_subscriber()?,
            run: RunIdentity {
                id: ep.run.clone(),
                token,
                plan_version: 0,
            },
            facts: RunFacts::default(),
        })
    }

    /// What the messages said so far (read what arrived since the last call; a
    /// message of another launch changes nothing).
    pub fn poll(&mut self) -> RunFacts {
        if !self.facts.plan_published {
            while let Ok(Some(s)) = self.plan.receive() {
                let ok = validate::check_plan(
                    s.user_header(),
                    s.payload(),
                    &self.ep.run,
                    Some(self.run.token),
                )
                .is_ok();
                self.facts.plan_published |= ok;
            }
        }
        if let Ok(Some(c)) = session::run_over_received(&self.control, &self.run, |_| {}) {
            self.facts.run_over = Some(RunOver {
                complete: c.complete == 1,
                status: i32::try_from(c.status).unwrap_or(i32::MAX),
            });
        }
        self.facts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    struct Collect(Arc<Mutex<Vec<String>>>, &'static str);

    impl LineSink for Collect {
        fn line(&mut self, line: &str) {
            self.0.lock().unwrap().push(format!("{}: {line}", self.1));
        }
        fn close(&mut self) {}
    }

    fn quiet() -> Watch<impl FnMut() -> RunFacts, impl Fn() -> Option<i32>> {
        Watch {
            facts: RunFacts::default,
            stop: || None,
        }
    }

    fn sh(name: &'static str, role: Role, script: &str) -> ChildSpec {
        ChildSpec {
            name,
            role,
            program: "/bin/sh".into(),
            args: vec!["-c".into(), script.into()],
            env: vec![],
        }
    }

    /// A guidance that fails by itself stops the others at once: SIGTERM, which a
    /// child that handles it ends by (its own status), and SIGKILL after the grace for
    /// one that does not; its lines are relayed; the root cause is named first.
    #[test]
    fn a_failed_guidance_stops_the_others_at_once_by_sigterm_then_sigkill() {
        let lines = Arc::new(Mutex::new(Vec::new()));
        let specs = vec![
            sh(
                "monitor",
                Role::Monitor,
                "trap 'exit 143' TERM; while :; do sleep 0.05; done",
            ),
            sh(
                "guidance",
                Role::Guidance,
                "sleep 0.3; echo 'bad scenario' >&2; exit 1",
            ),
            sh(
                "truth",
                Role::Truth,
                "trap '' TERM; sleep 30 & wait; sleep 30",
            ),
        ];
        let t0 = Instant::now();
        let s = supervise(
            specs,
            Duration::from_secs(60),
            |spec| Box::new(Collect(lines.clone(), spec.name)),
            quiet(),
        )
        .unwrap();
        let took = t0.elapsed();
        assert!(took < Duration::from_secs(10), "{took:?}");
        assert!(
            took >= STOP_GRACE,
            "the deaf truth was killed early: {took:?}"
        );
        assert!(!s.timed_out);
        assert_eq!(s.ends[0].outcome, Some(Outcome::Code(143)), "{:?}", s.ends);
        assert!(s.ends[0].stopped_by_launcher);
        assert_eq!(s.ends[2].outcome, Some(Outcome::Signal(9)), "{:?}", s.ends);
        assert!(s.ends[2].stopped_by_launcher);
        let (code, named) = crate::exit::root_cause(&s.ends).unwrap();
        assert_eq!(code, 1);
        assert_eq!(named[0], "guidance (exit status 1)");
        assert_eq!(
            named[1..],
            [
                "monitor (exit status 143, stopped by the launcher)",
                "truth (killed by signal 9, stopped by the launcher)"
            ]
        );
        let got = lines.lock().unwrap().clone();
        assert!(
            got.contains(&"guidance: bad scenario".to_string()),
            "{got:?}"
        );
        let f = s
            .outcome("r1", Duration::from_secs(60), std::path::Path::new("r1"))
            .unwrap_err();
        assert_eq!(f.status, ExitStatus::Failure);
        assert!(
            f.message
                .starts_with("run r1 failed: guidance (exit status 1); monitor ("),
            "{}",
            f.message
        );
    }

    #[test]
    fn the_overall_timeout_stops_everybody() {
        let specs = vec![sh("truth", Role::Truth, "sleep 30")];
        let s = supervise(
            specs,
            Duration::from_millis(300),
            |spec| Box::new(Collect(Arc::default(), spec.name)),
            quiet(),
        )
        .unwrap();
        assert!(s.timed_out);
        assert!(s.ends[0].stopped_by_launcher);
        // SIGTERM first (it ends `sleep`), not SIGKILL.
        assert_eq!(s.ends[0].outcome, Some(Outcome::Signal(libc::SIGTERM)));
        let f = s
            .outcome("r2", Duration::from_millis(300), std::path::Path::new("r2"))
            .unwrap_err();
        assert_eq!(f.status, ExitStatus::Timeout);
        assert_eq!(f.message, "run r2 timed out after 0 s waiting for truth");
        let ok = supervise(
            vec![sh("t", Role::Truth, "true")],
            Duration::from_secs(5),
            |s| Box::new(Collect(Arc::default(), s.name)),
            quiet(),
        )
        .unwrap();
        assert_eq!(crate::exit::root_cause(&ok.ends), None);
        assert_eq!(
            ok.outcome("r3", Duration::from_secs(5), std::path::Path::new("r3")),
            Ok(vec![])
        );
    }

    /// Guidance killed once its plan is out: the others are left to finish.
    #[test]
    fn guidance_lost_after_its_plan_stops_nobody() {
        let specs = vec![
            sh("monitor", Role::Monitor, "sleep 1; exit 0"),
            sh("guidance", Role::Guidance, "kill -9 $$"),
        ];
        let facts = RunFacts {
            plan_published: true,
            run_over: None,
        };
        let watch = Watch {
            facts: move || facts,
            stop: || None,
        };
        let s = supervise(
            specs,
            Duration::from_secs(30),
            |spec| Box::new(Collect(Arc::default(), spec.name)),
            watch,
        )
        .unwrap();
        assert_eq!(s.ends[0].outcome, Some(Outcome::Code(0)), "{:?}", s.ends);
        assert!(!s.ends[0].stopped_by_launcher);
        assert_eq!(s.ends[1].outcome, Some(Outcome::Signal(9)));
    }

    /// A stop is forwarded as the same signal; a child that ends by itself gives its
    /// own status, one that ignores it is killed after the grace.
    #[test]
    fn a_stop_is_forwarded_and_the_deaf_are_killed_after_the_grace() {
        let specs = vec![
            sh(
                "monitor",
                Role::Monitor,
                "trap 'exit 143' TERM; while :; do sleep 0.05; done",
            ),
            sh(
                "truth",
                Role::Truth,
                "trap '' TERM; sleep 30 & wait; sleep 30",
            ),
        ];
        let t0 = Instant::now();
        let watch = Watch {
            facts: RunFacts::default,
            stop: move || (t0.elapsed() > Duration::from_millis(300)).then_some(libc::SIGTERM),
        };
        let s = supervise(
            specs,
            Duration::from_secs(60),
            |spec| Box::new(Collect(Arc::default(), spec.name)),
            watch,
        )
        .unwrap();
        let took = t0.elapsed();
        assert!(took < Duration::from_secs(10), "{took:?}");
        assert!(took >= STOP_GRACE, "{took:?}");
        assert_eq!(s.stopped_by, Some(libc::SIGTERM));
        assert!(!s.timed_out);
        assert_eq!(s.ends[0].outcome, Some(Outcome::Code(143)), "{:?}", s.ends);
        assert!(!s.ends[0].stopped_by_launcher);
        assert!(s.ends[1].stopped_by_launcher, "{:?}", s.ends);
        let r = crate::exit::run_result(&s.ends, &s.facts, s.stopped_by);
        assert_eq!(r.code, 143);
    }
}
