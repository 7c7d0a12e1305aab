//! Bad messages from an external simulator. The test itself is the
//! simulator: it joins a run of the real klguard-guidance and klguard-monitor through
//! the `klguard_ipc` contract crate (the contract's services and QoS) and publishes
//! NodeStats, some of them broken. Each broken one must be rejected with a diagnostic
//! naming the field and the node, counted in report.json's `summary.rejected`, leave
//! every other node's result unchanged (compared with a clean run fed the same good
//! messages) and not stop the monitor.

use std::time::Duration;

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use klguard_ipc::messages::NodeStats;
use klguard_ipc::services::{qos, Svc};
use klguard_ipc::{Endpoint, Event, Role, RunId};
use serde_json::Value;

use crate::harness::{serial, Harness, Serial};
use crate::peer::{receive_plan, stats_like_plan};
use crate::support::*;

const PARTICLES: u64 = 1000;
const P1: u64 = 0x1111;
const P2: u64 = 0x2222;

/// One broken message: node, expected field (prefix), how to break it.
struct Bad {
    k: u64,
    field: &'static str,
    what: &'static str,
    make: fn(NodeStats, &RunId) -> NodeStats,
}

fn bad_cases() -> Vec<Bad> {
    vec![
        Bad {
            k: 10,
            field: "mean[2]",
            what: "NaN mean",
            make: |mut s, _| {
                s.mean[2] = f64::NAN;
                s
            },
        },
        Bad {
            k: 11,
            field: "cov[7]",
            what: "infinite variance",
            make: |mut s, _| {
                s.cov[7] = f64::INFINITY;
                s
            },
        },
        Bad {
            k: 12,
            field: "cov[0][1]",
            what: "non-symmetric covariance",
            make: |mut s, _| {
                s.cov[1] += 1e-3 * (s.cov[0] * s.cov[7]).sqrt();
                s
            },
        },
        Bad {
            k: 13,
            field: "cov",
            what: "symmetric, not positive definite",
            make: |mut s, _| {
                // Correlation 2 between x and y: symmetric, indefinite.
                let c = 2.0 * (s.cov[0] * s.cov[7]).sqrt();
                s.cov[1] = c;
                s.cov[6] = c;
                s
            },
        },
        Bad {
            k: 14,
            field: "count",
            what: "count 0",
            make: |mut s, _| {
                s.count = 0;
                s
            },
        },
        Bad {
            k: 15,
            field: "count",
            what: "count > announced",
            make: |mut s, _| {
                s.count = s.particles + 1;
                s
            },
        },
        Bad {
            k: 16,
            field: "violations_ball",
            what: "violations > count",
            make: |mut s, _| {
                s.violations_ball = s.count + 1;
                s
            },
        },
        Bad {
            k: 150,
            field: "k",
            what: "node index out of range",
            make: |mut s, _| {
                s.k = 150;
                s
            },
        },
        Bad {
            k: 17,
            field: "run_id",
            what: "another run's id",
            make: |mut s, other| {
                s.run_id = other.to_bytes();
                s
            },
        },
        Bad {
            k: 23,
            field: "run_token",
            what: "another launch's token (same run id)",
            make: |mut s, _| {
                s.run_token ^= 0x5a5a;
                s
            },
        },
        Bad {
            k: 24,
            field: "plan_version",
            what: "statistics of another plan version",
            make: |mut s, _| {
                s.plan_version += 1;
                s
            },
        },
        Bad {
            k: 18,
            field: "mean[0]",
            what: "-inf mean",
            make: |mut s, _| {
                s.mean[0] = f64::NEG_INFINITY;
                s
            },
        },
    ]
}

struct Outcome {
    report: Value,
    monitor_log: String,
    monitor_code: Option<i32>,
    guidance_code: Option<i32>,
}

/// Start guidance and monitor of `run`, be its truth simulator, send the stream
/// (broken messages interleaved when `dirty`), wait for both to exit.
fn drive(serial: &Serial, run: &str, other_run: &RunId, dirty: bool) -> Outcome {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let s = scenario();
    let s = s.to_str().unwrap();
    let mut g = Harness::under(serial, Duration::from_secs(30));
    let m = g.spawn(
        "monitor",
        MONITOR,
        &["--run-id", run, "--scenario", s, "--out", out],
    );
    let gd = g.spawn(
        "guidance",
        GUIDANCE,
        &[
            "--scenario",
            s,
            "--run-id",
            run,
            "--out",
            out,
            "--particles",
            &PARTICLES.to_string(),
        ],
    );
    let rid = RunId::new(run).unwrap();
    // Named as a foreign truth simulator of this run (README section 2).
    let ep = Endpoint::new(&rid, Role::Truth).unwrap();
    let events = ep.events().unwrap();
    let plan = receive_plan(&ep, &events, Duration::from_secs(20));
    assert_eq!(plan.header.particles, PARTICLES);
    assert_eq!(plan.nodes.len(), 150);
    let stats = ep.stats_publisher().unwrap();
    let service = ep.stats_service().unwrap();
    g.wait_until(
        "the monitor's stats subscriber",
        Duration::from_secs(10),
        |_| service.dynamic_config().number_of_subscribers() >= 1,
    );
    let good = |p: u64, k: usize| stats_like_plan(&rid, p, PARTICLES, &plan.nodes[k]);
    let send = |m: NodeStats| {
        stats.send_copy(m).unwrap();
        events.notify(Event::Stats).unwrap();
    };
    for k in 0..150usize {
        if dirty {
            for b in bad_cases()
                .iter()
                .filter(|b| b.k as usize == k || (b.k == 150 && k == 20))
            {
                send((b.make)(good(P1, k), other_run));
            }
            if k == 20 {
                // Out of order: 21 before 20 from the same producer; 20 then comes
                // from a second producer (as a restart would).
                continue;
            }
            if k == 21 {
                send(good(P1, 21));
                send(good(P1, 20));
                continue;
            }
            if k == 5 {
                // Duplicate: node 3 again (different numbers) after node 4.
                let mut d = good(P1, 3);
                d.mean[0] += 1e-3;
                send(d);
            }
        }
        send(good(P1, k));
    }
    if dirty {
        send(good(P2, 20));
    }
    stats.update_connections().unwrap();
    events.notify(Event::Stats).unwrap();
    g.wait_all(Duration::from_secs(20));
    let report = read_json(&dir.path().join("report.json"));
    Outcome {
        report,
        monitor_log: g.log(m),
        monitor_code: g.code(m),
        guidance_code: g.code(gd),
    }
}

#[test]
fn broken_stats_are_rejected_named_counted_and_harmless() {
    let clean_run = unique_run("msgclean");
    let dirty_run = unique_run("msgdirty");
    let (clean_id, dirty_id) = (
        RunId::new(&clean_run).unwrap(),
        RunId::new(&dirty_run).unwrap(),
    );
    // Both runs at once: the dirty run's wrong-run-id message carries the clean run's
    // id, and the clean run must not see anything of it either.
    let serial = serial();
    let (clean, dirty) = std::thread::scope(|s| {
        let c = s.spawn(|| drive(&serial, &clean_run, &dirty_id, false));
        let d = s.spawn(|| drive(&serial, &dirty_run, &clean_id, true));
        (c.join().unwrap(), d.join().unwrap())
    });
    for o in [&clean, &dirty] {
        assert_eq!(o.monitor_code, Some(0), "{}", o.monitor_log);
        assert_eq!(o.guidance_code, Some(0));
        assert_eq!(o.report["summary"]["complete"], true);
        assert_eq!(node_ks(&o.report), (0..150).collect::<Vec<u64>>());
        assert_no_panic(&o.monitor_log);
    }
    assert_eq!(
        clean.report["summary"]["rejected"]
            .as_array()
            .unwrap()
            .len(),
        0
    );

    let rejected = dirty.report["summary"]["rejected"]
        .as_array()
        .unwrap()
        .clone();
    let mut expected: Vec<(u64, String)> = bad_cases()
        .iter()
        .map(|b| (b.k, b.field.to_string()))
        .collect();
    expected.push((3, "k".into())); // duplicate
    expected.push((20, "k".into())); // out of order
    assert_eq!(rejected.len(), expected.len(), "rejected: {rejected:#?}");
    for b in bad_cases() {
        assert!(
            rejected.iter().any(|r| r["k"].as_u64() == Some(b.k)),
            "{} (node {}) was not rejected",
            b.what,
            b.k
        );
    }
    for (k, field) in &expected {
        let hit = rejected
            .iter()
            .find(|r| r["k"].as_u64() == Some(*k) && r["field"] == field.as_str());
        assert!(
            hit.is_some(),
            "no rejection of node {k} field {field}: {rejected:#?}"
        );
        // The monitor's log line names both.
        let line = format!("node {k}: field `{field}`");
        assert!(
            dirty.monitor_log.contains(&line),
            "no `{line}` in\n{}",
            dirty.monitor_log
        );
    }
    let reason = |k: u64| {
        rejected
            .iter()
            .find(|r| r["k"].as_u64() == Some(k))
            .map(|r| r["reason"].as_str().unwrap().to_string())
            .unwrap()
    };
    assert!(reason(3).starts_with("duplicate"), "{}", reason(3));
    assert!(reason(20).starts_with("out of order"), "{}", reason(20));
    assert!(reason(12).contains("not symmetric"), "{}", reason(12));
    assert!(reason(13).contains("positive definite"), "{}", reason(13));
    assert!(reason(17).contains(&clean_run), "{}", reason(17));
    // Every node's verdict is the one the same good message gives in the clean run.
    assert_eq!(dirty.report["nodes"], clean.report["nodes"]);
    assert_eq!(
        dirty.report["summary"]["flag_counts"],
        clean.report["summary"]["flag_counts"]
    );
}

/// The same struct under another layout version (a peer built for the old one).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("klguard::NodeStats::v1")]
#[repr(C)]
struct NodeStatsV1(NodeStats);

/// Same layout, same name as the contract's: the control case (must open).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("klguard::NodeStats::v2")]
#[repr(C)]
struct NodeStatsV2Mirror(NodeStats);

fn open_stats_as<T: core::fmt::Debug + ZeroCopySend>(
    ep: &Endpoint,
    run: &RunId,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, ()>, String> {
    let name = ServiceName::new(&format!("klguard/{run}/stats")).unwrap();
    ep.node()
        .service_builder(&name)
        .publish_subscribe::<T>()
        .history_size(qos::STREAM_DEPTH)
        .subscriber_max_buffer_size(qos::STREAM_DEPTH)
        .enable_safe_overflow(false)
        .max_publishers(qos::MAX_PUBLISHERS)
        .max_subscribers(qos::MAX_SUBSCRIBERS)
        .max_nodes(qos::MAX_NODES)
        .open()
        .map_err(|e| format!("{e:?}"))
}

#[test]
fn a_wrong_layout_version_cannot_even_open_the_service() {
    let run = RunId::new(&unique_run("layout")).unwrap();
    let monitor = Endpoint::new(&run, Role::Monitor).unwrap();
    let _sub = monitor.stats_subscriber().unwrap();
    let sim = Endpoint::new(&run, Role::Truth).unwrap();
    // Same size, same alignment, another version string: refused by iceoryx2.
    assert_eq!(
        std::mem::size_of::<NodeStatsV1>(),
        std::mem::size_of::<NodeStats>()
    );
    let e = open_stats_as::<NodeStatsV1>(&sim, &run).unwrap_err();
    assert!(e.contains("IncompatibleTypes"), "{e}");
    // The control: the contract's name with the same layout opens.
    assert!(open_stats_as::<NodeStatsV2Mirror>(&sim, &run).is_ok());
}
