//! The online re-plan loop through the three processes: `klguard run` on
//! `scenarios/paper-replan.toml` (the KL-robust paper plan with a `[replan]` section,
//! margin 0.9). The monitor's verdict at the node where the robust bound passes 0.9
//! of the tolerance triggers a re-plan; guidance plans the rest robustly from what
//! the Monte Carlo measured there and publishes version 1 (and, the same way, 2);
//! truth resumes its particles with the new gains; the monitor evaluates the reopened
//! nodes against the new plan, its bound restarted from the measured relative
//! entropy. The report must show each version from its trigger node on, with the
//! reason there, and the verdict rules must hold on the re-planned nodes; the figures
//! must show the plan flown; a truth restarted after a re-plan must take the chain of
//! versions up and leave the report as it would have been.

use std::path::Path;
use std::time::Duration;

use klguard::steering::Plan;
use serde_json::Value;

use crate::harness::{Domain, Harness};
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
    // Every node's cloud reached the monitor, those of the resumed versions too: the
    // monitor takes clouds on every turn of its loop, so the superseded version's
    // clouds never fill its queue ahead of the resumed version's first one.
    assert!(!log.contains("particle cloud not delivered"), "{log}");
    // Each version's run had its Gaussian twin beside it (the resumed ones included).
    assert_eq!(
        log.matches("Gaussian twin of the first 4000 particles")
            .count(),
        firsts.len() + 1,
        "{log}"
    );
    for (k, n) in nodes.iter().enumerate() {
        let why = n["kld_nongaussian_error"].as_str().unwrap_or_default();
        assert!(!why.contains("no particle cloud"), "node {k}: {why}");
    }
    check_flown_plan(&out, &report, &firsts);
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

/// The plan flown, in figdata.json and in the figures: node by node the plan of the
/// version that owns the node, as guidance wrote it (plan.json for version 0,
/// plan-v<v>.json for the re-plans, whose plan-v<v>.bin holds the same plan); the
/// re-plans' first nodes listed and marked in Fig. 1, drawn by the monitor and again
/// by `klguard report DIR` (from figdata.json, and from the plan files without it).
fn check_flown_plan(out: &Path, report: &Value, firsts: &[usize]) {
    let nodes = report["nodes"].as_array().unwrap();
    let mut plans = vec![read_json(&out.join("plan.json"))];
    for (i, &first) in firsts.iter().enumerate() {
        let v = i + 1;
        let file = read_json(&out.join(format!("plan-v{v}.json")));
        assert_eq!(file["replan"]["version"], v as u64);
        assert_eq!(file["replan"]["first"], first as u64);
        assert_eq!(file["replan"]["reason"], nodes[first]["replan"]);
        assert_eq!(file["nodes"][0]["k"], first as u64);
        let json: Plan = serde_json::from_value(file.clone()).unwrap();
        let bin = std::fs::read(out.join(format!("plan-v{v}.bin"))).unwrap();
        assert_eq!(Plan::from_bincode(&bin).unwrap(), json, "plan-v{v}.bin");
        plans.push(file);
    }
    assert!(!out
        .join(format!("plan-v{}.json", firsts.len() + 1))
        .exists());
    // report.json's plan summary: every version flown, from the headers the monitor
    // took up, against the plan files guidance wrote (its reason the node's).
    let summary = report["plan"]["versions"]
        .as_array()
        .expect("plan.versions of a re-planned run");
    assert_eq!(summary.len(), plans.len());
    for (v, (s, p)) in summary.iter().zip(&plans).enumerate() {
        let first = if v == 0 { 0 } else { firsts[v - 1] };
        assert_eq!(s["version"], v as u64);
        assert_eq!(s["first"], first as u64, "version {v}");
        let why = if v == 0 {
            Value::Null
        } else {
            nodes[first]["replan"].clone()
        };
        assert_eq!(s["replan"], why, "version {v}");
        let r0 = if v == 0 {
            report["scenario"]["risk"]["r0"].clone()
        } else {
            p["replan"]["r0"].clone()
        };
        assert_eq!(s["r0"], r0, "version {v}");
        for key in [
            "status",
            "iterations",
            "objective",
            "relaxation_gap",
            "recursion_consistency",
        ] {
            assert_eq!(s["sdp"][key], p["sdp"][key], "version {v}: sdp.{key}");
        }
    }
    assert_eq!(summary[0]["sdp"], report["plan"]["sdp"]);
    let fig = read_json(&out.join("figdata.json"));
    let flown = fig["plan"]["nodes"].as_array().unwrap();
    assert_eq!(flown.len(), 150);
    for (k, node) in flown.iter().enumerate() {
        let v = nodes[k]["plan_version"].as_u64().unwrap() as usize;
        let own = plans[v]["nodes"].as_array().unwrap();
        let first = own[0]["k"].as_u64().unwrap() as usize;
        assert_eq!(node, &own[k - first], "node {k} is not version {v}'s");
        assert_eq!(node["k"], k as u64);
    }
    // The re-plans changed the plan where they took over (else this proves nothing).
    for (i, &first) in firsts.iter().enumerate() {
        let older = plans[i]["nodes"].as_array().unwrap();
        let base = older[0]["k"].as_u64().unwrap() as usize;
        assert_ne!(
            flown[first]["cov"],
            older[first - base]["cov"],
            "node {first}"
        );
    }
    let starts: Vec<(u64, u64)> = fig["versions"]
        .as_array()
        .map(|a| {
            a.iter()
                .map(|x| (x["version"].as_u64().unwrap(), x["first"].as_u64().unwrap()))
                .collect()
        })
        .unwrap_or_default();
    let want: Vec<(u64, u64)> = firsts
        .iter()
        .enumerate()
        .map(|(i, &f)| (i as u64 + 1, f as u64))
        .collect();
    assert_eq!(starts, want);
    // Fig. 1 and the time series (Figs. 2 to 4) mark each re-plan's first node.
    let stems = ["fig1_orbit", "fig2_kld", "fig3_risk", "fig4_lambda"];
    let svg = |stem: &str| std::fs::read_to_string(out.join(format!("figures/{stem}.svg")));
    // Fig. 1 names each re-plan; the time series name them in one legend entry.
    let nodes_list: Vec<String> = firsts.iter().map(|f| f.to_string()).collect();
    let series_label = match firsts {
        [f] => format!("re-plan v1 from node {f}"),
        _ => format!(
            "re-plans v1 to v{} from nodes {}",
            firsts.len(),
            nodes_list.join(", ")
        ),
    };
    let marked = |stem: &str| {
        let svg = svg(stem).unwrap();
        if stem != "fig1_orbit" {
            return svg.contains(&series_label);
        }
        firsts
            .iter()
            .enumerate()
            .all(|(i, f)| svg.contains(&format!("re-plan: version {} from node {f}", i + 1)))
    };
    for stem in stems {
        assert!(marked(stem), "the monitor's {stem} marks no re-plan");
    }
    let redraw = |why: &str| {
        for stem in stems {
            std::fs::remove_file(out.join(format!("figures/{stem}.svg"))).unwrap();
        }
        let mut h = Harness::new(Duration::from_secs(120));
        let r = h.spawn("report", LAUNCHER, &["report", out.to_str().unwrap()]);
        let st = h.wait_exit(r, Duration::from_secs(110));
        assert!(st.success(), "klguard report ({why}):\n{}", h.logs());
        for stem in stems {
            assert!(
                marked(stem),
                "klguard report's {stem} ({why}) marks no re-plan"
            );
        }
    };
    redraw("from figdata.json");
    std::fs::remove_file(out.join("figdata.json")).unwrap();
    redraw("from plan.json and plan-v<v>.json");
}

/// paper-replan.toml without the k-NN estimate: its re-plans do not depend on it
/// (the trigger is the robust bound), and a run's report is then a function of the
/// seed alone.
fn replan_scenario_without_knn() -> std::path::PathBuf {
    let text = std::fs::read_to_string(repo().join("scenarios/paper-replan.toml")).unwrap();
    scratch_scenario("replan-no-knn", &without_knn(&text))
}

/// A truth that joins after a re-plan (here, one restarted once guidance published
/// plan version 1) finds every version on the plan service, runs their schedule and
/// sends each node under the version that owns it: the run completes, and its report
/// is byte for byte that of a run whose truth lived throughout (timings, run id and
/// token aside).
#[test]
fn a_truth_restarted_after_a_replan_takes_up_the_chain_and_changes_nothing() {
    let sc = replan_scenario_without_knn();
    let limit = ["--timeout", "500"];
    let run_once = |restart: bool| -> (String, String) {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let run = unique_run(if restart { "rpjoin" } else { "rpref" });
        let mut h = Harness::new(Duration::from_secs(900));
        let mut margs = vec!["--restart-grace", "500"];
        margs.extend_from_slice(&limit);
        let m = monitor_on(&mut h, &sc, &run, &out, &margs);
        let g = guidance_on(&mut h, &sc, &run, &out, &["--linger", "500"]);
        let targs = ["--threads", "1", "--cloud-points", "0", "--timeout", "500"];
        let t = truth(&mut h, &run, &targs);
        if restart {
            h.wait_until("plan version 1", Duration::from_secs(600), |h| {
                h.log(g).contains("plan version 1 from node")
            });
            h.kill(t);
            // Restarted once it is gone, as a supervisor would: until then its claim
            // is a live holder's, and a second truth is refused.
            h.wait_exit(t, Duration::from_secs(10));
            let t2 = truth(&mut h, &run, &targs);
            h.wait_all(Duration::from_secs(850));
            // It took version 1 up before it simulated anything.
            let log = h.log(t2);
            let took = log.find("plan version 1 taken up: resuming from node");
            let first_node = log.find("nodes published");
            assert!(took.is_some() && took < first_node, "{log}");
        }
        h.wait_all(Duration::from_secs(850));
        let logs = h.logs();
        assert_eq!(h.code(m), Some(0), "{logs}");
        assert_eq!(h.code(g), Some(0), "{logs}");
        assert_no_panic(&logs);
        let text = std::fs::read_to_string(out.join("report.json")).unwrap();
        (text, logs)
    };
    let (reference, _) = run_once(false);
    let (joined, logs) = run_once(true);
    let r: Value = serde_json::from_str(&joined).unwrap();
    assert_eq!(r["summary"]["complete"], true, "{logs}");
    let versions: Vec<u64> = r["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["plan_version"].as_u64().unwrap())
        .collect();
    assert!(versions.contains(&1), "no re-plan: {versions:?}");
    assert_eq!(
        without_timings(&joined),
        without_timings(&reference),
        "{logs}"
    );
}

/// Every plan version crosses hosts through the relays, tested on one host: beside
/// a re-planned run (its own truth, unsharded: a sharded run keeps its first plan) a
/// home relay, and in a second iceoryx2 domain joined only through zenoh on
/// 127.0.0.1 a remote relay and a second truth simulator that follows the plan
/// service there. That truth, a consumer that checks each version, takes up every
/// version the run flew (report.json's `plan.versions`), in version order and from
/// the same first nodes, and refuses none; each relay names each version it carried.
#[test]
fn every_plan_version_crosses_to_a_second_domain_through_the_relays() {
    let relay = crate::shards::relay_exe();
    let sc = replan_scenario_without_knn();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("rprelay");
    let (home_domain, far_domain) = (Domain::fresh(), Domain::fresh());
    let endpoint = free_endpoint();
    let targs = ["--threads", "1", "--cloud-points", "0", "--timeout", "500"];
    let mut h = Harness::new(Duration::from_secs(900));
    h.in_domain(&home_domain);
    let home = h.spawn(
        "relay-home",
        &relay,
        &[
            "home",
            "--run-id",
            &run,
            "--listen",
            &endpoint,
            "--timeout",
            "600",
        ],
    );
    let m = monitor_on(&mut h, &sc, &run, &out, &["--timeout", "500"]);
    let g = guidance_on(&mut h, &sc, &run, &out, &["--linger", "500"]);
    let t = truth(&mut h, &run, &targs);
    h.in_domain(&far_domain);
    let remote = h.spawn(
        "relay-remote",
        &relay,
        &[
            "remote",
            "--run-id",
            &run,
            "--shard",
            "1/2",
            "--connect",
            &endpoint,
            "--timeout",
            "600",
        ],
    );
    let mut far_args = targs.to_vec();
    far_args.extend(["--particles", "200"]);
    let far = truth(&mut h, &run, &far_args);
    h.wait_all(Duration::from_secs(850));
    let logs = h.logs();
    for p in [m, g, t, home, remote, far] {
        assert_eq!(h.code(p), Some(0), "{}:\n{logs}", h.name(p));
    }
    assert_no_panic(&logs);
    let report = read_json(&out.join("report.json"));
    assert_eq!(report["summary"]["complete"], true, "{logs}");
    let versions = report["plan"]["versions"]
        .as_array()
        .unwrap_or_else(|| panic!("no re-plan:\n{logs}"));
    assert!(versions.len() >= 2, "{versions:?}");
    let far_log = h.log(far);
    assert!(!far_log.contains("refused"), "{far_log}");
    let mut at = 0;
    for v in &versions[1..] {
        let (version, first) = (v["version"].as_u64().unwrap(), v["first"].as_u64().unwrap());
        let took =
            format!("plan version {version} taken up: resuming from node {first} with its gains");
        let pos = far_log[at..]
            .find(&took)
            .unwrap_or_else(|| panic!("the far truth lacks `{took}` after byte {at}:\n{far_log}"));
        at += pos + took.len();
        let offered =
            format!("plan version {version} offered on klguard/{run}/plan (nodes {first}..150)");
        assert!(h.log(home).contains(&offered), "{}", h.log(home));
        let published = format!(
            "plan version {version} received over zenoh and published (nodes {first}..150)"
        );
        assert!(h.log(remote).contains(&published), "{}", h.log(remote));
    }
    let beyond = format!("plan version {} ", versions.len());
    assert!(!far_log.contains(&beyond), "{far_log}");
}
