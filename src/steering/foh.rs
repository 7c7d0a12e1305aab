//! First-order-hold discretization of the linearized dynamics along the reference
//! (SPEC 4, [eqn:covariance_evolution]).
//!
//! Per interval k: x_{k+1} = A_k x_k + B_k^- u_k + B_k^+ u_{k+1} + w_k, w_k ~ N(0, Q_k),
//! with the control interpolated linearly between the node values u_k and u_{k+1}.

use crate::linalg::{Mat6, Mat63};

/// The FOH matrices of one interval [t_k, t_{k+1}].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FohInterval {
    /// t_{k+1} - t_k, TU.
    pub dt: f64,
    /// A_k = Phi(t_{k+1}, t_k).
    pub a: Mat6,
    /// B_k^- = ∫ ((t_{k+1} - τ)/dt) Phi(t_{k+1}, τ) B dτ.
    pub bm: Mat63,
    /// B_k^+ = ∫ ((τ - t_k)/dt) Phi(t_{k+1}, τ) B dτ.
    pub bp: Mat63,
    /// Q_k = ∫ Phi(t_{k+1}, τ) G G^T Phi(t_{k+1}, τ)^T dτ.
    pub q: Mat6,
}
