//! The load a machine holds: eight `klguard run` of different run ids at once, each
//! report equal (timings, run id and token aside) to the same run alone. Two seeds,
//! alternating, so that a run fed another run's data would show: the two runs alone
//! differ.

use std::time::{Duration, Instant};

use crate::harness::Harness;
use crate::support::*;

/// Concurrent runs.
const RUNS: usize = 8;
/// Small runs (the paper scenario's 150 nodes, 1000 particles on one thread each):
/// cheap in CI, long enough that the eight overlap.
const SMALL: [&str; 4] = ["--particles", "1000", "--threads", "1"];
const SEEDS: [&str; 2] = ["11", "12"];

#[test]
fn eight_concurrent_runs_each_equal_the_same_run_alone() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = Harness::new(Duration::from_secs(600));
    let args =
        |seed: &'static str| -> Vec<&'static str> { [&SMALL[..], &["--seed", seed]].concat() };
    let mut alone = Vec::new();
    for seed in SEEDS {
        let run = unique_run(&format!("alone{seed}"));
        let out = dir.path().join(&run);
        let l = launch(&mut h, None, &run, &out, &args(seed));
        let st = h.wait_exit(l, Duration::from_secs(120));
        assert_eq!(st.code(), Some(0), "{}", h.log(l));
        check_complete_report(&out, &run);
        alone.push(without_timings(
            &std::fs::read_to_string(out.join("report.json")).unwrap(),
        ));
    }
    assert_ne!(alone[0], alone[1], "the two seeds give the same report");

    let started = Instant::now();
    let runs: Vec<(String, std::path::PathBuf, usize)> = (0..RUNS)
        .map(|i| {
            let run = unique_run(&format!("load{i}"));
            let out = dir.path().join(&run);
            launch(&mut h, None, &run, &out, &args(SEEDS[i % 2]));
            (run, out, i % 2)
        })
        .collect();
    h.wait_all(Duration::from_secs(400));
    let wall = started.elapsed();
    for p in h.children() {
        assert_eq!(h.code(p), Some(0), "{} failed\n{}", h.name(p), h.logs());
    }
    assert_no_panic(&h.logs());
    for (run, out, seed) in &runs {
        check_complete_report(out, run);
        let text = std::fs::read_to_string(out.join("report.json")).unwrap();
        assert!(
            without_timings(&text) == alone[*seed],
            "run {run} (seed {}) differs from the same run alone",
            SEEDS[*seed]
        );
        assert_eq!(run_leftovers(run), Vec::<String>::new());
    }
    eprintln!(
        "{RUNS} concurrent runs: all complete and equal to the runs alone in {:.1} s wall",
        wall.as_secs_f64()
    );
}
