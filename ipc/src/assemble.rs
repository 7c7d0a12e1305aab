//! The stream assembler: what a consumer makes of the messages of a run, with no
//! iceoryx2 inside (ipc/README.md section 6). Each rule here, once:
//!
//! - every message is validated first ([`crate::validate`]): this run's id, this
//!   launch's token and the plan version in use, then the numbers; a refused message
//!   is counted with its node and field and changes nothing else;
//! - per producer, node indices must increase: a k not above that producer's previous
//!   one is refused as `duplicate` (node already accepted) or `out of order`;
//! - the first valid message of node k is accepted and evaluated (an evaluation that
//!   fails is a rejection too); a later one from another producer (a restart) is
//!   superseded: counted, not used;
//! - only a producer that sent this run valid statistics may end its stream; an end
//!   marker from anyone else is refused (field `producer_id`);
//! - every refusal is kept with the kind of message it concerned ([`Rejection`]), and
//!   per producer id the statistics that arrived and those refused are counted apart,
//!   so an end marker's `nodes_sent` is compared with both;
//! - the stream is complete when every node is accepted, and ended with gaps when a
//!   producer that sent data ended it before that.
//!
//! Plan versions (ipc/README.md section 13, [`crate::versions`]): a re-plan taken up
//! ([`Assembler::take_up`]) reopens its nodes (their results are kept apart as
//! superseded, [`Assembler::replaced`]); a message of an older version for a node a
//! newer one owns is superseded (counted, not used); one of a version not received
//! yet is held until that plan arrives; the ordering rule holds per producer and
//! version (a producer resumes at the re-plan's first node). While a re-plan is
//! expected ([`Assembler::expect_replan`]) the stream is neither complete nor ended
//! with gaps, and an end marker counts for the gaps only when its producer sent
//! statistics of the version in use (an end sent before it took a re-plan up ended
//! the older version). A sharded stream has version 0 only.
//!
//! A sharded stream ([`Assembler::sharded`]) applies the same rules to (shard, node)
//! slots: each producer belongs to one shard (its first valid message says which)
//! and sends that shard's nodes in increasing order; the first valid sums of a slot
//! are kept, a later producer's repeat (a restarted shard) is superseded, so nothing
//! is counted twice; node k is evaluated once every shard has delivered it, from all
//! the shards' sums together. A shard whose producer ended with slots missing leaves
//! the stream ended with gaps; every shard lacking slots is named with its missing
//! nodes ([`Assembler::shard_gaps`]). Snapshots of a shard are its share of the run's
//! first particles and are put together in shard order.

use std::collections::{BTreeMap, HashMap};

use crate::error::ContractError;
use crate::messages::EOS_ABORTED;
use crate::messages::{
    EndOfStream, NodeStats, PlanHeader, ShardSums, SnapshotHeader, SnapshotPoint,
};
use crate::peer::Liveness;
use crate::runid::RunIdentity;
use crate::validate;
use crate::versions::{NodeVersion, PlanVersions};

/// What became of one NodeStats.
#[derive(Debug, Clone, PartialEq)]
pub enum Offer {
    /// New node, evaluated: its result is [`Assembler::result`]`(k)`.
    Accepted(usize),
    /// A node already accepted, repeated by another producer (kept once); in a
    /// sharded stream, a slot (shard, node) already delivered.
    Superseded(usize),
    /// A shard's part of node k, kept until every shard has delivered the node.
    Part { shard: u64, k: usize },
    /// Of a plan version not received yet: held until it arrives.
    Held,
    /// Refused (and counted).
    Rejected(ContractError),
}

/// What became of one end marker.
#[derive(Debug, Clone, PartialEq)]
pub enum EndOffer {
    /// A producer's stream ended.
    Ended(StreamEnd),
    /// Valid, from a producer not heard yet: held until the next statistics have been
    /// read (see [`Assembler::retry_deferred_ends`]).
    Deferred,
    /// Refused (and counted).
    Rejected(ContractError),
}

/// A producer's accepted end marker, with what arrived of its stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamEnd {
    pub producer: u64,
    /// The kind of its data messages: statistics, or a shard's sums.
    pub data: Message,
    /// What the producer says it sent.
    pub nodes_sent: u64,
    /// Data messages with its producer id that arrived, valid or not.
    pub arrived: u64,
    /// Of those, the ones refused (invalid, duplicate, out of order, not evaluable).
    pub rejected: u64,
    /// Its end marker says it gave up (status 1).
    pub gave_up: bool,
    /// What the producer says did not reach every subscriber.
    pub undelivered: u64,
}

impl StreamEnd {
    /// A log line when the end marker's account differs from what arrived, or when
    /// some of the stream was refused; None when every message arrived and was taken.
    pub fn note(&self) -> Option<String> {
        let lost = self.nodes_sent.saturating_sub(self.arrived);
        if self.nodes_sent == self.arrived && self.rejected == 0 {
            return None;
        }
        let mut s = format!(
            "producer {} says it sent {} {}: {} arrived",
            self.producer,
            self.nodes_sent,
            self.data.plural(),
            self.arrived
        );
        if self.rejected > 0 {
            s += &format!(", {} of them rejected (see above)", self.rejected);
        }
        if lost > 0 && self.undelivered > 0 {
            s += &format!(
                "; {lost} never arrived (it counted {} sends that did not reach every \
                 subscriber: lost to back-pressure)",
                self.undelivered
            );
        } else if lost > 0 {
            s += &format!("; {lost} never arrived (a send that failed, e.g. a full queue)");
        } else if self.arrived > self.nodes_sent {
            s += &format!(
                "; {} more than it counted (its `nodes_sent` is wrong)",
                self.arrived - self.nodes_sent
            );
        }
        Some(s)
    }
}

/// The kind of message a rejection concerns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Message {
    Stats,
    /// A shard's [`ShardSums`] (a sharded stream's data).
    Sums,
    Snapshot,
    End,
    Cloud,
}

impl Message {
    /// As the logs and report.json name it.
    pub fn name(self) -> &'static str {
        match self {
            Message::Stats => "statistics message",
            Message::Sums => "shard sums message",
            Message::Snapshot => "snapshot",
            Message::End => "end marker",
            Message::Cloud => "particle cloud",
        }
    }

    /// The plural of [`Message::name`].
    pub fn plural(self) -> &'static str {
        match self {
            Message::Stats => "statistics messages",
            Message::Sums => "shard sums messages",
            Message::Snapshot => "snapshots",
            Message::End => "end markers",
            Message::Cloud => "particle clouds",
        }
    }
}

/// A refused message: its kind and what was wrong with it.
#[derive(Debug, Clone, PartialEq)]
pub struct Rejection {
    pub message: Message,
    pub error: ContractError,
}

impl core::fmt::Display for Rejection {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{}: {}", self.message.name(), self.error)
    }
}

/// The consumer's state of one run's stream; `V` is what an accepted node evaluates
/// to.
#[derive(Debug)]
pub struct Assembler<V> {
    run: RunIdentity,
    header: PlanHeader,
    results: Vec<Option<V>>,
    /// Per (producer, plan version): the last node taken.
    last_k: HashMap<(u64, u64), u64>,
    versions: PlanVersions,
    /// Results of reopened nodes, in the order they were reopened.
    replaced: Vec<V>,
    /// Statistics of a plan version not received yet.
    held: Vec<NodeStats>,
    /// The first node of a re-plan the consumer expects.
    expected: Option<u64>,
    /// Per producer: the newest plan version it sent valid statistics for.
    producer_version: HashMap<u64, u64>,
    /// Per producer that ended its stream: that version, when it ended.
    ended_version: HashMap<u64, u64>,
    /// Messages of versions superseded for their node.
    superseded_versions: u64,
    /// Per producer id: valid statistics, all statistics, refused statistics.
    valid_from: HashMap<u64, u64>,
    arrived_from: HashMap<u64, u64>,
    rejected_from: HashMap<u64, u64>,
    ended: HashMap<u64, EndOfStream>,
    deferred_ends: Vec<EndOfStream>,
    first_end: Option<EndOfStream>,
    superseded: u64,
    rejected: Vec<Rejection>,
    snapshots: BTreeMap<u64, Vec<[f64; 3]>>,
    shards: Option<Shards>,
    /// The particles of the last accepted statistics (single-producer stream).
    particles: Option<u64>,
}

/// The state of a sharded stream.
#[derive(Debug)]
struct Shards {
    count: u64,
    /// The run's particles, as the first valid sums said (all must agree).
    particles: Option<u64>,
    /// `delivered[shard][k]`: the slot's sums arrived (and were kept).
    delivered: Vec<Vec<bool>>,
    /// The parts of the nodes that await shards, by node.
    parts: HashMap<usize, Vec<Option<ShardSums>>>,
    /// Each producer's shard.
    producer_shard: HashMap<u64, u64>,
    /// Snapshot parts by node and shard.
    snapshot_parts: BTreeMap<u64, BTreeMap<u64, Vec<[f64; 3]>>>,
    /// Snapshots of producers whose shard is not known yet (sent before their sums).
    pending_snapshots: Vec<(u64, u64, Vec<[f64; 3]>)>,
    /// The last liveness seen of each shard's process.
    liveness: Vec<Option<Liveness>>,
}

impl Shards {
    fn row_full(&self, shard: u64) -> bool {
        self.delivered[shard as usize].iter().all(|&d| d)
    }

    fn keep_snapshot(&mut self, shard: u64, k: u64, points: Vec<[f64; 3]>) {
        self.snapshot_parts
            .entry(k)
            .or_default()
            .entry(shard)
            .or_insert(points);
    }
}

/// A shard that lacks nodes: which one, its particles, what became of it, and the
/// nodes it has not delivered.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardGap {
    pub shard: u64,
    /// Its particle range, when the run's particle count is known.
    pub particles: Option<(u64, u64)>,
    /// "died", "exited without ending its stream", "ended its stream", "gave up",
    /// "running", or "never seen".
    pub state: &'static str,
    pub missing: Vec<usize>,
}

impl<V> Assembler<V> {
    /// For the plan `header` (already validated) of the run `run`.
    pub fn new(run: RunIdentity, header: PlanHeader) -> Self {
        let n = header.node_count as usize;
        Assembler {
            run,
            header,
            results: (0..n).map(|_| None).collect(),
            last_k: HashMap::new(),
            versions: PlanVersions::new(n as u64, 0),
            replaced: Vec::new(),
            held: Vec::new(),
            expected: None,
            producer_version: HashMap::new(),
            ended_version: HashMap::new(),
            superseded_versions: 0,
            valid_from: HashMap::new(),
            arrived_from: HashMap::new(),
            rejected_from: HashMap::new(),
            ended: HashMap::new(),
            deferred_ends: Vec::new(),
            first_end: None,
            superseded: 0,
            rejected: Vec::new(),
            snapshots: BTreeMap::new(),
            shards: None,
            particles: None,
        }
    }

    /// For a run whose truth is split into `shards` shards, each sending
    /// [`ShardSums`] (see the module docs).
    pub fn sharded(run: RunIdentity, header: PlanHeader, shards: u64) -> Self {
        let n = header.node_count as usize;
        let mut a = Self::new(run, header);
        a.shards = Some(Shards {
            count: shards,
            particles: None,
            delivered: vec![vec![false; n]; shards as usize],
            parts: HashMap::new(),
            producer_shard: HashMap::new(),
            snapshot_parts: BTreeMap::new(),
            pending_snapshots: Vec::new(),
            liveness: vec![None; shards as usize],
        });
        a
    }

    /// The particles the truth side ran: as its accepted statistics (or a sharded
    /// stream's sums) say, the plan's suggestion before any arrived.
    pub fn particles(&self) -> u64 {
        let heard = match &self.shards {
            Some(sh) => sh.particles,
            None => self.particles,
        };
        heard.unwrap_or(self.header.particles)
    }

    /// The plan header of the stream.
    pub fn header(&self) -> &PlanHeader {
        &self.header
    }

    /// The shard count of a sharded stream (None: a single-producer stream).
    pub fn shard_count(&self) -> Option<u64> {
        self.shards.as_ref().map(|s| s.count)
    }

    /// The kind of message this stream's data travels in: statistics, or a sharded
    /// stream's shard sums.
    pub fn data_message(&self) -> Message {
        if self.shards.is_some() {
            Message::Sums
        } else {
            Message::Stats
        }
    }

    fn reject(&mut self, message: Message, error: ContractError) -> ContractError {
        self.rejected.push(Rejection {
            message,
            error: error.clone(),
        });
        error
    }

    /// A refused data message (statistics or shard sums) of `producer`, counted
    /// against it.
    fn reject_data(&mut self, message: Message, producer: u64, e: ContractError) -> Offer {
        *self.rejected_from.entry(producer).or_default() += 1;
        Offer::Rejected(self.reject(message, e))
    }

    fn reject_stats(&mut self, producer: u64, e: ContractError) -> Offer {
        self.reject_data(Message::Stats, producer, e)
    }

    fn reject_sums(&mut self, producer: u64, e: ContractError) -> Offer {
        self.reject_data(Message::Sums, producer, e)
    }

    /// The ordering rule: a producer's node indices increase. `held`: the slot this
    /// message is for is already filled (the refusal then says "duplicate"). The
    /// caller records the refusal.
    fn order(
        &mut self,
        producer: u64,
        version: u64,
        k: u64,
        held: bool,
    ) -> Result<(), ContractError> {
        if let Some(&last) = self.last_k.get(&(producer, version)) {
            if k <= last {
                let reason = if held {
                    format!("duplicate: node {k} already received from producer {producer}")
                } else {
                    format!("out of order: node {k} after node {last} from producer {producer}")
                };
                return Err(ContractError::new(Some(k), "k", reason));
            }
        }
        self.last_k.insert((producer, version), k);
        Ok(())
    }

    /// One NodeStats: validate, order, evaluate (with `evaluate`) if new.
    pub fn offer_stats(
        &mut self,
        m: &NodeStats,
        evaluate: impl FnOnce(&NodeStats) -> Result<V, ContractError>,
    ) -> Offer {
        *self.arrived_from.entry(m.producer_id).or_default() += 1;
        if self.shards.is_some() {
            let e = ContractError::new(
                Some(m.k),
                "k",
                "this run is sharded: its truth sends shard sums, not moments",
            );
            return self.reject_stats(m.producer_id, e);
        }
        let n = self.results.len() as u64;
        let version = m.plan_version;
        let belongs = match self.versions.classify(version, m.k.min(n)) {
            // Only the next version can arrive; a message for it waits for its plan
            // (a bounded wait: at most one message per node).
            NodeVersion::Ahead
                if version == self.versions.current() + 1
                    && self.versions.may_replan()
                    && (self.held.len() as u64) < n =>
            {
                self.held.push(*m);
                *self.arrived_from.entry(m.producer_id).or_default() -= 1;
                return Offer::Held;
            }
            NodeVersion::Belongs => true,
            NodeVersion::Superseded { .. } => false,
            // Refused by the checks below (version or node).
            NodeVersion::Ahead | NodeVersion::BeforeFirst { .. } => true,
        };
        let run = RunIdentity {
            plan_version: if self.versions.first_node(version).is_some() {
                version
            } else {
                self.versions.current()
            },
            ..self.run.clone()
        };
        if let Err(e) = validate::check_stats(m, &run, n) {
            return self.reject_stats(m.producer_id, e);
        }
        if let Err(e) = self.versions.check(version, m.k) {
            return self.reject_stats(m.producer_id, e);
        }
        *self.valid_from.entry(m.producer_id).or_default() += 1;
        let newest = self.producer_version.entry(m.producer_id).or_default();
        *newest = (*newest).max(version);
        let k = m.k as usize;
        if !belongs {
            self.superseded_versions += 1;
            return Offer::Superseded(k);
        }
        if let Err(e) = self.order(m.producer_id, version, m.k, self.results[k].is_some()) {
            return self.reject_stats(m.producer_id, e);
        }
        if self.results[k].is_some() {
            self.superseded += 1;
            return Offer::Superseded(k);
        }
        match evaluate(m) {
            Ok(v) => {
                self.results[k] = Some(v);
                self.particles = Some(m.particles);
                Offer::Accepted(k)
            }
            Err(e) => self.reject_stats(m.producer_id, e),
        }
    }

    /// Allow `limit` re-plans (the scenario's `[replan] max_replans`; 0: never, the
    /// default).
    pub fn allow_replans(&mut self, limit: u64) {
        if self.versions.current() == 0 {
            self.versions = PlanVersions::new(self.results.len() as u64, limit);
        }
    }

    /// The plan versions taken up.
    pub fn versions(&self) -> &PlanVersions {
        &self.versions
    }

    /// A re-plan from node `first` is expected (the consumer's own trigger fired):
    /// until it is taken up the stream is not complete.
    pub fn expect_replan(&mut self, first: u64) {
        let current_first = self.versions.first_node(self.versions.current());
        if self.versions.may_replan() && current_first.is_some_and(|f| f < first) {
            self.expected = Some(first);
        }
    }

    /// The first node of the re-plan expected, if any.
    pub fn expected_replan(&self) -> Option<u64> {
        self.expected
    }

    /// Take up a re-plan that arrived on the plan service
    /// ([`PlanVersions::take_up`]): its nodes reopen (their results move to
    /// [`Assembler::replaced`]). Returns the new version's identity and the reopened
    /// nodes; a refusal changes nothing. The statistics held for it are then to be
    /// offered again ([`Assembler::take_held`]).
    pub fn take_up(
        &mut self,
        h: &PlanHeader,
        nodes: &[crate::messages::PlanNode],
    ) -> Result<(RunIdentity, std::ops::Range<u64>), ContractError> {
        if self.shards.is_some() {
            return Err(ContractError::new(
                None,
                "plan_version",
                "a sharded run has one plan version only",
            ));
        }
        let (id, reopened) = self.versions.take_up(h, nodes, &self.run)?;
        for k in reopened.clone() {
            if let Some(v) = self.results[k as usize].take() {
                self.replaced.push(v);
            }
        }
        self.expected = None;
        Ok((id, reopened))
    }

    /// The statistics held for a plan version not received when they arrived.
    pub fn take_held(&mut self) -> Vec<NodeStats> {
        std::mem::take(&mut self.held)
    }

    /// Results of nodes a re-plan reopened.
    pub fn replaced(&self) -> &[V] {
        &self.replaced
    }

    /// Messages of a plan version a newer one supersedes for their node.
    pub fn superseded_versions(&self) -> u64 {
        self.superseded_versions
    }

    /// One shard's sums at one node: validate, check it agrees with the shards heard
    /// (particle count, the producer's shard), order, keep if the slot is new; once
    /// every shard has delivered node k, evaluate the node from all the parts (in
    /// shard order) with `evaluate`. A failed evaluation is final for the node: the
    /// sums are exact, so a repeat would fail the same way.
    pub fn offer_sums(
        &mut self,
        m: &ShardSums,
        evaluate: impl FnOnce(&[ShardSums]) -> Result<V, ContractError>,
    ) -> Offer {
        let n = self.results.len() as u64;
        *self.arrived_from.entry(m.producer_id).or_default() += 1;
        let Some(count) = self.shards.as_ref().map(|s| s.count) else {
            let e = ContractError::new(
                Some(m.k),
                "shard",
                "this run is not sharded: its truth sends moments",
            );
            return self.reject_sums(m.producer_id, e);
        };
        if let Err(e) = validate::check_sums(m, &self.run, n, count) {
            return self.reject_sums(m.producer_id, e);
        }
        let sh = self.shards.as_ref().expect("sharded");
        if let Some(p) = sh.particles.filter(|&p| p != m.particles) {
            let e = ContractError::new(
                Some(m.k),
                "particles",
                format!("{} differs from the shards' {p} already heard", m.particles),
            );
            return self.reject_sums(m.producer_id, e);
        }
        if let Some(&s) = sh.producer_shard.get(&m.producer_id) {
            if s != m.shard {
                let e = ContractError::new(
                    Some(m.k),
                    "shard",
                    format!(
                        "{} but producer {} sent shard {s} before",
                        m.shard, m.producer_id
                    ),
                );
                return self.reject_sums(m.producer_id, e);
            }
        }
        let (shard, k) = (m.shard, m.k as usize);
        let held = sh.delivered[shard as usize][k];
        *self.valid_from.entry(m.producer_id).or_default() += 1;
        if let Err(e) = self.order(m.producer_id, m.plan_version, m.k, held) {
            return self.reject_sums(m.producer_id, e);
        }
        let sh = self.shards.as_mut().expect("sharded");
        sh.particles = Some(m.particles);
        if sh.producer_shard.insert(m.producer_id, shard).is_none() {
            let (mine, rest) = std::mem::take(&mut sh.pending_snapshots)
                .into_iter()
                .partition(|(p, _, _)| *p == m.producer_id);
            sh.pending_snapshots = rest;
            for (_, k, points) in mine {
                sh.keep_snapshot(shard, k, points);
            }
        }
        if held {
            self.superseded += 1;
            return Offer::Superseded(k);
        }
        sh.delivered[shard as usize][k] = true;
        let parts = sh
            .parts
            .entry(k)
            .or_insert_with(|| vec![None; count as usize]);
        parts[shard as usize] = Some(*m);
        if parts.iter().any(Option::is_none) {
            return Offer::Part { shard, k };
        }
        let parts: Vec<ShardSums> = sh
            .parts
            .remove(&k)
            .expect("parts of k")
            .into_iter()
            .flatten()
            .collect();
        match evaluate(&parts) {
            Ok(v) => {
                self.results[k] = Some(v);
                Offer::Accepted(k)
            }
            // Counted against the producer whose sums completed the node.
            Err(e) => self.reject_sums(m.producer_id, e),
        }
    }

    /// Record what a look at shard `shard`'s process found (for [`Self::shard_gaps`]).
    pub fn shard_seen(&mut self, shard: u64, l: Liveness) {
        if let Some(s) = self
            .shards
            .as_mut()
            .and_then(|s| s.liveness.get_mut(shard as usize))
        {
            *s = Some(l);
        }
    }

    /// Whether shard `shard` delivered every node.
    pub fn shard_done(&self, shard: u64) -> bool {
        self.shards.as_ref().is_some_and(|s| s.row_full(shard))
    }

    /// The particle range of shard `shard`, once the run's particle count is known.
    pub fn shard_range(&self, shard: u64) -> Option<(u64, u64)> {
        let s = self.shards.as_ref()?;
        let r = crate::shard::range(s.particles?, s.count, shard);
        Some((r.start, r.end))
    }

    /// The nodes shard `shard` has not delivered.
    pub fn shard_missing(&self, shard: u64) -> Vec<usize> {
        self.shards.as_ref().map_or_else(Vec::new, |s| {
            (0..self.results.len())
                .filter(|&k| !s.delivered[shard as usize][k])
                .collect()
        })
    }

    /// Every shard that lacks nodes, in shard order, with what became of it.
    pub fn shard_gaps(&self) -> Vec<ShardGap> {
        let Some(s) = &self.shards else {
            return Vec::new();
        };
        (0..s.count)
            .filter(|&i| !s.row_full(i))
            .map(|i| {
                let producers: Vec<u64> = s
                    .producer_shard
                    .iter()
                    .filter(|(_, &sh)| sh == i)
                    .map(|(p, _)| *p)
                    .collect();
                let end = producers
                    .iter()
                    .filter_map(|p| self.ended.get(p))
                    .next_back();
                let state = match (end, s.liveness[i as usize]) {
                    (Some(e), _) if e.status == EOS_ABORTED => "gave up",
                    (Some(_), _) => "ended its stream",
                    (None, Some(Liveness::Died)) => "died",
                    (None, Some(Liveness::Exited)) => "exited without ending its stream",
                    (None, Some(Liveness::Alive | Liveness::Finished)) => "running",
                    (None, _) if producers.is_empty() => "never seen",
                    (None, _) => "running",
                };
                ShardGap {
                    shard: i,
                    particles: self.shard_range(i),
                    state,
                    missing: self.shard_missing(i),
                }
            })
            .collect()
    }

    /// One end marker. Only a producer that sent this run valid statistics may end
    /// its stream; a marker from a producer not heard yet is held
    /// ([`EndOffer::Deferred`]) rather than refused, because a consumer reading the
    /// statistics and the end services one after the other may see a producer's end
    /// marker before the statistics that preceded it (both histories delivered between
    /// its two reads).
    pub fn offer_end(&mut self, e: &EndOfStream) -> EndOffer {
        if let Err(err) = validate::check_end(e, &self.run) {
            return EndOffer::Rejected(self.reject(Message::End, err));
        }
        if !self.valid_from.contains_key(&e.producer_id) {
            self.deferred_ends.push(*e);
            return EndOffer::Deferred;
        }
        self.end_stream(e)
    }

    /// Decide the held end markers, once the statistics available since they arrived
    /// have been read: a producer sends its statistics before its end marker, and each
    /// service delivers in order, so a marker whose producer is still unheard now never
    /// sent this run any (a stray or forged marker) and is refused.
    pub fn retry_deferred_ends(&mut self) -> Vec<EndOffer> {
        std::mem::take(&mut self.deferred_ends)
            .into_iter()
            .map(|e| {
                if self.valid_from.contains_key(&e.producer_id) {
                    self.end_stream(&e)
                } else {
                    let err = ContractError::new(
                        None,
                        "producer_id",
                        format!(
                            "producer {} sent no {} to this run: it cannot end a stream",
                            e.producer_id,
                            self.data_message().plural()
                        ),
                    );
                    EndOffer::Rejected(self.reject(Message::End, err))
                }
            })
            .collect()
    }

    fn end_stream(&mut self, e: &EndOfStream) -> EndOffer {
        let version = self.producer_version.get(&e.producer_id).copied();
        self.ended_version
            .insert(e.producer_id, version.unwrap_or_default());
        self.first_end.get_or_insert(*e);
        self.ended.insert(e.producer_id, *e);
        let count = |m: &HashMap<u64, u64>| m.get(&e.producer_id).copied().unwrap_or(0);
        EndOffer::Ended(StreamEnd {
            producer: e.producer_id,
            data: self.data_message(),
            nodes_sent: e.nodes_sent,
            arrived: count(&self.arrived_from),
            rejected: count(&self.rejected_from),
            gave_up: e.status == EOS_ABORTED,
            undelivered: e.nodes_undelivered,
        })
    }

    /// The nodes lost to back-pressure, in order: from the first to the last node
    /// that a producer which ended its stream counted as not delivered to every
    /// subscriber, those this consumer lacks (a sharded stream: that producer's
    /// shard lacks), unless a message of theirs arrived and was refused. Nodes a
    /// producer never sent (it died, a shard is missing) are not among them.
    pub fn lost_to_backpressure(&self) -> Vec<usize> {
        let refused: Vec<u64> = self
            .rejected
            .iter()
            .filter(|r| matches!(r.message, Message::Stats | Message::Sums))
            .filter_map(|r| r.error.k)
            .collect();
        let n = self.results.len();
        let mut lost: Vec<usize> = Vec::new();
        for e in self.ended.values().filter(|e| e.nodes_undelivered > 0) {
            let lacks = |k: usize| match &self.shards {
                None => self.results[k].is_none(),
                Some(s) => s
                    .producer_shard
                    .get(&e.producer_id)
                    .is_some_and(|&sh| !s.delivered[sh as usize][k]),
            };
            let first = e.first_undelivered as usize;
            let end = (e.last_undelivered as usize).saturating_add(1).min(n);
            lost.extend((first..end).filter(|&k| lacks(k) && !refused.contains(&(k as u64))));
        }
        lost.sort_unstable();
        lost.dedup();
        lost
    }

    /// One snapshot; the first valid one per node is kept.
    pub fn offer_snapshot(
        &mut self,
        h: &SnapshotHeader,
        points: &[SnapshotPoint],
    ) -> Result<(), ContractError> {
        // A snapshot of a version taken up is checked as that version's; one of a
        // version superseded at its node is not used.
        let version = match self.versions.classify(h.plan_version, h.k) {
            NodeVersion::Superseded { .. } => return Ok(()),
            NodeVersion::Belongs => h.plan_version,
            _ => self.run.plan_version,
        };
        let run = RunIdentity {
            plan_version: version,
            ..self.run.clone()
        };
        if let Err(e) = validate::check_snapshot(h, points, &run, &self.header) {
            return Err(self.reject(Message::Snapshot, e));
        }
        let pts = || points.iter().map(|p| p.r).collect();
        match &mut self.shards {
            None if version > 0 => {
                // A re-plan's node: its snapshot replaces the older version's.
                self.snapshots.insert(h.k, pts());
            }
            None => {
                self.snapshots.entry(h.k).or_insert_with(pts);
            }
            Some(s) => match s.producer_shard.get(&h.producer_id) {
                Some(&shard) => s.keep_snapshot(shard, h.k, pts()),
                None => s.pending_snapshots.push((h.producer_id, h.k, pts())),
            },
        }
        Ok(())
    }

    pub fn node_count(&self) -> usize {
        self.results.len()
    }

    pub fn result(&self, k: usize) -> Option<&V> {
        self.results.get(k).and_then(Option::as_ref)
    }

    pub fn accepted(&self) -> usize {
        self.results.iter().filter(|v| v.is_some()).count()
    }

    pub fn complete(&self) -> bool {
        self.expected.is_none() && self.accepted() == self.results.len()
    }

    /// Nodes not accepted (yet).
    pub fn missing(&self) -> Vec<usize> {
        (0..self.results.len())
            .filter(|&k| self.results[k].is_none())
            .collect()
    }

    /// A producer that sent data ended its stream, and nodes are missing. Sharded: a
    /// shard's producer ended with that shard's nodes missing, or every shard ended.
    pub fn ended_with_gaps(&self) -> bool {
        if self.ended.is_empty() || self.complete() || self.expected.is_some() {
            return false;
        }
        let Some(s) = &self.shards else {
            // Only an end after statistics of the version in use ends it.
            let current = self.versions.current();
            return self.ended_version.values().any(|&v| v == current);
        };
        let ended_shards: Vec<u64> = self
            .ended
            .keys()
            .filter_map(|p| s.producer_shard.get(p).copied())
            .collect();
        ended_shards.iter().any(|&sh| !s.row_full(sh))
            || (0..s.count).all(|sh| ended_shards.contains(&sh))
    }

    /// Whether any producer ended its stream.
    pub fn any_ended(&self) -> bool {
        !self.ended.is_empty()
    }

    /// Whether valid statistics arrived from anyone.
    pub fn heard_from_a_producer(&self) -> bool {
        !self.valid_from.is_empty()
    }

    /// The first accepted end marker (its producer's timing).
    pub fn first_end(&self) -> Option<&EndOfStream> {
        self.first_end.as_ref()
    }

    /// Repeated nodes of a restarted producer, ignored.
    pub fn superseded(&self) -> u64 {
        self.superseded
    }

    /// Every refused message, in arrival order.
    pub fn rejected(&self) -> &[Rejection] {
        &self.rejected
    }

    /// The snapshots by node (a sharded stream's parts put together in shard order).
    pub fn snapshots(&self) -> BTreeMap<u64, Vec<[f64; 3]>> {
        match &self.shards {
            None => self.snapshots.clone(),
            Some(s) => s
                .snapshot_parts
                .iter()
                .map(|(k, parts)| (*k, parts.values().flatten().copied().collect()))
                .collect(),
        }
    }

    /// The accepted results in node order.
    pub fn results(&self) -> impl Iterator<Item = &V> {
        self.results.iter().flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::PlanNode;
    use crate::runid::{RunId, RunToken};

    const N: u64 = 6;

    fn run() -> RunIdentity {
        RunIdentity {
            id: RunId::new("asm").unwrap(),
            token: RunToken::from_wire(0x5eed).unwrap(),
            plan_version: 0,
        }
    }

    fn header() -> PlanHeader {
        let mut h = PlanHeader::zeroed();
        h.run_id = run().id.to_bytes();
        h.run_token = run().token.get();
        h.node_count = N;
        h.snapshot_count = 1;
        h.snapshot_nodes[0] = 2;
        h.snapshot_cap = 4;
        h
    }

    fn stats(producer: u64, k: u64) -> NodeStats {
        let mut s = NodeStats::zeroed();
        s.run_id = run().id.to_bytes();
        s.run_token = run().token.get();
        s.producer_id = producer;
        s.k = k;
        s.particles = 100;
        s.count = 100;
        for i in 0..6 {
            s.cov[7 * i] = 1.0;
        }
        s
    }

    fn end(producer: u64, sent: u64) -> EndOfStream {
        let mut e = EndOfStream::zeroed();
        e.run_id = run().id.to_bytes();
        e.run_token = run().token.get();
        e.producer_id = producer;
        e.nodes_sent = sent;
        e
    }

    /// Evaluates to the node index and the producer.
    fn eval(m: &NodeStats) -> Result<(u64, u64), ContractError> {
        Ok((m.k, m.producer_id))
    }

    fn asm() -> Assembler<(u64, u64)> {
        Assembler::new(run(), header())
    }

    /// A re-plan of a 10-node run from node 6 (ipc/README.md section 13): held
    /// statistics of the new version, reopened nodes, superseded old-version
    /// messages, an end marker of the old version that no longer ends the stream.
    #[test]
    fn a_replan_reopens_its_nodes_and_sorts_the_messages_by_version() {
        let vrun = validate::tests::run();
        let (h, nodes) = validate::tests::plan(10, vrun.token.get());
        let mut a: Assembler<(u64, u64)> = Assembler::new(vrun.clone(), h);
        a.allow_replans(1);
        let st = |k: u64, version: u64| {
            let mut m = stats(7, k);
            m.run_id = vrun.id.to_bytes();
            m.run_token = vrun.token.get();
            m.plan_version = version;
            m
        };
        for k in 0..10 {
            assert_eq!(a.offer_stats(&st(k, 0), eval), Offer::Accepted(k as usize));
        }
        let mut e = end(7, 10);
        e.run_id = vrun.id.to_bytes();
        e.run_token = vrun.token.get();
        assert!(matches!(a.offer_end(&e), EndOffer::Ended(_)));
        assert!(a.complete());
        // Expected from node 6: neither complete nor ended with gaps until it comes.
        a.expect_replan(6);
        assert!(!a.complete() && !a.ended_with_gaps());
        // Version 1's statistics before its plan: held, not refused.
        assert_eq!(a.offer_stats(&st(6, 1), eval), Offer::Held);
        assert!(a.rejected().is_empty());
        let mut h1 = h;
        h1.plan_version = 1;
        let tail: Vec<PlanNode> = nodes[6..]
            .iter()
            .map(|n| PlanNode {
                plan_version: 1,
                ..*n
            })
            .collect();
        // A refused re-plan changes nothing.
        let mut bad = tail.clone();
        bad[1].k = 3;
        assert_eq!(a.take_up(&h1, &bad).unwrap_err().field, "k");
        assert_eq!(a.versions().current(), 0);
        let (id, reopened) = a.take_up(&h1, &tail).unwrap();
        assert_eq!((id.plan_version, reopened), (1, 6..10));
        assert_eq!(a.replaced().len(), 4);
        assert_eq!(a.missing(), vec![6, 7, 8, 9]);
        assert_eq!(a.expected_replan(), None);
        assert!(!a.ended_with_gaps(), "the end marker ended version 0");
        for m in a.take_held() {
            assert_eq!(a.offer_stats(&m, eval), Offer::Accepted(6));
        }
        // Version 0 at a node version 1 owns: superseded, not used.
        assert_eq!(a.offer_stats(&st(7, 0), eval), Offer::Superseded(7));
        assert_eq!(a.superseded_versions(), 1);
        // Version 1 before its first node: refused (field k).
        match a.offer_stats(&st(5, 1), eval) {
            Offer::Rejected(e) => assert_eq!(e.field, "k"),
            o => panic!("{o:?}"),
        }
        for k in 7..10 {
            assert_eq!(a.offer_stats(&st(k, 1), eval), Offer::Accepted(k as usize));
        }
        assert!(a.complete());
        assert_eq!(a.versions().per_node(), vec![0, 0, 0, 0, 0, 0, 1, 1, 1, 1]);
        // The limit (1) is reached: another version is refused, another
        // expectation ignored.
        a.expect_replan(8);
        assert!(a.complete());
        let mut h2 = h;
        h2.plan_version = 2;
        let tail2: Vec<PlanNode> = nodes[8..]
            .iter()
            .map(|n| PlanNode {
                plan_version: 2,
                ..*n
            })
            .collect();
        assert_eq!(a.take_up(&h2, &tail2).unwrap_err().field, "plan_version");
        // Now its end marker, after version 1's statistics, ends the stream: a gap
        // would count.
        assert!(matches!(a.offer_end(&e), EndOffer::Ended(_)));
    }

    #[test]
    fn an_ordered_stream_completes_once() {
        let mut a = asm();
        for k in 0..N {
            assert_eq!(
                a.offer_stats(&stats(1, k), eval),
                Offer::Accepted(k as usize)
            );
        }
        assert!(a.complete());
        assert_eq!(a.missing(), Vec::<usize>::new());
        assert_eq!(a.results().count(), N as usize);
        assert_eq!(a.result(3), Some(&(3, 1)));
        assert!(!a.ended_with_gaps());
        let EndOffer::Ended(e) = a.offer_end(&end(1, N)) else {
            panic!("the end marker was refused")
        };
        assert_eq!((e.arrived, e.rejected), (6, 0));
        assert_eq!(e.note(), None, "nothing to say about a clean stream");
        assert!(a.rejected().is_empty());
    }

    /// The particles recorded are the plan's suggestion until statistics are
    /// accepted, then theirs (a truth told other particles than the plan's); a
    /// refused message does not change them.
    #[test]
    fn the_particles_are_the_accepted_statistics_else_the_plans() {
        let mut h = header();
        h.particles = 4000;
        let mut a: Assembler<(u64, u64)> = Assembler::new(run(), h);
        assert_eq!(a.particles(), 4000);
        let mut bad = stats(1, 0);
        bad.particles = 1;
        assert!(matches!(a.offer_stats(&bad, eval), Offer::Rejected(_)));
        assert_eq!(a.particles(), 4000);
        assert_eq!(a.offer_stats(&stats(1, 0), eval), Offer::Accepted(0));
        assert_eq!(a.particles(), 100);
    }

    #[test]
    fn duplicates_and_out_of_order_are_refused_with_node_and_field() {
        let mut a = asm();
        a.offer_stats(&stats(1, 0), eval);
        a.offer_stats(&stats(1, 2), eval);
        let Offer::Rejected(d) = a.offer_stats(&stats(1, 2), eval) else {
            panic!("duplicate accepted")
        };
        assert_eq!((d.k, d.field.as_str()), (Some(2), "k"));
        assert!(d.reason.starts_with("duplicate"), "{d}");
        let Offer::Rejected(o) = a.offer_stats(&stats(1, 1), eval) else {
            panic!("out of order accepted")
        };
        assert_eq!((o.k, o.field.as_str()), (Some(1), "k"));
        assert!(o.reason.starts_with("out of order"), "{o}");
        assert_eq!(a.missing(), [1, 3, 4, 5]);
        // Another producer may deliver the node the first one lost.
        assert_eq!(a.offer_stats(&stats(2, 1), eval), Offer::Accepted(1));
        assert_eq!(a.result(1), Some(&(1, 2)));
        assert_eq!(a.rejected().len(), 2);
    }

    #[test]
    fn a_restarted_producer_supersedes_nothing_already_accepted() {
        let mut a = asm();
        for k in 0..3 {
            a.offer_stats(&stats(1, k), eval);
        }
        for k in 0..N {
            let o = a.offer_stats(&stats(2, k), eval);
            if k < 3 {
                assert_eq!(o, Offer::Superseded(k as usize));
            } else {
                assert_eq!(o, Offer::Accepted(k as usize));
            }
        }
        assert_eq!(a.superseded(), 3);
        assert_eq!(
            a.result(0),
            Some(&(0, 1)),
            "the first producer's node is kept"
        );
        assert!(a.complete());
        assert!(a.rejected().is_empty());
    }

    #[test]
    fn invalid_and_foreign_messages_are_refused_and_change_nothing() {
        let mut a = asm();
        let mut foreign = stats(1, 0);
        foreign.run_token = 0xdead;
        let mut nan = stats(1, 0);
        nan.mean[4] = f64::NAN;
        let mut newer_plan = stats(1, 0);
        newer_plan.plan_version = 1;
        let mut far = stats(1, 0);
        far.k = N;
        for (m, field) in [
            (foreign, "run_token"),
            (nan, "mean[4]"),
            (newer_plan, "plan_version"),
            (far, "k"),
        ] {
            let Offer::Rejected(e) = a.offer_stats(&m, eval) else {
                panic!("{field}: accepted")
            };
            assert_eq!(e.field, field);
        }
        assert_eq!(a.accepted(), 0);
        assert!(
            !a.heard_from_a_producer(),
            "refused messages are no evidence"
        );
        // The ordering of producer 1 was not advanced by the refused messages.
        assert_eq!(a.offer_stats(&stats(1, 0), eval), Offer::Accepted(0));
        assert_eq!(a.rejected().len(), 4);
    }

    #[test]
    fn a_failed_evaluation_is_a_rejection_and_leaves_the_node_open() {
        let mut a = asm();
        let o = a.offer_stats(&stats(1, 0), |_| {
            Err(ContractError::new(Some(0), "cov", "not usable"))
        });
        assert!(matches!(o, Offer::Rejected(ref e) if e.field == "cov"));
        assert_eq!(a.missing()[0], 0);
        assert_eq!(a.offer_stats(&stats(2, 0), eval), Offer::Accepted(0));
    }

    #[test]
    fn only_a_producer_that_sent_data_may_end_its_stream() {
        let mut a = asm();
        assert_eq!(a.offer_end(&end(7, 0)), EndOffer::Deferred);
        assert!(!a.any_ended());
        let held = a.retry_deferred_ends();
        let [EndOffer::Rejected(e)] = held.as_slice() else {
            panic!("a stray end marker was not refused once the statistics were read")
        };
        assert_eq!(e.field, "producer_id");
        assert!(a.retry_deferred_ends().is_empty());
        let mut forged = end(1, 3);
        forged.run_token = 0xdead;
        assert!(matches!(a.offer_end(&forged), EndOffer::Rejected(_)));
        assert!(!a.any_ended());
        for k in 0..3 {
            a.offer_stats(&stats(1, k), eval);
        }
        let mut e = end(1, 4);
        e.status = EOS_ABORTED;
        assert_eq!(
            a.offer_end(&e),
            EndOffer::Ended(StreamEnd {
                producer: 1,
                data: Message::Stats,
                nodes_sent: 4,
                arrived: 3,
                rejected: 0,
                gave_up: true,
                undelivered: 0
            })
        );
        assert!(a.ended_with_gaps());
        assert_eq!(a.missing(), [3, 4, 5]);
        assert_eq!(a.first_end().unwrap().producer_id, 1);
        assert_eq!(a.rejected().len(), 2);
    }

    /// Sums of shard `shard` of 3 (30 particles: 10 each) from `producer` at node k.
    fn sums(producer: u64, shard: u64, k: u64) -> ShardSums {
        let mut m = ShardSums::zeroed();
        m.run_id = run().id.to_bytes();
        m.run_token = run().token.get();
        m.producer_id = producer;
        m.k = k;
        m.shard = shard;
        m.shard_count = 3;
        m.particles = 30;
        (m.first, m.end) = (10 * shard, 10 * shard + 10);
        m.count = 10;
        m.frac_bits = crate::messages::SUMS_FRAC_BITS;
        m.scale = [1.0; 6];
        // A distinct value per shard, to see that all three are merged once.
        m.sum[0] = 1 << shard;
        m
    }

    /// Evaluates to (k, the parts' shards in order, their summed sum[0]).
    type Merged = (u64, Vec<u64>, u64);
    fn merge(parts: &[ShardSums]) -> Result<Merged, ContractError> {
        Ok((
            parts[0].k,
            parts.iter().map(|p| p.shard).collect(),
            parts.iter().map(|p| p.sum[0]).sum(),
        ))
    }

    fn sharded() -> Assembler<Merged> {
        Assembler::sharded(run(), header(), 3)
    }

    #[test]
    fn a_node_is_merged_once_when_every_shard_delivered_it() {
        let mut a = sharded();
        // Shards arrive in any order; node 0 waits for the third.
        assert_eq!(
            a.offer_sums(&sums(12, 2, 0), merge),
            Offer::Part { shard: 2, k: 0 }
        );
        assert_eq!(
            a.offer_sums(&sums(10, 0, 0), merge),
            Offer::Part { shard: 0, k: 0 }
        );
        assert_eq!(
            a.offer_sums(&sums(10, 0, 1), merge),
            Offer::Part { shard: 0, k: 1 }
        );
        assert_eq!(a.accepted(), 0);
        assert_eq!(a.offer_sums(&sums(11, 1, 0), merge), Offer::Accepted(0));
        assert_eq!(a.result(0), Some(&(0, vec![0, 1, 2], 7)));
        for k in 1..N {
            for (p, sh) in [(10, 0), (11, 1), (12, 2)] {
                if (p, k) != (10, 1) {
                    a.offer_sums(&sums(p, sh, k), merge);
                }
            }
        }
        assert!(a.complete(), "missing {:?}", a.missing());
        assert!(a.results().all(|r| r.1 == [0, 1, 2] && r.2 == 7));
        assert!(a.shard_gaps().is_empty());
        assert_eq!(a.shard_range(1), Some((10, 20)));
        assert!(a.rejected().is_empty());
    }

    #[test]
    fn a_restarted_shard_fills_its_gap_without_double_counting() {
        let mut a = sharded();
        for k in 0..N {
            a.offer_sums(&sums(10, 0, k), merge);
            a.offer_sums(&sums(12, 2, k), merge);
        }
        // Shard 1's first producer delivers nodes 0-2, then is lost.
        for k in 0..3 {
            a.offer_sums(&sums(11, 1, k), merge);
        }
        a.shard_seen(1, Liveness::Died);
        assert_eq!(a.missing(), [3, 4, 5]);
        let gaps = a.shard_gaps();
        assert_eq!(gaps.len(), 1);
        assert_eq!(
            gaps[0],
            ShardGap {
                shard: 1,
                particles: Some((10, 20)),
                state: "died",
                missing: vec![3, 4, 5]
            }
        );
        // Its restart sends every node again: the first three are superseded.
        for k in 0..N {
            let o = a.offer_sums(&sums(21, 1, k), merge);
            if k < 3 {
                assert_eq!(o, Offer::Superseded(k as usize));
            } else {
                assert_eq!(o, Offer::Accepted(k as usize));
            }
        }
        assert!(a.complete());
        assert_eq!(a.superseded(), 3);
        assert!(a.results().all(|r| r.2 == 7), "a part counted twice");
        assert!(a.rejected().is_empty());
    }

    #[test]
    fn shard_sums_that_disagree_with_the_run_are_refused() {
        let mut a = sharded();
        a.offer_sums(&sums(10, 0, 0), merge);
        type Mutation = Box<dyn Fn(&mut ShardSums)>;
        let cases: Vec<(Mutation, &str)> = vec![
            (Box::new(|m| m.first = 11), "first"),
            (Box::new(|m| m.count = 9), "count"),
            (Box::new(|m| m.shard_count = 2), "shard_count"),
            (Box::new(|m| m.shard = 3), "shard"),
            (Box::new(|m| m.frac_bits = 30), "frac_bits"),
            (Box::new(|m| m.scale[2] = 0.0), "scale[2]"),
            (Box::new(|m| m.run_token = 1), "run_token"),
            // Beyond what 10 particles of |q| < 2^48 can sum to.
            (Box::new(|m| m.sum[1] = 1), "sum[0]"),
            (
                Box::new(|m| m.sum_outer[6 * 2 + 1] = u64::MAX),
                "sum_outer[6]",
            ),
            // Another particle count than the shards heard (a consistent range).
            (
                Box::new(|m| {
                    (m.particles, m.first, m.end, m.count) = (33, 0, 11, 11);
                }),
                "particles",
            ),
            // Producer 10 is shard 0's: it cannot send for shard 2.
            (
                Box::new(|m| {
                    (m.shard, m.first, m.end) = (2, 20, 30);
                }),
                "shard",
            ),
        ];
        for (mutate, field) in cases {
            let mut m = sums(10, 0, 1);
            mutate(&mut m);
            let Offer::Rejected(e) = a.offer_sums(&m, merge) else {
                panic!("{field}: accepted")
            };
            assert_eq!((e.k, e.field.as_str()), (Some(1), field), "{e}");
        }
        // None of them advanced the producer or filled a slot.
        assert_eq!(
            a.offer_sums(&sums(10, 0, 1), merge),
            Offer::Part { shard: 0, k: 1 }
        );
        let Offer::Rejected(d) = a.offer_sums(&sums(10, 0, 1), merge) else {
            panic!("duplicate accepted")
        };
        assert!(d.reason.starts_with("duplicate"), "{d}");
        // Every refusal is of a shard sums message, counted against producer 10.
        assert!(a.rejected().iter().all(|r| r.message == Message::Sums));
        assert_eq!(a.rejected().len(), 12);
        for k in 2..N {
            a.offer_sums(&sums(10, 0, k), merge);
        }
        let EndOffer::Ended(e) = a.offer_end(&end(10, N)) else {
            panic!("shard 0's end marker was not accepted")
        };
        assert_eq!((e.data, e.arrived, e.rejected), (Message::Sums, 18, 12));
        assert!(e.note().unwrap().contains("shard sums messages"));
        // Each kind of stream takes its own messages only.
        let mut single = asm();
        let o = single.offer_sums(&sums(10, 0, 0), |_| Ok((0, 0)));
        assert!(
            matches!(o, Offer::Rejected(ref e) if e.field == "shard"),
            "{o:?}"
        );
        let o = a.offer_stats(&stats(1, 0), |_| Ok((0, vec![], 0)));
        assert!(
            matches!(o, Offer::Rejected(ref e) if e.field == "k"),
            "{o:?}"
        );
    }

    #[test]
    fn a_shard_that_ended_or_never_came_is_named_with_its_nodes() {
        let mut a = sharded();
        for k in 0..N {
            a.offer_sums(&sums(10, 0, k), merge);
        }
        for k in 0..2 {
            a.offer_sums(&sums(11, 1, k), merge);
        }
        // Shard 0 ended complete: no gap yet (the others may still come).
        a.offer_end(&end(10, N));
        assert!(!a.ended_with_gaps());
        let mut e = end(11, 2);
        e.status = EOS_ABORTED;
        a.offer_end(&e);
        assert!(a.ended_with_gaps(), "shard 1 gave up with nodes missing");
        let gaps = a.shard_gaps();
        assert_eq!(gaps.len(), 2);
        assert_eq!((gaps[0].shard, gaps[0].state), (1, "gave up"));
        assert_eq!(gaps[0].missing, [2, 3, 4, 5]);
        assert_eq!((gaps[1].shard, gaps[1].state), (2, "never seen"));
        assert_eq!(gaps[1].missing, (0..N as usize).collect::<Vec<_>>());
        assert_eq!(gaps[1].particles, Some((20, 30)));
    }

    /// A shard's end marker read before its sums (the sums and end services read one
    /// after the other) is held, then ends that shard's stream once its sums are read;
    /// one from a producer that never sent sums is refused then.
    #[test]
    fn a_shard_end_marker_read_before_its_sums_ends_it_after_them() {
        let mut a = sharded();
        assert_eq!(a.offer_end(&end(11, N)), EndOffer::Deferred);
        assert_eq!(a.offer_end(&end(99, N)), EndOffer::Deferred);
        for k in 0..N {
            for (p, sh) in [(10, 0), (11, 1), (12, 2)] {
                a.offer_sums(&sums(p, sh, k), merge);
            }
        }
        let held = a.retry_deferred_ends();
        assert_eq!(
            held[0],
            EndOffer::Ended(StreamEnd {
                producer: 11,
                data: Message::Sums,
                nodes_sent: N,
                arrived: N,
                rejected: 0,
                gave_up: false,
                undelivered: 0
            })
        );
        assert!(
            matches!(&held[1], EndOffer::Rejected(e) if e.field == "producer_id"),
            "{:?}",
            held[1]
        );
        assert!(a.complete() && a.any_ended() && !a.ended_with_gaps());
        assert!(a.shard_gaps().is_empty());
        assert_eq!(a.rejected().len(), 1);
        assert_eq!(a.rejected()[0].message, Message::End);
        assert!(
            a.rejected()[0]
                .error
                .reason
                .contains("sent no shard sums messages"),
            "{}",
            a.rejected()[0]
        );
    }

    /// Each shard's snapshot is its share of the run's first particles: put together
    /// in shard order, whatever the arrival order, including a snapshot that comes
    /// before its producer's first sums.
    #[test]
    fn shard_snapshots_are_put_together_in_shard_order() {
        let mut a = sharded();
        let snap = |producer: u64, pts: &[SnapshotPoint]| {
            let mut h = SnapshotHeader::zeroed();
            h.run_id = run().id.to_bytes();
            h.run_token = run().token.get();
            h.producer_id = producer;
            h.k = 2;
            h.count = pts.len() as u64;
            h
        };
        let p1 = [SnapshotPoint { r: [1.0; 3] }];
        let p0 = [SnapshotPoint { r: [0.0; 3] }, SnapshotPoint { r: [0.5; 3] }];
        a.offer_sums(&sums(11, 1, 0), merge);
        a.offer_snapshot(&snap(11, &p1), &p1).unwrap();
        a.offer_snapshot(&snap(10, &p0), &p0).unwrap();
        assert_eq!(
            a.snapshots()[&2],
            vec![[1.0; 3]],
            "shard 0's is not placed yet"
        );
        a.offer_sums(&sums(10, 0, 0), merge);
        assert_eq!(a.snapshots()[&2], vec![[0.0; 3], [0.5; 3], [1.0; 3]]);
    }

    #[test]
    fn an_end_marker_read_before_its_statistics_ends_the_stream_after_them() {
        let mut a = asm();
        assert_eq!(a.offer_end(&end(1, 6)), EndOffer::Deferred);
        for k in 0..6 {
            assert_eq!(
                a.offer_stats(&stats(1, k), eval),
                Offer::Accepted(k as usize)
            );
        }
        assert_eq!(
            a.retry_deferred_ends(),
            [EndOffer::Ended(StreamEnd {
                producer: 1,
                data: Message::Stats,
                nodes_sent: 6,
                arrived: 6,
                rejected: 0,
                gave_up: false,
                undelivered: 0
            })]
        );
        assert!(a.complete() && a.any_ended() && !a.ended_with_gaps());
        assert!(a.rejected().is_empty());
    }

    #[test]
    fn snapshots_are_checked_and_kept_once_per_node() {
        let mut a = asm();
        let mut h = SnapshotHeader::zeroed();
        h.run_id = run().id.to_bytes();
        h.run_token = run().token.get();
        h.k = 2;
        h.count = 2;
        let p = [
            SnapshotPoint { r: [1.0, 2.0, 3.0] },
            SnapshotPoint { r: [4.0; 3] },
        ];
        a.offer_snapshot(&h, &p).unwrap();
        a.offer_snapshot(&h, &p[..1]).unwrap_err();
        let q = [SnapshotPoint { r: [9.0; 3] }, SnapshotPoint { r: [9.0; 3] }];
        a.offer_snapshot(&h, &q).unwrap();
        assert_eq!(a.snapshots()[&2], vec![[1.0, 2.0, 3.0], [4.0; 3]]);
        h.k = 3;
        assert_eq!(a.offer_snapshot(&h, &p).unwrap_err().field, "k");
        h.k = 2;
        h.run_token = 1;
        assert_eq!(a.offer_snapshot(&h, &p).unwrap_err().field, "run_token");
    }

    /// A stream of 6 of which one message is refused: the end marker's count agrees
    /// with what arrived, and the note says one was refused, not that one was lost.
    #[test]
    fn arrivals_and_refusals_are_counted_apart_per_producer() {
        let mut a = asm();
        for k in 0..N {
            let mut m = stats(1, k);
            if k == 2 {
                m.mean[0] = f64::NAN;
            }
            a.offer_stats(&m, eval);
        }
        let EndOffer::Ended(e) = a.offer_end(&end(1, N)) else {
            panic!("the end marker was refused")
        };
        assert_eq!((e.nodes_sent, e.arrived, e.rejected), (6, 6, 1));
        let note = e.note().unwrap();
        assert!(note.contains("6 arrived, 1 of them rejected"), "{note}");
        assert!(!note.contains("never arrived"), "{note}");
        // One lost on the way and none refused.
        let lost = StreamEnd {
            producer: 1,
            data: Message::Stats,
            nodes_sent: 6,
            arrived: 5,
            rejected: 0,
            gave_up: false,
            undelivered: 0,
        };
        let note = lost.note().unwrap();
        assert!(note.contains("5 arrived; 1 never arrived"), "{note}");
        assert!(!note.contains("rejected"), "{note}");
        let counted = StreamEnd {
            undelivered: 1,
            ..lost
        };
        let note = counted.note().unwrap();
        assert!(note.contains("lost to back-pressure"), "{note}");
    }

    /// Back-pressure: the nodes lacking from the first to the last the producer
    /// counted as undelivered, without one that arrived and was refused, one that
    /// reached this consumer (another subscriber missed it) or one never sent; none
    /// before the end marker says so.
    #[test]
    fn nodes_lost_to_backpressure_are_the_gaps_in_the_producers_undelivered_range() {
        let mut a = asm();
        for k in [0, 1, 3, 4] {
            let mut m = stats(1, k);
            if k == 3 {
                m.mean[0] = f64::NAN;
            }
            a.offer_stats(&m, eval);
        }
        assert!(a.lost_to_backpressure().is_empty(), "no end marker yet");
        let mut e = end(1, 5);
        e.status = EOS_ABORTED;
        (e.nodes_undelivered, e.first_undelivered, e.last_undelivered) = (3, 1, 3);
        let EndOffer::Ended(ended) = a.offer_end(&e) else {
            panic!("the end marker was refused")
        };
        assert_eq!(ended.undelivered, 3);
        assert_eq!(a.missing(), [2, 3, 5]);
        assert_eq!(a.lost_to_backpressure(), [2]);
    }

    /// Each refusal is kept with the kind of message it concerned.
    #[test]
    fn rejections_name_the_message_they_concern() {
        let mut a = asm();
        a.offer_stats(&stats(1, 0), eval);
        let mut h = SnapshotHeader::zeroed();
        h.run_id = run().id.to_bytes();
        h.run_token = run().token.get();
        h.k = 3;
        a.offer_snapshot(&h, &[]).unwrap_err();
        assert_eq!(a.offer_end(&end(9, 1)), EndOffer::Deferred);
        a.retry_deferred_ends();
        let mut far = stats(1, 0);
        far.k = N;
        a.offer_stats(&far, eval);
        let kinds: Vec<Message> = a.rejected().iter().map(|r| r.message).collect();
        assert_eq!(kinds, [Message::Snapshot, Message::End, Message::Stats]);
        let shown: Vec<String> = a.rejected().iter().map(|r| r.to_string()).collect();
        assert!(
            shown[0].starts_with("snapshot: node 3: field `k`"),
            "{shown:?}"
        );
        assert!(
            shown[1].starts_with("end marker: field `producer_id`"),
            "{shown:?}"
        );
        assert!(
            shown[2].starts_with("statistics message: node 6: field `k`"),
            "{shown:?}"
        );
    }
}
