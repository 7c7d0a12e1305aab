//! The library's Monte Carlo (`klguard::montecarlo`) as a truth simulator of the
//! contract (feature `convert`): the run a plan asks for (its suggestions, with the
//! command line's overrides), a shard's part of it ([`crate::shard`]), and each
//! node's report published as it comes through a [`Producer`]: the positions
//! snapshot, the particle cloud with its Gaussian twin (the same particles through
//! the linearized dynamics), then the statistics or the shard's exact partial sums.

use core::time::Duration;
use std::time::Instant;

use klguard::montecarlo::{Cloud, McConfig, NodeReport};

use crate::exit::{ExitStatus, Failure};
use crate::messages::{PlanHeader, MAX_CLOUD_POINTS};
use crate::produce::Producer;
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
/// with the twin of the same particles (from `twins`, by node, when they pair), then
/// its statistics of `particles`, or as `shard` its partial sums. A delivery that
/// fails is told to `note`, never fatal: the consumer names what it lacks.
pub fn publish_node(
    producer: &mut Producer,
    id: &RunIdentity,
    shard: Option<ShardOf>,
    particles: u64,
    rep: &NodeReport,
    twins: &[Option<Cloud>],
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
        let states: Vec<[f64; 6]> = cloud.states.iter().map(|x| (*x).into()).collect();
        let twin: Option<Vec<[f64; 6]>> = twins
            .get(k)
            .and_then(|t| t.as_ref())
            .and_then(|t| cloud.paired(t))
            .map(|t| t.iter().map(|x| (*x).into()).collect());
        if let Err(e) = producer.send_cloud(k as u64, &states, twin.as_deref()) {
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
    while ep.cloud_subscribers()? == 0 && t.elapsed() < wait {
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(ep.cloud_subscribers()? > 0)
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
