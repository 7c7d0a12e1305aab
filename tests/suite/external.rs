//! Simulators of the user's: `klguard run --truth-cmd` (the Python example in place of
//! klguard-truth; a command that shows what it was given and fails; one that cannot
//! start), and what the monitor tells the author of a simulator that gets the contract
//! wrong: started on another run id, statistics of another launch, alive but silent,
//! refusals of each kind of message and the arrivals counted apart, a service created
//! with other settings, a FAILED event and an exit without an end marker. The test
//! plays the misbehaving simulator itself (`peer`) where a message must be written by
//! hand.

use std::path::Path;
use std::time::Duration;

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use klguard_ipc::messages::{EndOfStream, SnapshotHeader, SnapshotPoint};
use klguard_ipc::services::{qos, service_name};
use klguard_ipc::{Endpoint, Event, Role, RunId};

use crate::harness::{Harness, P};
use crate::peer::{receive_plan, stats_like_plan};
use crate::python;
use crate::support::*;

const PARTICLES: u64 = 1000;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The run token the launcher announced (`run R (token T): ...`).
fn launch_token(h: &Harness, p: P) -> String {
    let log = h.log(p);
    let line = log
        .lines()
        .find(|l| l.starts_with("klguard: run ") && l.contains("(token "))
        .unwrap_or_else(|| panic!("no token line\n{log}"));
    let at = line.find("(token ").unwrap() + "(token ".len();
    line[at..at + 16].to_string()
}

/// The Python simulator as `--truth-cmd`, its run id substituted into its words and its
/// token taken from its environment: the run completes with the Python statistics.
#[test]
fn the_launcher_runs_the_python_simulator_given_as_truth_cmd() {
    let py = python::require();
    let sim = python::example_dir().join("truth_sim.py");
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("pycmd");
    let cmd = format!("'{py}' '{}' --run-id $KLGUARD_RUN_ID", sim.display());
    let mut h = Harness::new(Duration::from_secs(120));
    let l = launch(
        &mut h,
        None,
        &run,
        dir.path(),
        &["--particles", &PARTICLES.to_string(), "--truth-cmd", &cmd],
    );
    let st = h.wait_exit(l, Duration::from_secs(100));
    let log = h.log(l);
    assert!(st.success(), "{}", h.logs());
    let token = launch_token(&h, l);
    // Relayed with the launcher's prefix; the token is the one in its environment.
    assert!(
        log.contains("truth-cmd: truth_sim.py: plan received after")
            && log.contains(&format!("run token {token} (the one given)")),
        "{log}"
    );
    assert!(
        log.contains("truth simulator: `") && log.contains("in place of klguard-truth"),
        "{log}"
    );
    assert!(
        !log.contains("klguard-truth:"),
        "klguard-truth ran too:\n{log}"
    );
    let report = check_complete_report(dir.path(), &run);
    // The Python statistics: floors of 1000 particles ((n + n(n+1)/2)/(2N) with n = 6),
    // and a surrogate KLD of the size python_truth measures (largest node 0.11 to 0.17
    // for both simulators), far below a nat (a simulator ignoring the gains gives
    // thousands). Near a close perilune (the NRHO) the truth itself leaves the
    // Gaussian family and the surrogate passes a nat there too, for klguard's truth as
    // for this one, but it stays below that node's smallest KLD bound.
    let floor = 27.0 / (2.0 * PARTICLES as f64);
    for n in report["nodes"].as_array().unwrap() {
        let (d, fl) = (f(&n["kld_surrogate"]), f(&n["kld_floor"]));
        assert!((fl - floor).abs() < 0.02 * floor, "floor {fl}");
        let bound = n["kld_bound"]
            .as_array()
            .unwrap()
            .iter()
            .map(f)
            .fold(f64::INFINITY, f64::min);
        let ceiling = bound.max(1.0);
        assert!(
            (0.0..ceiling).contains(&d),
            "node {}: surrogate {d}, ceiling {ceiling}",
            n["k"]
        );
    }
}

/// A command sees the run's values in its words and its environment; its failure
/// stops the run and is named first, under the launcher's name for it.
#[test]
fn a_truth_cmd_gets_the_runs_values_and_its_failure_is_named_first() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("shcmd");
    // `$KLGUARD_...` is replaced by the launcher; `$$KLGUARD_...` reaches sh as
    // `$KLGUARD_...`, which sh expands from the environment.
    let cmd = "sh -c 'echo words $KLGUARD_RUN_ID $KLGUARD_RUN_TOKEN ${KLGUARD_OUT} >&2; \
               echo env $$KLGUARD_RUN_ID $$KLGUARD_RUN_TOKEN $$KLGUARD_SCENARIO $$KLGUARD_OUT >&2; \
               exit 1'";
    let mut h = Harness::new(Duration::from_secs(60));
    let l = launch(&mut h, None, &run, &out, &["--truth-cmd", cmd]);
    let st = h.wait_exit(l, Duration::from_secs(40));
    let log = h.log(l);
    assert_eq!(st.code(), Some(EXIT_FAILURE), "{}", h.logs());
    let token = launch_token(&h, l);
    let out_abs = s(&out);
    let scenario_abs = scenario();
    assert!(
        log.contains(&format!("truth-cmd: words {run} {token} {out_abs}\n")),
        "{log}"
    );
    assert!(
        log.contains(&format!(
            "truth-cmd: env {run} {token} {} {out_abs}\n",
            scenario_abs.display()
        )),
        "{log}"
    );
    let verdict = log
        .lines()
        .find(|l| l.contains(&format!("run {run} failed: ")))
        .unwrap_or_else(|| panic!("no verdict\n{log}"));
    assert!(
        verdict.contains("failed: truth-cmd (exit status 1)"),
        "{verdict}"
    );
}

/// A command whose program cannot be found, or that names a variable the launcher
/// does not have, or comes with klguard-truth's `--threads`: refused before anything is
/// claimed or started; no output directory.
#[test]
fn a_truth_cmd_that_cannot_start_starts_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let mut h = Harness::new(Duration::from_secs(30));
    for (cmd, extra, wanted) in [
        (
            "no-such-simulator-klguard --run-id $KLGUARD_RUN_ID",
            None,
            "--truth-cmd: cannot run `no-such-simulator-klguard`: it was not found on PATH",
        ),
        (
            "sim --out $HOME",
            None,
            "`$HOME` is not one of the launcher's variables",
        ),
        ("sh", Some("--threads"), "cannot be used with"),
    ] {
        let run = unique_run("badcmd");
        let mut args = vec!["--truth-cmd", cmd];
        if let Some(e) = extra {
            args.extend([e, "2"]);
        }
        let l = launch(&mut h, None, &run, &out, &args);
        let st = h.wait_exit(l, Duration::from_secs(20));
        assert_eq!(st.code(), Some(2), "{cmd}: {}", h.logs());
        assert!(h.log(l).contains(wanted), "{cmd}: {}", h.log(l));
        assert!(!out.exists(), "{cmd}: an output directory was made");
    }
}

/// The monitor's error line (its last `error:` line).
fn monitor_error(h: &Harness, m: P) -> String {
    let log = h.log(m);
    log.lines()
        .rev()
        .find(|l| l.starts_with("klguard-monitor: error: "))
        .unwrap_or_else(|| panic!("no error line\n{log}"))
        .to_string()
}

/// A truth simulator started on another run id never shows up: the monitor's timeout
/// says no truth node of this run ever appeared, and which option to check.
#[test]
fn a_truth_simulator_on_another_run_id_is_named_as_never_seen() {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("wrongid");
    let mut h = Harness::new(Duration::from_secs(60));
    let m = monitor(&mut h, &run, dir.path(), &["--stall", "3"]);
    let _g = guidance(&mut h, &run, dir.path(), &["--particles", "1000"]);
    let _t = truth(&mut h, &format!("{run}-x"), &["--timeout", "30"]);
    let st = h.wait_exit(m, Duration::from_secs(40));
    assert_eq!(st.code(), Some(EXIT_TIMEOUT), "{}", h.logs());
    let e = monitor_error(&h, m);
    assert!(
        e.contains(&format!(
            "no truth node of run {run} ever appeared (looked for klguard/{run}/truth and \
             klguard/{run}/truth/<name>): is the truth simulator running, and with --run-id \
             {run}?"
        )),
        "{e}"
    );
    assert!(e.ends_with("missing nodes: 0-149"), "{e}");
}

/// Guidance and monitor of `run` with the monitor's `--stall` short; the test is the
/// truth simulator (node `klguard/R/truth`): its endpoint, events and the plan.
struct Played {
    h: Harness,
    m: P,
    dir: tempfile::TempDir,
    rid: RunId,
    ep: Endpoint,
    events: klguard_ipc::Events,
    plan: crate::peer::ReceivedPlan,
}

fn play_truth(tag: &str, stall: &str) -> Played {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run(tag);
    let mut h = Harness::new(Duration::from_secs(60));
    let m = monitor(&mut h, &run, dir.path(), &["--stall", stall]);
    let _g = guidance(&mut h, &run, dir.path(), &["--particles", "1000"]);
    let rid = RunId::new(&run).unwrap();
    let ep = Endpoint::new(&rid, Role::Truth).unwrap();
    let events = ep.events().unwrap();
    let plan = receive_plan(&ep, &events, Duration::from_secs(30));
    assert_eq!(plan.nodes.len(), 150);
    Played {
        h,
        m,
        dir,
        rid,
        ep,
        events,
        plan,
    }
}

/// What the monitor's timeout says of the test playing a live truth simulator.
fn still_alive(p: &Played) -> String {
    format!(
        "the truth simulator is still alive (klguard/{}/truth (pid {})) but sent nothing \
         valid for",
        p.rid,
        std::process::id()
    )
}

/// Wait until the monitor's stats subscriber exists (so that what is sent reaches it).
fn wait_for_subscriber(p: &mut Played) {
    let service = p.ep.stats_service().unwrap();
    p.h.wait_until(
        "the monitor's stats subscriber",
        Duration::from_secs(20),
        |_| service.dynamic_config().number_of_subscribers() >= 1,
    );
}

/// A whole stream under another launch's token, from a simulator that stays alive:
/// one log line at the first refusal, one summary line, and a timeout that says the
/// data arrived and was refused and that the simulator is still alive.
#[test]
fn statistics_of_another_launch_are_refused_in_one_line_and_the_timeout_says_so() {
    let mut p = play_truth("token", "3");
    wait_for_subscriber(&mut p);
    let stats = p.ep.stats_publisher().unwrap();
    for n in &p.plan.nodes {
        let mut m = stats_like_plan(&p.rid, 7, PARTICLES, n);
        m.run_token ^= 0x5a5a;
        stats.send_copy(m).unwrap();
    }
    p.events.notify(Event::Stats).unwrap();
    let st = p.h.wait_exit(p.m, Duration::from_secs(40));
    assert_eq!(st.code(), Some(EXIT_TIMEOUT), "{}", p.h.logs());
    let log = p.h.log(p.m);
    let refusals: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("rejected statistics message"))
        .collect();
    assert_eq!(refusals.len(), 1, "{log}");
    assert!(
        refusals[0].contains("node 0: field `run_token`")
            && refusals[0].contains("(further statistics messages refused for their `run_token` are counted, not logged)"),
        "{}",
        refusals[0]
    );
    assert!(
        log.contains(
            "150 statistics messages rejected for their `run_token` in all (the first: node 0"
        ),
        "{log}"
    );
    let e = monitor_error(&p.h, p.m);
    assert!(
        e.contains(
            "150 statistics messages arrived and were rejected (150 for `run_token`; the first: \
             statistics message: node 0: field `run_token`"
        ),
        "{e}"
    );
    assert!(e.contains(&still_alive(&p)), "{e}");
    let report = read_json(&p.dir.path().join("report.json"));
    let rejected = report["summary"]["rejected"].as_array().unwrap();
    assert_eq!(rejected.len(), 150);
    assert!(rejected
        .iter()
        .all(|r| r["message"] == "statistics message" && r["field"] == "run_token"));
}

/// A simulator that joined the run and sends nothing: the timeout names it alive.
#[test]
fn a_silent_live_simulator_is_named_alive_at_the_timeout() {
    let mut p = play_truth("silent", "2");
    let st = p.h.wait_exit(p.m, Duration::from_secs(40));
    assert_eq!(st.code(), Some(EXIT_TIMEOUT), "{}", p.h.logs());
    let e = monitor_error(&p.h, p.m);
    assert!(e.contains(&still_alive(&p)), "{e}");
    assert!(!e.contains("rejected"), "{e}");
    assert!(!e.contains("ever appeared"), "{e}");
}

/// One statistics message with a NaN, a snapshot of a node the plan did not ask for,
/// an end marker of a producer that sent nothing: each refused under its own kind;
/// the real end marker's count is compared with what arrived and what was refused.
#[test]
fn refusals_are_named_by_message_and_counted_apart_from_arrivals() {
    let mut p = play_truth("kinds", "20");
    wait_for_subscriber(&mut p);
    let stats = p.ep.stats_publisher().unwrap();
    let end = p.ep.end_publisher().unwrap();
    let snaps = p.ep.snapshot_publisher(4).unwrap();
    let h = p.plan.header;
    let asked = &h.snapshot_nodes[..h.snapshot_count as usize];
    let not_asked = (1..150u64).find(|k| !asked.contains(k)).unwrap();
    let mut sample = snaps.loan_slice_uninit(1).unwrap();
    *sample.user_header_mut() = SnapshotHeader {
        run_id: p.rid.to_bytes(),
        run_token: h.run_token,
        plan_version: h.plan_version,
        producer_id: 7,
        k: not_asked,
        count: 1,
    };
    sample
        .write_from_fn(|_| SnapshotPoint { r: [1.0, 0.0, 0.0] })
        .send()
        .unwrap();
    for n in &p.plan.nodes {
        let mut m = stats_like_plan(&p.rid, 7, PARTICLES, n);
        if n.k == 7 {
            m.mean[0] = f64::NAN;
        }
        stats.send_copy(m).unwrap();
    }
    let marker = |producer: u64| {
        let mut e = EndOfStream::zeroed();
        e.run_id = p.rid.to_bytes();
        e.run_token = h.run_token;
        e.producer_id = producer;
        e.nodes_sent = 150;
        e
    };
    end.send_copy(marker(99)).unwrap();
    end.send_copy(marker(7)).unwrap();
    stats.update_connections().unwrap();
    p.events.notify(Event::EndOfStream).unwrap();
    let st = p.h.wait_exit(p.m, Duration::from_secs(40));
    assert_eq!(
        st.code(),
        Some(klguard_ipc::ExitStatus::Incomplete.code()),
        "{}",
        p.h.logs()
    );
    let log = p.h.log(p.m);
    for line in [
        format!("rejected snapshot: node {not_asked}: field `k`"),
        "rejected statistics message: node 7: field `mean[0]`: NaN is not finite".to_string(),
        "rejected end marker: field `producer_id`: producer 99 sent no statistics".to_string(),
        "producer 7 says it sent 150 statistics messages: 150 arrived, 1 of them rejected (see above)"
            .to_string(),
    ] {
        assert!(log.contains(&line), "no `{line}` in\n{log}");
    }
    assert!(!log.contains("never arrived"), "{log}");
    let e = monitor_error(&p.h, p.m);
    assert!(
        e.ends_with("the statistics stream ended with nodes missing: 7"),
        "{e}"
    );
    let report = read_json(&p.dir.path().join("report.json"));
    let kinds: Vec<&str> = report["summary"]["rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["message"].as_str().unwrap())
        .collect();
    assert_eq!(kinds, ["snapshot", "statistics message", "end marker"]);
}

/// A stats service that another program created with a history of 16: the monitor
/// refuses to start, naming the settings, the values found, the contract's, and who
/// has the service open.
#[test]
fn a_service_created_with_other_settings_is_named_by_the_monitor() {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("qos");
    let rid = RunId::new(&run).unwrap();
    let ep = Endpoint::new(&rid, Role::Truth).unwrap();
    let name = ServiceName::new(&service_name(&rid, "stats")).unwrap();
    let _theirs = ep
        .node()
        .service_builder(&name)
        .publish_subscribe::<klguard_ipc::NodeStats>()
        .history_size(16)
        .subscriber_max_buffer_size(16)
        .enable_safe_overflow(false)
        .max_publishers(qos::MAX_PUBLISHERS)
        .max_subscribers(qos::MAX_SUBSCRIBERS)
        .max_nodes(qos::MAX_NODES)
        .create()
        .unwrap();
    let mut h = Harness::new(Duration::from_secs(30));
    let m = monitor(&mut h, &run, dir.path(), &[]);
    let st = h.wait_exit(m, Duration::from_secs(20));
    assert_eq!(st.code(), Some(EXIT_FAILURE), "{}", h.logs());
    let e = monitor_error(&h, m);
    assert!(
        e.contains(&format!(
            "open service klguard/{run}/stats: it exists with settings other than the \
             contract's (ipc/README.md section 3): history size 16 (the contract's: 1024), \
             subscriber max buffer size 16 (the contract's: 1024); open in klguard/{run}/truth \
             (pid {})",
            std::process::id()
        )),
        "{e}"
    );
}

/// A simulator that announces TRUTH_FAILED and exits without an end marker: the
/// monitor's reason names the event.
#[test]
fn a_failed_event_then_an_exit_is_named() {
    let mut p = play_truth("failed", "20");
    wait_for_subscriber(&mut p);
    {
        let stats = p.ep.stats_publisher().unwrap();
        for n in &p.plan.nodes[..10] {
            stats
                .send_copy(stats_like_plan(&p.rid, 7, PARTICLES, n))
                .unwrap();
        }
        p.events.notify(Event::Stats).unwrap();
        p.h.wait_until("10 verdict rows", Duration::from_secs(20), |h| {
            verdict_rows(&h.log(p.m)).len() >= 10
        });
        p.events.notify(Event::TruthFailed).unwrap();
    }
    // The "process" exits: its node goes with the endpoint.
    let Played {
        mut h,
        m,
        ep,
        events,
        ..
    } = p;
    drop(events);
    drop(ep);
    let st = h.wait_exit(m, Duration::from_secs(20));
    assert_eq!(st.code(), Some(EXIT_PEER_DIED), "{}", h.logs());
    let e = monitor_error(&h, m);
    assert!(
        e.contains(
            "the truth simulator exited after a TRUTH_FAILED event (it gave up) without ending \
             its stream; missing nodes: 10-149"
        ),
        "{e}"
    );
}
