//! The launcher's watch over the processes of a run: start them with their stderr
//! piped (each line handed to a [`LineSink`] as it comes), wait for them, and after
//! the first failure stop the others after the grace of
//! [`crate::exit::grace_after_failure`]; at the overall timeout stop everybody.
//! What the run's outcome is comes from [`crate::exit::root_cause`]. A user's own
//! truth simulator becomes one of these children through [`truth_cmd`].

use core::time::Duration;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Instant;

use crate::exit::{grace_after_failure, ChildEnd, ExitStatus, Failure, Outcome};
use crate::services::Role;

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
}

impl Supervised {
    /// The run's outcome as the launcher exits with it: Ok when every child
    /// succeeded; after the overall `timeout`, [`ExitStatus::Timeout`] naming whom it
    /// was waiting for; else the root cause's status ([`crate::exit::root_cause`]),
    /// the failed children named, likely causes first. `run` names the run in the
    /// message.
    pub fn outcome(&self, run: &str, timeout: Duration) -> Result<(), Failure> {
        if self.timed_out {
            let waiting: Vec<&str> = self
                .ends
                .iter()
                .filter(|c| c.killed_by_launcher)
                .map(|c| c.name.as_str())
                .collect();
            let what = format!(
                "run {run} timed out after {:.0} s waiting for {}",
                timeout.as_secs_f64(),
                waiting.join(", ")
            );
            return Err(Failure::new(ExitStatus::Timeout, what));
        }
        match crate::exit::root_cause(&self.ends) {
            None => Ok(()),
            Some((code, named)) => {
                let status = ExitStatus::from_code(code).unwrap_or(ExitStatus::Failure);
                let message = format!("run {run} failed: {}", named.join("; "));
                Err(Failure::new(status, message))
            }
        }
    }
}

struct Running {
    spec: ChildSpec,
    child: Child,
    outcome: Option<Option<Outcome>>,
    killed: bool,
}

fn outcome_of(s: &std::process::ExitStatus) -> Option<Outcome> {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => Some(Outcome::Code(c)),
        (None, Some(sig)) => Some(Outcome::Signal(sig)),
        _ => None,
    }
}

/// Start every child (if one cannot be started, the ones already running are
/// killed and the error returned), relay their stderr, and wait as the module docs
/// say.
pub fn supervise(
    specs: Vec<ChildSpec>,
    timeout: Duration,
    mut sink: impl FnMut(&ChildSpec) -> Box<dyn LineSink>,
) -> std::io::Result<Supervised> {
    let started = Instant::now();
    let (done_tx, done_rx) = mpsc::channel();
    let mut procs: Vec<Running> = Vec::new();
    for (idx, spec) in specs.into_iter().enumerate() {
        let spawned = Command::new(&spec.program)
            .args(&spec.args)
            .envs(spec.env.iter().map(|(k, v)| (k, v)))
            .stdin(Stdio::null())
            .stdout(Stdio::inherit())
            .stderr(Stdio::piped())
            .spawn();
        let mut child = match spawned {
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
            killed: false,
        });
    }
    drop(done_tx);

    let deadline = started + timeout;
    let mut stop_at = deadline;
    let mut timed_out = false;
    // Whose stderr has been relayed to the end.
    let mut relayed = vec![false; procs.len()];
    while procs.iter().any(|p| p.outcome.is_none()) {
        let now = Instant::now();
        if now >= stop_at {
            timed_out = stop_at == deadline;
            for p in procs.iter_mut().filter(|p| p.outcome.is_none()) {
                let _ = p.child.kill();
                p.killed = true;
                p.outcome = Some(p.child.wait().ok().as_ref().and_then(outcome_of));
            }
            break;
        }
        match done_rx.recv_timeout(stop_at - now) {
            Ok(idx) => {
                relayed[idx] = true;
                let p = &mut procs[idx];
                let o = p.child.wait()?;
                let o = outcome_of(&o);
                if let Some(failed) = o.filter(|o| !o.success()) {
                    let grace = grace_after_failure(p.spec.role, failed);
                    stop_at = stop_at.min(Instant::now() + grace);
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
    // Let the relays of the children stopped above reach the end of their streams (a
    // killed child's stderr closes with it), so that their last lines come before the
    // launcher's verdict; bounded, in case a grandchild holds a stream open.
    let drain_until = Instant::now() + Duration::from_secs(2);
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
            killed_by_launcher: p.killed,
        })
        .collect();
    Ok(Supervised { ends, timed_out })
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

    fn sh(name: &'static str, role: Role, script: &str) -> ChildSpec {
        ChildSpec {
            name,
            role,
            program: "/bin/sh".into(),
            args: vec!["-c".into(), script.into()],
            env: vec![],
        }
    }

    /// A guidance that fails by itself stops the others at once; its lines are
    /// relayed; the root cause is named first.
    #[test]
    fn a_failed_guidance_stops_the_others_at_once() {
        let lines = Arc::new(Mutex::new(Vec::new()));
        let specs = vec![
            sh("monitor", Role::Monitor, "sleep 30"),
            sh(
                "guidance",
                Role::Guidance,
                "echo 'bad scenario' >&2; exit 1",
            ),
        ];
        let t0 = Instant::now();
        let s = supervise(specs, Duration::from_secs(60), |spec| {
            Box::new(Collect(lines.clone(), spec.name))
        })
        .unwrap();
        assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", t0.elapsed());
        assert!(!s.timed_out);
        let (code, named) = crate::exit::root_cause(&s.ends).unwrap();
        assert_eq!(code, 1);
        assert_eq!(named[0], "guidance (exit status 1)");
        assert!(named[1].contains("killed by the launcher"), "{named:?}");
        let got = lines.lock().unwrap().clone();
        assert!(
            got.contains(&"guidance: bad scenario".to_string()),
            "{got:?}"
        );
        let f = s.outcome("r1", Duration::from_secs(60)).unwrap_err();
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
        let s = supervise(specs, Duration::from_millis(300), |spec| {
            Box::new(Collect(Arc::default(), spec.name))
        })
        .unwrap();
        assert!(s.timed_out);
        assert!(s.ends[0].killed_by_launcher);
        let f = s.outcome("r2", Duration::from_millis(300)).unwrap_err();
        assert_eq!(f.status, ExitStatus::Timeout);
        assert_eq!(f.message, "run r2 timed out after 0 s waiting for truth");
        let ok = supervise(
            vec![sh("t", Role::Truth, "true")],
            Duration::from_secs(5),
            |s| Box::new(Collect(Arc::default(), s.name)),
        )
        .unwrap();
        assert_eq!(crate::exit::root_cause(&ok.ends), None);
        assert_eq!(ok.outcome("r3", Duration::from_secs(5)), Ok(()));
    }
}
