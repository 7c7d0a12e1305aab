//! Re-planning from a measured state: when the monitor finds, at node k, the
//! truth's relative entropy or the robust keep-out bound past a margin ([`Trigger`]),
//! guidance plans the rest of the horizon, nodes k..N-1, again, starting from what the
//! Monte Carlo measured at node k instead of what the plan predicted.
//!
//! **The new initial condition.** The feedback is u = K_j (x - mu_j) about the
//! reference mean mu_j (on the natural orbit, the paper's (36)), so the deviation
//! x - mu_j obeys the same linear recursion whatever its mean, and its second moment
//! about the reference, E[(x - mu)(x - mu)^T] = S + d d^T (S the measured covariance,
//! d = m - mu_k the measured mean's offset), propagates exactly as the planned
//! covariance does (the paper's (45)-(47) with P the second moment). The tail SDP
//! therefore starts from P_k = S + d d^T: steering it to PN* bounds the final spread
//! about the target with the mean's error included, and the plan keeps its reference
//! means (truth keeps its particles, the monitor its reference).
//!
//! **The relative entropy at node k** under the new plan, for the KLD bound's
//! integration from node k on ((34)-(35), restarted there): the truth law against
//! N(mu_k, S + d d^T) is its non-Gaussian part J (measured by the monitor's k-NN
//! estimate, when there is one) plus the Gaussian part
//! KL(N(m, S) || N(mu_k, S + d d^T)) = 1/2 ln(1 + d^T S^-1 d) (the matrix determinant
//! lemma; [`offset_relative_entropy`]). With a `[robust]` section the tail is planned
//! KL-robustly from that R ([`crate::steering::robust`]), on the same kinds of nodes.
//!
//! **Which nodes belong to which plan** is the process layer's (klguard-ipc's
//! `versions`): version v + 1 covers nodes k..N-1, version v keeps the earlier ones.

use crate::error::{Error, Result};
use crate::linalg::{Mat6, Vec6};
use crate::scenario::{RobustConstraint, RobustNodes, Scenario};
use crate::steering::planner::assemble_plan;
use crate::steering::robust::{self, RobustReport, RobustSettings};
use crate::steering::sdp::{self, SdpOptions, SdpSolution};
use crate::steering::{Plan, Reference};
use crate::verdict::Verdict;

/// What the Monte Carlo measured at the node a re-plan starts from.
#[derive(Debug, Clone, PartialEq)]
pub struct Measured {
    /// The node, 1..=N-2 (a re-plan needs an interval after it).
    pub k: usize,
    /// Sample mean.
    pub mean: Vec6,
    /// Sample covariance.
    pub cov: Mat6,
    /// The monitor's estimate of the non-Gaussian part J at node k, nats (`None`: not
    /// measured, counted as 0).
    pub nongaussian: Option<f64>,
}

/// A plan of nodes k..N-1 from a measured state.
#[derive(Debug, Clone)]
pub struct Replanned {
    /// The tail plan: its nodes carry their indices in the whole horizon (the first
    /// is k), its chaser the chaser at those nodes.
    pub plan: Plan,
    /// The node it starts from.
    pub first: usize,
    /// The second moment about the reference it starts from, S + d d^T.
    pub initial: Mat6,
    /// The relative entropy at node k it integrates its KLD bound from, nats.
    pub r0: f64,
    /// The SDP solution of the tail (nodes renumbered from 0).
    pub solution: SdpSolution,
    /// The robust iterations, when the scenario plans robustly.
    pub robust: Option<RobustReport>,
}

/// E[(x - mu)(x - mu)^T] = cov + (mean - mu)(mean - mu)^T.
pub fn second_moment(mean: &Vec6, cov: &Mat6, reference_mean: &Vec6) -> Mat6 {
    let d = mean - reference_mean;
    cov + d * d.transpose()
}

/// KL(N(mean, cov) || N(mu, cov + d d^T)) = 1/2 ln(1 + d^T cov^-1 d), d = mean - mu:
/// what the mean's offset adds to the relative entropy of a law against the
/// second-moment Gaussian about the reference.
pub fn offset_relative_entropy(mean: &Vec6, cov: &Mat6, reference_mean: &Vec6) -> Result<f64> {
    let d = mean - reference_mean;
    let c = cov.cholesky().ok_or_else(|| {
        Error::input(
            "re-plan: measured covariance",
            "not positive definite (Cholesky failed)",
        )
    })?;
    Ok(0.5 * (d.dot(&c.solve(&d))).ln_1p())
}

/// The reference from node `k` on (times, means, intervals and chaser of nodes
/// k..N-1; absolute times).
pub fn tail(r: &Reference, k: usize) -> Reference {
    Reference {
        horizon: r.horizon - r.times[k],
        times: r.times[k..].to_vec(),
        means: r.means[k..].to_vec(),
        intervals: r.intervals[k..].to_vec(),
        chaser: r.chaser[k..].to_vec(),
        ..r.clone()
    }
}

/// Plan nodes `m.k`..N-1 of `scenario` again from the measured state `m`, about the
/// same reference `r`: the Gaussian SDP from the second moment S + d d^T to PN*, then,
/// with a `[robust]` section, the robust iteration with R starting at
/// J + 1/2 ln(1 + d^T S^-1 d) (module docs). A node range of `[robust]` keeps its
/// nodes of the tail.
pub fn replan(
    scenario: &Scenario,
    r: &Reference,
    m: &Measured,
    options: &SdpOptions,
) -> Result<Replanned> {
    let n = r.times.len();
    if m.k == 0 || m.k + 1 >= n {
        return Err(Error::input(
            "re-plan: node",
            format!(
                "{} is not an interior node of 0..{}: a re-plan starts after node 0 and \
                 needs an interval after it",
                m.k,
                n - 1
            ),
        ));
    }
    if let Some(j) = m.nongaussian {
        if !(j.is_finite() && j >= 0.0) {
            return Err(Error::input(
                "re-plan: non-Gaussian part",
                format!("{j}: must be finite and >= 0"),
            ));
        }
    }
    if !(m.mean.iter().chain(m.cov.iter()).all(|v| v.is_finite())) {
        return Err(Error::input(
            "re-plan: measured state",
            "a mean or covariance entry is not finite",
        ));
    }
    let mu = r.means[m.k];
    let initial = second_moment(&m.mean, &m.cov, &mu);
    let r0 = offset_relative_entropy(&m.mean, &m.cov, &mu)? + m.nongaussian.unwrap_or(0.0);
    let t = tail(r, m.k);
    let pn = scenario.pn();
    let (gaussian, comparison) = sdp::solve_deferred(&t.intervals, &initial, &pn, options)?;
    let (mut solution, comparison, robust) = match RobustSettings::from_scenario(scenario) {
        None => (gaussian, comparison, None),
        Some(mut set) => {
            set.r0 = r0;
            if let RobustNodes::Range([a, b]) = set.nodes {
                // Local indices of the tail; an empty range when it lies before k.
                let (a, b) = (a.max(m.k + 1) - m.k, b.saturating_sub(m.k));
                set.nodes = RobustNodes::Range([a.max(1), b]);
            }
            let rs = robust::plan_robust(
                &t,
                &initial,
                &pn,
                scenario.keep_out_lu(),
                gaussian,
                comparison,
                &set,
                options,
            )?;
            (rs.solution, rs.comparison, Some(rs.report))
        }
    };
    if let Some(c) = comparison {
        c.attach(&mut solution);
    }
    let mut plan = assemble_plan(&t, &solution);
    for node in &mut plan.nodes {
        node.k += m.k;
    }
    Ok(Replanned {
        plan,
        first: m.k,
        initial,
        r0,
        solution,
        robust,
    })
}

/// The plan a run flew through its versions: node k from the newest of `versions`
/// (the first plan, then each re-plan's tail in version order) whose first node is
/// at most k. Units, orbit, SDP summary and chaser are the first plan's (a re-plan
/// keeps the reference and the chaser). Versions that do not chain (a tail that does
/// not start after the previous version's first node or does not run to the last
/// node) are an error naming the version.
pub fn flown(versions: &[&Plan]) -> Result<Plan> {
    let Some(first) = versions.first() else {
        return Err(Error::input("flown plan", "no plan version"));
    };
    let n = first.nodes.len();
    let mut out = (*first).clone();
    let mut start = 0;
    for (v, tail) in versions.iter().enumerate().skip(1) {
        let f = tail.nodes.first().map_or(n, |x| x.k);
        let chained = f > start
            && f < n
            && tail.nodes.len() == n - f
            && tail.nodes.iter().enumerate().all(|(i, x)| x.k == f + i);
        if !chained {
            return Err(Error::input(
                format!("flown plan: version {v}"),
                format!(
                    "its {} nodes from node {f} do not continue version {} (from node \
                     {start}) to node {}",
                    tail.nodes.len(),
                    v - 1,
                    n.saturating_sub(1)
                ),
            ));
        }
        out.nodes.truncate(f);
        out.nodes.extend(tail.nodes.iter().cloned());
        start = f;
    }
    Ok(out)
}

/// The file names of plan version `v`'s plan beside plan.json and plan.bin (v >= 1):
/// `plan-v<v>.json` and `plan-v<v>.bin`.
pub fn version_files(v: usize) -> [String; 2] {
    [format!("plan-v{v}.json"), format!("plan-v{v}.bin")]
}

/// What `plan-v<v>.json` records beside the tail plan: the version, its first node,
/// the relative entropy its KLD bound restarts from there, and why it was made.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VersionRecord {
    pub version: usize,
    pub first: usize,
    /// R at the first node, nats.
    pub r0: f64,
    pub reason: String,
}

impl Replanned {
    /// `DIR/plan-v<v>.json` (the klguard that wrote it, the tail plan, `replan`: the
    /// [`VersionRecord`], the robust iterations when there are, the run's settings)
    /// and `DIR/plan-v<v>.bin` (the tail plan alone, [`Plan::to_bincode`]), each written
    /// atomically ([`version_files`]).
    pub fn write_version(
        &self,
        dir: &std::path::Path,
        version: usize,
        reason: &str,
        settings: Option<&crate::report::RunSettings>,
    ) -> Result<()> {
        use crate::report::json::write_atomic;
        let record = VersionRecord {
            version,
            first: self.first,
            r0: self.r0,
            reason: reason.to_string(),
        };
        let file = crate::steering::planner::PlanFile {
            plan: &self.plan,
            robust: self.robust.as_ref(),
            settings,
            replan: Some(&record),
        };
        let [json, bin] = version_files(version);
        write_atomic(&dir.join(json), &file.to_json()?)?;
        write_atomic(&dir.join(bin), &self.plan.to_bincode())
    }
}

/// When a node's verdict asks for a re-plan: the `[replan]` section in the terms of
/// the verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct Trigger {
    /// Index of the design gamma in the verdict's per-gamma arrays.
    pub gamma_index: usize,
    pub gamma: f64,
    /// The constraint whose robust bound is watched.
    pub constraint: RobustConstraint,
    /// The tolerance the bound is held to (the robust one when planning robustly).
    pub tolerance: f64,
    /// Re-plan when the bound exceeds `margin * tolerance`.
    pub margin: f64,
    /// Re-plan when the truth estimate exceeds `kld_margin` times the KLD bound at the
    /// design gamma (`None`: not watched).
    pub kld_margin: Option<f64>,
    /// Re-plans at most.
    pub max_replans: usize,
}

/// Why a re-plan happened, at which node.
#[derive(Debug, Clone, PartialEq)]
pub enum Reason {
    /// The robust keep-out bound passed the margin.
    RobustBound {
        k: usize,
        bound: f64,
        level: f64,
        constraint: RobustConstraint,
        gamma: f64,
    },
    /// The truth estimate of the relative entropy passed the margin on the KLD bound.
    TruthEstimate {
        k: usize,
        estimate: f64,
        level: f64,
        gamma: f64,
    },
}

impl Reason {
    /// The node it happened at.
    pub fn node(&self) -> usize {
        match self {
            Reason::RobustBound { k, .. } | Reason::TruthEstimate { k, .. } => *k,
        }
    }
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reason::RobustBound {
                k,
                bound,
                level,
                constraint,
                gamma,
            } => write!(
                f,
                "node {k}: the robust {} keep-out bound at gamma = {gamma} is {bound:e}, \
                 above the re-plan level {level:e}",
                constraint.as_str()
            ),
            Reason::TruthEstimate {
                k,
                estimate,
                level,
                gamma,
            } => write!(
                f,
                "node {k}: the truth estimate of the relative entropy is {estimate:e} nats, \
                 above the re-plan level {level:e} (the KLD bound at gamma = {gamma} times \
                 the margin)"
            ),
        }
    }
}

impl Trigger {
    /// The scenario's trigger; `None` without an enabled `[replan]` section. The gamma,
    /// constraint and tolerance are the `[robust]` section's when there is one, else
    /// the largest of `risk.gammas`, the half-space and `risk.tolerance`.
    pub fn from_scenario(s: &Scenario) -> Option<Self> {
        let rp = s.replan.as_ref().filter(|rp| rp.enabled)?;
        let rb = s.robust.as_ref().filter(|rb| rb.enabled);
        let gamma = rb.map_or_else(
            || {
                s.risk
                    .gammas
                    .iter()
                    .copied()
                    .fold(f64::NEG_INFINITY, f64::max)
            },
            |rb| rb.gamma,
        );
        let gamma_index = s.risk.gammas.iter().position(|&g| g == gamma)?;
        Some(Trigger {
            gamma_index,
            gamma,
            constraint: rb.map_or(RobustConstraint::Halfspace, |rb| rb.constraint),
            tolerance: rb.map_or(s.risk.tolerance, |rb| rb.delta(&s.risk)),
            margin: rp.margin,
            kld_margin: rp.kld_margin,
            max_replans: rp.max_replans,
        })
    }

    /// Whether the verdict `v` asks for a re-plan (the robust bound first). Node 0 and
    /// the last node never do: a re-plan starts after node 0 and needs an interval
    /// after its node.
    pub fn check(&self, v: &Verdict, node_count: usize) -> Option<Reason> {
        if v.k == 0 || v.k + 2 > node_count {
            return None;
        }
        let g = self.gamma_index;
        let bounds = match self.constraint {
            RobustConstraint::Halfspace => &v.risk_bound_halfspace,
            RobustConstraint::Ball => &v.risk_bound_ball,
        };
        let level = self.margin * self.tolerance;
        if let Some(&bound) = bounds.get(g) {
            if bound > level {
                return Some(Reason::RobustBound {
                    k: v.k,
                    bound,
                    level,
                    constraint: self.constraint,
                    gamma: self.gamma,
                });
            }
        }
        let (km, est, kb) = (self.kld_margin?, v.kld_truth_estimate?, v.kld_bound.get(g)?);
        let level = km * kb;
        (est > level).then_some(Reason::TruthEstimate {
            k: v.k,
            estimate: est,
            level,
            gamma: self.gamma,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::entropy::gaussian::gaussian_kld;
    use crate::scenario::PaperCase;
    use crate::steering::planner::plan_with;

    fn coarse(nodes: usize) -> Scenario {
        let mut s = Scenario::paper(PaperCase::Sigma5e6);
        s.set_nodes(nodes);
        s
    }

    #[test]
    fn the_offset_entropy_is_the_gaussian_kld_against_the_second_moment() {
        let mut cov = Mat6::identity() * 2.0;
        cov[(0, 3)] = 0.3;
        cov[(3, 0)] = 0.3;
        let mu = Vec6::new(1.0, 0.0, 0.5, 0.0, 1.0, 0.0);
        let mean = mu + Vec6::new(0.4, -0.2, 0.1, 0.7, 0.0, -0.3);
        let m2 = second_moment(&mean, &cov, &mu);
        let direct = gaussian_kld(&mean, &cov, &mu, &m2).unwrap();
        let closed = offset_relative_entropy(&mean, &cov, &mu).unwrap();
        assert!(
            (direct - closed).abs() <= 1e-12 * direct,
            "{direct} {closed}"
        );
        assert_eq!(offset_relative_entropy(&mu, &cov, &mu).unwrap(), 0.0);
        // The second moment about the reference, by sampling-free algebra: its
        // difference from the covariance is the rank-one d d^T.
        let d = mean - mu;
        assert!((m2 - cov - d * d.transpose()).abs().max() <= 1e-15 * m2.abs().max());
    }

    /// Principle of optimality: re-planned from the plan's own state at node k (the
    /// reference mean, P_k), the tail costs what the whole plan spends after node k,
    /// and it starts from P_k and ends at PN*.
    #[test]
    fn a_replan_from_the_planned_state_costs_the_plans_tail() {
        let s = coarse(40);
        let options = SdpOptions::default();
        let (plan, r, sol) = plan_with(&s, &options).unwrap();
        let k = 17;
        let m = Measured {
            k,
            mean: r.means[k],
            cov: sol.p[k],
            nongaussian: None,
        };
        let rp = replan(&s, &r, &m, &options).unwrap();
        assert_eq!(rp.first, k);
        assert_eq!(rp.r0, 0.0);
        assert_eq!(rp.plan.nodes.len(), 40 - k);
        for (i, node) in rp.plan.nodes.iter().enumerate() {
            assert_eq!(node.k, k + i);
            assert_eq!(node.t, plan.nodes[k + i].t);
            assert_eq!(node.mean, plan.nodes[k + i].mean);
        }
        assert_eq!(rp.plan.nodes[0].cov, sol.p[k]);
        assert_eq!(rp.plan.nodes.last().unwrap().cov, s.pn());
        assert_eq!(rp.plan.chaser, plan.chaser[k..].to_vec());
        let tail_energy: f64 = r.intervals[k..]
            .iter()
            .enumerate()
            .map(|(i, iv)| 0.5 * iv.dt * (sol.y[k + i].trace() + sol.y[k + i + 1].trace()))
            .sum();
        let e = rp.plan.sdp.objective;
        // The plan's tail is feasible for the tail problem, so the re-plan costs at
        // most that (to the SDP's 1e-8 tolerance). It may cost a little less: the
        // control covariance at node k, shared in the whole plan by the intervals
        // before and after it, is free in the tail; the rest is the same problem, so
        // little less.
        assert!(e <= tail_energy * (1.0 + 1e-6), "{e:e} > {tail_energy:e}");
        let rel = (tail_energy - e) / tail_energy;
        assert!(
            rel < 1e-3,
            "tail {tail_energy:e} re-planned {e:e} ({rel:e})"
        );
    }

    /// From a state measured worse than planned (mean off by a sigma along the
    /// velocity, covariance doubled) the re-plan costs more than the plan's tail, and
    /// its P_k is the second moment.
    #[test]
    fn a_replan_from_a_worse_state_starts_from_its_second_moment() {
        let s = coarse(40);
        let options = SdpOptions::default();
        let (_, r, sol) = plan_with(&s, &options).unwrap();
        let k = 12;
        let cov = sol.p[k] * 2.0;
        let mut mean = r.means[k];
        mean[3] += sol.p[k][(3, 3)].sqrt();
        let m = Measured {
            k,
            mean,
            cov,
            nongaussian: Some(0.05),
        };
        let rp = replan(&s, &r, &m, &options).unwrap();
        let d = mean - r.means[k];
        assert_eq!(rp.initial, cov + d * d.transpose());
        assert_eq!(rp.plan.nodes[0].cov, rp.initial);
        let expect = 0.5 * (d.dot(&cov.cholesky().unwrap().solve(&d))).ln_1p() + 0.05;
        assert!((rp.r0 - expect).abs() < 1e-15);
        let tail_energy: f64 = r.intervals[k..]
            .iter()
            .enumerate()
            .map(|(i, iv)| 0.5 * iv.dt * (sol.y[k + i].trace() + sol.y[k + i + 1].trace()))
            .sum();
        assert!(rp.plan.sdp.objective > tail_energy);
    }

    /// The plan flown takes node k from the newest version whose first node is at
    /// most k; versions that do not chain are refused. Written beside plan.json, the
    /// re-plans read back as they were, and the figures' data rebuilt from the files
    /// alone is the plan flown with the re-plans' first nodes.
    #[test]
    fn the_flown_plan_takes_each_node_from_the_version_in_force() {
        let s = coarse(40);
        let options = SdpOptions::default();
        let (p0, r, sol) = plan_with(&s, &options).unwrap();
        let worse = |k: usize, cov: Mat6, mut mean: Vec6| {
            mean[3] += cov[(3, 3)].sqrt();
            let m = Measured {
                k,
                mean,
                cov: cov * 1.5,
                nongaussian: None,
            };
            replan(&s, &r, &m, &options).unwrap()
        };
        let v1 = worse(12, sol.p[12], r.means[12]);
        let n25 = &v1.plan.nodes[25 - 12];
        let v2 = worse(25, n25.cov, n25.mean);
        let flown = flown(&[&p0, &v1.plan, &v2.plan]).unwrap();
        assert_eq!(flown.nodes.len(), 40);
        for (k, node) in flown.nodes.iter().enumerate() {
            let own = match k {
                0..12 => &p0.nodes[k],
                12..25 => &v1.plan.nodes[k - 12],
                _ => &v2.plan.nodes[k - 25],
            };
            assert_eq!(node, own, "node {k}");
        }
        assert_ne!(flown.nodes[12].cov, p0.nodes[12].cov);
        assert_ne!(flown.nodes[25].cov, v1.plan.nodes[13].cov);
        assert_eq!((&flown.sdp, &flown.chaser), (&p0.sdp, &p0.chaser));
        assert!(
            super::flown(&[&p0, &v2.plan, &v1.plan]).is_err(),
            "not later"
        );
        let mut short = v1.plan.clone();
        short.nodes.pop();
        let e = super::flown(&[&p0, &short]).unwrap_err().to_string();
        assert!(e.contains("version 1"), "{e}");

        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("plan.json"), p0.to_json().unwrap()).unwrap();
        v1.write_version(dir.path(), 1, "why 1", None).unwrap();
        v2.write_version(dir.path(), 2, "why 2", None).unwrap();
        let [json, bin] = version_files(2);
        let text: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join(json)).unwrap()).unwrap();
        assert_eq!(text["replan"]["first"], 25);
        assert_eq!(text["replan"]["reason"], "why 2");
        assert_eq!(serde_json::from_value::<Plan>(text).unwrap(), v2.plan);
        let bytes = std::fs::read(dir.path().join(bin)).unwrap();
        assert_eq!(Plan::from_bincode(&bytes).unwrap(), v2.plan);
        let data = crate::report::json::read_figdata(dir.path())
            .unwrap()
            .unwrap();
        assert_eq!(data.plan, flown);
        let starts: Vec<(usize, usize)> =
            data.versions.iter().map(|v| (v.version, v.first)).collect();
        assert_eq!(starts, [(1, 12), (2, 25)]);
        let mut bad = data.clone();
        bad.versions[1].first = 12;
        assert!(
            bad.validate().is_err(),
            "a re-plan not after the one before"
        );
    }

    #[test]
    fn the_trigger_fires_past_its_margins_only_at_interior_nodes() {
        let text = format!(
            "{}\n[replan]\nmargin = 0.5\nkld_margin = 2.0\n",
            include_str!("../../scenarios/paper-sigma5e-6.toml")
        );
        let mut s = Scenario::from_toml(&text, "replan").unwrap();
        s.set_nodes(20);
        let tr = Trigger::from_scenario(&s).expect("enabled");
        let g = tr.gamma_index;
        assert_eq!(tr.gamma, 10.0);
        assert_eq!(s.risk.gammas[g], 10.0);
        assert_eq!(tr.tolerance, s.risk.tolerance);
        let plan = crate::steering::planner::plan(&s).unwrap();
        let m = crate::verdict::Monitor::new(&plan, &s, &plan.chaser_positions()).unwrap();
        let nd = &plan.nodes[5];
        let stats = crate::montecarlo::NodeStats {
            k: 5,
            count: 4000,
            mean: nd.mean,
            cov: nd.cov,
            violations_ball: 0,
            violations_halfspace: 0,
        };
        let mut v = m.evaluate(&stats, None).unwrap();
        let level = 0.5 * s.risk.tolerance;
        v.risk_bound_halfspace[g] = level;
        v.kld_truth_estimate = None;
        assert_eq!(tr.check(&v, 20), None, "at the level: no re-plan");
        v.risk_bound_halfspace[g] = level * (1.0 + 1e-12);
        let why = tr.check(&v, 20).expect("above the level");
        assert_eq!(why.node(), 5);
        assert!(why.to_string().contains("above the re-plan level"), "{why}");
        // Another gamma's bound does not count.
        v.risk_bound_halfspace[g] = 0.0;
        v.risk_bound_halfspace[(g + 1) % s.risk.gammas.len()] = 1.0;
        assert_eq!(tr.check(&v, 20), None);
        // The truth estimate against twice the KLD bound.
        v.kld_truth_estimate = Some(2.0 * v.kld_bound[g] * (1.0 + 1e-12));
        assert!(matches!(
            tr.check(&v, 20),
            Some(Reason::TruthEstimate { k: 5, .. })
        ));
        v.kld_truth_estimate = Some(2.0 * v.kld_bound[g]);
        assert_eq!(tr.check(&v, 20), None);
        // Node 0 and the last node never re-plan.
        v.risk_bound_halfspace[g] = 1.0;
        for k in [0, 19] {
            v.k = k;
            assert_eq!(tr.check(&v, 20), None, "node {k}");
        }
        v.k = 18;
        assert!(tr.check(&v, 20).is_some());
        // Off by default, and when disabled.
        s.replan.as_mut().unwrap().enabled = false;
        assert_eq!(Trigger::from_scenario(&s), None);
        let plain = Scenario::paper(PaperCase::Sigma5e6);
        assert_eq!(plain.replan, None);
        assert_eq!(Trigger::from_scenario(&plain), None);
        for (edit, field) in [
            ("margin = 1.5", "replan.margin"),
            ("max_replans = 9", "replan.max_replans"),
            ("kld_margin = -1.0", "replan.kld_margin"),
        ] {
            let t = format!(
                "{}\n[replan]\n{edit}\n",
                include_str!("../../scenarios/paper-sigma5e-6.toml")
            );
            let e = Scenario::from_toml(&t, "bad").and_then(|s| s.validate());
            let e = e.unwrap_err().to_string();
            assert!(e.contains(field), "{edit}: {e}");
        }
    }

    #[test]
    fn a_replan_needs_an_interior_node_and_a_finite_state() {
        let s = coarse(20);
        let options = SdpOptions::default();
        let (_, r, sol) = plan_with(&s, &options).unwrap();
        for k in [0, 19] {
            let m = Measured {
                k,
                mean: r.means[k],
                cov: sol.p[k],
                nongaussian: None,
            };
            let e = replan(&s, &r, &m, &options).unwrap_err().to_string();
            assert!(e.contains("not an interior node"), "{e}");
        }
        let mut m = Measured {
            k: 5,
            mean: r.means[5],
            cov: sol.p[5],
            nongaussian: None,
        };
        m.mean[2] = f64::NAN;
        let e = replan(&s, &r, &m, &options).unwrap_err().to_string();
        assert!(e.contains("not finite"), "{e}");
    }
}
