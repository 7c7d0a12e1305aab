//! The launch plan of a run: which processes `klguard run` and `klguard remote`
//! start, each with its name, role, program, arguments and environment. Pure
//! functions of the command line (the machine's cores and, in the loopback mode,
//! the second domain given as values): what [`super::supervise`] then starts.
//!
//! A run is klguard-monitor, klguard-guidance and the truth side: one klguard-truth,
//! or one `klguard-truth --shard I/S` per shard run here (each with its share of the
//! cores unless the threads are given), and with shards on other hosts the home
//! relay (`klguard-relay home`, listening for them). In the loopback mode the
//! remote side runs on this machine too, in a second iceoryx2 domain ([`Domain`])
//! joined to this one only through zenoh on 127.0.0.1: a `klguard-relay remote` and
//! the remote shards. `klguard remote` starts that remote side on another host.
//! Every child reports progress to the launcher (`crate::progress::PROGRESS_ENV`).
//! The programs are the launcher's siblings (the binaries are installed side by
//! side): [`Programs`].

use core::time::Duration;
use std::path::{Path, PathBuf};

use crate::launch::ChildSpec;
use crate::runid::{RunId, RunToken};
use crate::services::Role;
use crate::shard::{self, ShardOf};

/// Why a run's processes cannot be planned.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("locate the klguard executable: {0}")]
    Exe(#[source] std::io::Error),
    #[error("the klguard executable has no directory")]
    NoExeDir,
    #[error("{program} not found next to {} (looked for {})", exe.display(), path.display())]
    Missing {
        program: String,
        exe: PathBuf,
        path: PathBuf,
    },
    #[error("--remote-shards: shard {shard} is not one of the {count} shards (0..{count})")]
    RemoteShard { shard: u64, count: u64 },
    #[error("--remote-shards needs --listen tcp/HOST:PORT (or --loopback)")]
    NoListen,
    #[error("--shard {shard}: all shards must be of the same count ({count})")]
    MixedCounts { shard: ShardOf, count: u64 },
    #[error("{what}: {source}")]
    Domain {
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
}

/// Where the children's programs are: the directory of the launcher's executable.
#[derive(Debug, Clone)]
pub struct Programs {
    exe: PathBuf,
    dir: PathBuf,
}

impl Programs {
    /// The siblings of the running executable.
    pub fn beside_current_exe() -> Result<Self, PlanError> {
        Self::beside(std::env::current_exe().map_err(PlanError::Exe)?)
    }

    /// The siblings of `exe`.
    pub fn beside(exe: PathBuf) -> Result<Self, PlanError> {
        let dir = exe.parent().ok_or(PlanError::NoExeDir)?.to_path_buf();
        Ok(Programs { exe, dir })
    }

    fn path(&self, program: &str) -> PathBuf {
        self.dir.join(program)
    }

    /// Every program of `specs` is a file, or the first that is not, named.
    pub fn check(&self, specs: &[ChildSpec]) -> Result<(), PlanError> {
        match specs.iter().find(|s| !s.program.is_file()) {
            None => Ok(()),
            Some(s) => Err(PlanError::Missing {
                program: s.program.file_name().map_or_else(
                    || s.program.display().to_string(),
                    |n| n.to_string_lossy().into_owned(),
                ),
                exe: self.exe.clone(),
                path: s.program.clone(),
            }),
        }
    }
}

/// The cores of this machine (1 if unknown).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |c| c.get())
}

/// The threads of each of `n` processes sharing `cores`, unless given.
pub fn threads_each(given: Option<usize>, n: usize, cores: usize) -> usize {
    given.unwrap_or((cores / n.max(1)).max(1))
}

fn progress_env() -> Vec<(String, String)> {
    vec![(crate::progress::PROGRESS_ENV.to_string(), "1".to_string())]
}

/// Guidance's OpenBLAS on one thread from its start, unless the user chose: the
/// planner sets one thread anyway (its blocks are too small for more), but a
/// thread pool started at load spins in `sched_yield` for about 0.1 s of CPU
/// first, beside the plan's own two threads.
fn blas_env() -> Vec<(String, String)> {
    match std::env::var_os(OPENBLAS_THREADS_ENV) {
        Some(_) => Vec::new(),
        None => vec![(OPENBLAS_THREADS_ENV.to_string(), "1".to_string())],
    }
}

/// The variable OpenBLAS reads its thread count from when it loads.
pub const OPENBLAS_THREADS_ENV: &str = "OPENBLAS_NUM_THREADS";

fn flag(args: &mut Vec<String>, name: &str, value: impl ToString) {
    args.extend([name.to_string(), value.to_string()]);
}

/// The run as `klguard run` was asked for it.
#[derive(Debug, Clone)]
pub struct Run<'a> {
    pub run: &'a RunId,
    pub token: RunToken,
    pub scenario: &'a Path,
    pub out: &'a Path,
    /// The particles and seed of the command line (the scenario's otherwise).
    pub particles: Option<u64>,
    pub seed: Option<u64>,
    /// The launcher's timeout: the children wait as long.
    pub timeout: Duration,
}

/// The loopback mode's remote side: the environment of the second domain, and the
/// port of 127.0.0.1 its relay reaches the home relay on.
#[derive(Debug, Clone)]
pub struct Loopback {
    pub env: (String, String),
    pub port: u16,
}

/// How the truth side of a run is made up (klguard-truth's; a user's `--truth-cmd`
/// is `super::truth_cmd`'s).
#[derive(Debug, Clone, Default)]
pub struct Truth {
    pub threads: Option<usize>,
    pub shards: Option<u64>,
    /// Shards run on other hosts (or, with `loopback`, in a second domain here).
    pub remote: Vec<u64>,
    /// Where the home relay listens for them.
    pub listen: Vec<String>,
    pub loopback: Option<Loopback>,
    /// Particles per cloud, from the home host's truth (remote shards send none).
    pub cloud_points: usize,
}

/// Shard processes `shards` of `count`, with `threads` each.
fn shard_specs(
    programs: &Programs,
    shards: &[u64],
    count: u64,
    ident: &[String],
    threads: usize,
    cloud_points: usize,
    env: &[(String, String)],
) -> Vec<ChildSpec> {
    let specs = shards.iter().map(|&i| {
        let mut args = ident.to_vec();
        flag(&mut args, "--shard", format!("{i}/{count}"));
        flag(&mut args, "--threads", threads);
        flag(&mut args, "--cloud-points", cloud_points);
        ChildSpec {
            name: shard::process_name(i),
            role: Role::Truth,
            program: programs.path("klguard-truth"),
            args,
            env: env.to_vec(),
        }
    });
    specs.collect()
}

/// A relay process named `name`, in the mode and with the arguments of `args`.
fn relay_spec(
    programs: &Programs,
    name: &'static str,
    args: Vec<String>,
    env: &[(String, String)],
) -> ChildSpec {
    ChildSpec {
        name,
        role: Role::Relay,
        program: programs.path("klguard-relay"),
        args,
        env: env.to_vec(),
    }
}

impl Truth {
    /// The threads of each truth process run from this machine (one truth: all the
    /// cores unless given; shards: their share), passed to each explicitly so that
    /// guidance and the monitor can record them; None when shards run on another
    /// host, whose `klguard remote` chooses theirs.
    pub fn threads_per_process(&self, cores: usize) -> Option<usize> {
        let Some(n) = self.shards else {
            return Some(threads_each(self.threads, 1, cores));
        };
        let here = match self.loopback {
            Some(_) => n as usize,
            None if !self.remote.is_empty() => return None,
            None => n as usize,
        };
        Some(threads_each(self.threads, here, cores))
    }

    /// The truth processes of a run whose processes are identified by `ident`.
    fn specs(
        &self,
        programs: &Programs,
        ident: &[String],
        env: &[(String, String)],
        cores: usize,
    ) -> Result<Vec<ChildSpec>, PlanError> {
        let Some(n) = self.shards else {
            let mut args = ident.to_vec();
            flag(&mut args, "--cloud-points", self.cloud_points);
            flag(&mut args, "--threads", threads_each(self.threads, 1, cores));
            return Ok(vec![ChildSpec {
                name: "klguard-truth",
                role: Role::Truth,
                program: programs.path("klguard-truth"),
                args,
                env: env.to_vec(),
            }]);
        };
        if let Some(&bad) = self.remote.iter().find(|&&i| i >= n) {
            return Err(PlanError::RemoteShard {
                shard: bad,
                count: n,
            });
        }
        let local: Vec<u64> = (0..n).filter(|i| !self.remote.contains(i)).collect();
        let here = match self.loopback {
            Some(_) => n as usize,
            None => local.len(),
        };
        let threads = threads_each(self.threads, here, cores);
        let cloud_points = self.cloud_points;
        let mut specs = shard_specs(programs, &local, n, ident, threads, cloud_points, env);
        if self.remote.is_empty() {
            return Ok(specs);
        }
        let listen: Vec<String> = match &self.loopback {
            Some(l) => vec![format!("tcp/127.0.0.1:{}", l.port)],
            None if self.listen.is_empty() => return Err(PlanError::NoListen),
            None => self.listen.clone(),
        };
        let mut args: Vec<String> = vec!["home".into()];
        args.extend(ident.iter().cloned());
        for l in &listen {
            flag(&mut args, "--listen", l);
        }
        specs.push(relay_spec(programs, "klguard-relay", args, env));
        if let Some(l) = &self.loopback {
            // The remote host, simulated: its own iceoryx2 world, zenoh only.
            let mut env = env.to_vec();
            env.push(l.env.clone());
            let run_id = ident[..2].to_vec();
            let mut args: Vec<String> = vec!["remote".into()];
            args.extend(run_id.iter().cloned());
            for &i in &self.remote {
                flag(&mut args, "--shard", format!("{i}/{n}"));
            }
            flag(&mut args, "--connect", &listen[0]);
            specs.push(relay_spec(programs, "klguard-relay[remote]", args, &env));
            specs.extend(shard_specs(
                programs,
                &self.remote,
                n,
                &run_id,
                threads,
                0,
                &env,
            ));
        }
        Ok(specs)
    }
}

/// The processes of `run`: klguard-monitor, klguard-guidance, and `truth`'s (none
/// when the truth is a user's command, which the launcher adds).
pub fn run_children(
    programs: &Programs,
    run: &Run,
    truth: Option<&Truth>,
    cores: usize,
) -> Result<Vec<ChildSpec>, PlanError> {
    let mut ident = vec![];
    flag(&mut ident, "--run-id", run.run);
    flag(&mut ident, "--run-token", run.token);
    let (scenario, out) = (run.scenario.display(), run.out.display());
    // The run may take as long as the launcher allows (a large Monte Carlo outlasts
    // the processes' own defaults).
    let secs = run.timeout.as_secs_f64();
    let mut guidance = ident.clone();
    flag(&mut guidance, "--scenario", &scenario);
    flag(&mut guidance, "--out", &out);
    if let Some(p) = run.particles {
        flag(&mut guidance, "--particles", p);
    }
    if let Some(s) = run.seed {
        flag(&mut guidance, "--seed", s);
    }
    flag(&mut guidance, "--linger", secs);
    let mut monitor = ident.clone();
    flag(&mut monitor, "--scenario", &scenario);
    flag(&mut monitor, "--out", &out);
    flag(&mut monitor, "--timeout", secs);
    // Recorded in plan.json and report.json (a user's simulator chooses its own).
    if let Some(t) = truth.and_then(|t| t.threads_per_process(cores)) {
        flag(&mut guidance, "--truth-threads", t);
        flag(&mut monitor, "--truth-threads", t);
    }
    if let Some(n) = truth.and_then(|t| t.shards) {
        flag(&mut monitor, "--shards", n);
    }
    let env = progress_env();
    let mut specs: Vec<ChildSpec> = [
        ("klguard-monitor", Role::Monitor, monitor),
        ("klguard-guidance", Role::Guidance, guidance),
    ]
    .into_iter()
    .map(|(name, role, args)| ChildSpec {
        name,
        role,
        program: programs.path(name),
        args,
        env: match role {
            Role::Guidance => [env.clone(), blas_env()].concat(),
            _ => env.clone(),
        },
    })
    .collect();
    if let Some(t) = truth {
        specs.extend(t.specs(programs, &ident, &env, cores)?);
    }
    Ok(specs)
}

/// `klguard remote`: shards of another host's run, run here.
#[derive(Debug, Clone)]
pub struct Remote<'a> {
    pub run: &'a RunId,
    pub shards: &'a [ShardOf],
    /// The zenoh endpoints of the run's home relay.
    pub connect: &'a [String],
    pub connect_timeout: Duration,
    pub threads: Option<usize>,
}

/// The processes of `remote`: this host's relay, connected to the home host's, and
/// the shard processes (all of one shard count).
pub fn remote_children(
    programs: &Programs,
    remote: &Remote,
    cores: usize,
) -> Result<Vec<ChildSpec>, PlanError> {
    let count = remote.shards.first().map_or(1, |s| s.count);
    if let Some(&s) = remote.shards.iter().find(|s| s.count != count) {
        return Err(PlanError::MixedCounts { shard: s, count });
    }
    let mut ident = vec![];
    flag(&mut ident, "--run-id", remote.run);
    let env = progress_env();
    let mut args: Vec<String> = vec!["remote".into()];
    args.extend(ident.iter().cloned());
    for s in remote.shards {
        flag(&mut args, "--shard", s);
    }
    for c in remote.connect {
        flag(&mut args, "--connect", c);
    }
    flag(
        &mut args,
        "--connect-timeout",
        remote.connect_timeout.as_secs_f64(),
    );
    let mut specs = vec![relay_spec(programs, "klguard-relay[remote]", args, &env)];
    let indices: Vec<u64> = remote.shards.iter().map(|s| s.index).collect();
    let threads = threads_each(remote.threads, indices.len(), cores);
    // Clouds stay on the home host's shared memory: remote shards send none.
    specs.extend(shard_specs(
        programs, &indices, count, &ident, threads, 0, &env,
    ));
    Ok(specs)
}

/// A second iceoryx2 world: a config file with its own `[global] prefix` and
/// `root-path`, which its processes are pointed at by
/// [`crate::ICEORYX2_CONFIG_ENV`]. Dropping it removes its directory and the
/// shared-memory files of its prefix.
pub struct Domain {
    dir: tempfile::TempDir,
    prefix: String,
}

impl Domain {
    pub fn new() -> Result<Self, PlanError> {
        let dir = tempfile::Builder::new()
            .prefix("klguard-domain-")
            .tempdir()
            .map_err(|source| PlanError::Domain {
                what: "create a directory for the second iceoryx2 domain",
                source,
            })?;
        let prefix = format!("kgd{}_", std::process::id());
        let root = dir.path().join("iceoryx2");
        let text = format!(
            "[global]\nroot-path = \"{}/\"\nprefix = \"{prefix}\"\n",
            root.display()
        );
        std::fs::write(dir.path().join("iceoryx2.toml"), text).map_err(|source| {
            PlanError::Domain {
                what: "write the second domain's iceoryx2 config",
                source,
            }
        })?;
        Ok(Domain { dir, prefix })
    }

    /// The environment that puts a process in this domain.
    pub fn env(&self) -> (String, String) {
        let path = self.dir.path().join("iceoryx2.toml");
        let name = crate::ICEORYX2_CONFIG_ENV.to_string();
        (name, path.display().to_string())
    }

    /// The loopback mode's remote side in this domain, on a port of 127.0.0.1 free
    /// at the time of asking.
    pub fn loopback(&self) -> Result<Loopback, PlanError> {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map_err(|source| PlanError::Domain {
                what: "find a free port on 127.0.0.1",
                source,
            })?
            .port();
        Ok(Loopback {
            env: self.env(),
            port,
        })
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        // Only this domain's own files (its prefix is this launcher's).
        if let Ok(rd) = std::fs::read_dir("/dev/shm") {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn programs() -> Programs {
        Programs::beside(PathBuf::from("/opt/kl/bin/klguard")).unwrap()
    }

    fn run_id() -> RunId {
        RunId::new("r1").unwrap()
    }

    fn run(id: &RunId) -> Run<'_> {
        Run {
            run: id,
            token: "00000000000000ab".parse().unwrap(),
            scenario: Path::new("s.toml"),
            out: Path::new("out"),
            particles: None,
            seed: None,
            timeout: Duration::from_millis(2500),
        }
    }

    fn words(s: &str) -> Vec<String> {
        s.split_whitespace().map(String::from).collect()
    }

    fn names(specs: &[ChildSpec]) -> Vec<&str> {
        specs.iter().map(|s| s.name).collect()
    }

    const IDENT: &str = "--run-id r1 --run-token 00000000000000ab";

    #[test]
    fn a_plain_run_is_monitor_guidance_and_one_truth() {
        let id = run_id();
        let mut r = run(&id);
        (r.particles, r.seed) = (Some(500), Some(7));
        let truth = Truth {
            cloud_points: 64,
            ..Truth::default()
        };
        let specs = run_children(&programs(), &r, Some(&truth), 2).unwrap();
        assert_eq!(
            names(&specs),
            ["klguard-monitor", "klguard-guidance", "klguard-truth"]
        );
        let roles: Vec<Role> = specs.iter().map(|s| s.role).collect();
        assert_eq!(roles, [Role::Monitor, Role::Guidance, Role::Truth]);
        // The truth's threads (all the cores unless given) told to truth, and to
        // guidance and the monitor, which record them.
        let m = format!("{IDENT} --scenario s.toml --out out --timeout 2.5 --truth-threads 2");
        assert_eq!(specs[0].args, words(&m));
        let g = format!(
            "{IDENT} --scenario s.toml --out out --particles 500 --seed 7 --linger 2.5 \
             --truth-threads 2"
        );
        assert_eq!(specs[1].args, words(&g));
        let t = format!("{IDENT} --cloud-points 64 --threads 2");
        assert_eq!(specs[2].args, words(&t));
        for s in &specs {
            assert_eq!(s.program, Path::new("/opt/kl/bin").join(s.name));
            let progress = (crate::progress::PROGRESS_ENV.to_string(), "1".to_string());
            match s.role {
                Role::Guidance => assert_eq!(s.env, [vec![progress], blas_env()].concat()),
                _ => assert_eq!(s.env, [progress]),
            }
        }
        let one = Truth {
            threads: Some(1),
            ..truth
        };
        let specs = run_children(&programs(), &r, Some(&one), 2).unwrap();
        for s in &specs[..2] {
            assert!(
                s.args.ends_with(&words("--truth-threads 1")),
                "{:?}",
                s.args
            );
        }
        assert!(specs[2].args.ends_with(&words("--threads 1")));
        // A user's simulator in place of klguard-truth: the launcher adds it, and
        // its threads are not told (it chooses them).
        let specs = run_children(&programs(), &r, None, 2).unwrap();
        assert_eq!(names(&specs), ["klguard-monitor", "klguard-guidance"]);
        assert!(specs
            .iter()
            .all(|s| !s.args.contains(&"--truth-threads".to_string())));
    }

    #[test]
    fn local_shards_share_the_cores_unless_threads_are_given() {
        let id = run_id();
        let mut truth = Truth {
            shards: Some(3),
            cloud_points: 16,
            ..Truth::default()
        };
        let specs = run_children(&programs(), &run(&id), Some(&truth), 7).unwrap();
        assert_eq!(
            names(&specs)[2..],
            ["klguard-truth[0]", "klguard-truth[1]", "klguard-truth[2]"]
        );
        assert!(specs[0]
            .args
            .ends_with(&words("--truth-threads 2 --shards 3")));
        for (i, s) in specs[2..].iter().enumerate() {
            let want = format!("{IDENT} --shard {i}/3 --threads 2 --cloud-points 16");
            assert_eq!(s.args, words(&want), "7 cores over 3 shards: 2 each");
            assert_eq!(s.program, Path::new("/opt/kl/bin/klguard-truth"));
        }
        truth.threads = Some(5);
        let specs = run_children(&programs(), &run(&id), Some(&truth), 7).unwrap();
        assert!(specs[2]
            .args
            .ends_with(&words("--threads 5 --cloud-points 16")));
        assert_eq!(threads_each(None, 4, 2), 1, "never fewer than one thread");
        assert_eq!(threads_each(None, 0, 6), 6);
    }

    #[test]
    fn remote_shards_add_the_home_relay_listening_for_them() {
        let id = run_id();
        let truth = Truth {
            shards: Some(4),
            remote: vec![1, 3],
            listen: vec!["tcp/0.0.0.0:7447".into(), "tcp/[::]:7447".into()],
            cloud_points: 8,
            ..Truth::default()
        };
        let specs = run_children(&programs(), &run(&id), Some(&truth), 4).unwrap();
        let want = [
            "klguard-monitor",
            "klguard-guidance",
            "klguard-truth[0]",
            "klguard-truth[2]",
            "klguard-relay",
        ];
        assert_eq!(names(&specs), want);
        assert!(specs[3]
            .args
            .ends_with(&words("--shard 2/4 --threads 2 --cloud-points 8")));
        // The other host chooses its shards' threads: not recorded as known.
        assert_eq!(truth.threads_per_process(4), None);
        assert!(specs[..2]
            .iter()
            .all(|s| !s.args.contains(&"--truth-threads".to_string())));
        let relay = &specs[4];
        assert_eq!(relay.role, Role::Relay);
        assert_eq!(relay.program, Path::new("/opt/kl/bin/klguard-relay"));
        let args = format!("home {IDENT} --listen tcp/0.0.0.0:7447 --listen tcp/[::]:7447");
        assert_eq!(relay.args, words(&args));
    }

    #[test]
    fn the_loopback_mode_runs_the_remote_side_in_the_second_domain() {
        let id = run_id();
        let domain = (
            "KLGUARD_ICEORYX2_CONFIG".to_string(),
            "/d/x.toml".to_string(),
        );
        let truth = Truth {
            shards: Some(2),
            remote: vec![1],
            loopback: Some(Loopback {
                env: domain.clone(),
                port: 4321,
            }),
            cloud_points: 8,
            ..Truth::default()
        };
        let specs = run_children(&programs(), &run(&id), Some(&truth), 4).unwrap();
        let want = [
            "klguard-monitor",
            "klguard-guidance",
            "klguard-truth[0]",
            "klguard-relay",
            "klguard-relay[remote]",
            "klguard-truth[1]",
        ];
        assert_eq!(names(&specs), want);
        let home = format!("home {IDENT} --listen tcp/127.0.0.1:4321");
        assert_eq!(specs[3].args, words(&home));
        let remote = "remote --run-id r1 --shard 1/2 --connect tcp/127.0.0.1:4321";
        assert_eq!(specs[4].args, words(remote));
        // Both shards on this machine: the cores shared by two; no token, no clouds.
        let shard = "--run-id r1 --shard 1/2 --threads 2 --cloud-points 0";
        assert_eq!(specs[5].args, words(shard));
        assert_eq!(specs[2].env.len(), 1, "the home side stays in this domain");
        for s in &specs[4..] {
            assert_eq!(s.env.last(), Some(&domain), "{}", s.name);
        }
    }

    #[test]
    fn remote_shards_that_cannot_be_reached_are_refused() {
        let id = run_id();
        let mut truth = Truth {
            shards: Some(2),
            remote: vec![2],
            ..Truth::default()
        };
        let e = run_children(&programs(), &run(&id), Some(&truth), 2).unwrap_err();
        assert!(matches!(e, PlanError::RemoteShard { shard: 2, count: 2 }));
        assert_eq!(
            e.to_string(),
            "--remote-shards: shard 2 is not one of the 2 shards (0..2)"
        );
        truth.remote = vec![0];
        let e = run_children(&programs(), &run(&id), Some(&truth), 2).unwrap_err();
        assert!(matches!(e, PlanError::NoListen), "{e}");
    }

    #[test]
    fn a_remote_host_runs_its_relay_and_its_shards() {
        let id = run_id();
        let shards = [ShardOf::new(1, 3).unwrap(), ShardOf::new(2, 3).unwrap()];
        let connect = ["tcp/10.0.0.1:7447".to_string()];
        let remote = Remote {
            run: &id,
            shards: &shards,
            connect: &connect,
            connect_timeout: Duration::from_secs(30),
            threads: None,
        };
        let specs = remote_children(&programs(), &remote, 5).unwrap();
        let want = [
            "klguard-relay[remote]",
            "klguard-truth[1]",
            "klguard-truth[2]",
        ];
        assert_eq!(names(&specs), want);
        let relay = "remote --run-id r1 --shard 1/3 --shard 2/3 --connect tcp/10.0.0.1:7447 \
                     --connect-timeout 30";
        assert_eq!(specs[0].args, words(relay));
        let shard = "--run-id r1 --shard 2/3 --threads 2 --cloud-points 0";
        assert_eq!(specs[2].args, words(shard));
        let mixed = [shards[0], ShardOf::new(0, 2).unwrap()];
        let remote = Remote {
            shards: &mixed,
            ..remote
        };
        let e = remote_children(&programs(), &remote, 5).unwrap_err();
        assert_eq!(
            e.to_string(),
            "--shard 0/2: all shards must be of the same count (3)"
        );
    }

    #[test]
    fn a_missing_program_is_named_with_where_it_was_looked_for() {
        let dir = tempfile::tempdir().unwrap();
        let exe = dir.path().join("klguard");
        std::fs::write(dir.path().join("klguard-monitor"), "").unwrap();
        let programs = Programs::beside(exe.clone()).unwrap();
        let id = run_id();
        let specs = run_children(&programs, &run(&id), None, 1).unwrap();
        let e = programs.check(&specs).unwrap_err();
        let path = dir.path().join("klguard-guidance");
        let want = format!(
            "klguard-guidance not found next to {} (looked for {})",
            exe.display(),
            path.display()
        );
        assert_eq!(e.to_string(), want);
        std::fs::write(&path, "").unwrap();
        programs.check(&specs).unwrap();
    }

    #[test]
    fn a_domain_names_its_config_and_leaves_nothing_behind() {
        let d = Domain::new().unwrap();
        let (name, path) = d.env();
        assert_eq!(name, crate::ICEORYX2_CONFIG_ENV);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains(&format!("prefix = \"{}\"", d.prefix)),
            "{text}"
        );
        assert!(d.loopback().unwrap().port > 0);
        drop(d);
        assert!(!Path::new(&path).exists());
    }
}
