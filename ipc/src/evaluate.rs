//! The monitor's side of a stream (feature `convert`): each node's statistics
//! evaluated through the library (`klguard::verdict::Monitor`), a sharded node's
//! exact partial sums merged first ([`crate::convert::merged_stats`]), its particle
//! cloud handed to the k-NN estimates ([`crate::estimates`]), and each verdict, once
//! its estimate is attached, published on `klguard/<run-id>/verdict` and shown, in
//! the order the nodes were accepted; and the run's report of what was assembled
//! (report.json, nodes.csv, figdata.json and the figures: `klguard::report`).
//!
//! With the online re-plan loop (ipc/README.md section 13) it runs guidance's rule
//! on each verdict to know when a re-plan is due ([`crate::replan::Watch`]), and
//! takes up each plan version that comes: its nodes are evaluated from then on by
//! the monitor of that version's tail (`klguard::verdict::Monitor::tail`).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use klguard::linalg::Vec3;
use klguard::report::{assemble, Report};
use klguard::scenario::Scenario;
use klguard::steering::Plan;
use klguard::verdict::{Monitor, Verdict};

use crate::assemble::Assembler;
use crate::collect::Sink;
use crate::estimates::Estimates;
use crate::exit::{ExitStatus, Failure};
use crate::messages::{NodeStats, PlanHeader, PlanNode, ShardSums};
use crate::replan::Watch;
use crate::services::{CloudSubscriber, Event, Events, VerdictPublisher};
use crate::versions::PlanVersions;
use crate::{convert, ContractError, RunIdentity};

/// Why the evaluator cannot start.
#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    #[error(transparent)]
    Library(#[from] klguard::error::Error),
    #[error(transparent)]
    Workers(#[from] rayon::ThreadPoolBuildError),
}

/// Where the evaluator's results are shown (the monitor's table and log).
pub trait Show {
    /// A complete verdict, in acceptance order.
    fn verdict(&mut self, v: &Verdict);
    /// A line for the log.
    fn note(&mut self, what: &str);
}

/// The run a monitor evaluates.
pub struct Run<'a> {
    pub scenario: &'a Scenario,
    pub plan: &'a Plan,
    /// The chaser's position at each node.
    pub chaser: &'a [Vec3],
    pub identity: &'a RunIdentity,
    /// The output directory (report.json and the rest).
    pub out: &'a Path,
    /// The planning time the plan reports.
    pub plan_seconds: f64,
    /// When the monitor started (its wall time in the report).
    pub started: Instant,
    /// The truth's threads per process, when the launcher said (report.json's
    /// `settings.threads`; null with the reason otherwise).
    pub truth_threads: Option<u64>,
    /// When to expect a re-plan (`Watch::from_scenario`); None: the run keeps its
    /// first plan (no `[replan]`, or a sharded run).
    pub watch: Option<Watch>,
}

/// The ports the evaluator takes clouds from and publishes verdicts on.
pub struct Ports<'a> {
    pub clouds: &'a CloudSubscriber,
    pub verdicts: &'a VerdictPublisher,
    pub events: &'a Events,
}

/// The settings run `id`'s Monte Carlo used as the monitor knows them: the particles
/// of the statistics that arrived, the seed and substeps of the plan (a truth takes
/// them unless its own command line says otherwise, which the contract does not carry),
/// the truth's threads when told.
pub fn settings(
    asm: &Assembler<Verdict>,
    id: &RunIdentity,
    threads: Option<u64>,
) -> klguard::report::RunSettings {
    let h = asm.header();
    klguard::report::RunSettings::new(
        id.token.to_string(),
        asm.particles(),
        h.seed,
        h.substeps,
        threads,
    )
}

/// Evaluates a stream's nodes, publishes their verdicts, writes the report.
pub struct Evaluator<'a, S: Show> {
    /// The monitor of the newest plan version, and of every version by number.
    eval: Arc<Monitor>,
    evals: Vec<Arc<Monitor>>,
    versions: PlanVersions,
    /// The re-plans taken up, in version order (nodes f..N-1 of each): with the
    /// first plan, the plan flown that figdata.json carries.
    tails: Vec<Plan>,
    /// Each re-plan's summary for report.json, in version order.
    replans: Vec<klguard::report::VersionSummary>,
    /// The first node of a re-plan now expected, and the reasons of the re-plans
    /// so far.
    due: Option<u64>,
    reasons: Vec<klguard::steering::replan::Reason>,
    knn: Estimates,
    /// Seconds spent waiting for the last estimates after the stream ended.
    knn_wait_seconds: f64,
    evaluate_seconds: f64,
    run: Run<'a>,
    ports: Ports<'a>,
    show: S,
}

impl<'a, S: Show> Evaluator<'a, S> {
    /// The evaluator of `run`, its k-NN estimates on `knn_threads` workers (all cores
    /// when None; none made when the scenario's `[monitor] knn_points` is 0).
    pub fn new(
        run: Run<'a>,
        ports: Ports<'a>,
        knn_threads: Option<usize>,
        show: S,
    ) -> Result<Self, EvaluateError> {
        let eval = Arc::new(Monitor::new(run.plan, run.scenario, run.chaser)?);
        let knn_on = run.scenario.monitor.knn_points > 0;
        let limit = run.watch.as_ref().map_or(0, Watch::max_replans);
        Ok(Evaluator {
            knn: Estimates::new(Arc::clone(&eval), knn_on, knn_threads)?,
            evals: vec![Arc::clone(&eval)],
            versions: PlanVersions::new(run.plan.nodes.len() as u64, limit),
            tails: Vec::new(),
            replans: Vec::new(),
            due: None,
            reasons: Vec::new(),
            eval,
            knn_wait_seconds: 0.0,
            evaluate_seconds: 0.0,
            run,
            ports,
            show,
        })
    }

    /// How many re-plans the run may take up (0: none).
    pub fn max_replans(&self) -> u64 {
        self.run.watch.as_ref().map_or(0, Watch::max_replans)
    }

    /// After the stream: the estimates still running waited for (all of them, or
    /// with `stopped` only those done), their verdicts published, and the report of
    /// `asm` written (its figures too unless `stopped`: `klguard report DIR` draws
    /// them from the files).
    pub fn finish(
        &mut self,
        asm: &Assembler<Verdict>,
        complete: bool,
        stopped: bool,
    ) -> klguard::error::Result<Report> {
        let t = Instant::now();
        self.drain_clouds();
        for v in self.knn.poll(!stopped) {
            self.publish(&v);
        }
        self.knn_wait_seconds = t.elapsed().as_secs_f64();
        if asm.superseded() > 0 {
            let what = format!(
                "{} repeated node(s) from a restarted producer ignored",
                asm.superseded()
            );
            self.show.note(&what);
        }
        for r in &self.reasons {
            self.show.note(&format!("re-planned: {r}"));
        }
        self.write(asm, complete, !stopped)
    }

    fn write(
        &self,
        asm: &Assembler<Verdict>,
        complete: bool,
        figures: bool,
    ) -> klguard::error::Result<Report> {
        let wall = self.run.started.elapsed().as_secs_f64();
        let mut stage_seconds = BTreeMap::from([
            ("plan".to_string(), self.run.plan_seconds),
            ("monitor_evaluate".to_string(), self.evaluate_seconds),
            ("monitor_knn".to_string(), self.knn.seconds),
            ("monitor_knn_wait".to_string(), self.knn_wait_seconds),
            ("monitor_wall".to_string(), wall),
        ]);
        if let Some(e) = asm.first_end() {
            stage_seconds.insert("montecarlo".to_string(), e.elapsed_seconds);
        }
        let collected = assemble::Collected {
            run_id: self.run.identity.id.to_string(),
            run_token: self.run.identity.token.to_string(),
            settings: Some(settings(asm, self.run.identity, self.run.truth_threads)),
            nodes_expected: asm.node_count(),
            verdicts: asm.results().map(|v| self.knn.complete(v)).collect(),
            missing_nodes: asm.missing(),
            rejected: asm
                .rejected()
                .iter()
                .chain(self.knn.rejected())
                .map(convert::rejection)
                .collect(),
            missing_shards: asm
                .shard_gaps()
                .into_iter()
                .map(|g| klguard::report::MissingShard {
                    shard: g.shard,
                    particles: g.particles.map(|(a, b)| [a, b]),
                    state: g.state.to_string(),
                    missing_nodes: g.missing,
                })
                .collect(),
            lost_to_backpressure: asm.lost_to_backpressure(),
            stage_seconds,
            complete,
        };
        let mut report = assemble::assemble(self.run.scenario, self.run.plan, collected);
        if !self.replans.is_empty() {
            let first = klguard::report::VersionSummary {
                version: 0,
                first: 0,
                replan: None,
                r0: asm.header().r0,
                sdp: self.run.plan.sdp.clone(),
            };
            report.plan.versions = std::iter::once(first)
                .chain(self.replans.iter().cloned())
                .collect();
        }
        let snaps = asm.snapshots().into_iter().map(|(k, p)| (k as usize, p));
        let chaser: Vec<[f64; 3]> = self.run.chaser.iter().map(|c| [c[0], c[1], c[2]]).collect();
        let (flown, versions) = klguard::report::figdata::flown(self.run.plan, &self.tails)?;
        let mut data = assemble::figure_data(&flown, &chaser, snaps);
        (data.run_id, data.run_token) = (report.run_id.clone(), report.run_token.clone());
        data.versions = versions;
        if figures {
            klguard::report::write_all(self.run.out, &report, Some(&data))?;
        } else {
            klguard::report::write_files(self.run.out, &report, Some(&data))?;
        }
        Ok(report)
    }

    /// Take every cloud waiting on the service.
    fn drain_clouds(&mut self) {
        let show = &mut self.show;
        self.knn.drain_versions(
            self.ports.clouds,
            self.run.identity,
            &self.versions,
            &mut |what| show.note(&what),
        );
    }

    /// Publish the verdicts whose estimate has finished, in acceptance order.
    fn publish_ready(&mut self) {
        for v in self.knn.poll(false) {
            self.publish(&v);
        }
    }

    fn publish(&mut self, v: &Verdict) {
        self.show.verdict(v);
        let id = RunIdentity {
            plan_version: v.plan_version as u64,
            ..self.run.identity.clone()
        };
        let message = convert::verdict_to_message(&id, v);
        if let Err(e) = self.ports.verdicts.send_copy(message) {
            let what = format!(
                "node {}: verdict not delivered to every subscriber: {e:?}",
                v.k
            );
            self.show.note(&what);
        }
        let _ = self.ports.events.notify(Event::Verdict);
        // Guidance runs the same rule on this verdict: a re-plan from its node follows.
        if let Some(why) = self
            .run
            .watch
            .as_mut()
            .and_then(|w| w.offer(id.plan_version, v))
        {
            self.show.note(&format!("re-plan expected: {why}"));
            self.due = Some(why.node() as u64);
            self.reasons.push(why);
        }
    }

    /// Evaluate a node's statistics from `producer` (the producer whose cloud may
    /// go with them) under plan `version`, and hand its cloud, if one came, to the
    /// k-NN workers.
    fn evaluate_node(
        &mut self,
        t: Instant,
        stats: klguard::montecarlo::NodeStats,
        producer: u64,
        version: usize,
    ) -> Result<Verdict, ContractError> {
        self.drain_clouds();
        self.publish_ready();
        let eval = self.evals.get(version).unwrap_or(&self.eval);
        // A stop must not wait for a slow node (the ray rule near a close perilune):
        // the node is then refused as not evaluated and the run ends with its stop.
        let v = eval.evaluate_until(&stats, None, &|| crate::stop::requested().is_some());
        self.evaluate_seconds += t.elapsed().as_secs_f64();
        let v = v.map_err(|e| convert::evaluation_refused(stats.k as u64, &e))?;
        Ok(self.knn.start(v, producer, stats.count))
    }
}

impl<S: Show> Sink<Verdict> for Evaluator<'_, S> {
    fn evaluate(&mut self, m: &NodeStats) -> Result<Verdict, ContractError> {
        let t = Instant::now();
        let version = m.plan_version as usize;
        self.evaluate_node(t, convert::stats_from_message(m), m.producer_id, version)
    }

    fn evaluate_sums(&mut self, parts: &[ShardSums]) -> Result<Verdict, ContractError> {
        let t = Instant::now();
        let k = parts.first().map_or(0, |p| p.k);
        let node = self
            .run
            .plan
            .nodes
            .get(k as usize)
            .ok_or_else(|| ContractError::new(Some(k), "k", "beyond the plan's nodes"))?;
        let stats = convert::merged_stats(parts, node)?;
        // The cloud (the run's first particles) comes from shard 0 when it holds them.
        let first = parts.iter().find(|p| p.shard == 0);
        let knn_points = self.run.scenario.monitor.knn_points as u64;
        if let Some(p) = first.filter(|p| p.end - p.first < knn_points.min(p.particles)) {
            self.knn.no_cloud(k as usize, || {
                format!(
                    "no particle cloud of node {k}: shard 0 holds particles {}..{}, fewer than \
                     the cloud's first {} (a sharded run has clouds only when shard 0 holds \
                     them all)",
                    p.first,
                    p.end,
                    knn_points.min(p.particles)
                )
            });
        }
        let first = first.map_or(u64::MAX, |p| p.producer_id);
        // A sharded run keeps its first plan.
        self.evaluate_node(t, stats, first, 0)
    }

    fn accepted(&mut self, v: &Verdict) {
        self.knn.accepted(v.k);
        self.publish_ready();
    }

    fn note(&mut self, what: &str) {
        self.show.note(what);
    }

    fn partial(&mut self, asm: &Assembler<Verdict>) {
        if let Err(e) = self.write(asm, false, true) {
            self.show
                .note(&format!("partial report not written: {e:#}"));
        }
    }

    fn replanned(
        &mut self,
        id: &RunIdentity,
        h: &PlanHeader,
        nodes: &[PlanNode],
    ) -> Result<(), Failure> {
        let (tail, chaser) = convert::plan_from_messages(h, nodes);
        let first = tail.nodes.first().map_or(0, |n| n.k);
        let positions: Vec<Vec3> = chaser.iter().map(|c| Vec3::new(c[0], c[1], c[2])).collect();
        let reason = self
            .reasons
            .iter()
            .rev()
            .find(|r| r.node() == first)
            .map(ToString::to_string);
        let version = id.plan_version as usize;
        let eval = Monitor::tail(&tail, self.run.scenario, &positions, h.r0)
            .map_err(|e| {
                Failure::new(
                    ExitStatus::Failure,
                    format!("plan version {version} from node {first}: {e}"),
                )
            })?
            .versioned(version, reason.clone());
        let _ = self.versions.admit(id.plan_version, first as u64);
        self.replans.push(klguard::report::VersionSummary {
            version,
            first,
            replan: reason,
            r0: h.r0,
            sdp: tail.sdp.clone(),
        });
        self.tails.push(tail);
        self.eval = Arc::new(eval);
        self.evals.push(Arc::clone(&self.eval));
        self.knn
            .reopen(first..self.run.plan.nodes.len(), Arc::clone(&self.eval));
        if let Some(w) = self.run.watch.as_mut() {
            w.taken_up(id.plan_version, first as u64);
        }
        Ok(())
    }

    fn poll(&mut self) -> Option<u64> {
        // Take the clouds on every turn of the loop, not only with statistics: clouds
        // a re-plan superseded (whose statistics are never evaluated) would otherwise
        // fill the subscriber's queue, and the producer's next cloud, the resumed
        // version's first, would wait for room until its send gives up.
        self.drain_clouds();
        self.publish_ready();
        self.due.take()
    }

    fn settled(&mut self) -> bool {
        self.publish_ready();
        self.knn.settled()
    }

    fn await_result(&mut self, timeout: Duration) -> bool {
        for v in self.knn.poll_within(timeout) {
            self.publish(&v);
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::services::{Endpoint, Role};
    use crate::RunToken;
    use klguard::scenario::PaperCase;

    #[derive(Default)]
    struct Seen {
        verdicts: Vec<usize>,
        notes: Vec<String>,
    }

    impl Show for &mut Seen {
        fn verdict(&mut self, v: &Verdict) {
            self.verdicts.push(v.k);
        }
        fn note(&mut self, what: &str) {
            self.notes.push(what.to_string());
        }
    }

    use crate::runid::unique_test_run as unique_run;

    /// Each accepted node's verdict is the library's evaluation of the statistics
    /// sent, published on the verdict service and shown in acceptance order; the
    /// report written holds those verdicts and names the nodes that never came.
    #[test]
    fn nodes_are_evaluated_published_and_reported_as_the_library_evaluates_them() {
        let mut s = Scenario::paper(PaperCase::Sigma5e6);
        s.set_nodes(12);
        s.monitor.knn_points = 0;
        let plan = klguard::steering::planner::plan(&s).unwrap();
        let chaser = plan.chaser_positions();
        let id = unique_run("evaluate");
        let identity = RunIdentity {
            id: id.clone(),
            token: RunToken::generate(),
            plan_version: 0,
        };
        let chaser6: Vec<[f64; 6]> = plan.chaser.iter().map(|&c| c.into()).collect();
        // The plan suggests other particles than the truth then runs.
        let sugg = convert::Suggestions {
            particles: 4000,
            seed: 1,
            substeps: 4,
        };
        let (header, _) =
            convert::plan_to_messages(&identity, &s, &plan, &chaser6, sugg, 1.5).unwrap();
        let ep = Endpoint::new(&id, Role::Monitor).unwrap();
        let (clouds, verdicts) = (
            ep.cloud_subscriber().unwrap(),
            ep.verdict_publisher().unwrap(),
        );
        let (published, events) = (ep.verdict_subscriber().unwrap(), ep.events().unwrap());
        let out = tempfile::tempdir().unwrap();
        let run = Run {
            scenario: &s,
            plan: &plan,
            chaser: &chaser,
            identity: &identity,
            out: out.path(),
            plan_seconds: 1.5,
            started: Instant::now(),
            truth_threads: Some(3),
            watch: None,
        };
        let ports = Ports {
            clouds: &clouds,
            verdicts: &verdicts,
            events: &events,
        };
        let mut seen = Seen::default();
        let mut e = Evaluator::new(run, ports, Some(1), &mut seen).unwrap();
        let library = Monitor::new(&plan, &s, &chaser).unwrap();
        let mut asm = Assembler::new(identity.clone(), header);
        let mut expected = Vec::new();
        for k in [0, 1, 3] {
            // The plan's moments, the mean moved by a tenth of a standard deviation.
            let n = &plan.nodes[k];
            let mut mean = n.mean;
            mean[0] += 0.1 * n.cov[(0, 0)].sqrt();
            let stats = klguard::montecarlo::NodeStats {
                k,
                count: 1000,
                mean,
                cov: n.cov,
                violations_ball: 0,
                violations_halfspace: 0,
            };
            let m = convert::stats_to_message(&identity, 7, 1000, &stats);
            asm.offer_stats(&m, |m| e.evaluate(m));
            let v = asm.result(k).expect("accepted").clone();
            e.accepted(&v);
            assert_eq!(v, library.evaluate(&stats, None).unwrap(), "node {k}");
            expected.push(v);
        }
        let report = e.finish(&asm, false, true).unwrap();
        drop(e);
        assert_eq!(seen.verdicts, [0, 1, 3]);
        assert!(seen.notes.is_empty(), "{:?}", seen.notes);
        assert_eq!(report.nodes, expected);
        let mut missing = vec![2];
        missing.extend(4..12);
        assert_eq!(report.summary.missing_nodes, missing);
        assert!(!report.summary.complete);
        assert_eq!(report.summary.stage_seconds["plan"], 1.5);
        assert_eq!(report.run_token, identity.token.to_string());
        let set = report.settings.as_ref().expect("settings recorded");
        let want =
            klguard::report::RunSettings::new(identity.token.to_string(), 1000, 1, 4, Some(3));
        assert_eq!(
            set, &want,
            "the statistics' particles, the plan's seed and substeps"
        );
        let written = klguard::report::json::read_report(out.path()).unwrap();
        assert_eq!(written.nodes, expected);
        assert!(out.path().join(klguard::report::NODES_CSV).is_file());
        assert!(out.path().join(klguard::report::FIGDATA_JSON).is_file());
        // Stopped: no figures drawn.
        assert!(!out.path().join(klguard::report::FIGURES_DIR).exists());
        for v in &expected {
            let got = published.receive().unwrap().expect("verdict published");
            // Debug text, since the estimates left out are NaN (never equal to itself).
            let want = convert::verdict_to_message(&identity, v);
            assert_eq!(format!("{:?}", got.payload()), format!("{want:?}"));
        }
        assert!(published.receive().unwrap().is_none());
    }
}
