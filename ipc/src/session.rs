//! The waits every process of a run makes, written once: for the plan (truth,
//! monitor, any simulator), and for the end of the run (guidance serving its plan,
//! a producer keeping its history for a late monitor). Both block on the run's events
//! with a period of [`qos::LIVENESS_PERIOD`], watch the named peer (see
//! [`crate::peer`]), end on a stop signal ([`crate::stop`]) and give up after a
//! timeout saying what was awaited. Events only
//! wake them up: the end of the run is the monitor's token-bearing RUN_OVER message,
//! a failure is the peer's liveness.

use core::time::Duration;
use std::time::Instant;

use iceoryx2::port::update_connections::UpdateConnections;

use crate::exit::{ExitStatus, Failure};
use crate::messages::{control_kind, Control, PlanHeader, PlanNode};
use crate::peer::{Liveness, PeerWatch};
use crate::runid::{RunIdentity, RunToken};
use crate::services::{
    leaf, qos, ControlPublisher, ControlSubscriber, Endpoint, Event, Events, PlanSubscriber, Role,
};
use crate::validate;

/// A plan as received, copied out of shared memory and validated.
#[derive(Debug, Clone)]
pub struct ReceivedPlan {
    pub header: PlanHeader,
    pub nodes: Vec<PlanNode>,
    /// What every later message of the run must carry.
    pub identity: RunIdentity,
}

/// Wait for the run's plan: announce the subscriber (PLAN_REQUEST) every
/// [`qos::REANNOUNCE`] until it arrives, validate it (with this launch's `token` when
/// known), watch guidance. A plan that fails validation is reported through
/// `on_refused` and the wait goes on (it may be a leftover of another launch).
pub fn wait_for_plan(
    ep: &Endpoint,
    events: &Events,
    sub: &PlanSubscriber,
    token: Option<RunToken>,
    timeout: Duration,
    mut on_refused: impl FnMut(&crate::ContractError),
) -> Result<ReceivedPlan, Failure> {
    let start = Instant::now();
    let mut last_announce: Option<Instant> = None;
    let mut guidance = PeerWatch::new(Role::Guidance);
    loop {
        crate::stop::check("waiting for the plan")?;
        let received = sub.receive().map_err(|cause| crate::IpcError::Receive {
            service: ep.service(leaf::PLAN),
            cause,
        })?;
        if let Some(sample) = received {
            let header = *sample.user_header();
            let nodes = sample.payload().to_vec();
            drop(sample);
            match validate::check_plan(&header, &nodes, &ep.run, token) {
                Ok(identity) => {
                    return Ok(ReceivedPlan {
                        header,
                        nodes,
                        identity,
                    })
                }
                Err(e) => on_refused(&e),
            }
        }
        if last_announce.is_none_or(|t| t.elapsed() >= qos::REANNOUNCE) {
            events.notify(Event::PlanRequest)?;
            last_announce = Some(Instant::now());
        }
        let g = guidance.poll(ep)?;
        if let Some(l) = g.filter(|l| l.is_lost()) {
            return Err(Failure::new(
                ExitStatus::PeerDied,
                format!(
                    "klguard-guidance of run {} {} before publishing the plan",
                    ep.run,
                    guidance.gone(l)
                ),
            ));
        }
        let elapsed = start.elapsed();
        if elapsed >= timeout {
            return Err(Failure::new(
                ExitStatus::Timeout,
                format!(
                    "timed out after {:.1} s waiting for the plan on service {} \
                     (is klguard-guidance running with --run-id {}?)",
                    elapsed.as_secs_f64(),
                    ep.service(leaf::PLAN),
                    ep.run
                ),
            ));
        }
        let woke = events.wait((timeout - elapsed).min(qos::LIVENESS_PERIOD))?;
        guidance.woke(&woke);
    }
}

/// How the wait for the end of the run ended, when not by a failure.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// The monitor announced RUN_OVER.
    Over,
    /// The wait's own limit passed first.
    TimedOut,
}

/// The RUN_OVER message among the control messages received, if any (others are
/// refused through `on_refused`).
pub fn run_over_received(
    sub: &ControlSubscriber,
    run: &RunIdentity,
    mut on_refused: impl FnMut(&crate::ContractError),
) -> Result<Option<Control>, crate::IpcError> {
    let mut over = None;
    while let Some(s) = sub.receive().map_err(|cause| crate::IpcError::Receive {
        service: crate::services::service_name(&run.id, leaf::CONTROL),
        cause,
    })? {
        let c = *s.payload();
        match validate::check_control(&c, run) {
            Ok(()) if c.kind == control_kind::RUN_OVER && c.sender == Role::Monitor.code() => {
                over = Some(c)
            }
            Ok(()) => {}
            Err(e) => on_refused(&e),
        }
    }
    Ok(over)
}

/// How long to wait for the end of the run, and whether the monitor is already known
/// to exist (so that its disappearance is a failure, not a monitor yet to come).
#[derive(Debug, Clone, Copy)]
pub struct Linger {
    pub timeout: Duration,
    pub monitor_seen: bool,
}

/// Wait until the monitor announces the end of the run (a valid RUN_OVER message),
/// is lost, or the linger's timeout passes. `on_wake` runs after every wake-up with
/// the events received (to deliver a history to a late subscriber); refused control
/// messages go to `on_refused`.
pub fn wait_for_run_over(
    ep: &Endpoint,
    events: &Events,
    control: &ControlSubscriber,
    run: &RunIdentity,
    linger: Linger,
    mut on_wake: impl FnMut(&[Event]) -> Result<(), Failure>,
    on_refused: impl FnMut(&crate::ContractError),
) -> Result<RunEnd, Failure> {
    let end = wait_for_run_over_or(
        ep,
        events,
        control,
        run,
        linger,
        |woke| on_wake(woke).map(|()| false),
        on_refused,
    )?;
    // This `on_wake` never ends the wait early.
    Ok(end.unwrap_or(RunEnd::TimedOut))
}

/// [`wait_for_run_over`] whose `on_wake` may end the wait early by returning true
/// (a re-plan to resume for): then `None`.
pub fn wait_for_run_over_or(
    ep: &Endpoint,
    events: &Events,
    control: &ControlSubscriber,
    run: &RunIdentity,
    linger: Linger,
    mut on_wake: impl FnMut(&[Event]) -> Result<bool, Failure>,
    mut on_refused: impl FnMut(&crate::ContractError),
) -> Result<Option<RunEnd>, Failure> {
    let (start, timeout) = (Instant::now(), linger.timeout);
    let mut monitor = PeerWatch::new(Role::Monitor);
    if linger.monitor_seen {
        monitor.saw();
    }
    loop {
        if run_over_received(control, run, &mut on_refused)?.is_some() {
            return Ok(Some(RunEnd::Over));
        }
        crate::stop::check("waiting for the end of the run")?;
        if let Some(l) = monitor.poll(ep)?.filter(|l| l.is_lost()) {
            // The announcement precedes the monitor's exit: look once more.
            if run_over_received(control, run, &mut on_refused)?.is_some() {
                return Ok(Some(RunEnd::Over));
            }
            let what = match l {
                Liveness::Died => monitor.gone(l),
                _ => format!("is gone (killed or {})", monitor.gone(l)),
            };
            return Err(Failure::new(
                ExitStatus::PeerDied,
                format!("klguard-monitor {what} before announcing the end of the run"),
            ));
        }
        let elapsed = start.elapsed();
        if elapsed >= timeout {
            return Ok(Some(RunEnd::TimedOut));
        }
        let woke = events.wait((timeout - elapsed).min(qos::LIVENESS_PERIOD))?;
        monitor.woke(&woke);
        if on_wake(&woke)? {
            return Ok(None);
        }
    }
}

/// What a producer's wait for its next node from a worker thread gave.
#[derive(Debug)]
pub enum Next<T> {
    /// The worker's next item.
    Item(T),
    /// The worker finished (its channel closed).
    Done,
    /// The monitor ended the run (its RUN_OVER message) before the worker finished:
    /// nobody needs the rest.
    RunOver,
}

/// A producer's wait for the items of its computing thread (a Monte Carlo's nodes),
/// which looks every [`qos::LIVENESS_PERIOD`] at what else may end it: a stop
/// signal, the monitor's RUN_OVER message or its loss (an error naming what was
/// published so far), no item for `timeout`.
pub struct WorkerWait {
    monitor: PeerWatch,
    timeout: Duration,
    last: Instant,
}

impl WorkerWait {
    /// `monitor_seen`: the monitor is known to exist already (see [`Linger`]).
    pub fn new(monitor_seen: bool, timeout: Duration) -> Self {
        let mut monitor = PeerWatch::new(Role::Monitor);
        if monitor_seen {
            monitor.saw();
        }
        WorkerWait {
            monitor,
            timeout,
            last: Instant::now(),
        }
    }

    /// The next item of `rx`; `sent` (the nodes published so far) is for messages.
    pub fn next<T>(
        &mut self,
        ep: &Endpoint,
        control: &ControlSubscriber,
        run: &RunIdentity,
        rx: &std::sync::mpsc::Receiver<T>,
        sent: u64,
    ) -> Result<Next<T>, Failure> {
        use std::sync::mpsc::RecvTimeoutError;
        loop {
            crate::stop::check(&format!("running (after {sent} nodes)"))?;
            // At most every liveness period, however fast the items come.
            if let Some(l) = self.monitor.poll(ep)?.filter(|l| l.is_lost()) {
                if run_over_received(control, run, |_| {})?.is_some() {
                    return Ok(Next::RunOver);
                }
                return Err(Failure::new(
                    ExitStatus::PeerDied,
                    format!(
                        "klguard-monitor {} before announcing the end of the run; stopped \
                         after {sent} nodes",
                        self.monitor.gone(l)
                    ),
                ));
            }
            if self.last.elapsed() >= self.timeout {
                return Err(Failure::new(
                    ExitStatus::Timeout,
                    format!(
                        "no node finished within {:.0} s (after {sent} nodes)",
                        self.timeout.as_secs_f64()
                    ),
                ));
            }
            match rx.recv_timeout(qos::LIVENESS_PERIOD) {
                Ok(item) => {
                    self.last = Instant::now();
                    return Ok(Next::Item(item));
                }
                Err(RecvTimeoutError::Disconnected) => return Ok(Next::Done),
                Err(RecvTimeoutError::Timeout) => {}
            }
        }
    }
}

/// Announce the end of the run (the monitor, after writing its report): the
/// token-bearing message, then the wake-up.
pub fn announce_run_over(
    publisher: &ControlPublisher,
    events: &Events,
    run: &RunIdentity,
    status: ExitStatus,
    nodes_expected: usize,
    nodes_received: usize,
) -> Result<(), crate::IpcError> {
    let mut c = Control::zeroed();
    c.run_id = run.id.to_bytes();
    c.run_token = run.token.get();
    c.sender = Role::Monitor.code();
    c.kind = control_kind::RUN_OVER;
    c.status = status.code() as u64;
    c.complete = u64::from(nodes_received == nodes_expected);
    c.nodes_expected = nodes_expected as u64;
    c.nodes_received = nodes_received as u64;
    publisher
        .send_copy(c)
        .map_err(|cause| crate::IpcError::Send {
            service: crate::services::service_name(&run.id, leaf::CONTROL),
            cause,
        })?;
    events.notify(Event::RunOver)
}

/// Deliver a publisher's history to subscribers that appeared since its last send.
pub fn update_connections(
    ep: &Endpoint,
    p: &impl UpdateConnections,
    leaf: &str,
) -> Result<(), crate::IpcError> {
    p.update_connections()
        .map_err(|cause| crate::IpcError::Connections {
            service: ep.service(leaf),
            cause,
        })
}

/// Run `body`; if it fails, wake the run with this role's FAILED event before
/// returning the error, so that peers waiting on this process look at it at once.
pub fn announce_failure<T, E>(
    events: &Events,
    role: Role,
    body: impl FnOnce() -> Result<T, E>,
) -> Result<T, E> {
    let r = body();
    if r.is_err() {
        if let Some(e) = role.failed_event() {
            let _ = events.notify(e);
        }
    }
    r
}
