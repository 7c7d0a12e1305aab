//! Dead peers, with the real binaries: SIGKILL of the truth
//! simulator mid-run (partial report within 2 s, exit 3, the launcher names the dead
//! process), guidance dying before and after publishing, the monitor dying, and a
//! restarted truth simulator completing the run without duplicated nodes. Nobody may
//! hang: every wait is bounded, and the guard kills every child when a test ends.

#[path = "common/faults.rs"]
mod faults;

use std::time::{Duration, Instant};

use faults::*;
use klguard_ipc::{Endpoint, Role, RunId};

/// Enough particles that the truth process is still mid-run seconds after its first
/// nodes (about 0.2 ms per particle and node-interval... on one thread: tens of s).
const SLOW_PARTICLES: &str = "100000";

/// Watch a run's stats stream from the test (one more subscriber, as the contract
/// allows) and count the distinct nodes seen.
struct StatsWatch {
    _ep: Endpoint,
    sub: klguard_ipc::services::StatsSubscriber,
    seen: Vec<u64>,
}

impl StatsWatch {
    fn new(run: &str) -> Self {
        let ep = Endpoint::new(&RunId::new(run).unwrap(), Role::Launcher).unwrap();
        let sub = ep.stats_subscriber().unwrap();
        StatsWatch {
            _ep: ep,
            sub,
            seen: Vec::new(),
        }
    }
    fn poll(&mut self) -> usize {
        while let Some(s) = self.sub.receive().unwrap() {
            self.seen.push(s.k);
        }
        self.seen.len()
    }
}

/// Verdicts seen by the test: the first one proves the monitor holds the plan.
struct VerdictWatch {
    _ep: Endpoint,
    sub: klguard_ipc::services::VerdictSubscriber,
    seen: usize,
}

impl VerdictWatch {
    fn new(run: &str) -> Self {
        let ep = Endpoint::new(&RunId::new(run).unwrap(), Role::Launcher).unwrap();
        let sub = ep.verdict_subscriber().unwrap();
        VerdictWatch {
            _ep: ep,
            sub,
            seen: 0,
        }
    }
    fn poll(&mut self) -> usize {
        while let Some(_s) = self.sub.receive().unwrap() {
            self.seen += 1;
        }
        self.seen
    }
}

fn start_three(
    g: &mut Guard,
    run: &str,
    out: &str,
    particles: &str,
    monitor_extra: &[&str],
) -> (usize, usize, usize) {
    let s = scenario();
    let s = s.to_str().unwrap();
    let mut margs = vec!["--run-id", run, "--scenario", s, "--out", out];
    margs.extend_from_slice(monitor_extra);
    let m = g.spawn("monitor", MONITOR, &margs);
    let gd = g.spawn(
        "guidance",
        GUIDANCE,
        &[
            "--scenario",
            s,
            "--run-id",
            run,
            "--out",
            out,
            "--particles",
            particles,
        ],
    );
    let t = g.spawn("truth", TRUTH, &["--run-id", run, "--threads", "1"]);
    (m, gd, t)
}

/// The report's missing nodes are exactly the complement of its nodes.
fn check_partial(report: &serde_json::Value) -> Vec<u64> {
    let s = &report["summary"];
    assert_eq!(s["complete"], false, "{s}");
    let ks = node_ks(report);
    let missing = u64s(&s["missing_nodes"]);
    assert!(!missing.is_empty());
    assert_eq!(s["nodes_received"].as_u64().unwrap() as usize, ks.len());
    let mut all: Vec<u64> = ks.iter().chain(&missing).copied().collect();
    all.sort();
    assert_eq!(
        all,
        (0..150).collect::<Vec<u64>>(),
        "received + missing != 0..150"
    );
    missing
}

#[test]
fn truth_killed_mid_run_gives_a_partial_report_within_2_s() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = unique_run("killtruth");
    let mut watch = StatsWatch::new(&run);
    let mut g = Guard::new(Duration::from_secs(40));
    let (m, gd, t) = start_three(&mut g, &run, out, SLOW_PARTICLES, &[]);
    g.wait_until("3 nodes of statistics", Duration::from_secs(30), |_| {
        watch.poll() >= 3
    });
    g.kill9(t);
    let killed_at = Instant::now();
    let st = g.wait_for(m, Duration::from_secs(5));
    assert!(
        st.is_some(),
        "monitor still running 5 s after the kill\n{}",
        g.logs()
    );
    let noticed = g.p(m).exited_at.unwrap() - killed_at;
    let log = g.p(m).log();
    assert_eq!(g.p(m).code(), Some(EXIT_PEER_DIED), "{log}");
    // Report written and exited within 2 s of the kill.
    assert!(
        noticed < Duration::from_secs(2),
        "monitor took {noticed:?}\n{log}"
    );
    assert!(
        log.contains("died") && log.contains("missing nodes"),
        "{log}"
    );
    let report = read_json(&dir.path().join("report.json"));
    let missing = check_partial(&report);
    // Everything the test saw before the kill is in the report, and the nodes that
    // never came are named in the log as well.
    assert!(report["nodes"].as_array().unwrap().len() >= watch.seen.len().min(3));
    assert!(missing.contains(&149));
    assert!(log.contains("149"), "{log}");
    // Guidance hears RUN_OVER and leaves cleanly; nobody hangs.
    g.wait_all(Duration::from_secs(5));
    assert_eq!(g.p(gd).code(), Some(0), "{}", g.logs());
    assert!(was_killed(g.p(t)));
    assert_no_panic(&g.logs());
}

#[test]
fn the_launcher_names_the_killed_truth_process() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("launchkill");
    let mut watch = StatsWatch::new(&run);
    let mut g = Guard::new(Duration::from_secs(40));
    let l = g.spawn(
        "klguard run",
        LAUNCHER,
        &[
            "run",
            "--scenario",
            scenario().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--run-id",
            &run,
            "--particles",
            SLOW_PARTICLES,
            "--threads",
            "1",
        ],
    );
    g.wait_until("3 nodes of statistics", Duration::from_secs(30), |_| {
        watch.poll() >= 3
    });
    let lpid = g.p(l).pid() as u32;
    let truth = children_named(lpid, "klguard-truth");
    assert_eq!(truth.len(), 1, "truth child of the launcher: {truth:?}");
    let st = std::process::Command::new("kill")
        .args(["-9", &truth[0].to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let killed_at = Instant::now();
    assert!(
        g.wait_for(l, Duration::from_secs(8)).is_some(),
        "launcher hung\n{}",
        g.logs()
    );
    let took = g.p(l).exited_at.unwrap() - killed_at;
    let log = g.p(l).log();
    assert_eq!(g.p(l).code(), Some(EXIT_PEER_DIED), "{log}");
    assert!(
        took < Duration::from_secs(4),
        "launcher took {took:?}\n{log}"
    );
    // The final line names the dead process first, with its signal.
    let last = log
        .lines()
        .rev()
        .find(|l| l.contains("failed"))
        .unwrap_or("");
    assert!(
        last.contains("klguard-truth (killed by signal 9)"),
        "launcher does not name the dead process:\n{log}"
    );
    let report = read_json(&out.join("report.json"));
    check_partial(&report);
    assert_no_panic(&log);
}

#[test]
fn guidance_killed_before_publishing_stops_everybody() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = unique_run("killguid0");
    let rid = RunId::new(&run).unwrap();
    let s = scenario();
    let s = s.to_str().unwrap();
    let mut g = Guard::new(Duration::from_secs(30));
    let m = g.spawn(
        "monitor",
        MONITOR,
        &[
            "--run-id",
            &run,
            "--scenario",
            s,
            "--out",
            out,
            "--timeout",
            "6",
        ],
    );
    let t = g.spawn("truth", TRUTH, &["--run-id", &run, "--timeout", "6"]);
    // Let monitor and truth be waiting for the plan, then start guidance and kill it
    // as soon as its node exists, long before its plan is solved (~0.5 s).
    let probe = Endpoint::new(&rid, Role::Launcher).unwrap();
    g.wait_until("monitor and truth nodes", Duration::from_secs(10), |_| {
        probe.peer_state(Role::Monitor).unwrap().alive == 1
            && probe.peer_state(Role::Truth).unwrap().alive == 1
    });
    std::thread::sleep(Duration::from_millis(300));
    let gd = g.spawn(
        "guidance",
        GUIDANCE,
        &[
            "--scenario",
            s,
            "--run-id",
            &run,
            "--out",
            out,
            "--particles",
            "1000",
        ],
    );
    g.wait_until("guidance node", Duration::from_secs(10), |g| {
        let alive = probe.peer_state(Role::Guidance).unwrap().alive == 1;
        if alive {
            g.kill9(gd);
        }
        alive
    });
    drop(probe);
    let killed_at = Instant::now();
    g.wait_all(Duration::from_secs(10));
    let logs = g.logs();
    for i in [m, t] {
        let p = g.p(i);
        // They either saw guidance alive and then dead (3) or, if it vanished before
        // their next liveness check, their plan wait ends (4): never a hang.
        assert!(
            matches!(p.code(), Some(EXIT_PEER_DIED) | Some(EXIT_TIMEOUT)),
            "{}: {:?}\n{logs}",
            p.name,
            p.status
        );
        let l = p.log();
        assert!(
            l.contains("klguard-guidance") || l.contains(&format!("klguard/{run}/plan")),
            "{} does not say what it awaited:\n{l}",
            p.name
        );
    }
    assert!(killed_at.elapsed() < Duration::from_secs(8), "{logs}");
    assert!(
        !dir.path().join("report.json").exists(),
        "a report without a plan"
    );
    assert!(
        !dir.path().join("plan.json").exists(),
        "plan.json although guidance was killed"
    );
    assert_no_panic(&logs);
}

#[test]
fn guidance_killed_after_publishing_does_not_stop_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = unique_run("killguid1");
    let mut verdicts = VerdictWatch::new(&run);
    let mut g = Guard::new(Duration::from_secs(40));
    // Enough particles that the kill lands while the stream flows.
    let (m, gd, t) = start_three(&mut g, &run, out, "8000", &[]);
    g.wait_until("a first verdict", Duration::from_secs(20), |_| {
        verdicts.poll() >= 1
    });
    g.kill9(gd);
    g.wait_all(Duration::from_secs(25));
    let logs = g.logs();
    // Monitor and truth already hold the plan: the run completes without guidance.
    assert_eq!(g.p(m).code(), Some(0), "{logs}");
    assert_eq!(g.p(t).code(), Some(0), "{logs}");
    let report = read_json(&dir.path().join("report.json"));
    assert_eq!(report["summary"]["complete"], true);
    assert_eq!(node_ks(&report), (0..150).collect::<Vec<u64>>());
    assert_no_panic(&logs);
}

#[test]
fn monitor_killed_mid_run_lets_guidance_and_truth_exit() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = unique_run("killmon");
    let mut verdicts = VerdictWatch::new(&run);
    let mut g = Guard::new(Duration::from_secs(40));
    let (m, gd, t) = start_three(&mut g, &run, out, "8000", &[]);
    g.wait_until("a first verdict", Duration::from_secs(20), |_| {
        verdicts.poll() >= 1
    });
    g.kill9(m);
    drop(verdicts);
    let killed_at = Instant::now();
    g.wait_all(Duration::from_secs(25));
    let logs = g.logs();
    // Guidance checks the monitor every 250 ms; truth finishes its (short) Monte
    // Carlo, then finds the monitor dead instead of lingering for ever.
    assert_eq!(g.p(gd).code(), Some(EXIT_PEER_DIED), "{logs}");
    assert_eq!(g.p(t).code(), Some(EXIT_PEER_DIED), "{logs}");
    assert!(
        g.p(gd).exited_at.unwrap() - killed_at < Duration::from_secs(2),
        "{logs}"
    );
    for i in [gd, t] {
        assert!(
            g.p(i)
                .log()
                .contains("before announcing the end of the run"),
            "{logs}"
        );
    }
    assert!(!dir.path().join("report.json").exists());
    assert_no_panic(&logs);
}

#[test]
fn a_restarted_truth_completes_the_run_without_duplicates() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = unique_run("restart");
    let mut watch = StatsWatch::new(&run);
    let mut g = Guard::new(Duration::from_secs(50));
    let (m, gd, t1) = start_three(
        &mut g,
        &run,
        out,
        SLOW_PARTICLES,
        &["--restart-grace", "20"],
    );
    g.wait_until("3 nodes of statistics", Duration::from_secs(30), |_| {
        watch.poll() >= 3
    });
    g.kill9(t1);
    // The monitor leaves the partial report on disk at once, then waits.
    let report_path = dir.path().join("report.json");
    g.wait_until("a partial report", Duration::from_secs(3), |_| {
        report_path.exists()
    });
    let partial = read_json(&report_path);
    let before = node_ks(&partial);
    check_partial(&partial);
    assert!(before.len() >= 3);
    // A new producer (new producer id), fast this time; it repeats the first nodes.
    let t2 = g.spawn(
        "truth2",
        TRUTH,
        &["--run-id", &run, "--threads", "1", "--particles", "1000"],
    );
    g.wait_all(Duration::from_secs(30));
    let logs = g.logs();
    assert_eq!(g.p(m).code(), Some(0), "{logs}");
    assert_eq!(g.p(t2).code(), Some(0), "{logs}");
    assert_eq!(g.p(gd).code(), Some(0), "{logs}");
    let report = read_json(&report_path);
    let s = &report["summary"];
    assert_eq!(s["complete"], true, "{s}");
    assert_eq!(u64s(&s["missing_nodes"]), Vec::<u64>::new());
    assert_eq!(s["rejected"].as_array().unwrap().len(), 0, "{s}");
    // Every node exactly once, in order; those of the first producer were kept.
    assert_eq!(node_ks(&report), (0..150).collect::<Vec<u64>>());
    for k in &before {
        assert_eq!(
            report["nodes"][*k as usize],
            partial["nodes"][before.iter().position(|x| x == k).unwrap()],
            "node {k} changed after the restart"
        );
    }
    assert!(
        g.p(m)
            .log()
            .contains("repeated node(s) from a restarted producer ignored"),
        "{logs}"
    );
    assert_no_panic(&logs);
}
