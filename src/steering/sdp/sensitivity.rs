//! The determinacy of the planned covariances: the optimum of the SDP is
//! flat in P_k, so two interior-point solves that agree on the control energy to the
//! tolerance can still differ in P_k by orders of magnitude more, and the relative-entropy
//! bound (its rate, the paper's (35), is quadratic in P_k) moves with them. The plan therefore carries a measured
//! [`PSensitivity`]: the same problem solved a second time at a tighter tolerance
//! (in parallel with the plan's own solve) and the largest change of P_k between the
//! two.
//!
//! Measured on the scenarios (`cargo run --release --example sdp_tolerance`; see the
//! README): P_k converges by about a decade per decade of tolerance and stops moving
//! from 1e-10 on (1e-10 and 1e-11 end on the same iterate or within 1e-6), so the
//! change to the 1e-10 solve is the plan's own error in P_k.

use crate::linalg::Mat6;
use crate::steering::sdp::{Scaling, SdpSolution};
use crate::steering::PSensitivity;

/// Compare the plan's solution with one solved at `compared_tolerance`.
pub(super) fn measure(
    plan: &SdpSolution,
    tolerance: f64,
    compared: &SdpSolution,
    compared_tolerance: f64,
    diag: &Scaling,
) -> PSensitivity {
    let s = diag.state();
    let scaled = |p: &Mat6| Mat6::from_fn(|i, j| p[(i, j)] / (s[i] * s[j]));
    let (mut max_rel, mut node, mut max_white) = (0.0f64, 0usize, 0.0f64);
    for (k, (p, q)) in plan.p.iter().zip(&compared.p).enumerate() {
        let (ps, d) = (scaled(p), scaled(&(q - p)));
        let rel = d.norm() / ps.norm();
        if rel > max_rel {
            (max_rel, node) = (rel, k);
        }
        if let Some(c) = ps.cholesky() {
            // L^-1 D L^-T has the eigenvalues of P^-1/2 D P^-1/2.
            let li = c.l().try_inverse().unwrap_or_else(Mat6::zeros);
            let w = li * d * li.transpose();
            let w = 0.5 * (w + w.transpose());
            max_white = max_white.max(w.symmetric_eigenvalues().amax());
        }
    }
    let (j, jc) = (plan.summary.objective, compared.summary.objective);
    PSensitivity {
        tolerance,
        compared_tolerance,
        max_rel_change: max_rel,
        node,
        max_whitened_change: max_white,
        objective_rel_change: (jc - j).abs() / j.abs().max(f64::MIN_POSITIVE),
    }
}
