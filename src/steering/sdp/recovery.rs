//! From clarabel's solution vector back to a plan: each node's P_k, U_k, Y_k in the
//! scaled coordinates, the gains K_k = U_k P_k^-1, and the unscaled result.

use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat36, Mat6};
use crate::steering::sdp::layout::Layout;
use crate::steering::sdp::scaling::NodeScaling;
use crate::steering::sdp::{SolveFailure, Unusable};

/// The solution per node, k = 0..N-1, in the scaled coordinates.
pub(super) struct ScaledSolution {
    pub(super) p: Vec<Mat6>,
    pub(super) u: Vec<Mat36>,
    pub(super) y: Vec<Mat3>,
    pub(super) gains: Vec<Mat36>,
}

/// Read every node's (P_k, U_k, Y_k) from the variables `x` (the boundary covariances
/// `p0s`, `pns` are constants of the problem) and recover K_k = U_k P_k^-1.
pub(super) fn read_solution(
    layout: &Layout,
    x: &[f64],
    nodes: usize,
    p0s: &Mat6,
    pns: &Mat6,
    iterations: u32,
) -> Result<ScaledSolution> {
    let mut out = ScaledSolution {
        p: Vec::with_capacity(nodes),
        u: Vec::with_capacity(nodes),
        y: Vec::with_capacity(nodes),
        gains: Vec::with_capacity(nodes),
    };
    for k in 0..nodes {
        let fixed = if k == 0 {
            Some(p0s)
        } else if k == nodes - 1 {
            Some(pns)
        } else {
            None
        };
        let (pk, uk, yk) = layout.read(x, k, fixed);
        let chol = pk.cholesky().ok_or(Error::Solver(SolveFailure::Unusable {
            iterations,
            reason: Unusable::NotPositiveDefinite { k },
        }))?;
        // K = U P^-1  <=>  P K^T = U^T (P symmetric).
        let kk = chol.solve(&uk.transpose()).transpose();
        out.p.push(pk);
        out.u.push(uk);
        out.y.push(yk);
        out.gains.push(kk);
    }
    Ok(out)
}

/// The solution in normalized units: P = L P~ L^T, U = s_u U~ L^T, Y = s_u^2 Y~,
/// K = s_u K~ L^-1 (node by node); the boundary nodes are the inputs themselves, bit
/// for bit.
pub(super) fn unscale(
    scaled: &ScaledSolution,
    scaling: &NodeScaling,
    p0: &Mat6,
    pn: &Mat6,
) -> (Vec<Mat6>, Vec<Mat36>, Vec<Mat3>, Vec<Mat36>) {
    let mut p: Vec<Mat6> = scaled
        .p
        .iter()
        .enumerate()
        .map(|(k, pk)| scaling.cov_from_scaled(k, pk))
        .collect();
    let u = scaled
        .u
        .iter()
        .enumerate()
        .map(|(k, uk)| scaling.u_from_scaled(k, uk))
        .collect();
    let y = scaled
        .y
        .iter()
        .map(|yk| scaling.y_from_scaled(yk))
        .collect();
    let gains = scaled
        .gains
        .iter()
        .enumerate()
        .map(|(k, kk)| scaling.gain_from_scaled(k, kk))
        .collect();
    let last = p.len() - 1;
    p[0] = *p0;
    p[last] = *pn;
    (p, u, y, gains)
}
