//! Monte Carlo truth (SPEC 9): particles from N(mu0, P0) through the nonlinear SDE
//! under the plan's feedback, with merge-able per-node statistics.
//!
//! - [`rng`]: per-particle random streams, a function of (seed, index) only;
//! - [`sde`]: the stochastic step (half kick, RK4 drift, half kick) on blocks of
//!   particles laid out to vectorize;
//! - [`sums`]: exact fixed-point moment sums that shards merge bit-identically;
//! - [`engine`]: the run, streaming each node's statistics as particles reach it;
//! - [`openloop`]: a zero-gain plan with the linearized covariance propagated by
//!   RK4, the reference against which the engine is checked and benchmarked.
//!
//! Usage: `run(&plan, &chaser, r_min, &McConfig::new(4000, seed), on_node, on_progress)`
//! calls `on_node` with each node's [`NodeReport`] (`stats`, exact `sums`, optional
//! `snapshot`) in node order as soon as the particles reach it, then
//! `on_progress(done, total)`, and returns a [`McSummary`]. Shards of one run
//! (`McConfig::shard`, on one machine or many) combine exactly with
//! [`merge_shards`] or [`NodeSums::merge`]; `NodeSums::stats` gives the merged moments.

pub mod engine;
pub mod openloop;
pub mod rng;
pub mod sde;
pub mod stats;
pub mod sums;

pub use engine::{merge_shards, run, Cloud, Divergence, McConfig, McSummary, NodeReport};
pub use sde::Dynamics;
pub use stats::NodeStats;
pub use sums::NodeSums;

#[cfg(test)]
mod tests;
