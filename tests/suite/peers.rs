//! Peers that die, come back or never come, with the real binaries: the truth
//! simulator SIGKILLed mid-run (partial report within 2 s, exit 3; under the launcher,
//! the dead process named), guidance dying before and after publishing, the monitor
//! dying, a restarted truth simulator completing the run without duplicated nodes, and
//! processes left alone timing out naming what they awaited.

use std::time::{Duration, Instant};

use klguard_ipc::Role;

use crate::harness::Harness;
use crate::peer::Probe;
use crate::support::*;

/// Enough particles that the truth process is still mid-run after the monitor's first
/// rows (about 20 ms per node on one thread).
const SLOW_PARTICLES: &str = "100000";

#[test]
fn truth_killed_mid_run_gives_a_partial_report_within_2_s() {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("killtruth");
    let mut h = Harness::new(Duration::from_secs(40));
    let (m, g, t) = start_three(&mut h, &run, dir.path(), SLOW_PARTICLES, &[]);
    let seen = wait_rows(&mut h, m, 3, Duration::from_secs(30));
    h.kill(t);
    let killed_at = Instant::now();
    let st = h.wait_exit(m, Duration::from_secs(5));
    let noticed = h.exited_at(m) - killed_at;
    let log = h.log(m);
    assert_eq!(st.code(), Some(EXIT_PEER_DIED), "{}", h.logs());
    // Report written and exited within 2 s of the kill.
    assert!(
        noticed < Duration::from_secs(2),
        "monitor took {noticed:?}\n{log}"
    );
    // "died" when it saw the node Dead, "exited" when another process had cleaned the
    // dead node first (iceoryx2 does so whenever a node is created).
    assert!(
        log.contains("the truth simulator died without ending its stream; missing nodes")
            || log.contains("the truth simulator exited without ending its stream; missing nodes"),
        "{log}"
    );
    let report = read_json(&dir.path().join("report.json"));
    let missing = check_partial(&report);
    // Every verdict the monitor showed before the kill is in the report, and the nodes
    // that never came are named in the log as well.
    let ks = node_ks(&report);
    assert!(
        seen.iter().all(|k| ks.contains(k)),
        "{seen:?} not all in {ks:?}"
    );
    assert!(missing.contains(&149));
    assert!(log.contains("149"), "{log}");
    // Guidance hears RUN_OVER and leaves cleanly; nobody hangs.
    h.wait_all(Duration::from_secs(5));
    assert_eq!(h.code(g), Some(0), "{}", h.logs());
    assert_eq!(h.signal_of(t), Some(9));
    assert_no_panic(&h.logs());
}

#[test]
fn the_launcher_names_the_killed_truth_process() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("launchkill");
    let mut h = Harness::new(Duration::from_secs(40));
    let extra = ["--particles", SLOW_PARTICLES, "--threads", "1"];
    let l = launch(&mut h, None, &run, &out, &extra);
    // The launcher relays the monitor's table rows verbatim.
    wait_rows(&mut h, l, 3, Duration::from_secs(30));
    let truth = children_named(h.pid(l), "klguard-truth");
    assert_eq!(truth.len(), 1, "truth child of the launcher: {truth:?}");
    kill_grandchild(truth[0]);
    let killed_at = Instant::now();
    let st = h.wait_exit(l, Duration::from_secs(8));
    let took = h.exited_at(l) - killed_at;
    let log = h.log(l);
    assert_eq!(st.code(), Some(EXIT_PEER_DIED), "{log}");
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
    check_partial(&read_json(&out.join("report.json")));
    assert_no_panic(&log);
}

#[test]
fn guidance_killed_before_publishing_stops_everybody() {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("killguid0");
    let mut h = Harness::new(Duration::from_secs(30));
    let m = monitor(&mut h, &run, dir.path(), &["--timeout", "6"]);
    let t = truth(&mut h, &run, &["--timeout", "6"]);
    // Monitor and truth wait for the plan; guidance is killed as soon as its node
    // exists, long before its plan is solved.
    let probe = Probe::new(&run);
    h.wait_until("monitor and truth nodes", Duration::from_secs(10), |_| {
        probe.alive(Role::Monitor) && probe.alive(Role::Truth)
    });
    let g = guidance(&mut h, &run, dir.path(), &["--particles", "1000"]);
    h.wait_until("the guidance node", Duration::from_secs(10), |h| {
        let alive = probe.alive(Role::Guidance);
        if alive {
            h.kill(g);
        }
        alive
    });
    drop(probe);
    let killed_at = Instant::now();
    h.wait_all(Duration::from_secs(10));
    let logs = h.logs();
    for p in [m, t] {
        // They either saw guidance alive and then dead (3) or, if it vanished before
        // their next liveness check, their plan wait ends (4): never a hang.
        assert!(
            matches!(h.code(p), Some(EXIT_PEER_DIED) | Some(EXIT_TIMEOUT)),
            "{}: {:?}\n{logs}",
            h.name(p),
            h.status(p)
        );
        let l = h.log(p);
        assert!(
            l.contains("klguard-guidance") || l.contains(&format!("klguard/{run}/plan")),
            "{} does not say what it awaited:\n{l}",
            h.name(p)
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
    let run = unique_run("killguid1");
    let mut h = Harness::new(Duration::from_secs(40));
    // Enough particles that the kill lands while the stream flows.
    let (m, g, t) = start_three(&mut h, &run, dir.path(), "8000", &[]);
    wait_rows(&mut h, m, 1, Duration::from_secs(20));
    h.kill(g);
    h.wait_all(Duration::from_secs(25));
    let logs = h.logs();
    // Monitor and truth already hold the plan: the run completes without guidance.
    assert_eq!(h.code(m), Some(0), "{logs}");
    assert_eq!(h.code(t), Some(0), "{logs}");
    let report = read_json(&dir.path().join("report.json"));
    assert_eq!(report["summary"]["complete"], true);
    assert_eq!(node_ks(&report), (0..150).collect::<Vec<u64>>());
    assert_no_panic(&logs);
}

#[test]
fn monitor_killed_mid_run_lets_guidance_and_truth_exit() {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("killmon");
    let mut h = Harness::new(Duration::from_secs(40));
    let (m, g, t) = start_three(&mut h, &run, dir.path(), "8000", &[]);
    wait_rows(&mut h, m, 1, Duration::from_secs(20));
    h.kill(m);
    let killed_at = Instant::now();
    h.wait_all(Duration::from_secs(25));
    let logs = h.logs();
    // Guidance checks the monitor every 250 ms; truth finishes its (short) Monte
    // Carlo (a restarted monitor could still use the history), then finds the monitor
    // gone instead of waiting for RUN_OVER.
    assert_eq!(h.code(g), Some(EXIT_PEER_DIED), "{logs}");
    assert_eq!(h.code(t), Some(EXIT_PEER_DIED), "{logs}");
    assert!(
        h.exited_at(g) - killed_at < Duration::from_secs(2),
        "{logs}"
    );
    assert!(
        h.exited_at(t) - killed_at < Duration::from_secs(15),
        "{logs}"
    );
    for p in [g, t] {
        assert!(
            h.log(p).contains("before announcing the end of the run"),
            "{logs}"
        );
    }
    assert!(
        !logs.contains("no end of run announced"),
        "someone waited for its timeout:\n{logs}"
    );
    assert!(!dir.path().join("report.json").exists());
    assert_no_panic(&logs);
}

#[test]
fn a_restarted_truth_completes_the_run_without_duplicates() {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("restart");
    let mut h = Harness::new(Duration::from_secs(50));
    let grace = ["--restart-grace", "20"];
    let (m, g, t1) = start_three(&mut h, &run, dir.path(), SLOW_PARTICLES, &grace);
    wait_rows(&mut h, m, 3, Duration::from_secs(30));
    h.kill(t1);
    // The monitor leaves the partial report on disk at once, then waits.
    let report_path = dir.path().join("report.json");
    h.wait_file(&report_path, Duration::from_secs(3));
    let partial = read_json(&report_path);
    let before = node_ks(&partial);
    check_partial(&partial);
    assert!(before.len() >= 3);
    // A new producer (new producer id), fast this time; it repeats the first nodes.
    let t2 = truth(&mut h, &run, &["--threads", "1", "--particles", "1000"]);
    h.wait_all(Duration::from_secs(30));
    let logs = h.logs();
    assert_eq!(h.code(m), Some(0), "{logs}");
    assert_eq!(h.code(t2), Some(0), "{logs}");
    assert_eq!(h.code(g), Some(0), "{logs}");
    let report = read_json(&report_path);
    let s = &report["summary"];
    assert_eq!(s["complete"], true, "{s}");
    assert_eq!(u64s(&s["missing_nodes"]), Vec::<u64>::new());
    assert_eq!(s["rejected"].as_array().unwrap().len(), 0, "{s}");
    // Every node exactly once, in order; those of the first producer were kept.
    assert_eq!(node_ks(&report), (0..150).collect::<Vec<u64>>());
    for (i, k) in before.iter().enumerate() {
        assert_eq!(
            report["nodes"][*k as usize], partial["nodes"][i],
            "node {k} changed after the restart"
        );
    }
    assert!(
        h.log(m)
            .contains("repeated node(s) from a restarted producer ignored"),
        "{logs}"
    );
    assert_no_panic(&logs);
}

#[test]
fn lonely_truth_and_monitor_time_out_naming_what_they_awaited() {
    let dir = tempfile::tempdir().unwrap();
    let (run_t, run_m) = (unique_run("lonelytruth"), unique_run("lonelymon"));
    let mut h = Harness::new(Duration::from_secs(15));
    let started = Instant::now();
    let t = truth(&mut h, &run_t, &["--timeout", "1"]);
    let m = monitor(&mut h, &run_m, dir.path(), &["--timeout", "1"]);
    h.wait_all(Duration::from_secs(10));
    let logs = h.logs();
    assert_eq!(h.code(t), Some(EXIT_TIMEOUT), "{logs}");
    assert!(
        h.log(t).contains(&format!("klguard/{run_t}/plan")),
        "{logs}"
    );
    assert!(h.exited_at(t) - started < Duration::from_secs(5), "{logs}");
    assert_eq!(h.code(m), Some(EXIT_TIMEOUT), "{logs}");
    assert!(h.log(m).contains("waiting for the plan"), "{logs}");
    assert!(!dir.path().join("report.json").exists());
    assert_no_panic(&logs);
}
