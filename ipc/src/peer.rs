//! Is a named peer there, gone after finishing its part, exited too early, or dead?
//! One rule for every process, in two parts: [`judge`] decides from what is known
//! (pure, unit-tested); [`PeerWatch`] gathers what is known: iceoryx2's node states
//! (`Node::list` by the peer's node name, at most every [`qos::LIVENESS_PERIOD`] or at
//! once after a wake-up that may concern the peer) and the evidence of the peer's
//! token-bearing messages.
//!
//! Why both: iceoryx2 removes the resources of *every* dead node whenever any process
//! creates a node, so a killed peer may be gone (not listed Dead) by the time a look
//! happens. A peer that was listed Alive once, or that sent this run a valid message,
//! existed: gone without finishing, it exited too early (or was killed and cleaned).
//! Events never count as evidence: they carry no sender.

use std::time::Instant;

use crate::error::IpcError;
use crate::services::{qos, Endpoint, Event, PeerState, Role};

/// What one look concluded about a peer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Liveness {
    /// At least one node of the peer's role is alive.
    Alive,
    /// Not seen yet and no dead node: it may not have started.
    NotYet,
    /// Gone after it finished its part (its exit is expected).
    Finished,
    /// A dead node of its role: it was killed.
    Died,
    /// Gone without finishing, after it was seen: it exited (or was killed and
    /// cleaned by another process before this look).
    Exited,
}

impl Liveness {
    /// Gone without having finished its part.
    pub fn is_lost(self) -> bool {
        matches!(self, Liveness::Died | Liveness::Exited)
    }

    /// "died" or "exited" (for messages).
    pub fn verb(self) -> &'static str {
        match self {
            Liveness::Died => "died",
            _ => "exited",
        }
    }
}

/// The rule: alive wins; then a peer that finished may go; a dead node means killed;
/// a peer seen before and now gone exited; otherwise it has not come yet.
pub fn judge(state: PeerState, seen: bool, finished: bool) -> Liveness {
    if state.alive > 0 {
        Liveness::Alive
    } else if finished {
        Liveness::Finished
    } else if state.dead > 0 {
        Liveness::Died
    } else if seen {
        Liveness::Exited
    } else {
        Liveness::NotYet
    }
}

/// The watch over one peer role.
#[derive(Debug, Clone)]
pub struct PeerWatch {
    pub role: Role,
    /// One process of the role (a shard's `shard-<i>`); None: any process of it.
    pub instance: Option<String>,
    seen: bool,
    finished: bool,
    next_look: Option<Instant>,
    /// The role's FAILED event arrived (for messages only: events carry no sender).
    failed_event: bool,
}

impl PeerWatch {
    pub fn new(role: Role) -> Self {
        PeerWatch {
            role,
            instance: None,
            seen: false,
            finished: false,
            next_look: None,
            failed_event: false,
        }
    }

    /// The watch over one process of a role: the node
    /// `klguard/<run-id>/<role>/<instance>` only.
    pub fn instance(role: Role, instance: &str) -> Self {
        PeerWatch {
            instance: Some(instance.to_string()),
            ..PeerWatch::new(role)
        }
    }

    /// A valid message of this run came from the peer: it exists.
    pub fn saw(&mut self) {
        self.seen = true;
    }

    /// The peer has done its part (its exit is no failure).
    pub fn finished(&mut self) {
        self.finished = true;
    }

    /// Forget the past peer (a restart is awaited: only a new one counts).
    pub fn reset(&mut self) {
        self.seen = false;
        self.finished = false;
    }

    pub fn was_seen(&self) -> bool {
        self.seen
    }

    /// Look at the next [`PeerWatch::poll`] whatever the period.
    pub fn look_now(&mut self) {
        self.next_look = None;
    }

    /// The events of a wake-up: the role's FAILED event or PEER_DIED makes the next
    /// poll look at once (the FAILED event is remembered for [`PeerWatch::gone`]).
    pub fn woke(&mut self, events: &[Event]) {
        let failed = self.role.failed_event();
        if events.iter().any(|e| Some(*e) == failed) {
            self.failed_event = true;
            self.look_now();
        }
        if events.contains(&Event::PeerDied) {
            self.look_now();
        }
    }

    /// How a lost peer went, for a message: "died", "exited", and whether its
    /// FAILED event came first (it gave up and said so; an event carries no sender, so
    /// this is only a hint).
    pub fn gone(&self, l: Liveness) -> String {
        match self.role.failed_event().filter(|_| self.failed_event) {
            Some(e) => format!("{} after a {} event (it gave up)", l.verb(), e.name()),
            None => l.verb().to_string(),
        }
    }

    /// Look now.
    pub fn look(&mut self, ep: &Endpoint) -> Result<Liveness, IpcError> {
        self.next_look = Some(Instant::now() + qos::LIVENESS_PERIOD);
        let state = match &self.instance {
            Some(i) => ep.instance_state(self.role, i)?,
            None => ep.peer_state(self.role)?,
        };
        let l = judge(state, self.seen, self.finished);
        self.seen |= l == Liveness::Alive;
        Ok(l)
    }

    /// Look if the period has passed (or [`PeerWatch::look_now`] asked for it).
    pub fn poll(&mut self, ep: &Endpoint) -> Result<Option<Liveness>, IpcError> {
        if self.next_look.is_some_and(|t| Instant::now() < t) {
            return Ok(None);
        }
        self.look(ep).map(Some)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn st(alive: usize, dead: usize) -> PeerState {
        PeerState { alive, dead }
    }

    #[test]
    fn alive_wins_over_everything() {
        for (seen, finished) in [(false, false), (true, false), (true, true)] {
            assert_eq!(judge(st(1, 1), seen, finished), Liveness::Alive);
        }
    }

    #[test]
    fn a_finished_peer_may_go_even_if_it_looks_dead_while_it_exits() {
        assert_eq!(judge(st(0, 1), true, true), Liveness::Finished);
        assert_eq!(judge(st(0, 0), true, true), Liveness::Finished);
        assert!(!Liveness::Finished.is_lost());
    }

    #[test]
    fn a_dead_node_is_a_death_seen_or_not() {
        assert_eq!(judge(st(0, 1), false, false), Liveness::Died);
        assert_eq!(judge(st(0, 2), true, false), Liveness::Died);
        assert_eq!(Liveness::Died.verb(), "died");
    }

    #[test]
    fn gone_after_being_seen_is_an_early_exit_and_unseen_is_not_yet() {
        assert_eq!(judge(st(0, 0), true, false), Liveness::Exited);
        assert_eq!(Liveness::Exited.verb(), "exited");
        assert_eq!(judge(st(0, 0), false, false), Liveness::NotYet);
        assert!(!Liveness::NotYet.is_lost());
    }

    /// The watch remembers a peer seen alive, or known from its messages.
    #[test]
    fn the_watch_remembers_the_evidence() {
        let run = crate::RunId::new(&format!("ut-watch-{}", std::process::id())).unwrap();
        crate::init_iceoryx_logging();
        let me = Endpoint::new(&run, Role::Guidance).unwrap();
        let mut w = PeerWatch::new(Role::Monitor);
        assert_eq!(w.look(&me).unwrap(), Liveness::NotYet);
        {
            let _m = Endpoint::new(&run, Role::Monitor).unwrap();
            assert_eq!(w.poll(&me).unwrap(), None, "within the period");
            w.look_now();
            assert_eq!(w.poll(&me).unwrap(), Some(Liveness::Alive));
        }
        assert_eq!(w.look(&me).unwrap(), Liveness::Exited);
        w.finished();
        assert_eq!(w.look(&me).unwrap(), Liveness::Finished);
        // A watch over one shard sees that shard only.
        let mut s1 = PeerWatch::instance(Role::Truth, "shard-1");
        {
            let _s0 = Endpoint::new_instance(&run, Role::Truth, "shard-0").unwrap();
            assert_eq!(s1.look(&me).unwrap(), Liveness::NotYet);
            let _s1 = Endpoint::new_instance(&run, Role::Truth, "shard-1").unwrap();
            assert_eq!(s1.look(&me).unwrap(), Liveness::Alive);
            // The role's watch sees every shard.
            assert_eq!(
                PeerWatch::new(Role::Truth).look(&me).unwrap(),
                Liveness::Alive
            );
        }
        assert_eq!(s1.look(&me).unwrap(), Liveness::Exited);
        let mut t = PeerWatch::new(Role::Truth);
        t.saw();
        assert_eq!(t.look(&me).unwrap(), Liveness::Exited);
        t.reset();
        assert_eq!(t.look(&me).unwrap(), Liveness::NotYet);
    }

    /// A FAILED event of the watched role is named when the peer is found gone;
    /// another role's is not.
    #[test]
    fn a_failed_event_before_the_exit_is_named() {
        let mut w = PeerWatch::new(Role::Truth);
        assert_eq!(w.gone(Liveness::Exited), "exited");
        w.woke(&[Event::GuidanceFailed, Event::Stats]);
        assert_eq!(w.gone(Liveness::Exited), "exited");
        w.woke(&[Event::TruthFailed]);
        assert_eq!(
            w.gone(Liveness::Exited),
            "exited after a TRUTH_FAILED event (it gave up)"
        );
        assert_eq!(
            w.gone(Liveness::Died),
            "died after a TRUTH_FAILED event (it gave up)"
        );
    }
}
