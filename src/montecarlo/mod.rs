//! Monte Carlo truth (SPEC 9): particles from N(mu0, P0) through the nonlinear SDE
//! under the plan's feedback, with merge-able per-node statistics.

pub mod stats;

pub use stats::NodeStats;
