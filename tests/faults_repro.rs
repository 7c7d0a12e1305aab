//! Reproducibility: the same scenario and seed give a byte-identical
//! report.json, timings aside (the `stage_seconds` block and `solve_seconds`), whatever
//! the start order of the three processes and the thread count of the truth side.

#[path = "common/faults.rs"]
mod faults;

use std::time::Duration;

use faults::*;

#[test]
fn same_seed_same_bytes_across_start_orders_and_thread_counts() {
    let dir = tempfile::tempdir().unwrap();
    let s = scenario();
    let s = s.to_str().unwrap();
    // One run id for all (run one after the other), so that run_id matches too.
    let run = unique_run("repro");
    let mut texts = Vec::new();
    // Through the launcher: 1 and 2 threads (flag and RAYON_NUM_THREADS).
    for threads in ["1", "2"] {
        let out = dir.path().join(format!("launcher{threads}"));
        let mut g = Guard::new(Duration::from_secs(30));
        let l = g.spawn_env(
            "klguard run",
            LAUNCHER,
            &[
                "run",
                "--scenario",
                s,
                "--out",
                out.to_str().unwrap(),
                "--run-id",
                &run,
                "--particles",
                "1000",
                "--seed",
                "7",
                "--threads",
                threads,
            ],
            &[("RAYON_NUM_THREADS", threads)],
        );
        g.wait_all(Duration::from_secs(25));
        assert_eq!(g.p(l).code(), Some(0), "{}", g.logs());
        texts.push((
            format!("launcher, {threads} thread(s)"),
            std::fs::read_to_string(out.join("report.json")).unwrap(),
        ));
    }
    // The three by hand, in reverse order (truth, monitor, guidance), 2 threads.
    let out = dir.path().join("reverse");
    let o = out.to_str().unwrap();
    let mut g = Guard::new(Duration::from_secs(30));
    g.spawn_env(
        "truth",
        TRUTH,
        &["--run-id", &run, "--threads", "2"],
        &[("RAYON_NUM_THREADS", "2")],
    );
    std::thread::sleep(Duration::from_millis(200));
    g.spawn(
        "monitor",
        MONITOR,
        &["--run-id", &run, "--scenario", s, "--out", o],
    );
    std::thread::sleep(Duration::from_millis(200));
    g.spawn(
        "guidance",
        GUIDANCE,
        &[
            "--scenario",
            s,
            "--run-id",
            &run,
            "--out",
            o,
            "--particles",
            "1000",
            "--seed",
            "7",
        ],
    );
    g.wait_all(Duration::from_secs(25));
    for p in &g.procs {
        assert_eq!(p.code(), Some(0), "{}", g.logs());
    }
    texts.push((
        "reverse start order".into(),
        std::fs::read_to_string(out.join("report.json")).unwrap(),
    ));

    let (name0, t0) = &texts[0];
    let base = without_timings(t0);
    // The timings really were taken out, and nothing else: same line count minus them.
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
    // A different seed does change the bytes (the comparison can fail).
    drop(g); // its children are done; release the test lock before the next guard
    let out = dir.path().join("seed8");
    let mut g = Guard::new(Duration::from_secs(30));
    let l = g.spawn(
        "klguard run",
        LAUNCHER,
        &[
            "run",
            "--scenario",
            s,
            "--out",
            out.to_str().unwrap(),
            "--run-id",
            &run,
            "--particles",
            "1000",
            "--seed",
            "8",
        ],
    );
    g.wait_all(Duration::from_secs(25));
    assert_eq!(g.p(l).code(), Some(0), "{}", g.logs());
    assert_ne!(
        without_timings(&std::fs::read_to_string(out.join("report.json")).unwrap()),
        base
    );
}
