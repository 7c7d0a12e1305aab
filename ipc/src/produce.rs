//! The producer's side of a stream (any truth simulator): statistics in increasing
//! node order, each node's snapshot before its statistics, one end marker; every
//! message with this run's identity and the producer's id; a count of the sends that
//! did not reach every subscriber (ipc/README.md sections 6 and 9). A shard of a run
//! ([`Producer::shard`]) sends its exact partial sums on the `shards/` services
//! instead of moments.

use crate::error::IpcError;
use crate::messages::{
    EndOfStream, NodeStats, ShardSums, SnapshotHeader, SnapshotPoint, EOS_ABORTED, EOS_COMPLETE,
};
use crate::runid::{producer_id, RunIdentity};
use crate::services::{
    leaf, EndPublisher, Endpoint, Event, Events, SnapshotPublisher, StatsPublisher, Stream,
    SumsPublisher,
};
use crate::session;

/// One producer instance of a run.
pub struct Producer<'a> {
    ep: &'a Endpoint,
    events: &'a Events,
    run: RunIdentity,
    id: u64,
    stats: Option<StatsPublisher>,
    sums: Option<SumsPublisher>,
    end: EndPublisher,
    snapshot: SnapshotPublisher,
    sent: u64,
    undelivered: u64,
    delivered_any: bool,
}

impl<'a> Producer<'a> {
    /// Open the publishers (snapshots of at most `snapshot_cap` points) with a fresh
    /// producer id.
    pub fn new(
        ep: &'a Endpoint,
        events: &'a Events,
        run: RunIdentity,
        snapshot_cap: usize,
    ) -> Result<Self, IpcError> {
        Ok(Producer {
            ep,
            events,
            run,
            id: producer_id(),
            stats: Some(ep.stats_publisher()?),
            sums: None,
            end: ep.end_publisher()?,
            snapshot: ep.snapshot_publisher(snapshot_cap)?,
            sent: 0,
            undelivered: 0,
            delivered_any: false,
        })
    }

    /// A shard's producer: sums, end marker and snapshots on the `shards/` services.
    pub fn shard(
        ep: &'a Endpoint,
        events: &'a Events,
        run: RunIdentity,
        snapshot_cap: usize,
    ) -> Result<Self, IpcError> {
        Ok(Producer {
            ep,
            events,
            run,
            id: producer_id(),
            stats: None,
            sums: Some(ep.sums_publisher()?),
            end: ep.end_publisher_of(Stream::Shards)?,
            snapshot: ep.snapshot_publisher_of(Stream::Shards, snapshot_cap)?,
            sent: 0,
            undelivered: 0,
            delivered_any: false,
        })
    }

    fn stream(&self) -> Stream {
        if self.sums.is_some() {
            Stream::Shards
        } else {
            Stream::Single
        }
    }

    pub fn id(&self) -> u64 {
        self.id
    }

    /// NodeStats sent so far.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Sends that did not reach every subscriber.
    pub fn undelivered(&self) -> u64 {
        self.undelivered
    }

    /// Whether a subscriber (the monitor) took any statistics.
    pub fn delivered_any(&self) -> bool {
        self.delivered_any
    }

    /// The particle positions of node k (before its statistics).
    pub fn send_snapshot(&self, k: u64, points: &[[f64; 3]]) -> Result<(), IpcError> {
        let service = || {
            self.ep.service(match self.stream() {
                Stream::Single => leaf::SNAPSHOT,
                Stream::Shards => leaf::SHARD_SNAPSHOT,
            })
        };
        let mut sample = self
            .snapshot
            .loan_slice_uninit(points.len())
            .map_err(|cause| IpcError::Loan {
                service: service(),
                cause,
            })?;
        *sample.user_header_mut() = SnapshotHeader {
            run_id: self.run.id.to_bytes(),
            run_token: self.run.token.get(),
            plan_version: self.run.plan_version,
            producer_id: self.id,
            k,
            count: points.len() as u64,
        };
        let sample = sample.write_from_fn(|i| SnapshotPoint { r: points[i] });
        sample.send().map_err(|cause| IpcError::Send {
            service: service(),
            cause,
        })?;
        Ok(())
    }

    /// One node's statistics: the identity fields are filled in here. A send that did
    /// not reach every subscriber is counted and returned as the error; the stream
    /// goes on.
    pub fn send_stats(&mut self, mut m: NodeStats) -> Result<(), IpcError> {
        m.run_id = self.run.id.to_bytes();
        m.run_token = self.run.token.get();
        m.plan_version = self.run.plan_version;
        m.producer_id = self.id;
        let Some(p) = &self.stats else {
            return Err(IpcError::WrongStream {
                what: "moments",
                service: self.ep.service(leaf::SHARD_SUMS),
            });
        };
        let r = p.send_copy(m);
        self.sent_one(r, leaf::STATS)
    }

    /// One node's partial sums of this shard: the identity fields are filled in
    /// here (as for [`Producer::send_stats`]).
    pub fn send_sums(&mut self, mut m: ShardSums) -> Result<(), IpcError> {
        m.run_id = self.run.id.to_bytes();
        m.run_token = self.run.token.get();
        m.plan_version = self.run.plan_version;
        m.producer_id = self.id;
        let Some(p) = &self.sums else {
            return Err(IpcError::WrongStream {
                what: "shard sums",
                service: self.ep.service(leaf::STATS),
            });
        };
        let r = p.send_copy(m);
        self.sent_one(r, leaf::SHARD_SUMS)
    }

    fn sent_one(
        &mut self,
        r: Result<usize, iceoryx2::port::SendError>,
        leaf: &str,
    ) -> Result<(), IpcError> {
        self.sent += 1;
        let r = match r {
            Ok(n) => {
                self.delivered_any |= n > 0;
                Ok(())
            }
            Err(cause) => {
                self.undelivered += 1;
                Err(IpcError::Send {
                    service: self.ep.service(leaf),
                    cause,
                })
            }
        };
        self.events.notify(Event::Stats)?;
        r
    }

    /// The end marker: `finished` false when the producer gave up.
    pub fn end(&self, finished: bool, elapsed_seconds: f64) -> Result<(), IpcError> {
        let mut e = EndOfStream::zeroed();
        e.run_id = self.run.id.to_bytes();
        e.run_token = self.run.token.get();
        e.producer_id = self.id;
        e.nodes_sent = self.sent;
        e.status = if finished { EOS_COMPLETE } else { EOS_ABORTED };
        e.elapsed_seconds = elapsed_seconds;
        let end_leaf = match self.stream() {
            Stream::Single => leaf::END,
            Stream::Shards => leaf::SHARD_END,
        };
        self.end.send_copy(e).map_err(|cause| IpcError::Send {
            service: self.ep.service(end_leaf),
            cause,
        })?;
        self.events.notify(Event::EndOfStream)
    }

    /// Deliver the history to subscribers that appeared since the last send (and,
    /// after STATS_SUBSCRIBED, wake them).
    pub fn redeliver(&self, woke: &[Event]) -> Result<(), IpcError> {
        if let Some(p) = &self.stats {
            session::update_connections(self.ep, p, leaf::STATS)?;
        }
        if let Some(p) = &self.sums {
            session::update_connections(self.ep, p, leaf::SHARD_SUMS)?;
        }
        session::update_connections(self.ep, &self.end, leaf::END)?;
        session::update_connections(self.ep, &self.snapshot, leaf::SNAPSHOT)?;
        if woke.contains(&Event::StatsSubscribed) {
            self.events.notify(Event::EndOfStream)?;
        }
        Ok(())
    }
}
