//! The Python truth simulator (`examples/python_truth/truth_sim.py`) in place of
//! klguard-truth: the real klguard-guidance and klguard-monitor binaries, the paper
//! scenario, 1000 particles, every process under a watchdog.
//!
//! The Python simulator starts first, so it creates the run's services and the Rust
//! processes must open them (which iceoryx2 refuses unless the Python side's type
//! names, sizes and QoS are exactly the Rust ones); the monitor comes next and
//! guidance last (the plan reaches two late subscribers).
//!
//! Independent check of the numbers: the same scenario is run with the Rust
//! klguard-truth, and the two Monte Carlo implementations (different integrator code,
//! different random streams) must agree within sampling error. The surrogate KLD of
//! N particles is, to first order, a scaled noncentral chi-square: 2 N R_MC ~
//! chi'^2(k = n + n(n+1)/2 = 27, lambda = 2 N R) for a true Gaussian divergence R,
//! so its standard deviation is sqrt(2 (k + 2 lambda)) / (2 N) (0.0037 nats at R = 0
//! and N = 1000; its mean is the floor k/(2N) = 0.0135). Two independent runs differ
//! by sqrt(2) times that; the test allows 5 of those standard deviations, with R
//! taken (conservatively) as the larger of the two estimates, both for the average
//! over the nodes (correlated in time, so no credit is taken for averaging) and for
//! the largest node value.
//!
//! Measured (seeds 1 to 4, 1000 particles, sigma = 5e-6): node-averaged surrogate KLD
//! 0.038 to 0.048 (Python) and 0.043 to 0.057 (Rust), largest node value 0.11 to 0.17
//! near perilune for both; the allowance at R = 0.05 is 0.07 for the average. A
//! simulator whose noise is 30% too strong gives an average of 0.28 and fails (allowed
//! 0.17 there); one that ignores the gains gives thousands.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::Value;

use crate::harness::Harness;
use crate::python;
use crate::support::{guidance_on, monitor_on, paper_scenario, truth, unique_run};

const PARTICLES: u64 = 1000;
/// Longest a whole pipeline may take before the watchdog kills it.
const WATCHDOG: Duration = Duration::from_secs(90);
/// Timeouts handed to the processes themselves (all shorter than the watchdog).
const PROCESS_TIMEOUT_S: &str = "40";

enum Truth {
    /// The Python simulator first, then the monitor, then guidance.
    Python(String),
    /// Guidance and the Python simulator; the monitor only once the simulator has
    /// published every node (it must get the stream from history).
    PythonLateMonitor(String),
    /// klguard-truth, started with the others.
    Rust,
}

fn python_truth(py: &str, run: &str) -> Command {
    let mut c = Command::new(py);
    c.arg(python::example_dir().join("truth_sim.py"))
        .args(["--run-id", run, "--timeout", PROCESS_TIMEOUT_S])
        .args(["--particles", &PARTICLES.to_string()]);
    c
}

/// One run of the three processes; the monitor's report.
fn run_pipeline(sim: Truth, tag: &str, dir: &Path) -> Value {
    let run = unique_run(tag);
    let mut h = Harness::new(WATCHDOG);
    let limit = WATCHDOG - Duration::from_secs(5);
    let (linger, timeout) = (
        ["--linger", PROCESS_TIMEOUT_S],
        ["--timeout", PROCESS_TIMEOUT_S],
    );
    match sim {
        Truth::Python(py) => {
            let t = h.spawn_cmd("python-truth", python_truth(&py, &run));
            // Its services exist once it says it waits for the plan.
            h.wait_line(t, "`waiting for the plan`", limit, |l| {
                l.contains("waiting for the plan")
            });
            monitor_on(&mut h, &paper_scenario(), &run, dir, &timeout);
            guidance_on(&mut h, &paper_scenario(), &run, dir, &linger);
        }
        Truth::PythonLateMonitor(py) => {
            guidance_on(&mut h, &paper_scenario(), &run, dir, &linger);
            let t = h.spawn_cmd("python-truth", python_truth(&py, &run));
            h.wait_line(t, "`nodes published`", limit, |l| {
                l.contains("nodes published")
            });
            monitor_on(&mut h, &paper_scenario(), &run, dir, &timeout);
        }
        Truth::Rust => {
            guidance_on(&mut h, &paper_scenario(), &run, dir, &linger);
            monitor_on(&mut h, &paper_scenario(), &run, dir, &timeout);
            let n = PARTICLES.to_string();
            truth(&mut h, &run, &[&timeout[..], &["--particles", &n]].concat());
        }
    }
    h.wait_all(limit);
    for p in h.children() {
        assert!(
            h.status(p).is_some_and(|s| s.success()),
            "{} failed\n{}",
            h.name(p),
            h.logs()
        );
    }
    let text = std::fs::read_to_string(dir.join("report.json"))
        .unwrap_or_else(|e| panic!("no report.json ({e})\n{}", h.logs()));
    serde_json::from_str(&text).expect("report.json is JSON")
}

fn num(v: &Value, key: &str, k: usize) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("node {k}: `{key}` is not a number: {}", v[key]))
}

/// Complete, every node once and in order, all numbers sane; the per-node surrogate
/// KLDs and floors.
fn check_report(r: &Value, label: &str) -> (Vec<f64>, Vec<f64>) {
    let s = &r["summary"];
    let nodes = r["nodes"].as_array().expect("nodes");
    let expected = s["nodes_expected"].as_u64().expect("nodes_expected") as usize;
    assert_eq!(expected, 150, "{label}: the paper scenario has 150 nodes");
    assert_eq!(
        s["nodes_received"].as_u64(),
        Some(expected as u64),
        "{label}: {s}"
    );
    assert_eq!(s["complete"], Value::Bool(true), "{label}: {s}");
    assert_eq!(
        s["missing_nodes"].as_array().map(Vec::len),
        Some(0),
        "{label}: {s}"
    );
    assert_eq!(
        s["rejected"].as_array().map(Vec::len),
        Some(0),
        "{label}: {s}"
    );
    assert_eq!(nodes.len(), expected, "{label}");
    let gammas = r["gammas"].as_array().expect("gammas").len();
    let (mut kld, mut floor) = (Vec::new(), Vec::new());
    let mut t_prev = f64::NEG_INFINITY;
    for (k, n) in nodes.iter().enumerate() {
        assert_eq!(
            n["k"].as_u64(),
            Some(k as u64),
            "{label}: nodes out of order"
        );
        let t = num(n, "t_tu", k);
        assert!(t > t_prev, "{label}: node {k} time {t} after {t_prev}");
        t_prev = t;
        let d = num(n, "kld_surrogate", k);
        // A Kullback-Leibler divergence is >= 0; the estimator is too (it is the exact
        // divergence between two Gaussians).
        assert!(
            d.is_finite() && d >= 0.0,
            "{label}: node {k}: kld_surrogate {d}"
        );
        kld.push(d);
        floor.push(num(n, "kld_floor", k));
        for key in [
            "risk_nominal_halfspace",
            "risk_nominal_ball",
            "risk_surrogate_ball",
            "risk_empirical",
        ] {
            let p = num(n, key, k);
            assert!((0.0..=1.0).contains(&p), "{label}: node {k}: {key} = {p}");
        }
        // Every particle survives the paper scenario, so the empirical risk is a count
        // out of PARTICLES.
        let hits = num(n, "risk_empirical", k) * PARTICLES as f64;
        assert!(
            (hits - hits.round()).abs() < 1e-6,
            "{label}: node {k}: risk_empirical {} is not a count out of {PARTICLES}",
            n["risk_empirical"]
        );
        for key in ["risk_bound_ball", "risk_bound_halfspace"] {
            let v = n[key]
                .as_array()
                .unwrap_or_else(|| panic!("node {k}: {key}"));
            assert_eq!(v.len(), gammas, "{label}: node {k}: {key} per gamma");
            for (g, p) in v.iter().enumerate() {
                let p = p.as_f64().unwrap_or(f64::NAN);
                assert!(
                    (0.0..=1.0).contains(&p),
                    "{label}: node {k}: {key}[{g}] = {p}"
                );
            }
        }
        let b = n["kld_bound"].as_array().expect("kld_bound");
        assert_eq!(b.len(), gammas, "{label}: node {k}: kld_bound per gamma");
        assert!(
            b.iter()
                .all(|x| x.as_f64().is_some_and(|x| x.is_finite() && x >= 0.0)),
            "{label}: node {k}: kld_bound {b:?}"
        );
    }
    (kld, floor)
}

/// Five standard deviations of the difference of two independent surrogate-KLD
/// estimates of divergence `r` from PARTICLES particles (see the module docs).
fn tolerance(r: f64) -> f64 {
    let n = PARTICLES as f64;
    let k = 27.0;
    let lambda = 2.0 * n * r;
    5.0 * 2f64.sqrt() * (2.0 * (k + 2.0 * lambda)).sqrt() / (2.0 * n)
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn python_truth_replaces_klguard_truth_on_the_paper_scenario() {
    let py = python::require();
    let dir_py = tempfile::tempdir().unwrap();
    let dir_rs = tempfile::tempdir().unwrap();
    let report_py = run_pipeline(Truth::Python(py), "pytruth", dir_py.path());
    let (kld_py, floor_py) = check_report(&report_py, "python truth");
    let report_rs = run_pipeline(Truth::Rust, "rstruth", dir_rs.path());
    let (kld_rs, _) = check_report(&report_rs, "rust truth");

    // Sampling floor of the estimator for 1000 particles, the approximation
    // (the monitor's exact value differs by O(1/N^2): under 2% at N = 1000).
    let floor = (6.0 + 21.0) / (2.0 * PARTICLES as f64);
    let (m_py, m_rs) = (mean(&kld_py), mean(&kld_rs));
    let max_rs = kld_rs.iter().cloned().fold(0.0, f64::max);
    let (k_max, max_py) = kld_py
        .iter()
        .cloned()
        .enumerate()
        .fold((0, 0.0), |a, (k, v)| if v > a.1 { (k, v) } else { a });
    eprintln!(
        "surrogate KLD, mean over nodes: python {m_py:.4e}, rust {m_rs:.4e}; \
         max: python {max_py:.4e} (node {k_max}), rust {max_rs:.4e}; floor {floor:.4e}"
    );
    assert!(
        floor_py.iter().all(|f| (f - floor).abs() < 0.02 * floor),
        "kld_floor {:?} is not the floor of {PARTICLES} particles, (n + n(n+1)/2)/(2N) = {floor}",
        &floor_py[..3]
    );
    let tol_mean = tolerance(m_py.max(m_rs));
    assert!(
        (m_py - m_rs).abs() <= tol_mean,
        "node-averaged surrogate KLD: python {m_py:e} vs rust {m_rs:e} (allowed {tol_mean:e})"
    );
    // The clouds crossed the contract from both simulators: the Python one publishes
    // them without a twin (the monitor calibrates by its table), klguard-truth with
    // one. At the node where J peaks they agree within 4 standard errors of their
    // difference (the two estimators differ only in their calibration noise).
    let ng = |r: &serde_json::Value, k: usize| {
        let n = &r["nodes"][k];
        (
            n["kld_nongaussian"].as_f64().unwrap_or(f64::NAN),
            n["kld_nongaussian_se"].as_f64().unwrap_or(f64::NAN),
        )
    };
    let nodes = report_rs["nodes"].as_array().unwrap().len();
    for k in 0..nodes {
        let (j, se) = ng(&report_py, k);
        assert!(
            j.is_finite() && se.is_finite(),
            "python truth: node {k}: no non-Gaussian estimate ({})",
            report_py["nodes"][k]["kld_nongaussian_error"]
        );
        // Each report says which calibration it applied.
        assert_eq!(
            report_py["nodes"][k]["kld_nongaussian_calibration"], "table",
            "node {k}"
        );
        assert_eq!(
            report_rs["nodes"][k]["kld_nongaussian_calibration"], "twin",
            "node {k}"
        );
    }
    let k_peak = (0..nodes)
        .max_by(|&a, &b| ng(&report_rs, a).0.total_cmp(&ng(&report_rs, b).0))
        .unwrap();
    let ((jp, sp), (jr, sr)) = (ng(&report_py, k_peak), ng(&report_rs, k_peak));
    eprintln!("J at node {k_peak}: python {jp:.4} ± {sp:.4}, rust {jr:.4} ± {sr:.4}");
    assert!(
        (jp - jr).abs() < 4.0 * sp.hypot(sr) && jr > 4.0 * sr,
        "J at node {k_peak}: python {jp} ± {sp} vs rust {jr} ± {sr}"
    );
    let tol_max = tolerance(max_py.max(max_rs));
    assert!(
        (max_py - max_rs).abs() <= tol_max,
        "largest surrogate KLD: python {max_py:e} (node {k_max}) vs rust {max_rs:e} \
         (allowed {tol_max:e})"
    );
}

/// A monitor that subscribes after the Python simulator has sent its whole stream
/// still gets every node: the simulator re-delivers its history when the monitor
/// announces itself (STATS_SUBSCRIBED), as the contract requires of a producer.
#[test]
fn a_late_monitor_gets_the_python_stream_from_history() {
    let py = python::require();
    let dir = tempfile::tempdir().unwrap();
    let report = run_pipeline(Truth::PythonLateMonitor(py), "pylate", dir.path());
    let (kld, floor) = check_report(&report, "late monitor");
    // The stream is the Python one: floors of 1000 particles, and a surrogate KLD of
    // the size measured in the other test (largest node value 0.11 to 0.17 for both
    // simulators), far below a nat; a simulator that ignored the gains gives thousands.
    let f = (6.0 + 21.0) / (2.0 * PARTICLES as f64);
    assert!(
        floor.iter().all(|x| (x - f).abs() < 0.02 * f),
        "kld_floor {:?}",
        &floor[..3]
    );
    assert!(
        kld.iter().all(|d| *d < 1.0),
        "surrogate KLD up to {:e}",
        kld.iter().cloned().fold(0.0, f64::max)
    );
    // Clouds are not kept for a whole run: the nodes whose cloud the late monitor
    // missed say so, and the non-Gaussian part there is null, never zero.
    for n in report["nodes"].as_array().unwrap() {
        let why = n["kld_nongaussian_error"].as_str().unwrap_or_default();
        assert!(
            n["kld_nongaussian"].as_f64().is_some() || why.contains("no particle cloud"),
            "node {}: {} ({why})",
            n["k"],
            n["kld_nongaussian"]
        );
    }
}
