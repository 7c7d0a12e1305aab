//! The monitor's non-Gaussian estimates, off its collect loop: particle clouds
//! (`klguard/<run-id>/cloud`, sent before their node's statistics) are validated,
//! copied out of shared memory and held by node; when a node's statistics are
//! evaluated, its cloud goes to a worker pool that runs the library's k-NN estimate
//! (`klguard::verdict::Monitor::non_gaussian`), at most [`MAX_QUEUED_POINTS`] points
//! waiting, so the loop never waits for an estimate. A verdict is complete once its
//! estimate is attached (or known unavailable, with the reason); complete verdicts
//! are handed out in the order their nodes were accepted.
//!
//! A re-plan ([`Estimates::reopen`]) reopens its nodes: what was held or pending for
//! them under the older version is dropped (an estimate still running for one is
//! discarded when it finishes), their clouds are taken again from the new version,
//! and the new version's monitor makes their verdicts. A cloud of the next version
//! that arrives before its plan (plan and clouds travel on different services) is
//! held, as the assembler holds statistics: at most one per node, its points counted
//! against [`MAX_QUEUED_POINTS`]; the re-plan then keeps those of its nodes and
//! refuses the others (field `k`).
//!
//! What decides an unavailable estimate: no cloud of that node from the producer of
//! its statistics arrived first, the queue was full when it arrived, or estimates are
//! off (`[monitor] knn_points = 0`, no reason given then).

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use klguard::entropy::knn::NonGaussian;
use klguard::linalg::Vec6;
use klguard::verdict::{Monitor, NodeCloud, Verdict};

use crate::assemble::{Message, Rejection};
use crate::messages::{CloudHeader, CloudPoint};
use crate::services::{leaf, CloudSubscriber};
use crate::{validate, RunIdentity};

/// Most cloud points (twins included) waiting for the k-NN workers: 8 Mi points,
/// 384 MB. A cloud beyond it is not estimated (its node says so): memory stays
/// bounded and the stream is never held up.
pub const MAX_QUEUED_POINTS: usize = 8 << 20;

/// A cloud copied out of shared memory, waiting for its node's statistics.
struct StoredCloud {
    producer: u64,
    states: Vec<Vec6>,
    twin: Option<Vec<Vec6>>,
}

impl StoredCloud {
    fn points(&self) -> usize {
        self.states.len() + self.twin.as_ref().map_or(0, Vec::len)
    }
}

/// A finished estimate: node, generation, result, when it started and ended, and
/// the cloud's buffers handed back for the next clouds.
type Estimate = (
    usize,
    u64,
    Option<klguard::error::Result<NonGaussian>>,
    Instant,
    Instant,
    StoredCloud,
);

/// Most buffers kept for reuse: a cloud copied into a buffer already touched costs
/// no page faults, and a few cover the clouds in flight at once.
const SPARE_BUFFERS: usize = 8;

/// How long [`Estimates::poll`] and [`Estimates::poll_within`] wait for running
/// estimates before they take what has finished.
#[derive(Clone, Copy)]
enum Wait {
    No,
    All,
    /// For the first one to finish, at most this long.
    First(Duration),
}

/// Clouds by node, the worker pool, the verdicts waiting for their estimate and those
/// complete.
pub struct Estimates {
    eval: Arc<Monitor>,
    /// Whether estimates are made at all (`[monitor] knn_points > 0`).
    enabled: bool,
    pool: rayon::ThreadPool,
    tx: mpsc::Sender<Estimate>,
    rx: mpsc::Receiver<Estimate>,
    stored: HashMap<usize, StoredCloud>,
    /// Clouds of the next plan version, by node, held until it is taken up, and the
    /// nodes of that version whose cloud did not fit (with why).
    ahead: HashMap<usize, StoredCloud>,
    ahead_skipped: HashMap<usize, String>,
    /// Nodes already evaluated (a later cloud for them is not kept).
    seen: HashSet<usize>,
    /// Buffers of estimated clouds, for the next copies.
    spare: Vec<Vec<Vec6>>,
    queued_points: usize,
    running: usize,
    /// Nodes whose cloud was not estimated, and why.
    skipped: HashMap<usize, String>,
    rejected: Vec<Rejection>,
    /// Verdicts waiting for their estimate (with the node's particle count, the
    /// points queued for it and the generation of the estimate).
    waiting: HashMap<usize, (Verdict, u64, usize, u64)>,
    /// Estimates started so far (tags each, so a reopened node ignores an old one).
    generation: u64,
    /// Complete verdicts, by node.
    finals: BTreeMap<usize, Verdict>,
    /// Accepted nodes not yet handed out, in acceptance order.
    order: VecDeque<usize>,
    /// Wall seconds from the first estimate's start to the last one's end. (A sum of
    /// the estimates' own durations would count the work a worker takes up from the
    /// others while it waits inside an estimate, and the overlaps, many times over.)
    pub seconds: f64,
    /// The first start and the last end so far.
    span: Option<(Instant, Instant)>,
}

impl Estimates {
    /// The estimates of `eval` on `threads` workers (all cores when None).
    pub fn new(
        eval: Arc<Monitor>,
        enabled: bool,
        threads: Option<usize>,
    ) -> Result<Self, rayon::ThreadPoolBuildError> {
        let mut pool = rayon::ThreadPoolBuilder::new().thread_name(|i| format!("knn-{i}"));
        if let Some(t) = threads {
            pool = pool.num_threads(t.max(1));
        }
        let (tx, rx) = mpsc::channel();
        Ok(Estimates {
            eval,
            enabled,
            pool: pool.build()?,
            tx,
            rx,
            stored: HashMap::new(),
            ahead: HashMap::new(),
            ahead_skipped: HashMap::new(),
            seen: HashSet::new(),
            spare: Vec::new(),
            queued_points: 0,
            running: 0,
            skipped: HashMap::new(),
            rejected: Vec::new(),
            waiting: HashMap::new(),
            generation: 0,
            finals: BTreeMap::new(),
            order: VecDeque::new(),
            seconds: 0.0,
            span: None,
        })
    }

    /// Copy every cloud waiting on `clouds` out of shared memory (validated against
    /// the run and its `node_count`; refusals kept like the other messages' and told
    /// to `note`).
    pub fn drain(
        &mut self,
        clouds: &CloudSubscriber,
        run: &RunIdentity,
        node_count: u64,
        note: &mut dyn FnMut(String),
    ) {
        let versions = crate::versions::PlanVersions::new(node_count, 0);
        self.drain_versions(clouds, run, &versions, note)
    }

    /// [`Estimates::drain`] of a run with plan versions: a cloud of the version its
    /// node belongs to is kept, one of a version superseded at its node is not used,
    /// one of the next version is held until that version is taken up, any other is
    /// refused (as another version's).
    pub fn drain_versions(
        &mut self,
        clouds: &CloudSubscriber,
        run: &RunIdentity,
        versions: &crate::versions::PlanVersions,
        note: &mut dyn FnMut(String),
    ) {
        loop {
            let s = match clouds.receive() {
                Ok(Some(s)) => s,
                Ok(None) => return,
                Err(e) => {
                    note(format!(
                        "receive on klguard/{}/{}: {e:?}",
                        run.id,
                        leaf::CLOUD
                    ));
                    return;
                }
            };
            self.offer(s.user_header(), s.payload(), run, versions, note);
        }
    }

    /// One cloud as [`Estimates::drain_versions`] takes it.
    fn offer(
        &mut self,
        h: &CloudHeader,
        points: &[CloudPoint],
        run: &RunIdentity,
        versions: &crate::versions::PlanVersions,
        note: &mut dyn FnMut(String),
    ) {
        use crate::versions::NodeVersion;
        let node_count = versions.per_node().len() as u64;
        let (version, ahead) = match versions.classify(h.plan_version, h.k.min(node_count)) {
            NodeVersion::Superseded { .. } => return,
            NodeVersion::Belongs => (h.plan_version, false),
            NodeVersion::Ahead
                if h.plan_version == versions.current() + 1 && versions.may_replan() =>
            {
                (h.plan_version, true)
            }
            _ => (versions.current(), false),
        };
        let run = RunIdentity {
            plan_version: version,
            ..run.clone()
        };
        if let Err(e) = validate::check_cloud(h, points, &run, node_count) {
            note(format!("rejected: {e}"));
            self.rejected.push(Rejection {
                message: Message::Cloud,
                error: e,
            });
            return;
        }
        let (k, n, twin) = (h.k as usize, h.count as usize, h.twin == 1);
        if ahead {
            self.hold(k, h.producer_id, n, twin, points);
        } else {
            self.store(k, h.producer_id, n, twin, points);
        }
    }

    /// Node `k`'s cloud copied out, unless the queue has no room for it (then why).
    fn copy(
        &mut self,
        k: usize,
        producer: u64,
        n: usize,
        twin: bool,
        points: &[CloudPoint],
    ) -> Result<StoredCloud, String> {
        if self.queued_points + points.len() > MAX_QUEUED_POINTS {
            return Err(format!(
                "particle cloud at node {k}: not estimated, {} points already wait for \
                 the k-NN workers (at most {MAX_QUEUED_POINTS})",
                self.queued_points
            ));
        }
        let mut to_vec = |p: &[CloudPoint]| {
            let mut v = self.spare.pop().unwrap_or_default();
            v.clear();
            v.extend(p.iter().map(|q| Vec6::from(q.x)));
            v
        };
        let states = to_vec(&points[..n]);
        let twin = twin.then(|| to_vec(&points[n..]));
        self.queued_points += points.len();
        Ok(StoredCloud {
            producer,
            states,
            twin,
        })
    }

    /// Keep node `k`'s cloud (`n` states, then as many twin states when `twin`), unless
    /// the node is already evaluated or has one, or the queue is full.
    fn store(&mut self, k: usize, producer: u64, n: usize, twin: bool, points: &[CloudPoint]) {
        if self.seen.contains(&k) || self.stored.contains_key(&k) {
            return;
        }
        match self.copy(k, producer, n, twin, points) {
            Ok(c) => {
                self.stored.insert(k, c);
            }
            Err(why) => {
                self.skipped.insert(k, why);
            }
        }
    }

    /// Hold node `k`'s cloud of the next plan version until it is taken up (the first
    /// per node; as [`Estimates::store`] when the queue is full).
    fn hold(&mut self, k: usize, producer: u64, n: usize, twin: bool, points: &[CloudPoint]) {
        if self.ahead.contains_key(&k) || self.ahead_skipped.contains_key(&k) {
            return;
        }
        match self.copy(k, producer, n, twin, points) {
            Ok(c) => {
                self.ahead.insert(k, c);
            }
            Err(why) => {
                self.ahead_skipped.insert(k, why);
            }
        }
    }

    /// Node `v.k` was evaluated from `count` particles of `producer`: start its
    /// estimate on its cloud, or make it complete with the reason it has none.
    /// Returns the verdict as the assembler keeps it.
    pub fn start(&mut self, mut v: Verdict, producer: u64, count: u64) -> Verdict {
        let k = v.k;
        self.seen.insert(k);
        match self.stored.remove(&k) {
            Some(c) if c.producer == producer && self.enabled => {
                self.generation += 1;
                let generation = self.generation;
                self.waiting
                    .insert(k, (v.clone(), count, c.points(), generation));
                let (monitor, tx) = (Arc::clone(&self.eval), self.tx.clone());
                self.running += 1;
                self.pool.spawn(move || {
                    let t = Instant::now();
                    let cloud = NodeCloud {
                        states: &c.states,
                        twin: c.twin.as_deref(),
                    };
                    let ng = monitor.non_gaussian(k, &cloud);
                    let _ = tx.send((k, generation, ng, t, Instant::now(), c));
                });
            }
            other => {
                if let Some(c) = other {
                    self.queued_points -= c.points();
                }
                if self.enabled {
                    v.kld_nongaussian_error = Some(self.skipped.remove(&k).unwrap_or_else(|| {
                        format!(
                            "no particle cloud of node {k} from producer {producer} arrived \
                             before its statistics"
                        )
                    }));
                }
                self.finals.insert(k, v.clone());
            }
        }
        v
    }

    /// Node `k` was accepted by the assembler: its verdict is handed out in this order.
    /// Node k will have no cloud, for this reason (said in its verdict unless a
    /// cloud is estimated after all).
    pub fn no_cloud(&mut self, k: usize, why: impl FnOnce() -> String) {
        self.skipped.entry(k).or_insert_with(why);
    }

    pub fn accepted(&mut self, k: usize) {
        self.order.push_back(k);
    }

    /// Attach the finished estimates, and hand out the complete verdicts that are next
    /// in acceptance order. `block`: first wait until every estimate has finished.
    pub fn poll(&mut self, block: bool) -> Vec<Verdict> {
        self.poll_with(if block { Wait::All } else { Wait::No })
    }

    /// [`Estimates::poll`] that first waits up to `timeout` for the next estimate to
    /// finish (not at all when none is running).
    pub fn poll_within(&mut self, timeout: Duration) -> Vec<Verdict> {
        self.poll_with(Wait::First(timeout))
    }

    fn poll_with(&mut self, mut wait: Wait) -> Vec<Verdict> {
        loop {
            let got = match wait {
                _ if self.running == 0 => self.rx.try_recv().ok(),
                Wait::No => self.rx.try_recv().ok(),
                Wait::All => self.rx.recv().ok(),
                Wait::First(timeout) => {
                    // One estimate waited for; the rest only if already there.
                    wait = Wait::No;
                    self.rx.recv_timeout(timeout).ok()
                }
            };
            let Some((k, generation, ng, start, end, cloud)) = got else {
                break;
            };
            self.running -= 1;
            self.recycle(cloud);
            let (first, last) = self.span.get_or_insert((start, end));
            *first = (*first).min(start);
            *last = (*last).max(end);
            self.seconds = last.duration_since(*first).as_secs_f64();
            if self.waiting.get(&k).is_none_or(|w| w.3 != generation) {
                // The estimate of a node reopened since it started.
                continue;
            }
            if let Some((mut v, count, points, _)) = self.waiting.remove(&k) {
                self.queued_points -= points;
                if let Err(e) = self.eval.attach_non_gaussian(&mut v, count, ng) {
                    v.kld_nongaussian_error = Some(e.to_string());
                }
                self.finals.insert(k, v);
            }
        }
        let mut ready = Vec::new();
        while let Some(v) = self.order.front().and_then(|k| self.finals.get(k)) {
            ready.push(v.clone());
            self.order.pop_front();
        }
        ready
    }

    /// Keep an estimated cloud's buffers for the next copies (a few at most).
    fn recycle(&mut self, cloud: StoredCloud) {
        for v in std::iter::once(cloud.states).chain(cloud.twin) {
            if self.spare.len() < SPARE_BUFFERS {
                self.spare.push(v);
            }
        }
    }

    /// `v` as the report gives it: complete, or saying its estimate had not finished.
    pub fn complete(&self, v: &Verdict) -> Verdict {
        self.finals.get(&v.k).cloned().unwrap_or_else(|| {
            let mut v = v.clone();
            v.kld_nongaussian_error =
                Some(format!("node {}: the k-NN estimate had not finished", v.k));
            v
        })
    }

    /// A re-plan reopened the nodes `reopened`; `eval` is its monitor. What was held
    /// or pending for them is dropped (results not handed out yet are never handed
    /// out: a newer version owns their nodes), and the clouds held for the re-plan
    /// are taken (those of its nodes) or refused (the others).
    pub fn reopen(&mut self, reopened: std::ops::Range<usize>, eval: Arc<Monitor>) {
        for k in reopened.clone() {
            self.seen.remove(&k);
            self.skipped.remove(&k);
            self.finals.remove(&k);
            if let Some(c) = self.stored.remove(&k) {
                self.queued_points -= c.points();
            }
            if let Some(w) = self.waiting.remove(&k) {
                self.queued_points -= w.2;
            }
        }
        self.order.retain(|k| !reopened.contains(k));
        self.eval = eval;
        // The clouds held for this version: kept for its nodes, refused before them.
        for (k, c) in std::mem::take(&mut self.ahead) {
            if reopened.contains(&k) {
                self.stored.insert(k, c);
                continue;
            }
            self.queued_points -= c.points();
            self.rejected.push(Rejection {
                message: Message::Cloud,
                error: crate::ContractError::new(
                    Some(k as u64),
                    "k",
                    format!(
                        "node {k} precedes the first node {} of the plan version its cloud \
                         was sent under",
                        reopened.start
                    ),
                ),
            });
        }
        for (k, why) in std::mem::take(&mut self.ahead_skipped) {
            if reopened.contains(&k) {
                self.skipped.insert(k, why);
            }
        }
    }

    /// Whether every accepted node's verdict has been handed out.
    pub fn settled(&self) -> bool {
        self.order.is_empty()
    }

    /// The clouds refused.
    pub fn rejected(&self) -> &[Rejection] {
        &self.rejected
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use klguard::montecarlo::NodeStats;
    use klguard::scenario::{PaperCase, Scenario};
    use klguard::steering::Plan;

    fn setup() -> (Arc<Monitor>, Plan) {
        let mut s = Scenario::paper(PaperCase::Sigma5e6);
        s.set_nodes(40);
        s.monitor.knn_points = 256;
        let plan = klguard::steering::planner::plan(&s).unwrap();
        let eval = Monitor::new(&plan, &s, &plan.chaser_positions()).unwrap();
        (Arc::new(eval), plan)
    }

    /// Node k's verdict on statistics equal to the plan's, from 1000 particles.
    fn verdict(eval: &Monitor, plan: &Plan, k: usize) -> Verdict {
        let n = &plan.nodes[k];
        let stats = NodeStats {
            k,
            count: 1000,
            mean: n.mean,
            cov: n.cov,
            violations_ball: 0,
            violations_halfspace: 0,
        };
        eval.evaluate(&stats, None).unwrap()
    }

    /// 256 states about node k's mean, spread by its covariance's diagonal (a
    /// deterministic sequence: the estimate's value is not what is tested here).
    fn cloud(plan: &Plan, k: usize) -> Vec<CloudPoint> {
        let n = &plan.nodes[k];
        (0..256)
            .map(|i| CloudPoint {
                x: std::array::from_fn(|j| {
                    let u = ((i * 7 + j * 13) as f64 * 0.618_033_988_75).fract() - 0.5;
                    n.mean[j] + 3.0 * u * n.cov[(j, j)].sqrt()
                }),
            })
            .collect()
    }

    /// Verdicts are handed out in acceptance order once complete; a node without a
    /// cloud from its own producer, or whose cloud did not fit in the queue, says why;
    /// queued points are released whatever happens to the cloud.
    #[test]
    fn verdicts_complete_in_acceptance_order_and_say_why_an_estimate_is_missing() {
        let (eval, plan) = setup();
        let mut e = Estimates::new(Arc::clone(&eval), true, Some(1)).unwrap();
        let began = Instant::now();
        let c1 = cloud(&plan, 1);
        e.store(1, 7, 256, false, &c1);
        e.store(2, 8, 256, false, &cloud(&plan, 2));
        assert_eq!(e.queued_points, 512);
        // A second cloud of a node already holding one is not kept.
        e.store(1, 7, 256, false, &c1);
        assert_eq!(e.queued_points, 512);

        let v1 = e.start(verdict(&eval, &plan, 1), 7, 1000);
        assert_eq!(v1.kld_nongaussian_error, None);
        e.accepted(1);
        let v0 = e.start(verdict(&eval, &plan, 0), 7, 1000);
        let why = v0.kld_nongaussian_error.clone().unwrap();
        assert_eq!(
            why,
            "no particle cloud of node 0 from producer 7 arrived before its statistics"
        );
        e.accepted(0);
        // Not yet attached: the report would say so.
        let pending = e.complete(&v1).kld_nongaussian_error.unwrap();
        assert_eq!(pending, "node 1: the k-NN estimate had not finished");
        assert_eq!(e.complete(&v0), v0);

        // Node 2's cloud came from another producer than its statistics.
        let v2 = e.start(verdict(&eval, &plan, 2), 7, 1000);
        assert!(v2
            .kld_nongaussian_error
            .unwrap()
            .contains("from producer 7"));
        e.accepted(2);

        // Points of other nodes fill the queue to 10 short of its most.
        let filler = MAX_QUEUED_POINTS - 10 - e.queued_points;
        e.queued_points += filler;
        e.store(3, 7, 256, false, &cloud(&plan, 3));
        let v3 = e.start(verdict(&eval, &plan, 3), 7, 1000);
        let full = v3.kld_nongaussian_error.unwrap();
        assert!(
            full.contains("not estimated") && full.contains("at most"),
            "{full}"
        );
        e.queued_points -= filler;

        let out: Vec<usize> = e.poll(true).iter().map(|v| v.k).collect();
        assert_eq!(out, [1, 0, 2]);
        assert_eq!(e.queued_points, 0);
        // One estimate ran: its span is within the test's own wall time.
        assert!(
            e.seconds > 0.0 && e.seconds <= began.elapsed().as_secs_f64(),
            "{} s",
            e.seconds
        );
        // Node 1 now carries the estimate's outcome: a value or the reason for none.
        let done = e.complete(&v1);
        assert!(
            done.kld_nongaussian.is_some() != done.kld_nongaussian_error.is_some(),
            "{done:?}"
        );
        // Later clouds of evaluated nodes are not kept.
        e.store(1, 7, 256, false, &c1);
        assert_eq!(e.queued_points, 0);
        assert!(e.poll(true).is_empty());
    }

    /// The collect loop's wait: one running estimate is waited for and its verdict
    /// handed out; with none running the call returns at once, whatever its timeout.
    #[test]
    fn poll_within_waits_for_a_running_estimate_and_not_for_none() {
        let (eval, plan) = setup();
        let mut e = Estimates::new(Arc::clone(&eval), true, Some(1)).unwrap();
        e.store(1, 7, 256, false, &cloud(&plan, 1));
        let v1 = e.start(verdict(&eval, &plan, 1), 7, 1000);
        assert_eq!(v1.kld_nongaussian_error, None);
        e.accepted(1);
        assert!(!e.settled());
        let out = e.poll_within(Duration::from_secs(600));
        assert_eq!(out.iter().map(|v| v.k).collect::<Vec<_>>(), [1]);
        assert!(
            out[0].kld_nongaussian.is_some() != out[0].kld_nongaussian_error.is_some(),
            "{:?}",
            out[0]
        );
        assert!(e.settled());
        // Nothing running: no wait (a hang would take the whole timeout).
        let t = Instant::now();
        assert!(e.poll_within(Duration::from_secs(600)).is_empty());
        assert!(t.elapsed() < Duration::from_secs(60));
    }

    /// A cloud of the next plan version that comes before its plan is held, not
    /// refused: once the version is taken up, the held clouds of its nodes are
    /// estimated with its statistics as if they had come after it; one before its
    /// first node is refused then (field `k`); one of a version further ahead, or of
    /// the next one when the run may not re-plan, is refused at once (field
    /// `plan_version`). Held clouds count against the queue's bound.
    #[test]
    fn clouds_of_the_next_plan_version_are_held_until_it_is_taken_up() {
        use crate::versions::PlanVersions;
        let (eval, plan) = setup();
        let run = crate::validate::tests::run();
        let header = |version: u64, k: usize| {
            let mut h = CloudHeader::zeroed();
            (h.run_id, h.run_token) = (run.id.to_bytes(), run.token.get());
            (h.plan_version, h.producer_id, h.k, h.count) = (version, 7, k as u64, 256);
            h
        };
        let mut notes = Vec::new();
        let mut note = |s: String| notes.push(s);
        let mut versions = PlanVersions::new(40, 2);
        let mut e = Estimates::new(Arc::clone(&eval), true, Some(1)).unwrap();
        for k in [5, 30, 31] {
            e.offer(&header(1, k), &cloud(&plan, k), &run, &versions, &mut note);
        }
        // A repeat of a held node is not kept twice.
        e.offer(
            &header(1, 30),
            &cloud(&plan, 30),
            &run,
            &versions,
            &mut note,
        );
        e.offer(
            &header(2, 32),
            &cloud(&plan, 32),
            &run,
            &versions,
            &mut note,
        );
        assert_eq!(e.ahead.len(), 3);
        assert_eq!(e.queued_points, 3 * 256);
        assert_eq!(e.rejected().len(), 1);
        assert_eq!(e.rejected()[0].error.field, "plan_version");
        assert_eq!(e.rejected()[0].error.k, Some(32));
        // The run may not re-plan: the next version's cloud is refused.
        let mut none = Estimates::new(Arc::clone(&eval), true, Some(1)).unwrap();
        let once = PlanVersions::new(40, 0);
        none.offer(&header(1, 30), &cloud(&plan, 30), &run, &once, &mut note);
        assert_eq!(none.rejected().len(), 1);
        assert!(none.ahead.is_empty());

        // Version 1 from node 20: nodes 30 and 31 keep their clouds, node 5 is refused.
        assert_eq!(versions.admit(1, 20), Ok(20..40));
        e.reopen(20..40, Arc::clone(&eval));
        assert!(e.ahead.is_empty());
        assert_eq!(e.queued_points, 2 * 256);
        let refused = &e.rejected()[1].error;
        assert_eq!((refused.k, refused.field.as_str()), (Some(5), "k"));
        let v30 = e.start(verdict(&eval, &plan, 30), 7, 1000);
        assert_eq!(
            v30.kld_nongaussian_error, None,
            "the held cloud is estimated"
        );
        e.accepted(30);
        let done = e.poll(true);
        assert_eq!(done.len(), 1);
        // The same cloud stored after the plan gives the same estimate.
        let mut after = Estimates::new(Arc::clone(&eval), true, Some(1)).unwrap();
        after.offer(
            &header(1, 30),
            &cloud(&plan, 30),
            &run,
            &versions,
            &mut note,
        );
        after.start(verdict(&eval, &plan, 30), 7, 1000);
        after.accepted(30);
        let want = after.poll(true);
        assert_eq!(format!("{:?}", done[0]), format!("{:?}", want[0]));
        assert!(done[0].kld_nongaussian.is_some() || done[0].kld_nongaussian_error.is_some());

        // Held clouds beyond the queue's bound: the node says why after the take-up.
        let mut full = Estimates::new(Arc::clone(&eval), true, Some(1)).unwrap();
        let mut v = PlanVersions::new(40, 2);
        full.queued_points = MAX_QUEUED_POINTS - 10;
        full.offer(&header(1, 30), &cloud(&plan, 30), &run, &v, &mut note);
        assert!(full.ahead.is_empty());
        full.queued_points = 0;
        v.admit(1, 20).unwrap();
        full.reopen(20..40, Arc::clone(&eval));
        let why = full
            .start(verdict(&eval, &plan, 30), 7, 1000)
            .kld_nongaussian_error
            .unwrap();
        assert!(why.contains("not estimated"), "{why}");
        assert!(
            notes.iter().all(|n| n.starts_with("rejected:")),
            "{notes:?}"
        );
    }
}
