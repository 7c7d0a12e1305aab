//! What the suite's tests share besides the harness: the binaries under test and how
//! to start each on the paper scenario, run ids, and the reading and checking of the
//! files and logs a run leaves.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::harness::{Harness, P};

pub const LAUNCHER: &str = env!("CARGO_BIN_EXE_klguard");
pub const GUIDANCE: &str = env!("CARGO_BIN_EXE_klguard-guidance");
pub const TRUTH: &str = env!("CARGO_BIN_EXE_klguard-truth");
pub const MONITOR: &str = env!("CARGO_BIN_EXE_klguard-monitor");

/// Exit statuses of ipc/README.md section 7.
pub const EXIT_FAILURE: i32 = 1;
pub const EXIT_PEER_DIED: i32 = 3;
pub const EXIT_TIMEOUT: i32 = 4;

/// The repository's root (scenarios/, examples/): the suite belongs to the binaries'
/// package, bin/.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The paper scenario (sigma = 5e-6) as the repository has it, with the k-NN estimate
/// of the non-Gaussian part at every node (the tests of that estimate run it).
pub fn paper_scenario() -> PathBuf {
    repo().join("scenarios/paper-sigma5e-6.toml")
}

/// The scenario the process tests run, as a file of the repository: the paper's
/// (sigma = 5e-6), or the one `KLGUARD_SUITE_SCENARIO` names (e.g.
/// `scenarios/nrho-9-2-south.toml`: the same process rules on a spatial orbit).
pub fn process_scenario() -> PathBuf {
    match std::env::var_os("KLGUARD_SUITE_SCENARIO") {
        Some(file) => repo().join(file),
        None => paper_scenario(),
    }
}

/// [`process_scenario`] without the k-NN estimate (`[monitor] knn_points = 0`) and
/// without the plan's comparison solve at tighter tolerances (`[steering]
/// p_sensitivity = false`), the one the multi-process tests run unless they test
/// those: the estimate of 150 clouds costs seconds of CPU per run, the comparison
/// solve nearly a second on a spatial orbit, and the multi-process tests start over a
/// hundred runs on a two-core machine; neither is what they test (`orbits::` and
/// `pipeline::paper_scenario` run both).
pub fn scenario() -> PathBuf {
    static FILE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    FILE.get_or_init(|| {
        let text = std::fs::read_to_string(process_scenario()).unwrap();
        scratch_scenario("no-knn", &without_sensitivity_solve(&without_knn(&text)))
    })
    .clone()
}

/// A scenario `text` as a file of this test process, named by `name`: in cargo's
/// scratch directory for integration tests (target/tmp), not the system's, because
/// the file outlives the process.
pub fn scratch_scenario(name: &str, text: &str) -> PathBuf {
    let path = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("klguard-suite-{}-{name}.toml", std::process::id()));
    std::fs::write(&path, text).unwrap();
    path
}

/// A scenario's `text` with the k-NN estimate off (`[monitor] knn_points = 0`).
pub fn without_knn(text: &str) -> String {
    let text = text.replacen("[monitor]\n", "[monitor]\nknn_points = 0\n", 1);
    assert!(text.contains("knn_points = 0"), "no [monitor] section");
    text
}

/// A scenario's `text` without the plan's comparison solve (`[steering]
/// p_sensitivity = false`; plan.json then says it was skipped).
pub fn without_sensitivity_solve(text: &str) -> String {
    let text = text.replacen("[steering]\n", "[steering]\np_sensitivity = false\n", 1);
    assert!(
        text.contains("p_sensitivity = false"),
        "no [steering] section"
    );
    text
}

/// The paper scenario's text, whatever [`process_scenario`] is: for the tests that
/// edit its fields (a bad value, a diverging orbit) to test how a scenario is read,
/// not an orbit.
pub fn paper_scenario_text() -> String {
    std::fs::read_to_string(paper_scenario()).unwrap()
}

/// A run id no other run on the machine uses (the test process's pid, a counter and
/// the time), at most 48 characters for tags of up to 12.
pub fn unique_run(tag: &str) -> String {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    let n = N.fetch_add(1, Ordering::SeqCst);
    format!("t-{tag}-{}-{n}-{nanos}", std::process::id())
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// klguard-guidance of `run` on the paper scenario, writing into `out`.
pub fn guidance(h: &mut Harness, run: &str, out: &Path, extra: &[&str]) -> P {
    guidance_on(h, &scenario(), run, out, extra)
}

/// klguard-guidance of `run` on scenario `sc`.
pub fn guidance_on(h: &mut Harness, sc: &Path, run: &str, out: &Path, extra: &[&str]) -> P {
    let mut args = vec!["--scenario", s(sc), "--run-id", run, "--out", s(out)];
    args.extend_from_slice(extra);
    h.spawn("guidance", GUIDANCE, &args)
}

/// klguard-truth of `run`.
pub fn truth(h: &mut Harness, run: &str, extra: &[&str]) -> P {
    let mut args = vec!["--run-id", run];
    args.extend_from_slice(extra);
    h.spawn("truth", TRUTH, &args)
}

/// klguard-monitor of `run` on the paper scenario, writing into `out`.
pub fn monitor(h: &mut Harness, run: &str, out: &Path, extra: &[&str]) -> P {
    monitor_on(h, &scenario(), run, out, extra)
}

/// klguard-monitor of `run` on scenario `sc`.
pub fn monitor_on(h: &mut Harness, sc: &Path, run: &str, out: &Path, extra: &[&str]) -> P {
    let mut args = vec!["--run-id", run, "--scenario", s(sc), "--out", s(out)];
    args.extend_from_slice(extra);
    h.spawn("monitor", MONITOR, &args)
}

/// `klguard run` of `scenario` (the paper's if None) as `run`, into `out`.
pub fn launch(
    h: &mut Harness,
    scenario_file: Option<&Path>,
    run: &str,
    out: &Path,
    extra: &[&str],
) -> P {
    let sc = scenario();
    let file = scenario_file.unwrap_or(&sc);
    let mut args = vec![
        "run",
        "--scenario",
        s(file),
        "--out",
        s(out),
        "--run-id",
        run,
    ];
    args.extend_from_slice(extra);
    h.spawn(run, LAUNCHER, &args)
}

/// The three processes of `run` by hand (monitor, guidance, truth), truth on one
/// thread.
pub fn start_three(
    h: &mut Harness,
    run: &str,
    out: &Path,
    particles: &str,
    monitor_extra: &[&str],
) -> (P, P, P) {
    let m = monitor(h, run, out, monitor_extra);
    let g = guidance(h, run, out, &["--particles", particles]);
    let t = truth(h, run, &["--threads", "1"]);
    (m, g, t)
}

/// The nodes of the monitor's per-node table rows in a log (the monitor's own
/// `klguard-monitor: table ` lines, or the launcher's verbatim relay of them): a row
/// begins with the node index and has a column for every quantity.
pub fn verdict_rows(log: &str) -> Vec<u64> {
    log.lines()
        .filter_map(|l| {
            let row = l.strip_prefix("klguard-monitor: table ").unwrap_or(l);
            let cols: Vec<&str> = row.split_whitespace().collect();
            (cols.len() >= 8).then(|| cols[0].parse().ok()).flatten()
        })
        .collect()
}

/// Wait until the monitor's table (in `p`'s log) holds `n` rows: the Monte Carlo is
/// then under way and the monitor holds the plan. The rows' nodes.
pub fn wait_rows(h: &mut Harness, p: P, n: usize, limit: std::time::Duration) -> Vec<u64> {
    let what = format!("{n} verdict rows from {}", h.name(p));
    h.wait_until(&what, limit, |h| verdict_rows(&h.log(p)).len() >= n);
    verdict_rows(&h.log(p))
}

/// A panic leaves this in stderr (Rust's panic hook).
pub fn assert_no_panic(log: &str) {
    assert!(!log.contains("panicked"), "a process panicked:\n{log}");
}

pub fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

pub fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Files in a directory (hidden ones included); empty if it does not exist.
pub fn files_in(dir: &Path) -> Vec<String> {
    match std::fs::read_dir(dir) {
        Err(_) => Vec::new(),
        Ok(rd) => rd
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect(),
    }
}

/// The `k` of every node in a report.
pub fn node_ks(report: &Value) -> Vec<u64> {
    report["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["k"].as_u64().unwrap())
        .collect()
}

pub fn u64s(v: &Value) -> Vec<u64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

/// The checks every complete report of the paper scenario must pass, against the plan
/// guidance wrote: every node once, in order, at the planned time (bit-exact through
/// the shared-memory plan), nothing rejected, the plan's summaries unchanged.
pub fn check_complete_report(dir: &Path, run_id: &str) -> Value {
    let report = read_json(&dir.join("report.json"));
    let plan = read_json(&dir.join("plan.json"));
    assert_eq!(report["run_id"], run_id);
    let summary = &report["summary"];
    assert_eq!(summary["complete"], true, "{summary}");
    assert_eq!(summary["nodes_expected"], 150);
    assert_eq!(summary["nodes_received"], 150);
    assert_eq!(u64s(&summary["missing_nodes"]), Vec::<u64>::new());
    assert_eq!(
        summary["rejected"].as_array().unwrap().len(),
        0,
        "{summary}"
    );
    let plan_nodes = plan["nodes"].as_array().unwrap();
    assert_eq!(node_ks(&report), (0..150).collect::<Vec<u64>>());
    for (i, (n, p)) in report["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .zip(plan_nodes)
        .enumerate()
    {
        assert_eq!(f(&n["t_tu"]), f(&p["t_tu"]), "node {i}");
    }
    // The solver's determinacy record (or why it was not measured) stays in plan.json
    // (the contract's plan header does not carry it); everything else crossed
    // unchanged.
    let mut sdp = plan["sdp"].clone();
    if let Some(o) = sdp.as_object_mut() {
        o.remove("p_sensitivity");
        o.remove("p_sensitivity_skipped");
    }
    assert_eq!(report["plan"]["sdp"], sdp);
    assert_eq!(report["plan"]["orbit"], plan["orbit"]);
    report
}

/// A partial report: its missing nodes are exactly the complement of its nodes. The
/// missing nodes.
pub fn check_partial(report: &Value) -> Vec<u64> {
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

/// A report.json's text without what legitimately differs between two runs of one
/// seed: the timings (every line of the `"stage_seconds": { ... }` block, the
/// `"solve_seconds"` and `"plan_seconds"` lines), the run id and token lines, and the
/// truth's threads that `settings` records (the runs compared differ in them by
/// design: the same bytes whatever the thread count). The rest is compared byte for
/// byte.
pub fn without_timings(text: &str) -> String {
    let mut out = String::new();
    let mut skipping: Option<usize> = None;
    for line in text.lines() {
        let indent = line.len() - line.trim_start().len();
        if let Some(ind) = skipping {
            if indent == ind && line.trim_start().starts_with('}') {
                skipping = None;
            }
            continue;
        }
        if line.contains("\"stage_seconds\": {") {
            if !line.trim_end().ends_with('}') {
                skipping = Some(indent);
            }
            continue;
        }
        if line.contains("\"solve_seconds\"")
            || line.contains("\"plan_seconds\"")
            || line.trim_start().starts_with("\"run_id\":")
            || line.trim_start().starts_with("\"run_token\":")
            || line.trim_start().starts_with("\"threads\":")
            || line.trim_start().starts_with("\"threads_unknown\":")
        {
            continue;
        }
        out.push_str(line);
        out.push('\n');
    }
    out
}

/// Pids of the direct children of `pid` whose command name is `comm`.
pub fn children_named(pid: i32, comm: &str) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(p) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{p}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...; comm may hold spaces, so split at the last ')'.
        let (Some(a), Some(b)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        let name = &stat[a + 1..b];
        let ppid: i32 = stat[b + 2..]
            .split_whitespace()
            .nth(1)
            .and_then(|x| x.parse().ok())
            .unwrap_or(0);
        // /proc comm is cut at 15 characters.
        if ppid == pid && comm.starts_with(name) && !name.is_empty() {
            out.push(p);
        }
    }
    out
}

/// SIGKILL a process the harness did not start (a child of one of its children, found
/// with [`children_named`] while its parent is alive and has not reaped it).
pub fn kill_grandchild(pid: i32) {
    signal_grandchild(pid, libc::SIGKILL);
}

/// Send `sig` to a child of a child of ours (its pid read from /proc).
pub fn signal_grandchild(pid: i32, sig: i32) {
    // SAFETY: kill(2) with a pid just read from /proc as the child of a live process
    // of ours, which keeps that pid until it reaps the child.
    let r = unsafe { libc::kill(pid, sig) };
    assert_eq!(r, 0, "kill -{sig} {pid}");
}

/// What of run `run` is still in iceoryx2: its nodes (alive or dead) and services,
/// by name, without cleaning anything (listing only looks). Empty once every process
/// of the run ended and its resources were removed.
pub fn run_leftovers(run: &str) -> Vec<String> {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::*;
    type Svc = klguard_ipc::services::Svc;
    klguard_ipc::init_iceoryx_logging();
    let prefix = format!("klguard/{run}/");
    let mut out = Vec::new();
    Node::<Svc>::list(Config::global_config(), |s| {
        let (state, v): (&str, Option<String>) = match &s {
            NodeState::Alive(v) => (
                "alive",
                v.details().as_ref().map(|d| d.name().as_str().to_string()),
            ),
            NodeState::Dead(v) => (
                "dead",
                v.details().as_ref().map(|d| d.name().as_str().to_string()),
            ),
            _ => ("", None),
        };
        if let Some(n) = v.filter(|n| n.starts_with(&prefix)) {
            out.push(format!("node {n} ({state})"));
        }
        CallbackProgression::Continue
    })
    .unwrap();
    Svc::list(Config::global_config(), |d| {
        let n = d.static_details.name().as_str();
        if n.starts_with(&prefix) {
            out.push(format!("service {n}"));
        }
        CallbackProgression::Continue
    })
    .unwrap();
    out.sort();
    out
}

/// A zenoh TCP endpoint on 127.0.0.1 that nothing listens on: a port bound by the
/// system and released at once.
pub fn free_endpoint() -> String {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    format!("tcp/127.0.0.1:{port}")
}
