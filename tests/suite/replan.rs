//! The online re-plan loop through the three processes: `klguard run` on
//! `scenarios/paper-replan.toml` (the KL-robust paper plan with a `[replan]` section,
//! margin 0.9). The monitor's verdict at the node where the robust bound passes 0.9
//! of the tolerance triggers a re-plan; guidance plans the rest robustly from what
//! the Monte Carlo measured there and publishes version 1 (and, the same way, 2);
//! truth resumes its particles with the new gains; the monitor evaluates the reopened
//! nodes against the new plan, its bound restarted from the measured relative
//! entropy. The report must show each version from its trigger node on, with the
//! reason there, and the verdict rules must hold on the re-planned nodes.

use std::time::Duration;

use crate::harness::Harness;
use crate::support::*;

#[test]
fn a_tight_margin_triggers_a_replan_that_the_report_follows() {
    let scenario = repo().join("scenarios/paper-replan.toml");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("replan");
    // A robust plan and two robust re-plans: a minute on a loaded machine.
    let mut h = Harness::new(Duration::from_secs(600));
    let l = launch(&mut h, Some(&scenario), &run, &out, &[]);
    let st = h.wait_exit(l, Duration::from_secs(590));
    let log = h.log(l);
    assert!(st.success(), "klguard run failed:\n{}", h.logs());
    assert_no_panic(&log);

    let report = read_json(&out.join("report.json"));
    assert_eq!(report["summary"]["complete"], true);
    assert_eq!(report["summary"]["rejected"].as_array().unwrap().len(), 0);
    let gammas: Vec<f64> = report["gammas"].as_array().unwrap().iter().map(f).collect();
    let g = gammas.iter().position(|&x| x == 10.0).unwrap();
    let delta = 0.01;
    let nodes = report["nodes"].as_array().unwrap();
    assert_eq!(nodes.len(), 150);
    let version = |k: usize| nodes[k]["plan_version"].as_u64().unwrap();
    // The versions' first nodes, in order, each with its reason.
    let firsts: Vec<usize> = (1..150).filter(|&k| version(k) != version(k - 1)).collect();
    assert!(!firsts.is_empty(), "no re-plan:\n{log}");
    assert!(firsts.len() <= 2, "max_replans = 2: {firsts:?}");
    for (i, &first) in firsts.iter().enumerate() {
        assert_eq!(version(first), i as u64 + 1, "node {first}");
        assert_eq!(version(first - 1), i as u64);
        let why = nodes[first]["replan"].as_str().unwrap_or_default();
        assert!(
            why.starts_with(&format!(
                "node {first}: the robust halfspace keep-out bound at gamma = 10"
            )),
            "node {first}: {why}"
        );
        // The trigger crossed 0.9 of the tolerance under the version it replaced:
        // the value in the reason, which the monitor also logged, above the level.
        let value: f64 = why
            .split(" is ")
            .nth(1)
            .and_then(|s| s.split(',').next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("no value in {why}"));
        assert!(value > 0.9 * delta, "{why}");
        assert!(
            log.contains(&format!("klguard-guidance: re-planning: node {first}:")),
            "{log}"
        );
        assert!(
            log.contains(&format!("resuming from node {first} with its gains")),
            "{log}"
        );
    }
    // Versions only grow and only change at those nodes; no reason elsewhere.
    for (k, n) in nodes.iter().enumerate() {
        if !firsts.contains(&k) {
            assert!(n["replan"].is_null(), "node {k}");
            if k > 0 {
                assert_eq!(version(k), version(k - 1), "node {k}");
            }
        }
    }
    // The verdict rules on the re-planned nodes. At a re-plan's first node the KLD
    // bound restarts, for every gamma, from the one measured relative entropy.
    for &first in &firsts {
        let b: Vec<f64> = nodes[first]["kld_bound"]
            .as_array()
            .unwrap()
            .iter()
            .map(f)
            .collect();
        assert!(b.iter().all(|&x| x == b[0]), "node {first}: {b:?}");
        assert_eq!(nodes[first]["kld_bound_fine"][0].as_f64(), Some(b[0]));
        // Measured, it may exceed what the replaced version predicted there.
        assert!(b[0] > 0.0, "node {first}: {b:?}");
    }
    for (k, n) in nodes.iter().enumerate() {
        let hs = f(&n["risk_bound_halfspace"][g]);
        // The bound grows with gamma, never below the nominal risk, and holds the
        // tolerance after each version's first node (its first node's state is what
        // was measured: no plan changes it).
        let per: Vec<f64> = n["risk_bound_halfspace"]
            .as_array()
            .unwrap()
            .iter()
            .map(f)
            .collect();
        assert!(per.windows(2).all(|w| w[0] <= w[1]), "node {k}: {per:?}");
        assert!(hs >= f(&n["risk_nominal_halfspace"]), "node {k}");
        if version(k) > 0 && !firsts.contains(&k) {
            assert!(hs <= delta * (1.0 + 1e-6), "node {k}: {hs:e}");
        }
        // The particles: none beyond what the bound allows (4000 particles).
        assert!(f(&n["risk_empirical_ci"][0]) <= hs.max(delta), "node {k}");
        assert!(n["flags"]
            .as_array()
            .unwrap()
            .iter()
            .all(|x| x != "truth_estimate_exceeds_bound" && x != "surrogate_exceeds_bound"));
    }
    // nodes.csv carries the same per node.
    let csv = std::fs::read_to_string(out.join("nodes.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = head.iter().position(|c| *c == "plan_version").unwrap();
    for (k, line) in lines.enumerate() {
        let cell = line.split(',').nth(col).unwrap();
        assert_eq!(cell, version(k).to_string(), "nodes.csv node {k}");
    }
}
