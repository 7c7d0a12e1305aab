//! The consumer's loop over a run's stream (the monitor's): drain snapshots, then
//! statistics, then end markers (the order a producer sends them in) into an
//! [`Assembler`], announce the subscription until data arrives, watch the truth
//! simulator, and decide how the stream ended:
//!
//! - complete: every node accepted (after a short wait for the producer's end marker,
//!   which carries its timing);
//! - incomplete ([`ExitStatus::Incomplete`]): a producer that sent data ended its
//!   stream with nodes missing;
//! - a lost producer ([`ExitStatus::PeerDied`]): the truth simulator is gone without
//!   ending its stream (see [`crate::peer`]); with a restart grace the partial result
//!   is handed out first and a new producer may complete the run within the grace;
//! - a timeout ([`ExitStatus::Timeout`]): the overall limit, or no data for `stall`.
//!
//! A TRUTH_FAILED or PEER_DIED event only makes the loop look at the producer now.
//!
//! A sharded stream ([`Ports::sharded`], [`Assembler::sharded`]) is watched shard by
//! shard (the node `klguard/<run-id>/truth/shard-<i>` of each): a lost shard ends
//! the loop (or, with a restart grace, awaits that shard's restart) naming the shard,
//! its particles and its missing nodes.

use core::time::Duration;
use std::time::Instant;

use crate::assemble::{Assembler, EndOffer, Offer};
use crate::error::{ContractError, IpcError};
use crate::exit::{ExitStatus, Failure};
use crate::messages::{NodeStats, ShardSums};
use crate::peer::{Liveness, PeerWatch};
use crate::services::{
    leaf, qos, EndSubscriber, Endpoint, Event, Events, Role, SnapshotSubscriber, StatsSubscriber,
    Stream, SumsSubscriber,
};

/// The subscribers of a consumer (create them before waiting for the plan, so that
/// nothing sent meanwhile is missed).
pub struct Ports {
    /// The single producer's moments (None for a sharded stream).
    pub stats: Option<StatsSubscriber>,
    /// The shards' sums (None for a single-producer stream).
    pub sums: Option<SumsSubscriber>,
    pub end: EndSubscriber,
    pub snapshot: SnapshotSubscriber,
}

impl Ports {
    /// The single-producer stream (`stats`, `end`, `snapshot`).
    pub fn new(ep: &Endpoint) -> Result<Self, IpcError> {
        Ok(Ports {
            stats: Some(ep.stats_subscriber()?),
            sums: None,
            end: ep.end_subscriber()?,
            snapshot: ep.snapshot_subscriber()?,
        })
    }

    /// The shards' stream (`shards/sums`, `shards/end`, `shards/snapshot`).
    pub fn sharded(ep: &Endpoint) -> Result<Self, IpcError> {
        Ok(Ports {
            stats: None,
            sums: Some(ep.sums_subscriber()?),
            end: ep.end_subscriber_of(Stream::Shards)?,
            snapshot: ep.snapshot_subscriber_of(Stream::Shards)?,
        })
    }

    fn stream(&self) -> Stream {
        if self.sums.is_some() {
            Stream::Shards
        } else {
            Stream::Single
        }
    }
}

/// The limits of the loop.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// The whole stream.
    pub timeout: Duration,
    /// Without any statistics.
    pub stall: Duration,
    /// How long a restarted producer may take to appear after one was lost (zero:
    /// a lost producer ends the loop).
    pub restart_grace: Duration,
}

/// What the consumer does with the stream.
pub trait Sink<V> {
    /// Evaluate a valid message of a new node.
    fn evaluate(&mut self, m: &NodeStats) -> Result<V, ContractError>;
    /// Evaluate a node of a sharded stream from every shard's sums (in shard order).
    fn evaluate_sums(&mut self, parts: &[ShardSums]) -> Result<V, ContractError> {
        Err(ContractError::new(
            parts.first().map(|p| p.k),
            "shard",
            "this consumer takes no shard sums",
        ))
    }
    /// A node was accepted (its result is `v`).
    fn accepted(&mut self, v: &V);
    /// A message was refused.
    fn refused(&mut self, e: &ContractError);
    /// Something worth a log line.
    fn note(&mut self, what: &str);
    /// A producer was lost and a restart is awaited: keep the partial result now.
    fn partial(&mut self, asm: &Assembler<V>);
}

/// Wait before `Complete` for the end marker that follows the last node.
const END_MARKER_WAIT: Duration = Duration::from_millis(200);

/// Run the loop until the stream ends (see the module docs). End markers still held
/// when it ends are decided last (a stray one is refused and counted).
pub fn collect<V>(
    ep: &Endpoint,
    events: &Events,
    ports: &Ports,
    asm: &mut Assembler<V>,
    limits: Limits,
    sink: &mut impl Sink<V>,
) -> Result<(), Failure> {
    let ending = collect_until_the_end(ep, events, ports, asm, limits, sink);
    for offer in asm.retry_deferred_ends() {
        if let EndOffer::Rejected(err) = offer {
            sink.refused(&err);
        }
    }
    ending
}

fn collect_until_the_end<V>(
    ep: &Endpoint,
    events: &Events,
    ports: &Ports,
    asm: &mut Assembler<V>,
    limits: Limits,
    sink: &mut impl Sink<V>,
) -> Result<(), Failure> {
    let start = Instant::now();
    let mut last_data = Instant::now();
    let mut last_announce = Instant::now();
    let stream = ports.stream();
    let (snapshot_leaf, end_leaf) = match stream {
        Stream::Single => (leaf::SNAPSHOT, leaf::END),
        Stream::Shards => (leaf::SHARD_SNAPSHOT, leaf::SHARD_END),
    };
    // One watch over the single producer (any truth process), or one per shard.
    let mut watches: Vec<PeerWatch> = match asm.shard_count() {
        None => vec![PeerWatch::new(Role::Truth)],
        Some(n) => (0..n)
            .map(|i| PeerWatch::instance(Role::Truth, &crate::shard::instance(i)))
            .collect(),
    };
    let mut restart: Vec<Option<(Instant, String)>> = vec![None; watches.len()];
    let mut complete_since: Option<Instant> = None;
    let missing = |asm: &Assembler<V>| ranges(&asm.missing());
    let back = |sink: &mut dyn FnMut(&str), w: &PeerWatch| match &w.instance {
        None => sink("a truth simulator is back; continuing the run"),
        Some(i) => sink(&format!("truth {i} is back; continuing the run")),
    };
    // A producer sends node k's snapshot before node k's statistics, on another
    // service: read after a round's statistics too, the last snapshots are not left
    // behind when those statistics complete the run.
    let snapshots = |asm: &mut Assembler<V>, sink: &mut dyn FnMut(&ContractError)| {
        while let Some(s) = ports
            .snapshot
            .receive()
            .map_err(|cause| IpcError::Receive {
                service: ep.service(snapshot_leaf),
                cause,
            })?
        {
            if let Err(e) = asm.offer_snapshot(s.user_header(), s.payload()) {
                sink(&e);
            }
        }
        Ok::<(), IpcError>(())
    };
    loop {
        snapshots(asm, &mut |e| sink.refused(e))?;
        // Which watches the valid data of this round came from.
        let mut got: Vec<usize> = Vec::new();
        if let Some(stats) = &ports.stats {
            while let Some(s) = stats.receive().map_err(|cause| IpcError::Receive {
                service: ep.service(leaf::STATS),
                cause,
            })? {
                let m = *s.payload();
                drop(s);
                match asm.offer_stats(&m, |m| sink.evaluate(m)) {
                    Offer::Accepted(k) => {
                        got.push(0);
                        if let Some(v) = asm.result(k) {
                            sink.accepted(v);
                        }
                    }
                    Offer::Superseded(_) | Offer::Part { .. } => got.push(0),
                    Offer::Rejected(e) => sink.refused(&e),
                }
            }
        }
        if let Some(sums) = &ports.sums {
            while let Some(s) = sums.receive().map_err(|cause| IpcError::Receive {
                service: ep.service(leaf::SHARD_SUMS),
                cause,
            })? {
                let m = *s.payload();
                drop(s);
                match asm.offer_sums(&m, |parts| sink.evaluate_sums(parts)) {
                    Offer::Accepted(k) => {
                        got.push(m.shard as usize);
                        if let Some(v) = asm.result(k) {
                            sink.accepted(v);
                        }
                    }
                    Offer::Superseded(_) | Offer::Part { .. } => got.push(m.shard as usize),
                    Offer::Rejected(e) => sink.refused(&e),
                }
            }
        }
        if !got.is_empty() {
            last_data = Instant::now();
        }
        for &i in &got {
            // Valid data prove a producer lived, even if its node was cleaned up
            // before a look saw it.
            watches[i].saw();
            if asm.shard_count().is_some() && asm.shard_done(i as u64) {
                watches[i].finished();
            }
            if restart[i].take().is_some() {
                back(&mut |w| sink.note(w), &watches[i]);
            }
        }
        if got.is_empty()
            && !asm.heard_from_a_producer()
            && last_announce.elapsed() >= qos::REANNOUNCE
        {
            // Nothing yet: a producer that finished before we subscribed delivers its
            // history when it hears this.
            let _ = events.notify(Event::StatsSubscribed);
            last_announce = Instant::now();
        }
        // End markers held until these statistics were read, then the new ones.
        let mut ends = asm.retry_deferred_ends();
        while let Some(s) = ports.end.receive().map_err(|cause| IpcError::Receive {
            service: ep.service(end_leaf),
            cause,
        })? {
            let e = *s.payload();
            drop(s);
            ends.push(asm.offer_end(&e));
        }
        for offer in ends {
            match offer {
                EndOffer::Ended {
                    producer,
                    nodes_sent,
                    arrived,
                    gave_up,
                } => {
                    if nodes_sent != arrived {
                        sink.note(&format!(
                            "producer {producer} sent {nodes_sent} statistics messages, {arrived} arrived"
                        ));
                    }
                    if gave_up {
                        sink.note(&format!("producer {producer} gave up"));
                    }
                }
                EndOffer::Deferred => {}
                EndOffer::Rejected(err) => sink.refused(&err),
            }
        }
        if asm.complete() {
            let since = *complete_since.get_or_insert_with(Instant::now);
            if asm.any_ended() || since.elapsed() >= END_MARKER_WAIT {
                snapshots(asm, &mut |e| sink.refused(e))?;
                return Ok(());
            }
            let _ = events.wait(Duration::from_millis(20));
            continue;
        }
        if asm.ended_with_gaps() && restart.iter().all(Option::is_none) {
            let mut why = format!(
                "the statistics stream ended with nodes missing: {}",
                missing(asm)
            );
            for g in asm.shard_gaps() {
                why.push_str(&format!("; {}", describe_gap(&g)));
            }
            return Err(Failure::new(ExitStatus::Incomplete, why));
        }
        for (i, w) in watches.iter_mut().enumerate() {
            let Some(l) = w.poll(ep)? else { continue };
            asm.shard_seen(i as u64, l);
            match l {
                Liveness::Died | Liveness::Exited if restart[i].is_none() => {
                    let why = match &w.instance {
                        None => format!(
                            "the truth simulator {} without ending its stream; missing nodes: {}",
                            l.verb(),
                            missing(asm)
                        ),
                        Some(_) => format!(
                            "truth {} {} without ending its stream; its missing nodes: {}; \
                             the run's missing nodes: {}",
                            shard_label(asm, i as u64),
                            l.verb(),
                            ranges(&asm.shard_missing(i as u64)),
                            missing(asm)
                        ),
                    };
                    if limits.restart_grace.is_zero() {
                        return Err(Failure::new(ExitStatus::PeerDied, why));
                    }
                    sink.note(&format!(
                        "{why}; waiting up to {:.1} s for a restart",
                        limits.restart_grace.as_secs_f64()
                    ));
                    sink.partial(asm);
                    // Only a new producer counts from now on.
                    w.reset();
                    restart[i] = Some((Instant::now() + limits.restart_grace, why));
                }
                Liveness::Alive if restart[i].is_some() => {
                    restart[i] = None;
                    back(&mut |m| sink.note(m), w);
                }
                _ => {}
            }
        }
        for (deadline, why) in restart.iter().flatten() {
            if Instant::now() >= *deadline {
                return Err(Failure::new(ExitStatus::PeerDied, why.clone()));
            }
        }
        let (total, stalled) = (start.elapsed(), last_data.elapsed());
        if total >= limits.timeout || stalled >= limits.stall {
            return Err(Failure::new(
                ExitStatus::Timeout,
                format!(
                    "timed out after {:.1} s ({:.1} s without data) waiting for statistics on {}; \
                     missing nodes: {}",
                    total.as_secs_f64(),
                    stalled.as_secs_f64(),
                    ep.service(leaf::STATS),
                    missing(asm)
                ),
            ));
        }
        let wait = (limits.timeout - total)
            .min(limits.stall - stalled)
            .min(qos::LIVENESS_PERIOD);
        let woke = events.wait(wait)?;
        if woke
            .iter()
            .any(|e| matches!(e, Event::TruthFailed | Event::PeerDied))
        {
            watches.iter_mut().for_each(PeerWatch::look_now);
        }
    }
}

/// `shard 1 (particles 2000..4000)`, or `shard 1` while the particle count is unknown.
pub fn shard_label<V>(asm: &Assembler<V>, shard: u64) -> String {
    match asm.shard_range(shard) {
        Some((a, b)) => format!("shard {shard} (particles {a}..{b})"),
        None => format!("shard {shard}"),
    }
}

/// One line about a shard that lacks nodes.
pub fn describe_gap(g: &crate::assemble::ShardGap) -> String {
    let who = match g.particles {
        Some((a, b)) => format!("shard {} (particles {a}..{b})", g.shard),
        None => format!("shard {}", g.shard),
    };
    format!("{who} {}, missing nodes {}", g.state, ranges(&g.missing))
}

/// Node indices as compact ranges: [0, 1, 2, 5, 7, 8] -> "0-2, 5, 7-8".
pub fn ranges(ks: &[usize]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < ks.len() {
        let mut j = i;
        while j + 1 < ks.len() && ks[j + 1] == ks[j] + 1 {
            j += 1;
        }
        out.push(if i == j {
            ks[i].to_string()
        } else {
            format!("{}-{}", ks[i], ks[j])
        });
        i = j + 1;
    }
    if out.is_empty() {
        "none".into()
    } else {
        out.join(", ")
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn ranges_are_compact() {
        assert_eq!(super::ranges(&[0, 1, 2, 5, 7, 8]), "0-2, 5, 7-8");
        assert_eq!(super::ranges(&[3]), "3");
        assert_eq!(super::ranges(&[]), "none");
    }
}
