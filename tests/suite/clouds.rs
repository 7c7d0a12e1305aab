//! Particle clouds over the contract (`klguard/<run-id>/cloud`): the monitor's k-NN
//! estimate of the non-Gaussian part from the clouds the truth simulator publishes,
//! and its absence (null, never zero) when a simulator publishes none.

use std::time::Duration;

use serde_json::Value;

use crate::harness::Harness;
use crate::support::*;

/// The independent measurement of J at node 84 (day 9.1) of the paper scenario at
/// sigma = 5e-6: 0.130 with 64000 particles (k-NN, k = 5, Gaussian-calibrated).
const J_DAY_9: f64 = 0.130;

fn nongaussian(n: &Value) -> (f64, f64) {
    (f(&n["kld_nongaussian"]), f(&n["kld_nongaussian_se"]))
}

/// The non-Gaussian part in a complete report of the paper scenario through the
/// launcher (checked by `pipeline::paper_scenario_end_to_end_through_the_launcher`,
/// whose run it is): every node estimated from its cloud, with a standard error.
pub fn check_paper_nongaussian(report: &Value) {
    assert_eq!(report["summary"]["rejected"].as_array().unwrap().len(), 0);
    let nodes = report["nodes"].as_array().unwrap();
    for n in nodes {
        let k = &n["k"];
        assert!(
            n["kld_nongaussian_error"].is_null(),
            "node {k}: {}",
            n["kld_nongaussian_error"]
        );
        let (j, se) = nongaussian(n);
        assert!(
            j.is_finite() && se.is_finite() && se >= 0.0,
            "node {k}: {j} ± {se}"
        );
        // The truth estimate is the surrogate plus J, its error at least J's.
        let (t, tse) = (f(&n["kld_truth_estimate"]), f(&n["kld_truth_estimate_se"]));
        assert!((t - (f(&n["kld_surrogate"]) + j)).abs() < 1e-12, "node {k}");
        assert!(tse >= se, "node {k}: {tse} < {se}");
        // klguard-truth sends every cloud with its twin, which calibrates it.
        assert_eq!(n["kld_nongaussian_calibration"], "twin", "node {k}");
    }
    // Node 0: the cloud is the initial Gaussian draw and its twin the same draw, so
    // the twin calibration gives exactly 0 (the twin travelled with the cloud).
    assert_eq!(nongaussian(&nodes[0]), (0.0, 0.0));
    // Day 9.1: the independent 64000-particle value, within the estimator's own bias at
    // 4000 points (10 %, `entropy::knn`) and 4 standard errors of this estimate.
    let (j, se) = nongaussian(&nodes[84]);
    assert!(
        (j - J_DAY_9).abs() < 0.1 * J_DAY_9 + 4.0 * se && se < 0.03,
        "node 84: {j} ± {se} vs {J_DAY_9}"
    );
    // The peak of J is there (days 8 to 10), far from zero.
    let peak = nodes
        .iter()
        .max_by(|a, b| f(&a["kld_nongaussian"]).total_cmp(&f(&b["kld_nongaussian"])))
        .unwrap();
    let day = f(&peak["t_tu"]) * f(&report["plan"]["units"]["tu_s"]) / 86400.0;
    assert!((8.0..10.0).contains(&day), "peak of J at day {day}");
    // The time the k-NN work took is recorded.
    assert!(f(&report["summary"]["stage_seconds"]["monitor_knn"]) > 0.0);
}

#[test]
fn a_truth_without_clouds_gives_null_never_zero() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("noclouds");
    let mut h = Harness::new(Duration::from_secs(60));
    let sc = paper_scenario();
    let m = monitor_on(&mut h, &sc, &run, &out, &[]);
    guidance_on(&mut h, &sc, &run, &out, &["--particles", "1000"]);
    truth(&mut h, &run, &["--cloud-points", "0"]);
    let st = h.wait_exit(m, Duration::from_secs(50));
    assert!(st.success(), "monitor failed:\n{}", h.logs());
    h.wait_all(Duration::from_secs(20));
    let report = check_complete_report(&out, &run);
    let text = std::fs::read_to_string(out.join("report.json")).unwrap();
    for n in report["nodes"].as_array().unwrap() {
        for key in [
            "kld_nongaussian",
            "kld_nongaussian_se",
            "kld_truth_estimate",
            "kld_truth_estimate_se",
            "kld_nongaussian_calibration",
        ] {
            assert!(n[key].is_null(), "node {}: {key} = {}", n["k"], n[key]);
        }
        let why = n["kld_nongaussian_error"].as_str().unwrap_or_default();
        assert!(why.contains("no particle cloud"), "node {}: {why}", n["k"]);
        let flags: Vec<&str> = n["flags"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(Value::as_str)
            .collect();
        assert!(
            !flags.contains(&"truth_estimate_exceeds_bound")
                && !flags.contains(&"bound_nearly_tight"),
            "node {}: {flags:?}",
            n["k"]
        );
    }
    assert!(text.contains("\"kld_nongaussian\": null"));
    let csv = std::fs::read_to_string(out.join("nodes.csv")).unwrap();
    assert_eq!(csv.lines().count(), 151);
}
