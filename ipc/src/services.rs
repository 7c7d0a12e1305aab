//! Service names, node names, event ids and the QoS of every service, defined once:
//! every klguard process opens its services through [`Endpoint`], so no two programs
//! can disagree about a history size or a buffer by accident.
//!
//! Services of a run (all under `klguard/<run-id>/`):
//!
//! | service   | pattern | payload                        | publisher  |
//! |-----------|---------|--------------------------------|------------|
//! | `plan`    | pub/sub | `[PlanNode]` + `PlanHeader` hdr | guidance   |
//! | `stats`   | pub/sub | `NodeStats`                    | truth      |
//! | `end`     | pub/sub | `EndOfStream`                  | truth      |
//! | `verdict` | pub/sub | `Verdict`                      | monitor    |
//! | `snapshot`| pub/sub | `[SnapshotPoint]` + `SnapshotHeader` | truth |
//! | `cloud`   | pub/sub | `[CloudPoint]` + `CloudHeader` | truth (optional) |
//! | `control` | pub/sub | `Control`                      | monitor    |
//! | `events`  | event   | [`Event`] ids                  | everybody  |
//! | `claim/<role>` | event | none: its existence is the claim ([`crate::claim`]) | the role's process |
//! | `shards/sums` | pub/sub | `ShardSums` | truth shards |
//! | `shards/end` | pub/sub | `EndOfStream` | truth shards |
//! | `shards/snapshot` | pub/sub | `[SnapshotPoint]` + `SnapshotHeader` | truth shards |
//!
//! A sharded run's truth processes publish on the `shards/` services, whose publisher
//! and node limits allow [`crate::shard::MAX_SHARDS`] shards (the single-producer
//! services keep the limits external simulators open them with). A shard's node is
//! `klguard/<run-id>/truth/shard-<i>` ([`Endpoint::new_instance`]).
//!
//! Liveness: each process names its iceoryx2 node `klguard/<run-id>/<role>`; peers
//! find it with `Node::list` and see it Alive or Dead (a SIGKILLed process is Dead:
//! its monitoring token is gone). Whoever finds a dead node of its run removes its
//! stale resources, which also emits [`Event::PeerDied`] to every listener.

use core::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::{event as ev_factory, publish_subscribe as ps_factory};

use crate::error::IpcError;
use crate::messages::{
    role_code, Control, EndOfStream, NodeStats, PlanHeader, PlanNode, ShardSums, SnapshotHeader,
    SnapshotPoint, Verdict, MAX_SNAPSHOTS,
};
use crate::messages::{CloudHeader, CloudPoint};
use crate::runid::RunId;
use crate::settings::{self, EventSpec, PubSubSpec, TypeSpec};

/// The iceoryx2 service variant every klguard process uses (inter-process, shared
/// memory, ports confined to the thread that made them).
pub type Svc = ipc::Service;

/// Service leaf names under `klguard/<run-id>/`.
pub mod leaf {
    pub const PLAN: &str = "plan";
    pub const STATS: &str = "stats";
    pub const END: &str = "end";
    pub const VERDICT: &str = "verdict";
    pub const SNAPSHOT: &str = "snapshot";
    pub const CLOUD: &str = "cloud";
    pub const CONTROL: &str = "control";
    pub const EVENTS: &str = "events";
    /// Prefix of the claim services, `claim/<role>`.
    pub const CLAIM: &str = "claim";
    /// The shards' partial sums, end markers and snapshots.
    pub const SHARD_SUMS: &str = "shards/sums";
    pub const SHARD_END: &str = "shards/end";
    pub const SHARD_SNAPSHOT: &str = "shards/snapshot";
}

/// `klguard/<run-id>/<leaf>`.
pub fn service_name(run: &RunId, leaf: &str) -> String {
    format!("klguard/{run}/{leaf}")
}

/// The roles of a run; a process's node is named `klguard/<run-id>/<role>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    Guidance,
    Truth,
    Monitor,
    Launcher,
    /// The relay that joins a run's hosts (klguard-relay): on the main host it stands
    /// for the remote shards, on a shard host for guidance and the monitor.
    Relay,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Guidance => "guidance",
            Role::Truth => "truth",
            Role::Monitor => "monitor",
            Role::Launcher => "launcher",
            Role::Relay => "relay",
        }
    }

    /// The program that plays this role in a klguard run (for messages).
    pub fn program(self) -> &'static str {
        match self {
            Role::Guidance => "klguard-guidance",
            Role::Truth => "the truth simulator",
            Role::Monitor => "klguard-monitor",
            Role::Launcher => "klguard run",
            Role::Relay => "klguard-relay",
        }
    }

    /// The wire code of `Control::sender`.
    pub fn code(self) -> u64 {
        match self {
            Role::Guidance => role_code::GUIDANCE,
            Role::Truth => role_code::TRUTH,
            Role::Monitor => role_code::MONITOR,
            Role::Launcher => role_code::LAUNCHER,
            Role::Relay => role_code::RELAY,
        }
    }

    /// The event a process of this role sends when it gives up.
    pub fn failed_event(self) -> Option<Event> {
        match self {
            Role::Guidance => Some(Event::GuidanceFailed),
            Role::Truth => Some(Event::TruthFailed),
            Role::Monitor => Some(Event::MonitorFailed),
            Role::Launcher | Role::Relay => None,
        }
    }
}

/// `klguard/<run-id>/<role>`. External producers may append `/<anything>`.
pub fn node_name(run: &RunId, role: Role) -> String {
    format!("klguard/{run}/{}", role.as_str())
}

/// `klguard/<run-id>/<role>/<instance>`: one of several processes of a role (a shard).
pub fn instance_node_name(run: &RunId, role: Role, instance: &str) -> String {
    format!("{}/{instance}", node_name(run, role))
}

/// The event ids on `klguard/<run-id>/events`. An event only says "look": every
/// waiter re-checks its subscribers and peers after any wake-up and takes its
/// decisions from token-bearing messages and from liveness (events carry no sender,
/// so a stray or forged one must not decide anything). A lost or merged notification
/// costs latency, never data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(usize)]
pub enum Event {
    /// Guidance published (or re-delivered) the plan.
    PlanPublished = 1,
    /// A plan subscriber was created: guidance delivers the history to it.
    PlanRequest = 2,
    /// The monitor's stats subscriber exists: a producer that already sent delivers
    /// its history.
    StatsSubscribed = 3,
    /// A producer sent NodeStats.
    Stats = 4,
    /// A producer sent EndOfStream (or re-delivered its history).
    EndOfStream = 5,
    /// The monitor published a verdict.
    Verdict = 6,
    /// The monitor published its RUN_OVER control message.
    RunOver = 7,
    /// iceoryx2: a notifier's process died and its resources were cleaned.
    PeerDied = 8,
    /// Guidance is giving up: look at its liveness now.
    GuidanceFailed = 9,
    /// The truth simulator is giving up: look at its liveness now.
    TruthFailed = 10,
    /// The monitor is giving up: look at its liveness now.
    MonitorFailed = 11,
}

impl Event {
    /// Largest event id of the service (room for more events without a new layout).
    pub const MAX: usize = 15;

    pub const ALL: [Event; 11] = [
        Event::PlanPublished,
        Event::PlanRequest,
        Event::StatsSubscribed,
        Event::Stats,
        Event::EndOfStream,
        Event::Verdict,
        Event::RunOver,
        Event::PeerDied,
        Event::GuidanceFailed,
        Event::TruthFailed,
        Event::MonitorFailed,
    ];

    /// The contract's name (ipc/README.md section 5).
    pub fn name(self) -> &'static str {
        match self {
            Event::PlanPublished => "PLAN_PUBLISHED",
            Event::PlanRequest => "PLAN_REQUEST",
            Event::StatsSubscribed => "STATS_SUBSCRIBED",
            Event::Stats => "STATS",
            Event::EndOfStream => "END_OF_STREAM",
            Event::Verdict => "VERDICT",
            Event::RunOver => "RUN_OVER",
            Event::PeerDied => "PEER_DIED",
            Event::GuidanceFailed => "GUIDANCE_FAILED",
            Event::TruthFailed => "TRUTH_FAILED",
            Event::MonitorFailed => "MONITOR_FAILED",
        }
    }
}

impl From<Event> for EventId {
    fn from(e: Event) -> EventId {
        EventId::new(e as usize)
    }
}

impl TryFrom<EventId> for Event {
    /// An id the contract does not define.
    type Error = EventId;
    fn try_from(id: EventId) -> Result<Event, EventId> {
        Event::ALL
            .into_iter()
            .find(|e| *e as usize == id.as_value())
            .ok_or(id)
    }
}

/// QoS of every service. History and buffers are sized so that a run of up to
/// [`qos::STREAM_DEPTH`] nodes never needs backpressure; beyond that a full
/// subscriber queue makes the publisher retry for at most [`qos::BACKPRESSURE_TIMEOUT`]
/// and then fail the send (it never blocks for ever on a dead subscriber).
pub mod qos {
    use core::time::Duration;

    /// Plan: every version a run may publish (the first plan and its re-plans), so
    /// that a late subscriber gets the whole chain in order; overflow replaces the
    /// oldest (safe overflow), never blocks.
    pub const PLAN_HISTORY: usize = crate::versions::MAX_REPLANS as usize + 1;
    pub const PLAN_BUFFER: usize = PLAN_HISTORY;
    /// Stats and verdict streams: history and subscriber buffer depth.
    pub const STREAM_DEPTH: usize = 1024;
    /// End-of-stream markers kept for late subscribers.
    pub const END_DEPTH: usize = 8;
    /// Snapshots kept for late subscribers (all a plan may ask for).
    pub const SNAPSHOT_DEPTH: usize = super::MAX_SNAPSHOTS;
    /// Clouds kept for late subscribers, and the subscriber's queue: a cloud is up to
    /// 6 MB, so a run's clouds are not kept in shared memory; the monitor copies
    /// each one out as it arrives (ipc/README.md section 12).
    pub const CLOUD_DEPTH: usize = 16;
    /// Subscribers of the cloud service (the monitor, and one more reader).
    pub const CLOUD_SUBSCRIBERS: usize = 2;
    /// Control messages kept for late subscribers; overflow replaces the oldest.
    pub const CONTROL_DEPTH: usize = 8;
    pub const MAX_PUBLISHERS: usize = 4;
    pub const MAX_SUBSCRIBERS: usize = 4;
    pub const MAX_NODES: usize = 16;
    pub const MAX_NOTIFIERS: usize = 16;
    pub const MAX_LISTENERS: usize = 16;
    /// Publishers and nodes of the `shards/` services: every shard, with room for
    /// restarted ones while a dead one's port is being cleaned.
    pub const SHARD_PUBLISHERS: usize = 2 * crate::shard::MAX_SHARDS as usize;
    pub const SHARD_NODES: usize = SHARD_PUBLISHERS + 8;
    /// Subscribers and nodes of the services every process of a run reads (plan,
    /// control): every shard, beside guidance, the monitor, the launcher and a relay.
    pub const RUN_WIDE_SUBSCRIBERS: usize = crate::shard::MAX_SHARDS as usize + 4;
    pub const RUN_WIDE_NODES: usize = SHARD_NODES;
    /// How long a publisher retries into a full subscriber queue before dropping the
    /// sample for that subscriber and reporting the failure.
    pub const BACKPRESSURE_TIMEOUT: Duration = Duration::from_secs(2);
    /// Interval of liveness checks while waiting.
    pub const LIVENESS_PERIOD: Duration = Duration::from_millis(250);
    /// A subscriber repeats its announcement (PLAN_REQUEST, STATS_SUBSCRIBED) this
    /// often until data arrives, in case the publisher's listener did not exist yet.
    pub const REANNOUNCE: Duration = Duration::from_millis(500);
}

/// The contract's settings of every service, from which each is opened (and against
/// which an existing one is compared when an open fails).
pub mod spec {
    use super::*;

    fn pubsub(
        payload: TypeSpec,
        user_header: TypeSpec,
        depth: usize,
        safe_overflow: bool,
    ) -> PubSubSpec {
        PubSubSpec {
            payload,
            user_header,
            history: depth,
            buffer: depth,
            safe_overflow,
            max_publishers: qos::MAX_PUBLISHERS,
            max_subscribers: qos::MAX_SUBSCRIBERS,
            max_nodes: qos::MAX_NODES,
        }
    }

    /// `plan`: one sample per plan version, every version kept.
    pub fn plan() -> PubSubSpec {
        PubSubSpec {
            buffer: qos::PLAN_BUFFER,
            max_subscribers: qos::RUN_WIDE_SUBSCRIBERS,
            max_nodes: qos::RUN_WIDE_NODES,
            ..pubsub(
                TypeSpec::slice_of::<PlanNode>(),
                TypeSpec::of::<PlanHeader>(),
                qos::PLAN_HISTORY,
                true,
            )
        }
    }

    /// A stream of `T` without a user header, `depth` deep.
    pub fn stream<T: ZeroCopySend>(depth: usize, safe_overflow: bool) -> PubSubSpec {
        pubsub(
            TypeSpec::of::<T>(),
            TypeSpec::of::<()>(),
            depth,
            safe_overflow,
        )
    }

    pub fn stats() -> PubSubSpec {
        stream::<NodeStats>(qos::STREAM_DEPTH, false)
    }
    pub fn end() -> PubSubSpec {
        stream::<EndOfStream>(qos::END_DEPTH, false)
    }
    pub fn verdict() -> PubSubSpec {
        stream::<Verdict>(qos::STREAM_DEPTH, false)
    }
    /// `control`: the oldest is replaced when full.
    pub fn control() -> PubSubSpec {
        PubSubSpec {
            max_subscribers: qos::RUN_WIDE_SUBSCRIBERS,
            max_nodes: qos::RUN_WIDE_NODES,
            ..stream::<Control>(qos::CONTROL_DEPTH, true)
        }
    }

    /// `snapshot`: a slice of positions per sample.
    pub fn snapshot() -> PubSubSpec {
        pubsub(
            TypeSpec::slice_of::<SnapshotPoint>(),
            TypeSpec::of::<SnapshotHeader>(),
            qos::SNAPSHOT_DEPTH,
            false,
        )
    }

    /// A `shards/` service: `base` with the publisher and node limits of every shard
    /// (and restarted ones).
    fn sharded(base: PubSubSpec) -> PubSubSpec {
        PubSubSpec {
            max_publishers: qos::SHARD_PUBLISHERS,
            max_nodes: qos::SHARD_NODES,
            ..base
        }
    }

    /// `shards/sums`: the shards' exact partial sums.
    pub fn shard_sums() -> PubSubSpec {
        sharded(stream::<ShardSums>(qos::STREAM_DEPTH, false))
    }
    /// `shards/end`: the shards' end markers.
    pub fn shard_end() -> PubSubSpec {
        sharded(end())
    }
    /// `shards/snapshot`: the shards' snapshots.
    pub fn shard_snapshot() -> PubSubSpec {
        sharded(snapshot())
    }

    /// `events`: no notifier created or dropped events, no deadline; PEER_DIED when
    /// a dead notifier is cleaned up.
    pub fn events() -> EventSpec {
        EventSpec {
            event_id_max: Event::MAX,
            max_notifiers: qos::MAX_NOTIFIERS,
            max_listeners: qos::MAX_LISTENERS,
            max_nodes: qos::MAX_NODES,
            notifier_created: None,
            notifier_dropped: None,
            notifier_dead: Some(Event::PeerDied as usize),
            deadline: None,
        }
    }
}

/// A publish-subscribe builder with the QoS of `spec` (its types are the builder's).
pub(crate) fn with_spec<P, H>(b: PubSubBuilder<P, H>, spec: &PubSubSpec) -> PubSubBuilder<P, H>
where
    P: core::fmt::Debug + IceoryxSend + ?Sized,
    H: core::fmt::Debug + ZeroCopySend,
{
    b.history_size(spec.history)
        .subscriber_max_buffer_size(spec.buffer)
        .enable_safe_overflow(spec.safe_overflow)
        .max_publishers(spec.max_publishers)
        .max_subscribers(spec.max_subscribers)
        .max_nodes(spec.max_nodes)
}

type PubSubBuilder<P, H> = iceoryx2::service::builder::publish_subscribe::Builder<P, H, Svc>;

/// What `Node::list` says about the nodes of one role in this run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PeerState {
    pub alive: usize,
    pub dead: usize,
}

fn backpressure(info: &BackpressureInfo) -> BackpressureAction {
    if info.elapsed_time < qos::BACKPRESSURE_TIMEOUT {
        BackpressureAction::Retry
    } else {
        BackpressureAction::DiscardDataAndFail
    }
}

pub type PlanPublisher = Publisher<Svc, [PlanNode], PlanHeader>;
pub type PlanSubscriber = Subscriber<Svc, [PlanNode], PlanHeader>;
pub type StatsPublisher = Publisher<Svc, NodeStats, ()>;
pub type StatsSubscriber = Subscriber<Svc, NodeStats, ()>;
pub type EndPublisher = Publisher<Svc, EndOfStream, ()>;
pub type EndSubscriber = Subscriber<Svc, EndOfStream, ()>;
pub type VerdictPublisher = Publisher<Svc, Verdict, ()>;
pub type VerdictSubscriber = Subscriber<Svc, Verdict, ()>;
pub type SnapshotPublisher = Publisher<Svc, [SnapshotPoint], SnapshotHeader>;
pub type SnapshotSubscriber = Subscriber<Svc, [SnapshotPoint], SnapshotHeader>;
pub type CloudPublisher = Publisher<Svc, [CloudPoint], CloudHeader>;
pub type CloudSubscriber = Subscriber<Svc, [CloudPoint], CloudHeader>;
pub type ControlPublisher = Publisher<Svc, Control, ()>;
pub type ControlSubscriber = Subscriber<Svc, Control, ()>;
pub type SumsPublisher = Publisher<Svc, ShardSums, ()>;
pub type SumsSubscriber = Subscriber<Svc, ShardSums, ()>;

/// One process's presence in a run: its node and the run's services, opened with the
/// contract's QoS.
pub struct Endpoint {
    pub run: RunId,
    pub role: Role,
    /// Which process of its role (a shard's `shard-<i>`), if the role has several.
    pub instance: Option<String>,
    node: Node<Svc>,
}

impl Endpoint {
    /// Create this process's node `klguard/<run-id>/<role>`. Dead nodes of crashed
    /// processes are cleaned by iceoryx2 when a node is created (its default config).
    /// Termination signals (SIGINT, SIGTERM) are left to the program.
    pub fn new(run: &RunId, role: Role) -> Result<Self, IpcError> {
        Self::create(run, role, None)
    }

    /// The node `klguard/<run-id>/<role>/<instance>` of one of several processes of a
    /// role (a shard: `shard-<i>`); its claim is `claim/<role>/<instance>`.
    pub fn new_instance(run: &RunId, role: Role, instance: &str) -> Result<Self, IpcError> {
        Self::create(run, role, Some(instance.to_string()))
    }

    fn create(run: &RunId, role: Role, instance: Option<String>) -> Result<Self, IpcError> {
        let name = match &instance {
            Some(i) => instance_node_name(run, role, i),
            None => node_name(run, role),
        };
        let node_name = NodeName::new(&name).map_err(|cause| IpcError::Name {
            name: name.clone(),
            cause,
        })?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|cause| IpcError::Node { name, cause })?;
        Ok(Endpoint {
            run: run.clone(),
            role,
            instance,
            node,
        })
    }

    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    /// `klguard/<run-id>/<leaf>` of this run.
    pub fn service(&self, leaf: &str) -> String {
        service_name(&self.run, leaf)
    }

    pub(crate) fn iox_name(&self, leaf: &str) -> Result<ServiceName, IpcError> {
        let s = self.service(leaf);
        ServiceName::new(&s).map_err(|cause| IpcError::ServiceName { name: s, cause })
    }

    /// An open failure of the publish-subscribe service `leaf`: with the settings
    /// in which it differs from `spec` when it exists.
    fn pubsub_error(
        &self,
        leaf: &str,
        spec: &PubSubSpec,
        cause: PublishSubscribeOpenOrCreateError,
    ) -> IpcError {
        let service = self.service(leaf);
        match settings::inspect_pubsub(&service, spec).filter(|f| !f.differences.is_empty()) {
            Some(found) => IpcError::IncompatiblePublishSubscribe {
                service,
                found,
                cause,
            },
            None => IpcError::PublishSubscribe { service, cause },
        }
    }

    /// `plan`: one sample = one plan version (header + node slice), the history every
    /// version.
    pub fn plan_service(
        &self,
    ) -> Result<ps_factory::PortFactory<Svc, [PlanNode], PlanHeader>, IpcError> {
        let spec = spec::plan();
        let b = self
            .node
            .service_builder(&self.iox_name(leaf::PLAN)?)
            .publish_subscribe::<[PlanNode]>()
            .user_header::<PlanHeader>();
        with_spec(b, &spec)
            .open_or_create()
            .map_err(|cause| self.pubsub_error(leaf::PLAN, &spec, cause))
    }

    fn stream_service<T: core::fmt::Debug + ZeroCopySend>(
        &self,
        leaf: &str,
        spec: PubSubSpec,
    ) -> Result<ps_factory::PortFactory<Svc, T, ()>, IpcError> {
        let b = self
            .node
            .service_builder(&self.iox_name(leaf)?)
            .publish_subscribe::<T>();
        with_spec(b, &spec)
            .open_or_create()
            .map_err(|cause| self.pubsub_error(leaf, &spec, cause))
    }

    pub fn stats_service(&self) -> Result<ps_factory::PortFactory<Svc, NodeStats, ()>, IpcError> {
        self.stream_service(leaf::STATS, spec::stats())
    }

    pub fn end_service(&self) -> Result<ps_factory::PortFactory<Svc, EndOfStream, ()>, IpcError> {
        self.stream_service(leaf::END, spec::end())
    }

    pub fn verdict_service(&self) -> Result<ps_factory::PortFactory<Svc, Verdict, ()>, IpcError> {
        self.stream_service(leaf::VERDICT, spec::verdict())
    }

    /// `control`: decisions others act on (RUN_OVER), history kept for late joiners.
    pub fn control_service(&self) -> Result<ps_factory::PortFactory<Svc, Control, ()>, IpcError> {
        self.stream_service(leaf::CONTROL, spec::control())
    }

    /// `snapshot`: particle positions at a few nodes, one sample per node.
    pub fn snapshot_service(
        &self,
    ) -> Result<ps_factory::PortFactory<Svc, [SnapshotPoint], SnapshotHeader>, IpcError> {
        self.snapshot_service_of(Stream::Single)
    }

    pub(crate) fn snapshot_service_of(
        &self,
        stream: Stream,
    ) -> Result<ps_factory::PortFactory<Svc, [SnapshotPoint], SnapshotHeader>, IpcError> {
        let (leaf, spec) = stream.snapshot();
        let b = self
            .node
            .service_builder(&self.iox_name(leaf)?)
            .publish_subscribe::<[SnapshotPoint]>()
            .user_header::<SnapshotHeader>();
        with_spec(b, &spec)
            .open_or_create()
            .map_err(|cause| self.pubsub_error(leaf, &spec, cause))
    }

    /// The snapshot publisher, sized for `cap` points per snapshot.
    pub fn snapshot_publisher(&self, cap: usize) -> Result<SnapshotPublisher, IpcError> {
        self.snapshot_publisher_of(Stream::Single, cap)
    }

    /// The snapshot publisher of a stream (the single producer's or the shards').
    pub fn snapshot_publisher_of(
        &self,
        stream: Stream,
        cap: usize,
    ) -> Result<SnapshotPublisher, IpcError> {
        let leaf = stream.snapshot().0;
        self.snapshot_service_of(stream)?
            .publisher_builder()
            .initial_max_slice_len(cap.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(backpressure)
            .create()
            .map_err(|cause| IpcError::Publisher {
                service: self.service(leaf),
                cause,
            })
    }

    pub fn snapshot_subscriber(&self) -> Result<SnapshotSubscriber, IpcError> {
        self.snapshot_subscriber_of(Stream::Single)
    }

    pub fn snapshot_subscriber_of(&self, stream: Stream) -> Result<SnapshotSubscriber, IpcError> {
        let leaf = stream.snapshot().0;
        self.snapshot_service_of(stream)?
            .subscriber_builder()
            .buffer_size(qos::SNAPSHOT_DEPTH)
            .history_request(qos::SNAPSHOT_DEPTH)
            .create()
            .map_err(|cause| IpcError::Subscriber {
                service: self.service(leaf),
                cause,
            })
    }

    /// `shards/sums`: the shards' exact partial sums.
    pub fn sums_service(&self) -> Result<ps_factory::PortFactory<Svc, ShardSums, ()>, IpcError> {
        self.stream_service(leaf::SHARD_SUMS, spec::shard_sums())
    }

    /// The end markers of a stream (the single producer's `end` or `shards/end`).
    pub fn end_service_of(
        &self,
        stream: Stream,
    ) -> Result<ps_factory::PortFactory<Svc, EndOfStream, ()>, IpcError> {
        match stream {
            Stream::Single => self.end_service(),
            Stream::Shards => self.stream_service(leaf::SHARD_END, spec::shard_end()),
        }
    }

    pub fn sums_publisher(&self) -> Result<SumsPublisher, IpcError> {
        self.stream_publisher(self.sums_service()?, leaf::SHARD_SUMS)
    }
    pub fn sums_subscriber(&self) -> Result<SumsSubscriber, IpcError> {
        self.stream_subscriber(self.sums_service()?, leaf::SHARD_SUMS, qos::STREAM_DEPTH)
    }
    pub fn end_publisher_of(&self, stream: Stream) -> Result<EndPublisher, IpcError> {
        self.stream_publisher(self.end_service_of(stream)?, stream.end_leaf())
    }
    pub fn end_subscriber_of(&self, stream: Stream) -> Result<EndSubscriber, IpcError> {
        let f = self.end_service_of(stream)?;
        self.stream_subscriber(f, stream.end_leaf(), qos::END_DEPTH)
    }

    /// `cloud`: the 6-D states of a node's first particles (and their Gaussian
    /// twins), one sample per node.
    pub fn cloud_service(
        &self,
    ) -> Result<ps_factory::PortFactory<Svc, [CloudPoint], CloudHeader>, IpcError> {
        self.node
            .service_builder(&self.iox_name(leaf::CLOUD)?)
            .publish_subscribe::<[CloudPoint]>()
            .user_header::<CloudHeader>()
            .history_size(qos::CLOUD_DEPTH)
            .subscriber_max_buffer_size(qos::CLOUD_DEPTH)
            .enable_safe_overflow(false)
            .max_publishers(qos::MAX_PUBLISHERS)
            .max_subscribers(qos::CLOUD_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create()
            .map_err(|cause| IpcError::PublishSubscribe {
                service: self.service(leaf::CLOUD),
                cause,
            })
    }

    /// The cloud publisher, sized for `cap` points per cloud (twins included).
    pub fn cloud_publisher(&self, cap: usize) -> Result<CloudPublisher, IpcError> {
        self.cloud_service()?
            .publisher_builder()
            .initial_max_slice_len(cap.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(backpressure)
            .create()
            .map_err(|cause| IpcError::Publisher {
                service: self.service(leaf::CLOUD),
                cause,
            })
    }

    pub fn cloud_subscriber(&self) -> Result<CloudSubscriber, IpcError> {
        self.cloud_service()?
            .subscriber_builder()
            .buffer_size(qos::CLOUD_DEPTH)
            .history_request(qos::CLOUD_DEPTH)
            .create()
            .map_err(|cause| IpcError::Subscriber {
                service: self.service(leaf::CLOUD),
                cause,
            })
    }

    /// `events`: the wake-up channel. A dead notifier's cleanup emits PEER_DIED.
    pub fn events_service(&self) -> Result<ev_factory::PortFactory<Svc>, IpcError> {
        // The builder below sets what spec::events() says (no created or dropped
        // events, no deadline, PEER_DIED for a dead notifier).
        self.node
            .service_builder(&self.iox_name(leaf::EVENTS)?)
            .event()
            .event_id_max_value(Event::MAX)
            .max_notifiers(qos::MAX_NOTIFIERS)
            .max_listeners(qos::MAX_LISTENERS)
            .max_nodes(qos::MAX_NODES)
            .notifier_dead_event(Event::PeerDied.into())
            .disable_notifier_created_event()
            .disable_notifier_dropped_event()
            .disable_deadline()
            .open_or_create()
            .map_err(|cause: EventOpenOrCreateError| {
                let service = self.service(leaf::EVENTS);
                let found = settings::inspect_event(&service, &spec::events());
                match found.filter(|f| !f.differences.is_empty()) {
                    Some(found) => IpcError::IncompatibleEvent {
                        service,
                        found,
                        cause,
                    },
                    None => IpcError::Event { service, cause },
                }
            })
    }

    /// The plan publisher, sized for `nodes` nodes.
    pub fn plan_publisher(&self, nodes: usize) -> Result<PlanPublisher, IpcError> {
        self.plan_service()?
            .publisher_builder()
            .initial_max_slice_len(nodes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|cause| IpcError::Publisher {
                service: self.service(leaf::PLAN),
                cause,
            })
    }

    /// Send the plan, `header` and every node, as one sample on `publisher`;
    /// returns how many subscribers it reached.
    pub fn send_plan(
        &self,
        publisher: &PlanPublisher,
        header: PlanHeader,
        nodes: &[PlanNode],
    ) -> Result<usize, IpcError> {
        let service = self.service(leaf::PLAN);
        let mut sample =
            publisher
                .loan_slice_uninit(nodes.len())
                .map_err(|cause| IpcError::Loan {
                    service: service.clone(),
                    cause,
                })?;
        *sample.user_header_mut() = header;
        sample
            .write_from_fn(|i| nodes[i])
            .send()
            .map_err(|cause| IpcError::Send { service, cause })
    }

    pub fn plan_subscriber(&self) -> Result<PlanSubscriber, IpcError> {
        self.plan_service()?
            .subscriber_builder()
            .buffer_size(qos::PLAN_BUFFER)
            .history_request(qos::PLAN_HISTORY)
            .create()
            .map_err(|cause| IpcError::Subscriber {
                service: self.service(leaf::PLAN),
                cause,
            })
    }

    fn stream_publisher<T: core::fmt::Debug + ZeroCopySend>(
        &self,
        f: ps_factory::PortFactory<Svc, T, ()>,
        leaf: &str,
    ) -> Result<Publisher<Svc, T, ()>, IpcError> {
        f.publisher_builder()
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(backpressure)
            .create()
            .map_err(|cause| IpcError::Publisher {
                service: self.service(leaf),
                cause,
            })
    }

    fn stream_subscriber<T: core::fmt::Debug + ZeroCopySend>(
        &self,
        f: ps_factory::PortFactory<Svc, T, ()>,
        leaf: &str,
        depth: usize,
    ) -> Result<Subscriber<Svc, T, ()>, IpcError> {
        f.subscriber_builder()
            .buffer_size(depth)
            .history_request(depth)
            .create()
            .map_err(|cause| IpcError::Subscriber {
                service: self.service(leaf),
                cause,
            })
    }

    pub fn stats_publisher(&self) -> Result<StatsPublisher, IpcError> {
        self.stream_publisher(self.stats_service()?, leaf::STATS)
    }
    pub fn stats_subscriber(&self) -> Result<StatsSubscriber, IpcError> {
        self.stream_subscriber(self.stats_service()?, leaf::STATS, qos::STREAM_DEPTH)
    }
    pub fn end_publisher(&self) -> Result<EndPublisher, IpcError> {
        self.stream_publisher(self.end_service()?, leaf::END)
    }
    pub fn end_subscriber(&self) -> Result<EndSubscriber, IpcError> {
        self.stream_subscriber(self.end_service()?, leaf::END, qos::END_DEPTH)
    }
    pub fn verdict_publisher(&self) -> Result<VerdictPublisher, IpcError> {
        self.stream_publisher(self.verdict_service()?, leaf::VERDICT)
    }
    pub fn verdict_subscriber(&self) -> Result<VerdictSubscriber, IpcError> {
        self.stream_subscriber(self.verdict_service()?, leaf::VERDICT, qos::STREAM_DEPTH)
    }
    pub fn control_publisher(&self) -> Result<ControlPublisher, IpcError> {
        self.stream_publisher(self.control_service()?, leaf::CONTROL)
    }
    pub fn control_subscriber(&self) -> Result<ControlSubscriber, IpcError> {
        self.stream_subscriber(self.control_service()?, leaf::CONTROL, qos::CONTROL_DEPTH)
    }

    /// A notifier and a listener on the run's `events` service.
    pub fn events(&self) -> Result<Events, IpcError> {
        let f = self.events_service()?;
        let service = self.service(leaf::EVENTS);
        let listener = f
            .listener_builder()
            .create()
            .map_err(|cause| IpcError::Listener {
                service: service.clone(),
                cause,
            })?;
        let notifier = f
            .notifier_builder()
            .create()
            .map_err(|cause| IpcError::Notifier { service, cause })?;
        Ok(Events { notifier, listener })
    }

    /// How many nodes of `role` in this run are alive and dead. Dead ones are cleaned
    /// up on the way (which notifies PEER_DIED to the run's listeners).
    pub fn peer_state(&self, role: Role) -> Result<PeerState, IpcError> {
        self.nodes_state(node_name(&self.run, role), true)
    }

    /// The same for one process of a role (`klguard/<run-id>/<role>/<instance>`).
    pub fn instance_state(&self, role: Role, instance: &str) -> Result<PeerState, IpcError> {
        self.nodes_state(instance_node_name(&self.run, role, instance), false)
    }

    /// Nodes named `name`, and with `below`, also `name/<anything>`.
    fn nodes_state(&self, name: String, below: bool) -> Result<PeerState, IpcError> {
        let prefix = format!("{name}/");
        let mut st = PeerState::default();
        let mut dead = Vec::new();
        Node::<Svc>::list(Config::global_config(), |s| {
            let matches = |v: &dyn NodeView| {
                v.details().as_ref().is_some_and(|d| {
                    let n = d.name().as_str();
                    n == name || (below && n.starts_with(&prefix))
                })
            };
            match s {
                NodeState::Alive(v) if matches(&v) => st.alive += 1,
                NodeState::Dead(v) if matches(&v) => {
                    st.dead += 1;
                    dead.push(v);
                }
                _ => {}
            }
            CallbackProgression::Continue
        })
        .map_err(|cause| IpcError::NodeList { cause })?;
        for v in dead {
            // Another process may be cleaning it at the same time; that is fine.
            let _ = v.try_remove_stale_resources();
        }
        Ok(st)
    }
}

/// Which services a truth stream travels on: the single producer's (`stats`, `end`,
/// `snapshot`, for any simulator) or the shards' (`shards/...`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    Single,
    Shards,
}

impl Stream {
    fn snapshot(self) -> (&'static str, PubSubSpec) {
        match self {
            Stream::Single => (leaf::SNAPSHOT, spec::snapshot()),
            Stream::Shards => (leaf::SHARD_SNAPSHOT, spec::shard_snapshot()),
        }
    }

    /// The leaf of the stream's snapshot service.
    pub fn snapshot_leaf(self) -> &'static str {
        self.snapshot().0
    }

    fn end_leaf(self) -> &'static str {
        match self {
            Stream::Single => leaf::END,
            Stream::Shards => leaf::SHARD_END,
        }
    }
}

impl Endpoint {
    /// Remove the stale resources of every dead node of this run, whatever its role
    /// (a process killed before it could drop them: its services, ports and shared
    /// memory); how many were found. Called at the start and the end of a run, so
    /// that a run id is never left unusable by a crash.
    pub fn clean_dead_nodes(&self) -> Result<usize, IpcError> {
        let prefix = format!("klguard/{}/", self.run);
        let mut dead = Vec::new();
        Node::<Svc>::list(Config::global_config(), |s| {
            if let NodeState::Dead(v) = s {
                let ours = v
                    .details()
                    .as_ref()
                    .is_some_and(|d| d.name().as_str().starts_with(&prefix));
                if ours {
                    dead.push(v);
                }
            }
            CallbackProgression::Continue
        })
        .map_err(|cause| IpcError::NodeList { cause })?;
        let n = dead.len();
        for v in dead {
            // Another process may be cleaning it at the same time; that is fine.
            let _ = v.try_remove_stale_resources();
        }
        Ok(n)
    }

    /// The live nodes of `role` in this run, each as `name (pid N)` (for messages).
    pub fn peer_names(&self, role: Role) -> Result<Vec<String>, IpcError> {
        let name = node_name(&self.run, role);
        let prefix = format!("{name}/");
        let mut out = Vec::new();
        Node::<Svc>::list(Config::global_config(), |s| {
            if let NodeState::Alive(v) = s {
                if let Some(d) = v.details().as_ref() {
                    let n = d.name().as_str();
                    if n == name || n.starts_with(&prefix) {
                        out.push(format!("{n} (pid {})", d.process_id()));
                    }
                }
            }
            CallbackProgression::Continue
        })
        .map_err(|cause| IpcError::NodeList { cause })?;
        out.sort();
        Ok(out)
    }
}

/// The run's wake-up channel for one process.
pub struct Events {
    notifier: Notifier<Svc>,
    listener: Listener<Svc>,
}

impl Events {
    /// Wake every listener of the run with `event`.
    pub fn notify(&self, event: Event) -> Result<(), IpcError> {
        self.notifier
            .notify_with_custom_event_id(event.into())
            .map(|_| ())
            .map_err(|cause| IpcError::Notify { cause })
    }

    /// Block until at least one event arrives or `timeout` passes; return the events
    /// received (empty on timeout; ids the contract does not define are dropped).
    /// Never spins. A signal that interrupts the wait ends it early, empty: the caller
    /// looks at its stop flag ([`crate::stop`]) next.
    pub fn wait(&self, timeout: Duration) -> Result<Vec<Event>, IpcError> {
        let mut ids = Vec::new();
        match self
            .listener
            .timed_wait(|a| ids.extend(Event::try_from(a.id).ok()), timeout)
        {
            Ok(_) | Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(ids),
            Err(cause) => Err(IpcError::Wait { cause }),
        }
    }

    /// Collect the events already pending, without blocking.
    pub fn drain(&self) -> Result<Vec<Event>, IpcError> {
        let mut ids = Vec::new();
        self.listener
            .try_wait(|a| ids.extend(Event::try_from(a.id).ok()))
            .map_err(|cause| IpcError::Wait { cause })?;
        Ok(ids)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::PlanNode;
    use iceoryx2::port::update_connections::UpdateConnections;

    use crate::runid::unique_test_run as unique_run;

    fn plan_of(run: &RunId, n: usize) -> (PlanHeader, Vec<PlanNode>) {
        let mut h = PlanHeader::zeroed();
        h.run_id = run.to_bytes();
        h.node_count = n as u64;
        let nodes = (0..n)
            .map(|k| {
                let mut p = PlanNode::zeroed();
                p.run_id = run.to_bytes();
                p.k = k as u64;
                p.t = k as f64 * 0.5;
                p
            })
            .collect();
        (h, nodes)
    }

    /// A subscriber created after the plan was sent gets it from history once the
    /// publisher updates its connections (what guidance does on PLAN_REQUEST), and
    /// exactly once.
    #[test]
    fn late_plan_subscriber_gets_the_whole_plan_once() {
        let run = unique_run("plan");
        let g = Endpoint::new(&run, Role::Guidance).unwrap();
        let (h, nodes) = plan_of(&run, 150);
        let publisher = g.plan_publisher(nodes.len()).unwrap();
        assert_eq!(g.send_plan(&publisher, h, &nodes).unwrap(), 0, "nobody yet");

        let t = Endpoint::new(&run, Role::Truth).unwrap();
        let sub = t.plan_subscriber().unwrap();
        publisher.update_connections().unwrap();
        let got = sub.receive().unwrap().expect("plan delivered from history");
        assert_eq!(*got.user_header(), h);
        assert_eq!(got.payload().len(), 150);
        assert_eq!(got.payload()[149].k, 149);
        assert_eq!(got.payload()[149].t, 74.5);
        drop(got);
        publisher.update_connections().unwrap();
        assert!(sub.receive().unwrap().is_none(), "history delivered twice");
    }

    /// The history holds every version a run may publish: a subscriber that comes
    /// after the last re-plan gets the first plan and each re-plan, oldest first, and
    /// one more sample than that pushes the oldest out.
    #[test]
    fn a_late_plan_subscriber_gets_every_version_in_order() {
        let run = unique_run("chain");
        let g = Endpoint::new(&run, Role::Guidance).unwrap();
        let (h, nodes) = plan_of(&run, 150);
        let publisher = g.plan_publisher(nodes.len()).unwrap();
        let versions = crate::versions::MAX_REPLANS;
        for v in 0..=versions {
            let first = (10 * v) as usize;
            let mut hv = h;
            hv.plan_version = v;
            g.send_plan(&publisher, hv, &nodes[first..]).unwrap();
        }
        let t = Endpoint::new(&run, Role::Truth).unwrap();
        let sub = t.plan_subscriber().unwrap();
        publisher.update_connections().unwrap();
        let mut got = Vec::new();
        while let Some(s) = sub.receive().unwrap() {
            got.push((s.user_header().plan_version, s.payload()[0].k));
        }
        let want: Vec<(u64, u64)> = (0..=versions).map(|v| (v, 10 * v)).collect();
        assert_eq!(got, want);
        assert_eq!(got.len(), qos::PLAN_HISTORY);
        // Beyond the contract's versions the oldest goes first.
        let mut hv = h;
        hv.plan_version = versions + 1;
        g.send_plan(&publisher, hv, &nodes[100..]).unwrap();
        let late = Endpoint::new(&run, Role::Monitor).unwrap();
        let sub = late.plan_subscriber().unwrap();
        publisher.update_connections().unwrap();
        let first = sub.receive().unwrap().unwrap().user_header().plan_version;
        assert_eq!(first, 1);
    }

    /// Events wake a listener of another endpoint; the node of a live endpoint is
    /// listed Alive under its role, and absent once dropped.
    #[test]
    fn events_convert_to_and_from_iceoryx_ids() {
        for e in Event::ALL {
            let id: EventId = e.into();
            assert_eq!(Event::try_from(id), Ok(e));
            assert!(id.as_value() <= Event::MAX);
        }
        assert_eq!(Event::try_from(EventId::new(12)), Err(EventId::new(12)));
        assert_eq!(Event::RunOver as usize, 7);
        assert_eq!(Event::PeerDied as usize, 8);
    }

    #[test]
    fn events_and_liveness() {
        let run = unique_run("ev");
        let m = Endpoint::new(&run, Role::Monitor).unwrap();
        let ev_m = m.events().unwrap();
        {
            let t = Endpoint::new(&run, Role::Truth).unwrap();
            let ev_t = t.events().unwrap();
            ev_t.notify(Event::Stats).unwrap();
            let ids = ev_m.wait(Duration::from_secs(2)).unwrap();
            assert!(ids.contains(&Event::Stats), "{ids:?}");
            assert_eq!(
                m.peer_state(Role::Truth).unwrap(),
                PeerState { alive: 1, dead: 0 }
            );
        }
        assert_eq!(m.peer_state(Role::Truth).unwrap(), PeerState::default());
        // Nothing pending: a timed wait returns empty after its timeout.
        let t0 = std::time::Instant::now();
        let ids = ev_m.wait(Duration::from_millis(50)).unwrap();
        assert!(ids.iter().all(|&i| i != Event::Stats), "{ids:?}");
        assert!(t0.elapsed() >= Duration::from_millis(45));
    }

    /// Stats published before the subscriber exists arrive from history, in order,
    /// none lost, none duplicated.
    #[test]
    fn stats_stream_history_is_lossless() {
        let run = unique_run("st");
        let t = Endpoint::new(&run, Role::Truth).unwrap();
        let p = t.stats_publisher().unwrap();
        for k in 0..200u64 {
            let mut s = NodeStats::zeroed();
            s.k = k;
            p.send_copy(s).unwrap();
        }
        let m = Endpoint::new(&run, Role::Monitor).unwrap();
        let sub = m.stats_subscriber().unwrap();
        p.update_connections().unwrap();
        let mut ks = Vec::new();
        while let Some(s) = sub.receive().unwrap() {
            ks.push(s.k);
        }
        assert_eq!(ks, (0..200).collect::<Vec<_>>());
    }

    /// Every service as the endpoint creates it has exactly the settings of its spec
    /// (the spec is what an open failure is compared with).
    #[test]
    fn services_are_created_with_their_specs() {
        let run = unique_run("spec");
        let ep = Endpoint::new(&run, Role::Monitor).unwrap();
        let _f = (
            ep.plan_service().unwrap(),
            ep.stats_service().unwrap(),
            ep.end_service().unwrap(),
            ep.verdict_service().unwrap(),
            ep.control_service().unwrap(),
            ep.snapshot_service().unwrap(),
            ep.events_service().unwrap(),
            ep.sums_service().unwrap(),
            ep.end_service_of(Stream::Shards).unwrap(),
            ep.snapshot_service_of(Stream::Shards).unwrap(),
        );
        for (l, s) in [
            (leaf::PLAN, spec::plan()),
            (leaf::STATS, spec::stats()),
            (leaf::END, spec::end()),
            (leaf::VERDICT, spec::verdict()),
            (leaf::CONTROL, spec::control()),
            (leaf::SNAPSHOT, spec::snapshot()),
            (leaf::SHARD_SUMS, spec::shard_sums()),
            (leaf::SHARD_END, spec::shard_end()),
            (leaf::SHARD_SNAPSHOT, spec::shard_snapshot()),
        ] {
            let found = settings::inspect_pubsub(&ep.service(l), &s).expect(l);
            assert_eq!(found.differences, Vec::<String>::new(), "{l}");
            assert_eq!(found.users.len(), 1, "{l}: {:?}", found.users);
            assert!(found.users[0].starts_with(&format!("klguard/{run}/monitor (pid ")));
        }
        let found = settings::inspect_event(&ep.service(leaf::EVENTS), &spec::events()).unwrap();
        assert_eq!(found.differences, Vec::<String>::new());
    }

    /// A stats service created by another program with a history of 16: the contract's
    /// open fails naming the settings, the values found and the contract's, and who has
    /// the service open.
    #[test]
    fn a_service_created_with_other_settings_is_named_setting_by_setting() {
        let run = unique_run("qos");
        let foreign = Endpoint::new(&run, Role::Truth).unwrap();
        let name = ServiceName::new(&service_name(&run, leaf::STATS)).unwrap();
        let _theirs = foreign
            .node()
            .service_builder(&name)
            .publish_subscribe::<NodeStats>()
            .history_size(16)
            .subscriber_max_buffer_size(16)
            .enable_safe_overflow(false)
            .max_publishers(qos::MAX_PUBLISHERS)
            .max_subscribers(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .create()
            .unwrap();
        let ours = Endpoint::new(&run, Role::Monitor).unwrap();
        let e = ours.stats_subscriber().map(|_| ()).unwrap_err();
        let IpcError::IncompatiblePublishSubscribe { found, cause, .. } = &e else {
            panic!("not named as incompatible: {e}")
        };
        assert_eq!(
            found.differences,
            [
                "history size 16 (the contract's: 1024)",
                "subscriber max buffer size 16 (the contract's: 1024)"
            ]
        );
        assert!(
            matches!(
                cause,
                PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(_)
            ),
            "{cause:?}"
        );
        let text = e.to_string();
        assert!(
            text.contains(&format!("open in klguard/{run}/truth (pid ")),
            "{text}"
        );
        assert!(
            text.contains("DoesNotSupportRequestedMinBufferSize"),
            "{text}"
        );

        // An event service with a notifier created event and a deadline.
        let ev = ServiceName::new(&service_name(&run, leaf::EVENTS)).unwrap();
        let _theirs = foreign
            .node()
            .service_builder(&ev)
            .event()
            .event_id_max_value(Event::MAX)
            .max_notifiers(qos::MAX_NOTIFIERS)
            .max_listeners(qos::MAX_LISTENERS)
            .max_nodes(qos::MAX_NODES)
            .notifier_dead_event(Event::PeerDied.into())
            .notifier_created_event(EventId::new(12))
            .disable_notifier_dropped_event()
            .deadline(Duration::from_secs(1))
            .create()
            .unwrap();
        let e = ours.events().map(|_| ()).unwrap_err();
        let IpcError::IncompatibleEvent { found, .. } = &e else {
            panic!("not named as incompatible: {e}")
        };
        assert_eq!(
            found.differences,
            [
                "notifier created event 12 (the contract's: unset)",
                "deadline 1s (the contract's: unset)"
            ]
        );
    }

    /// A peer built against another layout version cannot even open the service:
    /// iceoryx2 compares the type name (same size and alignment here).
    #[test]
    fn another_layout_version_cannot_connect() {
        #[derive(Debug, Clone, Copy, ZeroCopySend)]
        #[type_name("klguard::NodeStats::v3")]
        #[repr(C)]
        struct NodeStatsV3 {
            bytes: [u64; 58],
        }
        assert_eq!(
            core::mem::size_of::<NodeStatsV3>(),
            core::mem::size_of::<NodeStats>()
        );
        let run = unique_run("ver");
        let ep = Endpoint::new(&run, Role::Truth).unwrap();
        let _ours = ep.stats_publisher().unwrap();
        let name = ServiceName::new(&service_name(&run, leaf::STATS)).unwrap();
        let theirs = ep
            .node()
            .service_builder(&name)
            .publish_subscribe::<NodeStatsV3>()
            .history_size(qos::STREAM_DEPTH)
            .subscriber_max_buffer_size(qos::STREAM_DEPTH)
            .enable_safe_overflow(false)
            .max_publishers(qos::MAX_PUBLISHERS)
            .max_subscribers(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create();
        use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
        assert!(
            matches!(
                theirs,
                Err(
                    PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                        PublishSubscribeOpenError::IncompatibleTypes
                    )
                )
            ),
            "a peer of another layout version connected: {:?}",
            theirs.map(|_| ())
        );
        // Seen from the other side: the contract's opener names both type names.
        let mut spec = spec::stats();
        spec.payload.name = "klguard::NodeStats::v3";
        let found = settings::inspect_pubsub(&service_name(&run, leaf::STATS), &spec).unwrap();
        assert_eq!(
            found.differences,
            [
                r#"payload type name "klguard::NodeStats::v2" (the contract's: "klguard::NodeStats::v3")"#
            ]
        );
    }
}
