//! Monte Carlo truth: particles from N(mu_0, P_0) through the nonlinear SDE (the
//! paper's (1) with the CR3BP drift (52)) under the plan's feedback (36),
//!
//! ```text
//! dx = [ f(x) + B K(t) (x - mu(t)) ] dt + G dW,   B = [0; I3],  G = [0; sigma_n I3],
//! ```
//!
//! with K(t) linear in time between the node gains and mu(t) the reference mean (LU,
//! VU, TU; sigma_n in LU/TU^(3/2)), and merge-able per-node statistics. Under the
//! dynamics linearized about the reference ([`Dynamics::Linearized`]) the particles
//! reproduce the planned covariances within sampling error plus the discretization
//! mismatch of [`crate::steering::closed_loop`] (a test checks it).
//!
//! - [`rng`]: per-particle random streams, a function of (seed, index) only,
//!   stepped a block of particles at a time;
//! - [`normal`]: standard normal deviates from those streams (a ziggurat
//!   vectorized over the particles);
//! - [`sde`]: the stochastic step (half kick, RK4 drift, half kick, then the
//!   noise terms the kicks miss: the bridge area and the second-order terms) on
//!   blocks of particles laid out to vectorize;
//! - [`sums`]: exact fixed-point moment sums that shards merge bit-identically;
//! - [`engine`]: the run, streaming each node's statistics as particles reach it;
//! - [`openloop`]: a zero-gain plan with the linearized covariance propagated by
//!   RK4, the reference against which the engine is checked and benchmarked.
//!
//! Usage: `run(&plan, &plan.chaser_positions(), scenario.keep_out_lu(),
//! &McConfig::from_scenario(&scenario), on_node, on_progress)` calls `on_node` with
//! each node's [`NodeReport`] (`stats`, exact `sums`, optional `snapshot`) in node
//! order as soon as the particles reach it, then `on_progress(done, total)`, and
//! returns a [`McSummary`]. Shards of one run
//! (`McConfig::shard`, on one machine or many) combine exactly with
//! [`merge_shards`] or [`NodeSums::merge`]; `NodeSums::stats` gives the merged moments.
//!
//! ```
//! use klguard::montecarlo::{run, McConfig};
//! use klguard::scenario::{PaperCase, Scenario};
//! let mut s = Scenario::paper(PaperCase::Sigma5e6);
//! s.set_nodes(12);
//! let plan = klguard::steering::planner::plan(&s)?;
//! let mut cfg = McConfig::from_scenario(&s);
//! cfg.particles = 300;
//! cfg.shard = 0..300;
//! let mut covs = Vec::new();
//! let summary = run(&plan, &plan.chaser_positions(), s.keep_out_lu(), &cfg,
//!     |node| covs.push(node.stats.cov), |_, _| {})?;
//! assert_eq!(covs.len(), 12);
//! // The start is sampled from the plan's P_0: each variance within 30 % for 300
//! // particles (the standard error of a sample variance is sqrt(2/299) ≈ 8 %).
//! for i in 0..6 {
//!     let ratio = covs[0][(i, i)] / plan.nodes[0].cov[(i, i)];
//!     assert!((ratio - 1.0).abs() < 0.3, "variance {i}: ratio {ratio}");
//! }
//! # let _ = summary;
//! # Ok::<(), klguard::Error>(())
//! ```

pub mod engine;
pub mod normal;
pub mod openloop;
pub mod rng;
pub mod sde;
pub mod stats;
pub mod sums;
pub mod twin;

pub use engine::{
    merge_shards, run, run_schedule, Cloud, Divergence, McConfig, McSummary, NodeReport, Segment,
};
pub use sde::Dynamics;
pub use stats::NodeStats;
pub use sums::NodeSums;
pub use twin::{twin_clouds, twin_clouds_each, twin_clouds_schedule};

#[cfg(test)]
mod deviate_tests;
#[cfg(test)]
mod resume_tests;
#[cfg(test)]
mod tests;
