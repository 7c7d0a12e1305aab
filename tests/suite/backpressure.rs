//! Back-pressure, with the real binaries: a monitor stopped (SIGSTOP) while the truth
//! simulator sends more nodes than a subscriber queue holds (ipc/README.md section 3)
//! loses the nodes whose statistics found its queue full for the whole back-pressure
//! wait (2 s each); the nodes sent after it continues (SIGCONT) arrive. Truth counts
//! each lost send and its last line names the nodes; the monitor names exactly the
//! nodes it lacks as lost to back-pressure in report.json and exits as for an
//! incomplete stream.
//!
//! The run is in a fresh iceoryx2 domain of its own ([`Domain`]).

use std::path::Path;
use std::time::Duration;

use klguard_ipc::collect::ranges;
use klguard_ipc::services::qos;

use crate::harness::{Domain, Harness};
use crate::support::*;

/// Status of a monitor whose stream ended with nodes missing (ipc/README.md).
const EXIT_INCOMPLETE: i32 = 5;

/// More nodes than a stats queue holds, by a margin that leaves the stopped monitor's
/// queue full for several back-pressure waits.
const NODES: usize = qos::STREAM_DEPTH + 64;

/// The paper scenario (without the k-NN estimate) with `nodes` nodes, in `dir`:
/// the paper's whatever the suite's scenario, as planning 1088 nodes of a spatial
/// orbit takes long and the queue, not the orbit, is under test.
fn scenario_with(dir: &Path, nodes: usize) -> std::path::PathBuf {
    let text = without_knn(&paper_scenario_text());
    let changed = text.replacen("nodes = 150\n", &format!("nodes = {nodes}\n"), 1);
    assert_ne!(changed, text, "no `nodes = 150` in the scenario");
    let path = dir.join("scenario.toml");
    std::fs::write(&path, changed).unwrap();
    path
}

/// The node of a truth line "node K: statistics not delivered to every subscriber".
fn undelivered_node(line: &str) -> Option<usize> {
    let rest = line.split_once("node ")?.1;
    let (k, what) = rest.split_once(": ")?;
    what.starts_with("statistics not delivered to every subscriber")
        .then(|| k.parse().ok())
        .flatten()
}

#[test]
fn a_stopped_monitor_names_the_nodes_lost_to_backpressure() {
    let dir = tempfile::tempdir().unwrap();
    let domain = Domain::fresh();
    let run = unique_run("backpress");
    let sc = scenario_with(dir.path(), NODES);
    let out = dir.path().join("out");
    let mut h = Harness::new(Duration::from_secs(150));
    h.in_domain(&domain);
    let m = monitor_on(&mut h, &sc, &run, &out, &[]);
    let g = guidance_on(&mut h, &sc, &run, &out, &["--particles", "64"]);
    h.wait_line(m, "the plan", Duration::from_secs(90), |l| {
        l.contains("plan received")
    });
    // Stopped before the truth simulator starts: nothing of the stream is taken until
    // it continues, so the queue fills at node STREAM_DEPTH.
    h.signal(m, libc::SIGSTOP);
    // No particle clouds: their queue (16 deep) would fill first and hold the
    // truth simulator at 2 s per cloud.
    let t = truth(&mut h, &run, &["--threads", "1", "--cloud-points", "0"]);
    // Each lost node costs the sender one back-pressure wait: two lost, go on.
    let what = "two nodes not delivered";
    h.wait_until(what, Duration::from_secs(60), |h| {
        h.log(t).lines().filter_map(undelivered_node).count() >= 2
    });
    h.signal(m, libc::SIGCONT);
    h.wait_all(Duration::from_secs(90));
    let logs = h.logs();
    assert_no_panic(&logs);
    assert_eq!(h.code(m), Some(EXIT_INCOMPLETE), "{logs}");
    assert_eq!(h.code(t), Some(0), "{logs}");
    assert_eq!(h.code(g), Some(0), "{logs}");

    // What the truth simulator says it lost, node by node and on its last line.
    let truth_log = h.log(t);
    let lost: Vec<usize> = truth_log.lines().filter_map(undelivered_node).collect();
    assert!(lost.len() >= 2, "{truth_log}");
    assert!(
        lost.iter().all(|&k| k >= qos::STREAM_DEPTH),
        "a node lost before the queue was full: {lost:?}"
    );
    let last = truth_log
        .lines()
        .find(|l| l.contains("nodes published in"))
        .unwrap_or_else(|| panic!("no final line: {truth_log}"));
    assert!(
        last.contains(&format!("{NODES} nodes published in")),
        "{last}"
    );
    // The stopped monitor had not taken up the connection: the sends reached nobody.
    let counted = format!(
        "; {} not delivered to every subscriber: nodes {} reached 0 of 1 subscribers",
        lost.len(),
        ranges(&lost)
    );
    assert!(last.contains(&counted), "{last}\nwanted {counted}");

    // The report: the nodes it lacks are exactly those, and labelled lost.
    let report = read_json(&out.join("report.json"));
    let sum = &report["summary"];
    assert_eq!(sum["complete"], false, "{sum}");
    let missing: Vec<usize> = u64s(&sum["missing_nodes"])
        .iter()
        .map(|&k| k as usize)
        .collect();
    let labelled: Vec<usize> = u64s(&sum["lost_to_backpressure"])
        .iter()
        .map(|&k| k as usize)
        .collect();
    assert_eq!(missing, lost, "the nodes the monitor lacks");
    assert_eq!(labelled, lost, "the nodes labelled lost to back-pressure");
    let ks: Vec<usize> = node_ks(&report).iter().map(|&k| k as usize).collect();
    assert_eq!(ks.len() + lost.len(), NODES);
    assert!(ks.iter().all(|k| !lost.contains(k)));
    let monitor_log = h.log(m);
    let why = format!(
        "lost to back-pressure (sent, never arrived): {}",
        ranges(&lost)
    );
    assert!(monitor_log.contains(&why), "{monitor_log}");
}
