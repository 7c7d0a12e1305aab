//! Spatial periodic orbits end to end through the launcher: the 9:2 L2 southern NRHO
//! and the L2 southern halo (scenarios/), whose coupled 9x9 SDP must come back
//! `Solved`, run through the three processes to a complete report. The NRHO's report
//! is checked for what the scenario is there to show: the perilune-dense nodes, the
//! bound's growth confined to the perilune pass, and the surrogate leaving its
//! sampling noise there first.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;

use crate::harness::Harness;
use crate::support::*;

/// `klguard run` on scenarios/`file` to a complete report: (report, plan.json).
fn run_scenario(file: &str, tag: &str) -> (Value, Value) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run(tag);
    // Generous: the monitor's ball quadratures on the NRHO's stretched covariances
    // take a minute under a load of 16 on this 2-core machine.
    let mut h = Harness::new(Duration::from_secs(600));
    let sc = repo().join("scenarios").join(file);
    let l = launch(&mut h, Some(Path::new(&sc)), &run, &out, &[]);
    let st = h.wait_exit(l, Duration::from_secs(590));
    let log = h.log(l);
    assert!(st.success(), "klguard run {file} failed:\n{}", h.logs());
    assert_no_panic(&log);
    let report = check_complete_report(&out, &run);
    let plan = read_json(&out.join("plan.json"));
    assert_eq!(plan["sdp"]["status"], "Solved");
    // The coupled problem's P_k are determined to the measured accuracy (a solve at
    // 1e-10 beside the plan's 1e-8; measured 3e-6 on the NRHO, 4e-5 on the halo).
    let ps = &plan["sdp"]["p_sensitivity"];
    assert_eq!(f(&ps["compared_tolerance"]), 1e-10, "{ps}");
    assert!(f(&ps["max_rel_change"]) < 1e-3, "{ps}");
    assert_eq!(
        report["summary"]["flag_counts"]["surrogate_exceeds_bound"],
        0
    );
    (report, plan)
}

#[test]
fn nrho_end_to_end_shows_the_perilune_pass() {
    let (report, plan) = run_scenario("nrho-9-2-south.toml", "nrho");
    let nodes = report["nodes"].as_array().unwrap();
    let t: Vec<f64> = plan["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| f(&n["t_tu"]))
        .collect();
    let horizon = *t.last().unwrap();
    // Sundman nodes: the shortest step at perilune (mid-horizon), ~100x the longest
    // (measured 102).
    let dt: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    let (kmin, dmin) =
        dt.iter().enumerate().fold(
            (0, f64::INFINITY),
            |a, (k, &d)| if d < a.1 { (k, d) } else { a },
        );
    let dmax = dt.iter().cloned().fold(0.0, f64::max);
    assert!(
        (t[kmin] / horizon - 0.5).abs() < 0.01,
        "shortest step at node {kmin}"
    );
    assert!(dmax / dmin > 50.0, "steps {dmin} .. {dmax}");
    // The bound (both integrations, every gamma) grows by orders of magnitude within
    // the perilune pass and hardly outside it: measured, at gamma = 1.5, 9e-5 at
    // 0.45 T and 99.9 % of its final value by 0.51 T.
    for key in ["kld_bound", "kld_bound_fine"] {
        for g in 0..report["gammas"].as_array().unwrap().len() {
            let b = |k: usize| f(&nodes[k][key][g]);
            let end = b(nodes.len() - 1);
            for (k, &tk) in t.iter().enumerate() {
                let x = tk / horizon;
                if x <= 0.45 {
                    assert!(b(k) < 1e-4 * end, "{key}[{g}] node {k}: {} of {end}", b(k));
                }
                if x >= 0.55 {
                    assert!(b(k) > 0.99 * end, "{key}[{g}] node {k}: {} of {end}", b(k));
                }
            }
        }
    }
    // The Gaussian assumption fails first in the perilune pass: the surrogate leaves
    // its sampling threshold there first (measured: node 45, 0.486 T) and peaks at
    // perilune (measured 418 nats at node 74).
    let beyond = |n: &Value| f(&n["kld_surrogate"]) > f(&n["kld_threshold"]);
    let first = nodes
        .iter()
        .position(beyond)
        .expect("the surrogate leaves its noise");
    let x_first = t[first] / horizon;
    assert!(
        (0.45..0.5).contains(&x_first),
        "first at node {first} ({x_first} T)"
    );
    let peak = (0..nodes.len())
        .max_by(|&a, &b| f(&nodes[a]["kld_surrogate"]).total_cmp(&f(&nodes[b]["kld_surrogate"])))
        .unwrap();
    assert!(
        (t[peak] / horizon - 0.5).abs() < 0.01,
        "peak at node {peak}"
    );
}

#[test]
fn halo_end_to_end_keeps_a_small_bound() {
    let (report, _) = run_scenario("halo-l2-south.toml", "halo");
    let nodes = report["nodes"].as_array().unwrap();
    // Strongly unstable but far from the Moon: the final bound at gamma = 1.5 stays
    // below one nat (measured 0.54), against 5.9e7 on the NRHO.
    let end = f(&nodes.last().unwrap()["kld_bound_fine"][0]);
    assert!(end > 0.1 && end < 1.0, "final bound {end}");
}
