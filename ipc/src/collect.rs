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

use core::time::Duration;
use std::time::Instant;

use crate::assemble::{Assembler, EndOffer, Offer};
use crate::error::{ContractError, IpcError};
use crate::exit::{ExitStatus, Failure};
use crate::messages::NodeStats;
use crate::peer::{Liveness, PeerWatch};
use crate::services::{
    leaf, qos, EndSubscriber, Endpoint, Event, Events, Role, SnapshotSubscriber, StatsSubscriber,
};

/// The subscribers of a consumer (create them before waiting for the plan, so that
/// nothing sent meanwhile is missed).
pub struct Ports {
    pub stats: StatsSubscriber,
    pub end: EndSubscriber,
    pub snapshot: SnapshotSubscriber,
}

impl Ports {
    pub fn new(ep: &Endpoint) -> Result<Self, IpcError> {
        Ok(Ports {
            stats: ep.stats_subscriber()?,
            end: ep.end_subscriber()?,
            snapshot: ep.snapshot_subscriber()?,
        })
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
    let mut truth = PeerWatch::new(Role::Truth);
    let mut restart: Option<(Instant, String)> = None;
    let mut complete_since: Option<Instant> = None;
    let missing = |asm: &Assembler<V>| ranges(&asm.missing());
    loop {
        while let Some(s) = ports
            .snapshot
            .receive()
            .map_err(|cause| IpcError::Receive {
                service: ep.service(leaf::SNAPSHOT),
                cause,
            })?
        {
            if let Err(e) = asm.offer_snapshot(s.user_header(), s.payload()) {
                sink.refused(&e);
            }
        }
        let mut got = false;
        while let Some(s) = ports.stats.receive().map_err(|cause| IpcError::Receive {
            service: ep.service(leaf::STATS),
            cause,
        })? {
            let m = *s.payload();
            drop(s);
            match asm.offer_stats(&m, |m| sink.evaluate(m)) {
                Offer::Accepted(k) => {
                    got = true;
                    if let Some(v) = asm.result(k) {
                        sink.accepted(v);
                    }
                }
                Offer::Superseded(_) => got = true,
                Offer::Rejected(e) => sink.refused(&e),
            }
        }
        if got {
            last_data = Instant::now();
            // Valid statistics prove a producer lived, even if its node was cleaned
            // up before a look saw it.
            truth.saw();
            if restart.take().is_some() {
                sink.note("a truth simulator is back; continuing the run");
            }
        } else if !asm.heard_from_a_producer() && last_announce.elapsed() >= qos::REANNOUNCE {
            // Nothing yet: a producer that finished before we subscribed delivers its
            // history when it hears this.
            let _ = events.notify(Event::StatsSubscribed);
            last_announce = Instant::now();
        }
        // End markers held until these statistics were read, then the new ones.
        let mut ends = asm.retry_deferred_ends();
        while let Some(s) = ports.end.receive().map_err(|cause| IpcError::Receive {
            service: ep.service(leaf::END),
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
                return Ok(());
            }
            let _ = events.wait(Duration::from_millis(20));
            continue;
        }
        if asm.ended_with_gaps() && restart.is_none() {
            return Err(Failure::new(
                ExitStatus::Incomplete,
                format!(
                    "the statistics stream ended with nodes missing: {}",
                    missing(asm)
                ),
            ));
        }
        match truth.poll(ep)? {
            Some(l @ (Liveness::Died | Liveness::Exited)) if restart.is_none() => {
                let why = format!(
                    "the truth simulator {} without ending its stream; missing nodes: {}",
                    l.verb(),
                    missing(asm)
                );
                if limits.restart_grace.is_zero() {
                    return Err(Failure::new(ExitStatus::PeerDied, why));
                }
                sink.note(&format!(
                    "{why}; waiting up to {:.1} s for a restart",
                    limits.restart_grace.as_secs_f64()
                ));
                sink.partial(asm);
                // Only a new producer counts from now on.
                truth.reset();
                restart = Some((Instant::now() + limits.restart_grace, why));
            }
            Some(Liveness::Alive) if restart.is_some() => {
                restart = None;
                sink.note("a truth simulator is back; continuing the run");
            }
            _ => {}
        }
        if let Some((deadline, why)) = &restart {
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
            truth.look_now();
        }
    }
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
