//! The online re-plan loop (ipc/README.md section 13), its rules written once for the
//! three processes (feature `convert`):
//!
//! - [`Watch`]: which verdict asks for a re-plan. The first verdict of the plan
//!   version in use, at a node after that version's first node, on which the
//!   scenario's trigger fires (`klguard::steering::replan::Trigger`: the robust
//!   keep-out bound, or the truth estimate, past its margin), while the run may still
//!   re-plan (`[replan] max_replans`). Guidance re-plans from that node; the monitor
//!   runs the same rule on the verdicts it publishes, so it knows a re-plan is coming
//!   and does not end the run before it arrives.
//! - [`Replanner`]: guidance's side. It reads the verdicts and the statistics they
//!   were made from; on a trigger at node k it plans nodes k..N-1 again from the
//!   measured mean and covariance and the measured non-Gaussian part
//!   (`klguard::steering::replan::replan`) and returns the new version's messages.
//! - [`PlanFollower`]: the producer's side of the plan service after the first plan:
//!   every new version, validated and taken up ([`PlanVersions::take_up`]).

use std::collections::BTreeMap;

use klguard::montecarlo::NodeStats;
use klguard::scenario::Scenario;
use klguard::steering::replan::{replan, Measured, Reason, Replanned, Trigger};
use klguard::steering::sdp::SdpOptions;
use klguard::steering::{Plan, Reference};
use klguard::verdict::Verdict;

use crate::convert::{self, Suggestions};
use crate::error::{ContractError, IpcError};
use crate::exit::{ExitStatus, Failure};
use crate::messages::{PlanHeader, PlanNode};
use crate::runid::RunIdentity;
use crate::services::{leaf, Endpoint, PlanSubscriber, StatsSubscriber, VerdictSubscriber};
use crate::validate;
use crate::versions::PlanVersions;

/// Which verdict asks for a re-plan (module docs).
#[derive(Debug, Clone)]
pub struct Watch {
    trigger: Trigger,
    node_count: usize,
    version: u64,
    first: u64,
    fired: bool,
}

impl Watch {
    /// The scenario's rule for a run of `node_count` nodes; None without an enabled
    /// `[replan]` section.
    pub fn from_scenario(s: &Scenario, node_count: usize) -> Option<Self> {
        Some(Watch {
            trigger: Trigger::from_scenario(s)?,
            node_count,
            version: 0,
            first: 0,
            fired: false,
        })
    }

    /// Re-plans the run may make.
    pub fn max_replans(&self) -> u64 {
        self.trigger.max_replans as u64
    }

    /// The verdict `v` of plan version `version`: the reason to re-plan from its node,
    /// at most once per version.
    pub fn offer(&mut self, version: u64, v: &Verdict) -> Option<Reason> {
        if self.fired
            || version != self.version
            || self.version >= self.max_replans()
            || (v.k as u64) <= self.first
        {
            return None;
        }
        let why = self.trigger.check(v, self.node_count)?;
        self.fired = true;
        Some(why)
    }

    /// Plan version `version`, from node `first`, is in use.
    pub fn taken_up(&mut self, version: u64, first: u64) {
        (self.version, self.first, self.fired) = (version, first, false);
    }
}

/// A re-plan ready to publish.
#[derive(Debug, Clone)]
pub struct Replan {
    pub header: PlanHeader,
    pub nodes: Vec<PlanNode>,
    pub reason: Reason,
    pub replanned: Replanned,
    /// The re-plan's wall time, s.
    pub seconds: f64,
}

/// Guidance's side of the loop (module docs).
pub struct Replanner {
    scenario: Scenario,
    reference: Reference,
    run: RunIdentity,
    sugg: Suggestions,
    watch: Watch,
    verdicts: VerdictSubscriber,
    stats: StatsSubscriber,
    /// Valid statistics by (plan version, node).
    measured: BTreeMap<(u64, u64), NodeStats>,
    versions: PlanVersions,
}

impl Replanner {
    /// For the run `run` (its first plan's identity) planned from `scenario` about
    /// `reference`; None without an enabled `[replan]` section. Subscribes to the
    /// verdicts and statistics at once (their histories hold the whole run).
    pub fn new(
        ep: &Endpoint,
        scenario: &Scenario,
        reference: &Reference,
        run: &RunIdentity,
        sugg: Suggestions,
    ) -> Result<Option<Self>, IpcError> {
        let n = reference.times.len();
        let Some(watch) = Watch::from_scenario(scenario, n) else {
            return Ok(None);
        };
        Ok(Some(Replanner {
            scenario: scenario.clone(),
            reference: reference.clone(),
            run: run.clone(),
            sugg,
            versions: PlanVersions::new(n as u64, watch.max_replans()),
            watch,
            verdicts: ep.verdict_subscriber()?,
            stats: ep.stats_subscriber()?,
            measured: BTreeMap::new(),
        }))
    }

    /// Read what arrived; on a trigger, the re-plan (at most one per call). Refused
    /// messages go to `on_refused`. A re-plan that cannot be made is an error naming
    /// the node and why.
    pub fn poll(
        &mut self,
        ep: &Endpoint,
        mut on_refused: impl FnMut(&ContractError),
    ) -> Result<Option<Replan>, Failure> {
        let n = self.reference.times.len() as u64;
        while let Some(s) = self.stats.receive().map_err(|cause| IpcError::Receive {
            service: ep.service(leaf::STATS),
            cause,
        })? {
            let m = *s.payload();
            drop(s);
            let run = RunIdentity {
                plan_version: m.plan_version,
                ..self.run.clone()
            };
            let known = m.plan_version <= self.versions.current();
            match validate::check_stats(&m, &run, n) {
                Ok(()) if known => {
                    self.measured
                        .insert((m.plan_version, m.k), convert::stats_from_message(&m));
                }
                Ok(()) => {}
                Err(e) => on_refused(&e),
            }
        }
        while let Some(s) = self.verdicts.receive().map_err(|cause| IpcError::Receive {
            service: ep.service(leaf::VERDICT),
            cause,
        })? {
            let m = *s.payload();
            drop(s);
            let run = RunIdentity {
                plan_version: m.plan_version,
                ..self.run.clone()
            };
            if let Err(e) = validate::check_identity(Some(m.k), &run, &m.run_id, m.run_token, None)
            {
                on_refused(&e);
                continue;
            }
            let v = convert::verdict_from_message(&m);
            if let Some(reason) = self.watch.offer(m.plan_version, &v) {
                return self.replan(m.plan_version, reason, &v).map(Some);
            }
        }
        Ok(None)
    }

    fn replan(&mut self, version: u64, reason: Reason, v: &Verdict) -> Result<Replan, Failure> {
        let fail = |why: String| Failure::new(ExitStatus::Failure, why);
        let t0 = std::time::Instant::now();
        let k = reason.node();
        let stats = self.measured.get(&(version, k as u64)).ok_or_else(|| {
            fail(format!(
                "re-plan from node {k} ({reason}): no statistics of node {k} under plan version \
                 {version} arrived (a sharded run re-plans only from the single producer's \
                 statistics)"
            ))
        })?;
        let m = Measured {
            k,
            mean: stats.mean,
            cov: stats.cov,
            nongaussian: v.kld_nongaussian.map(|j| j.max(0.0)),
        };
        let replanned = replan(&self.scenario, &self.reference, &m, &SdpOptions::default())
            .map_err(|e| fail(format!("re-plan from node {k} ({reason}) failed: {e}")))?;
        let id = RunIdentity {
            plan_version: version + 1,
            ..self.run.clone()
        };
        let chaser: Vec<[f64; 6]> = replanned.plan.chaser.iter().map(|&c| c.into()).collect();
        let seconds = t0.elapsed().as_secs_f64();
        let (header, nodes) = convert::replan_to_messages(
            &id,
            &self.scenario,
            &replanned.plan,
            replanned.r0,
            self.reference.times.len() as u64,
            &chaser,
            self.sugg,
            seconds,
        )
        .map_err(|e| fail(format!("re-plan from node {k}: {e}")))?;
        // Never publish what a consumer would refuse: check it as one does.
        let mut check = self.versions.clone();
        check.take_up(&header, &nodes, &self.run).map_err(|e| {
            fail(format!(
                "the re-plan from node {k} breaks the IPC contract: {e}"
            ))
        })?;
        self.versions = check;
        self.watch.taken_up(version + 1, k as u64);
        Ok(Replan {
            header,
            nodes,
            reason,
            replanned,
            seconds,
        })
    }
}

/// A producer's side of the plan service after the first plan (module docs).
pub struct PlanFollower {
    sub: PlanSubscriber,
    run: RunIdentity,
    versions: PlanVersions,
}

/// A plan version taken up: its identity, its plan (nodes f..N-1) and the chaser
/// states at them, its first node and relative entropy there.
#[derive(Debug, Clone)]
pub struct Followed {
    pub identity: RunIdentity,
    pub plan: Plan,
    pub chaser: Vec<[f64; 6]>,
    pub first: usize,
    pub r0: f64,
}

impl PlanFollower {
    /// Follow the plan service `sub` of the run `run` (its first plan's identity) of
    /// `node_count` nodes.
    pub fn new(sub: PlanSubscriber, run: &RunIdentity, node_count: u64) -> Self {
        PlanFollower {
            sub,
            run: run.clone(),
            versions: PlanVersions::new(node_count, crate::versions::MAX_REPLANS),
        }
    }

    /// The versions taken up so far.
    pub fn versions(&self) -> &PlanVersions {
        &self.versions
    }

    /// The new versions on the service, oldest first (a late joiner finds the whole
    /// chain there: the plan service keeps every version); a sample of a version
    /// already taken up is a repeat and ignored, a refused one goes to `on_refused`.
    pub fn poll(
        &mut self,
        ep: &Endpoint,
        mut on_refused: impl FnMut(&ContractError),
    ) -> Result<Vec<Followed>, IpcError> {
        let mut new = Vec::new();
        while let Some(s) = self.sub.receive().map_err(|cause| IpcError::Receive {
            service: ep.service(leaf::PLAN),
            cause,
        })? {
            let h = *s.user_header();
            let nodes = s.payload().to_vec();
            drop(s);
            if h.plan_version <= self.versions.current() {
                continue;
            }
            match self.versions.take_up(&h, &nodes, &self.run) {
                Ok((identity, reopened)) => {
                    let (plan, chaser) = convert::plan_from_messages(&h, &nodes);
                    new.push(Followed {
                        identity,
                        plan,
                        chaser,
                        first: reopened.start as usize,
                        r0: h.r0,
                    });
                }
                Err(e) => on_refused(&e),
            }
        }
        Ok(new)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use klguard::scenario::PaperCase;

    fn scenario(extra: &str) -> Scenario {
        let text = format!(
            "{}\n[replan]\n{extra}\n",
            include_str!("../../scenarios/paper-sigma5e-6.toml")
        );
        let mut s = Scenario::from_toml(&text, "replan").unwrap();
        s.set_nodes(20);
        s
    }

    /// A verdict of the plan at node k, its half-space bound at the design gamma set.
    fn verdict(s: &Scenario, k: usize, bound: f64) -> Verdict {
        let plan = klguard::steering::planner::plan(s).unwrap();
        let m = klguard::verdict::Monitor::new(&plan, s, &plan.chaser_positions()).unwrap();
        let nd = &plan.nodes[k];
        let stats = NodeStats {
            k,
            count: 4000,
            mean: nd.mean,
            cov: nd.cov,
            violations_ball: 0,
            violations_halfspace: 0,
        };
        let mut v = m.evaluate(&stats, None).unwrap();
        let g = s.risk.gammas.iter().position(|&g| g == 10.0).unwrap();
        v.risk_bound_halfspace[g] = bound;
        v
    }

    #[test]
    fn the_watch_fires_once_per_version_after_its_first_node_up_to_the_limit() {
        let s = scenario("max_replans = 2");
        let tol = s.risk.tolerance;
        let mut w = Watch::from_scenario(&s, 20).unwrap();
        assert_eq!(w.max_replans(), 2);
        assert!(w.offer(0, &verdict(&s, 4, 0.5 * tol)).is_none());
        let why = w
            .offer(0, &verdict(&s, 5, 2.0 * tol))
            .expect("past the margin");
        assert_eq!(why.node(), 5);
        // Not again for version 0, nor for a version not in use.
        assert!(w.offer(0, &verdict(&s, 6, 2.0 * tol)).is_none());
        assert!(w.offer(1, &verdict(&s, 6, 2.0 * tol)).is_none());
        w.taken_up(1, 5);
        // Version 1 from node 5: not at its own first node, after it yes.
        assert!(w.offer(1, &verdict(&s, 5, 2.0 * tol)).is_none());
        assert!(
            w.offer(0, &verdict(&s, 7, 2.0 * tol)).is_none(),
            "superseded"
        );
        assert_eq!(w.offer(1, &verdict(&s, 7, 2.0 * tol)).unwrap().node(), 7);
        w.taken_up(2, 7);
        // The limit: two re-plans made.
        assert!(w.offer(2, &verdict(&s, 9, 2.0 * tol)).is_none());
        // Off without the section.
        let plain = Scenario::paper(PaperCase::Sigma5e6);
        assert!(Watch::from_scenario(&plain, 150).is_none());
    }

    /// What travels is what the trigger needs: a verdict through the wire and back
    /// decides the same.
    #[test]
    fn a_verdict_survives_the_wire_for_the_trigger() {
        let s = scenario("kld_margin = 1.0");
        let mut v = verdict(&s, 8, 3.0 * s.risk.tolerance);
        v.kld_truth_estimate = Some(1e-3);
        v.kld_nongaussian = Some(2e-4);
        let run = crate::validate::tests::run();
        let back = convert::verdict_from_message(&convert::verdict_to_message(&run, &v));
        assert_eq!(back.k, v.k);
        assert_eq!(back.risk_bound_halfspace, v.risk_bound_halfspace);
        assert_eq!(back.risk_bound_ball, v.risk_bound_ball);
        assert_eq!(back.kld_bound, v.kld_bound);
        assert_eq!(back.kld_truth_estimate, v.kld_truth_estimate);
        assert_eq!(back.kld_nongaussian, v.kld_nongaussian);
        assert_eq!(back.lambda_star_ball, v.lambda_star_ball);
        assert_eq!(back.flags, v.flags);
        let tr = Trigger::from_scenario(&s).unwrap();
        assert_eq!(tr.check(&back, 20), tr.check(&v, 20));
        v.kld_truth_estimate = None;
        let back = convert::verdict_from_message(&convert::verdict_to_message(&run, &v));
        assert_eq!(back.kld_truth_estimate, None);
    }
}
