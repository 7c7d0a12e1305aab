//! klguard-ipc: the message contract between guidance, truth and monitor, and its
//! rules, each written once (`ipc/README.md` is the contract in prose; the library
//! `klguard`'s docs state the mathematics of what flows).
//!
//! - [`messages`]: the `#[repr(C)]` zero-copy payloads, their versioned type names,
//!   the flag bits;
//! - [`runid`]: run ids, run tokens, producer ids;
//! - [`args`]: the command-line values of a run (durations, ids, bounded counts);
//! - [`validate`]: the checks a consumer runs before believing a message;
//! - [`services`]: service and node names, the typed [`Event`]s, QoS, and
//!   [`Endpoint`], through which every klguard process opens its ports;
//! - [`settings`]: what the contract fixes about each service, and how an existing
//!   service differs from it (named when an open fails);
//! - [`claim`]: one live process per role and run id;
//! - [`stale`]: a run's services left unusable by killed processes, removed;
//! - [`peer`]: is a named peer there, finished, gone early or dead;
//! - [`assemble`]: the stream assembler (ordering, duplicates, restarts, who may end
//!   a stream), without iceoryx2;
//! - [`collect`]: the consumer's loop over a stream and how a stream ends;
//! - [`produce`]: the producer's side of a stream (any truth simulator);
//! - [`progress`]: the lines of the launcher's live view and what each one shows;
//! - [`session`]: the waits of every process (for the plan, for the end of the run);
//! - [`shard`]: how a run's particles are split among shard processes;
//! - [`stop`]: a stop asked for by a signal (SIGINT, SIGTERM, SIGHUP);
//! - [`exit`]: exit statuses and the launcher's root-cause rule;
//! - [`launch`]: the launcher's watch over the processes of a run, which processes
//!   a run has ([`launch::plan`]) and a user's truth command ([`launch::truth_cmd`]);
//! - [`versions`]: plan versions after re-plans (which plan a node belongs to, the
//!   messages of a superseded plan, the limit on re-plans);
//! - `convert` (feature `convert`): messages to and from the klguard library's types;
//! - `estimates` (feature `convert`): the monitor's k-NN estimates on particle clouds,
//!   off its collect loop;
//! - `evaluate` (feature `convert`): the monitor's side of a stream (each node's
//!   verdict through the library, published) and the run's report;
//! - `simulate` (feature `convert`): the library's Monte Carlo as a truth simulator
//!   (the run a plan asks for, a shard's part, each node's report published).
//!
//! This crate knows no mathematics: it only says how numbers travel.

pub mod args;
pub mod assemble;
pub mod claim;
pub mod collect;
#[cfg(feature = "convert")]
pub mod convert;
pub mod error;
#[cfg(feature = "convert")]
pub mod estimates;
#[cfg(feature = "convert")]
pub mod evaluate;
pub mod exit;
pub mod launch;
pub mod messages;
pub mod peer;
pub mod produce;
pub mod progress;
#[cfg(feature = "convert")]
pub mod replan;
pub mod runid;
pub mod services;
pub mod session;
pub mod settings;
pub mod shard;
#[cfg(feature = "convert")]
pub mod simulate;
pub mod stale;
pub mod stop;
pub mod validate;
pub mod versions;

pub use error::{ContractError, IpcError};
pub use exit::{ExitStatus, Failure};
pub use messages::{Control, EndOfStream, NodeStats, PlanHeader, PlanNode, ShardSums, Verdict};
pub use runid::{RunId, RunIdentity, RunToken};
pub use services::{Endpoint, Event, Events, PeerState, Role};

/// The environment variable that points a klguard process at an iceoryx2 config file
/// (a TOML file with `[global] prefix = ...` and `root-path = ...`): processes with
/// another prefix and root path share nothing with the machine's other iceoryx2
/// processes (another "domain", as on another host). iceoryx2 0.10 itself has no
/// such variable: it reads `config/iceoryx2.toml` in the working directory, then
/// `~/.config/iceoryx2/iceoryx2.toml`, then `/etc/iceoryx2/iceoryx2.toml`.
pub const ICEORYX2_CONFIG_ENV: &str = "KLGUARD_ICEORYX2_CONFIG";

/// Use the iceoryx2 config file named by [`ICEORYX2_CONFIG_ENV`], if set. Call it
/// before anything else touches iceoryx2 (the config is global to the process).
pub fn use_iceoryx_config_from_env() -> Result<(), String> {
    let Some(path) = std::env::var_os(ICEORYX2_CONFIG_ENV) else {
        return Ok(());
    };
    let text = path.to_string_lossy().into_owned();
    use iceoryx2::prelude::SemanticString;
    let file = iceoryx2::prelude::FilePath::new(text.as_bytes())
        .map_err(|e| format!("{ICEORYX2_CONFIG_ENV}={text} is not a usable path: {e:?}"))?;
    iceoryx2::config::Config::setup_global_config_from_file(&file)
        .map(|_| ())
        .map_err(|e| format!("iceoryx2 config {text} ({ICEORYX2_CONFIG_ENV}): {e:?}"))
}

/// Keep freed heap memory in the process instead of handing it back to the system at
/// once: a run allocates and frees buffers of hundreds of kilobytes at every node
/// (each node's particle cloud and its copies), and glibc's default thresholds give
/// their pages back and fault them in again each time. Allocations up to 32 MiB come
/// from the heap and up to 64 MiB of free heap stays; the peak memory is unchanged.
/// Call it first thing in `main`; without glibc it does nothing.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt(3) only sets two of the allocator's tuning parameters; called
    // before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 64 << 20);
    }
}

/// Quiet iceoryx2's own logger (it warns about the absent config file on every
/// start): errors only, unless `IOX2_LOG_LEVEL` says otherwise.
pub fn init_iceoryx_logging() {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
}
