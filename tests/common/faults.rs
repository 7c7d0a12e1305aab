//! Helpers of the fault tests (tests/faults_*.rs): real binaries started as child
//! processes whose stderr is collected while they run, a guard that SIGKILLs every
//! child when a test ends or fails (nobody outlives a test), scenario variants, and
//! an in-test iceoryx2 peer built on the `klguard_ipc` contract crate (plan receiver,
//! stats publisher) for misbehaving-simulator tests.
#![allow(dead_code)]

use std::io::Read;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use klguard_ipc::messages::{NodeStats, PlanHeader, PlanNode};
use klguard_ipc::Event;
use klguard_ipc::{Endpoint, Events, RunId};
use serde_json::Value;

pub const GUIDANCE: &str = env!("CARGO_BIN_EXE_klguard-guidance");
pub const TRUTH: &str = env!("CARGO_BIN_EXE_klguard-truth");
pub const MONITOR: &str = env!("CARGO_BIN_EXE_klguard-monitor");
pub const LAUNCHER: &str = env!("CARGO_BIN_EXE_klguard");

/// Exit statuses of ipc/README.md section 7.
pub const EXIT_FAILURE: i32 = 1;
pub const EXIT_PEER_DIED: i32 = 3;
pub const EXIT_TIMEOUT: i32 = 4;
pub const EXIT_INCOMPLETE: i32 = 5;

pub fn scenario() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/paper-sigma5e-6.toml")
}

pub fn scenario_text() -> String {
    std::fs::read_to_string(scenario()).unwrap()
}

/// A run id no other test (or test process) uses.
pub fn unique_run(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos()
        % 1_000_000_000_000;
    format!("f-{tag}-{}-{nanos}", std::process::id())
}

/// One child process; its stderr is read on a thread into a shared string.
pub struct Proc {
    pub name: String,
    pub child: Child,
    log: Arc<Mutex<String>>,
    reader: Option<std::thread::JoinHandle<()>>,
    pub status: Option<ExitStatus>,
    pub exited_at: Option<Instant>,
}

impl Proc {
    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    /// stderr so far (all of it once the process has exited and been reaped).
    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    pub fn code(&self) -> Option<i32> {
        self.status.and_then(|s| s.code())
    }

    fn poll(&mut self) -> bool {
        if self.status.is_none() {
            if let Some(st) = self.child.try_wait().unwrap() {
                self.status = Some(st);
                self.exited_at = Some(Instant::now());
                if let Some(r) = self.reader.take() {
                    let _ = r.join();
                }
            }
        }
        self.status.is_some()
    }
}

/// The children of one test. Every wait has a deadline; dropping the guard (end of
/// test or a failed assertion) SIGKILLs whatever still runs.
pub struct Guard {
    pub procs: Vec<Proc>,
    deadline: Instant,
    // Held for the test's life: the tests of one binary run one at a time, so the
    // timing assertions (e.g. "noticed within 2 s") never compete with a sibling test's
    // 100k-particle runs for the 2 cores.
    _serial: MutexGuard<'static, ()>,
}

static SERIAL: Mutex<()> = Mutex::new(());

impl Guard {
    /// `limit`: the whole test's budget; a wait past it kills everything and fails.
    pub fn new(limit: Duration) -> Self {
        // A failed sibling test poisons the lock; its state is () so go on.
        let serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        Guard {
            procs: Vec::new(),
            deadline: Instant::now() + limit,
            _serial: serial,
        }
    }

    /// Start `exe args` (with extra environment); returns its index.
    pub fn spawn_env(
        &mut self,
        name: &str,
        exe: &str,
        args: &[&str],
        env: &[(&str, &str)],
    ) -> usize {
        let mut cmd = Command::new(exe);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        for (k, v) in env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().unwrap_or_else(|e| panic!("start {exe}: {e}"));
        let mut err = child.stderr.take().unwrap();
        let log = Arc::new(Mutex::new(String::new()));
        let sink = log.clone();
        let reader = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            loop {
                match err.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => sink
                        .lock()
                        .unwrap()
                        .push_str(&String::from_utf8_lossy(&buf[..n])),
                }
            }
        });
        self.procs.push(Proc {
            name: name.to_string(),
            child,
            log,
            reader: Some(reader),
            status: None,
            exited_at: None,
        });
        self.procs.len() - 1
    }

    pub fn spawn(&mut self, name: &str, exe: &str, args: &[&str]) -> usize {
        self.spawn_env(name, exe, args, &[])
    }

    pub fn p(&self, i: usize) -> &Proc {
        &self.procs[i]
    }

    /// SIGKILL child `i` (it stays to be reaped by a wait).
    pub fn kill9(&mut self, i: usize) {
        let pid = self.procs[i].pid();
        // kill(1) rather than a libc binding: no extra dependency.
        let st = Command::new("kill")
            .args(["-9", &pid.to_string()])
            .status()
            .unwrap();
        assert!(st.success(), "kill -9 {pid}");
    }

    /// All logs, for failure messages.
    pub fn logs(&self) -> String {
        self.procs
            .iter()
            .map(|p| format!("--- {} ({:?})\n{}", p.name, p.status, p.log()))
            .collect::<Vec<_>>()
            .join("\n")
    }

    fn check_deadline(&mut self, what: &str) {
        if Instant::now() > self.deadline {
            let hung: Vec<String> = self
                .procs
                .iter_mut()
                .filter_map(|p| (!p.poll()).then(|| p.name.clone()))
                .collect();
            let logs = self.logs();
            for p in &mut self.procs {
                let _ = p.child.kill();
            }
            panic!(
                "watchdog: test budget spent waiting for {what}; still running: {hung:?}\n{logs}"
            );
        }
    }

    /// Wait until child `i` exits or `limit` passes; Some(status) if it exited.
    pub fn wait_for(&mut self, i: usize, limit: Duration) -> Option<ExitStatus> {
        let until = Instant::now() + limit;
        while !self.procs[i].poll() {
            if Instant::now() > until {
                return None;
            }
            self.check_deadline(&self.procs[i].name.clone());
            std::thread::sleep(Duration::from_millis(10));
        }
        self.procs[i].status
    }

    /// Wait until every child exited, within `limit`; fail naming who hung.
    pub fn wait_all(&mut self, limit: Duration) {
        let until = Instant::now() + limit;
        loop {
            let running: Vec<String> = self
                .procs
                .iter_mut()
                .filter_map(|p| (!p.poll()).then(|| p.name.clone()))
                .collect();
            if running.is_empty() {
                return;
            }
            if Instant::now() > until {
                let logs = self.logs();
                for p in &mut self.procs {
                    let _ = p.child.kill();
                }
                panic!("hung: {running:?} still running after {limit:?}\n{logs}");
            }
            self.check_deadline("all children");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Wait until `cond` holds (polled every 10 ms), at most `limit`.
    pub fn wait_until(
        &mut self,
        what: &str,
        limit: Duration,
        mut cond: impl FnMut(&mut Self) -> bool,
    ) {
        let until = Instant::now() + limit;
        while !cond(self) {
            if Instant::now() > until {
                panic!("not within {limit:?}: {what}\n{}", self.logs());
            }
            self.check_deadline(what);
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        for p in &mut self.procs {
            if p.status.is_none() {
                let _ = p.child.kill();
                let _ = p.child.wait();
            }
        }
    }
}

/// A panic leaves this in stderr (Rust's panic hook).
pub fn assert_no_panic(log: &str) {
    assert!(!log.contains("panicked"), "a process panicked:\n{log}");
}

pub fn was_killed(p: &Proc) -> bool {
    p.status.and_then(|s| s.signal()) == Some(9)
}

pub fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

/// Files in a directory (hidden ones included); empty if it does not exist.
pub fn files_in(dir: &Path) -> Vec<String> {
    match std::fs::read_dir(dir) {
        Err(_) => Vec::new(),
        Ok(rd) => rd
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect(),
    }
}

/// The `k` of every node in a report.
pub fn node_ks(report: &Value) -> Vec<u64> {
    report["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["k"].as_u64().unwrap())
        .collect()
}

pub fn u64s(v: &Value) -> Vec<u64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

/// A report.json's text with its timings taken out: every line of the
/// `"stage_seconds": { ... }` block and every `"solve_seconds"` line. The rest is
/// compared byte for byte.
pub fn without_timings(text: &str) -> String {
    let mut out = String::new();
    let mut skipping: Option<usize> = None;
    for line in text.lines() {
        let indent = line.len() - line.trim_start().len();
        if let Some(ind) = skipping {
            if indent == ind && line.trim_start().starts_with('}') {
                skipping = None;
            }
            continue;
        }
        if line.contains("\"stage_seconds\": {") {
            if !line.trim_end().ends_with('}') {
                skipping = Some(indent);
            }
            continue;
        }
        if line.contains("\"solve_seconds\"") || line.contains("\"plan_seconds\"") {
            continue;
        }
        out.push_str(line);
        out.push('\n');
    }
    out
}

/// The plan as an in-test peer receives it over iceoryx2.
pub struct ReceivedPlan {
    pub header: PlanHeader,
    pub nodes: Vec<PlanNode>,
}

/// Subscribe to the run's plan and wait for it (announcing PLAN_REQUEST, as the
/// contract's section 5 asks), at most `limit`.
pub fn receive_plan(ep: &Endpoint, events: &Events, limit: Duration) -> ReceivedPlan {
    let sub = ep.plan_subscriber().unwrap();
    let start = Instant::now();
    let mut last = None::<Instant>;
    loop {
        if let Some(s) = sub.receive().unwrap() {
            return ReceivedPlan {
                header: *s.user_header(),
                nodes: s.payload().to_vec(),
            };
        }
        if last.is_none_or(|t| t.elapsed() >= Duration::from_millis(300)) {
            events.notify(Event::PlanRequest).unwrap();
            last = Some(Instant::now());
        }
        assert!(
            start.elapsed() < limit,
            "no plan for run {} within {limit:?}",
            ep.run
        );
        let _ = events.wait(Duration::from_millis(100)).unwrap();
    }
}

/// Statistics that agree exactly with the plan at node k (mean and covariance of the
/// plan, every particle arrived, no violation): a valid message.
pub fn stats_like_plan(run: &RunId, producer: u64, particles: u64, n: &PlanNode) -> NodeStats {
    let mut s = NodeStats::zeroed();
    s.run_id = run.to_bytes();
    s.run_token = n.run_token;
    s.plan_version = n.plan_version;
    s.producer_id = producer;
    s.k = n.k;
    s.particles = particles;
    s.count = particles;
    s.mean = n.mean;
    s.cov = n.cov;
    s
}

/// Pids of the direct children of `pid` whose command name is `comm`.
pub fn children_named(pid: u32, comm: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(p) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{p}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...; comm may hold spaces, so split at the last ')'.
        let (Some(a), Some(b)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        let name = &stat[a + 1..b];
        let ppid: u32 = stat[b + 2..]
            .split_whitespace()
            .nth(1)
            .and_then(|x| x.parse().ok())
            .unwrap_or(0);
        // /proc comm is cut at 15 characters.
        if ppid == pid && comm.starts_with(name) && !name.is_empty() {
            out.push(p);
        }
    }
    out
}
