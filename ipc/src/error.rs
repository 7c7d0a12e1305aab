//! The contract's errors: a message (or an argument) that breaks the contract, naming
//! the node and the field; an iceoryx2 failure, keeping iceoryx2's own error value
//! (matchable) with the service or node it concerned.

use core::fmt;

use iceoryx2::node::{NodeCreationFailure, NodeListFailure};
use iceoryx2::port::listener::{ListenerCreateError, ListenerWaitError};
use iceoryx2::port::notifier::{NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::port::update_connections::ConnectionFailure;
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::SemanticStringError;
use iceoryx2::service::builder::event::{EventCreateError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::service_name::ServiceNameError;
use iceoryx2::service::ServiceDetailsError;

/// A contract violation: which node (when known), which field, what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct ContractError {
    /// Node index the message claimed, if any.
    pub k: Option<u64>,
    /// The offending field, e.g. `cov[3][4]`.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

impl ContractError {
    pub fn new(k: Option<u64>, field: impl Into<String>, reason: impl Into<String>) -> Self {
        ContractError {
            k,
            field: field.into(),
            reason: reason.into(),
        }
    }
}

impl fmt::Display for ContractError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.k {
            Some(k) => write!(f, "node {k}: field `{}`: {}", self.field, self.reason),
            None => write!(f, "field `{}`: {}", self.field, self.reason),
        }
    }
}

impl std::error::Error for ContractError {}

/// An iceoryx2 failure: the operation, the service or node name, and iceoryx2's error.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("`{name}` is not a valid iceoryx2 name: {cause:?}")]
    Name {
        name: String,
        cause: SemanticStringError,
    },
    #[error("`{name}` is not a valid iceoryx2 service name: {cause:?}")]
    ServiceName {
        name: String,
        cause: ServiceNameError,
    },
    #[error("create iceoryx2 node {name}: {cause:?}")]
    Node {
        name: String,
        cause: NodeCreationFailure,
    },
    #[error("list iceoryx2 nodes: {cause:?}")]
    NodeList { cause: NodeListFailure },
    #[error(
        "the service {service}, which killed processes of the run left unusable, cannot be \
         removed ({cause}); remove it by hand or choose another run id"
    )]
    StaleService { service: String, cause: String },
    #[error("open or create service {service}: {cause:?}")]
    PublishSubscribe {
        service: String,
        cause: PublishSubscribeOpenOrCreateError,
    },
    #[error("open or create service {service}: {cause:?}")]
    Event {
        service: String,
        cause: EventOpenOrCreateError,
    },
    /// The service exists with settings other than the contract's (created by a
    /// program that does not follow it): which, with the values found.
    #[error("open service {service}: {found} ({cause:?})")]
    IncompatiblePublishSubscribe {
        service: String,
        found: crate::settings::Found,
        cause: PublishSubscribeOpenOrCreateError,
    },
    /// The event service exists with settings other than the contract's.
    #[error("open service {service}: {found} ({cause:?})")]
    IncompatibleEvent {
        service: String,
        found: crate::settings::Found,
        cause: EventOpenOrCreateError,
    },
    #[error("create service {service}: {cause:?}")]
    EventCreate {
        service: String,
        cause: EventCreateError,
    },
    #[error("read the details of service {service}: {cause:?}")]
    Details {
        service: String,
        cause: ServiceDetailsError,
    },
    #[error("create a publisher on {service}: {cause:?}")]
    Publisher {
        service: String,
        cause: PublisherCreateError,
    },
    #[error("create a subscriber on {service}: {cause:?}")]
    Subscriber {
        service: String,
        cause: SubscriberCreateError,
    },
    #[error("create a listener on {service}: {cause:?}")]
    Listener {
        service: String,
        cause: ListenerCreateError,
    },
    #[error("create a notifier on {service}: {cause:?}")]
    Notifier {
        service: String,
        cause: NotifierCreateError,
    },
    #[error("loan a sample on {service}: {cause:?}")]
    Loan { service: String, cause: LoanError },
    #[error("send on {service}: {cause:?}")]
    Send { service: String, cause: SendError },
    #[error("send on {service}: reached {reached} of {wanted} subscribers")]
    Undelivered {
        service: String,
        reached: usize,
        wanted: usize,
    },
    #[error("no publisher opened on {service}")]
    NotOpen { service: String },
    #[error("receive on {service}: {cause:?}")]
    Receive {
        service: String,
        cause: ReceiveError,
    },
    #[error("update the connections on {service}: {cause:?}")]
    Connections {
        service: String,
        cause: ConnectionFailure,
    },
    #[error("notify the run's events: {cause:?}")]
    Notify { cause: NotifierNotifyError },
    #[error("wait for the run's events: {cause:?}")]
    Wait { cause: ListenerWaitError },
    #[error("this producer does not send {what} (it publishes on {service})")]
    WrongStream { what: &'static str, service: String },
}
