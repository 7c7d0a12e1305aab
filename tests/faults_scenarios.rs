//! Bad scenarios through `klguard plan` and `klguard run`: every
//! invalid field gives an error naming the field and the value, a non-zero exit, no
//! panic and no output file (not even a half-written one) in the output directory.

#[path = "common/faults.rs"]
mod faults;

use std::time::Duration;

use faults::*;

/// An edit of the paper scenario's text.
type Edit = Box<dyn Fn(&str) -> String>;

/// (what, edit, words the error must contain)
fn cases() -> Vec<(&'static str, Edit, Vec<&'static str>)> {
    let rep = |a: &'static str, b: &'static str| -> Edit {
        Box::new(move |t: &str| {
            assert!(t.contains(a), "scenario has no `{a}`");
            t.replacen(a, b, 1)
        })
    };
    vec![
        (
            "negative noise sigma",
            rep("sigma_km_s32 = 5e-6", "sigma_km_s32 = -5e-6"),
            vec!["noise.sigma_km_s32", "-0.000005"],
        ),
        (
            "negative initial sigma",
            rep(
                "initial_sigma_pos_km = 600.0",
                "initial_sigma_pos_km = -600.0",
            ),
            vec!["steering.initial_sigma_pos_km", "-600"],
        ),
        (
            "one node",
            rep("nodes = 150", "nodes = 1"),
            vec!["steering.nodes", "1", "at least 2"],
        ),
        (
            "zero nodes",
            rep("nodes = 150", "nodes = 0"),
            vec!["steering.nodes", "0"],
        ),
        (
            "r_min = 0",
            rep("keep_out_km = 100.0", "keep_out_km = 0.0"),
            vec!["chaser.keep_out_km", "0"],
        ),
        (
            "r_min < 0",
            rep("keep_out_km = 100.0", "keep_out_km = -100.0"),
            vec!["chaser.keep_out_km", "-100"],
        ),
        (
            "gamma = 0",
            rep("gammas = [1.5, 2.0, 5.0, 10.0]", "gammas = [1.5, 0.0]"),
            vec!["risk.gammas[1]", "0"],
        ),
        (
            "gamma < 0",
            rep("gammas = [1.5, 2.0, 5.0, 10.0]", "gammas = [-2.0]"),
            vec!["risk.gammas[0]", "-2"],
        ),
        (
            "no gamma",
            rep("gammas = [1.5, 2.0, 5.0, 10.0]", "gammas = []"),
            vec!["risk.gammas"],
        ),
        (
            "NaN mu",
            rep("mu = 0.012151", "mu = nan"),
            vec!["system.mu", "NaN"],
        ),
        (
            "tolerance 1",
            rep("tolerance = 0.01", "tolerance = 1.0"),
            vec!["risk.tolerance", "1"],
        ),
        (
            "unknown key",
            rep("nodes = 150", "nodes = 150\nwarp_factor = 9"),
            vec!["warp_factor", "unknown field"],
        ),
        ("unknown table", rep("[noise]", "[noize]"), vec!["noize"]),
        (
            "wrong type",
            rep("nodes = 150", "nodes = \"many\""),
            vec!["nodes", "many", "invalid type"],
        ),
        (
            "wrong type, array",
            rep("seed = 20261213", "seed = [1, 2]"),
            vec!["seed", "invalid type"],
        ),
        (
            "missing key",
            rep("keep_out_km = 100.0", ""),
            vec!["keep_out_km", "missing field"],
        ),
        (
            "zero particles",
            rep("particles = 4000", "particles = 0"),
            vec!["montecarlo.particles", "0"],
        ),
        (
            // Far below what the velocity random walk allows over one interval:
            // clarabel cannot solve it; the error must name the targets.
            "unreachable steering target",
            Box::new(|t: &str| {
                t.replacen(
                    "target_sigma_pos_km = 600.0",
                    "target_sigma_pos_km = 1e-3",
                    1,
                )
                .replacen(
                    "target_sigma_vel_km_s = 6e-3",
                    "target_sigma_vel_km_s = 1e-6",
                    1,
                )
            }),
            vec![
                "steering.target_sigma_pos_km",
                "0.001",
                "steering.target_sigma_vel_km_s",
                "0.000001",
            ],
        ),
    ]
}

fn check(
    what: &str,
    cmd: &str,
    code: Option<i32>,
    log: &str,
    words: &[&str],
    out: &std::path::Path,
) {
    assert!(
        matches!(code, Some(c) if c != 0),
        "{what}: `klguard {cmd}` exit {code:?}\n{log}"
    );
    assert_ne!(code, Some(101), "{what}: `klguard {cmd}` panicked\n{log}");
    assert_no_panic(log);
    for w in words {
        assert!(
            log.contains(w),
            "{what}: `klguard {cmd}`: `{w}` not in the error\n{log}"
        );
    }
    let left = files_in(out);
    assert!(
        left.is_empty(),
        "{what}: `klguard {cmd}` left {left:?} in the output directory"
    );
}

#[test]
fn every_bad_scenario_field_is_named_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let base = scenario_text();
    for (i, (what, edit, words)) in cases().into_iter().enumerate() {
        let path = dir.path().join(format!("bad{i}.toml"));
        std::fs::write(&path, edit(&base)).unwrap();
        let p = path.to_str().unwrap();
        for cmd in ["plan", "run"] {
            let out = dir.path().join(format!("out{i}-{cmd}"));
            let run = unique_run("badscn");
            let mut args = vec![cmd, "--scenario", p, "--out", out.to_str().unwrap()];
            if cmd == "run" {
                args.extend(["--run-id", &run, "--particles", "500", "--timeout", "20"]);
            }
            let mut g = Guard::new(Duration::from_secs(25));
            let l = g.spawn(cmd, LAUNCHER, &args);
            g.wait_all(Duration::from_secs(20));
            let log = g.p(l).log();
            check(what, cmd, g.p(l).code(), &log, &words, &out);
            if cmd == "run" && what.starts_with("unreachable") {
                // The three processes were started: the launcher names guidance as
                // the one that failed, its peers stopped at once.
                let last = log
                    .lines()
                    .rev()
                    .find(|l| l.contains("failed:"))
                    .unwrap_or("");
                assert!(last.contains("klguard-guidance (exit status 1)"), "{log}");
            }
        }
    }
}
