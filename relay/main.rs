//! klguard-relay: joins the hosts of a sharded run over zenoh. Inside a host every
//! process talks iceoryx2; between hosts only the relays talk, over zenoh key
//! expressions of the run (see `net`), carrying the contract's messages byte for byte
//! (see `wire`):
//!
//! - `klguard-relay home` runs beside guidance and the monitor: every plan version
//!   out (`chain`), each remote shard's exact partial sums in (as that shard's
//!   stand-in), RUN_OVER out;
//! - `klguard-relay remote` runs beside the shards of another host: guidance's and
//!   the monitor's stand-in there.
//!
//! Liveliness tokens say which remote shard lives and whether the home is there; a
//! queryable recovers plan versions or shard frames a relay missed. `klguard run
//! --remote-shards` and `klguard remote` start the relays; they are only started by
//! hand in tests.

mod chain;
mod home;
mod net;
mod remote;
mod wire;

use std::time::Duration;

use clap::{Parser, Subcommand};
use klguard_ipc::shard::ShardOf;
use klguard_ipc::{ExitStatus, Failure, RunId, RunToken};

static NAME: std::sync::OnceLock<&'static str> = std::sync::OnceLock::new();

/// The log prefix: `klguard-relay` at home, `klguard-relay[remote]` on a shard host.
pub fn name() -> &'static str {
    NAME.get().copied().unwrap_or("klguard-relay")
}

/// One line to stderr with the process name.
#[macro_export]
macro_rules! log {
    ($($arg:tt)*) => {
        eprintln!("{}: {}", $crate::name(), format_args!($($arg)*))
    };
}

#[derive(Parser, Debug)]
#[command(
    name = "klguard-relay",
    about = "Join the hosts of a sharded klguard run over zenoh"
)]
struct Cli {
    #[command(subcommand)]
    side: Side,
}

/// Where to reach the other hosts.
#[derive(clap::Args, Debug)]
struct NetArgs {
    /// Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoint of another host's relay, e.g. tcp/10.0.0.1:7447 (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Also find peers by multicast scouting (off: only the endpoints given).
    #[arg(long)]
    multicast_scouting: bool,
    /// Give up reaching the --connect endpoints after this long, seconds.
    #[arg(long, default_value = "30", value_parser = seconds)]
    connect_timeout: Duration,
}

#[derive(Subcommand, Debug)]
enum Side {
    /// Beside guidance and the monitor: stand for the remote shards.
    Home {
        #[arg(long, value_parser = run_id)]
        run_id: RunId,
        /// This launch's run token (default: the plan's).
        #[arg(long, value_parser = run_token)]
        run_token: Option<RunToken>,
        #[command(flatten)]
        net: NetArgs,
        /// Give up after this long, seconds.
        #[arg(long, default_value = "3600", value_parser = seconds)]
        timeout: Duration,
    },
    /// Beside shards on another host: stand for guidance and the monitor there.
    Remote {
        #[arg(long, value_parser = run_id)]
        run_id: RunId,
        /// A shard that runs on this host, I/S (repeatable).
        #[arg(long = "shard", value_name = "I/S", required = true, value_parser = shard_of)]
        shards: Vec<ShardOf>,
        #[command(flatten)]
        net: NetArgs,
        /// Give up after this long, seconds.
        #[arg(long, default_value = "3600", value_parser = seconds)]
        timeout: Duration,
    },
}

fn seconds(s: &str) -> Result<Duration, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}`: {e}"))?;
    if v.is_finite() && v > 0.0 && v <= 365.0 * 86400.0 {
        Ok(Duration::from_secs_f64(v))
    } else {
        Err(format!(
            "`{s}` must be a number of seconds, more than 0, at most a year"
        ))
    }
}

fn run_id(s: &str) -> Result<RunId, String> {
    RunId::new(s).map_err(|e| e.to_string())
}

fn run_token(s: &str) -> Result<RunToken, String> {
    s.parse()
        .map_err(|e: klguard_ipc::ContractError| e.to_string())
}

fn shard_of(s: &str) -> Result<ShardOf, String> {
    s.parse().map_err(|e: klguard_ipc::ContractError| e.reason)
}

impl NetArgs {
    fn net(self) -> net::Net {
        net::Net {
            listen: self.listen,
            connect: self.connect,
            multicast: self.multicast_scouting,
            connect_timeout: self.connect_timeout,
        }
    }
}

fn main() {
    klguard_ipc::init_iceoryx_logging();
    let cli = Cli::parse();
    if matches!(cli.side, Side::Remote { .. }) {
        let _ = NAME.set("klguard-relay[remote]");
    }
    let result = klguard_ipc::use_iceoryx_config_from_env()
        .map_err(anyhow::Error::msg)
        .and_then(|()| match cli.side {
            Side::Home {
                run_id,
                run_token,
                net,
                timeout,
            } => home::run(home::Args {
                run_id,
                run_token,
                net: net.net(),
                timeout,
            }),
            Side::Remote {
                run_id,
                shards,
                net,
                timeout,
            } => {
                if net.connect.is_empty() && net.listen.is_empty() && !net.multicast_scouting {
                    Err(Failure::new(
                        ExitStatus::Usage,
                        "give the home relay's endpoint with --connect tcp/HOST:PORT",
                    )
                    .into())
                } else {
                    remote::run(remote::Args {
                        run_id,
                        shards,
                        net: net.net(),
                        timeout,
                    })
                }
            }
        });
    match result {
        Ok(()) => std::process::exit(0),
        Err(e) => {
            let code = e
                .downcast_ref::<Failure>()
                .map_or(ExitStatus::Failure, |f| f.status)
                .code();
            log!("error: {e:#}");
            std::process::exit(code)
        }
    }
}
