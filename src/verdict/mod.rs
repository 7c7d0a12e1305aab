//! The monitor's verdict for one node: relative-entropy bounds per
//! gamma, the surrogate truth and its sampling floor, nominal / surrogate / empirical
//! risks, the distributionally robust risk bounds with their optimal lambda, and flags
//! (the comparisons of the paper's Sec. VI-B and its Figs. 3-5, made per node and
//! aware of sampling noise).
//!
//! [`Monitor`] is built once per plan: it integrates the bounds (both schemes, every
//! gamma), fixes the keep-out geometry per node (the chaser's ball and its tangent
//! half-space facing the reference mean) and the nominal and robust risks, which
//! depend on the plan alone. [`Monitor::evaluate`] then turns one node's empirical
//! statistics into a [`Verdict`] in microseconds.
//!
//! # Flags (each at the scenario's per-node false-alarm rate alpha where sampling enters)
//!
//! - `SurrogateExceedsBound`: R_MC > Rbar + q_{1-alpha}, Rbar the smallest Euler bound
//!   over the gammas and q_{1-alpha} the upper quantile of R_MC's exact null law for
//!   this particle count (`entropy::gaussian`). `kld_threshold` is that q.
//! - `RobustBoundExceedsTolerance`: nominal ball risk <= tolerance but the robust
//!   ball bound exceeds it for some gamma (the largest gamma's bound is the largest).
//! - `NominalExceedsTolerance`: nominal ball risk > tolerance.
//! - `SurrogateRiskExceedsNominal`: the ball risk under N(mu_MC, P_MC) exceeds
//!   inf_lambda B(lambda) at radius q_{1-alpha}: the largest risk any law within the
//!   sampling noise of the reference (in KL) can have. Under exact sampling R_MC <= q
//!   with probability 1 - alpha and then, by the Donsker–Varadhan bound, the
//!   surrogate risk cannot exceed it: the false-alarm rate is at most alpha. (Comparing
//!   surrogate and nominal risks directly would flag half of all exact samples.)
//! - `EmpiricalRiskExceedsNominal`: the lower end of the Wilson interval (confidence
//!   1 - alpha, two-sided) of the empirical ball fraction exceeds the nominal risk.
//! - `EmpiricalExceedsTolerance`: the same lower end exceeds the tolerance.
//!
//! With a particle cloud, the truth estimate T = R_MC + J_hat (J_hat the
//! k-NN estimate of `entropy::knn`, standard error s with nu degrees of freedom, and
//! t its Student-t upper alpha/2 quantile) gives two more, each splitting alpha
//! between its two noise sources (a union bound):
//!
//! - `TruthEstimateExceedsBound`: (R_MC - q_{1-alpha/2}) + (J_hat - t s) > Rbar: both
//!   parts' lower confidence limits together exceed the smallest bound. Where the truth
//!   is within the bound the rate is at most alpha (alpha/2 from each part).
//! - `BoundNearlyTight`: the upper confidence limit (R_MC + z_{alpha/2} sd(R_MC)) +
//!   (J_hat + t s) reaches f Rbar, f the scenario's `tight_fraction` (0.8): the data
//!   cannot show that the bound keeps a margin of 1 - f. What is controlled is the
//!   miss: where the truth reaches f Rbar, the flag is missing with probability at
//!   most alpha. Where the bound is below the estimate's noise (early nodes, small
//!   clouds) the flag is therefore raised: no margin can be shown there.
//!
//! Without a cloud (or with one that the estimator refuses, `kld_nongaussian_error`
//! says why) the non-Gaussian fields are `None` and these two flags are not raised.
//! `kld_truth_estimate_se` combines s and sd(R_MC) (the exact spread of the null law;
//! to first order the spread at a truth near the reference) in quadrature.
//!
//! A re-plan's monitor ([`Monitor::tail`]) covers the nodes f..N-1 of a plan that
//! starts at node f (`steering::replan`): its bounds are integrated from that node
//! on, from the relative entropy the re-plan measured there (the paper's (34)-(35)
//! restarted at t_f), and it takes and reports the nodes by their index in the whole
//! horizon.
//!
//! The keep-out flags use the exact ball (the tangent half-space is the paper's
//! conservative linearization, reported alongside with its own robust bound, the
//! paper's). Where the reference mean sits exactly on the chaser the tangent
//! half-space is undefined and its risk is reported as 1 (conservative).

mod fields;

pub use fields::{number_text, Column, Flag, Verdict};

use std::sync::Mutex;

use crate::entropy::bound::{bound_table, BoundTable};
use crate::entropy::gaussian::{gaussian_kld_chol, spd_cholesky, NullLaw};
use crate::entropy::knn::{non_gaussian, Calibration, NonGaussian};
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3, Vec6};
use crate::montecarlo::NodeStats;
use crate::risk::ball::{ball_probability, ball_probability_until};
use crate::risk::binomial::wilson_interval;
use crate::risk::halfspace::{halfspace_risk, Risk};
use crate::risk::keepout::{HalfSpace, KeepOut};
use crate::risk::robust::{robust_bound_ln, RobustBound};
use crate::scenario::Scenario;
use crate::steering::Plan;
use nalgebra::{Cholesky, U6};
use rayon::prelude::*;

/// RK4 substeps per interval of the fine bound integration (converged to ~1e-6
/// relative on the paper grid; see `entropy::bound` tests).
pub const FINE_SUBSTEPS: usize = 8;

/// What the monitor precomputes at one node.
#[derive(Debug, Clone)]
struct NodeRef {
    t: f64,
    mean: Vec6,
    chol: Cholesky<f64, U6>,
    keepout: KeepOut,
    tangent: Option<HalfSpace>,
    nominal_ball: Risk,
    nominal_halfspace: Risk,
    robust_ball: Vec<RobustBound>,
    robust_halfspace: Vec<RobustBound>,
}

/// The null law's summary for one particle count.
#[derive(Debug, Clone, Copy)]
struct NullSummary {
    count: u64,
    floor: f64,
    /// Upper alpha quantile.
    quantile: f64,
    /// Upper alpha/2 quantile.
    quantile_half: f64,
    /// Standard deviation.
    sd: f64,
}

/// A node's particle cloud for the k-NN estimate: the states of the first particles
/// by index and, when the simulator provides it, their exactly Gaussian twin (the
/// same random draws through the linearized dynamics), paired by position.
#[derive(Debug, Clone, Copy)]
pub struct NodeCloud<'a> {
    pub states: &'a [Vec6],
    pub twin: Option<&'a [Vec6]>,
}

/// The monitor for one plan and scenario.
#[derive(Debug)]
pub struct Monitor {
    gammas: Vec<f64>,
    tolerance: f64,
    false_alarm: f64,
    knn_points: usize,
    knn_k: usize,
    tight_fraction: f64,
    bounds: BoundTable,
    /// Index of `nodes[0]` in the whole horizon (0, or a re-plan's first node).
    first: usize,
    /// The plan version its verdicts name, and why that version was made.
    version: usize,
    reason: Option<String>,
    nodes: Vec<NodeRef>,
    /// Null-law summaries by particle count (the law's quantile costs ~1 ms to
    /// invert; counts rarely change between nodes).
    null_cache: Mutex<Vec<NullSummary>>,
}

fn tangent_risk(tangent: &Option<HalfSpace>, mean_r: &Vec3, prr: &Mat3) -> Result<Risk> {
    match tangent {
        Some(hs) => halfspace_risk(hs, mean_r, prr),
        None => Ok(Risk { p: 1.0, ln_p: 0.0 }),
    }
}

fn position(x: &Vec6) -> Vec3 {
    Vec3::new(x[0], x[1], x[2])
}

fn prr(p: &crate::linalg::Mat6) -> Mat3 {
    p.fixed_view::<3, 3>(0, 0).into_owned()
}

impl Monitor {
    /// Precompute everything that depends on the plan alone. `chaser` holds the
    /// chaser's position (LU) at each node time: [`Plan::chaser_positions`]. The
    /// gammas, R0, tolerance, keep-out radius and the `[monitor]` settings come from
    /// the scenario; the fine bound uses [`FINE_SUBSTEPS`].
    ///
    /// ```
    /// use klguard::montecarlo::NodeStats;
    /// use klguard::scenario::{PaperCase, Scenario};
    /// use klguard::verdict::{Flag, Monitor};
    /// let mut s = Scenario::paper(PaperCase::Sigma5e6);
    /// s.set_nodes(12);
    /// let plan = klguard::steering::planner::plan(&s)?;
    /// let monitor = Monitor::new(&plan, &s, &plan.chaser_positions())?;
    ///
    /// // 4000 particles whose moments are the plan's, but for a mean one sigma off
    /// // in x at node 0 (where P = P0* is diagonal): R_MC = 1/2 exactly, far above
    /// // the bound R0 = 0 plus the sampling threshold.
    /// let node = &plan.nodes[0];
    /// let mut mean = node.mean;
    /// mean[0] += node.cov[(0, 0)].sqrt();
    /// let stats = NodeStats {
    ///     k: 0, count: 4000, mean, cov: node.cov,
    ///     violations_ball: 0, violations_halfspace: 0,
    /// };
    /// let v = monitor.evaluate(&stats, None)?;
    /// assert!((v.kld_surrogate - 0.5).abs() < 1e-12);
    /// assert!(v.kld_threshold > v.kld_floor && v.kld_threshold < 0.01);
    /// assert!(v.flags.contains(&Flag::SurrogateExceedsBound));
    /// # Ok::<(), klguard::Error>(())
    /// ```
    pub fn new(plan: &Plan, scenario: &Scenario, chaser: &[Vec3]) -> Result<Self> {
        Self::build(plan, scenario, chaser, scenario.risk.r0, 0)
    }

    /// The monitor of a re-plan: `plan` holds the nodes f..N-1 (node i has k = f + i,
    /// as `steering::replan` makes them), `chaser` the chaser's positions at those
    /// nodes, and the bounds start at node f from `r0` (the re-plan's measured
    /// relative entropy, nats). Statistics and verdicts keep their indices in the
    /// whole horizon; a node before f is refused.
    pub fn tail(plan: &Plan, scenario: &Scenario, chaser: &[Vec3], r0: f64) -> Result<Self> {
        let first = plan.nodes.first().map_or(0, |n| n.k);
        let mut local = plan.clone();
        for (i, nd) in local.nodes.iter_mut().enumerate() {
            if nd.k != first + i {
                return Err(Error::input(
                    format!("re-plan node {i}"),
                    format!("k = {}, expected {}", nd.k, first + i),
                ));
            }
            nd.k = i;
        }
        Self::build(&local, scenario, chaser, r0, first)
    }

    /// The same monitor for plan version `version`, made because of `reason`: its
    /// verdicts carry the version, and its first node's the reason.
    pub fn versioned(mut self, version: usize, reason: Option<String>) -> Self {
        self.version = version;
        self.reason = reason;
        self
    }

    /// The index in the whole horizon of this monitor's first node.
    pub fn first_node(&self) -> usize {
        self.first
    }

    fn build(
        plan: &Plan,
        scenario: &Scenario,
        chaser: &[Vec3],
        r0: f64,
        first: usize,
    ) -> Result<Self> {
        let n = plan.nodes.len();
        if chaser.len() != n {
            return Err(Error::input(
                "chaser positions",
                format!("{} positions for {n} plan nodes", chaser.len()),
            ));
        }
        if let Some(i) = chaser.iter().position(|c| !c.iter().all(|v| v.is_finite())) {
            return Err(Error::input(
                format!("chaser position at node {i}"),
                "not finite",
            ));
        }
        let gammas = scenario.risk.gammas.clone();
        let bounds = bound_table(plan, &gammas, r0, FINE_SUBSTEPS)?;
        let radius = scenario.keep_out_lu();
        // The nodes are independent (the keep-out quadrature dominates: tens of ms a
        // node where the covariance is a needle against the ball); the first failing
        // node in order is the one reported.
        let nodes = plan
            .nodes
            .par_iter()
            .enumerate()
            .map(|(k, nd)| {
                let chol = spd_cholesky(&format!("plan node {k} covariance"), &nd.cov)?;
                let keepout = KeepOut {
                    center: chaser[k],
                    radius,
                };
                let mr = position(&nd.mean);
                let p = prr(&nd.cov);
                let tangent = keepout.tangent_halfspace(&mr);
                let nominal_ball = ball_probability(&mr, &p, &keepout.center, radius)
                    .map_err(|e| Error::input(format!("plan node {k} ball risk"), e.to_string()))?;
                let nominal_halfspace = tangent_risk(&tangent, &mr, &p)?;
                let mut robust_ball = Vec::with_capacity(gammas.len());
                let mut robust_halfspace = Vec::with_capacity(gammas.len());
                for g in 0..gammas.len() {
                    let r = bounds.euler[g][k];
                    robust_ball.push(robust_bound_ln(nominal_ball.ln_p, r)?);
                    robust_halfspace.push(robust_bound_ln(nominal_halfspace.ln_p, r)?);
                }
                Ok(NodeRef {
                    t: nd.t,
                    mean: nd.mean,
                    chol,
                    keepout,
                    tangent,
                    nominal_ball,
                    nominal_halfspace,
                    robust_ball,
                    robust_halfspace,
                })
            })
            .collect::<Vec<Result<NodeRef>>>()
            .into_iter()
            .collect::<Result<Vec<NodeRef>>>()?;
        let monitor = Monitor {
            gammas,
            tolerance: scenario.risk.tolerance,
            false_alarm: scenario.monitor.false_alarm,
            knn_points: scenario.monitor.knn_points,
            knn_k: scenario.monitor.knn_k,
            tight_fraction: scenario.monitor.tight_fraction,
            bounds,
            first,
            version: 0,
            reason: None,
            nodes,
            null_cache: Mutex::new(Vec::new()),
        };
        // Warm the cache for the scenario's particle count.
        if scenario.montecarlo.particles > crate::linalg::N {
            monitor.null_summary(scenario.montecarlo.particles as u64)?;
        }
        Ok(monitor)
    }

    /// The bound table (both integrations, every gamma), indexed from this monitor's
    /// first node.
    pub fn bounds(&self) -> &BoundTable {
        &self.bounds
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// True when the plan had no nodes (never: `new` rejects it).
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// The keep-out ball at node k.
    pub fn keepout(&self, k: usize) -> Option<KeepOut> {
        self.local(k).map(|n| n.keepout)
    }

    /// This monitor's node k (an index in the whole horizon).
    fn local(&self, k: usize) -> Option<&NodeRef> {
        self.nodes.get(k.checked_sub(self.first)?)
    }

    fn null_summary(&self, count: u64) -> Result<NullSummary> {
        if let Ok(cache) = self.null_cache.lock() {
            if let Some(s) = cache.iter().find(|s| s.count == count) {
                return Ok(*s);
            }
        }
        let law = NullLaw::new(crate::linalg::N, count)?;
        let s = NullSummary {
            count,
            floor: law.mean(),
            quantile: law.upper_quantile(self.false_alarm)?,
            quantile_half: law.upper_quantile(0.5 * self.false_alarm)?,
            sd: law.variance().sqrt(),
        };
        if let Ok(mut cache) = self.null_cache.lock() {
            if cache.len() >= 64 {
                cache.remove(0);
            }
            cache.push(s);
        }
        Ok(s)
    }

    /// The k-NN estimate of the non-Gaussian part of a node's cloud (its first
    /// `knn_points` particles); `None` when the scenario turns it off.
    pub fn non_gaussian(&self, k: usize, cloud: &NodeCloud<'_>) -> Option<Result<NonGaussian>> {
        if self.knn_points == 0 {
            return None;
        }
        let m = cloud.states.len().min(self.knn_points);
        let what = format!("particle cloud at node {k}");
        let cal = match cloud.twin {
            Some(t) => Calibration::Twin(&t[..m.min(t.len())]),
            None => Calibration::Table,
        };
        Some(non_gaussian(&what, &cloud.states[..m], self.knn_k, cal))
    }

    /// The verdict at one node from its empirical statistics and, when there is
    /// one, its particle cloud (else the non-Gaussian part is unavailable).
    pub fn evaluate(&self, stats: &NodeStats, cloud: Option<NodeCloud<'_>>) -> Result<Verdict> {
        self.evaluate_until(stats, cloud, &|| false)
    }

    /// [`Self::evaluate`], given up ([`Error::Stopped`]) as soon as `stop` says so
    /// within its one long computation, the keep-out ball probability of the
    /// surrogate (seconds near a close perilune on a loaded machine): what a caller
    /// that must stop in bounded time evaluates with. A verdict, when there is one,
    /// has the same bits.
    pub fn evaluate_until(
        &self,
        stats: &NodeStats,
        cloud: Option<NodeCloud<'_>>,
        stop: &(dyn Fn() -> bool + Sync),
    ) -> Result<Verdict> {
        let k = stats.k;
        let nd = self.local(k).ok_or_else(|| {
            Error::input(
                "node stats `k`",
                format!(
                    "node index {k} out of range (plan has nodes {}..{})",
                    self.first,
                    self.first + self.nodes.len() - 1
                ),
            )
        })?;
        let local = k - self.first;
        let field = |f: &str| format!("node stats `{f}` at node {k}");
        if stats.count <= crate::linalg::N as u64 {
            return Err(Error::input(
                field("count"),
                format!(
                    "{} particles; need more than {} for a nonsingular covariance",
                    stats.count,
                    crate::linalg::N
                ),
            ));
        }
        if let Some(i) = stats.mean.iter().position(|v| !v.is_finite()) {
            return Err(Error::input(
                field("mean"),
                format!("component {i} = {} is not finite", stats.mean[i]),
            ));
        }
        let chol_mc = spd_cholesky(&field("cov"), &stats.cov)?;
        for (name, v) in [
            ("violations_ball", stats.violations_ball),
            ("violations_halfspace", stats.violations_halfspace),
        ] {
            if v > stats.count {
                return Err(Error::input(
                    field(name),
                    format!("{v} exceeds count {}", stats.count),
                ));
            }
        }

        let null = self.null_summary(stats.count)?;
        let kld_surrogate = gaussian_kld_chol(&stats.mean, &chol_mc, &nd.mean, &nd.chol);

        let g = self.gammas.len();
        let kld_bound: Vec<f64> = (0..g).map(|i| self.bounds.euler[i][local]).collect();
        let kld_bound_fine: Vec<f64> = (0..g).map(|i| self.bounds.fine[i][local]).collect();

        let mr_mc = position(&stats.mean);
        let p_mc = prr(&(0.5 * (stats.cov + stats.cov.transpose())));
        let surrogate_ball =
            ball_probability_until(&mr_mc, &p_mc, &nd.keepout.center, nd.keepout.radius, stop)
                .map_err(|e| match e {
                    Error::Stopped { .. } => e.context(format!("the verdict at node {k}")),
                    e => Error::input(field("cov"), e.to_string()),
                })?;
        let risk_empirical = stats.violations_ball as f64 / stats.count as f64;
        let ci = wilson_interval(stats.violations_ball, stats.count, self.false_alarm)?;

        let mut flags = Vec::new();
        let min_bound = kld_bound.iter().copied().fold(f64::INFINITY, f64::min);
        if crate::entropy::gaussian::exceeds_beyond_noise(kld_surrogate, min_bound, null.quantile) {
            flags.push(Flag::SurrogateExceedsBound);
        }
        let nominal = nd.nominal_ball.p;
        let max_robust = nd.robust_ball.iter().map(|r| r.bound).fold(0.0, f64::max);
        if nominal <= self.tolerance && max_robust > self.tolerance {
            flags.push(Flag::RobustBoundExceedsTolerance);
        }
        if nominal > self.tolerance {
            flags.push(Flag::NominalExceedsTolerance);
        }
        let noise_ceiling = robust_bound_ln(nd.nominal_ball.ln_p, null.quantile)?.bound;
        if surrogate_ball.p > noise_ceiling {
            flags.push(Flag::SurrogateRiskExceedsNominal);
        }
        if ci[0] > nominal {
            flags.push(Flag::EmpiricalRiskExceedsNominal);
        }
        if ci[0] > self.tolerance {
            flags.push(Flag::EmpiricalExceedsTolerance);
        }

        let mut v = Verdict {
            k,
            t_tu: nd.t,
            kld_bound,
            kld_bound_fine,
            kld_surrogate,
            kld_floor: null.floor,
            kld_threshold: null.quantile,
            kld_nongaussian: None,
            kld_nongaussian_se: None,
            kld_truth_estimate: None,
            kld_truth_estimate_se: None,
            kld_nongaussian_error: None,
            kld_nongaussian_calibration: None,
            risk_nominal_halfspace: nd.nominal_halfspace.p,
            risk_nominal_ball: nominal,
            risk_surrogate_ball: surrogate_ball.p,
            risk_empirical,
            risk_empirical_ci: ci,
            risk_bound_ball: nd.robust_ball.iter().map(|r| r.bound).collect(),
            lambda_star_ball: nd.robust_ball.iter().map(|r| r.lambda_star).collect(),
            risk_bound_halfspace: nd.robust_halfspace.iter().map(|r| r.bound).collect(),
            lambda_star_halfspace: nd.robust_halfspace.iter().map(|r| r.lambda_star).collect(),
            flags,
            plan_version: self.version,
            replan: (local == 0 && self.version > 0)
                .then(|| self.reason.clone())
                .flatten(),
        };
        let ng = cloud.and_then(|c| self.non_gaussian(k, &c));
        self.attach_non_gaussian(&mut v, stats.count, ng)?;
        Ok(v)
    }

    /// Complete a verdict made without a cloud (`evaluate(stats, None)`) with the
    /// k-NN estimate of its node, computed elsewhere (`non_gaussian`, e.g. on a worker
    /// thread): the non-Gaussian fields, the truth estimate and its two flags.
    /// `count` is the node's particle count (its statistics'); `None` leaves the
    /// estimate unavailable, an error is recorded in `kld_nongaussian_error`.
    pub fn attach_non_gaussian(
        &self,
        v: &mut Verdict,
        count: u64,
        ng: Option<Result<NonGaussian>>,
    ) -> Result<()> {
        let (ng, ng_error) = match ng {
            Some(Ok(j)) => (Some(j), None),
            Some(Err(e)) => (None, Some(e.to_string())),
            None => (None, None),
        };
        let null = self.null_summary(count)?;
        let kld_surrogate = v.kld_surrogate;
        let min_bound = v.kld_bound.iter().copied().fold(f64::INFINITY, f64::min);
        let flags = &mut v.flags;
        flags.retain(|f| !matches!(f, Flag::TruthEstimateExceedsBound | Flag::BoundNearlyTight));
        let mut truth = None;
        if let Some(j) = &ng {
            let t = j.t_quantile(0.5 * self.false_alarm)?;
            let z = crate::risk::normal::upper_quantile(0.5 * self.false_alarm);
            let est = kld_surrogate + j.kld;
            let lower = (kld_surrogate - null.quantile_half) + (j.kld - t * j.se);
            let upper = (kld_surrogate + z * null.sd) + (j.kld + t * j.se);
            if lower > min_bound {
                flags.push(Flag::TruthEstimateExceedsBound);
            }
            if upper >= self.tight_fraction * min_bound {
                flags.push(Flag::BoundNearlyTight);
            }
            truth = Some((est, j.se.hypot(null.sd)));
        }
        v.kld_nongaussian = ng.map(|j| j.kld);
        v.kld_nongaussian_se = ng.map(|j| j.se);
        v.kld_truth_estimate = truth.map(|t| t.0);
        v.kld_truth_estimate_se = truth.map(|t| t.1);
        v.kld_nongaussian_error = ng_error;
        v.kld_nongaussian_calibration = ng.map(|j| j.kind.name().to_string());
        Ok(())
    }

    /// The tangent half-space at node k (None where undefined).
    pub fn tangent_halfspace(&self, k: usize) -> Option<HalfSpace> {
        self.local(k).and_then(|n| n.tangent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::entropy::bound::tests::{synthetic_plan, PAPER};
    use crate::linalg::Mat6;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// A chaser 1500 km from the reference (in-plane normal) at node 127, the gap
    /// growing by 300 km per node away from it.
    fn chaser(plan: &Plan, lu_km: f64) -> Vec<Vec3> {
        plan.nodes
            .iter()
            .map(|nd| {
                let v = Vec3::new(nd.mean[3], nd.mean[4], 0.0);
                let nrm = Vec3::z().cross(&v).normalize();
                let gap = 1500.0 + 300.0 * (nd.k as f64 - 127.0).abs();
                position(&nd.mean) + nrm * gap / lu_km
            })
            .collect()
    }

    /// Empirical statistics of `n` draws from N(mean + shift, scale * P) at node k.
    fn draw_stats(
        m: &Monitor,
        plan: &Plan,
        k: usize,
        n: usize,
        shift: &Vec6,
        scale: f64,
        seed: u64,
    ) -> NodeStats {
        let nd = &plan.nodes[k];
        let l = (nd.cov * scale).cholesky().unwrap().l();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let xs: Vec<Vec6> = (0..n)
            .map(|_| nd.mean + shift + l * Vec6::from_fn(|_, _| StandardNormal.sample(&mut rng)))
            .collect();
        stats_of(m, k, &xs)
    }

    /// A node's statistics from its particles.
    fn stats_of(m: &Monitor, k: usize, xs: &[Vec6]) -> NodeStats {
        let n = xs.len();
        let ko = m.keepout(k).unwrap();
        let hs = m.tangent_halfspace(k).unwrap();
        let mean = xs.iter().fold(Vec6::zeros(), |a, x| a + x) / n as f64;
        let cov = xs.iter().fold(Mat6::zeros(), |a, x| {
            a + (x - mean) * (x - mean).transpose()
        }) / (n - 1) as f64;
        let vb = xs.iter().filter(|x| ko.violates_ball(&position(x))).count() as u64;
        let vh = xs.iter().filter(|x| hs.violates(&position(x))).count() as u64;
        NodeStats {
            k,
            count: n as u64,
            mean,
            cov,
            violations_ball: vb,
            violations_halfspace: vh,
        }
    }

    const SAMPLING_FLAGS: [Flag; 4] = [
        Flag::SurrogateExceedsBound,
        Flag::SurrogateRiskExceedsNominal,
        Flag::EmpiricalRiskExceedsNominal,
        Flag::EmpiricalExceedsTolerance,
    ];

    fn all_finite(v: &Verdict) -> bool {
        let mut xs = vec![
            v.t_tu,
            v.kld_surrogate,
            v.kld_floor,
            v.kld_threshold,
            v.risk_nominal_halfspace,
            v.risk_nominal_ball,
            v.risk_surrogate_ball,
            v.risk_empirical,
            v.risk_empirical_ci[0],
            v.risk_empirical_ci[1],
        ];
        xs.extend(&v.kld_bound);
        xs.extend(&v.kld_bound_fine);
        xs.extend(&v.risk_bound_ball);
        xs.extend(&v.risk_bound_halfspace);
        xs.extend(v.lambda_star_ball.iter().flatten());
        xs.iter().all(|x| x.is_finite())
    }

    fn setup(keep_out_km: f64) -> (Scenario, Plan, Monitor) {
        let mut sc = Scenario::from_toml(PAPER, "paper").unwrap();
        sc.chaser.keep_out_km = keep_out_km;
        let plan = synthetic_plan(&sc, 150);
        let ch = chaser(&plan, sc.units().lu_km);
        let m = Monitor::new(&plan, &sc, &ch).unwrap();
        (sc, plan, m)
    }

    #[test]
    fn exact_samples_raise_no_more_flags_than_the_false_alarm_rate() {
        // Keep-out radius 600 km so the ball risks near the conjunction are sizeable
        // (~1e-2) and the risk flags are exercised, not vacuous.
        let (sc, plan, m) = setup(600.0);
        let mut sampling_flags = 0;
        let mut max_ball: f64 = 0.0;
        for k in 0..plan.nodes.len() {
            let st = draw_stats(&m, &plan, k, 4000, &Vec6::zeros(), 1.0, 1000 + k as u64);
            let v = m.evaluate(&st, None).unwrap();
            assert!(all_finite(&v), "node {k}: {v:?}");
            assert_eq!(v.kld_bound.len(), sc.risk.gammas.len());
            sampling_flags += v
                .flags
                .iter()
                .filter(|f| SAMPLING_FLAGS.contains(f))
                .count();
            max_ball = max_ball.max(v.risk_nominal_ball);
            // The robust bound dominates the nominal risk; the surrogate is near its floor.
            assert!(v.risk_bound_ball.iter().all(|&b| b >= v.risk_nominal_ball));
            assert!(
                v.kld_surrogate < v.kld_threshold + v.kld_bound[0] + 1e-3 || !v.flags.is_empty()
            );
        }
        assert!(
            max_ball > 1e-3,
            "the test should probe a non-trivial risk, got {max_ball}"
        );
        // 150 nodes x 4 sampling flags at alpha = 1e-3 (or less): expected < 0.6.
        assert!(
            sampling_flags <= 3,
            "{sampling_flags} sampling flags on exact samples"
        );
    }

    #[test]
    fn shifted_samples_are_flagged() {
        let (sc, plan, m) = setup(600.0);
        let lu = sc.units().lu_km;
        let mut flagged_kld = 0;
        let mut flagged_risk = 0;
        let ks: std::collections::BTreeSet<usize> =
            (0..plan.nodes.len()).step_by(5).chain(120..135).collect();
        for &k in &ks {
            // Shift 900 km toward the chaser, covariance inflated by 1.3.
            let nd = &plan.nodes[k];
            let to_chaser =
                (m.keepout(k).unwrap().center - position(&nd.mean)).normalize() * 900.0 / lu;
            let shift = Vec6::new(to_chaser[0], to_chaser[1], to_chaser[2], 0.0, 0.0, 0.0);
            let st = draw_stats(&m, &plan, k, 4000, &shift, 1.3, 5000 + k as u64);
            let v = m.evaluate(&st, None).unwrap();
            assert!(all_finite(&v));
            flagged_kld += v.flags.contains(&Flag::SurrogateExceedsBound) as usize;
            if (125..=129).contains(&k) {
                assert!(
                    v.risk_surrogate_ball > v.risk_nominal_ball
                        && v.risk_empirical > v.risk_nominal_ball,
                    "{v:?}"
                );
                flagged_risk += (v.flags.contains(&Flag::SurrogateRiskExceedsNominal)
                    && v.flags.contains(&Flag::EmpiricalRiskExceedsNominal))
                    as usize;
            }
        }
        assert_eq!(
            flagged_kld,
            ks.len(),
            "every shifted node exceeds the bound"
        );
        assert_eq!(flagged_risk, 5);
    }

    /// `n` particles at node k with the plan's moments and independent unit-variance
    /// coordinates from `coord` (before the plan's Cholesky factor).
    fn draw_cloud(
        plan: &Plan,
        k: usize,
        n: usize,
        seed: u64,
        coord: fn(&mut Xoshiro256PlusPlus) -> f64,
    ) -> Vec<Vec6> {
        let nd = &plan.nodes[k];
        let l = nd.cov.cholesky().unwrap().l();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..n)
            .map(|_| nd.mean + l * Vec6::from_fn(|_, _| coord(&mut rng)))
            .collect()
    }

    fn gauss(r: &mut Xoshiro256PlusPlus) -> f64 {
        StandardNormal.sample(r)
    }

    fn laplace(r: &mut Xoshiro256PlusPlus) -> f64 {
        use rand::RngExt;
        let u: f64 = r.random::<f64>() - 0.5;
        -std::f64::consts::FRAC_1_SQRT_2 * u.signum() * (1.0 - 2.0 * u.abs()).ln()
    }

    #[test]
    fn clouds_give_the_truth_estimate_and_its_flags() {
        let (_, plan, m) = setup(100.0);
        // Exact Gaussian clouds: the truth estimate is surrogate + J, J within its
        // noise, and the truth never exceeds the bound beyond noise; the bound is
        // nearly tight at node 0 (bound 0: no margin can be shown).
        let mut z = Vec::new();
        for k in (0..plan.nodes.len()).step_by(15) {
            let xs = draw_cloud(&plan, k, 1200, 77 + k as u64, gauss);
            let st = stats_of(&m, k, &xs);
            let cloud = NodeCloud {
                states: &xs,
                twin: None,
            };
            let v = m.evaluate(&st, Some(cloud)).unwrap();
            let (j, se) = (v.kld_nongaussian.unwrap(), v.kld_nongaussian_se.unwrap());
            let t = v.kld_truth_estimate.unwrap();
            assert!((t - (v.kld_surrogate + j)).abs() < 1e-15);
            let sd = m.null_summary(1200).unwrap().sd;
            assert!((v.kld_truth_estimate_se.unwrap() - se.hypot(sd)).abs() < 1e-15);
            assert!(!v.flags.contains(&Flag::TruthEstimateExceedsBound), "{v:?}");
            assert_eq!(v.kld_nongaussian_error, None);
            assert_eq!(v.kld_nongaussian_calibration.as_deref(), Some("table"));
            if k == 0 {
                assert!(v.flags.contains(&Flag::BoundNearlyTight));
            }
            z.push(j / se);
        }
        // Ten estimates: |J / se| beyond the t_7 0.1% point (5.4) would be a fault.
        assert!(z.iter().all(|z| z.abs() < 5.4), "{z:?}");
        // A Laplace cloud with the plan's moments (J = 0.434) where the bound is
        // small: the surrogate sees nothing, the truth estimate exceeds the bound.
        let k = 20;
        let xs = draw_cloud(&plan, k, 2000, 5, laplace);
        let st = stats_of(&m, k, &xs);
        let v = m
            .evaluate(
                &st,
                Some(NodeCloud {
                    states: &xs,
                    twin: None,
                }),
            )
            .unwrap();
        assert!(!v.flags.contains(&Flag::SurrogateExceedsBound), "{v:?}");
        assert!(v.kld_nongaussian.unwrap() > 0.3, "{v:?}");
        assert!(v.flags.contains(&Flag::TruthEstimateExceedsBound), "{v:?}");
        assert!(v.flags.contains(&Flag::BoundNearlyTight), "{v:?}");
        // With a twin of the same size the twin calibrates it, and says so.
        let tw = draw_cloud(&plan, k, 2000, 5, gauss);
        let with_twin = m
            .evaluate(
                &st,
                Some(NodeCloud {
                    states: &xs,
                    twin: Some(&tw),
                }),
            )
            .unwrap();
        assert!(with_twin.kld_nongaussian.is_some(), "{with_twin:?}");
        assert_eq!(
            with_twin.kld_nongaussian_calibration.as_deref(),
            Some("twin")
        );
        // The same verdict in two steps (the estimate made elsewhere, then attached),
        // as the monitor process does; attaching nothing takes the estimate away again.
        let nc = NodeCloud {
            states: &xs,
            twin: None,
        };
        let mut two = m.evaluate(&st, None).unwrap();
        m.attach_non_gaussian(&mut two, st.count, m.non_gaussian(st.k, &nc))
            .unwrap();
        assert_eq!(two, v);
        m.attach_non_gaussian(&mut two, st.count, None).unwrap();
        assert_eq!(two, m.evaluate(&st, None).unwrap());
        // No cloud: unavailable, never zero, no message.
        let v = m.evaluate(&st, None).unwrap();
        assert_eq!(
            (
                v.kld_nongaussian,
                v.kld_truth_estimate,
                v.kld_nongaussian_error.clone(),
                v.kld_nongaussian_calibration.clone()
            ),
            (None, None, None, None)
        );
        assert!(!v.flags.contains(&Flag::TruthEstimateExceedsBound));
        assert!(!v.flags.contains(&Flag::BoundNearlyTight));
        // A bad cloud: the verdict stands, the estimate is unavailable with the reason.
        let mut bad = xs.clone();
        bad[33][4] = f64::NAN;
        let v = m
            .evaluate(
                &st,
                Some(NodeCloud {
                    states: &bad,
                    twin: None,
                }),
            )
            .unwrap();
        assert_eq!(
            (v.kld_nongaussian, v.kld_nongaussian_calibration.clone()),
            (None, None)
        );
        let e = v.kld_nongaussian_error.unwrap();
        assert!(e.contains("node 20") && e.contains("particle 33"), "{e}");
        let v = m
            .evaluate(
                &st,
                Some(NodeCloud {
                    states: &xs[..20],
                    twin: None,
                }),
            )
            .unwrap();
        assert!(v.kld_nongaussian_error.unwrap().contains("20 particles"));
        let v = m
            .evaluate(
                &st,
                Some(NodeCloud {
                    states: &xs,
                    twin: Some(&xs[..100]),
                }),
            )
            .unwrap();
        assert!(v.kld_nongaussian_error.unwrap().contains("Gaussian twin"));
        // The scenario can turn the estimate off.
        let mut sc = Scenario::from_toml(PAPER, "paper").unwrap();
        sc.monitor.knn_points = 0;
        let ch: Vec<Vec3> = (0..plan.nodes.len())
            .map(|i| m.keepout(i).unwrap().center)
            .collect();
        let off = Monitor::new(&plan, &sc, &ch).unwrap();
        let v = off
            .evaluate(
                &st,
                Some(NodeCloud {
                    states: &xs,
                    twin: None,
                }),
            )
            .unwrap();
        assert_eq!((v.kld_nongaussian, v.kld_nongaussian_error), (None, None));
    }

    #[test]
    fn bad_stats_are_errors_naming_field_and_node() {
        let (_, plan, m) = setup(100.0);
        let good = draw_stats(&m, &plan, 3, 500, &Vec6::zeros(), 1.0, 1);
        assert!(m.evaluate(&good, None).is_ok());
        let cases: Vec<(NodeStats, &str)> = vec![
            (
                NodeStats {
                    k: 150,
                    ..good.clone()
                },
                "`k`",
            ),
            (
                NodeStats {
                    count: 1,
                    ..good.clone()
                },
                "`count` at node 3",
            ),
            (
                NodeStats {
                    violations_ball: 501,
                    ..good.clone()
                },
                "`violations_ball` at node 3",
            ),
            (
                NodeStats {
                    violations_halfspace: 501,
                    ..good.clone()
                },
                "`violations_halfspace` at node 3",
            ),
            (
                {
                    let mut s = good.clone();
                    s.mean[4] = f64::NAN;
                    s
                },
                "`mean` at node 3",
            ),
            (
                {
                    let mut s = good.clone();
                    s.cov[(1, 2)] *= 1.1;
                    s
                },
                "`cov` at node 3",
            ),
            (
                {
                    let mut s = good.clone();
                    s.cov[(0, 0)] = -1.0;
                    s
                },
                "`cov` at node 3",
            ),
            (
                {
                    let mut s = good.clone();
                    s.cov[(5, 5)] = f64::INFINITY;
                    s
                },
                "`cov` at node 3",
            ),
        ];
        for (st, want) in cases {
            let e = m.evaluate(&st, None).unwrap_err().to_string();
            assert!(e.contains(want), "`{e}` does not name {want}");
        }
        // Chaser list of the wrong length.
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        assert!(Monitor::new(&plan, &sc, &[Vec3::zeros(); 3]).is_err());
    }

    /// A re-plan's monitor restarted from the whole plan's own bound at node f is the
    /// whole monitor from f on: the Euler recursion restarted from its own value
    /// gives the same numbers, per gamma; the nodes keep their whole-horizon index,
    /// and one before f is refused.
    #[test]
    fn a_tail_monitor_restarted_from_the_bound_continues_it() {
        let mut sc = Scenario::from_toml(PAPER, "paper").unwrap();
        sc.set_nodes(30);
        let plan = crate::steering::planner::plan(&sc).unwrap();
        let whole = Monitor::new(&plan, &sc, &plan.chaser_positions()).unwrap();
        let f = 11;
        let mut tail = plan.clone();
        tail.nodes.drain(..f);
        let chaser = plan.chaser_positions()[f..].to_vec();
        for (g, &gamma) in sc.risk.gammas.clone().iter().enumerate() {
            let mut one = sc.clone();
            one.risk.gammas = vec![gamma];
            let r0 = whole.bounds().euler[g][f];
            let m = Monitor::tail(&tail, &one, &chaser, r0).unwrap();
            assert_eq!(m.first_node(), f);
            assert_eq!(m.len(), 30 - f);
            for (k, nd) in plan.nodes.iter().enumerate().skip(f) {
                let stats = NodeStats {
                    k,
                    count: 4000,
                    mean: nd.mean,
                    cov: nd.cov,
                    violations_ball: 3,
                    violations_halfspace: 5,
                };
                let (a, b) = (
                    m.evaluate(&stats, None).unwrap(),
                    whole.evaluate(&stats, None).unwrap(),
                );
                assert_eq!(a.k, k);
                assert_eq!(a.t_tu, b.t_tu);
                assert_eq!(a.kld_bound[0], b.kld_bound[g], "node {k} gamma {gamma}");
                assert_eq!(a.risk_bound_halfspace[0], b.risk_bound_halfspace[g]);
                assert_eq!(a.risk_nominal_ball, b.risk_nominal_ball);
                assert_eq!(a.kld_surrogate, b.kld_surrogate);
                assert_eq!(m.keepout(k), whole.keepout(k));
            }
            let mut early = NodeStats {
                k: f - 1,
                count: 4000,
                mean: plan.nodes[f - 1].mean,
                cov: plan.nodes[f - 1].cov,
                violations_ball: 0,
                violations_halfspace: 0,
            };
            let e = m.evaluate(&early, None).unwrap_err().to_string();
            assert!(e.contains("out of range") && e.contains("11..29"), "{e}");
            early.k = 30;
            assert!(m.evaluate(&early, None).is_err());
        }
        // A larger restart raises every later bound.
        let m0 = Monitor::tail(&tail, &sc, &chaser, 0.0).unwrap();
        let m1 = Monitor::tail(&tail, &sc, &chaser, 0.5).unwrap();
        for g in 0..sc.risk.gammas.len() {
            assert_eq!(m1.bounds().euler[g][0], 0.5);
            assert!((0..30 - f).all(|i| m1.bounds().euler[g][i] > m0.bounds().euler[g][i]));
        }
    }
}
