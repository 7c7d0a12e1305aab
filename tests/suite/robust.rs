//! KL-robust planning through the three processes: `klguard run` on
//! `scenarios/paper-robust.toml` (the paper scenario with a `[robust]` section). The
//! monitor, which knows nothing of robust planning, must find the robust keep-out
//! bound at the design gamma at or below the tolerance at every constrained node, the
//! truth estimate of the relative entropy (surrogate + non-Gaussian part) inside the
//! ball of radius R the plan was designed for, and the Monte Carlo's empirical
//! keep-out risk below the bound.

use std::time::Duration;

use crate::harness::Harness;
use crate::support::*;

#[test]
fn robust_plan_meets_its_tolerance_in_the_monitors_report() {
    let scenario = repo().join("scenarios/paper-robust.toml");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("robust");
    // Generous: the robust plan takes a few seconds on an idle machine, several times
    // that on a loaded one.
    let mut h = Harness::new(Duration::from_secs(300));
    let l = launch(&mut h, Some(&scenario), &run, &out, &[]);
    let st = h.wait_exit(l, Duration::from_secs(290));
    let log = h.log(l);
    assert!(st.success(), "klguard run failed:\n{}", h.logs());
    assert_no_panic(&log);
    assert!(log.contains("klguard-guidance: robust plan:"), "{log}");

    let plan = read_json(&out.join("plan.json"));
    let report = read_json(&out.join("report.json"));
    let robust = &plan["robust"];
    assert_eq!(robust["stop"]["reason"], "converged", "{}", robust["stop"]);
    let delta = f(&robust["tolerance"]);
    let gamma = f(&robust["gamma"]);
    assert_eq!(robust["constraint"], "halfspace");
    let g = report["gammas"]
        .as_array()
        .unwrap()
        .iter()
        .position(|x| f(x) == gamma)
        .expect("the design gamma is among the monitor's");
    let constrained: Vec<usize> = robust["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k.as_u64().unwrap() as usize)
        .collect();
    assert!(
        constrained.len() > 50,
        "{} constrained nodes",
        constrained.len()
    );
    // The Gaussian plan (iteration 0) broke the tolerance there.
    assert!(f(&robust["iterations"][0]["max_bound"]) > 10.0 * delta);

    assert_eq!(report["summary"]["complete"], true);
    let nodes = report["nodes"].as_array().unwrap();
    assert_eq!(nodes.len(), plan["nodes"].as_array().unwrap().len());
    let mut largest: f64 = 0.0;
    for &k in &constrained {
        let n = &nodes[k];
        assert_eq!(n["k"].as_u64().unwrap() as usize, k);
        let hs = f(&n["risk_bound_halfspace"][g]);
        let ball = f(&n["risk_bound_ball"][g]);
        assert!(
            hs <= delta,
            "node {k}: robust half-space bound {hs:e} > {delta:e}"
        );
        assert!(
            ball <= hs,
            "node {k}: ball bound {ball:e} above the half-space's {hs:e}"
        );
        // The planner's own evaluation is the monitor's, to the last digits.
        let own = f(&robust["final_nodes"][k]["bound"]);
        assert!(
            (own - hs).abs() <= 1e-9 * hs,
            "node {k}: plan {own:e} vs monitor {hs:e}"
        );
        // The particles: the empirical keep-out fraction below the robust bound, and
        // its confidence interval's lower end below the tolerance.
        let emp = f(&n["risk_empirical"]);
        let low = f(&n["risk_empirical_ci"][0]);
        assert!(
            emp <= ball,
            "node {k}: empirical {emp:e} above the ball bound {ball:e}"
        );
        assert!(
            low <= delta,
            "node {k}: empirical interval starts at {low:e}"
        );
        // The truth estimate of the relative entropy, where the run has one (from the
        // particle clouds), lies within the radius the plan was designed for (the
        // bound at the design gamma), allowing the surrogate's bias floor (kld_floor:
        // the estimate contains the surrogate, and at 4000 particles its floor,
        // 3.4e-3 nats, is above R at the first window nodes) and three of its
        // standard errors.
        let r = f(&n["kld_bound"][g]);
        if let Some(truth) = n["kld_truth_estimate"].as_f64() {
            let se = f(&n["kld_truth_estimate_se"]);
            assert!(
                truth <= r + f(&n["kld_floor"]) + 3.0 * se,
                "node {k}: truth estimate {truth:e} (se {se:e}) above the bound {r:e}"
            );
        }
        assert!(
            (f(&robust["final_nodes"][k]["r"]) - r).abs() <= 1e-9 * r.max(1e-300),
            "node {k}: the plan's R and the monitor's differ"
        );
        let flags: Vec<&str> = n["flags"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_str().unwrap())
            .collect();
        assert!(
            !flags.contains(&"robust_bound_exceeds_tolerance")
                && !flags.contains(&"empirical_exceeds_tolerance"),
            "node {k}: {flags:?}"
        );
        largest = largest.max(hs);
    }
    // The constraint binds: the plan spends its tolerance, not more.
    assert!(largest > 0.99 * delta, "largest bound {largest:e}");
}

/// A robust tolerance no steering can reach (1e-30 at gamma = 10: eps_max is below
/// e^-3000 once R reaches 0.1) ends `klguard plan` and `klguard run` with exit 1 and a
/// message that names the first node that cannot meet it and the smallest robust bound
/// reachable there, not a solver status alone; nothing is written.
#[test]
fn an_unreachable_tolerance_names_the_node_and_the_smallest_bound() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(repo().join("scenarios/paper-robust.toml"))
        .unwrap()
        .replace("gamma = 10.0\n", "gamma = 10.0\ntolerance = 1e-30\n");
    let path = dir.path().join("unreachable.toml");
    std::fs::write(&path, text).unwrap();
    let p = path.to_str().unwrap();
    for cmd in ["plan", "run"] {
        let out = dir.path().join(format!("out-{cmd}"));
        let run = unique_run("robust-bad");
        let mut args = vec![cmd, "--scenario", p, "--out", out.to_str().unwrap()];
        if cmd == "run" {
            args.extend(["--run-id", &run, "--particles", "500", "--timeout", "120"]);
        }
        // Generous: the diagnosis solves a few SDPs; a loaded machine is slow.
        let mut h = Harness::new(Duration::from_secs(200));
        let l = h.run(
            &format!("klguard {cmd}"),
            LAUNCHER,
            &args,
            Duration::from_secs(180),
        );
        let log = h.log(l);
        assert_eq!(h.code(l), Some(EXIT_FAILURE), "`klguard {cmd}`\n{log}");
        assert_no_panic(&log);
        let line = log
            .lines()
            .find(|l| l.contains("cannot meet the robust tolerance 1e-30"))
            .unwrap_or_else(|| panic!("`klguard {cmd}`: no diagnosis\n{log}"));
        // "node K (t = ... TU) cannot meet ...: the smallest robust bound reachable
        // there is B (...)", with K an interior node and 1e-30 < B < 1.
        let k: usize = line
            .split("node ")
            .nth(1)
            .and_then(|s| s.split_whitespace().next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("no node in `{line}`"));
        assert!(k > 0 && k < 149, "{line}");
        let best: f64 = line
            .split("reachable there is ")
            .nth(1)
            .and_then(|s| s.split_whitespace().next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("no bound in `{line}`"));
        assert!(best > 1e-30 && best < 1.0, "{line}");
        assert!(
            !out.join("plan.json").exists(),
            "`klguard {cmd}` wrote a plan"
        );
    }
}
