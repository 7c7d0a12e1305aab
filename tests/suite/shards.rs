//! The Monte Carlo split over shard processes, with the real binaries: the report of a
//! seed is byte-identical (timings aside) for one producer and for S = 1, 2, 3 shards,
//! through the launcher and by hand in a scrambled start order; a killed shard is
//! named in the report with its particles and its missing nodes; a restarted shard
//! fills its gap without counting anything twice. Across hosts, tested on one: shard 1
//! in a second iceoryx2 domain (the launcher's `--loopback`), joined only through the
//! relays over zenoh on 127.0.0.1, gives the same bytes, and a killed relay or remote
//! shard is named with its nodes; a relay that cannot reach zenoh at start says so.
//!
//! Every run here is in a fresh iceoryx2 domain of its own ([`Domain`]): the machine's
//! shared iceoryx2 state is never touched.

use std::path::Path;
use std::time::{Duration, Instant};

use crate::harness::{Domain, Harness, P};
use crate::support::*;

/// The relay binary, built beside the others by `cargo test --workspace` because its
/// package has integration tests of its own (relay/tests/; it is its own package so
/// that only it compiles zenoh).
pub fn relay_exe() -> String {
    let p = Path::new(LAUNCHER).with_file_name("klguard-relay");
    assert!(
        p.is_file(),
        "{} not built: `cargo build --release -p klguard-relay` (or test with --workspace)",
        p.display()
    );
    p.display().to_string()
}

/// The particle snapshots of a run's figure data (the rest of figdata.json carries
/// the plan's solve time).
fn snapshots(dir: &Path) -> serde_json::Value {
    read_json(&dir.join("figdata.json"))["snapshots"].clone()
}

fn report_text(dir: &Path) -> String {
    without_timings(&std::fs::read_to_string(dir.join("report.json")).unwrap())
}

/// One run's arguments of `klguard run` besides the scenario, output and run id.
const SEEDED: [&str; 4] = ["--particles", "1000", "--seed", "7"];

#[test]
fn every_shard_count_and_start_order_gives_the_bytes_of_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let domain = Domain::fresh();
    // One run id for all (run one after the other), so that run_id matches too.
    let run = unique_run("shards");
    let mut runs = Vec::new();
    for (tag, extra) in [
        ("one producer", vec![]),
        ("1 shard", vec!["--shards", "1"]),
        (
            "2 shards, 1 thread each",
            vec!["--shards", "2", "--threads", "1"],
        ),
        (
            "3 shards, 2 threads each",
            vec!["--shards", "3", "--threads", "2"],
        ),
    ] {
        let out = dir.path().join(tag.replace([' ', ','], "_"));
        let mut args = SEEDED.to_vec();
        args.extend(extra);
        let mut h = Harness::new(Duration::from_secs(90));
        h.in_domain(&domain);
        let l = launch(&mut h, None, &run, &out, &args);
        h.wait_exit(l, Duration::from_secs(85));
        assert_eq!(h.code(l), Some(0), "{tag}\n{}", h.logs());
        assert_no_panic(&h.logs());
        runs.push((tag.to_string(), out));
    }
    // By hand, scrambled: shard 2, the monitor, shard 0, guidance, then shard 1 once
    // the other two are running.
    let out = dir.path().join("by_hand");
    let mut h = Harness::new(Duration::from_secs(90));
    h.in_domain(&domain);
    let shard = |h: &mut Harness, i: &str| truth(h, &run, &["--shard", i, "--threads", "1"]);
    shard(&mut h, "2/3");
    monitor(&mut h, &run, &out, &["--shards", "3"]);
    let s0 = shard(&mut h, "0/3");
    guidance(&mut h, &run, &out, &SEEDED);
    h.wait_line(s0, "the plan", Duration::from_secs(60), |l| {
        l.contains("plan received")
    });
    shard(&mut h, "1/3");
    h.wait_all(Duration::from_secs(80));
    for p in h.children() {
        assert_eq!(h.code(p), Some(0), "{}: {}", h.name(p), h.logs());
    }
    runs.push(("by hand, scrambled".into(), out));

    let (ref_tag, ref_dir) = &runs[0];
    let want = report_text(ref_dir);
    let want_snaps = snapshots(ref_dir);
    let report = read_json(&ref_dir.join("report.json"));
    assert_eq!(report["summary"]["complete"], true);
    assert!(report["summary"].get("missing_shards").is_none());
    // The snapshots hold the run's first particles: shard 0 of 3 (333 particles of
    // 1000) could not have sent them all alone.
    let snaps = want_snaps.as_array().unwrap();
    assert!(!snaps.is_empty());
    assert!(snaps[0]["positions"].as_array().unwrap().len() > 333);
    for (tag, d) in &runs[1..] {
        assert!(
            report_text(d) == want,
            "{tag}: report differs from {ref_tag}"
        );
        assert_eq!(snapshots(d), want_snaps, "{tag}: snapshots differ");
        let r = read_json(&d.join("report.json"));
        assert!(r["summary"].get("missing_shards").is_none(), "{tag}");
    }
}

/// Enough particles that a shard is still mid-run seconds after its first nodes.
const SLOW: &str = "100000";

/// Two shards by hand (monitor, guidance, shard 0, shard 1; one thread each).
fn start_two(h: &mut Harness, run: &str, out: &Path, monitor_extra: &[&str]) -> [P; 4] {
    let mut margs = vec!["--shards", "2"];
    margs.extend_from_slice(monitor_extra);
    let m = monitor(h, run, out, &margs);
    let g = guidance(h, run, out, &["--particles", SLOW, "--seed", "11"]);
    let s0 = truth(h, run, &["--shard", "0/2", "--threads", "1"]);
    // With its progress lines, for [`stop_early`].
    let progress = [(klguard_ipc::progress::PROGRESS_ENV, "1")];
    let args = ["--run-id", run, "--shard", "1/2", "--threads", "1"];
    let s1 = h.spawn_env("truth", TRUTH, &args, &progress);
    [m, g, s0, s1]
}

/// Shard `s1` of [`start_two`] SIGSTOPped at a node count it cannot have finished by
/// (20 of 150 nodes of 50000 particles on one thread): the nodes it has not sent stay
/// unsent, however fast the machine, when it is killed next.
fn stop_early(h: &mut Harness, s1: P) {
    h.wait_line(s1, "20 nodes done", Duration::from_secs(60), |l| {
        montecarlo_done(l).is_some_and(|(done, _)| done >= 20)
    });
    h.signal(s1, libc::SIGSTOP);
}

/// The report's entry for shard 1 of 2 of 100000 particles, checked: its range, and
/// missing nodes that run from after the last it delivered to the end and are all
/// missing from the report. Its state.
fn check_shard_1_named(report: &serde_json::Value, log: &str) -> String {
    let sum = &report["summary"];
    assert_eq!(sum["complete"], false, "{log}");
    let named = sum["missing_shards"]
        .as_array()
        .unwrap_or_else(|| panic!("no missing_shards: {sum}\n{log}"));
    let lost = named
        .iter()
        .find(|x| x["shard"] == 1)
        .unwrap_or_else(|| panic!("shard 1 not named: {sum}\n{log}"));
    assert_eq!(u64s(&lost["particles"]), [50000, 100000], "{lost}");
    let gap = u64s(&lost["missing_nodes"]);
    let run_missing = u64s(&sum["missing_nodes"]);
    let n = (node_ks(report).len() + run_missing.len()) as u64;
    assert!(gap.contains(&(n - 1)), "{lost}");
    // At least 3 rows were printed before the kill: at least 3 nodes came.
    assert!(gap.len() as u64 <= n - 3, "{lost}");
    assert!(gap.iter().all(|k| run_missing.contains(k)), "{sum}");
    let delivered: Vec<u64> = (0..n).filter(|k| !gap.contains(k)).collect();
    assert_eq!(
        delivered,
        (0..delivered.len() as u64).collect::<Vec<_>>(),
        "a shard delivers its nodes in order"
    );
    // Every node in the report is one both shards delivered.
    assert!(node_ks(report).iter().all(|k| delivered.contains(k)));
    lost["state"].as_str().unwrap_or_default().to_string()
}

/// The Monte Carlo nodes done in a truth's progress line (`montecarlo D/N`).
fn montecarlo_done(line: &str) -> Option<(u64, u64)> {
    let (_, what) = line.split_once("progress montecarlo ")?;
    let (done, total) = what.trim().split_once('/')?;
    Some((done.parse().ok()?, total.parse().ok()?))
}

#[test]
fn a_killed_shard_is_named_with_its_particles_and_missing_nodes() {
    let dir = tempfile::tempdir().unwrap();
    let domain = Domain::fresh();
    let run = unique_run("killshard");
    let mut h = Harness::new(Duration::from_secs(120));
    h.in_domain(&domain);
    let [m, g, s0, s1] = start_two(&mut h, &run, dir.path(), &[]);
    stop_early(&mut h, s1);
    // A row is a node both shards delivered.
    wait_rows(&mut h, m, 3, Duration::from_secs(60));
    h.kill(s1);
    let killed_at = Instant::now();
    h.wait_exit(m, Duration::from_secs(5));
    let log = h.log(m);
    assert_eq!(h.code(m), Some(EXIT_PEER_DIED), "{log}");
    assert!(h.exited_at(m) - killed_at < Duration::from_secs(3), "{log}");
    assert!(log.contains("shard 1 (particles 50000..100000)"), "{log}");
    let report = read_json(&dir.path().join("report.json"));
    let state = check_shard_1_named(&report, &log);
    assert!(
        ["died", "exited without ending its stream"].contains(&state.as_str()),
        "{state}"
    );
    h.wait_all(Duration::from_secs(60));
    assert_eq!(h.code(g), Some(0), "{}", h.logs());
    assert!(h.status(s0).is_some(), "shard 0 hung");
    assert_no_panic(&h.logs());
    // Its whole output, read after its end: the Monte Carlo had not reached its last
    // node when it was stopped, so the last node is among the missing (checked above).
    let (done, total) = h.log(s1).lines().rev().find_map(montecarlo_done).unwrap();
    assert!(
        done < total,
        "shard 1 finished before it was stopped: {done}/{total}"
    );
}

#[test]
fn a_restarted_shard_fills_its_gap_without_double_counting() {
    let dir = tempfile::tempdir().unwrap();
    let domain = Domain::fresh();
    let out = dir.path().join("restarted");
    let run = unique_run("reshard");
    let mut h = Harness::new(Duration::from_secs(240));
    h.in_domain(&domain);
    let [m, _, _, s1] = start_two(&mut h, &run, &out, &["--restart-grace", "60"]);
    stop_early(&mut h, s1);
    wait_rows(&mut h, m, 3, Duration::from_secs(60));
    h.kill(s1);
    // The partial report names shard 1, then a new shard 1 completes the run.
    let report = out.join("report.json");
    h.wait_until("the partial report", Duration::from_secs(10), |_| {
        std::fs::read_to_string(&report).is_ok_and(|t| t.contains("missing_shards"))
    });
    let partial = read_json(&report);
    let named = partial["summary"]["missing_shards"].as_array().unwrap();
    let lost = named.iter().find(|x| x["shard"] == 1);
    assert!(
        lost.is_some_and(|x| x["state"] != "running"),
        "shard 1 not named as lost: {named:?}"
    );
    truth(&mut h, &run, &["--shard", "1/2", "--threads", "1"]);
    h.wait_exit(m, Duration::from_secs(150));
    assert_eq!(h.code(m), Some(0), "{}", h.logs());
    assert!(h.log(m).contains("truth shard-1 is back"), "{}", h.logs());
    h.wait_all(Duration::from_secs(30));
    drop(h);

    // The same seed without the kill: the very same verdicts.
    let clean = dir.path().join("clean");
    let run2 = unique_run("reshard-ok");
    let mut h = Harness::new(Duration::from_secs(180));
    h.in_domain(&domain);
    let [m2, ..] = start_two(&mut h, &run2, &clean, &[]);
    h.wait_exit(m2, Duration::from_secs(170));
    assert_eq!(h.code(m2), Some(0), "{}", h.logs());
    h.wait_all(Duration::from_secs(30));
    let a = read_json(&report);
    let b = read_json(&clean.join("report.json"));
    assert_eq!(a["summary"]["rejected"], serde_json::json!([]));
    assert!(a["summary"].get("missing_shards").is_none());
    assert_eq!(
        a["nodes"], b["nodes"],
        "the restarted run's verdicts differ from the uninterrupted run's"
    );
}

/// `klguard run --loopback` with shard 1 in a second domain: `klguard-relay` must be
/// built.
fn loopback(h: &mut Harness, run: &str, out: &Path, particles: &str) -> P {
    relay_exe();
    launch(
        h,
        None,
        run,
        out,
        &[
            "--particles",
            particles,
            "--seed",
            "7",
            "--shards",
            "2",
            "--remote-shards",
            "1",
            "--loopback",
            "--threads",
            "1",
        ],
    )
}

/// The second domain's processes exist only through zenoh: the same bytes as one
/// process in this domain.
#[test]
fn a_remote_shard_through_zenoh_gives_the_bytes_of_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let domain = Domain::fresh();
    let run = unique_run("zenoh");
    let one = dir.path().join("one");
    let remote = dir.path().join("remote");
    for (out, zenoh) in [(&one, false), (&remote, true)] {
        let mut h = Harness::new(Duration::from_secs(120));
        h.in_domain(&domain);
        let l = if zenoh {
            loopback(&mut h, &run, out, "1000")
        } else {
            launch(&mut h, None, &run, out, &SEEDED)
        };
        h.wait_exit(l, Duration::from_secs(110));
        assert_eq!(h.code(l), Some(0), "{}", h.logs());
        assert_no_panic(&h.logs());
        if zenoh {
            // The remote side ran: its relay's and shard's lines are in the log.
            let log = h.log(l);
            assert!(log.contains("klguard-relay[remote]"), "{log}");
        }
    }
    assert!(
        report_text(&remote) == report_text(&one),
        "the run through zenoh differs from one process"
    );
    let shape = |d: &Path| -> Vec<(u64, usize)> {
        snapshots(d)
            .as_array()
            .unwrap()
            .iter()
            .map(|s| {
                (
                    s["k"].as_u64().unwrap(),
                    s["positions"].as_array().unwrap().len(),
                )
            })
            .collect()
    };
    assert_eq!(shape(&remote), shape(&one), "snapshot nodes and sizes");
    assert!(
        snapshots(&remote) == snapshots(&one),
        "the snapshots through zenoh differ"
    );
}

/// The pid of the launcher's child `comm` whose command line holds `arg`.
fn child_with(parent: i32, comm: &str, arg: &str) -> i32 {
    children_named(parent, comm)
        .into_iter()
        .find(|p| {
            std::fs::read(format!("/proc/{p}/cmdline"))
                .map(|c| String::from_utf8_lossy(&c).replace('\0', " ").contains(arg))
                .unwrap_or(false)
        })
        .unwrap_or_else(|| panic!("no child {comm} with {arg} under {parent}"))
}

/// Kill the launcher's child that `victim` names once the remote shard's sums have
/// come through zenoh (3 rows: 3 nodes of both shards); the report must name shard 1
/// and its missing nodes, and the launcher must fail.
fn remote_loss_is_named(tag: &str, victim: (&str, &str)) {
    let dir = tempfile::tempdir().unwrap();
    let domain = Domain::fresh();
    let run = unique_run(tag);
    let mut h = Harness::new(Duration::from_secs(150));
    h.in_domain(&domain);
    let l = loopback(&mut h, &run, dir.path(), SLOW);
    // The remote shard is stopped (SIGSTOP) at its first quarter of the nodes: its
    // later nodes stay unsent when the victim is killed, however fast it runs beside
    // a slower home shard.
    h.wait_until(
        "the remote shard's first quarter",
        Duration::from_secs(90),
        |h| {
            h.log(l)
                .lines()
                .any(|x| x.starts_with("klguard-truth[1]: Monte Carlo ") && x.ends_with("(25 %)"))
        },
    );
    let shard = child_with(h.pid(l), "klguard-truth", "--shard 1/2");
    signal_grandchild(shard, libc::SIGSTOP);
    wait_rows(&mut h, l, 3, Duration::from_secs(90));
    let killed = child_with(h.pid(l), victim.0, victim.1);
    kill_grandchild(killed);
    if killed != shard {
        // Alive again, behind a relay that is gone.
        signal_grandchild(shard, libc::SIGCONT);
    }
    h.wait_all(Duration::from_secs(60));
    let log = h.log(l);
    assert_ne!(h.code(l), Some(0), "{log}");
    let report = read_json(&dir.path().join("report.json"));
    check_shard_1_named(&report, &log);
    assert!(log.contains("shard 1 (particles 50000..100000)"), "{log}");
    assert_no_panic(&log);
}

#[test]
fn a_killed_relay_is_named_by_its_remote_shard_and_nodes() {
    remote_loss_is_named("killrelay", ("klguard-relay", "home"));
}

#[test]
fn a_killed_remote_shard_is_named_with_its_nodes() {
    remote_loss_is_named("killremote", ("klguard-truth", "--shard 1/2"));
}

/// Run the relay to its end (at most 30 s): exit code, log, wall time.
fn relay(args: &[&str]) -> (Option<i32>, String, Duration) {
    let domain = Domain::fresh();
    let mut h = Harness::new(Duration::from_secs(40));
    h.in_domain(&domain);
    let t0 = Instant::now();
    let p = h.spawn("klguard-relay", &relay_exe(), args);
    h.wait_exit(p, Duration::from_secs(30));
    (h.code(p), h.log(p), h.exited_at(p) - t0)
}

#[test]
fn a_remote_relay_without_its_home_exits_naming_the_endpoint() {
    let endpoint = free_endpoint();
    let run = unique_run("down");
    let (code, err, took) = relay(&[
        "remote",
        "--run-id",
        &run,
        "--shard",
        "1/2",
        "--connect",
        &endpoint,
        "--connect-timeout",
        "1",
    ]);
    assert_eq!(code, Some(EXIT_FAILURE), "{err}");
    assert!(err.contains("cannot open the zenoh session"), "{err}");
    assert!(err.contains(&endpoint), "{err}");
    // The connect timeout (1 s) and start-up, not a wait of its own; generous for a
    // loaded machine.
    assert!(took < Duration::from_secs(20), "{took:?}\n{err}");
}

#[test]
fn a_home_relay_whose_endpoint_is_taken_exits_naming_it() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", taken.local_addr().unwrap().port());
    let run = unique_run("taken");
    let (code, err, _) = relay(&["home", "--run-id", &run, "--listen", &endpoint]);
    assert_eq!(code, Some(EXIT_FAILURE), "{err}");
    assert!(err.contains("cannot open the zenoh session"), "{err}");
    assert!(err.contains(&endpoint), "{err}");
    drop(taken);
}

/// `klguard run --loopback` with zenoh unreachable is not a case: the launcher starts
/// the home relay itself. Its failure to listen is, and it names the relay.
#[test]
fn a_launcher_whose_relay_cannot_listen_fails_naming_it() {
    relay_exe();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", taken.local_addr().unwrap().port());
    let dir = tempfile::tempdir().unwrap();
    let domain = Domain::fresh();
    let run = unique_run("nolisten");
    let mut h = Harness::new(Duration::from_secs(60));
    h.in_domain(&domain);
    let mut args = SEEDED.to_vec();
    args.extend([
        "--shards",
        "2",
        "--remote-shards",
        "1",
        "--listen",
        &endpoint,
    ]);
    let l = launch(&mut h, None, &run, dir.path(), &args);
    h.wait_exit(l, Duration::from_secs(50));
    let log = h.log(l);
    assert_ne!(h.code(l), Some(0), "{log}");
    assert!(log.contains("klguard-relay"), "{log}");
    assert!(log.contains(&endpoint), "{log}");
    assert_no_panic(&log);
    drop(taken);
}
