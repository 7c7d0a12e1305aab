//! Isolation and access: a run after a SIGKILLed run, even one reusing the same run id,
//! starts cleanly and sees nothing of the dead run's stale shared memory; and a run's
//! shared memory and records are readable and writable by its user only, on a machine
//! where iceoryx2 never ran (a fresh iceoryx2 domain), the one file iceoryx2 shares by
//! design aside. (Two live runs side by side: the reproducibility test of
//! [`crate::pipeline`] and the clean/dirty pair of [`crate::messages`].)

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use klguard_ipc::services::Svc;

use crate::harness::{Domain, Harness};
use crate::support::*;

/// (alive, dead) iceoryx2 nodes whose name starts with `klguard/<run>/`, without
/// cleaning anything (Node::list only looks).
fn nodes_of(run: &str) -> (usize, usize) {
    klguard_ipc::init_iceoryx_logging();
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

#[test]
fn a_run_after_a_sigkilled_run_with_the_same_id_starts_clean() {
    let dir = tempfile::tempdir().unwrap();
    let run = unique_run("stale");
    let mut h = Harness::new(Duration::from_secs(60));
    // A run with 100 times the particles, killed (all three) mid-stream: its nodes,
    // services and history stay behind in /dev/shm and /tmp/iceoryx2.
    let (m, g, t) = start_three(&mut h, &run, &dir.path().join("dead"), "100000", &[]);
    wait_rows(&mut h, m, 3, Duration::from_secs(30));
    // All three at once, so that none survives to clean the others.
    h.kill_together(&[t, m, g]);
    h.wait_all(Duration::from_secs(5));
    // Up to 3 dead nodes stay behind; fewer when some other process on the machine
    // created an iceoryx2 node meanwhile (node creation cleans every dead node).
    let (alive, dead) = nodes_of(&run);
    assert_eq!(alive, 0);
    assert!(dead <= 3, "{dead} dead nodes");
    eprintln!("dead nodes left by the killed run: {dead}");

    // Same run id again, and a reference run of the same seed under a fresh id.
    let (again, fresh) = (dir.path().join("again"), dir.path().join("fresh"));
    let fresh_run = unique_run("fresh");
    let extra = ["--particles", "1000", "--threads", "1"];
    let a = launch(&mut h, None, &run, &again, &extra);
    h.wait_exit(a, Duration::from_secs(25));
    let f = launch(&mut h, None, &fresh_run, &fresh, &extra);
    h.wait_exit(f, Duration::from_secs(25));
    assert_eq!(h.code(a), Some(0), "{}", h.logs());
    assert_eq!(h.code(f), Some(0), "{}", h.logs());
    assert_no_panic(&h.logs());
    let ra = check_complete_report(&again, &run);
    let rf = check_complete_report(&fresh, &fresh_run);
    // Not one of the dead run's statistics (100000 particles) leaked into the new
    // run: it is exactly the fresh run of the same seed.
    assert_eq!(ra["nodes"], rf["nodes"]);
    // And the dead nodes were cleaned on the way.
    assert_eq!(nodes_of(&run), (0, 0));
}

/// iceoryx2's global management segment, `<prefix><hash>_node.<version>.global_mgmt`:
/// the node counter every process of every user increments to make node ids unique on
/// the machine, created world-writable (0666) by whoever makes the first node.
fn is_global_mgmt(domain: &Domain, file: &Path) -> bool {
    let name = file.file_name().unwrap().to_string_lossy();
    name.starts_with(domain.prefix()) && name.contains("_node.") && name.ends_with(".global_mgmt")
}

fn walk(d: &Path) -> Vec<PathBuf> {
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

fn mode(md: &std::fs::Metadata) -> u32 {
    md.permissions().mode() & 0o777
}

#[test]
fn a_runs_shared_memory_is_private_to_its_user() {
    // A fresh iceoryx2 world: no file of it exists yet (Domain::fresh checks), so
    // this run creates everything, the global management segment included.
    let domain = Domain::fresh();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = unique_run("access");
    // SAFETY: getuid(2) cannot fail and has no preconditions.
    let uid = unsafe { libc::getuid() };
    let mut h = Harness::new(Duration::from_secs(60));
    h.in_domain(&domain);
    // 20000 particles on one thread: a run of about a second, still live when its
    // first row is out.
    let extra = ["--particles", "20000", "--threads", "1"];
    let l = launch(&mut h, None, &run, &out, &extra);
    // While the run is live (every service made: plan, stats, end, snapshot,
    // verdict, events), every file of this world is the run's.
    wait_rows(&mut h, l, 1, Duration::from_secs(30));
    let shm = domain.shm_files();
    let mut shared = Vec::new();
    let mut kinds = std::collections::BTreeSet::new();
    for f in &shm {
        let md = std::fs::metadata(f).unwrap();
        assert_eq!(md.uid(), uid, "{} is not the run's user's", f.display());
        if is_global_mgmt(&domain, f) {
            shared.push(f.clone());
            continue;
        }
        assert_eq!(
            mode(&md) & 0o077,
            0,
            "{} has mode {:o}: group/other may access it",
            f.display(),
            mode(&md)
        );
        kinds.insert(f.extension().unwrap().to_string_lossy().into_owned());
    }
    // Data segments, dynamic service configs, connections, event management.
    for k in ["data", "dynamic", "connection", "event_mgmt"] {
        assert!(kinds.contains(k), "no .{k} segment among {shm:?}");
    }
    // The one file iceoryx2 shares by design: the node counter, created by this
    // run (the world was fresh), world-writable, 16 bytes (in iceoryx2 0.10: a
    // version word and the counter).
    assert_eq!(shared.len(), 1, "global management segments: {shared:?}");
    let md = std::fs::metadata(&shared[0]).unwrap();
    assert_eq!(mode(&md), 0o666, "{}", shared[0].display());
    assert_eq!(md.len(), 16, "{}", shared[0].display());
    // The node and service records under the world's root: files user-only, the
    // directories let the group list names (0750) and others nothing.
    let mut records = 0;
    for p in walk(&domain.root()).into_iter().chain([domain.root()]) {
        let md = std::fs::symlink_metadata(&p).unwrap();
        assert_eq!(md.uid(), uid, "{}", p.display());
        let (m, forbidden) = (mode(&md), if md.is_dir() { 0o027 } else { 0o077 });
        assert_eq!(m & forbidden, 0, "{} has mode {m:o}", p.display());
        records += usize::from(!md.is_dir());
    }
    assert!(
        records > 0,
        "no iceoryx2 records under {}",
        domain.root().display()
    );

    // The run ends normally and leaves nothing but the counter behind.
    let st = h.wait_exit(l, Duration::from_secs(40));
    assert!(st.success(), "{}", h.logs());
    check_complete_report(&out, &run);
    assert_eq!(domain.shm_files(), shared);
    let left: Vec<PathBuf> = walk(&domain.root())
        .into_iter()
        .filter(|p| !p.is_dir())
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}
