//! Run identity, with the real binaries: a run id is claimed by one run at a time
//! (two launchers started together: one runs, the other is refused at once and the
//! first is unaffected; a second process of a role started by hand is refused too; a
//! stopped process of an earlier launch keeps its id from a new launch),
//! and messages or events from a process that is not this run's named peer (another
//! launch's token, a producer that sent nothing, forged FAILED and RUN_OVER events)
//! neither end nor fail the run; the refused messages are counted in the report.

use std::time::{Duration, Instant};

use klguard_ipc::messages::{control_kind, role_code, Control, EndOfStream};
use klguard_ipc::{Endpoint, Event, Role, RunId};

use crate::harness::{Harness, P};
use crate::peer::{receive_plan, stats_like_plan, Probe};
use crate::support::*;

/// Status of a process refused because the run id is in use (ipc/README.md).
const EXIT_IN_USE: i32 = 6;

/// Two launchers with the same run id, started together: exactly one runs to a
/// complete report; the other exits at once, naming the id in use, and writes nothing.
#[test]
fn a_second_run_with_an_id_in_use_is_refused_and_the_first_is_unaffected() {
    let run = unique_run("same");
    let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
    let s = scenario();
    let s = s.to_str().unwrap();
    let mut g = Harness::new(Duration::from_secs(60));
    let ids: Vec<P> = dirs
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let out = d.path().join("out");
            let out = out.to_str().unwrap().to_string();
            g.spawn(
                &format!("launcher{i}"),
                LAUNCHER,
                &["run", "--scenario", s, "--out", &out, "--run-id", &run],
            )
        })
        .collect();
    g.wait_all(Duration::from_secs(50));
    let codes: Vec<Option<i32>> = ids.iter().map(|&i| g.code(i)).collect();
    let winner = codes.iter().position(|c| *c == Some(0));
    let Some(w) = winner else {
        panic!("no launcher succeeded: {codes:?}\n{}", g.logs())
    };
    let l = 1 - w;
    assert_eq!(codes[l], Some(EXIT_IN_USE), "{}", g.logs());
    let loser = g.log(ids[l]);
    assert!(
        loser.contains(&format!("run id {run} is in use")),
        "the refusal does not say so:\n{loser}"
    );
    assert_no_panic(&loser);
    assert!(
        !dirs[l].path().join("out").exists(),
        "the refused run wrote output: {:?}",
        files_in(&dirs[l].path().join("out"))
    );
    let report = read_json(&dirs[w].path().join("out/report.json"));
    assert_eq!(report["summary"]["complete"], true);
    assert_eq!(report["run_id"], run.as_str());
    assert_eq!(node_ks(&report), (0..150).collect::<Vec<u64>>());
    assert_eq!(report["summary"]["rejected"].as_array().unwrap().len(), 0);
}

/// Started by hand: a second monitor of a running run's id is refused at once (it
/// would otherwise write a report of the first run's data) and the run completes.
#[test]
fn a_second_process_of_a_role_is_refused() {
    let run = unique_run("dup");
    let dir = tempfile::tempdir().unwrap();
    let other = tempfile::tempdir().unwrap();
    let (d, o) = (dir.path().to_str().unwrap(), other.path().to_str().unwrap());
    let s = scenario();
    let s = s.to_str().unwrap();
    let mut g = Harness::new(Duration::from_secs(60));
    let m = g.spawn(
        "monitor",
        MONITOR,
        &["--run-id", &run, "--scenario", s, "--out", d],
    );
    let probe = Probe::new(&run);
    g.wait_until("the first monitor's claim", Duration::from_secs(10), |_| {
        probe.claimed(Role::Monitor)
    });
    assert!(probe.alive(Role::Monitor), "{}", g.logs());
    let m2 = g.spawn(
        "monitor2",
        MONITOR,
        &["--run-id", &run, "--scenario", s, "--out", o],
    );
    let t0 = Instant::now();
    let st = g.wait_exit(m2, Duration::from_secs(10));
    assert_eq!(st.code(), Some(EXIT_IN_USE), "{}", g.logs());
    assert!(t0.elapsed() < Duration::from_secs(5), "not at once");
    let log = g.log(m2);
    assert!(
        log.contains("is in use") && log.contains(&format!("klguard/{run}/monitor")),
        "{log}"
    );
    let gd = g.spawn(
        "guidance",
        GUIDANCE,
        &["--scenario", s, "--run-id", &run, "--out", d],
    );
    let t = g.spawn("truth", TRUTH, &["--run-id", &run]);
    g.wait_all(Duration::from_secs(40));
    for i in [m, gd, t] {
        assert_eq!(g.code(i), Some(0), "{}", g.logs());
    }
    assert_eq!(
        read_json(&dir.path().join("report.json"))["summary"]["complete"],
        true
    );
    assert!(!other.path().join("report.json").exists());
}

/// A stray process of the same user writes into a running run: forged FAILED and
/// RUN_OVER events, a RUN_OVER message and statistics of another launch (wrong
/// token), end markers of another launch and of a producer that sent nothing. The
/// run completes as if nothing had happened; the refused messages are counted.
#[test]
fn stray_messages_and_events_neither_end_nor_fail_the_run() {
    let run = unique_run("stray");
    let rid = RunId::new(&run).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let s = scenario();
    let s = s.to_str().unwrap();
    let mut g = Harness::new(Duration::from_secs(90));
    let m = g.spawn(
        "monitor",
        MONITOR,
        &["--run-id", &run, "--scenario", s, "--out", d],
    );
    // Enough particles that the Monte Carlo lasts while the strays arrive.
    let gd = g.spawn(
        "guidance",
        GUIDANCE,
        &[
            "--scenario",
            s,
            "--run-id",
            &run,
            "--out",
            d,
            "--particles",
            "60000",
        ],
    );
    let t = g.spawn("truth", TRUTH, &["--run-id", &run]);

    let stray = Endpoint::new(&rid, Role::Launcher).unwrap();
    let events = stray.events().unwrap();
    let plan = receive_plan(&stray, &events, Duration::from_secs(20));
    let token = plan.nodes[0].run_token;
    let stats = stray.stats_publisher().unwrap();
    let end = stray.end_publisher().unwrap();
    let control = stray.control_publisher().unwrap();
    for e in [Event::RunOver, Event::TruthFailed, Event::MonitorFailed] {
        events.notify(e).unwrap();
    }
    let mut over = Control::zeroed();
    over.run_id = rid.to_bytes();
    over.run_token = token ^ 1;
    over.sender = role_code::MONITOR;
    over.kind = control_kind::RUN_OVER;
    control.send_copy(over).unwrap();
    events.notify(Event::RunOver).unwrap();
    let mut stale = stats_like_plan(&rid, 0x5747, 60000, &plan.nodes[5]);
    stale.run_token ^= 1;
    stats.send_copy(stale).unwrap();
    events.notify(Event::Stats).unwrap();
    let mut eos = EndOfStream::zeroed();
    eos.run_id = rid.to_bytes();
    eos.run_token = token ^ 1;
    eos.producer_id = 0x5747;
    end.send_copy(eos).unwrap();
    eos.run_token = token;
    end.send_copy(eos).unwrap();
    events.notify(Event::EndOfStream).unwrap();
    // Nothing ended: all three are still at work a liveness period later (the wait
    // reaps whoever exits meanwhile).
    let later = Instant::now() + Duration::from_millis(600);
    g.wait_until("a liveness period", Duration::from_secs(1), |_| {
        Instant::now() >= later
    });
    for p in [m, gd, t] {
        assert_eq!(g.status(p), None, "{} ended\n{}", g.name(p), g.logs());
    }
    g.wait_all(Duration::from_secs(80));
    for p in [m, gd, t] {
        assert_eq!(g.code(p), Some(0), "{}", g.logs());
        assert_no_panic(&g.log(p));
    }
    let report = read_json(&dir.path().join("report.json"));
    assert_eq!(report["summary"]["complete"], true);
    assert_eq!(node_ks(&report), (0..150).collect::<Vec<u64>>());
    let rejected: Vec<(Option<u64>, String)> = report["summary"]["rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["k"].as_u64(), r["field"].as_str().unwrap().to_string()))
        .collect();
    let mut want = vec![
        (Some(5), "run_token".to_string()),
        (None, "run_token".to_string()),
        (None, "producer_id".to_string()),
    ];
    let mut got = rejected.clone();
    got.sort();
    want.sort();
    assert_eq!(got, want, "{rejected:?}");
    assert!(
        g.log(gd).contains("control message refused"),
        "{}",
        g.log(gd)
    );
}

/// A stopped (SIGSTOP) truth simulator of an earlier launch still holds the run id:
/// a new launch on that id fails at once naming it, instead of taking in the stopped
/// process's statistics (whose token is the earlier launch's in any case).
#[test]
fn a_stopped_truth_of_an_earlier_launch_cannot_join_a_new_one() {
    let run = unique_run("stopped");
    let first = tempfile::tempdir().unwrap();
    let second = tempfile::tempdir().unwrap();
    let d = first.path().to_str().unwrap();
    let s = scenario();
    let s = s.to_str().unwrap();
    let mut g = Harness::new(Duration::from_secs(90));
    let m = g.spawn(
        "monitor",
        MONITOR,
        &["--run-id", &run, "--scenario", s, "--out", d],
    );
    let gd = g.spawn(
        "guidance",
        GUIDANCE,
        &[
            "--scenario",
            s,
            "--run-id",
            &run,
            "--out",
            d,
            "--particles",
            "100000",
        ],
    );
    let t = g.spawn("truth", TRUTH, &["--run-id", &run]);
    // The monitor's first verdict: statistics are flowing.
    wait_rows(&mut g, m, 1, Duration::from_secs(30));
    g.signal(t, libc::SIGSTOP);
    // The earlier launch's guidance and monitor are gone; only the stopped truth holds
    // the id.
    g.kill_together(&[gd, m]);
    g.wait_exit(gd, Duration::from_secs(5));
    g.wait_exit(m, Duration::from_secs(5));
    let out = second.path().join("out");
    let l = g.spawn(
        "launcher",
        LAUNCHER,
        &[
            "run",
            "--scenario",
            s,
            "--out",
            out.to_str().unwrap(),
            "--run-id",
            &run,
        ],
    );
    let t0 = Instant::now();
    let st = g.wait_exit(l, Duration::from_secs(30));
    assert_eq!(st.code(), Some(EXIT_IN_USE), "{}", g.logs());
    assert!(t0.elapsed() < Duration::from_secs(15), "{:?}", t0.elapsed());
    let log = g.log(l);
    assert!(
        log.contains("is in use") && log.contains(&format!("pid {}", g.pid(t))),
        "the refusal does not name the stopped process:\n{log}"
    );
    assert!(
        log.contains("klguard-truth (exit status 6)"),
        "the launcher does not name the refused child:\n{log}"
    );
    assert!(!out.join("report.json").exists(), "a report was written");
}
