//! Multi-process tests of the real binaries (klguard, klguard-guidance, klguard-truth,
//! klguard-monitor) over iceoryx2: the paper scenario end to end, every start order,
//! concurrent runs, and waits that time out with a message naming what was awaited.
//! Every child runs under a watchdog: a test that would hang kills its children and
//! fails instead.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const GUIDANCE: &str = env!("CARGO_BIN_EXE_klguard-guidance");
const TRUTH: &str = env!("CARGO_BIN_EXE_klguard-truth");
const MONITOR: &str = env!("CARGO_BIN_EXE_klguard-monitor");
const LAUNCHER: &str = env!("CARGO_BIN_EXE_klguard");

fn scenario() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/paper-sigma5e-6.toml")
}

fn unique_run(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!("t-{tag}-{}-{nanos}", std::process::id())
}

/// The tests of this file run one at a time: several assert wall-clock bounds (a
/// killed peer noticed within 2 s) that must not compete with a sibling test's runs
/// for the 2 cores.
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // A failed sibling poisons the lock; its state is () so go on.
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// A child under the watchdog: its stderr is drained on a thread from the start.
struct Kid {
    name: String,
    child: Child,
    log: Option<std::thread::JoinHandle<String>>,
    status: Option<ExitStatus>,
}

/// Children that are killed when the guard drops (a failed assertion included).
struct Watchdog {
    kids: Vec<Kid>,
    deadline: Instant,
}

impl Watchdog {
    fn new(limit: Duration) -> Self {
        Watchdog {
            kids: Vec::new(),
            deadline: Instant::now() + limit,
        }
    }

    fn spawn(&mut self, name: &str, exe: &str, args: &[&str]) {
        let mut child = Command::new(exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("start {exe}: {e}"));
        let mut err = child.stderr.take().unwrap();
        let log = std::thread::spawn(move || {
            let mut s = String::new();
            std::io::Read::read_to_string(&mut err, &mut s).ok();
            s
        });
        self.kids.push(Kid {
            name: name.to_string(),
            child,
            log: Some(log),
            status: None,
        });
    }

    fn kid(&mut self, name: &str) -> &mut Kid {
        self.kids
            .iter_mut()
            .find(|k| k.name == name)
            .unwrap_or_else(|| panic!("no child {name}"))
    }

    /// SIGKILL one child.
    fn kill(&mut self, name: &str) {
        let k = self.kid(name);
        k.child.kill().unwrap();
        k.status = Some(k.child.wait().unwrap());
    }

    /// Wait for one child, at most `limit`; its status and when it ended.
    fn wait_for(&mut self, name: &str, limit: Duration) -> (ExitStatus, Instant) {
        let until = (Instant::now() + limit).min(self.deadline);
        loop {
            let k = self.kid(name);
            if let Some(st) = k.child.try_wait().unwrap() {
                k.status = Some(st);
                return (st, Instant::now());
            }
            if Instant::now() > until {
                let logs = self.take_logs();
                panic!("watchdog: {name} still running after {limit:?}\n{logs}");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn take_logs(&mut self) -> String {
        for k in &mut self.kids {
            let _ = k.child.kill();
        }
        self.kids
            .iter_mut()
            .filter_map(|k| k.log.take().map(|l| l.join().unwrap()))
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// Wait for every child; on the deadline kill them all and fail naming who hung.
    fn wait_all(mut self) -> Vec<(String, ExitStatus, String)> {
        while self.kids.iter().any(|k| k.status.is_none()) {
            if Instant::now() > self.deadline {
                let hung: Vec<String> = self
                    .kids
                    .iter()
                    .filter(|k| k.status.is_none())
                    .map(|k| k.name.clone())
                    .collect();
                let logs = self.take_logs();
                panic!("watchdog: still running at the deadline: {hung:?}\n{logs}");
            }
            for k in &mut self.kids {
                if k.status.is_none() {
                    k.status = k.child.try_wait().unwrap();
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let out = self
            .kids
            .iter_mut()
            .map(|k| {
                let log = k.log.take().unwrap().join().unwrap();
                (k.name.clone(), k.status.unwrap(), log)
            })
            .collect();
        self.kids.clear();
        out
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        for k in &mut self.kids {
            let _ = k.child.kill();
            let _ = k.child.wait();
        }
    }
}

/// Run one command under the watchdog.
/// `klguard run` on a scenario `text` written to `dir/name`, output into `out`.
fn launch_on(dir: &Path, name: &str, text: &str, out: &Path, limit: Duration) -> Output {
    let file = dir.join(name);
    std::fs::write(&file, text).unwrap();
    let args = [
        "run",
        "--scenario",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    run_one(LAUNCHER, &args, limit)
}

fn run_one(exe: &str, args: &[&str], limit: Duration) -> Output {
    let mut w = Watchdog::new(limit);
    w.spawn("cmd", exe, args);
    let (_, status, stderr) = w.wait_all().pop().unwrap();
    Output {
        status,
        stdout: Vec::new(),
        stderr: stderr.into_bytes(),
    }
}

fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The checks every complete report must pass, against the plan guidance wrote.
fn check_complete_report(dir: &Path, run_id: Option<&str>) -> Value {
    let report = read_json(&dir.join("report.json"));
    let plan = read_json(&dir.join("plan.json"));
    if let Some(r) = run_id {
        assert_eq!(report["run_id"], r);
    }
    let summary = &report["summary"];
    assert_eq!(summary["complete"], true, "{summary}");
    assert_eq!(summary["nodes_expected"], 150);
    assert_eq!(summary["nodes_received"], 150);
    assert_eq!(
        summary["rejected"].as_array().unwrap().len(),
        0,
        "{summary}"
    );
    let nodes = report["nodes"].as_array().unwrap();
    let plan_nodes = plan["nodes"].as_array().unwrap();
    assert_eq!(nodes.len(), 150);
    for (i, (n, p)) in nodes.iter().zip(plan_nodes).enumerate() {
        // Every node once, in order, at the time guidance planned it (bit-exact
        // through the shared-memory plan).
        assert_eq!(n["k"], i as u64);
        assert_eq!(f(&n["t_tu"]), f(&p["t_tu"]), "node {i}");
    }
    // The plan's summaries crossed the IPC header unchanged.
    assert_eq!(report["plan"]["sdp"], plan["sdp"]);
    assert_eq!(report["plan"]["orbit"], plan["orbit"]);
    report
}

/// The science in a complete report of the paper scenario (SPEC 6 to 8, 11).
fn check_paper_science(report: &Value) {
    assert_eq!(report["plan"]["sdp"]["status"], "Solved");
    let gammas = report["gammas"].as_array().unwrap().len();
    let nodes = report["nodes"].as_array().unwrap();
    let particles = report["scenario"]["montecarlo"]["particles"]
        .as_u64()
        .unwrap() as f64;
    for n in nodes {
        // SPEC 8: the surrogate's sampling floor is about (n + n(n+1)/2)/(2 N_MC).
        let floor = (6.0 + 21.0) / (2.0 * particles);
        assert!(
            (f(&n["kld_floor"]) / floor - 1.0).abs() < 0.02,
            "node {}: floor {}",
            n["k"],
            n["kld_floor"]
        );
    }
    for g in 0..gammas {
        // The paper: the bound stays above the surrogate truth. Where the bound is
        // still below the surrogate's sampling floor (the first nodes, R0 = 0) the
        // raw surrogate exceeds it by sampling alone, so: above it at most nodes, and
        // never beyond the surrogate's sampling threshold.
        let above = nodes
            .iter()
            .filter(|n| f(&n["kld_bound"][g]) >= f(&n["kld_surrogate"]))
            .count();
        assert!(
            above * 3 >= nodes.len() * 2,
            "gamma #{g}: bound >= surrogate at {above}/150 nodes"
        );
        for n in nodes {
            let (b, s, th) = (
                f(&n["kld_bound"][g]),
                f(&n["kld_surrogate"]),
                f(&n["kld_threshold"]),
            );
            assert!(
                b + th >= s,
                "node {}, gamma #{g}: surrogate {s} > bound {b} + threshold {th}",
                n["k"]
            );
        }
    }
    assert_eq!(
        report["summary"]["flag_counts"]["surrogate_exceeds_bound"],
        0
    );
    assert!(
        report["summary"]["stage_seconds"]["montecarlo"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    for n in nodes {
        for key in [
            "risk_nominal_halfspace",
            "risk_nominal_ball",
            "risk_surrogate_ball",
            "risk_empirical",
        ] {
            let r = f(&n[key]);
            assert!((0.0..=1.0).contains(&r), "node {}: {key} = {r}", n["k"]);
        }
        for r in n["risk_bound_ball"].as_array().unwrap() {
            assert!(
                (0.0..=1.0).contains(&f(r)),
                "node {}: risk_bound_ball = {r}",
                n["k"]
            );
        }
    }
}

#[test]
fn paper_scenario_end_to_end_through_the_launcher() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run_id = unique_run("e2e");
    let o = run_one(
        LAUNCHER,
        &[
            "run",
            "--scenario",
            scenario().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--run-id",
            &run_id,
        ],
        Duration::from_secs(20),
    );
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "klguard run failed:\n{log}");
    // Logs of all three are relayed, each with its prefix.
    for p in ["klguard-guidance:", "klguard-truth:", "klguard-monitor:"] {
        assert!(
            log.lines().any(|l| l.starts_with(p)),
            "no line from {p}\n{log}"
        );
    }
    let report = check_complete_report(&out, Some(&run_id));
    check_paper_science(&report);
    // The report writers' other outputs; the particle snapshots crossed the IPC.
    let csv = std::fs::read_to_string(out.join("nodes.csv")).unwrap();
    assert_eq!(csv.lines().count(), 151, "header + 150 nodes");
    let fig = read_json(&out.join("figdata.json"));
    let snaps: Vec<(u64, usize)> = fig["snapshots"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            (
                s["k"].as_u64().unwrap(),
                s["positions"].as_array().unwrap().len(),
            )
        })
        .collect();
    assert_eq!(snaps, vec![(0, 2000), (74, 2000), (127, 2000)]);
    assert_eq!(fig["chaser"].as_array().unwrap().len(), 150);
    assert!(out.join("figures").read_dir().unwrap().count() > 0);
    // plan.bin holds the same plan as plan.json.
    let bin = std::fs::read(out.join("plan.bin")).unwrap();
    let plan = klguard::steering::Plan::from_bincode(&bin).unwrap();
    let json: klguard::steering::Plan =
        serde_json::from_str(&std::fs::read_to_string(out.join("plan.json")).unwrap()).unwrap();
    assert_eq!(plan, json);
}

/// Start the three processes of one run in the given order, `gap` apart, truth on
/// `threads` threads.
fn start_in_order(
    order: [usize; 3],
    dir: &Path,
    run_id: &str,
    gap: Duration,
    threads: &str,
) -> Watchdog {
    let s = scenario();
    let s = s.to_str().unwrap();
    let d = dir.to_str().unwrap();
    let mut w = Watchdog::new(Duration::from_secs(25));
    for (i, &which) in order.iter().enumerate() {
        if i > 0 {
            std::thread::sleep(gap);
        }
        match which {
            0 => w.spawn(
                "guidance",
                GUIDANCE,
                &[
                    "--scenario",
                    s,
                    "--run-id",
                    run_id,
                    "--out",
                    d,
                    "--particles",
                    "1000",
                ],
            ),
            1 => w.spawn("truth", TRUTH, &["--run-id", run_id, "--threads", threads]),
            _ => w.spawn(
                "monitor",
                MONITOR,
                &["--run-id", run_id, "--scenario", s, "--out", d],
            ),
        }
    }
    w
}

#[test]
fn every_start_order_completes_with_the_same_result() {
    let _serial = serial();
    const ORDERS: [[usize; 3]; 6] = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let dir = tempfile::tempdir().unwrap();
    let mut reports = Vec::new();
    // Two runs at a time: six sequential runs would take too long on two cores.
    // Truth on one thread in one run of each pair, two in the other: the statistics
    // must not depend on it either.
    for pair in ORDERS.chunks(2) {
        let started: Vec<_> = pair
            .iter()
            .zip(["1", "2"])
            .map(|(order, threads)| {
                let name = format!("{}{}{}", order[0], order[1], order[2]);
                let out = dir.path().join(&name);
                let run_id = unique_run(&format!("order{name}"));
                (
                    name,
                    out.clone(),
                    run_id.clone(),
                    start_in_order(*order, &out, &run_id, Duration::from_millis(150), threads),
                )
            })
            .collect();
        for (name, out, run_id, w) in started {
            for (proc_name, st, log) in w.wait_all() {
                assert!(
                    st.success(),
                    "order {name}: {proc_name} failed ({st}):\n{log}"
                );
            }
            let report = check_complete_report(&out, Some(&run_id));
            reports.push((name, report));
        }
    }
    // Same scenario and seed: the same verdicts whatever the start order.
    let first = &reports[0].1["nodes"];
    for (name, r) in &reports[1..] {
        assert_eq!(
            &r["nodes"], first,
            "order {name} differs from order {}",
            reports[0].0
        );
    }
}

#[test]
fn two_concurrent_runs_do_not_see_each_other() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let s = scenario();
    let s = s.to_str().unwrap();
    let outs: Vec<PathBuf> = ["a", "b", "a_alone"]
        .iter()
        .map(|n| dir.path().join(n))
        .collect();
    let ids: Vec<String> = ["a", "b", "a-alone"]
        .iter()
        .map(|n| unique_run(&format!("two{n}")))
        .collect();
    let launch = |w: &mut Watchdog, i: usize, seed: &str| {
        w.spawn(
            &ids[i],
            LAUNCHER,
            &[
                "run",
                "--scenario",
                s,
                "--out",
                outs[i].to_str().unwrap(),
                "--run-id",
                &ids[i],
                "--particles",
                "1000",
                "--seed",
                seed,
                "--threads",
                "1",
            ],
        )
    };
    let mut w = Watchdog::new(Duration::from_secs(25));
    launch(&mut w, 0, "1");
    launch(&mut w, 1, "2");
    for (name, st, log) in w.wait_all() {
        assert!(st.success(), "{name} failed:\n{log}");
    }
    let mut w = Watchdog::new(Duration::from_secs(15));
    launch(&mut w, 2, "1");
    for (name, st, log) in w.wait_all() {
        assert!(st.success(), "{name} failed:\n{log}");
    }
    let a = check_complete_report(&outs[0], Some(&ids[0]));
    let b = check_complete_report(&outs[1], Some(&ids[1]));
    let alone = check_complete_report(&outs[2], Some(&ids[2]));
    // Run a, made next to run b, is exactly what seed 1 gives alone: nothing of b's
    // stream reached it; and b (seed 2) is genuinely different data.
    assert_eq!(a["nodes"], alone["nodes"]);
    assert_ne!(a["nodes"], b["nodes"]);
}

#[test]
fn a_lonely_truth_simulator_times_out_naming_the_plan_it_awaited() {
    let _serial = serial();
    let run_id = unique_run("lonely");
    let t0 = Instant::now();
    let o = run_one(
        TRUTH,
        &["--run-id", &run_id, "--timeout", "1"],
        Duration::from_secs(10),
    );
    let log = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(4), "{log}");
    assert!(log.contains(&format!("klguard/{run_id}/plan")), "{log}");
    assert!(t0.elapsed() < Duration::from_secs(5));
}

#[test]
fn a_lonely_monitor_times_out_and_writes_no_report() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let run_id = unique_run("lonelymon");
    let o = run_one(
        MONITOR,
        &[
            "--run-id",
            &run_id,
            "--scenario",
            scenario().to_str().unwrap(),
            "--out",
            dir.path().to_str().unwrap(),
            "--timeout",
            "1",
        ],
        Duration::from_secs(10),
    );
    let log = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(4), "{log}");
    assert!(log.contains("waiting for the plan"), "{log}");
    assert!(!dir.path().join("report.json").exists());
}

#[test]
fn the_launcher_names_a_bad_scenario_field_and_starts_nothing() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(scenario())
        .unwrap()
        .replace("keep_out_km = 100.0", "keep_out_km = -5.0");
    let out = dir.path().join("out");
    let o = launch_on(dir.path(), "bad.toml", &text, &out, Duration::from_secs(10));
    let log = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{log}");
    assert!(
        log.contains("chaser.keep_out_km") && log.contains("-5"),
        "{log}"
    );
    assert!(
        !out.exists(),
        "output directory created for a rejected scenario"
    );
}

/// A producer written against the contract by hand (this test), misbehaving on
/// purpose: every bad message is rejected with the field it broke, counted in the
/// report, and changes nothing else; a second producer fills the node the first one
/// lost to an out-of-order send.
#[test]
fn a_misbehaving_producer_is_rejected_field_by_field() {
    let _serial = serial();
    use klguard_ipc::{Endpoint, Event, NodeStats, Role, RunId};

    let dir = tempfile::tempdir().unwrap();
    let run_id = unique_run("bad");
    let s = scenario();
    let s = s.to_str().unwrap();
    let d = dir.path().to_str().unwrap();
    let mut w = Watchdog::new(Duration::from_secs(20));
    w.spawn(
        "guidance",
        GUIDANCE,
        &["--scenario", s, "--run-id", &run_id, "--out", d],
    );
    w.spawn(
        "monitor",
        MONITOR,
        &["--run-id", &run_id, "--scenario", s, "--out", d],
    );

    let run = RunId::new(&run_id).unwrap();
    let ep = Endpoint::new(&run, Role::Truth).unwrap();
    let events = ep.events().unwrap();
    let plan_sub = ep.plan_subscriber().unwrap();
    let stats = ep.stats_publisher().unwrap();
    let end = ep.end_publisher().unwrap();
    let t0 = Instant::now();
    let nodes = loop {
        if let Some(sample) = plan_sub.receive().unwrap() {
            break sample.payload().to_vec();
        }
        assert!(t0.elapsed() < Duration::from_secs(15), "no plan");
        events.notify(Event::PlanRequest).unwrap();
        events.wait(Duration::from_millis(100)).unwrap();
    };
    assert_eq!(nodes.len(), 150);
    // The plan's own moments are valid statistics (a surrogate of zero).
    let good = |k: usize, producer: u64| {
        let mut m = NodeStats::zeroed();
        m.run_id = run.to_bytes();
        m.run_token = nodes[k].run_token;
        m.producer_id = producer;
        m.k = k as u64;
        m.particles = 1000;
        m.count = 1000;
        m.mean = nodes[k].mean;
        m.cov = nodes[k].cov;
        m
    };
    let send = |m: NodeStats| {
        stats.send_copy(m).unwrap();
        events.notify(Event::Stats).unwrap();
    };
    send(good(0, 1));
    send(good(1, 1));
    send(NodeStats {
        mean: [f64::NAN; 6],
        ..good(2, 1)
    });
    send(good(2, 1));
    send(good(2, 1));
    let mut asym = good(3, 1);
    // P_01 off from P_10 by 1e-3 of the scale: beyond the 1e-8 tolerance.
    asym.cov[1] += 1e-3 * (asym.cov[0] * asym.cov[7]).sqrt();
    send(asym);
    send(NodeStats {
        count: 0,
        ..good(3, 1)
    });
    send(NodeStats {
        count: 2000,
        ..good(3, 1)
    });
    send(NodeStats {
        k: 999,
        ..good(3, 1)
    });
    send(NodeStats {
        run_id: RunId::new("someone-else").unwrap().to_bytes(),
        ..good(3, 1)
    });
    send(good(3, 1));
    send(good(5, 1));
    send(good(4, 1)); // out of order: lost for producer 1
    send(good(4, 2)); // a second producer delivers it
    for k in 6..150 {
        send(good(k, 1));
    }
    let mut eos = klguard_ipc::EndOfStream::zeroed();
    eos.run_id = run.to_bytes();
    eos.run_token = nodes[0].run_token;
    eos.producer_id = 1;
    eos.nodes_sent = 150 + 10;
    end.send_copy(eos).unwrap();
    events.notify(Event::EndOfStream).unwrap();

    for (name, st, log) in w.wait_all() {
        assert!(st.success(), "{name} failed ({st}):\n{log}");
    }
    let report = check_complete_report_with_rejections(dir.path());
    let fields: Vec<(u64, String)> = report["summary"]["rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["k"].as_u64().unwrap(),
                r["field"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let expected: Vec<(u64, String)> = [
        (2, "mean[0]"),
        (2, "k"),
        (3, "cov[0][1]"),
        (3, "count"),
        (3, "count"),
        (999, "k"),
        (3, "run_id"),
        (4, "k"),
    ]
    .iter()
    .map(|(k, f)| (*k, f.to_string()))
    .collect();
    assert_eq!(fields, expected, "{}", report["summary"]["rejected"]);
    // Every node's verdict is the one of its valid message: the surrogate of the plan's
    // own moments is zero (to rounding) at every node, the rejected ones included.
    for n in report["nodes"].as_array().unwrap() {
        assert!(
            f(&n["kld_surrogate"]).abs() < 1e-9,
            "node {}: {}",
            n["k"],
            n["kld_surrogate"]
        );
    }
}

/// Like `check_complete_report`, but rejections are expected.
fn check_complete_report_with_rejections(dir: &Path) -> Value {
    let report = read_json(&dir.join("report.json"));
    let summary = &report["summary"];
    assert_eq!(summary["complete"], true, "{summary}");
    assert_eq!(summary["nodes_received"], 150, "{summary}");
    let ks: Vec<u64> = report["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["k"].as_u64().unwrap())
        .collect();
    assert_eq!(ks, (0..150).collect::<Vec<_>>());
    report
}

/// Start guidance (with `particles`), monitor (with `monitor_extra`) and truth, and
/// return once the first verdict is out (the Monte Carlo is then under way).
fn start_and_wait_for_first_verdict(
    dir: &Path,
    run_id: &str,
    particles: &str,
    monitor_extra: &[&str],
) -> Watchdog {
    use klguard_ipc::{Endpoint, Role, RunId};
    let s = scenario();
    let s = s.to_str().unwrap();
    let d = dir.to_str().unwrap();
    let mut w = Watchdog::new(Duration::from_secs(25));
    w.spawn(
        "guidance",
        GUIDANCE,
        &[
            "--scenario",
            s,
            "--run-id",
            run_id,
            "--out",
            d,
            "--particles",
            particles,
        ],
    );
    let mut margs = vec!["--run-id", run_id, "--scenario", s, "--out", d];
    margs.extend_from_slice(monitor_extra);
    w.spawn("monitor", MONITOR, &margs);
    w.spawn("truth", TRUTH, &["--run-id", run_id]);
    let run = RunId::new(run_id).unwrap();
    let ep = Endpoint::new(&run, Role::Launcher).unwrap();
    let events = ep.events().unwrap();
    let verdicts = ep.verdict_subscriber().unwrap();
    let t0 = Instant::now();
    while verdicts.receive().unwrap().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "no verdict within 15 s"
        );
        events.wait(Duration::from_millis(50)).unwrap();
    }
    w
}

#[test]
fn a_killed_truth_simulator_is_noticed_and_the_partial_report_names_the_missing_nodes() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let run_id = unique_run("kill");
    // 100000 particles: the Monte Carlo lasts seconds, so the kill lands mid-run.
    let mut w = start_and_wait_for_first_verdict(dir.path(), &run_id, "100000", &[]);
    w.kill("truth");
    let killed = Instant::now();
    let (st, ended) = w.wait_for("monitor", Duration::from_secs(10));
    assert_eq!(st.code(), Some(3), "monitor status {st}");
    assert!(
        ended - killed < Duration::from_secs(2),
        "noticed after {:?}",
        ended - killed
    );
    let results = w.wait_all();
    let log: String = results.iter().map(|r| r.2.clone()).collect();
    // "died" when its node is seen Dead, "exited" when another process cleaned the
    // dead node first (iceoryx2 does so whenever a node is created).
    assert!(log.contains("without ending its stream"), "{log}");
    let report = read_json(&dir.path().join("report.json"));
    let summary = &report["summary"];
    assert_eq!(summary["complete"], false);
    let received = summary["nodes_received"].as_u64().unwrap();
    let missing = summary["missing_nodes"].as_array().unwrap();
    assert!(received >= 1 && !missing.is_empty(), "{summary}");
    assert_eq!(received + missing.len() as u64, 150);
    // The nodes present are exactly the ones not listed missing.
    let ks: Vec<u64> = report["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["k"].as_u64().unwrap())
        .collect();
    assert!(missing.iter().all(|m| !ks.contains(&m.as_u64().unwrap())));
}

#[test]
fn a_restarted_truth_simulator_completes_the_run_without_duplicates() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let run_id = unique_run("restart");
    let mut w =
        start_and_wait_for_first_verdict(dir.path(), &run_id, "100000", &["--restart-grace", "15"]);
    w.kill("truth");
    // The partial report appears while the monitor waits for a restart.
    let t0 = Instant::now();
    while !dir.path().join("report.json").exists() {
        assert!(t0.elapsed() < Duration::from_secs(5), "no partial report");
        std::thread::sleep(Duration::from_millis(20));
    }
    let partial = read_json(&dir.path().join("report.json"));
    assert_eq!(partial["summary"]["complete"], false);
    let first = partial["summary"]["nodes_received"].as_u64().unwrap();
    w.spawn(
        "truth2",
        TRUTH,
        &["--run-id", &run_id, "--particles", "1000"],
    );
    for (name, st, log) in w.wait_all() {
        if name != "truth" {
            assert!(st.success(), "{name} failed ({st}):\n{log}");
        }
    }
    let report = check_complete_report_with_rejections(dir.path());
    assert_eq!(report["summary"]["rejected"].as_array().unwrap().len(), 0);
    // The first producer's nodes were kept: same verdicts as in the partial report.
    for (p, r) in partial["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .zip(report["nodes"].as_array().unwrap())
    {
        assert_eq!(p, r);
    }
    assert!(first >= 1);
}

#[test]
fn a_guidance_that_gives_up_stops_its_peers_at_once_and_is_named_first() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    // A valid scenario whose orbit correction diverges (vy0 far off the DRO).
    let text = std::fs::read_to_string(scenario()).unwrap().replace(
        "initial_state = [0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0]",
        "initial_state = [0.77819, 0.0, 0.0, 0.0, 3.0, 0.0]",
    );
    let out = dir.path().join("out");
    let t0 = Instant::now();
    let o = launch_on(
        dir.path(),
        "diverges.toml",
        &text,
        &out,
        Duration::from_secs(20),
    );
    let log = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{log}");
    // Peers stop at once (GUIDANCE_FAILED if they were listening already, else the
    // launcher stops them), not after the 5 s grace left to a monitor.
    assert!(
        t0.elapsed() < Duration::from_secs(4),
        "took {:?}\n{log}",
        t0.elapsed()
    );
    let last = log.lines().last().unwrap();
    assert!(
        last.contains("failed: klguard-guidance (exit status 1)"),
        "{last}"
    );
    assert!(
        log.contains("DRO differential correction did not converge"),
        "{log}"
    );
    assert!(!out.join("report.json").exists() && !out.join("plan.json").exists());
}

#[test]
fn a_run_after_a_killed_run_of_the_same_id_starts_clean() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let run_id = unique_run("stale");
    let mut w = start_and_wait_for_first_verdict(dir.path(), &run_id, "100000", &[]);
    for name in ["guidance", "monitor", "truth"] {
        w.kill(name);
    }
    drop(w);
    // The same run id again: the dead run's services and shared memory are stale;
    // iceoryx2 removes them when the new nodes are created.
    let out = dir.path().join("again");
    let o = run_one(
        LAUNCHER,
        &[
            "run",
            "--scenario",
            scenario().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--run-id",
            &run_id,
            "--particles",
            "1000",
        ],
        Duration::from_secs(20),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    check_complete_report(&out, Some(&run_id));
}

#[test]
fn a_runs_shared_memory_is_private_to_its_user() {
    let _serial = serial();
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let run_id = unique_run("perm");
    let started = std::time::SystemTime::now();
    let mut w = start_and_wait_for_first_verdict(dir.path(), &run_id, "20000", &[]);
    // While the run is live: its segments are among the iceoryx2 files created since
    // the test started (file names are hashes, so take them all).
    let mut seen = 0;
    for e in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Ok(meta) = e.metadata() else { continue };
        if name.starts_with("iox2_") && meta.modified().unwrap() >= started {
            seen += 1;
            let mode = meta.permissions().mode() & 0o777;
            assert_eq!(mode & 0o077, 0, "/dev/shm/{name} has mode {mode:o}");
        }
    }
    assert!(seen > 0, "no iceoryx2 segment found in /dev/shm");
    let mode = std::fs::metadata("/tmp/iceoryx2")
        .unwrap()
        .permissions()
        .mode()
        & 0o777;
    assert_eq!(mode & 0o007, 0, "/tmp/iceoryx2 has mode {mode:o}");
    for name in ["guidance", "monitor", "truth"] {
        w.kill(name);
    }
}

#[test]
fn a_killed_monitor_leaves_nobody_hanging() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let run_id = unique_run("killmon");
    let mut w = start_and_wait_for_first_verdict(dir.path(), &run_id, "20000", &[]);
    w.kill("monitor");
    let killed = Instant::now();
    // Guidance stops serving the plan at its next liveness check.
    let (_, g_end) = w.wait_for("guidance", Duration::from_secs(5));
    assert!(
        g_end - killed < Duration::from_secs(2),
        "guidance took {:?}",
        g_end - killed
    );
    // Truth finishes its Monte Carlo (a restarted monitor could still use the
    // history), then sees the monitor gone instead of waiting for RUN_OVER.
    let (_, t_end) = w.wait_for("truth", Duration::from_secs(15));
    let results = w.wait_all();
    let log: String = results.iter().map(|r| r.2.clone()).collect();
    assert!(
        !log.contains("no end of run announced"),
        "someone waited for its timeout:\n{log}"
    );
    assert!(t_end - killed < Duration::from_secs(15));
    assert!(!dir.path().join("report.json").exists());
}
