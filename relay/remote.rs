//! The remote side: on a host of shards. In this host's iceoryx2 world it stands for
//! guidance (publishing each plan version it got from zenoh, checked and in version
//! order (`chain`): from a put, or from the answer to a query for the versions after
//! those it has, asked until the first plan comes and then every few seconds, so a
//! put it missed still arrives; the plan service keeps every version for a late
//! shard) and for the monitor (taking the shards' sums, snapshots
//! and end markers, and republishing the home's RUN_OVER); on zenoh it puts each of
//! its shards' frames on `klguard/<run-id>/shard/<i>/data`, keeps them for the
//! queryable `.../cache`, and holds the liveliness token `klguard/<run-id>/alive/
//! shard/<i>` while shard i's process lives. When the home relay's token goes, it
//! lets its stand-ins go, so the shards see their monitor gone and stop.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;
use klguard_ipc::messages::{control_kind, role_code};
use klguard_ipc::peer::{Liveness, PeerWatch};
use klguard_ipc::services::{leaf, qos, Event, PlanPublisher, Stream};
use klguard_ipc::shard::ShardOf;
use klguard_ipc::{validate, Endpoint, ExitStatus, Failure, Role, RunId, RunIdentity};
use zenoh::handlers::FifoChannel;
use zenoh::sample::SampleKind;
use zenoh::Wait;

use crate::chain::{self, Chain, Version};
use crate::log;
use crate::net::{self, Net};
use crate::wire::{self, Frame};

pub struct Args {
    pub run_id: RunId,
    pub shards: Vec<ShardOf>,
    pub net: Net,
    pub timeout: Duration,
}

/// The frames of each shard so far, shared with the cache queryables.
type Caches = Arc<Mutex<HashMap<u64, Vec<Vec<u8>>>>>;

/// How often the remote relay asks for plan versions after the first plan: a put
/// it missed (a broken link) arrives within this.
const PLAN_RECHECK: Duration = Duration::from_secs(3);

pub fn run(args: Args) -> Result<()> {
    let run = &args.run_id;
    // The stand-ins of guidance and the monitor on this host, claimed like them.
    let g = Endpoint::new(run, Role::Guidance)?;
    let _gc = g.claim().map_err(Failure::from)?;
    let m = Endpoint::new(run, Role::Monitor)?;
    let _mc = m.claim().map_err(Failure::from)?;
    let events = m.events()?;
    let sums = m.sums_subscriber()?;
    let ends = m.end_subscriber_of(Stream::Shards)?;
    let snaps = m.snapshot_subscriber_of(Stream::Shards)?;
    let control = m.control_publisher()?;
    let zs = net::open(&args.net)?;
    let list: Vec<String> = args.shards.iter().map(|s| s.to_string()).collect();
    log!(
        "run {run}: remote relay for shard(s) {} (connect {:?})",
        list.join(", "),
        args.net.connect
    );
    let plan_sub = zs
        .declare_subscriber(net::plan(run))
        .with(FifoChannel::new(16))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribe to the plan: {e}"))?;
    let control_sub = zs
        .declare_subscriber(net::control(run))
        .with(FifoChannel::new(16))
        .wait()
        .map_err(|e| anyhow::anyhow!("subscribe to the control: {e}"))?;
    let home = zs
        .liveliness()
        .declare_subscriber(net::alive_home(run))
        .history(true)
        .with(FifoChannel::new(16))
        .wait()
        .map_err(|e| anyhow::anyhow!("watch the home relay: {e}"))?;
    let caches: Caches = Arc::default();
    let mut queryables = Vec::new();
    for s in &args.shards {
        let c = caches.clone();
        let i = s.index;
        let key = net::cache(run, i);
        let q = zs
            .declare_queryable(&key)
            .callback(move |q| {
                let frames = c.lock().map(|c| c.get(&i).cloned().unwrap_or_default());
                let bundle = wire::bundle(&frames.unwrap_or_default());
                let _ = q.reply(q.key_expr().clone(), bundle).wait();
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("serve {key}: {e}"))?;
        queryables.push(q);
    }

    let mut watches: Vec<(
        ShardOf,
        PeerWatch,
        Option<zenoh::liveliness::LivelinessToken>,
    )> = args
        .shards
        .iter()
        .map(|s| (*s, PeerWatch::instance(Role::Truth, &s.instance()), None))
        .collect();
    let mut plan: Option<(RunIdentity, PlanPublisher)> = None;
    let mut chain = Chain::new(run.clone(), None);
    let mut plan_query: Option<(
        Instant,
        zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>,
    )> = None;
    // Each producer's shard (from its sums), and frames of producers not placed yet.
    let mut producer_shard: HashMap<u64, u64> = HashMap::new();
    let mut pending: Vec<(u64, Vec<u8>)> = Vec::new();
    let mut heard = false;
    let mut last_announce: Option<Instant> = None;
    let mut home_seen = false;
    let mut over: Option<Instant> = None;
    let start = Instant::now();
    let forward = |shard: u64, bytes: Vec<u8>| -> Result<()> {
        let key = net::data(run, shard);
        zs.put(&key, bytes.clone())
            .congestion_control(net::NO_DROP)
            .wait()
            .map_err(|e| anyhow::anyhow!("put {key}: {e}"))?;
        caches
            .lock()
            .expect("cache lock")
            .entry(shard)
            .or_default()
            .push(bytes);
        Ok(())
    };
    loop {
        // The plan versions: from puts, and answers to queries for those after the
        // chain's (until the first plan comes, then every PLAN_RECHECK).
        let mut got: Vec<Version> = Vec::new();
        while let Ok(Some(s)) = plan_sub.try_recv() {
            match Frame::decode(&s.payload().to_bytes()) {
                Ok(Frame::Plan(h, nodes)) => got.push((h, nodes)),
                Ok(_) => log!("a frame other than a plan on the plan's key ignored"),
                Err(e) => log!("plan: {e}"),
            }
        }
        if let Some((_, q)) = &plan_query {
            while let Ok(Some(r)) = q.try_recv() {
                let Ok(s) = r.result() else { continue };
                match chain::versions_in(&s.payload().to_bytes()) {
                    Ok(v) => got.extend(v),
                    Err(e) => log!("plan versions: {e}"),
                }
            }
        }
        let every = if plan.is_none() {
            qos::REANNOUNCE
        } else {
            PLAN_RECHECK
        };
        if over.is_none()
            && plan_query
                .as_ref()
                .is_none_or(|(t, _)| t.elapsed() >= every)
        {
            let q = chain::ask(
                &zs,
                &net::plan(run),
                chain.versions(),
                Duration::from_secs(2),
            )?;
            plan_query = Some((Instant::now(), q));
        }
        for (h, nodes) in got {
            let version = h.plan_version;
            let new = match chain.offer(h, nodes) {
                Ok(new) => new,
                Err(e) => {
                    log!("plan version {version} refused: {e}");
                    continue;
                }
            };
            for (h, nodes) in new {
                if plan.is_none() {
                    let id = chain.identity().expect("the first plan taken").clone();
                    plan = Some((id, g.plan_publisher(nodes.len())?));
                }
                let (_, p) = plan.as_ref().expect("the publisher made");
                g.send_plan(p, h, &nodes)?;
                events.notify(Event::PlanPublished)?;
                log!(
                    "plan version {} received over zenoh and published (nodes {}..{})",
                    h.plan_version,
                    h.node_count - nodes.len() as u64,
                    h.node_count
                );
            }
        }
        // The shards' frames, in the order a producer sends them.
        while let Some(s) = snaps
            .receive()
            .map_err(|cause| klguard_ipc::IpcError::Receive {
                service: m.service(leaf::SHARD_SNAPSHOT),
                cause,
            })?
        {
            let h = *s.user_header();
            let f = Frame::Snapshot(h, s.payload().to_vec()).encode();
            drop(s);
            match producer_shard.get(&h.producer_id) {
                Some(&i) => forward(i, f)?,
                None => pending.push((h.producer_id, f)),
            }
        }
        while let Some(s) = sums
            .receive()
            .map_err(|cause| klguard_ipc::IpcError::Receive {
                service: m.service(leaf::SHARD_SUMS),
                cause,
            })?
        {
            let x = *s.payload();
            drop(s);
            if !args.shards.iter().any(|s| s.index == x.shard) {
                log!("sums of shard {} ignored: this relay is not its", x.shard);
                continue;
            }
            heard = true;
            if producer_shard.insert(x.producer_id, x.shard).is_none() {
                let (mine, rest): (Vec<_>, Vec<_>) =
                    pending.drain(..).partition(|(p, _)| *p == x.producer_id);
                pending = rest;
                for (_, f) in mine {
                    forward(x.shard, f)?;
                }
            }
            if let Some((_, w, _)) = watches.iter_mut().find(|(s, _, _)| s.index == x.shard) {
                w.saw();
            }
            forward(x.shard, Frame::Sums(x).encode())?;
        }
        while let Some(s) = ends
            .receive()
            .map_err(|cause| klguard_ipc::IpcError::Receive {
                service: m.service(leaf::SHARD_END),
                cause,
            })?
        {
            let e = *s.payload();
            drop(s);
            match producer_shard.get(&e.producer_id) {
                Some(&i) => forward(i, Frame::End(e).encode())?,
                None => log!(
                    "an end marker of producer {} that sent nothing",
                    e.producer_id
                ),
            }
        }
        if !heard && last_announce.is_none_or(|t| t.elapsed() >= qos::REANNOUNCE) {
            events.notify(Event::StatsSubscribed)?;
            last_announce = Some(Instant::now());
        }
        // Each shard's process: its token is on zenoh while it lives.
        for (s, w, token) in watches.iter_mut() {
            let Some(l) = w.poll(&m)? else { continue };
            match l {
                Liveness::Alive if token.is_none() => {
                    let key = net::alive_shard(run, s.index);
                    *token = Some(
                        zs.liveliness()
                            .declare_token(&key)
                            .wait()
                            .map_err(|e| anyhow::anyhow!("declare {key}: {e}"))?,
                    );
                }
                l if l.is_lost() || l == Liveness::Finished => {
                    let had_token = token.take().is_some();
                    if had_token && over.is_none() {
                        log!("shard {s} {} without ending its run", l.verb());
                    }
                }
                Liveness::NotYet if over.is_some() => {
                    token.take();
                }
                _ => {}
            }
        }
        // The end of the run, from home.
        while let Ok(Some(s)) = control_sub.try_recv() {
            let (Ok(Frame::Control(c)), Some((id, _))) =
                (Frame::decode(&s.payload().to_bytes()), &plan)
            else {
                continue;
            };
            let valid = validate::check_control(&c, id).is_ok()
                && c.kind == control_kind::RUN_OVER
                && c.sender == role_code::MONITOR;
            if valid && over.is_none() {
                control
                    .send_copy(c)
                    .map_err(|cause| klguard_ipc::IpcError::Send {
                        service: m.service(leaf::CONTROL),
                        cause,
                    })?;
                events.notify(Event::RunOver)?;
                log!("run over (from home)");
                over = Some(Instant::now());
            }
        }
        while let Ok(Some(s)) = home.try_recv() {
            match s.kind() {
                SampleKind::Put => home_seen = true,
                SampleKind::Delete if over.is_none() => {
                    let what = "the home relay is gone before the end of the run \
                                (its host or its relay stopped)";
                    return Err(Failure::new(ExitStatus::PeerDied, what).into());
                }
                SampleKind::Delete => {}
            }
        }
        if let Some(t) = over {
            // Done once every shard of ours has left (or after a bounded linger).
            let left = watches.iter().all(|(_, _, token)| token.is_none());
            if left || t.elapsed() >= Duration::from_secs(10) {
                return Ok(());
            }
        }
        if start.elapsed() >= args.timeout {
            let what = if home_seen {
                format!("no end of run within {:.0} s", args.timeout.as_secs_f64())
            } else {
                format!(
                    "the home relay never appeared within {:.0} s",
                    args.timeout.as_secs_f64()
                )
            };
            return Err(Failure::new(ExitStatus::Timeout, what).into());
        }
        let woke = events.wait(Duration::from_millis(20))?;
        if let Some((_, p)) = &plan {
            if !woke.is_empty() {
                klguard_ipc::session::update_connections(&g, p, leaf::PLAN)?;
            }
            if woke.contains(&Event::PlanRequest) {
                events.notify(Event::PlanPublished)?;
            }
        }
        if woke
            .iter()
            .any(|e| matches!(e, Event::TruthFailed | Event::PeerDied))
        {
            watches.iter_mut().for_each(|(_, w, _)| w.look_now());
        }
    }
}
