//! KL-robust planning through the three processes: `klguard run` on
//! `scenarios/paper-robust.toml` (the paper scenario with a `[robust]` section). The
//! monitor, which knows nothing of robust planning, must find the robust keep-out
//! bound at the design gamma at or below the tolerance at every constrained node, and
//! the Monte Carlo's empirical keep-out risk below that bound.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const LAUNCHER: &str = env!("CARGO_BIN_EXE_klguard");

fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Run the launcher, killing it (and failing) after `limit`; returns its stderr.
fn launch(args: &[&str], limit: Duration) -> String {
    let mut child = Command::new(LAUNCHER)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let log = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut stderr, &mut s).unwrap();
        s
    });
    let deadline = Instant::now() + limit;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("klguard {args:?} did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = log.join().unwrap();
    assert!(status.success(), "klguard {args:?} failed:\n{log}");
    log
}

#[test]
fn robust_plan_meets_its_tolerance_in_the_monitors_report() {
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/paper-robust.toml");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    let run_id = format!("t-robust-{}-{nanos}", std::process::id());
    // Generous: the robust plan takes a few seconds on an idle machine, several times
    // that on a loaded one.
    let log = launch(
        &[
            "run",
            "--scenario",
            scenario.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--run-id",
            &run_id,
        ],
        Duration::from_secs(300),
    );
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
