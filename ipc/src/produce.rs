//! The producer's side of a stream (any truth simulator): statistics in increasing
//! node order, each node's snapshot and particle cloud before its statistics, one
//! end marker; every
//! message with this run's identity and the producer's id; a count of the sends that
//! did not reach every subscriber, with their nodes, in the end marker (ipc/README.md
//! sections 3, 6 and 9). A statistics send that reached nobody while a subscriber is
//! connected is repeated for at most the back-pressure timeout. A shard of a run
//! ([`Producer::shard`]) sends its exact partial sums on the `shards/` services
//! instead of moments.

use crate::error::IpcError;
use crate::messages::{CloudHeader, CloudPoint};
use crate::messages::{
    EndOfStream, NodeStats, ShardSums, SnapshotHeader, SnapshotPoint, EOS_ABORTED, EOS_COMPLETE,
};
use crate::runid::{producer_id, RunIdentity};
use crate::services::CloudPublisher;
use crate::services::{
    leaf, EndPublisher, Endpoint, Event, Events, SnapshotPublisher, StatsPublisher, Stream,
    SumsPublisher, Svc,
};
use crate::session;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;

/// A slice service's port factory: its publisher's sends count the subscribers a
/// send should reach.
type SliceService<P, H> = PortFactory<Svc, [P], H>;

/// One producer instance of a run.
pub struct Producer<'a> {
    ep: &'a Endpoint,
    events: &'a Events,
    run: RunIdentity,
    id: u64,
    /// The stream's publisher and its service, opened once: the service says how
    /// many subscribers a send should have reached.
    stats: Option<(StatsPublisher, PortFactory<Svc, NodeStats, ()>)>,
    sums: Option<(SumsPublisher, PortFactory<Svc, ShardSums, ()>)>,
    end: EndPublisher,
    /// The snapshot and cloud publishers with their services, opened once (a
    /// service opened per node costs file-system lookups and a parse of its
    /// configuration): the service says how many subscribers a send should reach.
    snapshot: (
        SnapshotPublisher,
        SliceService<SnapshotPoint, SnapshotHeader>,
    ),
    cloud: Option<(CloudPublisher, SliceService<CloudPoint, CloudHeader>)>,
    sent: u64,
    /// The sends of node data that did not reach every connected subscriber.
    lost: Vec<Lost>,
    /// The nodes whose data reached every subscriber only after waiting for a full
    /// queue.
    late: Vec<u64>,
    delivered_any: bool,
}

/// A node whose statistics (or sums) did not reach every subscriber connected when
/// they were sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lost {
    pub k: u64,
    /// The subscribers the send reached (None: the send failed, e.g. the queue was
    /// still full after the back-pressure wait).
    pub reached: Option<usize>,
    /// The subscribers connected.
    pub wanted: usize,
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
            stats: Some((ep.stats_publisher()?, ep.stats_service()?)),
            sums: None,
            end: ep.end_publisher()?,
            snapshot: (
                ep.snapshot_publisher(snapshot_cap)?,
                ep.snapshot_service_of(Stream::Single)?,
            ),
            cloud: None,
            sent: 0,
            lost: Vec::new(),
            late: Vec::new(),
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
            sums: Some((ep.sums_publisher()?, ep.sums_service()?)),
            end: ep.end_publisher_of(Stream::Shards)?,
            snapshot: (
                ep.snapshot_publisher_of(Stream::Shards, snapshot_cap)?,
                ep.snapshot_service_of(Stream::Shards)?,
            ),
            cloud: None,
            sent: 0,
            lost: Vec::new(),
            late: Vec::new(),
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

    /// Send under plan version `run.plan_version` from now on (a re-plan taken up:
    /// the same producer resumes, ipc/README.md section 13).
    pub fn take_up(&mut self, run: RunIdentity) {
        self.run = run;
    }

    pub fn id(&self) -> u64 {
        self.id
    }

    /// The plan version it sends under.
    pub fn version(&self) -> u64 {
        self.run.plan_version
    }

    /// NodeStats sent so far.
    pub fn sent(&self) -> u64 {
        self.sent
    }

    /// Sends that did not reach every subscriber.
    pub fn undelivered(&self) -> u64 {
        self.lost.len() as u64
    }

    /// The nodes whose statistics (or sums) did not reach every subscriber connected
    /// when they were sent, in sending order.
    pub fn lost(&self) -> &[Lost] {
        &self.lost
    }

    /// The nodes whose statistics (or sums) reached every subscriber only after
    /// waiting for a full queue, in sending order.
    pub fn late(&self) -> &[u64] {
        &self.late
    }

    /// Whether a subscriber (the monitor) took any statistics.
    pub fn delivered_any(&self) -> bool {
        self.delivered_any
    }

    /// The particle positions of node k (before its statistics), sent again until
    /// every subscriber has it (`send_until_all_have`).
    pub fn send_snapshot(&self, k: u64, points: &[[f64; 3]]) -> Result<(), IpcError> {
        let stream = self.stream();
        let service = || self.ep.service(stream.snapshot_leaf());
        let (publisher, factory) = &self.snapshot;
        let send_once = || {
            let mut sample =
                publisher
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
            })
        };
        let subscribers = || Ok(factory.dynamic_config().number_of_subscribers());
        send_until_all_have(service, subscribers, send_once)
    }

    /// Open the cloud publisher, for clouds of at most `cap` particles (with twins).
    pub fn open_clouds(&mut self, cap: usize) -> Result<(), IpcError> {
        let publisher = self.ep.cloud_publisher(2 * cap.max(1))?;
        self.cloud = Some((publisher, self.ep.cloud_service()?));
        Ok(())
    }

    /// The 6-D states of node k's first particles and, when there is one, their twin
    /// cloud (the same length; before node k's statistics). Without
    /// [`Producer::open_clouds`] this is an error. Sent again until every subscriber
    /// has it (`send_until_all_have`). The states are written straight into the
    /// loaned shared memory.
    pub fn send_cloud<P: Copy + Into<[f64; 6]>>(
        &self,
        k: u64,
        states: &[P],
        twin: Option<&[P]>,
    ) -> Result<(), IpcError> {
        let service = || self.ep.service(leaf::CLOUD);
        let (publisher, factory) = self
            .cloud
            .as_ref()
            .ok_or_else(|| IpcError::NotOpen { service: service() })?;
        let n = states.len();
        let twin = twin.filter(|t| t.len() == n);
        let len = n * if twin.is_some() { 2 } else { 1 };
        let send_once = || {
            let mut sample = publisher
                .loan_slice_uninit(len)
                .map_err(|cause| IpcError::Loan {
                    service: service(),
                    cause,
                })?;
            *sample.user_header_mut() = CloudHeader {
                run_id: self.run.id.to_bytes(),
                run_token: self.run.token.get(),
                plan_version: self.run.plan_version,
                producer_id: self.id,
                k,
                count: n as u64,
                twin: u64::from(twin.is_some()),
            };
            let sample = sample.write_from_fn(|i| CloudPoint {
                x: match twin {
                    Some(t) if i >= n => t[i - n].into(),
                    _ => states[i].into(),
                },
            });
            sample.send().map_err(|cause| IpcError::Send {
                service: service(),
                cause,
            })
        };
        let subscribers = || Ok(factory.dynamic_config().number_of_subscribers());
        send_until_all_have(service, subscribers, send_once)
    }

    /// One node's statistics: the identity fields are filled in here. A send that did
    /// not reach every subscriber is counted and returned as the error; the stream
    /// goes on.
    pub fn send_stats(&mut self, mut m: NodeStats) -> Result<(), IpcError> {
        m.run_id = self.run.id.to_bytes();
        m.run_token = self.run.token.get();
        m.plan_version = self.run.plan_version;
        m.producer_id = self.id;
        let Some((p, service)) = &self.stats else {
            return Err(IpcError::WrongStream {
                what: "moments",
                service: self.ep.service(leaf::SHARD_SUMS),
            });
        };
        let (r, connected, waited) = send_while_none_took(
            || p.send_copy(m),
            || service.dynamic_config().number_of_subscribers(),
        );
        self.sent_one(m.k, r, connected, waited, leaf::STATS)
    }

    /// One node's partial sums of this shard: the identity fields are filled in
    /// here (as for [`Producer::send_stats`]).
    pub fn send_sums(&mut self, mut m: ShardSums) -> Result<(), IpcError> {
        m.run_id = self.run.id.to_bytes();
        m.run_token = self.run.token.get();
        m.plan_version = self.run.plan_version;
        m.producer_id = self.id;
        let Some((p, service)) = &self.sums else {
            return Err(IpcError::WrongStream {
                what: "shard sums",
                service: self.ep.service(leaf::STATS),
            });
        };
        let (r, connected, waited) = send_while_none_took(
            || p.send_copy(m),
            || service.dynamic_config().number_of_subscribers(),
        );
        self.sent_one(m.k, r, connected, waited, leaf::SHARD_SUMS)
    }

    /// Node k's data sent with outcome `r`, `connected` subscribers connected after
    /// the send, `waited` whether it waited for a full queue: counted as lost unless
    /// it reached them all, as late when it reached them after a wait.
    fn sent_one(
        &mut self,
        k: u64,
        r: Result<usize, iceoryx2::port::SendError>,
        connected: usize,
        waited: bool,
        leaf: &str,
    ) -> Result<(), IpcError> {
        self.sent += 1;
        let r = delivery(r, connected);
        match &r {
            Ok(n) => {
                self.delivered_any |= *n > 0;
                if waited {
                    self.late.push(k);
                }
            }
            Err(why) => {
                let reached = match why {
                    Undelivered::Short { reached, .. } => Some(*reached),
                    Undelivered::Failed(_) => None,
                };
                self.delivered_any |= reached.is_some_and(|n| n > 0);
                self.lost.push(Lost {
                    k,
                    reached,
                    wanted: connected,
                });
            }
        }
        let r = r.map_err(|e| e.on(self.ep.service(leaf)));
        let r = r.map(|_| ());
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
        e.nodes_undelivered = self.undelivered();
        // A re-plan resumes at an earlier node: the range is over all of them.
        let ks = self.lost.iter().map(|l| l.k);
        if let (Some(first), Some(last)) = (ks.clone().min(), ks.max()) {
            (e.first_undelivered, e.last_undelivered) = (first, last);
        }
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
        if let Some((p, _)) = &self.stats {
            session::update_connections(self.ep, p, leaf::STATS)?;
        }
        if let Some((p, _)) = &self.sums {
            session::update_connections(self.ep, p, leaf::SHARD_SUMS)?;
        }
        session::update_connections(self.ep, &self.end, leaf::END)?;
        session::update_connections(self.ep, &self.snapshot.0, leaf::SNAPSHOT)?;
        if let Some(c) = &self.cloud {
            session::update_connections(self.ep, &c.0, leaf::CLOUD)?;
        }
        if woke.contains(&Event::StatsSubscribed) {
            self.events.notify(Event::EndOfStream)?;
        }
        Ok(())
    }
}

/// The undelivered nodes `lost` as ranges per outcome, e.g. "nodes 1024-1999 reached
/// 1 of 2 subscribers"; None when there are none.
pub fn lost_ranges(lost: &[Lost]) -> Option<String> {
    let mut outcomes: Vec<(Option<usize>, usize)> =
        lost.iter().map(|l| (l.reached, l.wanted)).collect();
    outcomes.sort_unstable();
    outcomes.dedup();
    let parts: Vec<String> = outcomes
        .into_iter()
        .map(|(reached, wanted)| {
            let mut ks: Vec<usize> = lost
                .iter()
                .filter(|l| (l.reached, l.wanted) == (reached, wanted))
                .map(|l| l.k as usize)
                .collect();
            ks.sort_unstable();
            ks.dedup();
            let nodes = match ks.len() {
                1 => "node",
                _ => "nodes",
            };
            let ks = crate::collect::ranges(&ks);
            match reached {
                Some(r) => format!("{nodes} {ks} reached {r} of {wanted} subscribers"),
                None => format!(
                    "{nodes} {ks} reached fewer than {wanted} subscribers (the send failed)"
                ),
            }
        })
        .collect();
    (!parts.is_empty()).then(|| parts.join("; "))
}

/// Send with `send_once` again while it reached no subscriber although some are
/// connected, for at most the back-pressure timeout: iceoryx2 0.10 skips without
/// waiting, and reports success, a subscriber whose queue is full while that
/// subscriber has not taken up the connection yet (it does so when it next receives:
/// a stopped or busy monitor); the back-pressure handler applies only once both ends
/// are connected. A send that reached some but not all is not repeated: a subscriber
/// that has the node would see a duplicate. The outcome, the subscribers connected
/// after it, and whether it waited.
fn send_while_none_took(
    send_once: impl Fn() -> Result<usize, iceoryx2::port::SendError>,
    connected: impl Fn() -> usize,
) -> (Result<usize, iceoryx2::port::SendError>, usize, bool) {
    let started = std::time::Instant::now();
    let mut waited = false;
    loop {
        let r = send_once();
        let wanted = connected();
        let none_took = matches!(r, Ok(0)) && wanted > 0;
        if !none_took || started.elapsed() >= crate::services::qos::BACKPRESSURE_TIMEOUT {
            return (r, wanted, waited);
        }
        waited = true;
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
}

/// Why one data send did not reach every subscriber, before the service is named.
#[derive(Debug)]
enum Undelivered {
    Failed(iceoryx2::port::SendError),
    Short { reached: usize, wanted: usize },
}

impl Undelivered {
    fn on(self, service: String) -> IpcError {
        match self {
            Undelivered::Failed(cause) => IpcError::Send { service, cause },
            Undelivered::Short { reached, wanted } => IpcError::Undelivered {
                service,
                reached,
                wanted,
            },
        }
    }
}

/// The subscribers a send reached, or why it did not reach all `connected`: iceoryx2
/// returns success with the number reached when it drops a sample for a subscriber
/// that cannot take it (a closed or disconnected channel), so success alone is not
/// delivery.
fn delivery(
    r: Result<usize, iceoryx2::port::SendError>,
    connected: usize,
) -> Result<usize, Undelivered> {
    match r {
        Ok(n) if n >= connected => Ok(n),
        Ok(n) => Err(Undelivered::Short {
            reached: n,
            wanted: connected,
        }),
        Err(cause) => Err(Undelivered::Failed(cause)),
    }
}

/// Send with `send_once` (which returns the subscribers it reached) until it reached
/// all `subscribers()`, for at most the backpressure timeout. iceoryx2 skips, without
/// an error, a subscriber whose queue of samples not yet handed back is full (a burst
/// of large samples); a repeat reaching a subscriber that already had the sample is
/// ignored there (the consumer keeps the first per node).
fn send_until_all_have(
    service: impl Fn() -> String,
    subscribers: impl Fn() -> Result<usize, IpcError>,
    send_once: impl Fn() -> Result<usize, IpcError>,
) -> Result<(), IpcError> {
    let started = std::time::Instant::now();
    loop {
        let reached = send_once()?;
        let wanted = subscribers()?;
        if reached >= wanted {
            return Ok(());
        }
        if started.elapsed() >= crate::services::qos::BACKPRESSURE_TIMEOUT {
            return Err(IpcError::Undelivered {
                service: service(),
                reached,
                wanted,
            });
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ranges are grouped by outcome and sorted by node, whatever the sending
    /// order (a re-plan resends earlier nodes).
    #[test]
    fn lost_nodes_are_named_as_ranges_per_outcome() {
        assert_eq!(lost_ranges(&[]), None);
        let l = |k, reached, wanted| Lost { k, reached, wanted };
        let mut lost: Vec<Lost> = (1024..2000).map(|k| l(k, Some(1), 2)).collect();
        assert_eq!(
            lost_ranges(&lost).unwrap(),
            "nodes 1024-1999 reached 1 of 2 subscribers"
        );
        lost.extend([
            l(7, None, 1),
            l(3, Some(1), 2),
            l(5, None, 1),
            l(6, None, 1),
        ]);
        assert_eq!(
            lost_ranges(&lost).unwrap(),
            "nodes 5-7 reached fewer than 1 subscribers (the send failed); \
             nodes 3, 1024-1999 reached 1 of 2 subscribers"
        );
        assert_eq!(
            lost_ranges(&[l(9, Some(0), 1)]).unwrap(),
            "node 9 reached 0 of 1 subscribers"
        );
    }

    /// A send is delivered only when it reached every connected subscriber: fewer
    /// (with success from iceoryx2) and a failure are both lost; none connected is
    /// not a loss (the history holds the sample for a late subscriber).
    #[test]
    fn a_send_that_reached_fewer_subscribers_than_connected_is_lost() {
        assert!(matches!(delivery(Ok(1), 1), Ok(1)));
        assert!(matches!(delivery(Ok(2), 1), Ok(2)));
        assert!(matches!(delivery(Ok(0), 0), Ok(0)));
        assert!(matches!(
            delivery(Ok(0), 1),
            Err(Undelivered::Short {
                reached: 0,
                wanted: 1
            })
        ));
        assert!(matches!(
            delivery(Ok(1), 2),
            Err(Undelivered::Short {
                reached: 1,
                wanted: 2
            })
        ));
        let failed = delivery(Err(iceoryx2::port::SendError::UnableToDeliver), 1);
        let e = failed.unwrap_err().on("klguard/r/stats".into());
        assert!(e.to_string().contains("klguard/r/stats"), "{e}");
        let short = delivery(Ok(0), 1).unwrap_err().on("klguard/r/stats".into());
        assert_eq!(
            short.to_string(),
            "send on klguard/r/stats: reached 0 of 1 subscribers"
        );
    }
}
