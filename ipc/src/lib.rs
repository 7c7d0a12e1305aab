//! klguard-ipc: the message contract between guidance, truth and monitor
//! (SPEC 5 to 9 say what flows; `ipc/README.md` is the full contract).
//!
//! - [`messages`]: the `#[repr(C)]` zero-copy payloads and their versioned type names;
//! - [`validate`]: the checks a consumer runs before believing a message;
//! - [`services`]: service and node names, event ids, QoS, and [`services::Endpoint`],
//!   through which every klguard process opens its ports;
//! - [`runid`]: run identifiers.
//!
//! This crate knows no mathematics: it only says how numbers travel.

pub mod error;
pub mod messages;
pub mod runid;
pub mod services;
pub mod validate;

pub use error::{ContractError, IpcError};
pub use messages::{EndOfStream, NodeStats, PlanHeader, PlanNode, Verdict};
pub use runid::RunId;
pub use services::{Endpoint, Events, PeerState, Role};

/// Quiet iceoryx2's own logger (it warns about the absent config file on every
/// start): errors only, unless `IOX2_LOG_LEVEL` says otherwise.
pub fn init_iceoryx_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}
