//! Isolation and access: a run after a SIGKILLed run, even
//! one reusing the same run id, starts cleanly and sees nothing of the dead run's
//! stale shared memory; and a run's shared memory is readable and writable by its
//! user only. (Two live runs side by side: tests/pipeline.rs and the clean/dirty
//! pair of tests/faults_messages.rs.)

#[path = "common/faults.rs"]
mod faults;

use std::collections::BTreeSet;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::time::Duration;

use faults::*;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use klguard_ipc::services::Svc;
use klguard_ipc::{Endpoint, Role, RunId};

/// (alive, dead) iceoryx2 nodes whose name starts with `klguard/<run>/`, without
/// cleaning anything (Node::list only looks).
fn nodes_of(run: &str) -> (usize, usize) {
    let prefix = format!("klguard/{run}/");
    let (mut alive, mut dead) = (0, 0);
    Node::<Svc>::list(Config::global_config(), |s| {
        let ours = |v: &dyn NodeView| {
            v.details()
                .as_ref()
                .is_some_and(|d| d.name().as_str().starts_with(&prefix))
        };
        match s {
            NodeState::Alive(v) if ours(&v) => alive += 1,
            NodeState::Dead(v) if ours(&v) => dead += 1,
            _ => {}
        }
        CallbackProgression::Continue
    })
    .unwrap();
    (alive, dead)
}

fn launch(g: &mut Guard, run: &str, out: &std::path::Path) -> usize {
    g.spawn(
        run,
        LAUNCHER,
        &[
            "run",
            "--scenario",
            scenario().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--run-id",
            run,
            "--particles",
            "1000",
            "--threads",
            "1",
        ],
    )
}

#[test]
fn a_run_after_a_sigkilled_run_with_the_same_id_starts_clean() {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("stale");
    let s = scenario();
    let s = s.to_str().unwrap();
    let dead_out = dir.path().join("dead");
    let d = dead_out.to_str().unwrap();
    {
        // A run with 100 times the particles, killed (all three) mid-stream: its
        // nodes, services and history stay behind in /dev/shm and /tmp/iceoryx2.
        let rid = RunId::new(&run).unwrap();
        let ep = Endpoint::new(&rid, Role::Launcher).unwrap();
        let sub = ep.stats_subscriber().unwrap();
        let mut g = Guard::new(Duration::from_secs(40));
        let m = g.spawn(
            "monitor",
            MONITOR,
            &["--run-id", &run, "--scenario", s, "--out", d],
        );
        let gd = g.spawn(
            "guidance",
            GUIDANCE,
            &[
                "--scenario",
                s,
                "--run-id",
                &run,
                "--out",
                d,
                "--particles",
                "100000",
            ],
        );
        let t = g.spawn("truth", TRUTH, &["--run-id", &run, "--threads", "1"]);
        let mut seen = 0;
        g.wait_until("3 nodes of statistics", Duration::from_secs(30), |_| {
            while let Some(_s) = sub.receive().unwrap() {
                seen += 1;
            }
            seen >= 3
        });
        // One kill(1) for all three, so that none survives to clean the others.
        let pids: Vec<String> = [t, m, gd]
            .iter()
            .map(|&i| g.p(i).pid().to_string())
            .collect();
        let st = std::process::Command::new("kill")
            .arg("-9")
            .args(&pids)
            .status()
            .unwrap();
        assert!(st.success());
        g.wait_all(Duration::from_secs(5));
    }
    // Up to 3 dead nodes stay behind; fewer when some other process on the machine
    // created an iceoryx2 node meanwhile (node creation cleans every dead node).
    let (alive, dead) = nodes_of(&run);
    assert_eq!(alive, 0);
    assert!(dead <= 3, "{dead} dead nodes");
    eprintln!("dead nodes left by the killed run: {dead}");

    // Same run id again, and a reference run of the same seed under a fresh id.
    let again = dir.path().join("again");
    let fresh = dir.path().join("fresh");
    let fresh_run = unique_run("fresh");
    let mut g = Guard::new(Duration::from_secs(30));
    let a = launch(&mut g, &run, &again);
    g.wait_all(Duration::from_secs(25));
    assert_eq!(g.p(a).code(), Some(0), "{}", g.logs());
    let f = launch(&mut g, &fresh_run, &fresh);
    g.wait_all(Duration::from_secs(25));
    assert_eq!(g.p(f).code(), Some(0), "{}", g.logs());
    assert_no_panic(&g.logs());
    let ra = read_json(&again.join("report.json"));
    let rf = read_json(&fresh.join("report.json"));
    assert_eq!(ra["summary"]["complete"], true);
    assert_eq!(
        ra["summary"]["rejected"].as_array().unwrap().len(),
        0,
        "{}",
        ra["summary"]
    );
    // Not one of the dead run's statistics (100000 particles) leaked into the new
    // run: it is exactly the fresh run of the same seed.
    assert_eq!(ra["nodes"], rf["nodes"]);
    // And the dead nodes were cleaned on the way.
    assert_eq!(nodes_of(&run), (0, 0));
}

fn iox2_shm() -> BTreeSet<String> {
    files_in(std::path::Path::new("/dev/shm"))
        .into_iter()
        .filter(|n| n.starts_with("iox2_"))
        .collect()
}

#[test]
fn a_runs_shared_memory_is_private_to_its_user() {
    let before = iox2_shm();
    let run = RunId::new(&unique_run("access")).unwrap();
    let uid = unsafe_free_uid();
    // Every kind of port a run creates: plan (slice + header), a stream, events.
    let g = Endpoint::new(&run, Role::Guidance).unwrap();
    let _plan = g.plan_publisher(150).unwrap();
    let t = Endpoint::new(&run, Role::Truth).unwrap();
    let _stats = t.stats_publisher().unwrap();
    let _end = t.end_publisher().unwrap();
    let _snap = t.snapshot_publisher(64).unwrap();
    let m = Endpoint::new(&run, Role::Monitor).unwrap();
    let _ss = m.stats_subscriber().unwrap();
    let _vp = m.verdict_publisher().unwrap();
    let _ev = m.events().unwrap();
    let new: Vec<String> = iox2_shm().difference(&before).cloned().collect();
    // Data segments, dynamic configs and connections of this run at least.
    assert!(new.len() >= 8, "only {new:?} appeared in /dev/shm");
    for n in &new {
        let p = std::path::Path::new("/dev/shm").join(n);
        let Ok(md) = std::fs::metadata(&p) else {
            continue;
        }; // another test's, gone
        if md.uid() != uid {
            continue;
        }
        let mode = md.permissions().mode() & 0o777;
        assert_eq!(
            mode & 0o077,
            0,
            "{} has mode {mode:o}: group/other may access it",
            p.display()
        );
    }
    // The node records under the iceoryx2 root: files user-only; the directories let
    // group/other list names but not read a file.
    let root = std::path::Path::new("/tmp/iceoryx2");
    let mut checked = 0;
    for dir in ["nodes", "services"] {
        for e in walk(&root.join(dir)) {
            let Ok(md) = std::fs::symlink_metadata(&e) else {
                continue;
            };
            if md.uid() != uid || md.is_dir() {
                continue;
            }
            let mode = md.permissions().mode() & 0o777;
            assert_eq!(mode & 0o077, 0, "{} has mode {mode:o}", e.display());
            checked += 1;
        }
    }
    assert!(
        checked > 0,
        "no iceoryx2 records found under {}",
        root.display()
    );
}

/// The uid of this process, read from /proc (no libc binding needed).
fn unsafe_free_uid() -> u32 {
    std::fs::metadata("/proc/self").unwrap().uid()
}

fn walk(d: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(d) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            }
            out.push(p);
        }
    }
    out
}
