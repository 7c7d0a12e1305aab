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
//! | `events`  | event   | event ids in [`event`]         | everybody  |
//!
//! Liveness: each process names its iceoryx2 node `klguard/<run-id>/<role>`; peers
//! find it with `Node::list` and see it Alive or Dead (a SIGKILLed process is Dead:
//! its monitoring token is gone). Whoever finds a dead node of its run removes its
//! stale resources, which also emits [`event::PEER_DIED`] to every listener.

use core::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event as ev_factory, publish_subscribe as ps_factory};

use crate::error::{Context, IpcError};
use crate::messages::{
    EndOfStream, NodeStats, PlanHeader, PlanNode, SnapshotHeader, SnapshotPoint, Verdict,
    MAX_SNAPSHOTS,
};
use crate::runid::RunId;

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
    pub const EVENTS: &str = "events";
}

/// `klguard/<run-id>/<leaf>`.
pub fn service_name(run: &RunId, leaf: &str) -> String {
    format!("klguard/{run}/{leaf}")
}

/// The roles of a run; a process's node is named `klguard/<run-id>/<role>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Guidance,
    Truth,
    Monitor,
    Launcher,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Guidance => "guidance",
            Role::Truth => "truth",
            Role::Monitor => "monitor",
            Role::Launcher => "launcher",
        }
    }
}

/// `klguard/<run-id>/<role>`. External producers may append `/<anything>`.
pub fn node_name(run: &RunId, role: Role) -> String {
    format!("klguard/{run}/{}", role.as_str())
}

/// Event ids on `klguard/<run-id>/events`. An event only says "look": every waiter
/// re-checks all its subscribers and peers after any wake-up, so a lost or merged
/// notification costs latency, never data.
pub mod event {
    /// Guidance published (or re-delivered) the plan.
    pub const PLAN_PUBLISHED: usize = 1;
    /// A plan subscriber was created: guidance must deliver the history to it.
    pub const PLAN_REQUEST: usize = 2;
    /// The monitor's stats subscriber exists: a producer may start sending.
    pub const STATS_SUBSCRIBED: usize = 3;
    /// A producer sent NodeStats.
    pub const STATS: usize = 4;
    /// A producer sent EndOfStream.
    pub const END_OF_STREAM: usize = 5;
    /// The monitor published a verdict.
    pub const VERDICT: usize = 6;
    /// The monitor finished (report written, complete or partial): everybody may exit.
    pub const RUN_OVER: usize = 7;
    /// iceoryx2: a notifier's process died and its resources were cleaned.
    pub const PEER_DIED: usize = 8;
    /// Guidance gave up (bad scenario, solver failure): no plan will come.
    pub const GUIDANCE_FAILED: usize = 9;
    /// The truth simulator gave up: its stream will not complete.
    pub const TRUTH_FAILED: usize = 10;
    /// The monitor gave up: nobody will announce RUN_OVER.
    pub const MONITOR_FAILED: usize = 11;

    /// The failure event a role sends when it gives up.
    pub fn failed(role: super::Role) -> Option<usize> {
        match role {
            super::Role::Guidance => Some(GUIDANCE_FAILED),
            super::Role::Truth => Some(TRUTH_FAILED),
            super::Role::Monitor => Some(MONITOR_FAILED),
            super::Role::Launcher => None,
        }
    }
    /// Largest event id in use.
    pub const MAX: usize = 15;
}

/// QoS of every service. History and buffers are sized so that a run of up to
/// [`qos::STREAM_DEPTH`] nodes never needs backpressure; beyond that a full
/// subscriber queue makes the publisher retry for at most [`qos::BACKPRESSURE_TIMEOUT`]
/// and then fail the send (it never blocks for ever on a dead subscriber).
pub mod qos {
    use core::time::Duration;

    /// Plan: the latest plan only; overflow replaces (safe overflow), never blocks.
    pub const PLAN_HISTORY: usize = 1;
    pub const PLAN_BUFFER: usize = 1;
    /// Stats and verdict streams: history and subscriber buffer depth.
    pub const STREAM_DEPTH: usize = 1024;
    /// End-of-stream markers kept for late subscribers.
    pub const END_DEPTH: usize = 8;
    /// Snapshots kept for late subscribers (all a plan may ask for).
    pub const SNAPSHOT_DEPTH: usize = super::MAX_SNAPSHOTS;
    pub const MAX_PUBLISHERS: usize = 4;
    pub const MAX_SUBSCRIBERS: usize = 4;
    pub const MAX_NODES: usize = 16;
    pub const MAX_NOTIFIERS: usize = 16;
    pub const MAX_LISTENERS: usize = 16;
    /// How long a publisher retries into a full subscriber queue before dropping the
    /// sample for that subscriber and reporting the failure.
    pub const BACKPRESSURE_TIMEOUT: Duration = Duration::from_secs(2);
    /// Interval of liveness checks while waiting.
    pub const LIVENESS_PERIOD: Duration = Duration::from_millis(250);
}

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

/// One process's presence in a run: its node and the run's services, opened with the
/// contract's QoS.
pub struct Endpoint {
    pub run: RunId,
    pub role: Role,
    node: Node<Svc>,
}

impl Endpoint {
    /// Create this process's node `klguard/<run-id>/<role>`. Dead nodes of crashed
    /// processes are cleaned by iceoryx2 when a node is created (its default config).
    /// Termination signals (SIGINT, SIGTERM) are left to the program.
    pub fn new(run: &RunId, role: Role) -> Result<Self, IpcError> {
        let name = node_name(run, role);
        let node_name = NodeName::new(&name).context(|| format!("node name {name}"))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .context(|| format!("create iceoryx2 node {name}"))?;
        Ok(Endpoint {
            run: run.clone(),
            role,
            node,
        })
    }

    pub fn node(&self) -> &Node<Svc> {
        &self.node
    }

    fn name(&self, leaf: &str) -> Result<ServiceName, IpcError> {
        let s = service_name(&self.run, leaf);
        ServiceName::new(&s).context(|| format!("service name {s}"))
    }

    /// `plan`: one sample = the whole plan (header + node slice), history 1.
    pub fn plan_service(
        &self,
    ) -> Result<ps_factory::PortFactory<Svc, [PlanNode], PlanHeader>, IpcError> {
        let name = self.name(leaf::PLAN)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[PlanNode]>()
            .user_header::<PlanHeader>()
            .history_size(qos::PLAN_HISTORY)
            .subscriber_max_buffer_size(qos::PLAN_BUFFER)
            .enable_safe_overflow(true)
            .max_publishers(qos::MAX_PUBLISHERS)
            .max_subscribers(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create()
            .context(|| format!("open or create service {name}"))
    }

    fn stream_service<T: core::fmt::Debug + ZeroCopySend>(
        &self,
        leaf: &str,
        depth: usize,
    ) -> Result<ps_factory::PortFactory<Svc, T, ()>, IpcError> {
        let name = self.name(leaf)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .history_size(depth)
            .subscriber_max_buffer_size(depth)
            .enable_safe_overflow(false)
            .max_publishers(qos::MAX_PUBLISHERS)
            .max_subscribers(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create()
            .context(|| format!("open or create service {name}"))
    }

    pub fn stats_service(&self) -> Result<ps_factory::PortFactory<Svc, NodeStats, ()>, IpcError> {
        self.stream_service(leaf::STATS, qos::STREAM_DEPTH)
    }

    pub fn end_service(&self) -> Result<ps_factory::PortFactory<Svc, EndOfStream, ()>, IpcError> {
        self.stream_service(leaf::END, qos::END_DEPTH)
    }

    pub fn verdict_service(&self) -> Result<ps_factory::PortFactory<Svc, Verdict, ()>, IpcError> {
        self.stream_service(leaf::VERDICT, qos::STREAM_DEPTH)
    }

    /// `snapshot`: particle positions at a few nodes, one sample per node.
    pub fn snapshot_service(
        &self,
    ) -> Result<ps_factory::PortFactory<Svc, [SnapshotPoint], SnapshotHeader>, IpcError> {
        let name = self.name(leaf::SNAPSHOT)?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<[SnapshotPoint]>()
            .user_header::<SnapshotHeader>()
            .history_size(qos::SNAPSHOT_DEPTH)
            .subscriber_max_buffer_size(qos::SNAPSHOT_DEPTH)
            .enable_safe_overflow(false)
            .max_publishers(qos::MAX_PUBLISHERS)
            .max_subscribers(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create()
            .context(|| format!("open or create service {name}"))
    }

    /// The snapshot publisher, sized for `cap` points per snapshot.
    pub fn snapshot_publisher(&self, cap: usize) -> Result<SnapshotPublisher, IpcError> {
        self.snapshot_service()?
            .publisher_builder()
            .initial_max_slice_len(cap.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(backpressure)
            .create()
            .context(|| {
                format!(
                    "create publisher on {}",
                    service_name(&self.run, leaf::SNAPSHOT)
                )
            })
    }

    pub fn snapshot_subscriber(&self) -> Result<SnapshotSubscriber, IpcError> {
        self.snapshot_service()?
            .subscriber_builder()
            .buffer_size(qos::SNAPSHOT_DEPTH)
            .history_request(qos::SNAPSHOT_DEPTH)
            .create()
            .context(|| {
                format!(
                    "create subscriber on {}",
                    service_name(&self.run, leaf::SNAPSHOT)
                )
            })
    }

    /// `events`: the wake-up channel. A dead notifier's cleanup emits PEER_DIED.
    pub fn events_service(&self) -> Result<ev_factory::PortFactory<Svc>, IpcError> {
        let name = self.name(leaf::EVENTS)?;
        self.node
            .service_builder(&name)
            .event()
            .event_id_max_value(event::MAX)
            .max_notifiers(qos::MAX_NOTIFIERS)
            .max_listeners(qos::MAX_LISTENERS)
            .max_nodes(qos::MAX_NODES)
            .notifier_dead_event(EventId::new(event::PEER_DIED))
            .disable_notifier_created_event()
            .disable_notifier_dropped_event()
            .open_or_create()
            .context(|| format!("open or create service {name}"))
    }

    /// The plan publisher, sized for `nodes` nodes.
    pub fn plan_publisher(&self, nodes: usize) -> Result<PlanPublisher, IpcError> {
        self.plan_service()?
            .publisher_builder()
            .initial_max_slice_len(nodes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .context(|| {
                format!(
                    "create plan publisher on {}",
                    service_name(&self.run, leaf::PLAN)
                )
            })
    }

    pub fn plan_subscriber(&self) -> Result<PlanSubscriber, IpcError> {
        self.plan_service()?
            .subscriber_builder()
            .buffer_size(qos::PLAN_BUFFER)
            .history_request(qos::PLAN_HISTORY)
            .create()
            .context(|| {
                format!(
                    "create plan subscriber on {}",
                    service_name(&self.run, leaf::PLAN)
                )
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
            .context(|| format!("create publisher on {}", service_name(&self.run, leaf)))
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
            .context(|| format!("create subscriber on {}", service_name(&self.run, leaf)))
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

    /// A notifier and a listener on the run's `events` service.
    pub fn events(&self) -> Result<Events, IpcError> {
        let f = self.events_service()?;
        let what = || format!("events port on {}", service_name(&self.run, leaf::EVENTS));
        let listener = f.listener_builder().create().context(what)?;
        let notifier = f.notifier_builder().create().context(what)?;
        Ok(Events { notifier, listener })
    }

    /// How many nodes of `role` in this run are alive and dead. Dead ones are cleaned
    /// up on the way (which notifies PEER_DIED to the run's listeners).
    pub fn peer_state(&self, role: Role) -> Result<PeerState, IpcError> {
        let name = node_name(&self.run, role);
        let prefix = format!("{name}/");
        let mut st = PeerState::default();
        let mut dead = Vec::new();
        Node::<Svc>::list(Config::global_config(), |s| {
            let matches = |v: &dyn NodeView| {
                v.details().as_ref().is_some_and(|d| {
                    let n = d.name().as_str();
                    n == name || n.starts_with(&prefix)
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
        .context(|| "list iceoryx2 nodes".to_string())?;
        for v in dead {
            // Another process may be cleaning it at the same time; that is fine.
            let _ = v.try_remove_stale_resources();
        }
        Ok(st)
    }
}

/// The run's wake-up channel for one process.
pub struct Events {
    notifier: Notifier<Svc>,
    listener: Listener<Svc>,
}

impl Events {
    /// Wake every listener of the run with `id` (one of [`event`]).
    pub fn notify(&self, id: usize) -> Result<(), IpcError> {
        self.notifier
            .notify_with_custom_event_id(EventId::new(id))
            .map(|_| ())
            .context(|| format!("notify event {id}"))
    }

    /// Block until at least one event arrives or `timeout` passes; return the ids
    /// received (empty on timeout). Never spins.
    pub fn wait(&self, timeout: Duration) -> Result<Vec<usize>, IpcError> {
        let mut ids = Vec::new();
        self.listener
            .timed_wait(|a| ids.push(a.id.as_value()), timeout)
            .context(|| "wait for events".to_string())?;
        Ok(ids)
    }

    /// Collect the events already pending, without blocking.
    pub fn drain(&self) -> Result<Vec<usize>, IpcError> {
        let mut ids = Vec::new();
        self.listener
            .try_wait(|a| ids.push(a.id.as_value()))
            .context(|| "read events".to_string())?;
        Ok(ids)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::PlanNode;
    use iceoryx2::port::update_connections::UpdateConnections;

    fn unique_run(tag: &str) -> RunId {
        crate::init_iceoryx_logging();
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .subsec_nanos();
        RunId::new(&format!("ut-{tag}-{}-{nanos}", std::process::id())).unwrap()
    }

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
        let mut s = publisher.loan_slice_uninit(nodes.len()).unwrap();
        *s.user_header_mut() = h;
        let s = s.write_from_fn(|i| nodes[i]);
        s.send().unwrap();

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

    /// Events wake a listener of another endpoint; the node of a live endpoint is
    /// listed Alive under its role, and absent once dropped.
    #[test]
    fn events_and_liveness() {
        let run = unique_run("ev");
        let m = Endpoint::new(&run, Role::Monitor).unwrap();
        let ev_m = m.events().unwrap();
        {
            let t = Endpoint::new(&run, Role::Truth).unwrap();
            let ev_t = t.events().unwrap();
            ev_t.notify(event::STATS).unwrap();
            let ids = ev_m.wait(Duration::from_secs(2)).unwrap();
            assert!(ids.contains(&event::STATS), "{ids:?}");
            assert_eq!(
                m.peer_state(Role::Truth).unwrap(),
                PeerState { alive: 1, dead: 0 }
            );
        }
        assert_eq!(m.peer_state(Role::Truth).unwrap(), PeerState::default());
        // Nothing pending: a timed wait returns empty after its timeout.
        let t0 = std::time::Instant::now();
        let ids = ev_m.wait(Duration::from_millis(50)).unwrap();
        assert!(ids.iter().all(|&i| i != event::STATS), "{ids:?}");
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

    /// A peer built against another layout version cannot even open the service:
    /// iceoryx2 compares the type name (same size and alignment here).
    #[test]
    fn another_layout_version_cannot_connect() {
        #[derive(Debug, Clone, Copy, ZeroCopySend)]
        #[type_name("klguard::NodeStats::v2")]
        #[repr(C)]
        struct NodeStatsV2 {
            bytes: [u64; 56],
        }
        assert_eq!(
            core::mem::size_of::<NodeStatsV2>(),
            core::mem::size_of::<NodeStats>()
        );
        let run = unique_run("ver");
        let ep = Endpoint::new(&run, Role::Truth).unwrap();
        let _ours = ep.stats_publisher().unwrap();
        let name = ServiceName::new(&service_name(&run, leaf::STATS)).unwrap();
        let theirs = ep
            .node()
            .service_builder(&name)
            .publish_subscribe::<NodeStatsV2>()
            .history_size(qos::STREAM_DEPTH)
            .subscriber_max_buffer_size(qos::STREAM_DEPTH)
            .enable_safe_overflow(false)
            .max_publishers(qos::MAX_PUBLISHERS)
            .max_subscribers(qos::MAX_SUBSCRIBERS)
            .max_nodes(qos::MAX_NODES)
            .open_or_create();
        let e = format!("{:?}", theirs.err().expect("a v2 peer must not connect"));
        assert!(e.contains("IncompatibleTypes"), "{e}");
    }
}
