//! The process harness of the suite: it starts real programs as children, captures
//! their output line by line (each line timed, shown prefixed by the child's name), and
//! guarantees that no child outlives its test. Every child leads its own process group
//! (so a launcher's own children go with it); a watchdog thread kills every group at
//! the test's deadline, and dropping the harness (the end of the test, or a failed
//! assertion) does the same. Waits are for something observable: an exit, a line of
//! output, a file, any condition; each has a bound, none is a bare sleep.
//!
//! The tests that start processes run one at a time ([`Serial`]): several assert
//! wall-clock bounds (a killed peer noticed within 2 s) that must not compete with a
//! sibling test's processes for the machine's cores.
//!
//! [`Domain`] gives the children an iceoryx2 world of their own (another file prefix
//! and root directory, through the configuration file iceoryx2 reads from its working
//! directory), as on a machine where iceoryx2 never ran.

use std::cell::{Cell, RefCell};
use std::io::{BufRead, BufReader, Read};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// How often the waits look again.
const TICK: Duration = Duration::from_millis(5);
/// How long an exited child's output may still be in flight (a grandchild that
/// inherited the pipe can hold it open; its lines are then not waited for).
const DRAIN: Duration = Duration::from_secs(2);

static SERIAL: Mutex<()> = Mutex::new(());

thread_local! {
    static HOLDS_SERIAL: Cell<bool> = const { Cell::new(false) };
    static KEPT: RefCell<Option<Serial>> = const { RefCell::new(None) };
}

/// The suite's one-at-a-time lock. A thread that holds it already gets an empty
/// guard (the lock is not reentrant, this is).
pub struct Serial {
    guard: Option<MutexGuard<'static, ()>>,
}

/// Take the one-at-a-time lock (a failed sibling test poisons it; its state is (), so
/// go on).
pub fn serial() -> Serial {
    if HOLDS_SERIAL.with(|h| h.get()) {
        return Serial { guard: None };
    }
    let guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    HOLDS_SERIAL.with(|h| h.set(true));
    Serial { guard: Some(guard) }
}

/// Take the lock until this test ends (its thread's end): for a test that starts
/// processes other than through a harness.
pub fn serial_for_this_test() {
    let s = serial();
    if s.guard.is_some() {
        KEPT.with(|k| *k.borrow_mut() = Some(s));
    }
}

impl Drop for Serial {
    fn drop(&mut self) {
        if self.guard.is_some() {
            // A flag without a destructor: still there while the thread's other
            // thread-locals (KEPT) are dropped.
            HOLDS_SERIAL.with(|h| h.set(false));
        }
    }
}

/// A child of a harness.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct P(usize);

struct Line {
    proc: usize,
    at: Instant,
    text: String,
}

struct Proc {
    name: String,
    pid: i32,
    child: Child,
    status: Option<ExitStatus>,
    exited_at: Option<Instant>,
    /// Output streams not yet at their end.
    open: Arc<AtomicUsize>,
}

/// The children of one test (see the module docs).
pub struct Harness {
    procs: Vec<Proc>,
    lines: Arc<Mutex<Vec<Line>>>,
    started: Instant,
    limit: Duration,
    groups: Arc<Mutex<Vec<i32>>>,
    expired: Arc<AtomicBool>,
    stop_watchdog: Option<mpsc::Sender<()>>,
    cwd: Option<PathBuf>,
    _serial: Option<Serial>,
}

impl Harness {
    /// A harness whose test may take `limit` in all; it holds the one-at-a-time lock.
    pub fn new(limit: Duration) -> Self {
        Self::build(limit, Some(serial()))
    }

    /// A harness for one of several that run at the same time under the lock `_held`
    /// (taken by the test, e.g. for two runs driven from two threads).
    pub fn under(_held: &Serial, limit: Duration) -> Self {
        Self::build(limit, None)
    }

    fn build(limit: Duration, serial: Option<Serial>) -> Self {
        let groups = Arc::new(Mutex::new(Vec::<i32>::new()));
        let expired = Arc::new(AtomicBool::new(false));
        let (tx, rx) = mpsc::channel::<()>();
        let (g, e) = (groups.clone(), expired.clone());
        std::thread::spawn(move || {
            if let Err(mpsc::RecvTimeoutError::Timeout) = rx.recv_timeout(limit) {
                e.store(true, Ordering::SeqCst);
                for &pgid in g.lock().unwrap().iter() {
                    kill_group(pgid);
                }
            }
        });
        Harness {
            procs: Vec::new(),
            lines: Arc::new(Mutex::new(Vec::new())),
            started: Instant::now(),
            limit,
            groups,
            expired,
            stop_watchdog: Some(tx),
            cwd: None,
            _serial: serial,
        }
    }

    /// Children started from now on run in `domain` (its iceoryx2 configuration).
    pub fn in_domain(&mut self, domain: &Domain) -> &mut Self {
        self.cwd = Some(domain.dir().to_path_buf());
        self
    }

    /// Start `exe args`.
    pub fn spawn(&mut self, name: &str, exe: &str, args: &[&str]) -> P {
        self.spawn_env(name, exe, args, &[])
    }

    /// Start `exe args` with extra environment variables.
    pub fn spawn_env(&mut self, name: &str, exe: &str, args: &[&str], env: &[(&str, &str)]) -> P {
        let mut cmd = Command::new(exe);
        cmd.args(args);
        for (k, v) in env {
            cmd.env(k, v);
        }
        self.spawn_cmd(name, cmd)
    }

    /// Start a prepared command (its stdin, stdout, stderr and process group are the
    /// harness's).
    pub fn spawn_cmd(&mut self, name: &str, mut cmd: Command) -> P {
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .process_group(0);
        if let (Some(dir), None) = (&self.cwd, cmd.get_current_dir()) {
            cmd.current_dir(dir);
        }
        let mut child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name} ({:?}): {e}", cmd.get_program()));
        let pid = child.id() as i32;
        self.groups.lock().unwrap().push(pid);
        let idx = self.procs.len();
        let open = Arc::new(AtomicUsize::new(2));
        let out = child.stdout.take().unwrap();
        let err = child.stderr.take().unwrap();
        self.read_lines(idx, out, open.clone());
        self.read_lines(idx, err, open.clone());
        self.procs.push(Proc {
            name: name.to_string(),
            pid,
            child,
            status: None,
            exited_at: None,
            open,
        });
        P(idx)
    }

    fn read_lines(&self, proc: usize, stream: impl Read + Send + 'static, open: Arc<AtomicUsize>) {
        let lines = self.lines.clone();
        std::thread::spawn(move || {
            let mut r = BufReader::new(stream);
            let mut buf = Vec::new();
            loop {
                buf.clear();
                match r.read_until(b'\n', &mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(_) => {
                        let text = String::from_utf8_lossy(&buf)
                            .trim_end_matches(['\n', '\r'])
                            .to_string();
                        lines.lock().unwrap().push(Line {
                            proc,
                            at: Instant::now(),
                            text,
                        });
                    }
                }
            }
            open.fetch_sub(1, Ordering::SeqCst);
        });
    }

    /// Start `exe args` and wait for it to exit, at most `limit`.
    pub fn run(&mut self, name: &str, exe: &str, args: &[&str], limit: Duration) -> P {
        let p = self.spawn(name, exe, args);
        self.wait_exit(p, limit);
        p
    }

    // --- what a child did -----------------------------------------------------------

    /// Every child started so far.
    pub fn children(&self) -> Vec<P> {
        (0..self.procs.len()).map(P).collect()
    }

    pub fn name(&self, p: P) -> &str {
        &self.procs[p.0].name
    }

    pub fn pid(&self, p: P) -> i32 {
        self.procs[p.0].pid
    }

    /// Its exit status, once a wait has seen it exit.
    pub fn status(&self, p: P) -> Option<ExitStatus> {
        self.procs[p.0].status
    }

    pub fn code(&self, p: P) -> Option<i32> {
        self.status(p).and_then(|s| s.code())
    }

    /// The signal that ended it, if one did.
    pub fn signal_of(&self, p: P) -> Option<i32> {
        self.status(p).and_then(|s| s.signal())
    }

    /// When a wait saw it exit (within one tick of the exit while a wait runs).
    pub fn exited_at(&self, p: P) -> Instant {
        self.procs[p.0]
            .exited_at
            .unwrap_or_else(|| panic!("{} has not exited", self.name(p)))
    }

    /// Its output so far (stdout and stderr, one line each, in arrival order).
    pub fn log(&self, p: P) -> String {
        let lines = self.lines.lock().unwrap();
        let mut s = String::new();
        for l in lines.iter().filter(|l| l.proc == p.0) {
            s.push_str(&l.text);
            s.push('\n');
        }
        s
    }

    /// When its first line matching `pred` arrived.
    pub fn line_time(&self, p: P, pred: impl Fn(&str) -> bool) -> Option<Instant> {
        let lines = self.lines.lock().unwrap();
        let hit = lines.iter().find(|l| l.proc == p.0 && pred(&l.text));
        hit.map(|l| l.at)
    }

    /// Every child's status and output, each line prefixed by the child's name, in
    /// arrival order: the context of every failure message.
    pub fn logs(&self) -> String {
        let mut s = String::new();
        for p in &self.procs {
            let st = p.status.map_or("running".to_string(), describe);
            s.push_str(&format!("--- {} (pid {}): {st}\n", p.name, p.pid));
        }
        for l in self.lines.lock().unwrap().iter() {
            let at = (l.at - self.started).as_secs_f64();
            s.push_str(&format!(
                "{at:7.3} {}| {}\n",
                self.procs[l.proc].name, l.text
            ));
        }
        s
    }

    // --- signals --------------------------------------------------------------------

    /// Send `sig` to one child (not its group). A child already reaped gets nothing:
    /// its pid may belong to someone else by now.
    pub fn signal(&mut self, p: P, sig: i32) {
        self.poll();
        let proc = &self.procs[p.0];
        if proc.status.is_none() {
            // SAFETY: kill(2) with a pid this harness has not reaped yet (a zombie
            // keeps its pid): it can only reach our child.
            let r = unsafe { libc::kill(proc.pid, sig) };
            assert_eq!(r, 0, "kill({}, {sig}) failed", proc.pid);
        }
    }

    /// SIGKILL one child.
    pub fn kill(&mut self, p: P) {
        self.signal(p, libc::SIGKILL);
    }

    /// SIGKILL several children back to back, before any can notice another's death.
    pub fn kill_together(&mut self, ps: &[P]) {
        self.poll();
        for &p in ps {
            self.signal(p, libc::SIGKILL);
        }
    }

    // --- waits ----------------------------------------------------------------------

    fn poll(&mut self) {
        for p in self.procs.iter_mut().filter(|p| p.status.is_none()) {
            if let Some(st) = p.child.try_wait().expect("wait for a child") {
                p.status = Some(st);
                p.exited_at = Some(Instant::now());
            }
        }
    }

    /// Let an exited child's last lines arrive (bounded by [`DRAIN`]).
    fn drain(&self, p: P) {
        let until = Instant::now() + DRAIN;
        while self.procs[p.0].open.load(Ordering::SeqCst) > 0 && Instant::now() < until {
            std::thread::sleep(TICK);
        }
    }

    fn running(&self) -> Vec<String> {
        self.procs
            .iter()
            .filter(|p| p.status.is_none())
            .map(|p| p.name.clone())
            .collect()
    }

    /// Kill everything and fail with every log.
    fn fail(&mut self, why: String) -> ! {
        let running = self.running();
        self.kill_everything();
        panic!("{why}; still running: {running:?}\n{}", self.logs());
    }

    /// Wait until `cond` holds, at most `limit`: the condition is tested after every
    /// tick, children are reaped as they exit, the test's deadline applies.
    pub fn wait_until(
        &mut self,
        what: &str,
        limit: Duration,
        mut cond: impl FnMut(&mut Self) -> bool,
    ) {
        let until = Instant::now() + limit;
        loop {
            self.poll();
            // Before the condition: a child the watchdog killed has exited too.
            if self.expired.load(Ordering::SeqCst) {
                let limit = self.limit;
                self.fail(format!(
                    "watchdog: the test's {limit:?} ran out waiting for {what}"
                ));
            }
            if cond(self) {
                return;
            }
            if Instant::now() > until {
                self.fail(format!("not within {limit:?}: {what}"));
            }
            std::thread::sleep(TICK);
        }
    }

    /// Wait for one child to exit, at most `limit`; its status.
    pub fn wait_exit(&mut self, p: P, limit: Duration) -> ExitStatus {
        let what = format!("{} to exit", self.name(p));
        self.wait_until(&what, limit, |h| h.procs[p.0].status.is_some());
        self.drain(p);
        self.procs[p.0].status.unwrap()
    }

    /// Wait for every child to exit, at most `limit`.
    pub fn wait_all(&mut self, limit: Duration) {
        self.wait_until("every child to exit", limit, |h| h.running().is_empty());
        for i in 0..self.procs.len() {
            self.drain(P(i));
        }
    }

    /// Wait for a line of `p` that satisfies `pred` (named `what` in a failure); the
    /// line. Fails at once if `p` exits without printing one.
    pub fn wait_line(
        &mut self,
        p: P,
        what: &str,
        limit: Duration,
        pred: impl Fn(&str) -> bool,
    ) -> String {
        let mut found = None;
        let mut gone = false;
        let name = self.name(p).to_string();
        self.wait_until(&format!("{name} to print {what}"), limit, |h| {
            let exited =
                h.procs[p.0].status.is_some() && h.procs[p.0].open.load(Ordering::SeqCst) == 0;
            let lines = h.lines.lock().unwrap();
            found = lines
                .iter()
                .find(|l| l.proc == p.0 && pred(&l.text))
                .map(|l| l.text.clone());
            gone = found.is_none() && exited;
            found.is_some() || gone
        });
        match found {
            Some(line) => line,
            None => {
                debug_assert!(gone);
                self.fail(format!("{name} exited without printing {what}"))
            }
        }
    }

    /// Wait until `path` exists, at most `limit`.
    pub fn wait_file(&mut self, path: &Path, limit: Duration) {
        self.wait_until(&format!("{}", path.display()), limit, |_| path.exists());
    }

    fn kill_everything(&mut self) {
        for p in &mut self.procs {
            kill_group(p.pid);
            if p.status.is_none() {
                let _ = p.child.kill();
                if let Ok(st) = p.child.wait() {
                    p.status = Some(st);
                    p.exited_at.get_or_insert_with(Instant::now);
                }
            }
        }
    }
}

impl Drop for Harness {
    fn drop(&mut self) {
        drop(self.stop_watchdog.take());
        self.kill_everything();
    }
}

/// SIGKILL a process group (a child and whatever it started and left in its group).
fn kill_group(pgid: i32) {
    // SAFETY: kill(2) on the group a child of ours leads; a group of exited processes
    // is simply not found (ESRCH), and Linux does not hand a pid out again while a
    // group still uses it.
    unsafe {
        libc::kill(-pgid, libc::SIGKILL);
    }
}

/// `exit status 3` or `killed by signal 9`.
pub fn describe(s: ExitStatus) -> String {
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit status {c}"),
        (None, Some(sig)) => format!("killed by signal {sig}"),
        _ => format!("{s}"),
    }
}

/// An iceoryx2 world of its own: a directory holding `config/iceoryx2.toml` (the
/// project-local configuration file iceoryx2 0.10 reads from its working directory,
/// before the user's and /etc's) with another file prefix and another root path, so
/// the children started in it share nothing with the machine's other iceoryx2
/// processes: no file of theirs exists there yet, as on a fresh machine. Dropping it
/// removes what its processes left (its own prefix's files only).
pub struct Domain {
    dir: tempfile::TempDir,
    prefix: String,
}

impl Domain {
    pub fn fresh() -> Self {
        static N: AtomicUsize = AtomicUsize::new(0);
        let dir = tempfile::tempdir().unwrap();
        let prefix = format!(
            "kgt{}x{}_",
            std::process::id(),
            N.fetch_add(1, Ordering::SeqCst)
        );
        let root = dir.path().join("iceoryx2");
        std::fs::create_dir(dir.path().join("config")).unwrap();
        std::fs::write(
            dir.path().join("config/iceoryx2.toml"),
            format!(
                "[global]\nroot-path = \"{}\"\nprefix = \"{prefix}\"\n",
                root.display()
            ),
        )
        .unwrap();
        let d = Domain { dir, prefix };
        assert!(
            d.shm_files().is_empty(),
            "the fresh domain's prefix {} is in use",
            d.prefix
        );
        d
    }

    /// The working directory of its processes.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// The prefix of every file its processes create.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Its iceoryx2 root path (node and service records).
    pub fn root(&self) -> PathBuf {
        self.dir.path().join("iceoryx2")
    }

    /// Its files in /dev/shm (POSIX shared memory), sorted.
    pub fn shm_files(&self) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&self.prefix))
            .map(|e| e.path())
            .collect();
        v.sort();
        v
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        for f in self.shm_files() {
            let _ = std::fs::remove_file(f);
        }
    }
}

/// The harness's own guarantees, with `sh` and `sleep` as children.
mod tests {
    use super::*;
    use std::panic::{catch_unwind, AssertUnwindSafe};

    /// Whether `pid` is gone (or a zombie nobody reaped yet: it runs no more).
    fn gone(pid: i32) -> bool {
        std::fs::read_to_string(format!("/proc/{pid}/stat")).map_or(true, |s| {
            s.rsplit(')')
                .next()
                .unwrap_or("")
                .trim_start()
                .starts_with('Z')
        })
    }

    fn wait_gone(pid: i32) {
        let until = Instant::now() + Duration::from_secs(2);
        while !gone(pid) {
            assert!(Instant::now() < until, "pid {pid} still runs");
            std::thread::sleep(TICK);
        }
    }

    /// A child that starts a grandchild in its process group and prints its pid.
    fn parent_of_sleeper(h: &mut Harness) -> (P, i32) {
        let p = h.spawn("sh", "sh", &["-c", "sleep 60 & echo $!; wait"]);
        let line = h.wait_line(p, "a pid", Duration::from_secs(5), |l| {
            l.parse::<i32>().is_ok()
        });
        (p, line.parse().unwrap())
    }

    fn panic_text(r: Result<impl Sized, Box<dyn std::any::Any + Send>>) -> String {
        let e = r.err().expect("no panic");
        e.downcast_ref::<String>().cloned().unwrap_or_default()
    }

    #[test]
    fn the_watchdog_kills_every_child_and_grandchild_at_the_deadline() {
        let mut h = Harness::new(Duration::from_millis(500));
        let (p, grandchild) = parent_of_sleeper(&mut h);
        let t0 = Instant::now();
        let r = catch_unwind(AssertUnwindSafe(|| h.wait_exit(p, Duration::from_secs(30))));
        let msg = panic_text(r);
        assert!(
            msg.starts_with("watchdog: the test's 500ms ran out"),
            "{msg}"
        );
        assert!(t0.elapsed() < Duration::from_secs(2));
        assert_eq!(h.signal_of(p), Some(libc::SIGKILL));
        wait_gone(grandchild);
    }

    #[test]
    fn dropping_the_harness_kills_every_child_and_grandchild() {
        let grandchild = {
            let mut h = Harness::new(Duration::from_secs(10));
            parent_of_sleeper(&mut h).1
        };
        wait_gone(grandchild);
    }

    #[test]
    fn output_and_status_are_kept_and_a_missing_line_fails_at_once() {
        let mut h = Harness::new(Duration::from_secs(10));
        let p = h.spawn("sh", "sh", &["-c", "echo out; echo err >&2; exit 3"]);
        let t0 = Instant::now();
        let r = catch_unwind(AssertUnwindSafe(|| {
            h.wait_line(p, "`never`", Duration::from_secs(5), |l| l == "never")
        }));
        let msg = panic_text(r);
        assert!(
            t0.elapsed() < Duration::from_secs(3),
            "waited {:?}",
            t0.elapsed()
        );
        assert!(msg.contains("sh exited without printing `never`"), "{msg}");
        assert!(msg.contains("sh| out") && msg.contains("sh| err"), "{msg}");
        assert!(msg.contains("exit status 3"), "{msg}");
        assert_eq!(h.code(p), Some(3));
        let log = h.log(p);
        assert!(log.contains("out\n") && log.contains("err\n"), "{log}");
    }
}
