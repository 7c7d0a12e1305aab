//! Bad scenarios through `klguard plan` and `klguard run`: every invalid field gives an
//! error naming the field and the value, exit status 1, no panic and no output; a
//! scenario that only fails in guidance (the solver, the orbit correction) stops the
//! run's other processes at once and the launcher names guidance.

use std::time::Duration;

use crate::harness::Harness;
use crate::support::*;

/// An edit of the paper scenario's text.
type Edit = Box<dyn Fn(&str) -> String>;

/// Where a bad scenario is caught.
#[derive(PartialEq)]
enum Caught {
    /// Reading the scenario: nothing is started, no output directory made.
    Reading,
    /// Guidance, once the run's processes are up: its error is the launcher's first.
    Guidance,
}

/// (what, edit, words the error must contain, where it is caught)
fn cases() -> Vec<(&'static str, Edit, Vec<&'static str>, Caught)> {
    use Caught::*;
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
            vec!["noise.sigma_km_s32", "-5e-6"],
            Reading,
        ),
        (
            "negative initial sigma",
            rep(
                "initial_sigma_pos_km = 600.0",
                "initial_sigma_pos_km = -600.0",
            ),
            vec!["steering.initial_sigma_pos_km", "-600"],
            Reading,
        ),
        (
            "one node",
            rep("nodes = 150", "nodes = 1"),
            vec!["steering.nodes", "1", "must be from 2 to 100000"],
            Reading,
        ),
        (
            "zero nodes",
            rep("nodes = 150", "nodes = 0"),
            vec!["steering.nodes", "0"],
            Reading,
        ),
        (
            "r_min = 0",
            rep("keep_out_km = 100.0", "keep_out_km = 0.0"),
            vec!["chaser.keep_out_km", "0"],
            Reading,
        ),
        (
            "r_min < 0",
            rep("keep_out_km = 100.0", "keep_out_km = -100.0"),
            vec!["chaser.keep_out_km", "-100"],
            Reading,
        ),
        (
            "gamma = 0",
            rep("gammas = [1.5, 2.0, 5.0, 10.0]", "gammas = [1.5, 0.0]"),
            vec!["risk.gammas[1]", "0"],
            Reading,
        ),
        (
            "gamma < 0",
            rep("gammas = [1.5, 2.0, 5.0, 10.0]", "gammas = [-2.0]"),
            vec!["risk.gammas[0]", "-2"],
            Reading,
        ),
        (
            "no gamma",
            rep("gammas = [1.5, 2.0, 5.0, 10.0]", "gammas = []"),
            vec!["risk.gammas"],
            Reading,
        ),
        (
            "NaN mu",
            rep("mu = 0.012151", "mu = nan"),
            vec!["system.mu", "NaN"],
            Reading,
        ),
        (
            "tolerance 1",
            rep("tolerance = 0.01", "tolerance = 1.0"),
            vec!["risk.tolerance", "1"],
            Reading,
        ),
        (
            "unknown key",
            rep("nodes = 150", "nodes = 150\nwarp_factor = 9"),
            vec!["warp_factor", "unknown field"],
            Reading,
        ),
        (
            "unknown table",
            rep("[noise]", "[noize]"),
            vec!["noize"],
            Reading,
        ),
        (
            "wrong type",
            rep("nodes = 150", "nodes = \"many\""),
            vec!["nodes", "many", "invalid type"],
            Reading,
        ),
        (
            "wrong type, array",
            rep("seed = 20261213", "seed = [1, 2]"),
            vec!["seed", "invalid type"],
            Reading,
        ),
        (
            "missing key",
            rep("keep_out_km = 100.0", ""),
            vec!["keep_out_km", "missing field"],
            Reading,
        ),
        (
            "zero particles",
            rep("particles = 4000", "particles = 0"),
            vec!["montecarlo.particles", "0"],
            Reading,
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
                "1e-6",
            ],
            Guidance,
        ),
        (
            // A valid scenario whose orbit correction diverges (vy0 far off the DRO).
            "orbit correction diverges",
            rep(
                "initial_state = [0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0]",
                "initial_state = [0.77819, 0.0, 0.0, 0.0, 3.0, 0.0]",
            ),
            vec![
                "orbit correction xz_symmetric (free: vy0, period) did not converge",
                "last residual",
            ],
            Guidance,
        ),
    ]
}

#[test]
fn every_bad_scenario_field_is_named_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let base = paper_scenario_text();
    for (i, (what, edit, words, caught)) in cases().into_iter().enumerate() {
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
            let mut h = Harness::new(Duration::from_secs(25));
            let l = h.run(
                &format!("{what}: klguard {cmd}"),
                LAUNCHER,
                &args,
                Duration::from_secs(20),
            );
            let log = h.log(l);
            assert_eq!(
                h.code(l),
                Some(EXIT_FAILURE),
                "{what}: `klguard {cmd}`\n{log}"
            );
            assert_no_panic(&log);
            for w in &words {
                assert!(
                    log.contains(w),
                    "{what}: `klguard {cmd}`: `{w}` not in the error\n{log}"
                );
            }
            if cmd == "run" && caught == Caught::Guidance {
                // The launcher made the output directory and started the three: it
                // names guidance as the one that failed, and its peers stop at once
                // (GUIDANCE_FAILED if they were listening already, else the launcher
                // stops them), not after the 5 s grace left to a monitor.
                let last = log
                    .lines()
                    .rev()
                    .find(|l| l.contains("failed:"))
                    .unwrap_or("");
                assert!(last.contains("klguard-guidance (exit status 1)"), "{log}");
                let failed = h
                    .line_time(l, |l| l.starts_with("klguard-guidance: error"))
                    .unwrap_or_else(|| panic!("{what}: no error from guidance\n{log}"));
                let stopped = h.exited_at(l) - failed;
                assert!(
                    stopped < Duration::from_secs(3),
                    "{what}: the run stopped {stopped:?} after guidance failed\n{log}"
                );
                let left = files_in(&out);
                assert!(left.is_empty(), "{what}: `klguard run` left {left:?}");
            } else {
                assert!(
                    !out.exists(),
                    "{what}: `klguard {cmd}` made the output directory"
                );
            }
        }
    }
}
