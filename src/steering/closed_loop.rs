//! The covariance that the causal realization of a plan produces (the Monte Carlo's
//! feedback, [`crate::montecarlo`]): under the
//! dynamics linearized about the reference, with the control u(t) = K(t) (x(t) - mu(t))
//! and K(t) linear in time between the node gains, the covariance obeys the
//! closed-loop Lyapunov equation
//!
//! ```text
//! dP/dt = (A(mu(t)) + B K(t)) P + P (A(mu(t)) + B K(t))^T + G G^T,
//! ```
//!
//! with mu(t) the uncontrolled CR3BP flow (the paper's (37)-(38) with K(t)). The SDP's
//! P_k (the paper's (47)) assume instead the
//! first-order-hold control, interpolated between the node values u_k = K_k (x_k - mu_k),
//! which uses x at the interval's end and so cannot be realized causally; the two
//! covariances differ by a discretization mismatch that [`relative_mismatch`] measures
//! and the Monte Carlo consistency test (`montecarlo::tests`) accounts for.
//!
//! Measured on the two paper plans (`examples/mc_step_check.rs`; RK4 with 64 steps per
//! interval, converged to 5e-11 relative), sigma = 5e-6 and 1e-6 km/s^(3/2):
//!
//! ```text
//! max_k ||P_k(causal) - P_k(SDP)||_F / ||P_k(SDP)||_F   1.5e-3 (node 123)   3.6e-3 (node 149)
//! largest entry, Wishart SE at N = 4000                 0.21               0.35
//! max_k |eig(P^-1/2 P(causal) P^-1/2) - 1|              5.2e-3             1.2e-2
//! max_k KL(N(0, P(causal)) || N(0, P(SDP)))             1.2e-5             6.7e-5
//! ```
//!
//! So a 4000-particle run cannot see the mismatch, but a million-particle one can
//! (about 3 and 6 SE; the KL exceeds the surrogate's sampling floor 27/(2N) = 1.4e-5,
//! [`crate::entropy::gaussian`]).
//!
//! Choices the paper leaves open (the same as the Monte Carlo engine's, so the two
//! compare like with like):
//! - the mean restarts from the plan's mean at every node and follows the CR3BP drift
//!   across the interval; P does not restart: it is propagated from P_0 through all
//!   intervals (the covariance the policy produces, not the plan's);
//! - classical RK4 on the coupled (mu, P) system, `substeps` equal steps per interval,
//!   the gain interpolated to each stage time. [`rk4_step`] is the one step shared
//!   with the fine relative-entropy bound (`entropy::bound`), which restarts P at
//!   every node instead.

use crate::dynamics::Cr3bp;
use crate::error::{Error, Result};
use crate::linalg::{Mat36, Mat6, Vec6};
use crate::steering::Plan;

/// Closed-loop drift of (mean, P): the CR3BP drift of the mean and the Lyapunov
/// right-hand side with gain `gain` and velocity diffusion `q_v` = sigma_n^2.
#[inline]
pub fn lyapunov_rhs(model: &Cr3bp, mean: &Vec6, p: &Mat6, gain: &Mat36, q_v: f64) -> (Vec6, Mat6) {
    let mut a = model.jacobian(mean);
    for i in 0..3 {
        for j in 0..6 {
            a[(i + 3, j)] += gain[(i, j)];
        }
    }
    let ap = a * p;
    let mut dp = ap + ap.transpose();
    for i in 3..6 {
        dp[(i, i)] += q_v;
    }
    (model.drift(mean), dp)
}

/// One classical RK4 step of the coupled (mean, P) system.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rk4Step {
    /// The (mean, P) at the four stages: start, first midpoint, second midpoint, end
    /// predictor (for quantities evaluated along the step, e.g. the entropy rate).
    pub stages: [(Vec6, Mat6); 4],
    /// The mean after the step.
    pub mean: Vec6,
    /// P after the step (exactly symmetric when the input is).
    pub cov: Mat6,
}

/// Step j of `substeps` equal RK4 steps of length `h` across an interval whose gains
/// are `gain0` at its start and `gain1` at its end, from (`mean`, `p`).
#[allow(clippy::too_many_arguments)] // the step's full context, all by reference
#[inline]
pub fn rk4_step(
    model: &Cr3bp,
    q_v: f64,
    gain0: &Mat36,
    gain1: &Mat36,
    j: usize,
    substeps: usize,
    mean: &Vec6,
    p: &Mat6,
    h: f64,
) -> Rk4Step {
    let gain_at = |tau: f64| gain0 + (gain1 - gain0) * tau;
    let tau0 = j as f64 / substeps as f64;
    let taum = (j as f64 + 0.5) / substeps as f64;
    let tau1 = (j as f64 + 1.0) / substeps as f64;
    let (dm1, dp1) = lyapunov_rhs(model, mean, p, &gain_at(tau0), q_v);
    let (m2, p2) = (mean + 0.5 * h * dm1, p + 0.5 * h * dp1);
    let (dm2, dp2) = lyapunov_rhs(model, &m2, &p2, &gain_at(taum), q_v);
    let (m3, p3) = (mean + 0.5 * h * dm2, p + 0.5 * h * dp2);
    let (dm3, dp3) = lyapunov_rhs(model, &m3, &p3, &gain_at(taum), q_v);
    let (m4, p4) = (mean + h * dm3, p + h * dp3);
    let (dm4, dp4) = lyapunov_rhs(model, &m4, &p4, &gain_at(tau1), q_v);
    Rk4Step {
        stages: [(*mean, *p), (m2, p2), (m3, p3), (m4, p4)],
        mean: mean + h / 6.0 * (dm1 + 2.0 * dm2 + 2.0 * dm3 + dm4),
        cov: p + h / 6.0 * (dp1 + 2.0 * dp2 + 2.0 * dp3 + dp4),
    }
}

/// The covariance at every node of the causal realization of `plan`, from the plan's
/// P_0, with `substeps` RK4 steps per interval (see the module docs).
pub fn covariances(plan: &Plan, substeps: usize) -> Result<Vec<Mat6>> {
    let nodes = &plan.nodes;
    if nodes.len() < 2 {
        return Err(Error::input(
            "plan.nodes",
            format!("{} node(s), need at least 2", nodes.len()),
        ));
    }
    if substeps == 0 {
        return Err(Error::input("substeps", "must be at least 1"));
    }
    if !(plan.mu.is_finite() && plan.mu > 0.0 && plan.mu < 0.5) {
        return Err(Error::input(
            "plan.mu",
            format!("{} must be in (0, 0.5)", plan.mu),
        ));
    }
    if !(plan.sigma_n.is_finite() && plan.sigma_n >= 0.0) {
        return Err(Error::input(
            "plan.sigma_n",
            format!("{} must be finite and >= 0", plan.sigma_n),
        ));
    }
    for (k, n) in nodes.iter().enumerate() {
        let finite = n.t.is_finite()
            && n.mean.iter().all(|v| v.is_finite())
            && n.gain.iter().all(|v| v.is_finite());
        if !finite {
            return Err(Error::input(
                format!("plan.nodes[{k}]"),
                "time, mean or gain is not finite",
            ));
        }
        if k > 0 && n.t <= nodes[k - 1].t {
            return Err(Error::input(
                format!("plan.nodes[{k}].t_tu"),
                "node times must increase strictly",
            ));
        }
    }
    let p0 = nodes[0].cov;
    if p0.iter().any(|v| !v.is_finite()) || p0 != p0.transpose() {
        return Err(Error::input(
            "plan.nodes[0].cov",
            "is not finite and exactly symmetric",
        ));
    }
    let model = Cr3bp::new(plan.mu);
    let q_v = plan.sigma_n * plan.sigma_n;
    let mut p = p0;
    let mut out = Vec::with_capacity(nodes.len());
    out.push(p);
    for w in nodes.windows(2) {
        let h = (w[1].t - w[0].t) / substeps as f64;
        let mut mean = w[0].mean;
        for j in 0..substeps {
            let st = rk4_step(
                &model, q_v, &w[0].gain, &w[1].gain, j, substeps, &mean, &p, h,
            );
            mean = st.mean;
            p = st.cov;
        }
        if p.iter().any(|v| !v.is_finite()) {
            return Err(Error::input(
                format!("plan.nodes[{}]", out.len()),
                "the closed-loop covariance is not finite there (gains too large?)",
            ));
        }
        out.push(p);
    }
    Ok(out)
}

/// max_k ||P_k(other) - P_k(plan)||_F / ||P_k(plan)||_F and the node where it is
/// reached (the norm of the SDP's recursion consistency, [`crate::steering::sdp`]).
pub fn relative_mismatch(plan: &Plan, other: &[Mat6]) -> Result<(f64, usize)> {
    if other.len() != plan.nodes.len() {
        return Err(Error::input(
            "covariances",
            format!("{} for {} nodes", other.len(), plan.nodes.len()),
        ));
    }
    let mut worst = (0.0f64, 0usize);
    for (k, (n, p)) in plan.nodes.iter().zip(other).enumerate() {
        let d = (p - n.cov).norm() / n.cov.norm();
        if d > worst.0 {
            worst = (d, k);
        }
    }
    Ok(worst)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::entropy::bound::tests::synthetic_plan;
    use crate::scenario::Scenario;

    const PAPER: &str = include_str!("../../scenarios/paper-sigma5e-6.toml");

    #[test]
    fn constant_gain_and_jacobian_match_the_matrix_exponential() {
        // Independent check: every node at the collinear point L1 (an equilibrium, so
        // the mean stays put and A is constant) with one constant gain K; the
        // closed-loop Lyapunov equation then has the closed form
        // P(t) = e^{Ft} P0 e^{F^T t} + int_0^t e^{Fs} Q e^{F^T s} ds, F = A + B K,
        // computed here with Van Loan's block exponential.
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        let mut plan = synthetic_plan(&sc, 5);
        let model = Cr3bp::new(plan.mu);
        // L1 between the Moon and the Earth: solve ax(x) = 0 on the x axis by bisection.
        let ax = |x: f64| model.drift(&Vec6::new(x, 0.0, 0.0, 0.0, 0.0, 0.0))[3];
        let (mut lo, mut hi) = (0.5, 1.0 - plan.mu - 1e-3);
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if ax(lo) * ax(mid) <= 0.0 {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let l1 = Vec6::new(0.5 * (lo + hi), 0.0, 0.0, 0.0, 0.0, 0.0);
        assert!(model.drift(&l1).norm() < 1e-12);
        let gain = Mat36::from_fn(|i, j| {
            if j == i {
                -3.0
            } else if j == i + 3 {
                -2.0
            } else {
                0.1 * (i as f64 - j as f64)
            }
        });
        for n in &mut plan.nodes {
            n.mean = l1;
            n.gain = gain;
        }
        let got = covariances(&plan, 512).unwrap();

        let mut f = model.jacobian(&l1);
        for i in 0..3 {
            for j in 0..6 {
                f[(i + 3, j)] += gain[(i, j)];
            }
        }
        let mut q = Mat6::zeros();
        for i in 3..6 {
            q[(i, i)] = plan.sigma_n * plan.sigma_n;
        }
        // Van Loan: exp([[-F, Q], [0, F^T]] t) = [[., M12], [0, M22]], and
        // int_0^t e^{Fs} Q e^{F^T s} ds = M22^T M12.
        let mut big = nalgebra::SMatrix::<f64, 12, 12>::zeros();
        big.fixed_view_mut::<6, 6>(0, 0).copy_from(&(-f));
        big.fixed_view_mut::<6, 6>(0, 6).copy_from(&q);
        big.fixed_view_mut::<6, 6>(6, 6).copy_from(&f.transpose());
        let p0 = plan.nodes[0].cov;
        for (k, node) in plan.nodes.iter().enumerate() {
            let e = (big * node.t).exp();
            let m12: Mat6 = e.fixed_view::<6, 6>(0, 6).into_owned();
            let m22: Mat6 = e.fixed_view::<6, 6>(6, 6).into_owned();
            let phi = m22.transpose();
            let want = phi * p0 * phi.transpose() + m22.transpose() * m12;
            let err = (got[k] - want).norm() / want.norm();
            // RK4 error at h = 1.8e-3 TU: 2.7e-10 (64 steps gave 2.7e-7: fourth order).
            assert!(err < 1e-9, "node {k}: {err:e}");
        }
        // The feedback matters here: without it the unstable L1 mode grows P.
        assert!((got[4] - p0).norm() > 1e-3 * p0.norm());
    }

    #[test]
    fn fourth_order_in_the_step_and_bad_input_refused() {
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        let mut plan = synthetic_plan(&sc, 30);
        for n in &mut plan.nodes {
            let s = 1.0 + 0.5 * (0.3 * n.k as f64).sin();
            n.gain = Mat36::from_fn(|i, j| if j % 3 == i { -s } else { 0.0 });
        }
        let (p1, p2, p4) = (
            covariances(&plan, 1).unwrap(),
            covariances(&plan, 2).unwrap(),
            covariances(&plan, 4).unwrap(),
        );
        let last = plan.nodes.len() - 1;
        let (e1, e2) = ((p1[last] - p4[last]).norm(), (p2[last] - p4[last]).norm());
        // Error c h^4: (e(h) - e(h/4)) / (e(h/2) - e(h/4)) = (1 - 1/256) / (1/16 - 1/256) = 17.
        let ratio = e1 / e2;
        eprintln!("ratio {ratio}");
        assert!((ratio - 17.0).abs() < 2.0, "ratio {ratio}");
        assert!(covariances(&plan, 0).is_err());
        let mut bad = plan.clone();
        bad.nodes[3].gain[(1, 2)] = f64::NAN;
        assert!(covariances(&bad, 2)
            .unwrap_err()
            .to_string()
            .contains("plan.nodes[3]"));
        assert!(relative_mismatch(&plan, &p4[1..]).is_err());
        assert!(relative_mismatch(&plan, &p4).unwrap().1 > 0);
    }
}
