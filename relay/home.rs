//! The home side: on the host of guidance and the monitor. It takes every plan
//! version from iceoryx2, checked in order (`chain`), and offers each on zenoh (a
//! put, and a queryable that answers with the versions from the one asked on, for a
//! remote relay that joined late or missed a put); it stands for every remote shard in this host's iceoryx2 world: a
//! node `klguard/<run-id>/truth/shard-<i>` (with its claim) while the shard's
//! liveliness token is on zenoh, publishing the shard's frames on the `shards/`
//! services as the shard sent them; it forwards the monitor's RUN_OVER.
//!
//! Order and gaps: per producer, sums go out in node order, each once. A frame after
//! a gap (a node skipped: zenoh delivers nothing published before this relay's
//! subscription was known, or across a broken link) makes the relay ask the remote
//! relay's cache for the shard's frames and replay the missing ones first; so does a
//! shard's first appearance. A lost shard (token gone) or this relay's death makes
//! the shard's node disappear, which the monitor's watch over that shard sees.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;
use klguard_ipc::claim::Claim;
use klguard_ipc::messages::{
    EndOfStream, PlanHeader, PlanNode, ShardSums, SnapshotHeader, SnapshotPoint,
};
use klguard_ipc::peer::PeerWatch;
use klguard_ipc::services::{
    leaf, qos, EndPublisher, Event, Events, SnapshotPublisher, Stream, SumsPublisher,
};
use klguard_ipc::session::{self, ReceivedPlan};
use klguard_ipc::{Endpoint, ExitStatus, Failure, Role, RunId, RunIdentity, RunToken};
use zenoh::handlers::FifoChannel;
use zenoh::sample::SampleKind;
use zenoh::Wait;

use crate::chain::{self, Chain};
use crate::log;
use crate::net::{self, Net};
use crate::wire::{self, Frame};

/// How long a cache query waits for the remote relay's answer.
const CACHE_WAIT: Duration = Duration::from_secs(3);

pub struct Args {
    pub run_id: RunId,
    pub run_token: Option<RunToken>,
    pub net: Net,
    pub timeout: Duration,
}

/// One remote shard's stand-in in this host's iceoryx2 world.
struct Proxy {
    ep: Endpoint,
    _claim: Claim,
    sums: SumsPublisher,
    end: EndPublisher,
    snapshot: SnapshotPublisher,
    /// Last node forwarded, per producer.
    last: HashMap<u64, u64>,
    snapshots: HashSet<(u64, u64)>,
    ended: HashSet<u64>,
}

/// What a frame needs before it can go out.
enum Fit {
    Sent,
    Repeat,
    /// Frames are missing before it: ask the cache.
    Gap,
}

impl Proxy {
    fn new(run: &RunId, shard: u64, snapshot_cap: usize) -> Result<Self> {
        let ep = Endpoint::new_instance(run, Role::Truth, &klguard_ipc::shard::instance(shard))?;
        let claim = ep.claim().map_err(Failure::from)?;
        Ok(Proxy {
            sums: ep.sums_publisher()?,
            end: ep.end_publisher_of(Stream::Shards)?,
            snapshot: ep.snapshot_publisher_of(Stream::Shards, snapshot_cap)?,
            ep,
            _claim: claim,
            last: HashMap::new(),
            snapshots: HashSet::new(),
            ended: HashSet::new(),
        })
    }

    fn sums(&mut self, m: &ShardSums) -> Result<Fit> {
        let next = self.last.get(&m.producer_id).map_or(0, |l| l + 1);
        if m.k < next {
            return Ok(Fit::Repeat);
        }
        if m.k > next {
            return Ok(Fit::Gap);
        }
        self.sums
            .send_copy(*m)
            .map_err(|cause| klguard_ipc::IpcError::Send {
                service: self.ep.service(leaf::SHARD_SUMS),
                cause,
            })?;
        self.last.insert(m.producer_id, m.k);
        Ok(Fit::Sent)
    }

    fn end(&mut self, e: &EndOfStream) -> Result<Fit> {
        if self.ended.contains(&e.producer_id) {
            return Ok(Fit::Repeat);
        }
        let sent = self.last.get(&e.producer_id).map_or(0, |l| l + 1);
        if sent < e.nodes_sent {
            return Ok(Fit::Gap);
        }
        self.end
            .send_copy(*e)
            .map_err(|cause| klguard_ipc::IpcError::Send {
                service: self.ep.service(leaf::SHARD_END),
                cause,
            })?;
        self.ended.insert(e.producer_id);
        Ok(Fit::Sent)
    }

    fn snapshot(&mut self, h: &SnapshotHeader, pts: &[SnapshotPoint]) -> Result<Fit> {
        if !self.snapshots.insert((h.producer_id, h.k)) {
            return Ok(Fit::Repeat);
        }
        let service = || self.ep.service(leaf::SHARD_SNAPSHOT);
        let mut s = self
            .snapshot
            .loan_slice_uninit(pts.len())
            .map_err(|cause| klguard_ipc::IpcError::Loan {
                service: service(),
                cause,
            })?;
        *s.user_header_mut() = *h;
        s.write_from_fn(|i| pts[i])
            .send()
            .map_err(|cause| klguard_ipc::IpcError::Send {
                service: service(),
                cause,
            })?;
        Ok(Fit::Sent)
    }

    fn redeliver(&self) -> Result<()> {
        session::update_connections(&self.ep, &self.sums, leaf::SHARD_SUMS)?;
        session::update_connections(&self.ep, &self.end, leaf::SHARD_END)?;
        session::update_connections(&self.ep, &self.snapshot, leaf::SHARD_SNAPSHOT)?;
        Ok(())
    }
}

/// The frame's identity is this run's (the monitor checks the rest).
fn ours(f: &Frame, run: &RunIdentity) -> bool {
    let (id, token) = match f {
        Frame::Sums(m) => (&m.run_id, m.run_token),
        Frame::End(e) => (&e.run_id, e.run_token),
        Frame::Snapshot(h, _) => (&h.run_id, h.run_token),
        _ => return false,
    };
    run.id.matches(id) && token == run.token.get()
}

struct Home<'a> {
    run: &'a RunIdentity,
    session: &'a zenoh::Session,
    events: &'a Events,
    snapshot_cap: usize,
    proxies: BTreeMap<u64, Proxy>,
    /// Shards that could not be stood for (claimed by a local process).
    refused: HashSet<u64>,
}

impl Home<'_> {
    fn proxy(&mut self, shard: u64) -> Option<&mut Proxy> {
        if self.refused.contains(&shard) {
            return None;
        }
        if !self.proxies.contains_key(&shard) {
            match Proxy::new(&self.run.id, shard, self.snapshot_cap) {
                Ok(p) => {
                    log!("remote shard {shard} joined");
                    self.proxies.insert(shard, p);
                    self.replay(shard);
                }
                Err(e) => {
                    log!("remote shard {shard} ignored: {e:#}");
                    self.refused.insert(shard);
                    return None;
                }
            }
        }
        self.proxies.get_mut(&shard)
    }

    /// Forward one frame of `shard`; on a gap, replay the cache first.
    fn offer(&mut self, shard: u64, f: &Frame) -> Result<()> {
        if self.put(shard, f)? {
            self.replay(shard);
            self.put(shard, f)?;
        }
        Ok(())
    }

    /// Publish a frame if it fits; true when frames are missing before it.
    fn put(&mut self, shard: u64, f: &Frame) -> Result<bool> {
        if !ours(f, self.run) {
            log!("a frame of another run or launch on shard {shard}'s key ignored");
            return Ok(false);
        }
        let Some(p) = self.proxy(shard) else {
            return Ok(false);
        };
        let fit = match f {
            Frame::Sums(m) if m.shard == shard => p.sums(m)?,
            Frame::End(e) => p.end(e)?,
            Frame::Snapshot(h, pts) => p.snapshot(h, pts)?,
            _ => return Ok(false),
        };
        match fit {
            Fit::Sent => {
                let ev = match f {
                    Frame::End(_) => Event::EndOfStream,
                    _ => Event::Stats,
                };
                self.events.notify(ev)?;
                Ok(false)
            }
            Fit::Repeat => Ok(false),
            Fit::Gap => Ok(true),
        }
    }

    /// Ask shard's remote relay for every frame so far and forward those missing.
    fn replay(&mut self, shard: u64) {
        let key = net::cache(&self.run.id, shard);
        let replies = match self
            .session
            .get(&key)
            .timeout(CACHE_WAIT)
            .with(FifoChannel::new(16))
            .wait()
        {
            Ok(r) => r,
            Err(e) => {
                log!("cannot ask {key}: {e}");
                return;
            }
        };
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            match wire::unbundle(&sample.payload().to_bytes()) {
                Ok(frames) => {
                    for f in &frames {
                        if let Err(e) = self.put(shard, f) {
                            log!("shard {shard}: a cached frame not forwarded: {e:#}");
                        }
                    }
                }
                Err(e) => log!("{key}: {e}"),
            }
        }
    }
}

pub fn run(args: Args) -> Result<()> {
    let ep = Endpoint::new(&args.run_id, Role::Relay)?;
    let _claim = ep.claim().map_err(Failure::from)?;
    let events = ep.events()?;
    let plan_sub = ep.plan_subscriber()?;
    let control = ep.control_subscriber()?;
    let zs = net::open(&args.net)?;
    log!(
        "run {}: home relay on zenoh (listen {:?}, connect {:?})",
        args.run_id,
        args.net.listen,
        args.net.connect
    );
    let _alive = zs
        .liveliness()
        .declare_token(net::alive_home(&args.run_id))
        .wait()
        .map_err(|e| anyhow::anyhow!("declare the home relay's liveliness: {e}"))?;
    let ReceivedPlan {
        header,
        nodes,
        identity,
    } = session::wait_for_plan(&ep, &events, &plan_sub, args.run_token, args.timeout, |e| {
        log!("plan refused: {e}")
    })?;
    let plan_key = net::plan(&args.run_id);
    let chain = Arc::new(Mutex::new(Chain::new(
        args.run_id.clone(),
        Some(identity.token),
    )));
    let _plan_q = chain::serve(&zs, &plan_key, Arc::clone(&chain))?;
    let offer = |h: PlanHeader, nodes: Vec<PlanNode>| -> Result<()> {
        let new = chain.lock().expect("chain lock").offer(h, nodes);
        match new {
            Ok(new) => {
                for (h, nodes) in new {
                    let first = h.node_count - nodes.len() as u64;
                    zs.put(&plan_key, Frame::Plan(h, nodes).encode())
                        .congestion_control(net::NO_DROP)
                        .wait()
                        .map_err(|e| anyhow::anyhow!("put {plan_key}: {e}"))?;
                    log!(
                        "plan version {} offered on {plan_key} (nodes {first}..{})",
                        h.plan_version,
                        h.node_count
                    );
                }
            }
            Err(e) => log!("plan version {} refused: {e}", h.plan_version),
        }
        Ok(())
    };
    offer(header, nodes)?;

    let data = zs
        .declare_subscriber(net::all_data(&args.run_id))
        .with(FifoChannel::new(1 << 16))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribe to the shards' data: {e}"))?;
    let alive = zs
        .liveliness()
        .declare_subscriber(net::all_alive_shards(&args.run_id))
        .history(true)
        .with(FifoChannel::new(1024))
        .wait()
        .map_err(|e| anyhow::anyhow!("watch the shards' liveliness: {e}"))?;
    let mut home = Home {
        run: &identity,
        session: &zs,
        events: &events,
        snapshot_cap: header.snapshot_cap.max(1) as usize,
        proxies: BTreeMap::new(),
        refused: HashSet::new(),
    };
    let mut monitor = PeerWatch::new(Role::Monitor);
    let start = Instant::now();
    loop {
        // Each re-plan guidance publishes, in version order.
        while let Some(s) = plan_sub
            .receive()
            .map_err(|cause| klguard_ipc::IpcError::Receive {
                service: ep.service(leaf::PLAN),
                cause,
            })?
        {
            let (h, nodes) = (*s.user_header(), s.payload().to_vec());
            drop(s);
            offer(h, nodes)?;
        }
        while let Ok(Some(s)) = alive.try_recv() {
            let Some(shard) = net::shard_of_key(s.key_expr().as_str()) else {
                continue;
            };
            match s.kind() {
                SampleKind::Put => {
                    home.proxy(shard);
                }
                SampleKind::Delete => {
                    if home.proxies.remove(&shard).is_some() {
                        log!("remote shard {shard} is gone (its process or its host's relay)");
                        events.notify(Event::PeerDied)?;
                    }
                    home.refused.remove(&shard);
                }
            }
        }
        while let Ok(Some(s)) = data.try_recv() {
            let Some(shard) = net::shard_of_key(s.key_expr().as_str()) else {
                continue;
            };
            match Frame::decode(&s.payload().to_bytes()) {
                Ok(f) => {
                    if let Err(e) = home.offer(shard, &f) {
                        log!("shard {shard}: a frame not forwarded: {e:#}");
                    }
                }
                Err(e) => log!("shard {shard}: {e}"),
            }
        }
        if let Some(c) = session::run_over_received(&control, &identity, |e| {
            log!("control message refused: {e}")
        })? {
            let key = net::control(&args.run_id);
            zs.put(&key, Frame::Control(c).encode())
                .congestion_control(net::NO_DROP)
                .wait()
                .map_err(|e| anyhow::anyhow!("put {key}: {e}"))?;
            log!("run over: forwarded to the remote hosts");
            // Let the put leave before the session closes.
            std::thread::sleep(Duration::from_millis(300));
            return Ok(());
        }
        if let Some(l) = monitor.poll(&ep)?.filter(|l| l.is_lost()) {
            let what = format!(
                "klguard-monitor {} before announcing the end of the run",
                l.verb()
            );
            return Err(Failure::new(ExitStatus::PeerDied, what).into());
        }
        if start.elapsed() >= args.timeout {
            let what = format!(
                "no end of run announced within {:.0} s",
                args.timeout.as_secs_f64()
            );
            return Err(Failure::new(ExitStatus::Timeout, what).into());
        }
        let woke = events.wait(Duration::from_millis(20))?;
        if woke.contains(&Event::StatsSubscribed) {
            for p in home.proxies.values() {
                p.redeliver()?;
            }
            events.notify(Event::EndOfStream)?;
        }
        if woke
            .iter()
            .any(|e| matches!(e, Event::MonitorFailed | Event::PeerDied))
        {
            monitor.look_now();
        }
        let _ = qos::LIVENESS_PERIOD;
    }
}
