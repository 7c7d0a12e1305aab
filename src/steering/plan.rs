//! The plan: what guidance publishes (SPEC 3 to 5) — per node the time, reference
//! mean, planned covariance and feedback gain — with the summaries of the orbit
//! correction and of the SDP solve. All in normalized units.

use serde::{Deserialize, Serialize};

use crate::linalg::{flatvec, rowmajor, Mat36, Mat6, Vec6};
use crate::units::Units;

/// One reference node.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanNode {
    /// Node index, 0..N-1.
    pub k: usize,
    /// Time, TU.
    #[serde(rename = "t_tu")]
    pub t: f64,
    /// Reference mean (on the corrected orbit).
    #[serde(with = "flatvec")]
    pub mean: Vec6,
    /// Planned covariance P_k (row-major in JSON).
    #[serde(with = "rowmajor")]
    pub cov: Mat6,
    /// Feedback gain K_k = U_k P_k^-1: control u = K_k (x - mean) (row-major 3x6).
    #[serde(with = "rowmajor")]
    pub gain: Mat36,
}

/// The reference orbit's correction (SPEC 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OrbitSummary {
    /// Corrected initial state.
    pub x0: [f64; 6],
    /// Corrected initial vy.
    pub vy0: f64,
    /// Corrected period, TU.
    pub period_tu: f64,
    /// |x(T) - x(0)| of the published (rounded) state and period.
    pub closure_error_uncorrected: f64,
    /// |x(T) - x(0)| after correction.
    pub closure_error: f64,
    /// Jacobi constant of the corrected orbit.
    pub jacobi: f64,
}

/// The SDP solve (SPEC 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SdpSummary {
    /// Solver status ("Solved" on success).
    pub status: String,
    pub iterations: u32,
    /// Expected control energy, normalized units.
    pub objective: f64,
    /// max_k ||Y_k - U_k P_k^-1 U_k^T|| / ||Y_k||.
    pub relaxation_gap: f64,
    /// max_k ||P_k(recursion) - P_k(SDP)|| / ||P_k(SDP)||.
    pub recursion_consistency: f64,
    pub solve_seconds: f64,
}

/// A complete plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub units: Units,
    /// CR3BP mass parameter.
    pub mu: f64,
    /// Diffusion intensity, normalized units (velocity random walk).
    pub sigma_n: f64,
    pub orbit: OrbitSummary,
    pub sdp: SdpSummary,
    pub nodes: Vec<PlanNode>,
}

impl Plan {
    /// Compact binary form (bincode, standard configuration) for the other processes.
    pub fn to_bincode(&self) -> Vec<u8> {
        bincode::serde::encode_to_vec(self, bincode::config::standard())
            .expect("a plan of finite numbers always encodes")
    }

    /// Decode the binary form.
    pub fn from_bincode(bytes: &[u8]) -> crate::error::Result<Self> {
        bincode::serde::decode_from_slice(bytes, bincode::config::standard())
            .map(|(p, _)| p)
            .map_err(|e| crate::error::Error::input("plan (bincode)", e.to_string()))
    }
}
