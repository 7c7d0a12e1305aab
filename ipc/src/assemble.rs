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

use std::collections::{BTreeMap, HashMap};

use crate::error::ContractError;
use crate::messages::EOS_ABORTED;
use crate::messages::{EndOfStream, NodeStats, PlanHeader, SnapshotHeader, SnapshotPoint};
use crate::runid::RunIdentity;
use crate::validate;

/// What became of one NodeStats.
#[derive(Debug, Clone, PartialEq)]
pub enum Offer {
    /// New node, evaluated: its result is [`Assembler::result`]`(k)`.
    Accepted(usize),
    /// A node already accepted, repeated by another producer (kept once).
    Superseded(usize),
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
    /// What the producer says it sent.
    pub nodes_sent: u64,
    /// Statistics messages with its producer id that arrived, valid or not.
    pub arrived: u64,
    /// Of those, the ones refused (invalid, duplicate, out of order, not evaluable).
    pub rejected: u64,
    /// Its end marker says it gave up (status 1).
    pub gave_up: bool,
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
            "producer {} says it sent {} statistics messages: {} arrived",
            self.producer, self.nodes_sent, self.arrived
        );
        if self.rejected > 0 {
            s += &format!(", {} of them rejected (see above)", self.rejected);
        }
        if lost > 0 {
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
    Snapshot,
    End,
    Cloud,
}

impl Message {
    /// As the logs and report.json name it.
    pub fn name(self) -> &'static str {
        match self {
            Message::Stats => "statistics message",
            Message::Snapshot => "snapshot",
            Message::End => "end marker",
            Message::Cloud => "particle cloud",
        }
    }

    /// The plural of [`Message::name`].
    pub fn plural(self) -> &'static str {
        match self {
            Message::Stats => "statistics messages",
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
    last_k: HashMap<u64, u64>,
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
            valid_from: HashMap::new(),
            arrived_from: HashMap::new(),
            rejected_from: HashMap::new(),
            ended: HashMap::new(),
            deferred_ends: Vec::new(),
            first_end: None,
            superseded: 0,
            rejected: Vec::new(),
            snapshots: BTreeMap::new(),
        }
    }

    fn reject(&mut self, message: Message, error: ContractError) -> ContractError {
        self.rejected.push(Rejection {
            message,
            error: error.clone(),
        });
        error
    }

    fn reject_stats(&mut self, producer: u64, e: ContractError) -> Offer {
        *self.rejected_from.entry(producer).or_default() += 1;
        Offer::Rejected(self.reject(Message::Stats, e))
    }

    /// One NodeStats: validate, order, evaluate (with `evaluate`) if new.
    pub fn offer_stats(
        &mut self,
        m: &NodeStats,
        evaluate: impl FnOnce(&NodeStats) -> Result<V, ContractError>,
    ) -> Offer {
        *self.arrived_from.entry(m.producer_id).or_default() += 1;
        if let Err(e) = validate::check_stats(m, &self.run, self.results.len() as u64) {
            return self.reject_stats(m.producer_id, e);
        }
        *self.valid_from.entry(m.producer_id).or_default() += 1;
        let k = m.k as usize;
        if let Some(&last) = self.last_k.get(&m.producer_id) {
            if m.k <= last {
                let reason = if self.results[k].is_some() {
                    format!(
                        "duplicate: node {k} already received from producer {}",
                        m.producer_id
                    )
                } else {
                    format!(
                        "out of order: node {k} after node {last} from producer {}",
                        m.producer_id
                    )
                };
                return self
                    .reject_stats(m.producer_id, ContractError::new(Some(m.k), "k", reason));
            }
        }
        self.last_k.insert(m.producer_id, m.k);
        if self.results[k].is_some() {
            self.superseded += 1;
            return Offer::Superseded(k);
        }
        match evaluate(m) {
            Ok(v) => {
                self.results[k] = Some(v);
                Offer::Accepted(k)
            }
            Err(e) => self.reject_stats(m.producer_id, e),
        }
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
                            "producer {} sent no statistics to this run: it cannot end a stream",
                            e.producer_id
                        ),
                    );
                    EndOffer::Rejected(self.reject(Message::End, err))
                }
            })
            .collect()
    }

    fn end_stream(&mut self, e: &EndOfStream) -> EndOffer {
        self.first_end.get_or_insert(*e);
        self.ended.insert(e.producer_id, *e);
        let count = |m: &HashMap<u64, u64>| m.get(&e.producer_id).copied().unwrap_or(0);
        EndOffer::Ended(StreamEnd {
            producer: e.producer_id,
            nodes_sent: e.nodes_sent,
            arrived: count(&self.arrived_from),
            rejected: count(&self.rejected_from),
            gave_up: e.status == EOS_ABORTED,
        })
    }

    /// One snapshot; the first valid one per node is kept.
    pub fn offer_snapshot(
        &mut self,
        h: &SnapshotHeader,
        points: &[SnapshotPoint],
    ) -> Result<(), ContractError> {
        if let Err(e) = validate::check_snapshot(h, points, &self.run, &self.header) {
            return Err(self.reject(Message::Snapshot, e));
        }
        self.snapshots
            .entry(h.k)
            .or_insert_with(|| points.iter().map(|p| p.r).collect());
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
        self.accepted() == self.results.len()
    }

    /// Nodes not accepted (yet).
    pub fn missing(&self) -> Vec<usize> {
        (0..self.results.len())
            .filter(|&k| self.results[k].is_none())
            .collect()
    }

    /// A producer that sent data ended its stream, and nodes are missing.
    pub fn ended_with_gaps(&self) -> bool {
        !self.ended.is_empty() && !self.complete()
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

    pub fn snapshots(&self) -> &BTreeMap<u64, Vec<[f64; 3]>> {
        &self.snapshots
    }

    /// The accepted results in node order.
    pub fn results(&self) -> impl Iterator<Item = &V> {
        self.results.iter().flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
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
                nodes_sent: 4,
                arrived: 3,
                rejected: 0,
                gave_up: true
            })
        );
        assert!(a.ended_with_gaps());
        assert_eq!(a.missing(), [3, 4, 5]);
        assert_eq!(a.first_end().unwrap().producer_id, 1);
        assert_eq!(a.rejected().len(), 2);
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
                nodes_sent: 6,
                arrived: 6,
                rejected: 0,
                gave_up: false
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
            nodes_sent: 6,
            arrived: 5,
            rejected: 0,
            gave_up: false,
        };
        let note = lost.note().unwrap();
        assert!(note.contains("5 arrived; 1 never arrived"), "{note}");
        assert!(!note.contains("rejected"), "{note}");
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
