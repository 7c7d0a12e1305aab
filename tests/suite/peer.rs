//! The test process as an iceoryx2 peer of a run, through the `klguard_ipc` contract
//! crate: for the tests that play a misbehaving simulator (they write messages by
//! hand) and for the few waits that have no output to read (a process that has joined
//! the run but prints nothing yet).

use std::time::{Duration, Instant};

use klguard_ipc::messages::{NodeStats, PlanHeader, PlanNode};
use klguard_ipc::{Endpoint, Event, Events, Role, RunId};

/// The plan as an in-test peer receives it over iceoryx2.
pub struct ReceivedPlan {
    pub header: PlanHeader,
    pub nodes: Vec<PlanNode>,
}

/// Subscribe to the run's plan and wait for it (announcing PLAN_REQUEST, as the
/// contract's section 5 asks), at most `limit`.
pub fn receive_plan(ep: &Endpoint, events: &Events, limit: Duration) -> ReceivedPlan {
    let sub = ep.plan_subscriber().unwrap();
    let start = Instant::now();
    let mut last = None::<Instant>;
    loop {
        if let Some(s) = sub.receive().unwrap() {
            return ReceivedPlan {
                header: *s.user_header(),
                nodes: s.payload().to_vec(),
            };
        }
        if last.is_none_or(|t| t.elapsed() >= Duration::from_millis(300)) {
            events.notify(Event::PlanRequest).unwrap();
            last = Some(Instant::now());
        }
        assert!(
            start.elapsed() < limit,
            "no plan for run {} within {limit:?}",
            ep.run
        );
        let _ = events.wait(Duration::from_millis(100)).unwrap();
    }
}

/// Statistics that agree exactly with the plan at node k (mean and covariance of the
/// plan, every particle arrived, no violation): a valid message.
pub fn stats_like_plan(run: &RunId, producer: u64, particles: u64, n: &PlanNode) -> NodeStats {
    let mut s = NodeStats::zeroed();
    s.run_id = run.to_bytes();
    s.run_token = n.run_token;
    s.plan_version = n.plan_version;
    s.producer_id = producer;
    s.k = n.k;
    s.particles = particles;
    s.count = particles;
    s.mean = n.mean;
    s.cov = n.cov;
    s
}

/// Looks at a run's iceoryx2 nodes (as the launcher role, which no binary takes).
pub struct Probe {
    ep: Endpoint,
}

impl Probe {
    pub fn new(run: &str) -> Self {
        let ep = Endpoint::new(&RunId::new(run).unwrap(), Role::Launcher).unwrap();
        Probe { ep }
    }

    /// Whether a process of `role` has joined the run and is alive.
    pub fn alive(&self, role: Role) -> bool {
        self.ep.peer_state(role).unwrap().alive > 0
    }

    /// Whether the claim of `role` in the run exists (a process holds it: a process
    /// is alive before it claims, so liveness alone does not say this).
    pub fn claimed(&self, role: Role) -> bool {
        use iceoryx2::prelude::*;
        let name = self.ep.service(&klguard_ipc::claim::claim_leaf(role));
        let name = ServiceName::new(&name).unwrap();
        <klguard_ipc::services::Svc as Service>::does_exist(
            &name,
            Config::global_config(),
            MessagingPattern::Event,
        )
        .unwrap()
    }
}
