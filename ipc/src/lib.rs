//! klguard-ipc: the message contract between guidance, truth and monitor, and its
//! rules, each written once (`ipc/README.md` is the contract in prose; the library
//! `klguard`'s docs state the mathematics of what flows).
//!
//! - [`messages`]: the `#[repr(C)]` zero-copy payloads, their versioned type names,
//!   the flag bits;
//! - [`runid`]: run ids, run tokens, producer ids;
//! - [`validate`]: the checks a consumer runs before believing a message;
//! - [`services`]: service and node names, the typed [`Event`]s, QoS, and
//!   [`Endpoint`], through which every klguard process opens its ports;
//! - [`settings`]: what the contract fixes about each service, and how an existing
//!   service differs from it (named when an open fails);
//! - [`claim`]: one live process per role and run id;
//! - [`peer`]: is a named peer there, finished, gone early or dead;
//! - [`assemble`]: the stream assembler (ordering, duplicates, restarts, who may end
//!   a stream), without iceoryx2;
//! - [`collect`]: the consumer's loop over a stream and how a stream ends;
//! - [`produce`]: the producer's side of a stream (any truth simulator);
//! - [`session`]: the waits of every process (for the plan, for the end of the run);
//! - [`stop`]: a stop asked for by a signal (SIGINT, SIGTERM, SIGHUP);
//! - [`exit`]: exit statuses and the launcher's root-cause rule;
//! - [`launch`]: the launcher's watch over the processes of a run;
//! - `convert` (feature `convert`): messages to and from the klguard library's types.
//!
//! This crate knows no mathematics: it only says how numbers travel.

pub mod assemble;
pub mod claim;
pub mod collect;
#[cfg(feature = "convert")]
pub mod convert;
pub mod error;
pub mod exit;
pub mod launch;
pub mod messages;
pub mod peer;
pub mod produce;
pub mod runid;
pub mod services;
pub mod session;
pub mod settings;
pub mod stop;
pub mod validate;

pub use error::{ContractError, IpcError};
pub use exit::{ExitStatus, Failure};
pub use messages::{Control, EndOfStream, NodeStats, PlanHeader, PlanNode, Verdict};
pub use runid::{RunId, RunIdentity, RunToken};
pub use services::{Endpoint, Event, Events, PeerState, Role};

/// Quiet iceoryx2's own logger (it warns about the absent config file on every
/// start): errors only, unless `IOX2_LOG_LEVEL` says otherwise.
pub fn init_iceoryx_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}
