//! The monitor's verdict for one node (SPEC 6 to 8): relative-entropy bounds per
//! gamma, the surrogate truth and its sampling floor, nominal / surrogate / empirical
//! risks, the distributionally robust risk bounds with their optimal lambda, and flags.

use serde::{Deserialize, Serialize};

/// Named conditions the monitor raises at a node.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Flag {
    /// The surrogate KLD exceeds the bound (for some gamma) beyond sampling noise.
    SurrogateExceedsBound,
    /// The nominal (Gaussian) risk meets the tolerance but the robust bound does not.
    RobustBoundExceedsTolerance,
    /// The nominal risk itself exceeds the tolerance.
    NominalExceedsTolerance,
    /// The surrogate-Gaussian risk exceeds the nominal one.
    SurrogateRiskExceedsNominal,
    /// The empirical violation fraction exceeds the nominal risk beyond its binomial
    /// confidence interval.
    EmpiricalRiskExceedsNominal,
    /// The empirical violation fraction exceeds the tolerance (beyond its interval).
    EmpiricalExceedsTolerance,
}

/// Everything the monitor concludes at one node. Vectors indexed "per gamma" follow
/// the scenario's gamma list. No field is ever NaN: an unusable input is an error
/// before a verdict is made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    pub k: usize,
    pub t_tu: f64,
    /// Relative-entropy bound per gamma, the paper's Euler-at-nodes integration.
    pub kld_bound: Vec<f64>,
    /// Relative-entropy bound per gamma, finer integration along P(t).
    pub kld_bound_fine: Vec<f64>,
    /// Gaussian KLD of the Monte Carlo moments from the reference (surrogate truth).
    pub kld_surrogate: f64,
    /// Expected value of the surrogate under exact sampling (its bias floor).
    pub kld_floor: f64,
    /// Level above which the surrogate is taken to exceed a bound: floor plus the
    /// (1 - false_alarm) quantile of the estimator's spread.
    pub kld_threshold: f64,
    /// Nominal risk of the tangent half-space under the reference.
    pub risk_nominal_halfspace: f64,
    /// Nominal risk of the keep-out ball (exact Gaussian ball probability).
    pub risk_nominal_ball: f64,
    /// Ball risk under N(mu_MC, P_MC).
    pub risk_surrogate_ball: f64,
    /// Fraction of particles inside the ball.
    pub risk_empirical: f64,
    /// Binomial confidence interval of the empirical fraction [low, high].
    pub risk_empirical_ci: [f64; 2],
    /// Robust ball-risk bound min(B(lambda*), 1) per gamma (radius: the Euler bound).
    pub risk_bound_ball: Vec<f64>,
    /// lambda* per gamma; None where infinite (no finite minimizer, bound = 1).
    pub lambda_star_ball: Vec<Option<f64>>,
    /// Robust half-space bound per gamma.
    pub risk_bound_halfspace: Vec<f64>,
    /// Conditions raised at this node.
    pub flags: Vec<Flag>,
}
