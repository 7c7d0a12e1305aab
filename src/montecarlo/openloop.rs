//! The open-loop (zero-gain) plan: the reference mean and the covariance of the
//! linearized dynamics, dP/dt = A(mu) P + P A(mu)^T + G G^T (the paper's (37) with
//! K = 0), integrated
//! together with the reference by classical RK4.
//!
//! This is not the steering plan (that is [`crate::steering::planner`]): it is a plan every
//! field of which is known independently, used to check the Monte Carlo (under the
//! linearized dynamics it must reproduce these P_k) and to benchmark it (the cost
//! per particle-substep does not depend on the gains' values). The reference starts
//! from the given state as is (no orbit correction); its closure error after one
//! period is reported in `orbit`.

use crate::dynamics::Cr3bp;
use crate::error::{Error, Result};
use crate::linalg::{Mat36, Mat6, Vec6};
use crate::scenario::Scenario;
use crate::steering::{OrbitSummary, Plan, PlanNode, PlanStatus, SdpSummary};
use crate::units::Units;

/// Inputs of an open-loop plan (normalized units).
#[derive(Debug, Clone, PartialEq)]
pub struct OpenLoop {
    pub units: Units,
    pub mu: f64,
    pub sigma_n: f64,
    pub x0: Vec6,
    pub p0: Mat6,
    pub period: f64,
    /// Nodes N, uniform over [0, period].
    pub nodes: usize,
    /// RK4 steps per interval.
    pub substeps: usize,
}

impl OpenLoop {
    /// The scenario's system, noise, (uncorrected) reference, P0 and node grid.
    pub fn from_scenario(sc: &Scenario, substeps: usize) -> Self {
        OpenLoop {
            units: sc.units(),
            mu: sc.system.mu,
            sigma_n: sc.sigma_n(),
            x0: Vec6::from_column_slice(&sc.reference.initial_state),
            p0: sc.p0(),
            period: sc.reference.period_tu,
            nodes: sc.steering.nodes,
            substeps,
        }
    }

    /// Propagate and return the plan (zero gains).
    pub fn plan(&self) -> Result<Plan> {
        if self.nodes < 2 || self.substeps == 0 {
            return Err(Error::input(
                "open-loop plan",
                format!(
                    "{} nodes, {} substeps (need >= 2 and >= 1)",
                    self.nodes, self.substeps
                ),
            ));
        }
        if !(self.period > 0.0 && self.period.is_finite()) {
            return Err(Error::input(
                "open-loop plan: period",
                format!("{}", self.period),
            ));
        }
        let model = Cr3bp::new(self.mu);
        let mut q = Mat6::zeros();
        for i in 3..6 {
            q[(i, i)] = self.sigma_n * self.sigma_n;
        }
        let f = |x: &Vec6, p: &Mat6| -> (Vec6, Mat6) {
            let a = model.jacobian(x);
            (model.drift(x), a * p + p * a.transpose() + q)
        };
        let dt = self.period / (self.nodes - 1) as f64;
        let h = dt / self.substeps as f64;
        let (mut x, mut p) = (self.x0, self.p0);
        let mut nodes = Vec::with_capacity(self.nodes);
        for k in 0..self.nodes {
            nodes.push(PlanNode {
                k,
                t: k as f64 * dt,
                mean: x,
                cov: (p + p.transpose()) * 0.5,
                gain: Mat36::zeros(),
            });
            if k + 1 == self.nodes {
                break;
            }
            for _ in 0..self.substeps {
                let (k1x, k1p) = f(&x, &p);
                let (k2x, k2p) = f(&(x + k1x * (0.5 * h)), &(p + k1p * (0.5 * h)));
                let (k3x, k3p) = f(&(x + k2x * (0.5 * h)), &(p + k2p * (0.5 * h)));
                let (k4x, k4p) = f(&(x + k3x * h), &(p + k3p * h));
                x += (k1x + (k2x + k3x) * 2.0 + k4x) * (h / 6.0);
                p += (k1p + (k2p + k3p) * 2.0 + k4p) * (h / 6.0);
            }
        }
        let closure = (x - self.x0).norm();
        Ok(Plan {
            units: self.units,
            mu: self.mu,
            sigma_n: self.sigma_n,
            orbit: OrbitSummary {
                x0: std::array::from_fn(|i| self.x0[i]),
                vy0: self.x0[4],
                period_tu: self.period,
                closure_error_uncorrected: closure,
                closure_error: closure,
                jacobi: model.jacobi(&self.x0),
            },
            sdp: SdpSummary {
                status: PlanStatus::OpenLoop,
                iterations: 0,
                objective: 0.0,
                relaxation_gap: 0.0,
                recursion_consistency: 0.0,
                solve_seconds: 0.0,
                p_sensitivity: None,
                p_sensitivity_skipped: None,
            },
            nodes,
            chaser: Vec::new(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn covariance_matches_the_state_transition_matrix() {
        // Independent check without noise: P_k = Phi P0 Phi^T with Phi from central
        // finite differences of the RK4 flow (independent of the Jacobian).
        let base = OpenLoop {
            units: Units::earth_moon(),
            mu: 0.012151,
            sigma_n: 0.0,
            x0: Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0),
            p0: Mat6::from_diagonal(&Vec6::new(2e-6, 1e-6, 3e-6, 4e-5, 2e-5, 1e-5)),
            period: 1.0,
            nodes: 11,
            substeps: 20,
        };
        let plan = base.plan().unwrap();
        let end = |x0: Vec6| {
            let mut b = base.clone();
            b.x0 = x0;
            b.p0 = Mat6::identity();
            b.plan().unwrap().nodes[10].mean
        };
        let e = 1e-6;
        let phi = Mat6::from_fn(|_, _| 0.0);
        let mut phi = phi;
        for j in 0..6 {
            let mut d = Vec6::zeros();
            d[j] = e;
            let col = (end(base.x0 + d) - end(base.x0 - d)) / (2.0 * e);
            phi.set_column(j, &col);
        }
        let want = phi * base.p0 * phi.transpose();
        let got = plan.nodes[10].cov;
        assert!(
            (got - want).amax() < 1e-7 * want.amax(),
            "{}",
            (got - want).amax()
        );
    }

    #[test]
    fn noise_adds_q_t_at_short_times() {
        // Limit: over a short horizon with P0 = 0, P(t) ~ Q t on the velocity block.
        let s = 1e-3;
        let ol = OpenLoop {
            units: Units::earth_moon(),
            mu: 0.012151,
            sigma_n: s,
            x0: Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0),
            p0: Mat6::from_diagonal(&Vec6::repeat(1e-30)),
            period: 1e-4,
            nodes: 2,
            substeps: 4,
        };
        let p = ol.plan().unwrap().nodes[1].cov;
        for i in 3..6 {
            assert!((p[(i, i)] / (s * s * 1e-4) - 1.0).abs() < 1e-3);
        }
    }
}
