//! Waiting for the plan (truth and monitor): announce the subscriber with
//! PLAN_REQUEST (guidance then delivers its history to it), block on the run's events,
//! watch guidance's liveness, and give up after a timeout with a message saying what
//! was awaited.

use std::time::{Duration, Instant};

use anyhow::Result;
use klguard_ipc::messages::{PlanHeader, PlanNode};
use klguard_ipc::services::{event, leaf, qos, service_name, PlanSubscriber};
use klguard_ipc::{validate, Endpoint, Events, Role};

use super::{exit, Failure};
use crate::log;

/// A plan as received, copied out of shared memory and validated.
pub struct ReceivedPlan {
    pub header: PlanHeader,
    pub nodes: Vec<PlanNode>,
}

/// Re-announce the subscriber this often while waiting (in case guidance's listener
/// did not exist yet when the first PLAN_REQUEST went out).
const REANNOUNCE: Duration = Duration::from_millis(500);

pub fn wait_for_plan(
    ep: &Endpoint,
    events: &Events,
    sub: &PlanSubscriber,
    timeout: Duration,
) -> Result<ReceivedPlan> {
    let start = Instant::now();
    let mut last_announce: Option<Instant> = None;
    let mut last_liveness = Instant::now() - qos::LIVENESS_PERIOD;
    let mut guidance_seen = false;
    loop {
        if let Some(sample) = sub.receive()? {
            let header = *sample.user_header();
            let nodes = sample.payload().to_vec();
            drop(sample);
            validate::check_plan(&header, &nodes, &ep.run).map_err(|e| {
                anyhow::anyhow!(
                    "the plan on {} is unusable: {e}",
                    service_name(&ep.run, leaf::PLAN)
                )
            })?;
            log!(
                "plan received after {:.3} s: {} nodes",
                start.elapsed().as_secs_f64(),
                header.node_count
            );
            return Ok(ReceivedPlan { header, nodes });
        }
        if last_announce.is_none_or(|t| t.elapsed() >= REANNOUNCE) {
            events.notify(event::PLAN_REQUEST)?;
            last_announce = Some(Instant::now());
        }
        if last_liveness.elapsed() >= qos::LIVENESS_PERIOD {
            last_liveness = Instant::now();
            let g = ep.peer_state(Role::Guidance)?;
            if g.alive > 0 {
                guidance_seen = true;
            } else if g.dead > 0 || guidance_seen {
                return Err(Failure::new(
                    exit::PEER_DIED,
                    format!(
                        "klguard-guidance of run {} {} before publishing the plan",
                        ep.run,
                        if g.dead > 0 { "died" } else { "exited" }
                    ),
                )
                .into());
            }
        }
        let elapsed = start.elapsed();
        if elapsed >= timeout {
            return Err(Failure::new(
                exit::TIMEOUT,
                format!(
                    "timed out after {:.1} s waiting for the plan on service {} \
                     (is klguard-guidance running with --run-id {}?)",
                    elapsed.as_secs_f64(),
                    service_name(&ep.run, leaf::PLAN),
                    ep.run
                ),
            )
            .into());
        }
        let wait = (timeout - elapsed).min(qos::LIVENESS_PERIOD);
        if events.wait(wait)?.contains(&event::GUIDANCE_FAILED) {
            return Err(Failure::new(
                exit::PEER_DIED,
                format!(
                    "klguard-guidance of run {} gave up before publishing the plan",
                    ep.run
                ),
            )
            .into());
        }
    }
}
