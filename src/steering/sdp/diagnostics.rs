//! How good a solved SDP is: the relaxation gap of Y_k >= U_k P_k^-1 U_k^T and the
//! consistency of the recovered gains with the exact (non-convex) FOH covariance
//! recursion (the paper's (40), whose B_k^- K_k P_k A_k should read
//! B_k^- K_k P_k A_k^T):
//!
//!   (I - B+ K_{k+1}) P_{k+1} (I - B+ K_{k+1})^T = (A + B- K_k) P_k (A + B- K_k)^T + Q.
//!
//! Both use Frobenius norms. The gap is invariant to the scalings; the consistency is
//! measured in the scaled coordinates, where position and velocity count in units of
//! their own sigma.

use crate::error::{Error, Result};
use crate::linalg::Mat6;
use crate::steering::sdp::recovery::ScaledSolution;
use crate::steering::sdp::scaling::Scaled;
use crate::steering::sdp::{SolveFailure, Unusable};

fn frob_rel(num: f64, den: f64) -> f64 {
    if num == 0.0 {
        0.0
    } else {
        num / den.max(f64::MIN_POSITIVE)
    }
}

/// max_k ||Y_k - U_k P_k^-1 U_k^T|| / ||Y_k||.
pub(super) fn relaxation_gap(sol: &ScaledSolution) -> f64 {
    sol.y
        .iter()
        .zip(&sol.gains)
        .zip(&sol.u)
        .map(|((y, k), u)| frob_rel((y - k * u.transpose()).norm(), y.norm()))
        .fold(0.0, f64::max)
}

/// Push the recovered gains through the exact recursion from P0* and return
/// max_k ||P_k(recursion) - P_k(SDP)|| / ||P_k(SDP)||.
pub(super) fn recursion_consistency(
    scaled: &[Scaled],
    sol: &ScaledSolution,
    p0s: &Mat6,
    iterations: u32,
) -> Result<f64> {
    let mut consistency: f64 = 0.0;
    let mut prec = *p0s;
    let ks = &sol.gains;
    for (k, iv) in scaled.iter().enumerate() {
        let acl = iv.a + iv.bm * ks[k];
        let rhs = acl * prec * acl.transpose() + iv.q;
        let lhs = Mat6::identity() - iv.bp * ks[k + 1];
        let inv = lhs
            .try_inverse()
            .ok_or(Error::Solver(SolveFailure::Unusable {
                iterations,
                reason: Unusable::SingularGainRecursion { k: k + 1 },
            }))?;
        prec = inv * rhs * inv.transpose();
        prec = 0.5 * (prec + prec.transpose());
        consistency = consistency.max(frob_rel((prec - sol.p[k + 1]).norm(), sol.p[k + 1].norm()));
    }
    Ok(consistency)
}
