//! The library's Monte Carlo (`klguard::montecarlo`) as a truth simulator of the
//! contract (feature `convert`): the run a plan asks for (its suggestions, with the
//! command line's overrides), a shard's part of it ([`crate::shard`]), and each
//! node's report published as it comes through a [`Producer`]: the positions
//! snapshot, the particle cloud with its Gaussian twin (the same particles through
//! the linearized dynamics), then the statistics or the shard's exact partial sums.
//!
//! A re-plan (ipc/README.md section 13) resumes the same particles from its first
//! node with its gains: the schedule of plans grows (`klguard::montecarlo::Segment`),
//! the run restarts and reports from that node on, and the nodes the older run
//! still passes from there are not published. A sharded run has one plan version.

use core::time::Duration;
use std::sync::{mpsc, Arc};
use std::time::Instant;

use klguard::linalg::Vec3;
use klguard::montecarlo::{Cloud, McConfig, McSummary, NodeReport, Segment};
use klguard::steering::Plan;

use crate::exit::{ExitStatus, Failure};
use crate::messages::{PlanHeader, MAX_CLOUD_POINTS};
use crate::produce::Producer;
use crate::replan::{Followed, PlanFollower};
use crate::services::{ControlSubscriber, Events, Role};
use crate::session::{self, Linger, Next, RunEnd};
use crate::shard::{self, ShardOf};
use crate::{convert, Endpoint, IpcError, RunIdentity};

/// What a truth simulator's command line sets in place of the plan's suggestions.
#[derive(Debug, Clone, Default)]
pub struct Options {
    pub particles: Option<u64>,
    pub seed: Option<u64>,
    pub substeps: Option<u64>,
    pub shard: Option<ShardOf>,
    /// Particles per published cloud (the first ones by index; 0: no clouds).
    pub cloud_points: usize,
}

/// The Monte Carlo the plan header `h` asks for, with `o`'s choices. A shard
/// simulates its range of the particles (at least 2, or a usage failure) and sends
/// its share of the run's first particles' snapshot, so that the shards' snapshots
/// put together are the unsharded run's. The clouds are the run's first particles:
/// a shard publishes them only when it holds them all (shard 0 of a run not split
/// finer than the cloud); the note says so when shard 0 lacks some.
pub fn config(h: &PlanHeader, o: &Options) -> Result<(McConfig, Option<String>), Failure> {
    let particles = o.particles.unwrap_or(h.particles) as usize;
    let mut mc = McConfig::new(particles, o.seed.unwrap_or(h.seed));
    mc.substeps = o.substeps.unwrap_or(h.substeps) as usize;
    mc.snapshot_nodes = h.snapshot_nodes[..h.snapshot_count as usize]
        .iter()
        .map(|&k| k as usize)
        .collect();
    mc.snapshot_cap = h.snapshot_cap as usize;
    mc.cloud_cap = o
        .cloud_points
        .min(mc.particles)
        .min(MAX_CLOUD_POINTS as usize);
    if let Some(s) = o.shard {
        let r = s.range(mc.particles as u64);
        if r.end - r.start < 2 {
            let why = format!(
                "shard {s} of {} particles holds {} (each shard needs at least 2)",
                mc.particles,
                r.end - r.start
            );
            return Err(Failure::new(ExitStatus::Usage, why));
        }
        mc.snapshot_cap = shard::snapshot_share(&r, mc.snapshot_cap as u64) as usize;
        if mc.snapshot_cap == 0 {
            mc.snapshot_nodes.clear();
        }
        mc.shard = r.start as usize..r.end as usize;
    }
    let mut note = None;
    if mc.cloud_cap > mc.shard.end - mc.shard.start || mc.shard.start > 0 {
        if mc.cloud_cap > 0 && mc.shard.start == 0 {
            note = Some(format!(
                "no particle clouds: shard {}..{} holds fewer than the cloud's {} particles",
                mc.shard.start, mc.shard.end, mc.cloud_cap
            ));
        }
        mc.cloud_cap = 0;
    }
    Ok((mc, note))
}

/// Publish node report `rep` of run `id` through `producer`: its snapshot, its cloud
/// with the twin of the same particles (`twin`, the node's twin cloud, when they
/// pair), then
/// its statistics of `particles`, or as `shard` its partial sums. A delivery that
/// fails is told to `note`, never fatal: the consumer names what it lacks.
pub fn publish_node(
    producer: &mut Producer,
    id: &RunIdentity,
    shard: Option<ShardOf>,
    particles: u64,
    rep: &NodeReport,
    twin: Option<&Cloud>,
    note: &mut dyn FnMut(String),
) {
    let k = rep.stats.k;
    if let Some(points) = &rep.snapshot {
        let pts: Vec<[f64; 3]> = points.iter().map(|p| [p[0], p[1], p[2]]).collect();
        if let Err(e) = producer.send_snapshot(k as u64, &pts) {
            note(format!("node {k}: snapshot not delivered: {e}"));
        }
    }
    if let Some(cloud) = &rep.cloud {
        let twin = twin.and_then(|t| cloud.paired(t));
        if let Err(e) = producer.send_cloud(k as u64, &cloud.states, twin.as_deref()) {
            note(format!("node {k}: particle cloud not delivered: {e}"));
        }
    }
    let sent = match shard {
        None => producer.send_stats(convert::stats_to_message(
            id,
            producer.id(),
            particles,
            &rep.stats,
        )),
        Some(s) => producer.send_sums(convert::sums_to_message(
            id,
            producer.id(),
            s,
            particles,
            &rep.sums,
        )),
    };
    if let Err(e) = sent {
        note(format!(
            "node {k}: statistics not delivered to every subscriber: {e}"
        ));
    }
}

/// Wait up to `wait` for a subscriber to the run's clouds, whether one came: clouds
/// are too large to keep a run's worth in shared memory, so a monitor that joins
/// later gets only the last ones.
pub fn wait_for_cloud_subscriber(ep: &Endpoint, wait: Duration) -> Result<bool, IpcError> {
    let t = Instant::now();
    use iceoryx2::service::port_factory::PortFactory as _;
    let service = ep.cloud_service()?;
    let subscribers = || service.dynamic_config().number_of_subscribers();
    while subscribers() == 0 && t.elapsed() < wait {
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(subscribers() > 0)
}

/// A truth simulator's run: where it publishes and what it simulates.
pub struct Simulation<'a> {
    pub ep: &'a Endpoint,
    pub events: &'a Events,
    pub control: &'a ControlSubscriber,
    /// The identity of the run's first plan.
    pub identity: &'a RunIdentity,
    pub shard: Option<ShardOf>,
    /// The chaser's position at each node.
    pub positions: &'a [Vec3],
    /// The keep-out radius, LU.
    pub keep_out: f64,
    pub mc: &'a McConfig,
    pub pool: Arc<rayon::ThreadPool>,
    /// Whether the monitor was up before the Monte Carlo started.
    pub monitor_seen: bool,
    /// How long to wait for the monitor, and for the end of the run.
    pub timeout: Duration,
}

/// Run the Monte Carlo of `plan` (with its Gaussian twin when `twin`, run beside it)
/// and publish each node through `producer`, then the end of the stream, and keep the
/// history for a late monitor until the run is over. With a `follower`, each plan
/// version that comes is taken up, until then or meanwhile (module docs).
/// `progress(done, total)` is called from the Monte Carlo's thread, at every 5 % of
/// the nodes or after 250 ms without a call, and at the last node; `note` gets the
/// log lines.
pub fn serve(
    sim: &Simulation,
    plan: Plan,
    twin: bool,
    mut follower: Option<PlanFollower>,
    producer: &mut Producer,
    progress: fn(usize, usize),
    note: &dyn Fn(&str),
) -> Result<(), Failure> {
    let mut plans = vec![plan];
    let mut report_from = 0;
    // A producer that joins after a re-plan (a restarted truth) finds every version
    // published so far on the plan service: it runs their schedule from the start and
    // sends each node under the version that owns it.
    let mut pending = match follower.as_mut() {
        Some(f) => f.poll(sim.ep, |e| note(&format!("re-plan refused: {e}")))?,
        None => Vec::new(),
    };
    let mut joined = !pending.is_empty();
    let t0 = Instant::now();
    loop {
        if !pending.is_empty() {
            let from = if joined { 0 } else { pending[0].first };
            for f in pending.drain(..) {
                note(&format!(
                    "plan version {} taken up: resuming from node {} with its gains",
                    f.identity.plan_version, f.first
                ));
                producer.take_up(f.identity.clone());
                plans.push(f.plan);
            }
            report_from = from;
            joined = false;
        }
        let (outcome, replans) = run_segments(
            sim,
            &plans,
            report_from,
            twin,
            producer,
            follower.as_mut(),
            progress,
            note,
        );
        pending = replans;
        if !pending.is_empty() {
            continue;
        }
        let elapsed = t0.elapsed().as_secs_f64();
        producer.end(outcome.as_ref().is_ok_and(Option::is_some), elapsed)?;
        let Some(summary) = outcome? else {
            note(&format!(
                "the monitor ended the run after {} nodes; the Monte Carlo stopped",
                producer.sent()
            ));
            return Ok(());
        };
        note_summary(&summary, producer, elapsed, note);
        // Keep the stream's history for a late monitor until it is done with it, and
        // take up a re-plan that comes meanwhile.
        let linger = Linger {
            timeout: sim.timeout,
            monitor_seen: sim.monitor_seen || producer.delivered_any(),
        };
        let end = loop {
            let end = session::wait_for_run_over_or(
                sim.ep,
                sim.events,
                sim.control,
                sim.identity,
                linger,
                |woke| {
                    producer.redeliver(woke)?;
                    if let Some(f) = follower.as_mut() {
                        pending = f.poll(sim.ep, |e| note(&format!("re-plan refused: {e}")))?;
                    }
                    Ok(!pending.is_empty())
                },
                |e| note(&format!("control message refused: {e}")),
            )?;
            // A re-plan can come as long as the monitor lives: keep lingering.
            let monitor_alive = sim.ep.peer_state(Role::Monitor)?.alive > 0;
            if end != Some(RunEnd::TimedOut) || follower.is_none() || !monitor_alive {
                break end;
            }
        };
        if end == Some(RunEnd::TimedOut) {
            note(&format!(
                "no end of run announced within {:.0} s (awaited RUN_OVER from klguard-monitor); exiting",
                sim.timeout.as_secs_f64()
            ));
        }
        if pending.is_empty() {
            return Ok(());
        }
    }
}

fn note_summary(summary: &McSummary, producer: &Producer, elapsed: f64, note: &dyn Fn(&str)) {
    if summary.diverged > 0 {
        note(&format!(
            "{} of {} particles diverged (left the statistics from their first bad node on)",
            summary.diverged, summary.particles
        ));
    }
    let lost = match crate::produce::lost_ranges(producer.lost()) {
        None => String::new(),
        Some(ranges) => format!(
            "; {} not delivered to every subscriber: {ranges}",
            producer.undelivered()
        ),
    };
    let late = match producer.late() {
        [] => String::new(),
        ks => {
            let mut ks: Vec<usize> = ks.iter().map(|&k| k as usize).collect();
            ks.sort_unstable();
            let n = ks.len();
            format!(
                "; {n} delivered late, after waiting for a full queue: {}",
                crate::collect::ranges(&ks)
            )
        }
    };
    note(&format!(
        "{} nodes published in {elapsed:.3} s{lost}{late}",
        producer.sent()
    ));
}

/// A library error as the run's failure, with the chain of its causes.
fn library_failure(e: klguard::error::Error) -> Failure {
    let mut what = e.to_string();
    let mut cause = std::error::Error::source(&e);
    while let Some(c) = cause {
        what = format!("{what}: {c}");
        cause = c.source();
    }
    Failure::new(ExitStatus::Failure, what)
}

/// The schedule of `plans`: the first plan, then each re-plan from its first node.
fn segments_of(plans: &[Plan]) -> Vec<Segment<'_>> {
    plans
        .iter()
        .map(|plan| Segment {
            first: plan.nodes.first().map_or(0, |n| n.k),
            plan,
        })
        .collect()
}

/// `f` of the schedule of `plans`, the chaser's positions, the keep-out radius and
/// the run's configuration, on a thread of its own inside the run's pool.
fn on_pool<T: Send + 'static>(
    sim: &Simulation,
    plans: &[Plan],
    f: impl FnOnce(&[Segment], &[Vec3], f64, &McConfig) -> T + Send + 'static,
) -> std::thread::JoinHandle<T> {
    let plans = plans.to_vec();
    let (positions, keep_out) = (sim.positions.to_vec(), sim.keep_out);
    let mc = sim.mc.clone();
    let pool = Arc::clone(&sim.pool);
    std::thread::spawn(move || {
        let segments = segments_of(&plans);
        pool.install(|| f(&segments, &positions, keep_out, &mc))
    })
}

/// Run the Monte Carlo of `plans` from node `report_from` on a thread of its own
/// (and with `twin` its Gaussian twin on another, both on the run's pool, so the
/// first clouds go out without waiting for the whole twin) and publish its nodes as
/// they come, each under the version that owns it; returns
/// its outcome (None: the monitor ended the run) and the re-plans taken up meanwhile,
/// oldest first (then the nodes from the first one's first node are not published).
#[allow(clippy::too_many_arguments)]
fn run_segments(
    sim: &Simulation,
    plans: &[Plan],
    report_from: usize,
    twin: bool,
    producer: &mut Producer,
    mut follower: Option<&mut PlanFollower>,
    progress: fn(usize, usize),
    note: &dyn Fn(&str),
) -> (Result<Option<McSummary>, Failure>, Vec<Followed>) {
    let (tx, rx) = mpsc::channel();
    let mut replans: Vec<Followed> = Vec::new();
    let firsts: Vec<usize> = segments_of(plans).iter().map(|s| s.first).collect();
    // The Monte Carlo runs on a thread of its own that is not joined when the run ends
    // early (a stop signal, a lost monitor): the caller then drops the run's ports
    // and the process exits without waiting for it.
    let outcome = (|| -> Result<Option<McSummary>, Failure> {
        let (twin_tx, twin_rx) = mpsc::channel();
        let mut twin_worker = twin.then(|| {
            on_pool(sim, plans, move |segments, positions, keep_out, mc| {
                let t = Instant::now();
                klguard::montecarlo::twin_clouds_each(
                    segments,
                    report_from,
                    positions,
                    keep_out,
                    mc,
                    |k, cloud| {
                        let _ = twin_tx.send((k, cloud));
                    },
                )
                .map(|()| t.elapsed())
            })
        });
        let worker = on_pool(sim, plans, move |segments, positions, keep_out, mc| {
            let mut last = (Instant::now(), 0usize);
            let on_progress = |done: usize, total: usize| {
                let step = done * 20 / total.max(1);
                if done == total || step > last.1 || last.0.elapsed() >= Duration::from_millis(250)
                {
                    last = (Instant::now(), step);
                    progress(done, total);
                }
            };
            let on_node = |rep| {
                let _ = tx.send(rep);
            };
            klguard::montecarlo::run_schedule(
                segments,
                report_from,
                positions,
                keep_out,
                mc,
                on_node,
                on_progress,
            )
        });
        // The twin's outcome once its clouds have ended: its failure is the run's.
        let twin_end = |worker: &mut Option<std::thread::JoinHandle<_>>| match worker
            .take()
            .map(std::thread::JoinHandle::join)
        {
            None => Ok(()),
            Some(Ok(Ok(elapsed))) => {
                note(&format!(
                    "Gaussian twin of the first {} particles: {:.3} s",
                    sim.mc.cloud_cap.min(sim.mc.particles),
                    Duration::as_secs_f64(&elapsed)
                ));
                Ok(())
            }
            Some(Ok(Err(e))) => Err(library_failure(e)),
            Some(Err(_)) => Err(Failure::new(
                ExitStatus::Failure,
                "the Gaussian twin's thread panicked",
            )),
        };
        // The twin's next cloud, held when it belongs to a later node than asked.
        let mut twin_held: Option<(usize, Option<Cloud>)> = None;
        // Publish from this thread (iceoryx2 ports stay on the thread that made them);
        // the channel closes when the worker returns.
        let mut wait = session::WorkerWait::new(sim.monitor_seen, sim.timeout);
        loop {
            if let Some(f) = follower.as_deref_mut() {
                replans.extend(f.poll(sim.ep, |e| note(&format!("re-plan refused: {e}")))?);
            }
            let rep: NodeReport =
                match wait.next(sim.ep, sim.control, sim.identity, &rx, producer.sent())? {
                    Next::Item(rep) => rep,
                    Next::Done => break,
                    Next::RunOver => return Ok(None),
                };
            // A newer plan owns the node: the resumed run sends it.
            let k = rep.stats.k;
            if replans.first().is_some_and(|f| k >= f.first) {
                continue;
            }
            // The producer fills in the identity of the version it sends under: the
            // newest of the schedule whose first node is at most k.
            let version = (firsts.partition_point(|&f| f <= k) - 1) as u64;
            if producer.version() != version {
                producer.take_up(RunIdentity {
                    plan_version: version,
                    ..sim.identity.clone()
                });
            }
            // The twin's cloud of node k (both runs report their nodes in order).
            let twin_cloud = loop {
                if twin_worker.is_none() {
                    break None;
                }
                let (j, cloud) = match twin_held.take() {
                    Some(held) => held,
                    None => match wait.next(
                        sim.ep,
                        sim.control,
                        sim.identity,
                        &twin_rx,
                        producer.sent(),
                    )? {
                        Next::Item(item) => item,
                        Next::Done => {
                            twin_end(&mut twin_worker)?;
                            break None;
                        }
                        Next::RunOver => return Ok(None),
                    },
                };
                match j.cmp(&k) {
                    std::cmp::Ordering::Less => {}
                    std::cmp::Ordering::Equal => break cloud,
                    std::cmp::Ordering::Greater => {
                        twin_held = Some((j, cloud));
                        break None;
                    }
                }
            };
            let n = sim.mc.particles as u64;
            let tell = &mut |what: String| note(&what);
            publish_node(
                producer,
                sim.identity,
                sim.shard,
                n,
                &rep,
                twin_cloud.as_ref(),
                tell,
            );
        }
        let summary = worker
            .join()
            .map_err(|_| Failure::new(ExitStatus::Failure, "the Monte Carlo thread panicked"))?;
        // The twin ends with its run (its last clouds, if any, are not needed).
        drop(twin_rx);
        twin_end(&mut twin_worker)?;
        summary.map(Some).map_err(library_failure)
    })();
    (outcome, replans)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> PlanHeader {
        let mut h = PlanHeader::zeroed();
        (h.particles, h.seed, h.substeps) = (4000, 11, 4);
        h.snapshot_count = 2;
        h.snapshot_nodes[..2].copy_from_slice(&[3, 9]);
        h.snapshot_cap = 2000;
        h
    }

    /// The plan's suggestions unless the command line says otherwise; the cloud at
    /// most the particles.
    #[test]
    fn a_run_takes_the_plans_suggestions_unless_told_otherwise() {
        let o = Options {
            cloud_points: 16384,
            ..Options::default()
        };
        let (mc, note) = config(&header(), &o).unwrap();
        assert_eq!((mc.particles, mc.seed, mc.substeps), (4000, 11, 4));
        assert_eq!(
            (mc.snapshot_nodes.clone(), mc.snapshot_cap),
            (vec![3, 9], 2000)
        );
        assert_eq!(
            (mc.shard.clone(), mc.cloud_cap, note),
            (0..4000, 4000, None)
        );
        let o = Options {
            particles: Some(500),
            seed: Some(2),
            substeps: Some(8),
            cloud_points: 64,
            ..Options::default()
        };
        let (mc, _) = config(&header(), &o).unwrap();
        assert_eq!((mc.particles, mc.seed, mc.substeps), (500, 2, 8));
        assert_eq!(mc.cloud_cap, 64);
    }

    /// A shard's range is `shard::range`'s, its snapshot the part of the run's first
    /// 2000 particles it holds; clouds only from a shard 0 that holds all of them.
    #[test]
    fn a_shard_simulates_its_range_and_its_share_of_the_snapshot() {
        let of = |i, n, cloud_points| Options {
            shard: Some(ShardOf::new(i, n).unwrap()),
            cloud_points,
            ..Options::default()
        };
        let (mc, note) = config(&header(), &of(0, 2, 1000)).unwrap();
        assert_eq!((mc.shard.clone(), mc.snapshot_cap), (0..2000, 2000));
        assert_eq!((mc.cloud_cap, note), (1000, None));
        let (mc, note) = config(&header(), &of(1, 3, 1000)).unwrap();
        assert_eq!(mc.shard, shard::range(4000, 3, 1).start as usize..2666);
        assert_eq!(mc.snapshot_cap, 667);
        assert_eq!(
            (mc.cloud_cap, note),
            (0, None),
            "not shard 0: no clouds, said by none"
        );
        let (mc, _) = config(&header(), &of(2, 3, 1000)).unwrap();
        assert_eq!(mc.snapshot_cap, 0);
        assert!(mc.snapshot_nodes.is_empty(), "no share, no snapshot nodes");
        let (mc, note) = config(&header(), &of(0, 4, 1500)).unwrap();
        assert_eq!(mc.cloud_cap, 0);
        let note = note.unwrap();
        assert!(
            note.contains("shard 0..1000 holds fewer than the cloud's 1500"),
            "{note}"
        );
        let mut h = header();
        h.particles = 5;
        let e = config(&h, &of(0, 4, 0)).unwrap_err();
        assert_eq!(e.status, ExitStatus::Usage);
        assert_eq!(
            e.message,
            "shard 0/4 of 5 particles holds 1 (each shard needs at least 2)"
        );
    }
}
