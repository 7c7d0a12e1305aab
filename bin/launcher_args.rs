//! The launcher's command line: `klguard run`, `remote`, `plan` and `report`, with
//! every option's help text and the parser that checks its value
//! (`klguard_ipc::args`).

use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use klguard_ipc::launch::truth_cmd::TruthCommand;
use klguard_ipc::RunId;

#[derive(Parser, Debug)]
#[command(
    name = "klguard",
    version = klguard::VERSION_TEXT,
    about = "Relative-entropy monitor for covariance-steering plans"
)]
pub struct Cli {
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// Plan, simulate and monitor a scenario: three processes over iceoryx2.
    Run(RunArgs),
    /// Run shards of another host's run here: this host's relay, connected to that
    /// host's, and the shard processes.
    Remote {
        /// The run id of the run (as given to `klguard run --run-id`).
        #[arg(long, value_parser = klguard_ipc::args::run_id)]
        run_id: RunId,
        /// A shard to run here, I/S (repeatable).
        #[arg(long = "shard", value_name = "I/S", required = true, value_parser = klguard_ipc::args::shard_of)]
        shards: Vec<klguard_ipc::shard::ShardOf>,
        /// The zenoh endpoint of the run's host relay, e.g. tcp/10.0.0.1:7447.
        #[arg(long, required = true)]
        connect: Vec<String>,
        /// Give up reaching it after this long, seconds.
        #[arg(long, default_value = "30", value_parser = klguard_ipc::args::seconds)]
        connect_timeout: Duration,
        /// Threads of each shard (default: the cores shared among the shards).
        #[arg(long)]
        threads: Option<usize>,
        /// Kill everything and fail after this long, seconds.
        #[arg(long, default_value = "3600", value_parser = klguard_ipc::args::seconds)]
        timeout: Duration,
    },
    /// Only plan: write DIR/plan.json and DIR/plan.bin (no processes, no IPC).
    Plan {
        #[arg(long)]
        scenario: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Redraw the figures of a finished run from DIR/report.json and DIR/figdata.json.
    Report {
        /// The run's output directory.
        dir: PathBuf,
    },
}

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Scenario file (TOML).
    #[arg(long)]
    pub scenario: PathBuf,
    /// Output directory (plan.json, plan.bin, report.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Monte Carlo particles (default: the scenario's).
    #[arg(long, value_parser = klguard_ipc::args::particles)]
    pub particles: Option<u64>,
    /// Monte Carlo seed (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Truth simulator threads (default: all cores).
    #[arg(long, value_parser = klguard_ipc::args::threads)]
    pub threads: Option<usize>,
    /// Run id (default: generated from the scenario name, pid and time).
    #[arg(long, value_parser = klguard_ipc::args::run_id)]
    pub run_id: Option<RunId>,
    /// Split the Monte Carlo over this many truth processes, each a share of the
    /// particles, merged exactly by the monitor (same report as one process).
    #[arg(long, value_parser = klguard_ipc::args::shard_count)]
    pub shards: Option<u64>,
    /// These shards run on other hosts (`klguard remote`), joined through the
    /// relay over zenoh; the others run here (comma-separated indices).
    #[arg(long, value_delimiter = ',', requires = "shards")]
    pub remote_shards: Vec<u64>,
    /// Where this host's relay listens for the remote hosts, e.g.
    /// tcp/0.0.0.0:7447 (repeatable).
    #[arg(long, requires = "remote_shards")]
    pub listen: Vec<String>,
    /// Run the remote shards on this machine, in a second iceoryx2 domain joined
    /// only through zenoh on 127.0.0.1 (the cross-host path, on one host).
    #[arg(long, requires = "remote_shards", conflicts_with = "listen")]
    pub loopback: bool,
    /// Kill everything and fail after this long, seconds.
    #[arg(long, default_value = "300", value_parser = klguard_ipc::args::seconds)]
    pub timeout: Duration,
    /// Start this truth simulator instead of klguard-truth: a command line, split as a
    /// shell would but run without one; $KLGUARD_RUN_ID, $KLGUARD_RUN_TOKEN,
    /// $KLGUARD_SCENARIO and $KLGUARD_OUT in it are replaced by the run's values (they
    /// are in its environment too).
    #[arg(long, value_name = "COMMAND", value_parser = TruthCommand::parse, conflicts_with_all = ["threads", "shards"])]
    pub truth_cmd: Option<TruthCommand>,
}
