//! Effective settings, with the real binaries: `klguard run --particles 1000 --seed 7
//! --threads 1` records in plan.json and report.json the run token the launcher
//! printed and the particles, seed, substeps and threads the truth simulator says
//! it ran with (its own log line, an account independent of both files).

use std::time::Duration;

use serde_json::Value;

use crate::harness::Harness;
use crate::support::*;

/// The text after `prefix` in the first line of `log` that holds it, up to `end`.
fn after<'a>(log: &'a str, prefix: &str, end: char) -> &'a str {
    let at = log
        .find(prefix)
        .unwrap_or_else(|| panic!("no {prefix:?} in\n{log}"));
    let rest = &log[at + prefix.len()..];
    &rest[..rest.find(end).unwrap_or(rest.len())]
}

#[test]
fn plan_and_report_record_the_token_and_the_settings_truth_used() {
    let run = unique_run("settings");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let mut h = Harness::new(Duration::from_secs(120));
    let extra = ["--particles", "1000", "--seed", "7", "--threads", "1"];
    let l = launch(&mut h, None, &run, &out, &extra);
    h.wait_exit(l, Duration::from_secs(100));
    assert_eq!(h.code(l), Some(0), "{}", h.logs());
    let log = h.log(l);
    assert_no_panic(&log);
    let token = after(&log, &format!("run {run} (token "), ')');
    assert_eq!(token.len(), 16, "{token}");
    // The truth's own account: "Monte Carlo: P particles, seed S, N substeps, T threads".
    let mc = after(&log, "Monte Carlo: ", '\n');
    let word = |unit: &str| -> u64 {
        let words: Vec<&str> = mc.split([' ', ',']).filter(|w| !w.is_empty()).collect();
        let i = words.iter().position(|w| *w == unit).unwrap();
        match unit {
            "seed" => words[i + 1].parse().unwrap(),
            _ => words[i - 1].parse().unwrap(),
        }
    };
    assert_eq!(
        (word("particles"), word("seed"), word("threads")),
        (1000, 7, 1),
        "{mc}"
    );
    let substeps = word("substeps");

    let report = check_complete_report(&out, &run);
    let plan = read_json(&out.join("plan.json"));
    assert_eq!(report["run_token"], token);
    // The scenario stays as read: its own particles and seed, not the run's.
    let file = &report["scenario"]["montecarlo"];
    assert_ne!(file["particles"], 1000, "{file}");
    assert_eq!(file["substeps"], substeps, "no substeps override was given");
    for (name, v) in [("report.json", &report), ("plan.json", &plan)] {
        let s = &v["settings"];
        assert_eq!(s["run_token"], token, "{name}: {s}");
        assert_eq!(s["particles"], 1000, "{name}: {s}");
        assert_eq!(s["seed"], 7, "{name}: {s}");
        assert_eq!(s["substeps"], substeps, "{name}: {s}");
        assert_eq!(s["threads"], 1, "{name}: {s}");
        assert_eq!(s.get("threads_unknown"), None::<&Value>, "{name}: {s}");
    }
}
