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
//! - a timeout ([`ExitStatus::Timeout`]): the overall limit, or no data for `stall`;
//! - a stop signal ([`crate::stop`]; 130, 143 or 129): the nodes accepted so far are
//!   kept for the partial report.
//!
//! A TRUTH_FAILED or PEER_DIED event only makes the loop look at the producer now.
//!
//! Re-plans (ipc/README.md section 13): with the plan service among its ports
//! ([`Ports::with_plan`]) the loop takes up each new plan version as it arrives
//! ([`Assembler::take_up`], then [`Sink::replanned`]) and offers the statistics held
//! for it again; a re-plan the consumer expects ([`Sink::poll`]) keeps the stream
//! open until it arrives, and the stream is complete only once every accepted node's
//! result has been handed on ([`Sink::settled`]: a re-plan may follow from any of
//! them). Waiting for an expected re-plan counts as a stall.
//!
//! A sharded stream ([`Ports::sharded`], [`Assembler::sharded`]) is watched shard by
//! shard (the node `klguard/<run-id>/truth/shard-<i>` of each): a lost shard ends
//! the loop (or, with a restart grace, awaits that shard's restart) naming the shard,
//! its particles and its missing nodes.
//!
//! What it says is written for the author of a simulator ([`Refusals`],
//! [`Silence`]): every refused message with its kind, node and field, those refused
//! for their identity (another run, launch or plan) once and then counted; a timeout
//! says whether data arrived and was refused, whether a truth node of the run ever
//! appeared, and whether the simulator is still alive.

use core::time::Duration;
use std::time::Instant;

use std::collections::BTreeMap;

use crate::assemble::{Assembler, EndOffer, Message, Offer, Rejection};
use crate::error::{ContractError, IpcError};
use crate::exit::{ExitStatus, Failure};
use crate::messages::{NodeStats, PlanHeader, PlanNode, ShardSums};
use crate::peer::{Liveness, PeerWatch};
use crate::runid::{RunId, RunIdentity};
use crate::services::{
    leaf, node_name, qos, EndSubscriber, Endpoint, Event, Events, PlanSubscriber, Role,
    SnapshotSubscriber, StatsSubscriber, Stream, SumsSubscriber,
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
    /// The plan service, for re-plans (None: the first plan is the only one).
    pub plan: Option<PlanSubscriber>,
}

impl Ports {
    /// The single-producer stream (`stats`, `end`, `snapshot`).
    pub fn new(ep: &Endpoint) -> Result<Self, IpcError> {
        Ok(Ports {
            stats: Some(ep.stats_subscriber()?),
            sums: None,
            end: ep.end_subscriber()?,
            snapshot: ep.snapshot_subscriber()?,
            plan: None,
        })
    }

    /// Also follow the plan service (the subscriber the first plan came on) for
    /// re-plans.
    pub fn with_plan(mut self, plan: PlanSubscriber) -> Self {
        self.plan = Some(plan);
        self
    }

    /// The shards' stream (`shards/sums`, `shards/end`, `shards/snapshot`).
    pub fn sharded(ep: &Endpoint) -> Result<Self, IpcError> {
        Ok(Ports {
            stats: None,
            sums: Some(ep.sums_subscriber()?),
            end: ep.end_subscriber_of(Stream::Shards)?,
            snapshot: ep.snapshot_subscriber_of(Stream::Shards)?,
            plan: None,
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
    /// Something worth a log line (refusals among them, worded by [`Refusals`]).
    fn note(&mut self, what: &str);
    /// A producer was lost and a restart is awaited: keep the partial result now.
    fn partial(&mut self, asm: &Assembler<V>);
    /// A re-plan was taken up: plan version `id.plan_version` of nodes
    /// `nodes[0].k`..N-1 (header `h`); evaluate its nodes from now on. An error ends
    /// the loop.
    fn replanned(
        &mut self,
        id: &RunIdentity,
        h: &PlanHeader,
        nodes: &[PlanNode],
    ) -> Result<(), Failure> {
        let _ = (h, nodes);
        Err(Failure::new(
            ExitStatus::Failure,
            format!(
                "plan version {} arrived: this consumer does not re-plan",
                id.plan_version
            ),
        ))
    }
    /// Called every round: hand on the results that are ready; returns the first node
    /// of a re-plan the consumer now expects (its own trigger fired), if any.
    fn poll(&mut self) -> Option<u64> {
        None
    }
    /// Whether every accepted node's result has been handed on.
    fn settled(&mut self) -> bool {
        true
    }
    /// The stream is complete but the sink is not settled: wait up to `timeout` for
    /// its next result and hand on what is ready. Returns false, at once, for a sink
    /// whose results do not come on their own (the loop then waits for events).
    fn await_result(&mut self, timeout: Duration) -> bool {
        let _ = timeout;
        false
    }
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
    let mut refusals = Refusals::default();
    let ending = collect_until_end(ep, events, ports, asm, limits, sink, &mut refusals);
    asm.retry_deferred_ends();
    for line in refusals.offer_new(asm.rejected()) {
        sink.note(&line);
    }
    for line in refusals.summary() {
        sink.note(&line);
    }
    ending
}

fn collect_until_end<V>(
    ep: &Endpoint,
    events: &Events,
    ports: &Ports,
    asm: &mut Assembler<V>,
    limits: Limits,
    sink: &mut impl Sink<V>,
    refusals: &mut Refusals,
) -> Result<(), Failure> {
    let start = Instant::now();
    let mut last_data = Instant::now();
    let mut last_announce = Instant::now();
    let stream = ports.stream();
    let (data_leaf, snapshot_leaf, end_leaf) = match stream {
        Stream::Single => (leaf::STATS, leaf::SNAPSHOT, leaf::END),
        Stream::Shards => (leaf::SHARD_SUMS, leaf::SHARD_SNAPSHOT, leaf::SHARD_END),
    };
    // One watch over the single producer (any truth process), or one per shard.
    let mut watches: Vec<PeerWatch> = match asm.shard_count() {
        None => vec![PeerWatch::new(Role::Truth)],
        Some(n) => (0..n)
            .map(|i| PeerWatch::instance(Role::Truth, &crate::shard::instance(i)))
            .collect(),
    };
    // Unlike the watches' own memory, not reset by a restart: for the timeout's
    // message (per watch: seen ever, alive at the last look).
    let mut truth_ever_seen = vec![false; watches.len()];
    let mut truth_alive = vec![false; watches.len()];
    let mut restart: Vec<Option<(Instant, String)>> = vec![None; watches.len()];
    let mut complete_since: Option<Instant> = None;
    // Kept across rounds: a gap is judged a round after the end marker that reveals it.
    let mut gave_up = None;
    let missing = |asm: &Assembler<V>| ranges(&asm.missing());
    let back = |sink: &mut dyn FnMut(&str), w: &PeerWatch| match &w.instance {
        None => sink("a truth simulator is back; continuing the run"),
        Some(i) => sink(&format!("truth {i} is back; continuing the run")),
    };
    // A producer sends node k's snapshot before node k's statistics, on another
    // service: read after a round's statistics too, the last snapshots are not left
    // behind when those statistics complete the run. A refused snapshot is in the
    // assembler's refusal list.
    let snapshots = |asm: &mut Assembler<V>| {
        while let Some(s) = ports
            .snapshot
            .receive()
            .map_err(|cause| IpcError::Receive {
                service: ep.service(snapshot_leaf),
                cause,
            })?
        {
            let _ = asm.offer_snapshot(s.user_header(), s.payload());
        }
        Ok::<(), IpcError>(())
    };
    // A stop is the reason the run ends even when a peer, stopped by the same
    // signal, is seen gone first: looked at before every decision of the round.
    let stopped = |asm: &Assembler<V>| {
        crate::stop::requested().map(|sig| {
            let doing = format!("receiving statistics; missing nodes: {}", missing(asm));
            crate::stop::failure(sig, &doing)
        })
    };
    loop {
        if let Some(f) = stopped(asm) {
            return Err(f);
        }
        snapshots(asm)?;
        // Which watches the valid data of this round came from.
        let mut got: Vec<usize> = Vec::new();
        if let Some(plan) = &ports.plan {
            while let Some(s) = plan.receive().map_err(|cause| IpcError::Receive {
                service: ep.service(leaf::PLAN),
                cause,
            })? {
                let (h, nodes) = (*s.user_header(), s.payload().to_vec());
                drop(s);
                // The history's repeat of a version already in use.
                if h.plan_version <= asm.versions().current() {
                    continue;
                }
                match asm.take_up(&h, &nodes) {
                    Ok((id, reopened)) => {
                        sink.replanned(&id, &h, &nodes)?;
                        sink.note(&format!(
                            "plan version {} taken up: nodes {}..{} reopened",
                            id.plan_version,
                            reopened.start,
                            reopened.end - 1
                        ));
                        last_data = Instant::now();
                        for m in asm.take_held() {
                            offer_stats(asm, sink, &m, &mut got);
                        }
                    }
                    Err(e) => sink.note(&format!("re-plan refused: {e}")),
                }
            }
        }
        if let Some(stats) = &ports.stats {
            while let Some(s) = stats.receive().map_err(|cause| IpcError::Receive {
                service: ep.service(leaf::STATS),
                cause,
            })? {
                let m = *s.payload();
                drop(s);
                offer_stats(asm, sink, &m, &mut got);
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
                    Offer::Superseded(_) | Offer::Part { .. } | Offer::Held => {
                        got.push(m.shard as usize)
                    }
                    Offer::Rejected(_) => {}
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
            truth_ever_seen[i] = true;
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
        let fresh_end = ends.iter().any(|o| matches!(o, EndOffer::Ended(_)));
        for offer in ends {
            if let EndOffer::Ended(end) = offer {
                if let Some(note) = end.note() {
                    sink.note(&note);
                }
                if end.gave_up {
                    sink.note(&format!(
                        "producer {} gave up (its end marker has status 1)",
                        end.producer
                    ));
                    gave_up = Some(end.producer);
                }
            }
        }
        for line in refusals.offer_new(asm.rejected()) {
            sink.note(&line);
        }
        if let Some(first) = sink.poll() {
            asm.expect_replan(first);
            // Guidance is planning: the stall clock starts again, from the trigger.
            if asm.expected_replan().is_some() {
                last_data = Instant::now();
            }
        }
        if asm.complete() && !sink.settled() {
            // A result not handed on yet may still ask for a re-plan. Woken by the
            // result itself where the sink can be, so the last one costs no poll
            // period; events still get their turn every 20 ms.
            if !sink.await_result(Duration::from_millis(20)) {
                let _ = events.wait(Duration::from_millis(20));
            }
            continue;
        }
        if asm.complete() {
            let since = *complete_since.get_or_insert_with(Instant::now);
            if asm.any_ended() || since.elapsed() >= END_MARKER_WAIT {
                snapshots(asm)?;
                return Ok(());
            }
            let _ = events.wait(Duration::from_millis(20));
            continue;
        }
        if let Some(f) = stopped(asm) {
            return Err(f);
        }
        if asm.ended_with_gaps() && restart.iter().all(Option::is_none) {
            if fresh_end {
                // The producer may have sent its last statistics and its end marker
                // between this round's read of the statistics and of the end
                // markers: read the statistics once more before calling them missing.
                continue;
            }
            let why = match gave_up {
                Some(p) => format!("producer {p} gave up"),
                None => "the statistics stream ended".to_string(),
            };
            let mut why = format!("{why} with nodes missing: {}", missing(asm));
            for g in asm.shard_gaps() {
                why.push_str(&format!("; {}", describe_gap(&g)));
            }
            let lost = asm.lost_to_backpressure();
            if !lost.is_empty() {
                why.push_str(&format!(
                    "; lost to back-pressure (sent, never arrived): {}",
                    ranges(&lost)
                ));
            }
            return Err(Failure::new(ExitStatus::Incomplete, why));
        }
        for (i, w) in watches.iter_mut().enumerate() {
            let Some(l) = w.poll(ep)? else { continue };
            asm.shard_seen(i as u64, l);
            truth_alive[i] = l == Liveness::Alive;
            truth_ever_seen[i] |= truth_alive[i];
            match l {
                Liveness::Died | Liveness::Exited if restart[i].is_none() => {
                    // An event sent just before its sender ended (TRUTH_FAILED, then
                    // the exit) is read before that end is judged, so the reason names
                    // it.
                    w.woke(&events.drain()?);
                    let why = match &w.instance {
                        None => format!(
                            "the truth simulator {} without ending its stream; missing nodes: {}",
                            w.gone(l),
                            missing(asm)
                        ),
                        Some(_) => format!(
                            "truth {} {} without ending its stream; its missing nodes: {}; \
                             the run's missing nodes: {}",
                            shard_label(asm, i as u64),
                            w.gone(l),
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
        if let Some(first) = asm.expected_replan() {
            // A robust re-plan may take longer than a stall: only the run's limit
            // (or guidance's end, which ends the run) stops the wait.
            if total >= limits.timeout {
                return Err(Failure::new(
                    ExitStatus::Timeout,
                    format!(
                        "awaited plan version {} (a re-plan from node {first}) from klguard-guidance \
                         for {:.0} s",
                        asm.versions().current() + 1,
                        stalled.as_secs_f64()
                    ),
                ));
            }
        }
        let waiting_for_replan = asm.expected_replan().is_some();
        if !waiting_for_replan && (total >= limits.timeout || stalled >= limits.stall) {
            let truth = if truth_alive.iter().any(|&a| a) {
                TruthSeen::Alive(ep.peer_names(Role::Truth).unwrap_or_default())
            } else if truth_ever_seen.iter().any(|&s| s) {
                TruthSeen::Gone
            } else {
                TruthSeen::Never
            };
            let silence = Silence {
                run: &ep.run,
                leaf: data_leaf,
                total,
                stalled,
                valid_data: asm.heard_from_a_producer(),
                refused: refusals.arrived_but_rejected(),
                truth,
                missing: missing(asm),
            };
            return Err(Failure::new(ExitStatus::Timeout, silence.message()));
        }
        let wait = next_wait(&limits, total, stalled, waiting_for_replan);
        let woke = events.wait(wait)?;
        watches.iter_mut().for_each(|w| w.woke(&woke));
    }
}

/// How long the collection may sleep before its next look: up to the run's limit, the
/// stall limit (which does not apply while a re-plan is awaited, so past it the wait
/// is not zero) and a liveness period.
fn next_wait(limits: &Limits, total: Duration, stalled: Duration, replan: bool) -> Duration {
    let left = limits.timeout.saturating_sub(total);
    let stall_left = if replan {
        left
    } else {
        limits.stall.saturating_sub(stalled)
    };
    left.min(stall_left).min(qos::LIVENESS_PERIOD)
}

/// Offer one statistics message; `got` records that valid data came (watch 0).
fn offer_stats<V>(
    asm: &mut Assembler<V>,
    sink: &mut impl Sink<V>,
    m: &NodeStats,
    got: &mut Vec<usize>,
) {
    match asm.offer_stats(m, |m| sink.evaluate(m)) {
        Offer::Accepted(k) => {
            got.push(0);
            if let Some(v) = asm.result(k) {
                sink.accepted(v);
            }
        }
        Offer::Superseded(_) | Offer::Part { .. } | Offer::Held => got.push(0),
        Offer::Rejected(_) => {}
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

/// Fields that tie a message to a run, a launch and a plan: a message refused for one
/// of them belongs to something else, and usually all of its stream does.
pub const IDENTITY_FIELDS: [&str; 3] = ["run_id", "run_token", "plan_version"];

/// How refused messages are reported (see the module docs), and their tally.
#[derive(Debug, Default)]
pub struct Refusals {
    /// Rejections already seen (an index into the assembler's list).
    seen: usize,
    by_kind: BTreeMap<Message, u64>,
    /// Per kind and field: how many, and the first.
    by_field: BTreeMap<(Message, String), (u64, Rejection)>,
}

fn count_of(n: u64, m: Message) -> String {
    if n == 1 {
        format!("1 {}", m.name())
    } else {
        format!("{n} {}", m.plural())
    }
}

impl Refusals {
    /// One refusal: the line to log now, if any (an identity refusal after the first
    /// of its kind and field is only counted).
    pub fn offer(&mut self, r: &Rejection) -> Option<String> {
        *self.by_kind.entry(r.message).or_default() += 1;
        let entry = self
            .by_field
            .entry((r.message, r.error.field.clone()))
            .or_insert_with(|| (0, r.clone()));
        entry.0 += 1;
        let field = r.error.field.as_str();
        match (IDENTITY_FIELDS.contains(&field), entry.0) {
            (false, _) => Some(format!("rejected {r}")),
            (true, 1) => Some(format!(
                "rejected {r} (further {} refused for their `{field}` are counted, not logged)",
                r.message.plural()
            )),
            (true, _) => None,
        }
    }

    /// The refusals of `all` not offered yet (an assembler's list, in arrival order).
    pub fn offer_new(&mut self, all: &[Rejection]) -> Vec<String> {
        let new = &all[self.seen.min(all.len())..];
        self.seen = all.len();
        new.iter().filter_map(|r| self.offer(r)).collect()
    }

    /// Refused messages in all.
    pub fn total(&self) -> u64 {
        self.by_kind.values().sum()
    }

    /// One line per identity problem that repeated (the counts behind the lines not
    /// logged).
    pub fn summary(&self) -> Vec<String> {
        self.by_field
            .iter()
            .filter(|((_, f), (n, _))| *n > 1 && IDENTITY_FIELDS.contains(&f.as_str()))
            .map(|((m, f), (n, first))| {
                format!(
                    "{} rejected for their `{f}` in all (the first: {})",
                    count_of(*n, *m),
                    first.error
                )
            })
            .collect()
    }

    /// "150 statistics messages arrived and were rejected (150 for `run_token`; the
    /// first: ...)", or None when nothing was refused.
    pub fn arrived_but_rejected(&self) -> Option<String> {
        if self.total() == 0 {
            return None;
        }
        let kinds: Vec<String> = self.by_kind.iter().map(|(m, n)| count_of(*n, *m)).collect();
        // (count, field, first refusal), the most frequent first (stable: a tie keeps
        // the order by kind and field).
        let mut fields: Vec<(u64, &str, &Rejection)> = self
            .by_field
            .iter()
            .map(|((_, f), (n, first))| (*n, f.as_str(), first))
            .collect();
        fields.sort_by_key(|f| std::cmp::Reverse(f.0));
        let shown: Vec<String> = fields
            .iter()
            .take(3)
            .map(|(n, f, _)| format!("{n} for `{f}`"))
            .collect();
        let more = if fields.len() > 3 { ", ..." } else { "" };
        Some(format!(
            "{} arrived and {} rejected ({}{more}; the first: {})",
            kinds.join(" and "),
            if self.total() == 1 { "was" } else { "were" },
            shown.join(", "),
            fields[0].2
        ))
    }
}

/// What was known of the truth simulator when a wait for statistics timed out.
#[derive(Debug, Clone, PartialEq)]
pub enum TruthSeen {
    /// No node of the truth role of this run was ever listed, and nothing valid came.
    Never,
    /// It was there and has gone (without the loop concluding it was lost).
    Gone,
    /// Alive at the last look: these nodes (`name (pid N)`).
    Alive(Vec<String>),
}

/// A wait for statistics that timed out, and what to say about it.
#[derive(Debug, Clone)]
pub struct Silence<'a> {
    pub run: &'a RunId,
    /// The data service's leaf (`stats`, or a sharded run's `shards/sums`).
    pub leaf: &'static str,
    pub total: Duration,
    /// Since the last valid statistics (or the start).
    pub stalled: Duration,
    /// Whether any valid statistics arrived.
    pub valid_data: bool,
    /// [`Refusals::arrived_but_rejected`].
    pub refused: Option<String>,
    pub truth: TruthSeen,
    pub missing: String,
}

impl Silence<'_> {
    pub fn message(&self) -> String {
        let run = self.run;
        let mut why = Vec::new();
        if let Some(r) = &self.refused {
            why.push(r.clone());
        }
        let valid = if self.valid_data {
            "no valid statistics"
        } else {
            "nothing valid"
        };
        match &self.truth {
            TruthSeen::Never if self.refused.is_none() => why.push(format!(
                "no truth node of run {run} ever appeared (looked for {} and {}/<name>): is \
                 the truth simulator running, and with --run-id {run}?",
                node_name(run, Role::Truth),
                node_name(run, Role::Truth)
            )),
            TruthSeen::Never => why.push(format!(
                "no truth node of run {run} ever appeared ({}...): the messages came from a \
                 process that is not this run's truth simulator",
                node_name(run, Role::Truth)
            )),
            TruthSeen::Alive(nodes) => why.push(format!(
                "the truth simulator is still alive ({}) but sent {valid} for {:.1} s",
                if nodes.is_empty() {
                    node_name(run, Role::Truth)
                } else {
                    nodes.join(", ")
                },
                self.stalled.as_secs_f64()
            )),
            TruthSeen::Gone => why.push("the truth simulator is gone".to_string()),
        }
        format!(
            "timed out after {:.1} s ({:.1} s without data) waiting for statistics on {}: {}; \
             missing nodes: {}",
            self.total.as_secs_f64(),
            self.stalled.as_secs_f64(),
            crate::services::service_name(run, self.leaf),
            why.join("; "),
            self.missing
        )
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
    use super::*;

    #[test]
    fn the_wait_for_a_replan_outlasts_the_stall_limit() {
        let limits = Limits {
            timeout: Duration::from_secs(30),
            stall: Duration::from_secs(2),
            restart_grace: Duration::ZERO,
        };
        let s = Duration::from_secs;
        // Past the stall limit while a re-plan is awaited: a liveness period, not a
        // panic or a busy loop.
        assert_eq!(next_wait(&limits, s(5), s(4), true), qos::LIVENESS_PERIOD);
        assert_eq!(
            next_wait(&limits, Duration::from_millis(29_990), s(4), true),
            Duration::from_millis(10).min(qos::LIVENESS_PERIOD)
        );
        // Otherwise the stall limit shortens the wait, and nothing is negative.
        assert_eq!(
            next_wait(&limits, s(1), Duration::from_millis(1_995), false),
            Duration::from_millis(5).min(qos::LIVENESS_PERIOD)
        );
        assert_eq!(next_wait(&limits, s(31), s(3), false), Duration::ZERO);
    }

    #[test]
    fn ranges_are_compact() {
        assert_eq!(super::ranges(&[0, 1, 2, 5, 7, 8]), "0-2, 5, 7-8");
        assert_eq!(super::ranges(&[3]), "3");
        assert_eq!(super::ranges(&[]), "none");
    }

    fn rejection(message: Message, k: Option<u64>, field: &str) -> Rejection {
        Rejection {
            message,
            error: ContractError::new(k, field, "is wrong"),
        }
    }

    /// 150 messages of another launch give one line at once and one in the summary;
    /// each message with a problem of its own gets its line, named by its kind.
    #[test]
    fn identity_refusals_are_logged_once_and_counted() {
        let mut r = Refusals::default();
        let mut all = Vec::new();
        for k in 0..150 {
            all.push(rejection(Message::Stats, Some(k), "run_token"));
        }
        all.push(rejection(Message::Snapshot, Some(74), "count"));
        all.push(rejection(Message::End, None, "run_token"));
        let lines = r.offer_new(&all[..10]);
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert!(
            lines[0].starts_with("rejected statistics message: node 0: field `run_token`"),
            "{lines:?}"
        );
        assert!(lines[0].contains("counted, not logged"), "{lines:?}");
        let lines = r.offer_new(&all);
        assert_eq!(
            lines,
            [
                "rejected snapshot: node 74: field `count`: is wrong",
                "rejected end marker: field `run_token`: is wrong (further end markers \
                 refused for their `run_token` are counted, not logged)"
            ]
        );
        assert_eq!(r.offer_new(&all), Vec::<String>::new(), "offered twice");
        assert_eq!(r.total(), 152);
        assert_eq!(
            r.summary(),
            [
                "150 statistics messages rejected for their `run_token` in all (the first: \
              node 0: field `run_token`: is wrong)"
            ]
        );
        let why = r.arrived_but_rejected().unwrap();
        assert!(
            why.starts_with(
                "150 statistics messages and 1 snapshot and 1 end marker arrived and were \
                 rejected (150 for `run_token`, 1 for `count`, 1 for `run_token`; the first: \
                 statistics message: node 0"
            ),
            "{why}"
        );
        assert_eq!(Refusals::default().arrived_but_rejected(), None);
    }

    fn silence(truth: TruthSeen, refused: Option<&str>) -> String {
        let run = RunId::new("R").unwrap();
        Silence {
            run: &run,
            leaf: leaf::STATS,
            total: Duration::from_secs(30),
            stalled: Duration::from_secs(30),
            valid_data: false,
            refused: refused.map(str::to_string),
            truth,
            missing: "0-149".into(),
        }
        .message()
    }

    /// The timeout says what is known: nothing came from anyone, data came and was
    /// refused, or the simulator is alive and silent.
    #[test]
    fn a_timeout_says_what_was_seen_of_the_truth_simulator() {
        let never = silence(TruthSeen::Never, None);
        assert!(
            never.contains("no truth node of run R ever appeared (looked for klguard/R/truth"),
            "{never}"
        );
        assert!(never.contains("with --run-id R?"), "{never}");
        assert!(never.ends_with("missing nodes: 0-149"), "{never}");
        let refused = silence(
            TruthSeen::Alive(vec!["klguard/R/truth/python (pid 42)".into()]),
            Some("150 statistics messages arrived and were rejected (...)"),
        );
        assert!(
            refused.contains("statistics on klguard/R/stats: 150 statistics messages arrived"),
            "{refused}"
        );
        assert!(
            refused.contains(
                "the truth simulator is still alive (klguard/R/truth/python (pid 42)) but sent \
                 nothing valid for 30.0 s"
            ),
            "{refused}"
        );
        let silent = silence(TruthSeen::Alive(vec![]), None);
        assert!(silent.contains("still alive (klguard/R/truth)"), "{silent}");
        assert!(!silent.contains("rejected"), "{silent}");
    }
}
