//! Whole runs of the real binaries over iceoryx2: the paper scenario end to end
//! through the launcher (the science of its report included), and reproducibility:
//! the same seed gives byte-identical reports (timings aside) whatever the start order
//! of the three processes, the truth side's thread count, the path (by hand or the
//! launcher) and another run going on beside it.

use std::path::Path;
use std::time::Duration;

use klguard_ipc::Role;

use crate::harness::{Harness, P};
use crate::peer::Probe;
use crate::support::*;

/// The science in a complete report of the paper scenario.
fn check_paper_science(report: &serde_json::Value) {
    assert_eq!(report["plan"]["sdp"]["status"], "Solved");
    let gammas = report["gammas"].as_array().unwrap().len();
    let nodes = report["nodes"].as_array().unwrap();
    let particles = report["scenario"]["montecarlo"]["particles"]
        .as_u64()
        .unwrap() as f64;
    for n in nodes {
        // The surrogate's sampling floor is about (n + n(n+1)/2)/(2 N_MC).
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
    assert!(f(&report["summary"]["stage_seconds"]["montecarlo"]) > 0.0);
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
    let run = unique_run("e2e");
    // The k-NN estimates of a whole run take tens of seconds at a load of 15 on two
    // cores (about a second when idle): a generous limit.
    let mut h = Harness::new(Duration::from_secs(240));
    let l = launch(&mut h, Some(&paper_scenario()), &run, &out, &[]);
    let st = h.wait_exit(l, Duration::from_secs(230));
    let log = h.log(l);
    assert!(st.success(), "klguard run failed:\n{}", h.logs());
    // Logs of all three are relayed, each with its prefix, and the monitor's table.
    for p in ["klguard-guidance:", "klguard-truth:", "klguard-monitor:"] {
        assert!(
            log.lines().any(|l| l.starts_with(p)),
            "no line from {p}\n{log}"
        );
    }
    assert_eq!(verdict_rows(&log), (0..150).collect::<Vec<u64>>(), "{log}");
    let report = check_complete_report(&out, &run);
    check_paper_science(&report);
    crate::clouds::check_paper_nongaussian(&report);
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
    assert_eq!(
        snaps,
        vec![(0, 2000), (74, 2000), (127, 2000)],
        "{}",
        h.logs()
    );
    assert_eq!(fig["chaser"].as_array().unwrap().len(), 150);
    assert!(out.join("figures").read_dir().unwrap().count() > 0);
    // plan.bin holds the same plan as plan.json.
    let bin = std::fs::read(out.join("plan.bin")).unwrap();
    let plan = klguard::steering::Plan::from_bincode(&bin).unwrap();
    let json: klguard::steering::Plan =
        serde_json::from_str(&std::fs::read_to_string(out.join("plan.json")).unwrap()).unwrap();
    assert_eq!(plan, json);
    assert_no_panic(&log);
}

const SEED: &str = "7";
const PARTICLES: &str = "1000";

/// The three processes of `run` by hand, in `order` (0 guidance, 1 truth, 2 monitor):
/// each one only once the one before it has joined the run (its iceoryx2 node is
/// alive), truth on `threads` threads (flag and RAYON_NUM_THREADS).
fn start_in_order(h: &mut Harness, order: [usize; 3], run: &str, out: &Path, threads: &str) {
    let probe = Probe::new(run);
    let sc = scenario();
    let (sc, o) = (sc.to_str().unwrap(), out.to_str().unwrap());
    for which in order {
        let (role, p): (Role, P) = match which {
            0 => (
                Role::Guidance,
                h.spawn(
                    &format!("guidance {run}"),
                    GUIDANCE,
                    &[
                        "--scenario",
                        sc,
                        "--run-id",
                        run,
                        "--out",
                        o,
                        "--particles",
                        PARTICLES,
                        "--seed",
                        SEED,
                    ],
                ),
            ),
            1 => (
                Role::Truth,
                h.spawn_env(
                    &format!("truth {run}"),
                    TRUTH,
                    &["--run-id", run, "--threads", threads],
                    &[("RAYON_NUM_THREADS", threads)],
                ),
            ),
            _ => (
                Role::Monitor,
                h.spawn(
                    &format!("monitor {run}"),
                    MONITOR,
                    &["--run-id", run, "--scenario", sc, "--out", o],
                ),
            ),
        };
        let what = format!("{} to join run {run}", h.name(p));
        h.wait_until(&what, Duration::from_secs(10), |_| probe.alive(role));
    }
}

#[test]
fn same_seed_same_bytes_across_start_orders_and_thread_counts() {
    const ORDERS: [[usize; 3]; 6] = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let dir = tempfile::tempdir().unwrap();
    let mut h = Harness::new(Duration::from_secs(90));
    // (what, run id, output directory)
    let mut runs = Vec::new();
    // By hand, two runs at a time (six one after the other take too long on two
    // cores): truth on one thread in one run of each pair, on two in the other.
    for pair in ORDERS.chunks(2) {
        for (order, threads) in pair.iter().zip(["1", "2"]) {
            let name = format!("order {order:?}, {threads} thread(s)");
            let run = unique_run(&format!("o{}{}{}", order[0], order[1], order[2]));
            let out = dir.path().join(&run);
            start_in_order(&mut h, *order, &run, &out, threads);
            runs.push((name, run, out));
        }
        h.wait_all(Duration::from_secs(30));
    }
    // Through the launcher, beside a run of another seed: nothing of that run may reach
    // this one, and that run's report is genuinely different.
    let (run, other) = (unique_run("launch"), unique_run("seed8"));
    let (out, other_out) = (dir.path().join(&run), dir.path().join(&other));
    let common = ["--particles", PARTICLES, "--threads", "2"];
    launch(
        &mut h,
        None,
        &run,
        &out,
        &[&common[..], &["--seed", SEED]].concat(),
    );
    launch(
        &mut h,
        None,
        &other,
        &other_out,
        &[&common[..], &["--seed", "8"]].concat(),
    );
    h.wait_all(Duration::from_secs(30));
    runs.push(("the launcher beside another run".into(), run, out));

    for p in h.children() {
        assert_eq!(h.code(p), Some(0), "{} failed\n{}", h.name(p), h.logs());
    }
    assert_no_panic(&h.logs());
    let texts: Vec<(String, String)> = runs
        .iter()
        .map(|(name, run, out)| {
            check_complete_report(out, run);
            let t = std::fs::read_to_string(out.join("report.json")).unwrap();
            (name.clone(), t)
        })
        .collect();
    let (name0, t0) = &texts[0];
    let base = without_timings(t0);
    // The timings really were taken out.
    assert!(
        t0.contains("\"stage_seconds\"") && !base.contains("seconds\""),
        "timings left in"
    );
    assert!(base.lines().count() > 1000);
    for (name, t) in &texts[1..] {
        let other = without_timings(t);
        if other != base {
            let (i, (a, b)) = base
                .lines()
                .zip(other.lines())
                .enumerate()
                .find(|(_, (a, b))| a != b)
                .unwrap_or((0, ("(length)", "(length)")));
            panic!(
                "{name} differs from {name0} at line {}: `{a}` vs `{b}`",
                i + 1
            );
        }
    }
    // Another seed does change the bytes (the comparison can fail).
    check_complete_report(&other_out, &other);
    let t8 = std::fs::read_to_string(other_out.join("report.json")).unwrap();
    assert_ne!(without_timings(&t8), base);
}
