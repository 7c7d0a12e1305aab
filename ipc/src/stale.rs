//! The services of a run that nobody can use any more, found and removed before a
//! launch claims its run id and after its children end.
//!
//! A process killed while it creates an iceoryx2 service leaves it half-created: its
//! static configuration still locked (iceoryx2 writes it with owner-write permission
//! and makes it read-only once complete), or complete but without the dynamic
//! configuration that holds its ports. Every later open of the service then waits for
//! the creation to finish and fails with `HangsInCreation`, every create with
//! `AlreadyExists`, and iceoryx2's own dead-node cleanup does not remove a locked
//! configuration: the run id would stay unusable. A service whose remover was killed
//! stays `IsMarkedForDestruction` the same way.
//!
//! The rule ([`Endpoint::clean_stale_services`]): when no live process of the run
//! exists besides the caller, every service of the run that no live process has open
//! and whose static configuration is older than iceoryx2's creation timeout (so that
//! no creator can still be at work on it) is removed. A run's services are the fixed
//! set of [`run_services`] (the contract's names), so a locked configuration, which
//! iceoryx2's service list does not show, is found by its name.

use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::time::SystemTime;

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use iceoryx2::service::service_hash::ServiceHash;

use crate::claim::{claim_leaf, instance_claim_leaf};
use crate::error::IpcError;
use crate::runid::RunId;
use crate::services::{leaf, service_name, Endpoint, Role, Svc};
use crate::shard;

/// Every service a run may have, with its messaging pattern: the streams, the events,
/// and the claim of every role and shard.
pub fn run_services(run: &RunId) -> Vec<(String, MessagingPattern)> {
    let pubsub = [
        leaf::PLAN,
        leaf::STATS,
        leaf::END,
        leaf::VERDICT,
        leaf::SNAPSHOT,
        leaf::CLOUD,
        leaf::CONTROL,
        leaf::SHARD_SUMS,
        leaf::SHARD_END,
        leaf::SHARD_SNAPSHOT,
    ];
    let roles = [
        Role::Guidance,
        Role::Truth,
        Role::Monitor,
        Role::Launcher,
        Role::Relay,
    ];
    let mut events = vec![leaf::EVENTS.to_string()];
    events.extend(roles.iter().map(|r| claim_leaf(*r)));
    events.extend(
        (0..shard::MAX_SHARDS).map(|i| instance_claim_leaf(Role::Truth, &shard::instance(i))),
    );
    pubsub
        .iter()
        .map(|l| (service_name(run, l), MessagingPattern::PublishSubscribe))
        .chain(
            events
                .iter()
                .map(|l| (service_name(run, l), MessagingPattern::Event)),
        )
        .collect()
}

/// Why a service was found unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stale {
    /// Its static configuration is still locked: its creator was killed.
    HalfCreated,
    /// It exists with no live process using it (no ports, or a removal that was
    /// killed half-way).
    Abandoned,
}

/// One service removed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Removed {
    pub service: String,
    pub why: Stale,
}

impl core::fmt::Display for Removed {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let why = match self.why {
            Stale::HalfCreated => "half-created by a killed process",
            Stale::Abandoned => "left by killed processes",
        };
        write!(f, "{} ({why})", self.service)
    }
}

/// The file of a service's static configuration (iceoryx2's layout of its service
/// directory, from the configuration in use).
fn static_config_file(config: &Config, name: &ServiceName, pattern: MessagingPattern) -> PathBuf {
    let hash = ServiceHash::new::<<Svc as Service>::ServiceNameHasher>(name, pattern);
    let g = &config.global;
    PathBuf::from(g.service_dir().to_string()).join(format!(
        "{}{}{}",
        g.prefix,
        hash.as_str(),
        g.service.static_config_storage_suffix
    ))
}

/// Whether some live process has the service open.
fn in_use(name: &ServiceName, pattern: MessagingPattern) -> bool {
    match <Svc as Service>::details(name, Config::global_config(), pattern) {
        Ok(Some(d)) => d
            .dynamic_details
            .is_some_and(|d| d.nodes.iter().any(|n| matches!(n, NodeState::Alive(_)))),
        _ => false,
    }
}

impl Endpoint {
    /// Remove the run's unusable services, as the module docs say; what was removed.
    /// Nothing is touched while another live process of the run exists. A service that
    /// cannot be removed is an error naming it.
    pub fn clean_stale_services(&self) -> Result<Vec<Removed>, IpcError> {
        if self.others_alive()? {
            return Ok(Vec::new());
        }
        let config = Config::global_config();
        let settle = config.global.creation_timeout;
        let mut removed = Vec::new();
        for (service, pattern) in run_services(&self.run) {
            let name = ServiceName::new(&service).map_err(|cause| IpcError::ServiceName {
                name: service.clone(),
                cause,
            })?;
            let file = static_config_file(config, &name, pattern);
            let Ok(meta) = std::fs::metadata(&file) else {
                continue;
            };
            let age = meta
                .modified()
                .ok()
                .and_then(|m| SystemTime::now().duration_since(m).ok())
                .unwrap_or_default();
            if age < settle || in_use(&name, pattern) {
                continue;
            }
            let locked = meta.permissions().mode() & 0o200 != 0;
            let fail = |cause: String| IpcError::StaleService {
                service: service.clone(),
                cause,
            };
            let why = if locked {
                std::fs::remove_file(&file)
                    .or_else(|e| match e.kind() {
                        std::io::ErrorKind::NotFound => Ok(()),
                        _ => Err(e),
                    })
                    .map_err(|e| fail(format!("{}: {e}", file.display())))?;
                Stale::HalfCreated
            } else {
                // SAFETY: no live process of the run exists besides this one, which
                // does not have the service open, and the service is older than any
                // creation still at work.
                unsafe { self.node().force_remove_service(&name, pattern) }
                    .map_err(|e| fail(format!("{e:?}")))?;
                Stale::Abandoned
            };
            removed.push(Removed { service, why });
        }
        Ok(removed)
    }

    /// Whether a live node of this run other than this endpoint's exists.
    fn others_alive(&self) -> Result<bool, IpcError> {
        let prefix = format!("klguard/{}/", self.run);
        let me = *self.node().id();
        let mut found = false;
        Node::<Svc>::list(Config::global_config(), |s| {
            if let NodeState::Alive(v) = &s {
                let ours = v
                    .details()
                    .as_ref()
                    .is_some_and(|d| d.name().as_str().starts_with(&prefix));
                if ours && *v.id() != me {
                    found = true;
                    return CallbackProgression::Stop;
                }
            }
            CallbackProgression::Continue
        })
        .map_err(|cause| IpcError::NodeList { cause })?;
        Ok(found)
    }
}

/// What [`Endpoint::clean_run`] found and removed.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Cleaned {
    /// Dead nodes of the run whose stale resources were removed.
    pub dead_nodes: usize,
    pub services: Vec<Removed>,
}

impl Cleaned {
    /// A line for the log when anything was removed.
    pub fn describe(&self, run: &RunId) -> Option<String> {
        let mut parts = Vec::new();
        if self.dead_nodes > 0 {
            parts.push(format!(
                "the stale iceoryx2 resources of {} killed process(es)",
                self.dead_nodes
            ));
        }
        if !self.services.is_empty() {
            let names: Vec<String> = self.services.iter().map(|r| r.to_string()).collect();
            parts.push(format!("the unusable services {}", names.join(", ")));
        }
        (!parts.is_empty()).then(|| format!("removed {} of run {run}", parts.join(" and ")))
    }
}

impl Endpoint {
    /// Everything killed processes of the run left: their dead nodes
    /// ([`Endpoint::clean_dead_nodes`]), then the unusable services
    /// ([`Endpoint::clean_stale_services`]). The launcher calls it before it claims the
    /// run id and after its children end, so that no run leaves the id unusable.
    pub fn clean_run(&self) -> Result<Cleaned, IpcError> {
        let dead_nodes = self.clean_dead_nodes()?;
        let services = self.clean_stale_services()?;
        Ok(Cleaned {
            dead_nodes,
            services,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::time::Duration;
    use iceoryx2::service::port_factory::PortFactory;

    use crate::runid::unique_test_run as unique_run;

    fn backdate(file: &std::path::Path, by: Duration) {
        let f = std::fs::File::open(file).unwrap();
        f.set_modified(SystemTime::now() - by).unwrap();
    }

    fn snapshot_file(run: &RunId) -> PathBuf {
        let name = ServiceName::new(&service_name(run, leaf::SNAPSHOT)).unwrap();
        static_config_file(
            Config::global_config(),
            &name,
            MessagingPattern::PublishSubscribe,
        )
    }

    /// What a process SIGKILLed while it creates a service leaves: the static
    /// configuration locked. iceoryx2 itself cannot open the service then
    /// (`HangsInCreation`); it is removed when nobody else of the run lives and the
    /// file is older than a creation, and the service opens again. A service a live
    /// process has open is kept.
    #[test]
    fn a_half_created_service_is_removed_and_opens_again() {
        let run = unique_run("halfmade");
        let launcher = Endpoint::new(&run, Role::Launcher).unwrap();
        // The launcher's own service (it also makes iceoryx2's service directory).
        let events = launcher.events().unwrap();
        let file = snapshot_file(&run);
        std::fs::write(&file, b"").unwrap();
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
        {
            let monitor = Endpoint::new(&run, Role::Monitor).unwrap();
            match monitor.snapshot_service() {
                Err(IpcError::PublishSubscribe { cause, .. }) => assert_eq!(
                    cause,
                    iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                        iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError::HangsInCreation
                    )
                ),
                other => panic!("a locked configuration opened: {:?}", other.map(|_| ())),
            }
            backdate(&file, Duration::from_secs(5));
            // Another live process of the run: nothing is touched.
            assert_eq!(launcher.clean_stale_services().unwrap(), vec![]);
            assert!(file.exists());
        }
        // Younger than a creation: it may still be at work.
        backdate(&file, Duration::ZERO);
        assert_eq!(launcher.clean_stale_services().unwrap(), vec![]);
        assert!(file.exists());
        backdate(&file, Duration::from_secs(5));
        let events_file = static_config_file(
            Config::global_config(),
            &ServiceName::new(&service_name(&run, leaf::EVENTS)).unwrap(),
            MessagingPattern::Event,
        );
        backdate(&events_file, Duration::from_secs(5));
        let removed = launcher.clean_stale_services().unwrap();
        assert_eq!(
            removed,
            vec![Removed {
                service: service_name(&run, leaf::SNAPSHOT),
                why: Stale::HalfCreated
            }]
        );
        assert!(!file.exists());
        let monitor = Endpoint::new(&run, Role::Monitor).unwrap();
        let _snapshot = monitor.snapshot_service().unwrap();
        // The launcher's events service, in use, is still the same service.
        events.notify(crate::services::Event::Stats).unwrap();
        assert!(events_file.exists());
    }

    /// A complete static configuration whose dynamic configuration is gone (its
    /// creator killed between the two): iceoryx2 cannot open it, the cleanup removes it.
    #[test]
    fn a_service_without_its_ports_record_is_removed_and_opens_again() {
        let run = unique_run("noports");
        let name = ServiceName::new(&service_name(&run, leaf::STATS)).unwrap();
        {
            // Made by a process outside the run, with the contract's settings.
            let outsider = NodeBuilder::new()
                .name(&NodeName::new("ut-outsider").unwrap())
                .create::<Svc>()
                .unwrap();
            let b = outsider
                .service_builder(&name)
                .publish_subscribe::<crate::messages::NodeStats>();
            let f = crate::services::with_spec(b, &crate::services::spec::stats())
                .create()
                .unwrap();
            // SAFETY: the test's own service; its factory (which holds the node) is
            // leaked so that nothing touches the removed record again.
            unsafe {
                iceoryx2::testing::remove_dynamic_config::<Svc>(
                    Config::global_config(),
                    f.unique_service_id(),
                )
            };
            std::mem::forget(f);
        }
        let monitor = Endpoint::new(&run, Role::Monitor).unwrap();
        let e = monitor.stats_service().map(|_| ()).unwrap_err();
        assert!(format!("{e:?}").contains("HangsInCreation"), "{e:?}");
        drop(monitor);
        let file = static_config_file(
            Config::global_config(),
            &name,
            MessagingPattern::PublishSubscribe,
        );
        assert!(file.exists());
        backdate(&file, Duration::from_secs(5));
        let launcher = Endpoint::new(&run, Role::Launcher).unwrap();
        let cleaned = launcher.clean_run().unwrap();
        assert_eq!(
            cleaned.services,
            vec![Removed {
                service: service_name(&run, leaf::STATS),
                why: Stale::Abandoned
            }]
        );
        assert!(cleaned
            .describe(&run)
            .unwrap()
            .contains(&format!("klguard/{run}/stats (left by killed processes)")));
        assert!(!file.exists());
        let monitor = Endpoint::new(&run, Role::Monitor).unwrap();
        let _stats = monitor.stats_service().unwrap();
    }

    /// Every service an endpoint opens is one of [`run_services`], with its pattern
    /// (a service missing from the list could never be cleaned).
    #[test]
    fn every_service_of_a_run_is_in_the_list() {
        let run = unique_run("list");
        let ep = Endpoint::new(&run, Role::Truth).unwrap();
        let shard = Endpoint::new_instance(&run, Role::Truth, &shard::instance(31)).unwrap();
        let _held = (
            ep.plan_service().unwrap(),
            ep.stats_service().unwrap(),
            ep.end_service().unwrap(),
            ep.verdict_service().unwrap(),
            ep.control_service().unwrap(),
            ep.snapshot_service().unwrap(),
            ep.cloud_service().unwrap(),
            ep.sums_service().unwrap(),
            ep.end_service_of(crate::services::Stream::Shards).unwrap(),
            ep.snapshot_publisher_of(crate::services::Stream::Shards, 4)
                .unwrap(),
            ep.events_service().unwrap(),
            ep.claim().unwrap(),
            shard.claim().unwrap(),
        );
        let mut claims = Vec::new();
        for role in [Role::Guidance, Role::Monitor, Role::Launcher, Role::Relay] {
            claims.push(Endpoint::new(&run, role).unwrap());
        }
        let _claimed: Vec<_> = claims.iter().map(|e| e.claim().unwrap()).collect();
        let listed = run_services(&run);
        let prefix = format!("klguard/{run}/");
        let mut seen = Vec::new();
        Svc::list(Config::global_config(), |d| {
            let s = &d.static_details;
            use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as Is;
            let pattern = match s.messaging_pattern() {
                Is::PublishSubscribe(_) => MessagingPattern::PublishSubscribe,
                Is::Event(_) => MessagingPattern::Event,
                _ => MessagingPattern::RequestResponse,
            };
            if s.name().as_str().starts_with(&prefix) {
                seen.push((s.name().as_str().to_string(), pattern));
            }
            CallbackProgression::Continue
        })
        .unwrap();
        assert_eq!(seen.len(), 17, "{seen:?}");
        for s in &seen {
            assert!(listed.contains(s), "{s:?} is not in the list");
        }
        let mut names: Vec<&String> = listed.iter().map(|(n, _)| n).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), listed.len(), "a name listed twice");
    }
}
