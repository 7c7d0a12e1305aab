//! Runs stopped from outside and peers lost under the launcher: Ctrl-C (SIGINT to the
//! process group, as a terminal sends it), SIGTERM to the launcher alone and `timeout
//! N klguard run`, each ending every process within 2 s with the signal's status and a
//! partial report, and leaving nothing of the run in iceoryx2; output piped into
//! `head`; a SIGKILLed launcher whose children end by themselves; guidance killed
//! after its plan, the monitor killed, and a truth simulator killed after the
//! complete report, each judged as the report says.

use std::time::{Duration, Instant};

use crate::harness::Harness;
use crate::support::*;

/// Enough particles that the run is mid-stream after the monitor's first rows
/// (about 20 ms per node on one thread).
const SLOW: [&str; 4] = ["--particles", "100000", "--threads", "1"];

/// Whether `pid` runs no more (gone, or a zombie: its parent did not reap it yet).
fn gone(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).map_or(true, |s| {
        s.rsplit(')')
            .next()
            .unwrap_or("")
            .trim_start()
            .starts_with('Z')
    })
}

/// The three children of a launcher, once the monitor's rows flow.
fn children_of(h: &Harness, l: crate::harness::P) -> Vec<i32> {
    let mut pids = Vec::new();
    for name in ["klguard-monitor", "klguard-guidance", "klguard-truth"] {
        let found = children_named(h.pid(l), name);
        assert_eq!(found.len(), 1, "{name} under the launcher: {found:?}");
        pids.extend(found);
    }
    pids
}

/// Files a stopped run must not leave: temporaries of the atomic writes.
fn temporaries(dir: &std::path::Path) -> Vec<String> {
    files_in(dir)
        .into_iter()
        .filter(|f| f.starts_with(".tmp") || f.ends_with(".tmp"))
        .collect()
}

/// Stop a mid-stream run with `sig`, sent to the launcher's whole process group
/// (Ctrl-C) or to the launcher alone (`kill`): every process is gone within 2 s, the
/// launcher exits 128 + sig, the monitor's partial report holds the nodes it had.
fn stop_mid_run(sig: i32, group: bool) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("stop");
    let mut h = Harness::new(Duration::from_secs(60));
    let l = launch(&mut h, None, &run, &out, &SLOW);
    let rows = wait_rows(&mut h, l, 3, Duration::from_secs(40));
    let kids = children_of(&h, l);
    let t0 = Instant::now();
    if group {
        // SAFETY: kill(2) on the process group the harness made for this launcher.
        assert_eq!(unsafe { libc::kill(-h.pid(l), sig) }, 0);
    } else {
        h.signal(l, sig);
    }
    let st = h.wait_exit(l, Duration::from_secs(10));
    let took = h.exited_at(l) - t0;
    let log = h.log(l);
    assert_eq!(st.code(), Some(128 + sig), "{log}");
    assert!(
        took < Duration::from_secs(2),
        "the launcher took {took:?}\n{log}"
    );
    for pid in &kids {
        assert!(
            gone(*pid),
            "child {pid} still runs after the launcher\n{log}"
        );
    }
    let name = if sig == libc::SIGINT {
        "SIGINT"
    } else {
        "SIGTERM"
    };
    assert!(
        log.contains(&format!("run {run} stopped by {name}")),
        "{log}"
    );
    for child in ["klguard-monitor", "klguard-guidance", "klguard-truth"] {
        assert!(
            log.contains(&format!("{child}: error: stopped by {name}")),
            "{child} did not stop by itself:\n{log}"
        );
    }
    let report = read_json(&out.join("report.json"));
    check_partial(&report);
    let ks = node_ks(&report);
    assert!(
        rows.iter().all(|k| ks.contains(k)),
        "{rows:?} not in {ks:?}"
    );
    assert!(out.join("figdata.json").exists());
    assert_eq!(temporaries(&out), Vec::<String>::new());
    assert_eq!(run_leftovers(&run), Vec::<String>::new(), "{log}");
    assert_no_panic(&log);
}

#[test]
fn ctrl_c_stops_every_process_within_2_s_with_a_partial_report() {
    stop_mid_run(libc::SIGINT, true);
}

#[test]
fn sigterm_to_the_launcher_alone_is_forwarded_and_ends_the_run_within_2_s() {
    stop_mid_run(libc::SIGTERM, false);
}

/// `timeout 4 klguard run ...` of a run that needs longer: timeout's SIGTERM ends
/// it within 2 s, `timeout` exits 124, the monitor's partial report is there.
#[test]
fn timeout_n_klguard_run_ends_with_a_partial_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("timeout");
    let mut h = Harness::new(Duration::from_secs(60));
    let sc = scenario();
    let mut args = vec![
        "4",
        LAUNCHER,
        "run",
        "--scenario",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        &run,
    ];
    // Ten times the particles of SLOW: minutes of Monte Carlo.
    args.extend(["--particles", "1000000", "--threads", "1"]);
    let t = h.spawn("timeout", "timeout", &args);
    let started = Instant::now();
    let st = h.wait_exit(t, Duration::from_secs(30));
    let log = h.log(t);
    assert_eq!(st.code(), Some(124), "{log}");
    assert!(
        started.elapsed() < Duration::from_secs(4 + 2),
        "{:?}\n{log}",
        started.elapsed()
    );
    assert!(log.contains("stopped by SIGTERM"), "{log}");
    // Planned and started within 4 s on a loaded machine, or stopped before: either
    // way nothing of the run stays, and a report is a partial one.
    if out.join("report.json").exists() {
        check_partial(&read_json(&out.join("report.json")));
    }
    assert_eq!(temporaries(&out), Vec::<String>::new());
    assert_eq!(run_leftovers(&run), Vec::<String>::new(), "{log}");
    assert_no_panic(&log);
}

/// `klguard run ... 2>&1 | head -3`: the launcher's stderr closes after three lines;
/// it neither panics nor stops the run, which completes (status 0, complete report).
#[test]
fn output_piped_into_head_loses_lines_not_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("head");
    let mut h = Harness::new(Duration::from_secs(60));
    let sc = scenario();
    let script = format!(
        "'{LAUNCHER}' run --scenario '{}' --out '{}' --run-id {run} --particles 1000 \
         2>&1 | head -3; echo \"statuses ${{PIPESTATUS[*]}}\"",
        sc.display(),
        out.display()
    );
    let b = h.spawn("bash", "bash", &["-c", &script]);
    h.wait_exit(b, Duration::from_secs(40));
    let log = h.log(b);
    assert_eq!(log.lines().count(), 4, "{log}");
    assert!(log.contains("statuses 0 0"), "{log}");
    check_complete_report(&out, &run);
}

/// A SIGKILLed launcher cannot forward anything: its children get SIGTERM from the
/// kernel (PR_SET_PDEATHSIG) and end within 2 s, the monitor with its partial report.
#[test]
fn a_sigkilled_launcher_leaves_no_child_behind() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("killlaunch");
    let mut h = Harness::new(Duration::from_secs(60));
    let l = launch(&mut h, None, &run, &out, &SLOW);
    wait_rows(&mut h, l, 3, Duration::from_secs(40));
    let kids = children_of(&h, l);
    h.kill(l);
    let t0 = Instant::now();
    h.wait_until(
        "the launcher's children to end",
        Duration::from_secs(10),
        |_| kids.iter().all(|p| gone(*p)),
    );
    let took = t0.elapsed();
    assert!(took < Duration::from_secs(2), "{took:?}\n{}", h.logs());
    check_partial(&read_json(&out.join("report.json")));
    assert_eq!(temporaries(&out), Vec::<String>::new());
}

/// Under the launcher, guidance SIGKILLed once truth and monitor hold its plan: the
/// run completes and the launcher exits 0, naming guidance's end as after the fact.
#[test]
fn under_the_launcher_guidance_killed_after_its_plan_does_not_stop_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("lguid");
    let mut h = Harness::new(Duration::from_secs(60));
    let l = launch(
        &mut h,
        None,
        &run,
        &out,
        &["--particles", "8000", "--threads", "1"],
    );
    wait_rows(&mut h, l, 1, Duration::from_secs(40));
    let g = children_named(h.pid(l), "klguard-guidance");
    assert_eq!(g.len(), 1);
    kill_grandchild(g[0]);
    let st = h.wait_exit(l, Duration::from_secs(40));
    let log = h.log(l);
    assert_eq!(st.code(), Some(0), "{log}");
    assert!(
        log.contains("after the complete report: klguard-guidance (killed by signal 9)"),
        "{log}"
    );
    assert!(!log.contains("stopped by the launcher"), "{log}");
    check_complete_report(&out, &run);
    assert_no_panic(&log);
}

/// Under the launcher, the monitor SIGKILLed mid-run: guidance and truth notice and
/// exit 3 with a message of their own (the launcher kills nobody), the launcher names
/// the monitor first, and nothing of the run stays in iceoryx2.
#[test]
fn under_the_launcher_a_killed_monitor_lets_the_others_end_by_themselves() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("lmon");
    let mut h = Harness::new(Duration::from_secs(60));
    let l = launch(&mut h, None, &run, &out, &SLOW);
    wait_rows(&mut h, l, 3, Duration::from_secs(40));
    let m = children_named(h.pid(l), "klguard-monitor");
    assert_eq!(m.len(), 1);
    kill_grandchild(m[0]);
    let t0 = Instant::now();
    let st = h.wait_exit(l, Duration::from_secs(20));
    let log = h.log(l);
    assert_eq!(st.code(), Some(EXIT_PEER_DIED), "{log}");
    assert!(
        h.exited_at(l) - t0 < Duration::from_secs(4),
        "{:?}\n{log}",
        h.exited_at(l) - t0
    );
    let last = log
        .lines()
        .rev()
        .find(|l| l.contains("failed"))
        .unwrap_or("");
    assert!(
        last.contains("failed: klguard-monitor (killed by signal 9)"),
        "{log}"
    );
    assert!(!log.contains("stopped by the launcher"), "{log}");
    for child in ["klguard-guidance", "klguard-truth"] {
        assert!(
            log.lines().any(
                |l| l.starts_with(&format!("{child}: error: klguard-monitor"))
                    && l.contains("before announcing the end of the run")
            ),
            "{child} gave no message of its own:\n{log}"
        );
    }
    assert_eq!(run_leftovers(&run), Vec::<String>::new(), "{log}");
    assert_no_panic(&log);
}

/// Under the launcher, the truth simulator SIGKILLed after the monitor wrote its
/// complete report (stopped first, so that it cannot hear the end of the run): the
/// launcher's status is the report's, 0, and the kill is named after the fact.
#[test]
fn a_truth_killed_after_the_complete_report_leaves_the_run_complete() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("ltruth");
    let mut h = Harness::new(Duration::from_secs(60));
    let l = launch(
        &mut h,
        None,
        &run,
        &out,
        &["--particles", "4000", "--threads", "1"],
    );
    h.wait_line(l, "`nodes published`", Duration::from_secs(40), |s| {
        s.starts_with("klguard-truth:") && s.contains("nodes published")
    });
    let t = children_named(h.pid(l), "klguard-truth");
    assert_eq!(t.len(), 1);
    // SAFETY: kill(2) on the launcher's live child found just above.
    assert_eq!(unsafe { libc::kill(t[0], libc::SIGSTOP) }, 0);
    h.wait_line(l, "the monitor's report", Duration::from_secs(40), |s| {
        s.starts_with("klguard-monitor: report written")
    });
    kill_grandchild(t[0]);
    let st = h.wait_exit(l, Duration::from_secs(20));
    let log = h.log(l);
    assert_eq!(st.code(), Some(0), "{log}");
    assert!(
        log.contains("after the complete report: klguard-truth (killed by signal 9)"),
        "{log}"
    );
    let report = check_complete_report(&out, &run);
    assert_eq!(report["summary"]["complete"], true);
    assert_no_panic(&log);
}

/// A run stopped while guidance plans, in the directory of an earlier complete run:
/// none of the earlier run's outputs stays beside the stopped run's; and `klguard
/// report` refuses a report.json and a figdata.json of two different runs.
#[test]
fn a_failed_run_leaves_no_earlier_report_and_two_runs_files_are_not_mixed() {
    let dir = tempfile::tempdir().unwrap();
    let (out, other) = (dir.path().join("out"), dir.path().join("other"));
    let mut h = Harness::new(Duration::from_secs(90));
    let fast = ["--particles", "1000"];
    for (o, tag) in [(&out, "first"), (&other, "other")] {
        let run = unique_run(tag);
        let l = launch(&mut h, None, &run, o, &fast);
        assert_eq!(
            h.wait_exit(l, Duration::from_secs(40)).code(),
            Some(0),
            "{}",
            h.logs()
        );
        check_complete_report(o, &run);
    }
    // figdata.json of another run beside this report.json: refused by name.
    std::fs::copy(other.join("figdata.json"), out.join("figdata.json")).unwrap();
    let r = h.run(
        "report",
        LAUNCHER,
        &["report", out.to_str().unwrap()],
        Duration::from_secs(30),
    );
    let log = h.log(r);
    assert_eq!(h.code(r), Some(EXIT_FAILURE), "{log}");
    assert!(
        log.contains("figdata.json") && log.contains("different runs"),
        "{log}"
    );

    let first_token = read_json(&out.join("plan.json"))["settings"]["run_token"].clone();
    assert!(first_token.is_string(), "{first_token}");
    // Age every output of the first run: one left behind is then told by its time from
    // one the second run wrote, whichever it is.
    let aged = std::time::UNIX_EPOCH + Duration::from_secs(86_400);
    for name in files_in(&out) {
        let f = std::fs::File::open(out.join(&name)).unwrap();
        f.set_modified(aged).unwrap();
    }
    // A second run into `out`, stopped while it plans (slow, so that a late stop
    // still finds it running).
    let run = unique_run("second");
    let l = launch(&mut h, None, &run, &out, &SLOW);
    h.wait_line(l, "guidance planning", Duration::from_secs(30), |s| {
        s.starts_with("klguard-guidance:") && s.contains("planning")
    });
    h.signal(l, libc::SIGTERM);
    assert_eq!(
        h.wait_exit(l, Duration::from_secs(10)).code(),
        Some(143),
        "{}",
        h.logs()
    );
    // On a loaded machine the plan can be written before the stop arrives, and the
    // monitor then writes its partial report: whatever is there is the second run's.
    let left = files_in(&out);
    for name in &left {
        let modified = std::fs::metadata(out.join(name))
            .unwrap()
            .modified()
            .unwrap();
        assert_ne!(modified, aged, "{name} of the first run left: {left:?}");
    }
    for (file, token) in [
        ("plan.json", &["settings", "run_token"][..]),
        ("report.json", &["run_token"][..]),
        ("figdata.json", &["run_token"][..]),
    ] {
        if left.contains(&file.to_string()) {
            let json = read_json(&out.join(file));
            let t = token.iter().fold(&json, |v, k| &v[*k]);
            assert!(t.is_string() && t != &first_token, "{file}: token {t}");
        }
    }
    if left.contains(&"report.json".to_string()) {
        let report = read_json(&out.join("report.json"));
        assert_eq!(report["run_id"], run.as_str(), "{}", report["summary"]);
        assert_eq!(
            report["summary"]["complete"], false,
            "{}",
            report["summary"]
        );
    }
    assert_eq!(temporaries(&out), Vec::<String>::new());
}

/// A fast-failing loop on one run id (guidance fails at once, the launcher stops the
/// others, again and again) never leaves the id unusable: every run fails for its
/// own reason, the others end by the launcher's SIGTERM (none is SIGKILLed while it
/// may be creating a service), a good run on the id then completes, and nothing of
/// it stays behind.
#[test]
fn a_fast_failing_loop_on_one_run_id_leaves_it_usable() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("diverges.toml");
    let text = paper_scenario_text().replace(
        "initial_state = [0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0]",
        "initial_state = [0.77819, 0.0, 0.0, 0.0, 3.0, 0.0]",
    );
    assert!(text.contains("3.0, 0.0]"));
    std::fs::write(&bad, text).unwrap();
    let run = unique_run("fastfail");
    let out = dir.path().join("out");
    let mut h = Harness::new(Duration::from_secs(120));
    for i in 0..6 {
        let l = launch(&mut h, Some(&bad), &run, &out, &[]);
        let st = h.wait_exit(l, Duration::from_secs(30));
        let log = h.log(l);
        assert_eq!(st.code(), Some(EXIT_FAILURE), "run {i}:\n{log}");
        assert!(log.contains("did not converge"), "run {i}:\n{log}");
        for stale in ["HangsInCreation", "IsMarkedForDestruction", "is in use"] {
            assert!(!log.contains(stale), "run {i}: {stale}\n{log}");
        }
        assert!(!log.contains("killed by signal 9"), "run {i}:\n{log}");
    }
    let l = launch(&mut h, None, &run, &out, &["--particles", "1000"]);
    assert_eq!(
        h.wait_exit(l, Duration::from_secs(40)).code(),
        Some(0),
        "{}",
        h.logs()
    );
    check_complete_report(&out, &run);
    assert_eq!(run_leftovers(&run), Vec::<String>::new());
    assert_no_panic(&h.logs());
}
