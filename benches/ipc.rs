//! IPC figures of the klguard contract over iceoryx2 shared memory: one-way latency of
//! a `NodeStats` message (half a ping-pong round trip) and messages per second, between
//! two threads that each own an iceoryx2 node and ports, exactly as two processes would
//! (the transport is the same inter-process shared memory; only the scheduler differs).
//!
//! - `latency/event`: the receiver blocks on the run's event listener, as the klguard
//!   processes do (send + notify, wake, receive): the figure the pipeline sees.
//! - `latency/poll`: the receiver polls `receive()` (yielding the CPU between polls); the transport's floor when cores are free.
//! - `throughput/burst`: 1000 messages back to back, the receiver polls, one ack.
//! - `throughput/notified`: the same with a notification per message (what truth does).
//!
//! - `pipeline/paper_4000`: the whole paper scenario through `klguard run` (three
//!   processes: plan, Monte Carlo of 4000 particles, monitor with the k-NN estimate
//!   of every node, report), wall time; `pipeline/paper_16384` the same with 16384.
//!
//! Run briefly: `cargo bench --bench ipc -- --warm-up-time 1 --measurement-time 3`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use klguard_ipc::Event;
use klguard_ipc::{Endpoint, NodeStats, Role, RunId};

const BURST: u64 = 1000;

fn run_id(tag: &str) -> RunId {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    RunId::new(&format!("bench-{tag}-{}-{nanos}", std::process::id())).unwrap()
}

#[derive(Clone, Copy, PartialEq)]
enum Mode {
    /// Echo every message; wait on the event listener.
    EchoEvent,
    /// Echo every message; poll.
    EchoSpin,
    /// Count BURST messages (polling, notifications ignored), then ack once.
    Burst,
}

/// The far side: receives on `ping`'s stats, answers on `pong`'s stats.
fn far_side(
    ping: RunId,
    pong: RunId,
    mode: Mode,
    stop: Arc<AtomicBool>,
    ready: std::sync::mpsc::Sender<()>,
) {
    let ep_in = Endpoint::new(&ping, Role::Monitor).unwrap();
    let ep_out = Endpoint::new(&pong, Role::Truth).unwrap();
    let sub = ep_in.stats_subscriber().unwrap();
    let ev_in = ep_in.events().unwrap();
    let publ = ep_out.stats_publisher().unwrap();
    let ev_out = ep_out.events().unwrap();
    ready.send(()).unwrap();
    let mut counted = 0u64;
    while !stop.load(Ordering::Relaxed) {
        if mode == Mode::EchoEvent {
            ev_in.wait(Duration::from_millis(50)).unwrap();
        }
        while let Some(s) = sub.receive().unwrap() {
            let m = *s.payload();
            drop(s);
            match mode {
                Mode::EchoEvent => {
                    publ.send_copy(m).unwrap();
                    ev_out.notify(Event::Stats).unwrap();
                }
                Mode::EchoSpin => {
                    publ.send_copy(m).unwrap();
                }
                Mode::Burst => {
                    counted += 1;
                    if counted == BURST {
                        counted = 0;
                        publ.send_copy(m).unwrap();
                    }
                }
            }
        }
        if mode != Mode::EchoEvent {
            std::thread::yield_now();
        }
    }
}

struct Pair {
    publ: klguard_ipc::services::StatsPublisher,
    ev_out: klguard_ipc::Events,
    sub: klguard_ipc::services::StatsSubscriber,
    ev_in: klguard_ipc::Events,
    stop: Arc<AtomicBool>,
    far: Option<std::thread::JoinHandle<()>>,
    // Keep the endpoints (nodes) alive as long as the ports.
    _eps: (Endpoint, Endpoint),
}

impl Pair {
    fn new(tag: &str, mode: Mode) -> Pair {
        let (ping, pong) = (
            run_id(&format!("{tag}-ping")),
            run_id(&format!("{tag}-pong")),
        );
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::channel();
        let far = {
            let (ping, pong, stop) = (ping.clone(), pong.clone(), stop.clone());
            std::thread::spawn(move || far_side(ping, pong, mode, stop, tx))
        };
        rx.recv().unwrap();
        let ep_out = Endpoint::new(&ping, Role::Truth).unwrap();
        let ep_in = Endpoint::new(&pong, Role::Monitor).unwrap();
        let publ = ep_out.stats_publisher().unwrap();
        let ev_out = ep_out.events().unwrap();
        let sub = ep_in.stats_subscriber().unwrap();
        let ev_in = ep_in.events().unwrap();
        Pair {
            publ,
            ev_out,
            sub,
            ev_in,
            stop,
            far: Some(far),
            _eps: (ep_out, ep_in),
        }
    }

    fn receive_one(&self, block: bool) -> NodeStats {
        loop {
            if let Some(s) = self.sub.receive().unwrap() {
                return *s.payload();
            }
            if block {
                self.ev_in.wait(Duration::from_millis(100)).unwrap();
            } else {
                std::thread::yield_now();
            }
        }
    }
}

impl Drop for Pair {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.far.take() {
            h.join().unwrap();
        }
    }
}

fn message(k: u64) -> NodeStats {
    let mut m = NodeStats::zeroed();
    m.k = k;
    m.count = 4000;
    m.particles = 4000;
    for i in 0..6 {
        m.cov[7 * i] = 1e-6;
    }
    m
}

fn latency(c: &mut Criterion) {
    let mut g = c.benchmark_group("latency");
    for (name, mode, block) in [
        ("event", Mode::EchoEvent, true),
        ("poll", Mode::EchoSpin, false),
    ] {
        let pair = Pair::new(name, mode);
        let mut k = 0u64;
        g.bench_function(name, |b| {
            b.iter_custom(|iters| {
                let t0 = Instant::now();
                for _ in 0..iters {
                    k += 1;
                    pair.publ.send_copy(message(k)).unwrap();
                    if block {
                        pair.ev_out.notify(Event::Stats).unwrap();
                    }
                    let back = pair.receive_one(block);
                    assert_eq!(back.k, k);
                }
                // One way = half the round trip.
                t0.elapsed() / 2
            })
        });
    }
    g.finish();
}

fn throughput(c: &mut Criterion) {
    let mut g = c.benchmark_group("throughput");
    g.throughput(Throughput::Elements(BURST));
    for (name, notify) in [("burst", false), ("notified", true)] {
        let pair = Pair::new(name, Mode::Burst);
        g.bench_function(name, |b| {
            b.iter(|| {
                for k in 0..BURST {
                    pair.publ.send_copy(message(k)).unwrap();
                    if notify {
                        pair.ev_out.notify(Event::Stats).unwrap();
                    }
                }
                let ack = pair.receive_one(false);
                assert_eq!(ack.k, BURST - 1);
            })
        });
    }
    g.finish();
}

fn pipeline(c: &mut Criterion) {
    let mut g = c.benchmark_group("pipeline");
    g.sample_size(10);
    let scenario = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../scenarios/paper-sigma5e-6.toml"
    );
    let dir = std::env::temp_dir().join(format!("klguard-bench-{}", std::process::id()));
    // One whole run, its particle count given or the scenario's.
    let run = |particles: Option<&str>| {
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_klguard"));
        cmd.args(["run", "--scenario", scenario]);
        if let Some(n) = particles {
            cmd.args(["--particles", n]);
        }
        let st = cmd
            .arg("--out")
            .arg(&dir)
            .args(["--timeout", "120"])
            .stderr(std::process::Stdio::null())
            .status()
            .unwrap();
        assert!(st.success());
    };
    g.bench_function("paper_4000", |b| b.iter(|| run(None)));
    // The same with 16384 particles, all of them in each node's k-NN estimate.
    g.bench_function("paper_16384", |b| b.iter(|| run(Some("16384"))));
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, latency, throughput, pipeline);
criterion_main!(benches);
