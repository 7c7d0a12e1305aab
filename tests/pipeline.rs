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
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/paper-sigma5e-6.toml")
}

fn unique_run(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!("t-{tag}-{}-{nanos}", std::process::id())
}

/// Children that are killed when the guard drops (a failed assertion included).
struct Watchdog {
    children: Vec<(String, Child)>,
    deadline: Instant,
}

impl Watchdog {
    fn new(limit: Duration) -> Self {
        Watchdog {
            children: Vec::new(),
            deadline: Instant::now() + limit,
        }
    }

    fn spawn(&mut self, name: &str, exe: &str, args: &[&str]) {
        let child = Command::new(exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("start {exe}: {e}"));
        self.children.push((name.to_string(), child));
    }

    /// Wait for every child; on the deadline kill them all and fail naming who hung.
    fn wait_all(mut self) -> Vec<(String, ExitStatus, String)> {
        let mut done: Vec<Option<(ExitStatus, String)>> = vec![None; self.children.len()];
        // Drain stderr on threads so that a chatty child cannot block on a full pipe.
        let readers: Vec<_> = self
            .children
            .iter_mut()
            .map(|(_, c)| {
                let mut err = c.stderr.take().unwrap();
                std::thread::spawn(move || {
                    let mut s = String::new();
                    std::io::Read::read_to_string(&mut err, &mut s).ok();
                    s
                })
            })
            .collect();
        let mut readers: Vec<_> = readers.into_iter().map(Some).collect();
        while done.iter().any(Option::is_none) {
            if Instant::now() > self.deadline {
                let hung: Vec<String> = self
                    .children
                    .iter()
                    .zip(&done)
                    .filter(|(_, d)| d.is_none())
                    .map(|((n, _), _)| n.clone())
                    .collect();
                for (_, c) in &mut self.children {
                    let _ = c.kill();
                }
                let logs: Vec<String> = readers
                    .iter_mut()
                    .filter_map(|r| r.take())
                    .map(|r| r.join().unwrap())
                    .collect();
                panic!(
                    "watchdog: still running at the deadline: {hung:?}\n{}",
                    logs.join("\n")
                );
            }
            for (i, (_, c)) in self.children.iter_mut().enumerate() {
                if done[i].is_none() {
                    if let Some(st) = c.try_wait().unwrap() {
                        let log = readers[i].take().unwrap().join().unwrap();
                        done[i] = Some((st, log));
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let out = self
            .children
            .iter()
            .zip(done)
            .map(|((n, _), d)| {
                let (st, log) = d.unwrap();
                (n.clone(), st, log)
            })
            .collect();
        self.children.clear();
        out
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Run one command under the watchdog.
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
    // plan.bin holds the same plan as plan.json.
    let bin = std::fs::read(out.join("plan.bin")).unwrap();
    let plan = klguard::steering::Plan::from_bincode(&bin).unwrap();
    let json: klguard::steering::Plan =
        serde_json::from_str(&std::fs::read_to_string(out.join("plan.json")).unwrap()).unwrap();
    assert_eq!(plan, json);
}

/// Start the three processes of one run in the given order, `gap` apart.
fn start_in_order(order: [usize; 3], dir: &Path, run_id: &str, gap: Duration) -> Watchdog {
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
            1 => w.spawn("truth", TRUTH, &["--run-id", run_id, "--threads", "1"]),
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
    for pair in ORDERS.chunks(2) {
        let started: Vec<_> = pair
            .iter()
            .map(|order| {
                let name = format!("{}{}{}", order[0], order[1], order[2]);
                let out = dir.path().join(&name);
                let run_id = unique_run(&format!("order{name}"));
                (
                    name,
                    out.clone(),
                    run_id.clone(),
                    start_in_order(*order, &out, &run_id, Duration::from_millis(150)),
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
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(scenario())
        .unwrap()
        .replace("keep_out_km = 100.0", "keep_out_km = -5.0");
    std::fs::write(&bad, text).unwrap();
    let out = dir.path().join("out");
    let o = run_one(
        LAUNCHER,
        &[
            "run",
            "--scenario",
            bad.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        Duration::from_secs(10),
    );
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
    use klguard_ipc::services::event;
    use klguard_ipc::{Endpoint, NodeStats, Role, RunId};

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
        events.notify(event::PLAN_REQUEST).unwrap();
        events.wait(Duration::from_millis(100)).unwrap();
    };
    assert_eq!(nodes.len(), 150);
    // The plan's own moments are valid statistics (a surrogate of zero).
    let good = |k: usize, producer: u64| {
        let mut m = NodeStats::zeroed();
        m.run_id = run.to_bytes();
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
        events.notify(event::STATS).unwrap();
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
    eos.producer_id = 1;
    eos.nodes_sent = 150 + 10;
    end.send_copy(eos).unwrap();
    events.notify(event::END_OF_STREAM).unwrap();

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
