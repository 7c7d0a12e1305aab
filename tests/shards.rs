//! The Monte Carlo split over shard processes on one machine, with the real binaries:
//! the report of a seed is byte-identical (timings aside) for one producer and for
//! S = 1, 2, 3 shards, through the launcher and by hand in a scrambled start order;
//! a killed shard is named in the report with its particles and its missing nodes;
//! a restarted shard fills its gap without counting anything twice. Across hosts,
//! tested on one: a shard in a second iceoryx2 domain joined only through the relays
//! over zenoh on 127.0.0.1 gives the same bytes, and a killed relay or remote shard
//! is named with its nodes.

#[path = "common/faults.rs"]
mod faults;

use std::time::{Duration, Instant};

use faults::*;
use klguard_ipc::{Endpoint, Role, RunId};

/// Watch the shards' sums from the test (one more subscriber, as the contract
/// allows): the (shard, node) slots seen.
struct SumsWatch {
    _ep: Endpoint,
    sub: klguard_ipc::services::SumsSubscriber,
    seen: Vec<(u64, u64)>,
}

impl SumsWatch {
    fn new(run: &str) -> Self {
        let ep = Endpoint::new(&RunId::new(run).unwrap(), Role::Launcher).unwrap();
        let sub = ep.sums_subscriber().unwrap();
        SumsWatch {
            _ep: ep,
            sub,
            seen: Vec::new(),
        }
    }

    /// Nodes seen from `shard` so far.
    fn of(&mut self, shard: u64) -> usize {
        while let Some(s) = self.sub.receive().unwrap() {
            self.seen.push((s.shard, s.k));
        }
        self.seen.iter().filter(|(sh, _)| *sh == shard).count()
    }
}

fn launcher_args<'a>(scenario: &'a str, out: &'a str, run: &'a str) -> Vec<&'a str> {
    vec![
        "run",
        "--scenario",
        scenario,
        "--out",
        out,
        "--run-id",
        run,
        "--particles",
        "1000",
        "--seed",
        "7",
    ]
}

/// The particle snapshots of a run's figure data (the rest of figdata.json carries
/// the plan's solve time).
fn snapshots(dir: &std::path::Path) -> serde_json::Value {
    read_json(&dir.join("figdata.json"))["snapshots"].clone()
}

#[test]
fn every_shard_count_and_start_order_gives_the_bytes_of_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let s = scenario();
    let s = s.to_str().unwrap();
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
        (
            "2 shards, shard 1 through zenoh",
            vec![
                "--shards",
                "2",
                "--remote-shards",
                "1",
                "--loopback",
                "--threads",
                "1",
            ],
        ),
    ] {
        let out = dir.path().join(tag.replace([' ', ','], "_"));
        let o = out.to_str().unwrap();
        let mut args = launcher_args(s, o, &run);
        args.extend(extra);
        let mut g = Guard::new(Duration::from_secs(60));
        let l = g.spawn("klguard run", LAUNCHER, &args);
        g.wait_all(Duration::from_secs(55));
        assert_eq!(g.p(l).code(), Some(0), "{tag}\n{}", g.logs());
        assert_no_panic(&g.logs());
        runs.push((tag.to_string(), out));
    }
    // By hand, scrambled: shard 2, the monitor, shard 0, guidance, then shard 1.
    let out = dir.path().join("by_hand");
    let o = out.to_str().unwrap();
    let mut g = Guard::new(Duration::from_secs(60));
    let shard = |g: &mut Guard, i: &str| {
        g.spawn(
            &format!("shard {i}"),
            TRUTH,
            &["--run-id", &run, "--shard", i, "--threads", "1"],
        )
    };
    shard(&mut g, "2/3");
    g.spawn(
        "monitor",
        MONITOR,
        &[
            "--run-id",
            &run,
            "--scenario",
            s,
            "--out",
            o,
            "--shards",
            "3",
        ],
    );
    shard(&mut g, "0/3");
    g.spawn(
        "guidance",
        GUIDANCE,
        &[
            "--scenario",
            s,
            "--run-id",
            &run,
            "--out",
            o,
            "--particles",
            "1000",
            "--seed",
            "7",
        ],
    );
    std::thread::sleep(Duration::from_millis(300));
    shard(&mut g, "1/3");
    g.wait_all(Duration::from_secs(55));
    for p in &g.procs {
        assert_eq!(p.code(), Some(0), "{}: {}", p.name, g.logs());
    }
    runs.push(("by hand, scrambled".into(), out));

    let (ref_tag, ref_dir) = &runs[0];
    let want = without_timings(&std::fs::read_to_string(ref_dir.join("report.json")).unwrap());
    let want_snaps = snapshots(ref_dir);
    let report = read_json(&ref_dir.join("report.json"));
    assert_eq!(report["summary"]["complete"], true);
    assert!(report["summary"].get("missing_shards").is_none());
    // The snapshots hold the run's first particles: shard 0 (333 particles of 1000)
    // could not have sent them all alone.
    let snaps = want_snaps.as_array().unwrap();
    assert!(!snaps.is_empty());
    assert!(snaps[0]["positions"].as_array().unwrap().len() > 333);
    for (tag, d) in &runs[1..] {
        let got = without_timings(&std::fs::read_to_string(d.join("report.json")).unwrap());
        assert!(got == want, "{tag}: report differs from {ref_tag}");
        assert_eq!(snapshots(d), want_snaps, "{tag}: snapshots differ");
    }
}

/// Two shards by hand, shard 1 slow enough to be killed mid-run.
fn start_two(g: &mut Guard, run: &str, out: &str, monitor_extra: &[&str]) -> [usize; 4] {
    let s = scenario();
    let s = s.to_str().unwrap();
    let mut margs = vec![
        "--run-id",
        run,
        "--scenario",
        s,
        "--out",
        out,
        "--shards",
        "2",
    ];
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
            SLOW,
            "--seed",
            "11",
        ],
    );
    let s0 = g.spawn(
        "shard 0",
        TRUTH,
        &["--run-id", run, "--shard", "0/2", "--threads", "1"],
    );
    let s1 = g.spawn(
        "shard 1",
        TRUTH,
        &["--run-id", run, "--shard", "1/2", "--threads", "1"],
    );
    [m, gd, s0, s1]
}

/// Enough particles that a shard is still mid-run seconds after its first nodes.
const SLOW: &str = "100000";

#[test]
fn a_killed_shard_is_named_with_its_particles_and_missing_nodes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = unique_run("killshard");
    let mut watch = SumsWatch::new(&run);
    let mut g = Guard::new(Duration::from_secs(90));
    let [m, gd, s0, s1] = start_two(&mut g, &run, out, &[]);
    g.wait_until("3 nodes from shard 1", Duration::from_secs(60), |_| {
        watch.of(1) >= 3
    });
    g.kill9(s1);
    let killed_at = Instant::now();
    assert!(
        g.wait_for(m, Duration::from_secs(5)).is_some(),
        "monitor still running 5 s after the kill\n{}",
        g.logs()
    );
    let log = g.p(m).log();
    assert_eq!(g.p(m).code(), Some(EXIT_PEER_DIED), "{log}");
    assert!(
        g.p(m).exited_at.unwrap() - killed_at < Duration::from_secs(3),
        "{log}"
    );
    assert!(log.contains("shard 1 (particles 50000..100000)"), "{log}");
    let report = read_json(&dir.path().join("report.json"));
    let sum = &report["summary"];
    assert_eq!(sum["complete"], false);
    let shards = sum["missing_shards"].as_array().unwrap();
    let dead = shards
        .iter()
        .find(|x| x["shard"] == 1)
        .unwrap_or_else(|| panic!("shard 1 not named: {sum}"));
    assert!(
        ["died", "exited without ending its stream"].contains(&dead["state"].as_str().unwrap()),
        "{dead}"
    );
    assert_eq!(u64s(&dead["particles"]), [50000, 100000]);
    // Its missing nodes: from after the last it delivered to the end, and every one
    // of them is missing from the report.
    let gap = u64s(&dead["missing_nodes"]);
    assert!(gap.len() <= 147 && gap.contains(&149), "{dead}");
    let run_missing = u64s(&sum["missing_nodes"]);
    assert!(gap.iter().all(|k| run_missing.contains(k)), "{sum}");
    let delivered: Vec<u64> = (0..150).filter(|k| !gap.contains(k)).collect();
    assert_eq!(delivered, (0..delivered.len() as u64).collect::<Vec<_>>());
    // The nodes both shards delivered are in the report.
    let ks = node_ks(&report);
    assert!(ks.iter().all(|k| delivered.contains(k)), "{ks:?}");
    g.wait_all(Duration::from_secs(30));
    assert_eq!(g.p(gd).code(), Some(0), "{}", g.logs());
    assert!(g.p(s0).code().is_some(), "shard 0 hung");
    assert_no_panic(&g.logs());
}

#[test]
fn a_restarted_shard_fills_its_gap_without_double_counting() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("restarted");
    let o = out.to_str().unwrap();
    let run = unique_run("reshard");
    let mut watch = SumsWatch::new(&run);
    let mut g = Guard::new(Duration::from_secs(150));
    let [m, _, _, s1] = start_two(&mut g, &run, o, &["--restart-grace", "60"]);
    g.wait_until("3 nodes from shard 1", Duration::from_secs(60), |_| {
        watch.of(1) >= 3
    });
    g.kill9(s1);
    // The partial report names shard 1, then a new shard 1 completes the run.
    g.wait_until(
        "the partial report",
        Duration::from_secs(10),
        |_| match std::fs::read_to_string(out.join("report.json")) {
            Ok(t) => t.contains("missing_shards"),
            Err(_) => false,
        },
    );
    let partial = read_json(&out.join("report.json"));
    assert_eq!(partial["summary"]["missing_shards"][0]["shard"], 1);
    g.spawn(
        "shard 1 again",
        TRUTH,
        &["--run-id", &run, "--shard", "1/2", "--threads", "1"],
    );
    assert!(
        g.wait_for(m, Duration::from_secs(90)).is_some(),
        "{}",
        g.logs()
    );
    assert_eq!(g.p(m).code(), Some(0), "{}", g.logs());
    assert!(
        g.p(m).log().contains("truth shard-1 is back"),
        "{}",
        g.logs()
    );
    g.wait_all(Duration::from_secs(30));
    drop(g);

    // The same seed without the kill: the very same report.
    let clean = dir.path().join("clean");
    let c = clean.to_str().unwrap();
    let run2 = unique_run("reshard-clean");
    let mut g = Guard::new(Duration::from_secs(120));
    let [m2, ..] = start_two(&mut g, &run2, c, &[]);
    assert!(
        g.wait_for(m2, Duration::from_secs(110)).is_some(),
        "{}",
        g.logs()
    );
    assert_eq!(g.p(m2).code(), Some(0), "{}", g.logs());
    g.wait_all(Duration::from_secs(30));
    let a = read_json(&out.join("report.json"));
    let b = read_json(&clean.join("report.json"));
    assert_eq!(a["summary"]["rejected"], serde_json::json!([]));
    assert!(a["summary"].get("missing_shards").is_none());
    assert_eq!(
        a["nodes"], b["nodes"],
        "the restarted run's verdicts differ from the uninterrupted run's"
    );
}

/// `klguard run --loopback` with shard 1 in the second domain, slow enough to be
/// interrupted mid-run; returns the launcher's index.
fn start_loopback(g: &mut Guard, run: &str, out: &str) -> usize {
    let s = scenario();
    let s = s.to_str().unwrap();
    g.spawn(
        "klguard run",
        LAUNCHER,
        &[
            "run",
            "--scenario",
            s,
            "--out",
            out,
            "--run-id",
            run,
            "--particles",
            SLOW,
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

/// The pid of the launcher's child `comm` whose command line holds `arg`.
fn child_with(parent: u32, comm: &str, arg: &str) -> i32 {
    children_named(parent, comm)
        .into_iter()
        .find(|p| {
            std::fs::read(format!("/proc/{p}/cmdline"))
                .map(|c| String::from_utf8_lossy(&c).replace('\0', " ").contains(arg))
                .unwrap_or(false)
        })
        .unwrap_or_else(|| panic!("no child {comm} with {arg} under {parent}"))
}

/// Kill what `victim` names once shard 1's sums come through zenoh; the report must
/// name shard 1 and its missing nodes.
fn remote_loss_is_named(tag: &str, victim: (&str, &str)) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = unique_run(tag);
    let mut watch = SumsWatch::new(&run);
    let mut g = Guard::new(Duration::from_secs(120));
    let l = start_loopback(&mut g, &run, out);
    g.wait_until(
        "3 nodes of shard 1 through zenoh",
        Duration::from_secs(90),
        |_| watch.of(1) >= 3,
    );
    let pid = child_with(g.p(l).child.id(), victim.0, victim.1);
    let st = std::process::Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    g.wait_all(Duration::from_secs(60));
    let log = g.p(l).log();
    assert_ne!(g.p(l).code(), Some(0), "{log}");
    let report = read_json(&dir.path().join("report.json"));
    let sum = &report["summary"];
    assert_eq!(sum["complete"], false, "{log}");
    let shards = sum["missing_shards"].as_array().unwrap();
    let lost = shards
        .iter()
        .find(|x| x["shard"] == 1)
        .unwrap_or_else(|| panic!("shard 1 not named: {sum}\n{log}"));
    assert_eq!(u64s(&lost["particles"]), [50000, 100000]);
    let gap = u64s(&lost["missing_nodes"]);
    assert!(gap.contains(&149) && gap.len() <= 147, "{lost}");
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
