//! Per-node empirical statistics of the particles (the sample mean and unbiased
//! covariance of the paper's Sec. VI-B, and violation counts): what the truth side
//! reports for each node, whoever computed it (our Monte Carlo or an external
//! simulator).

use serde::{Deserialize, Serialize};

use crate::linalg::{flatvec, rowmajor, Mat6, Vec6};

/// The empirical moments and constraint-violation counts at one node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeStats {
    /// Node index, 0..N-1.
    pub k: usize,
    /// Number of particles that reached the node.
    pub count: u64,
    /// Sample mean.
    #[serde(with = "flatvec")]
    pub mean: Vec6,
    /// Unbiased sample covariance (divisor count - 1).
    #[serde(with = "rowmajor")]
    pub cov: Mat6,
    /// Particles inside the keep-out sphere (||r - r_c|| <= r_min).
    pub violations_ball: u64,
    /// Particles beyond the tangent half-space of the keep-out sphere.
    pub violations_halfspace: u64,
}
