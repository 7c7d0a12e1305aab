//! What the contract fixes about each service (payload and user-header types, QoS,
//! event settings), and how an existing service differs from it. iceoryx2 refuses to
//! open a service created with other settings; its typed error says which check failed
//! but not the values, so on a failed open the service's static configuration is read
//! back and every setting that differs is named with the value found and the
//! contract's, together with the processes that have the service open (the likely
//! creator among them).

use core::time::Duration;

use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use iceoryx2::service::static_config::event::StaticConfig as EventConfig;
use iceoryx2::service::static_config::message_type_details::{TypeDetail, TypeVariant};
use iceoryx2::service::static_config::publish_subscribe::StaticConfig as PubSubConfig;

use crate::services::Svc;

/// A type as iceoryx2 records it: name, size, alignment, and whether the payload is
/// a slice of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TypeSpec {
    pub name: &'static str,
    pub size: usize,
    pub align: usize,
    pub slice: bool,
}

impl TypeSpec {
    /// `T` sent by value.
    pub fn of<T: ZeroCopySend>() -> Self {
        TypeSpec {
            // SAFETY: type_name only returns the static name given in #[type_name].
            name: unsafe { <T as ZeroCopySend>::type_name() },
            size: core::mem::size_of::<T>(),
            align: core::mem::align_of::<T>(),
            slice: false,
        }
    }

    /// A slice of `T` (iceoryx2 records the element type, dynamic variant).
    pub fn slice_of<T: ZeroCopySend>() -> Self {
        TypeSpec {
            slice: true,
            ..Self::of::<T>()
        }
    }

    fn differences(&self, what: &str, got: &TypeDetail, out: &mut Vec<String>) {
        let name = got.type_name().to_string();
        if name != self.name {
            out.push(format!(
                "{what} type name \"{name}\" (the contract's: \"{}\")",
                self.name
            ));
        }
        if got.size() != self.size {
            out.push(format!(
                "{what} size {} bytes (the contract's: {})",
                got.size(),
                self.size
            ));
        }
        if got.alignment() != self.align {
            out.push(format!(
                "{what} alignment {} (the contract's: {})",
                got.alignment(),
                self.align
            ));
        }
        let slice = got.variant() == TypeVariant::Dynamic;
        if slice != self.slice {
            let kind = |s: bool| if s { "a slice" } else { "a single value" };
            out.push(format!(
                "{what} is {} (the contract's: {})",
                kind(slice),
                kind(self.slice)
            ));
        }
    }
}

/// A publish-subscribe service as the contract defines it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PubSubSpec {
    pub payload: TypeSpec,
    pub user_header: TypeSpec,
    pub history: usize,
    pub buffer: usize,
    pub safe_overflow: bool,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
}

impl PubSubSpec {
    /// Every setting of `got` that is not the contract's.
    pub fn differences(&self, got: &PubSubConfig) -> Vec<String> {
        let mut out = Vec::new();
        let types = got.message_type_details();
        self.payload
            .differences("payload", &types.payload, &mut out);
        self.user_header
            .differences("user header", &types.user_header, &mut out);
        let mut count = |what: &str, got: usize, want: usize| {
            if got != want {
                out.push(format!("{what} {got} (the contract's: {want})"));
            }
        };
        count("history size", got.history_size(), self.history);
        count(
            "subscriber max buffer size",
            got.subscriber_max_buffer_size(),
            self.buffer,
        );
        count("max publishers", got.max_publishers(), self.max_publishers);
        count(
            "max subscribers",
            got.max_subscribers(),
            self.max_subscribers,
        );
        count("max nodes", got.max_nodes(), self.max_nodes);
        if got.has_safe_overflow() != self.safe_overflow {
            out.push(format!(
                "safe overflow {} (the contract's: {})",
                got.has_safe_overflow(),
                self.safe_overflow
            ));
        }
        out
    }
}

/// The event service as the contract defines it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventSpec {
    pub event_id_max: usize,
    pub max_notifiers: usize,
    pub max_listeners: usize,
    pub max_nodes: usize,
    pub notifier_created: Option<usize>,
    pub notifier_dropped: Option<usize>,
    pub notifier_dead: Option<usize>,
    pub deadline: Option<Duration>,
}

fn event_id(e: Option<EventId>) -> Option<usize> {
    e.map(|e| e.as_value())
}

fn shown<T: core::fmt::Debug>(v: Option<T>) -> String {
    v.map_or_else(|| "unset".to_string(), |v| format!("{v:?}"))
}

impl EventSpec {
    /// Every setting of `got` that is not the contract's.
    pub fn differences(&self, got: &EventConfig) -> Vec<String> {
        let mut out = Vec::new();
        let mut count = |what: &str, got: usize, want: usize| {
            if got != want {
                out.push(format!("{what} {got} (the contract's: {want})"));
            }
        };
        count(
            "event id max value",
            got.event_id_max_value(),
            self.event_id_max,
        );
        count("max notifiers", got.max_notifiers(), self.max_notifiers);
        count("max listeners", got.max_listeners(), self.max_listeners);
        count("max nodes", got.max_nodes(), self.max_nodes);
        let mut option = |what: &str, got: Option<usize>, want: Option<usize>| {
            if got != want {
                out.push(format!(
                    "{what} {} (the contract's: {})",
                    shown(got),
                    shown(want)
                ));
            }
        };
        option(
            "notifier created event",
            event_id(got.notifier_created_event()),
            self.notifier_created,
        );
        option(
            "notifier dropped event",
            event_id(got.notifier_dropped_event()),
            self.notifier_dropped,
        );
        option(
            "notifier dead event",
            event_id(got.notifier_dead_event()),
            self.notifier_dead,
        );
        if got.deadline() != self.deadline {
            out.push(format!(
                "deadline {} (the contract's: {})",
                shown(got.deadline()),
                shown(self.deadline)
            ));
        }
        out
    }
}

/// What an existing service is: the settings in which it differs from the
/// contract's, and the processes that have it open (`name (pid N)`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Found {
    pub differences: Vec<String>,
    pub users: Vec<String>,
}

impl core::fmt::Display for Found {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "it exists with settings other than the contract's (ipc/README.md section 3): {}",
            self.differences.join(", ")
        )?;
        if !self.users.is_empty() {
            write!(f, "; open in {}", self.users.join(", "))?;
        }
        Ok(())
    }
}

/// The existing service `name` of `pattern` compared with the contract's (through
/// `differences`); None when it does not exist or cannot be read.
fn inspect(
    name: &str,
    pattern: MessagingPattern,
    differences: impl FnOnce(&iceoryx2::service::static_config::StaticConfig) -> Vec<String>,
) -> Option<Found> {
    let name = ServiceName::new(name).ok()?;
    let details = <Svc as Service>::details(&name, Config::global_config(), pattern).ok()??;
    let differences = differences(&details.static_details);
    let mut users = Vec::new();
    for n in details.dynamic_details.map(|d| d.nodes).unwrap_or_default() {
        let view = match &n {
            NodeState::Alive(v) => v.details(),
            NodeState::Dead(v) => v.details(),
            _ => &None,
        };
        if let Some(d) = view {
            let dead = matches!(n, NodeState::Dead(_));
            users.push(format!(
                "{} (pid {}{})",
                d.name().as_str(),
                d.process_id(),
                if dead { ", dead" } else { "" }
            ));
        }
    }
    users.sort();
    Some(Found { differences, users })
}

/// The publish-subscribe service `name` as it exists, against `spec`.
pub fn inspect_pubsub(name: &str, spec: &PubSubSpec) -> Option<Found> {
    inspect(name, MessagingPattern::PublishSubscribe, |c| {
        spec.differences(c.publish_subscribe())
    })
}

/// The event service `name` as it exists, against `spec`.
pub fn inspect_event(name: &str, spec: &EventSpec) -> Option<Found> {
    inspect(name, MessagingPattern::Event, |c| {
        spec.differences(c.event())
    })
}
