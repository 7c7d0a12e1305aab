//! The relative-entropy bound R_k along a sequence of planned covariances (the
//! paper's (34)-(35) with its Euler integration (50)-(51), the one the monitor's
//! robust bound uses) at one gamma, and its sensitivity to the covariances:
//!
//! ```text
//! R_{i+1} = R_i + dt_i rate_i(P_i) (1 + c sqrt(R_i)),    c = (1 + gamma)/sqrt 2,
//! dR_{i+1}/dP_i = dt_i (1 + c sqrt(R_i)) grad rate_i,    dR_{i+1}/dR_i = 1 + dt_i rate_i c / (2 sqrt(R_i)),
//! dR_k/dP_j = dR_{j+1}/dP_j * prod_{i=j+1}^{k-1} dR_{i+1}/dR_i    (j < k),
//! ```
//!
//! so R_k depends on the earlier covariances only, through their position blocks. The
//! rate and its gradient come from [`crate::entropy::bound`].

use crate::dynamics::Cr3bp;
use crate::entropy::bound::{euler_step, gamma_factor, rate, rate_gradient};
use crate::linalg::{Mat3, Mat6, Vec6};

/// R_k along a plan and the pieces of its gradient.
#[derive(Debug, Clone)]
pub struct Ambiguity {
    /// R_k, k = 0..N-1.
    pub r: Vec<f64>,
    /// dR_{i+1}/dP_{i,rr}, i = 0..N-2.
    step_p: Vec<Mat3>,
    /// dR_{i+1}/dR_i, i = 0..N-2 (infinite where R_i = 0: unused, R_0 is a constant).
    step_r: Vec<f64>,
}

impl Ambiguity {
    /// The Euler bound from `r0` along covariances `p` at the nodes (`times`, `means`).
    pub fn new(
        model: &Cr3bp,
        times: &[f64],
        means: &[Vec6],
        p: &[Mat6],
        sigma_n: f64,
        gamma: f64,
        r0: f64,
    ) -> Self {
        let n = p.len();
        let c = gamma_factor(gamma);
        let mut r = Vec::with_capacity(n);
        let mut step_p = Vec::with_capacity(n.saturating_sub(1));
        let mut step_r = Vec::with_capacity(n.saturating_sub(1));
        r.push(r0);
        for i in 0..n - 1 {
            let dt = times[i + 1] - times[i];
            let rate_i = rate(model, &means[i], &p[i], sigma_n);
            let ri = r[i];
            r.push(euler_step(ri, dt, rate_i, c));
            let sq = ri.max(0.0).sqrt();
            step_p.push(rate_gradient(model, &means[i], &p[i], sigma_n) * (dt * (1.0 + c * sq)));
            step_r.push(1.0 + dt * rate_i * c / (2.0 * sq));
        }
        Ambiguity { r, step_p, step_r }
    }

    /// dR_k/dP_{j,rr} for the nodes j in `1..k` (node 0's covariance is given).
    pub fn gradient(&self, k: usize) -> Vec<(usize, Mat3)> {
        let mut out = Vec::with_capacity(k.saturating_sub(1));
        let mut chain = 1.0;
        for j in (1..k).rev() {
            out.push((j, self.step_p[j] * chain));
            chain *= self.step_r[j];
        }
        out.reverse();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::entropy::bound::bound_table;
    use crate::entropy::bound::tests::{synthetic_plan, PAPER};
    use crate::scenario::Scenario;

    fn setup() -> (Cr3bp, Vec<f64>, Vec<Vec6>, Vec<Mat6>, f64) {
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        let plan = synthetic_plan(&sc, 30);
        let times = plan.nodes.iter().map(|n| n.t).collect();
        let means = plan.nodes.iter().map(|n| n.mean).collect();
        // Covariances that vary along the plan, so that every node matters.
        let p = plan
            .nodes
            .iter()
            .enumerate()
            .map(|(k, n)| {
                let mut c = n.cov * (1.0 + 0.1 * k as f64);
                c[(0, 1)] += 0.2 * c[(0, 0)];
                c[(1, 0)] = c[(0, 1)];
                c
            })
            .collect();
        (Cr3bp::new(plan.mu), times, means, p, plan.sigma_n)
    }

    #[test]
    fn bound_is_the_monitors_euler_bound() {
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        let plan = synthetic_plan(&sc, 30);
        let t = bound_table(&plan, &[2.0, 10.0], 0.01, 1).unwrap();
        let times: Vec<f64> = plan.nodes.iter().map(|n| n.t).collect();
        let means: Vec<Vec6> = plan.nodes.iter().map(|n| n.mean).collect();
        let p: Vec<Mat6> = plan.nodes.iter().map(|n| n.cov).collect();
        let model = Cr3bp::new(plan.mu);
        for (g, gamma) in [2.0, 10.0].into_iter().enumerate() {
            let a = Ambiguity::new(&model, &times, &means, &p, plan.sigma_n, gamma, 0.01);
            assert_eq!(a.r, t.euler[g], "gamma {gamma}: not bit-identical");
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let (model, times, means, p, s) = setup();
        let (gamma, r0) = (5.0, 0.0);
        let base = Ambiguity::new(&model, &times, &means, &p, s, gamma, r0);
        let k = 25;
        let grad = base.gradient(k);
        assert_eq!(grad.len(), k - 1);
        for &j in &[1, 7, 24] {
            let (jj, g) = grad[j - 1];
            assert_eq!(jj, j);
            for (a, b) in [(0, 0), (1, 1), (0, 1), (1, 2)] {
                let mut e = Mat6::zeros();
                e[(a, b)] = 1.0;
                e[(b, a)] = 1.0;
                let h = 1e-4 * p[j][(0, 0)];
                let bump = |sign: f64| {
                    let mut q = p.clone();
                    q[j] += e * (sign * h);
                    Ambiguity::new(&model, &times, &means, &q, s, gamma, r0).r[k]
                };
                let fd = (bump(1.0) - bump(-1.0)) / (2.0 * h);
                let want = if a == b { g[(a, a)] } else { 2.0 * g[(a, b)] };
                let scale = g.abs().max();
                assert!(
                    (fd - want).abs() <= 1e-5 * scale,
                    "dR_{k}/dP_{j}({a},{b}): fd {fd:e} vs {want:e}"
                );
            }
        }
        // Later covariances do not enter.
        let mut q = p.clone();
        q[k] *= 2.0;
        q[k + 1] *= 2.0;
        assert_eq!(
            Ambiguity::new(&model, &times, &means, &q, s, gamma, r0).r[k],
            base.r[k]
        );
    }
}
