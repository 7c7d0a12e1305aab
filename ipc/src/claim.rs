//! The claim of a role in a run: at most one live process per role and run id.
//!
//! A process claims its role by *creating* (never opening) the event service
//! `klguard/<run-id>/claim/<role>` and holding it for its lifetime. iceoryx2 creates a
//! service's static config with an exclusive create, so of two processes that claim at
//! the same moment exactly one succeeds; the other learns who holds the claim (the
//! holder's node name and pid) and refuses to start. The claim disappears when its
//! holder exits; a SIGKILLed holder leaves a dead node whose stale resources (the
//! claim among them) are removed by whoever finds it, so a restart after a crash can
//! claim again.
//!
//! The launcher claims `launcher`, each child its own role: a second `klguard run`
//! with an id in use fails before it starts anything, and so does a second process of
//! a role started by hand. Nothing of the first run is opened by the refused process.

use core::time::Duration;
use std::time::Instant;

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventCreateError;
use iceoryx2::service::port_factory::event as ev_factory;

use crate::error::IpcError;
use crate::runid::RunId;
use crate::services::{leaf, Endpoint, Role, Svc};

/// How long a claim waits for a dead holder's claim to be cleaned away.
pub const STALE_CLAIM_WAIT: Duration = Duration::from_secs(2);

/// A held claim; dropping it releases the role.
pub struct Claim {
    _service: ev_factory::PortFactory<Svc>,
}

/// Why a claim failed.
#[derive(Debug, thiserror::Error)]
pub enum ClaimError {
    /// Another live process holds the role in this run.
    #[error("run id {run} is in use: {holder} already holds {service}; choose another run id")]
    InUse {
        run: RunId,
        service: String,
        /// The holder's iceoryx2 node name and pid.
        holder: String,
    },
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

/// `claim/<role>`.
pub fn claim_leaf(role: Role) -> String {
    format!("{}/{}", leaf::CLAIM, role.as_str())
}

/// `claim/<role>/<instance>` for one of several processes of a role (a shard).
pub fn instance_claim_leaf(role: Role, instance: &str) -> String {
    format!("{}/{instance}", claim_leaf(role))
}

/// Who holds an existing claim service.
enum Holder {
    Alive(String),
    Dead,
    Unknown,
}

fn holder(ep: &Endpoint, name: &ServiceName) -> Result<Holder, IpcError> {
    let details = <Svc as Service>::details(name, Config::global_config(), MessagingPattern::Event)
        .map_err(|cause| IpcError::Details {
            service: name.as_str().to_string(),
            cause,
        })?;
    let Some(nodes) = details.and_then(|d| d.dynamic_details).map(|d| d.nodes) else {
        return Ok(Holder::Unknown);
    };
    let mut dead = Vec::new();
    for n in nodes {
        match n {
            NodeState::Alive(v) if v.id() != ep.node().id() => {
                let who = v.details().as_ref().map_or_else(
                    || "a live process".to_string(),
                    |d| format!("{} (pid {})", d.name().as_str(), d.process_id()),
                );
                return Ok(Holder::Alive(who));
            }
            NodeState::Dead(v) => dead.push(v),
            _ => {}
        }
    }
    if dead.is_empty() {
        return Ok(Holder::Unknown);
    }
    for v in dead {
        // Another process may be cleaning it at the same time; that is fine.
        let _ = v.try_remove_stale_resources();
    }
    Ok(Holder::Dead)
}

impl Endpoint {
    /// Claim this endpoint's role in its run (see the module docs).
    pub fn claim(&self) -> Result<Claim, ClaimError> {
        let leaf = match &self.instance {
            Some(i) => instance_claim_leaf(self.role, i),
            None => claim_leaf(self.role),
        };
        let name = self.iox_name(&leaf)?;
        let deadline = Instant::now() + STALE_CLAIM_WAIT;
        loop {
            let created = self
                .node()
                .service_builder(&name)
                .event()
                .max_notifiers(1)
                .max_listeners(1)
                .max_nodes(1)
                .disable_notifier_created_event()
                .disable_notifier_dropped_event()
                .create();
            let service = self.service(&leaf);
            match created {
                Ok(f) => return Ok(Claim { _service: f }),
                Err(
                    EventCreateError::AlreadyExists
                    | EventCreateError::IsBeingCreatedByAnotherInstance,
                ) => match holder(self, &name)? {
                    Holder::Alive(holder) => {
                        return Err(ClaimError::InUse {
                            run: self.run.clone(),
                            service,
                            holder,
                        })
                    }
                    Holder::Dead | Holder::Unknown if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    _ => {
                        return Err(ClaimError::InUse {
                            run: self.run.clone(),
                            service,
                            holder: "a process that is starting or was killed (its claim \
                                     was not released within 2 s)"
                                .to_string(),
                        })
                    }
                },
                Err(cause) => return Err(IpcError::EventCreate { service, cause }.into()),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::runid::unique_test_run as unique_run;

    /// One holder per role and run; the claim is free again once released; other
    /// roles and other runs are independent.
    #[test]
    fn a_role_is_claimed_once_per_run() {
        let run = unique_run("claim");
        let a = Endpoint::new(&run, Role::Monitor).unwrap();
        let held = a.claim().unwrap();
        let b = Endpoint::new(&run, Role::Monitor).unwrap();
        match b.claim() {
            Err(ClaimError::InUse {
                run: r,
                service,
                holder,
            }) => {
                assert_eq!(r, run);
                assert_eq!(service, format!("klguard/{run}/claim/monitor"));
                assert!(
                    holder.contains(&format!("klguard/{run}/monitor")),
                    "{holder}"
                );
                assert!(holder.contains(&std::process::id().to_string()), "{holder}");
            }
            other => panic!("second claim: {:?}", other.map(|_| ())),
        }
        let t = Endpoint::new(&run, Role::Truth).unwrap();
        let _truth = t.claim().unwrap();
        // Each shard of a role has its own claim, held once.
        let s0 = Endpoint::new_instance(&run, Role::Truth, "shard-0").unwrap();
        let _s0 = s0.claim().unwrap();
        let s1 = Endpoint::new_instance(&run, Role::Truth, "shard-1").unwrap();
        let _s1 = s1.claim().unwrap();
        let again = Endpoint::new_instance(&run, Role::Truth, "shard-1").unwrap();
        match again.claim() {
            Err(ClaimError::InUse { service, .. }) => {
                assert_eq!(service, format!("klguard/{run}/claim/truth/shard-1"))
            }
            other => panic!("second claim of shard 1: {:?}", other.map(|_| ())),
        }
        let other = Endpoint::new(&unique_run("claim2"), Role::Monitor).unwrap();
        let _other = other.claim().unwrap();
        drop(held);
        let _again = b.claim().unwrap();
    }

    /// Of many simultaneous claims of one role, exactly one succeeds.
    #[test]
    fn simultaneous_claims_have_one_winner() {
        let run = unique_run("race");
        let barrier = std::sync::Barrier::new(6);
        let results: Vec<bool> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..6)
                .map(|_| {
                    s.spawn(|| {
                        let ep = Endpoint::new(&run, Role::Guidance).unwrap();
                        barrier.wait();
                        let got = ep.claim();
                        let won = got.is_ok();
                        // Hold it until every thread has tried.
                        std::thread::sleep(Duration::from_millis(300));
                        drop(got);
                        won
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(results.iter().filter(|w| **w).count(), 1, "{results:?}");
    }
}
