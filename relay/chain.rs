//! The plan versions a relay carries between hosts (ipc/README.md section 13): the
//! first plan, then each re-plan, in version order, each checked as a consumer on
//! the plan service checks it (`validate::check_plan` with the run's id and, when
//! known, the launch's token for the first plan; `PlanVersions::take_up` with its
//! identity for the re-plans: the next version only, a later first node, at most
//! `versions::MAX_REPLANS`). Both sides keep one: the home relay offers what comes
//! from guidance and serves the chain from a version on to a remote relay that asks;
//! the remote relay offers what comes over zenoh (a put, or the answer to a query:
//! a late joiner gets the whole chain) and republishes each new version, in order,
//! on its host's plan service.
//!
//! A version that comes before its predecessor (a put overtaking the answer to a
//! query) is held until the predecessor arrives; a version already in the chain is
//! a repeat; anything else refused changes nothing.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use klguard_ipc::messages::{PlanHeader, PlanNode};
use klguard_ipc::versions::{PlanVersions, MAX_REPLANS};
use klguard_ipc::{validate, ContractError, RunId, RunIdentity, RunToken};
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::query::Reply;
use zenoh::Wait;

use crate::wire::{self, BadFrame, Frame};

/// One plan version: its header and its slice of nodes.
pub type Version = (PlanHeader, Vec<PlanNode>);

/// The plan versions of one run (module docs).
pub struct Chain {
    run: RunId,
    token: Option<RunToken>,
    /// The first plan's identity and the versions taken up, once the first came.
    taken: Option<(RunIdentity, PlanVersions)>,
    /// Each version's frame, in version order.
    frames: Vec<Vec<u8>>,
    /// Versions that came before their predecessor, by version.
    ahead: BTreeMap<u64, Version>,
}

impl Chain {
    /// The chain of run `run`, of the launch `token` when known (else the first
    /// plan's is adopted).
    pub fn new(run: RunId, token: Option<RunToken>) -> Self {
        Chain {
            run,
            token,
            taken: None,
            frames: Vec::new(),
            ahead: BTreeMap::new(),
        }
    }

    /// The first plan's identity, once it came.
    pub fn identity(&self) -> Option<&RunIdentity> {
        self.taken.as_ref().map(|(id, _)| id)
    }

    /// Versions in the chain.
    pub fn versions(&self) -> usize {
        self.frames.len()
    }

    /// The frames of versions `from` on, in version order.
    pub fn frames_from(&self, from: usize) -> &[Vec<u8>] {
        &self.frames[from.min(self.frames.len())..]
    }

    /// Offer one plan version: the versions it lets into the chain, in order (itself
    /// and any held for it; none for a repeat or a version held), or why it is
    /// refused.
    pub fn offer(
        &mut self,
        h: PlanHeader,
        nodes: Vec<PlanNode>,
    ) -> Result<Vec<Version>, ContractError> {
        let next = self.frames.len() as u64;
        if let Some((id, _)) = &self.taken {
            // The identity first: a repeat of another launch is no repeat.
            validate::check_header(&h, &self.run, Some(id.token))?;
        } else {
            validate::check_header(&h, &self.run, self.token)?;
        }
        if h.plan_version < next {
            return Ok(Vec::new());
        }
        if h.plan_version > next {
            if h.plan_version > MAX_REPLANS {
                return Err(ContractError::new(
                    None,
                    "plan_version",
                    format!(
                        "{} is beyond the contract's {MAX_REPLANS} re-plans",
                        h.plan_version
                    ),
                ));
            }
            self.ahead.insert(h.plan_version, (h, nodes));
            return Ok(Vec::new());
        }
        self.take(h, nodes)?;
        let mut new = vec![self.last()];
        // Those held for it, as far as they follow on.
        while let Some(v) = self.ahead.remove(&(self.frames.len() as u64)) {
            match self.take(v.0, v.1) {
                Ok(()) => new.push(self.last()),
                Err(_) => break,
            }
        }
        let next = self.frames.len() as u64;
        self.ahead.retain(|&v, _| v > next);
        Ok(new)
    }

    fn last(&self) -> Version {
        match Frame::decode(self.frames.last().expect("taken")) {
            Ok(Frame::Plan(h, n)) => (h, n),
            e => unreachable!("the chain holds plan frames it encoded: {e:?}"),
        }
    }

    /// Check the next version and append it.
    fn take(&mut self, h: PlanHeader, nodes: Vec<PlanNode>) -> Result<(), ContractError> {
        match &mut self.taken {
            None => {
                let id = validate::check_plan(&h, &nodes, &self.run, self.token)?;
                let versions = PlanVersions::new(h.node_count, MAX_REPLANS);
                self.taken = Some((id, versions));
            }
            Some((id, versions)) => {
                let mut check = versions.clone();
                check.take_up(&h, &nodes, id)?;
                *versions = check;
            }
        }
        self.frames.push(Frame::Plan(h, nodes).encode());
        Ok(())
    }
}

/// The selector parameter of a query for the chain from a version on.
pub const FROM: &str = "from";

/// Serve `chain` on `key`: a query answers with one bundle of the frames of the
/// versions from its `from` parameter on (all without it; none yet: an empty one).
/// One reply, not one per version: a query consolidates replies of one key.
pub fn serve(
    zs: &zenoh::Session,
    key: &str,
    chain: Arc<Mutex<Chain>>,
) -> anyhow::Result<zenoh::query::Queryable<()>> {
    zs.declare_queryable(key)
        .callback(move |q| {
            let from = q
                .parameters()
                .get(FROM)
                .and_then(|v| v.parse().ok())
                .unwrap_or(0);
            let bundle = match chain.lock() {
                Ok(c) => wire::bundle(c.frames_from(from)),
                Err(_) => return,
            };
            let _ = q.reply(q.key_expr().clone(), bundle).wait();
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("serve {key}: {e}"))
}

/// Ask `key` for the versions from `from` on; the answer comes on the handler.
pub fn ask(
    zs: &zenoh::Session,
    key: &str,
    from: usize,
    timeout: Duration,
) -> anyhow::Result<FifoChannelHandler<Reply>> {
    zs.get(format!("{key}?{FROM}={from}"))
        .timeout(timeout)
        .with(FifoChannel::new(16))
        .wait()
        .map_err(|e| anyhow::anyhow!("ask {key} for the plan versions from {from}: {e}"))
}

/// The plan versions in an answer to [`ask`], in its order.
pub fn versions_in(bundle: &[u8]) -> Result<Vec<Version>, BadFrame> {
    wire::unbundle(bundle)?
        .into_iter()
        .map(|f| match f {
            Frame::Plan(h, n) => Ok((h, n)),
            _ => Err(BadFrame(
                "a frame other than a plan in the plan versions".into(),
            )),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use klguard_ipc::messages::fixed_text;

    const N: u64 = 6;

    fn run() -> RunId {
        RunId::new("chain-test").unwrap()
    }

    fn token() -> RunToken {
        "00000000000000a1".parse().unwrap()
    }

    /// Plan version `v` from node `first` (nodes first..N-1) of the launch `token`.
    fn version(v: u64, first: u64, token: RunToken) -> Version {
        let mut h = PlanHeader::zeroed();
        h.run_id = run().to_bytes();
        h.run_token = token.get();
        h.plan_version = v;
        h.node_count = N;
        h.gamma_count = 1;
        h.gammas[0] = 10.0;
        h.mu = 0.01215;
        h.sigma_n = 1e-5;
        (h.lu_km, h.tu_s, h.vu_km_s) = (384400.0, 375190.0, 1.0245);
        h.keep_out_lu = 1e-6;
        h.tolerance = 0.01;
        h.particles = 100;
        h.substeps = 4;
        h.orbit_period_tu = 1.5;
        h.sdp_status = fixed_text("Solved");
        let nodes = (first..N)
            .map(|k| {
                let mut n = PlanNode::zeroed();
                n.run_id = h.run_id;
                n.run_token = h.run_token;
                n.plan_version = v;
                n.k = k;
                n.t = 0.1 * k as f64;
                n.mean[0] = 1.0 - h.mu;
                for i in 0..6 {
                    n.cov[7 * i] = 1e-8 * (1 + v) as f64;
                }
                n
            })
            .collect();
        (h, nodes)
    }

    fn versions_of(new: &[Version]) -> Vec<u64> {
        new.iter().map(|(h, _)| h.plan_version).collect()
    }

    /// The chain grows one version at a time; a repeat adds nothing; each frame is
    /// the version's plan as offered, and the chain is served from any version on.
    #[test]
    fn versions_join_in_order_and_repeats_add_nothing() {
        let mut c = Chain::new(run(), Some(token()));
        let v0 = version(0, 0, token());
        let new = c.offer(v0.0, v0.1.clone()).unwrap();
        assert_eq!(new, vec![v0.clone()]);
        assert_eq!(c.identity().unwrap().token, token());
        assert!(c.offer(v0.0, v0.1.clone()).unwrap().is_empty(), "a repeat");
        let v1 = version(1, 2, token());
        assert_eq!(versions_of(&c.offer(v1.0, v1.1.clone()).unwrap()), [1]);
        let v2 = version(2, 4, token());
        assert_eq!(versions_of(&c.offer(v2.0, v2.1.clone()).unwrap()), [2]);
        assert_eq!(c.versions(), 3);
        let frames: Vec<Frame> = c
            .frames_from(1)
            .iter()
            .map(|f| Frame::decode(f).unwrap())
            .collect();
        assert_eq!(frames, [Frame::Plan(v1.0, v1.1), Frame::Plan(v2.0, v2.1)]);
        assert!(c.frames_from(3).is_empty() && c.frames_from(9).is_empty());
        assert_eq!(c.frames_from(0).len(), 3);
    }

    /// A version that overtakes its predecessor is held, and joins right after it;
    /// so does the whole chain offered newest first (a put before a query's answer).
    #[test]
    fn a_version_ahead_waits_for_its_predecessor() {
        let vs = [
            version(0, 0, token()),
            version(1, 1, token()),
            version(2, 3, token()),
        ];
        let mut c = Chain::new(run(), None);
        assert!(c.offer(vs[2].0, vs[2].1.clone()).unwrap().is_empty());
        assert!(c.offer(vs[1].0, vs[1].1.clone()).unwrap().is_empty());
        assert!(c.identity().is_none());
        let new = c.offer(vs[0].0, vs[0].1.clone()).unwrap();
        assert_eq!(new, vs.to_vec());
        assert_eq!(c.versions(), 3);
    }

    /// Refused: another run or launch, a version beyond the contract's limit, a
    /// re-plan that does not start after its predecessor's first node, one whose
    /// slice is not nodes f..N-1, a first plan that is no whole plan. Nothing
    /// refused changes the chain.
    #[test]
    fn what_a_consumer_refuses_is_refused_and_changes_nothing() {
        let mut c = Chain::new(run(), Some(token()));
        let other: RunToken = "00000000000000b2".parse().unwrap();
        let (h, n) = version(0, 0, other);
        assert_eq!(c.offer(h, n).unwrap_err().field, "run_token");
        let (mut h, n) = version(0, 0, token());
        h.node_count = N + 1;
        assert_eq!(c.offer(h, n).unwrap_err().field, "node_count");
        assert!(c.identity().is_none() && c.versions() == 0);
        let (h, n) = version(0, 0, token());
        c.offer(h, n).unwrap();
        let (h, n) = version(1, 3, token());
        c.offer(h, n).unwrap();
        // Not after version 1's first node.
        let (h, n) = version(2, 3, token());
        assert_eq!(c.offer(h, n).unwrap_err().field, "k");
        // Another launch's version 2, and a cut slice.
        let (h, n) = version(2, 4, other);
        assert_eq!(c.offer(h, n).unwrap_err().field, "run_token");
        let (h, mut n) = version(2, 4, token());
        n.pop();
        assert_eq!(c.offer(h, n).unwrap_err().field, "node_count");
        let (h, n) = version(MAX_REPLANS + 1, 5, token());
        assert_eq!(c.offer(h, n).unwrap_err().field, "plan_version");
        assert_eq!(c.versions(), 2);
        // The chain goes on with a valid version 2.
        let (h, n) = version(2, 4, token());
        assert_eq!(versions_of(&c.offer(h, n).unwrap()), [2]);
    }

    /// A held version that turns out invalid once its predecessor came is dropped;
    /// the chain stops before it.
    #[test]
    fn a_held_version_that_fails_its_check_is_dropped() {
        let mut c = Chain::new(run(), Some(token()));
        // Version 2 from node 1, before version 1 from node 2: not later.
        let (h, n) = version(2, 1, token());
        assert!(c.offer(h, n).unwrap().is_empty());
        let (h, n) = version(1, 2, token());
        assert!(c.offer(h, n).unwrap().is_empty());
        let (h, n) = version(0, 0, token());
        assert_eq!(versions_of(&c.offer(h, n).unwrap()), [0, 1]);
        assert_eq!(c.versions(), 2);
        let (h, n) = version(2, 3, token());
        assert_eq!(versions_of(&c.offer(h, n).unwrap()), [2]);
    }

    /// Over zenoh (one session answers its own queries): a query from version v
    /// gets the versions from v on, in order, in one reply; the remote side's chain
    /// takes them up; a query beyond the chain gets an empty answer.
    #[test]
    fn a_query_gets_the_chain_from_the_version_it_asks() {
        let zs = crate::net::open(&crate::net::Net {
            listen: Vec::new(),
            connect: Vec::new(),
            multicast: false,
            connect_timeout: Duration::from_secs(5),
        })
        .unwrap();
        let key = crate::net::plan(&run());
        let home = Arc::new(Mutex::new(Chain::new(run(), Some(token()))));
        let vs = [
            version(0, 0, token()),
            version(1, 2, token()),
            version(2, 3, token()),
        ];
        for (h, n) in vs.clone() {
            home.lock().unwrap().offer(h, n).unwrap();
        }
        let _q = serve(&zs, &key, home).unwrap();
        let answer = |from: usize| -> Vec<Vec<Version>> {
            let replies = ask(&zs, &key, from, Duration::from_secs(5)).unwrap();
            let mut out = Vec::new();
            while let Ok(r) = replies.recv() {
                let s = r.result().expect("a reply");
                out.push(versions_in(&s.payload().to_bytes()).unwrap());
            }
            out
        };
        assert_eq!(answer(1), [vs[1..].to_vec()]);
        assert_eq!(answer(3), [Vec::<Version>::new()]);
        let mut remote = Chain::new(run(), None);
        let mut taken = Vec::new();
        for (h, n) in answer(0).concat() {
            taken.extend(remote.offer(h, n).unwrap());
        }
        assert_eq!(taken, vs.to_vec());
        assert!(versions_in(&wire::bundle(&[Frame::Sums(
            klguard_ipc::ShardSums::zeroed()
        )
        .encode()]))
        .is_err());
    }
}
