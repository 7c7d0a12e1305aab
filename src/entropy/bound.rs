//! The relative-entropy growth bound of the Gaussian reference (the paper's (34)-(35),
//! discretized as (50)-(51)).
//!
//! With spherical velocity diffusion D_v = sigma_n^2 I3 (sigma_n in LU/TU^(3/2)) and
//! Hessians at the reference mean, the Gaussian expectation of
//! g = ||D^-1/2 (f - f_hat)||^2 (quadratic Taylor remainder (30), velocity rows only:
//! the position rows of f - f_hat vanish, which makes the singular D harmless) is, by
//! the Gaussian fourth-moment identity (the paper's (33)), its (34) with n = 3
//! velocity rows:
//!
//! ```text
//! E[g] = 1/(4 sigma_n^2) sum_{i=4..6} [ tr(H^i P)^2 + 2 tr((H^i P)^2) ],
//! ```
//!
//! and the bound's rate is rate = E\[g\]/2, in nats per TU. Only the position block P_rr
//! enters (H^i is nonzero only there). With the paper's heuristic upper bound of g,
//! gbar = (1 + gamma) E\[g\] (gamma > 0, several at once), the bound Rbar (nats)
//! obeys (35)
//!
//! ```text
//! dRbar/dt = rate(t) (1 + c sqrt(Rbar)),   c = (1 + gamma)/sqrt 2,   Rbar(0) = R0.
//! ```
//!
//! Two integrations are offered, both per gamma:
//! - the paper's explicit Euler at the nodes with the node rates, (50)-(51):
//!   Rbar_{k+1} = Rbar_k + dt_k rate_k (1 + c sqrt(Rbar_k));
//! - a finer one: on each interval, from the node's mean and covariance, the mean
//!   follows the CR3BP drift and the covariance the closed-loop Lyapunov equation
//!   dP/dt = (A + B K(t)) P + P (A + B K(t))^T + G G^T with K(t) interpolated linearly
//!   between the node gains (the Monte Carlo's realization of the plan); the
//!   rate is evaluated along (mu(t), P(t)) and the Rbar ODE integrated with the same
//!   RK4 steps (classical RK4 on the coupled system; the step is
//!   [`crate::steering::closed_loop::rk4_step`], shared with the causal closed-loop
//!   covariance). Each interval starts with `substeps` equal steps and doubles them
//!   until two successive integrals of the rate over the interval agree to
//!   [`FINE_RTOL`] (the coarser of the two is kept, so a grid that is already fine
//!   enough is integrated exactly as with a fixed count).
//!
//! Measured on the 9:2 NRHO scenario (perilune 3,250 km; gamma = 1.5; `cargo run
//! --release --example bound_spacing`): on 150 uniform nodes the fine integration refines 11
//! perilune intervals (up to 32 substeps) and the paper's Euler scheme ends at 0.7 %
//! of the fine bound (4.2e5 vs 5.8e7: the rate grows by orders of magnitude within
//! one interval, and Euler takes it at the interval's start); on Sundman nodes
//! (dt ∝ r_moon^a) no interval needs refining and Euler ends 30 % (a = 1), 13 %
//! (a = 1.5) and 8 % (a = 2) below the fine bound, which itself moves by 1 %
//! between these grids. The paper's DRO needs no refinement at 8 substeps.
//!
//! For a constant rate a the ODE has a closed form in s = sqrt(Rbar): 2 s ds/dt =
//! a (1 + c s) integrates to a t / 2 = (s - s0)/c - ln((1 + c s)/(1 + c s0))/c^2,
//! which the tests use.

use crate::dynamics::Cr3bp;
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat6, Vec3, Vec6};
use crate::steering::closed_loop::rk4_step;
use crate::steering::Plan;

/// sum_{i=4..6} [ tr(H^i P)^2 + 2 tr((H^i P)^2) ] at the reference mean.
pub fn trace_sum(model: &Cr3bp, mean: &Vec6, cov: &Mat6) -> f64 {
    let r = Vec3::new(mean[0], mean[1], mean[2]);
    let prr: Mat3 = cov.fixed_view::<3, 3>(0, 0).into_owned();
    model
        .accel_hessians(&r)
        .iter()
        .map(|h| {
            let hp = h * prr;
            let t = hp.trace();
            t * t + 2.0 * (hp * hp).trace()
        })
        .sum()
}

/// E\[g\] under the reference: trace_sum / (4 sigma_n^2).
pub fn expected_g(model: &Cr3bp, mean: &Vec6, cov: &Mat6, sigma_n: f64) -> f64 {
    trace_sum(model, mean, cov) / (4.0 * sigma_n * sigma_n)
}

/// The rate E\[g\]/2 = trace_sum / (8 sigma_n^2).
pub fn rate(model: &Cr3bp, mean: &Vec6, cov: &Mat6, sigma_n: f64) -> f64 {
    trace_sum(model, mean, cov) / (8.0 * sigma_n * sigma_n)
}

/// The gradient of [`rate`] with respect to the position covariance P_rr (the rate
/// depends on no other block): d rate = tr(G dP_rr) with
/// G = 1/(8 sigma_n^2) sum_i [ 2 tr(H^i P) H^i + 4 H^i P H^i ], symmetric. Robust
/// planning linearizes the bound with it.
pub fn rate_gradient(model: &Cr3bp, mean: &Vec6, cov: &Mat6, sigma_n: f64) -> Mat3 {
    let r = Vec3::new(mean[0], mean[1], mean[2]);
    let prr: Mat3 = cov.fixed_view::<3, 3>(0, 0).into_owned();
    let g: Mat3 = model
        .accel_hessians(&r)
        .iter()
        .map(|h| h * (2.0 * (h * prr).trace()) + h * prr * h * 4.0)
        .sum();
    // Symmetric in exact arithmetic; make it so in floating point.
    (g + g.transpose()) / (16.0 * sigma_n * sigma_n)
}

/// c = (1 + gamma)/sqrt(2).
#[inline]
pub fn gamma_factor(gamma: f64) -> f64 {
    (1.0 + gamma) / std::f64::consts::SQRT_2
}

/// Right-hand side of the Rbar ODE.
#[inline]
pub fn rbar_rhs(rate: f64, rbar: f64, c: f64) -> f64 {
    rate * (1.0 + c * rbar.max(0.0).sqrt())
}

/// One explicit Euler step (the paper's scheme).
#[inline]
pub fn euler_step(rbar: f64, dt: f64, rate: f64, c: f64) -> f64 {
    rbar + dt * rbar_rhs(rate, rbar, c)
}

/// One RK4 step of the Rbar ODE given the rate at the four RK4 stages
/// (start, first midpoint, second midpoint, end) of the coupled system.
#[inline]
pub fn rbar_rk4_step(rbar: f64, h: f64, rates: [f64; 4], c: f64) -> f64 {
    let k1 = rbar_rhs(rates[0], rbar, c);
    let k2 = rbar_rhs(rates[1], rbar + 0.5 * h * k1, c);
    let k3 = rbar_rhs(rates[2], rbar + 0.5 * h * k2, c);
    let k4 = rbar_rhs(rates[3], rbar + h * k3, c);
    rbar + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
}

/// Time for the constant-rate ODE to take sqrt(Rbar) from s0 to s (closed form).
pub fn constant_rate_time(s0: f64, s: f64, rate: f64, c: f64) -> f64 {
    2.0 / rate * ((s - s0) / c - ((1.0 + c * s) / (1.0 + c * s0)).ln() / (c * c))
}

/// One RK4 step of the noiseless, uncontrolled mean.
pub fn rk4_drift(model: &Cr3bp, x: &Vec6, h: f64) -> Vec6 {
    let k1 = model.drift(x);
    let k2 = model.drift(&(x + 0.5 * h * k1));
    let k3 = model.drift(&(x + 0.5 * h * k2));
    let k4 = model.drift(&(x + h * k3));
    x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
}

/// The bounds along a plan, per gamma.
#[derive(Debug, Clone, PartialEq)]
pub struct BoundTable {
    pub gammas: Vec<f64>,
    pub r0: f64,
    /// Fewest RK4 substeps per interval of the fine integration.
    pub substeps: usize,
    /// Node times, TU.
    pub t: Vec<f64>,
    /// The rate at each node (gamma-independent part).
    pub rate: Vec<f64>,
    /// Euler-at-nodes bound, `[gamma][node]`.
    pub euler: Vec<Vec<f64>>,
    /// Fine bound along P(t), `[gamma][node]`.
    pub fine: Vec<Vec<f64>>,
    /// RK4 substeps used on each interval by the fine integration (at least
    /// `substeps`; more where the rate changes fast, see [`FINE_RTOL`]).
    pub fine_substeps: Vec<usize>,
}

impl BoundTable {
    /// max over gammas and nodes of |fine - euler| / max(fine, euler): how much the
    /// paper's integration differs from the finer one.
    pub fn max_relative_difference(&self) -> f64 {
        let mut d: f64 = 0.0;
        for (e, f) in self.euler.iter().zip(&self.fine) {
            for (a, b) in e.iter().zip(f) {
                let s = a.abs().max(b.abs());
                if s > 0.0 {
                    d = d.max((a - b).abs() / s);
                }
            }
        }
        d
    }
}

fn check_inputs(plan: &Plan, gammas: &[f64], r0: f64, substeps: usize) -> Result<()> {
    if plan.nodes.len() < 2 {
        return Err(Error::input(
            "plan.nodes",
            format!("{} nodes, need at least 2", plan.nodes.len()),
        ));
    }
    if !(plan.sigma_n.is_finite() && plan.sigma_n > 0.0) {
        return Err(Error::input(
            "plan.sigma_n",
            format!("{} must be finite and > 0", plan.sigma_n),
        ));
    }
    if !(plan.mu.is_finite() && plan.mu > 0.0 && plan.mu < 0.5) {
        return Err(Error::input(
            "plan.mu",
            format!("{} must be in (0, 0.5)", plan.mu),
        ));
    }
    if gammas.is_empty() {
        return Err(Error::input("gammas", "empty list"));
    }
    for (i, g) in gammas.iter().enumerate() {
        if !(g.is_finite() && *g > 0.0) {
            return Err(Error::input(
                format!("gammas[{i}]"),
                format!("{g} must be finite and > 0"),
            ));
        }
    }
    if !(r0.is_finite() && r0 >= 0.0) {
        return Err(Error::input("r0", format!("{r0} must be finite and >= 0")));
    }
    if substeps == 0 {
        return Err(Error::input("substeps", "must be at least 1"));
    }
    for (i, n) in plan.nodes.iter().enumerate() {
        let finite = n.t.is_finite()
            && n.mean.iter().all(|v| v.is_finite())
            && n.cov.iter().all(|v| v.is_finite())
            && n.gain.iter().all(|v| v.is_finite());
        if !finite {
            return Err(Error::input(
                format!("plan.nodes[{i}]"),
                "time, mean, cov or gain is not finite",
            ));
        }
        if n.k != i {
            return Err(Error::input(
                format!("plan.nodes[{i}].k"),
                format!("is {}, expected {i}", n.k),
            ));
        }
        if i > 0 && n.t <= plan.nodes[i - 1].t {
            return Err(Error::input(
                format!("plan.nodes[{i}].t_tu"),
                "node times must increase strictly",
            ));
        }
    }
    Ok(())
}

/// Both integrations of the bound along a plan, for every gamma (each > 0), from
/// Rbar(0) = `r0` (nats; 0 when the initial law is exactly Gaussian, the scenario's
/// `risk.r0`). `substeps` is the number of classical RK4 steps per interval of the
/// fine integration (>= 1); the monitor uses [`crate::verdict::FINE_SUBSTEPS`] = 8,
/// which the tests show converged to about 1e-6 relative on the paper's grid. The
/// Euler bound does not depend on it.
///
/// ```
/// use klguard::entropy::bound::{bound_table, euler_step, gamma_factor};
/// use klguard::scenario::{PaperCase, Scenario};
/// let mut s = Scenario::paper(PaperCase::Sigma5e6);
/// s.set_nodes(16);
/// let plan = klguard::steering::planner::plan(&s)?;
/// let gammas = [2.0, 10.0];
/// let table = bound_table(&plan, &gammas, 0.0, klguard::verdict::FINE_SUBSTEPS)?;
/// // The Euler bound is (50)-(51) at the nodes' rates, per gamma.
/// for (g, gamma) in gammas.iter().enumerate() {
///     for k in 0..15 {
///         let dt = table.t[k + 1] - table.t[k];
///         let next = euler_step(table.euler[g][k], dt, table.rate[k], gamma_factor(*gamma));
///         assert_eq!(table.euler[g][k + 1], next);
///     }
/// }
/// // A larger gamma bounds more; both integrations grow from R0.
/// assert!(table.euler[1][15] > table.euler[0][15]);
/// assert!(table.fine[0][15] > 0.0 && table.fine[0][0] == 0.0);
/// # Ok::<(), klguard::Error>(())
/// ```
pub fn bound_table(plan: &Plan, gammas: &[f64], r0: f64, substeps: usize) -> Result<BoundTable> {
    check_inputs(plan, gammas, r0, substeps)?;
    let model = Cr3bp::new(plan.mu);
    let s = plan.sigma_n;
    let nodes = &plan.nodes;
    let n = nodes.len();
    let rates: Vec<f64> = nodes
        .iter()
        .map(|nd| rate(&model, &nd.mean, &nd.cov, s))
        .collect();
    let cs: Vec<f64> = gammas.iter().map(|&g| gamma_factor(g)).collect();

    let mut euler = vec![vec![0.0; n]; gammas.len()];
    let mut fine = vec![vec![0.0; n]; gammas.len()];
    for g in 0..gammas.len() {
        euler[g][0] = r0;
        fine[g][0] = r0;
        for k in 0..n - 1 {
            let dt = nodes[k + 1].t - nodes[k].t;
            euler[g][k + 1] = euler_step(euler[g][k], dt, rates[k], cs[g]);
        }
    }

    let mut rbar: Vec<f64> = vec![r0; gammas.len()];
    let mut fine_substeps = Vec::with_capacity(n - 1);
    for k in 0..n - 1 {
        let mut m = substeps;
        let mut cur = fine_interval(&model, plan, k, m, &rbar, &cs);
        while m < FINE_MAX_SUBSTEPS {
            let next = fine_interval(&model, plan, k, 2 * m, &rbar, &cs);
            if let (Some(a), Some(b)) = (&cur, &next) {
                if (a.rate_integral - b.rate_integral).abs() <= FINE_RTOL * b.rate_integral.abs() {
                    break;
                }
            }
            cur = next;
            m *= 2;
        }
        let done = cur.ok_or_else(|| Error::Convergence {
            what: "fine relative-entropy bound".into(),
            reason: format!("the rate is not finite on interval {k} even with {m} RK4 substeps"),
        })?;
        rbar = done.rbar;
        for g in 0..gammas.len() {
            fine[g][k + 1] = rbar[g];
        }
        fine_substeps.push(m);
    }
    Ok(BoundTable {
        gammas: gammas.to_vec(),
        r0,
        substeps,
        t: nodes.iter().map(|nd| nd.t).collect(),
        rate: rates,
        euler,
        fine,
        fine_substeps,
    })
}

/// Relative tolerance on an interval's integral of the rate: the fine integration
/// doubles the substeps until two successive results agree to this.
pub const FINE_RTOL: f64 = 1e-6;
/// Most RK4 substeps of one interval of the fine integration.
pub const FINE_MAX_SUBSTEPS: usize = 1 << 14;

/// One interval of the fine integration with `m` RK4 substeps.
struct FineInterval {
    /// Integral of the rate over the interval (gamma-independent).
    rate_integral: f64,
    /// Rbar at the interval's end, per gamma.
    rbar: Vec<f64>,
}

fn fine_interval(
    model: &Cr3bp,
    plan: &Plan,
    k: usize,
    m: usize,
    rbar0: &[f64],
    cs: &[f64],
) -> Option<FineInterval> {
    let (a, b) = (&plan.nodes[k], &plan.nodes[k + 1]);
    let s = plan.sigma_n;
    let h = (b.t - a.t) / m as f64;
    let mut mean = a.mean;
    let mut p = a.cov;
    let mut rbar = rbar0.to_vec();
    let mut integral = 0.0;
    for j in 0..m {
        let st = rk4_step(model, s * s, &a.gain, &b.gain, j, m, &mean, &p, h);
        let r = st.stages.map(|(mu, c)| rate(model, &mu, &c, s));
        integral += h / 6.0 * (r[0] + 2.0 * r[1] + 2.0 * r[2] + r[3]);
        for (rb, c) in rbar.iter_mut().zip(cs) {
            *rb = rbar_rk4_step(*rb, h, r, *c);
        }
        mean = st.mean;
        p = st.cov;
    }
    // Only the rate must be finite: a bound that overflows for a large gamma is an
    // infinite bound (named by the preflight), not a failed integration.
    integral.is_finite().then_some(FineInterval {
        rate_integral: integral,
        rbar,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::linalg::Mat36;
    use crate::scenario::Scenario;
    use crate::steering::{OrbitSummary, PlanNode, PlanStatus, SdpSummary};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    pub(crate) const PAPER: &str = include_str!("../../scenarios/paper-sigma5e-6.toml");

    /// A synthetic plan: node means from RK4 of the drift from the scenario's initial
    /// state over one period, constant covariance P0, zero gains.
    pub(crate) fn synthetic_plan(sc: &Scenario, nodes: usize) -> Plan {
        let model = Cr3bp::new(sc.system.mu);
        let t_end = sc.reference.period_tu;
        let mut x = Vec6::from_column_slice(&sc.reference.initial_state);
        let sub = 20;
        let dt = t_end / (nodes - 1) as f64;
        let mut out = Vec::with_capacity(nodes);
        for k in 0..nodes {
            out.push(PlanNode {
                k,
                t: k as f64 * dt,
                mean: x,
                cov: sc.p0(),
                gain: Mat36::zeros(),
            });
            for _ in 0..sub {
                x = rk4_drift(&model, &x, dt / sub as f64);
            }
        }
        Plan {
            units: sc.units(),
            mu: sc.system.mu,
            sigma_n: sc.sigma_n(),
            orbit: OrbitSummary {
                x0: sc.reference.initial_state,
                vy0: sc.reference.initial_state[4],
                period_tu: t_end,
                closure_error_uncorrected: f64::NAN,
                closure_error: f64::NAN,
                jacobi: model.jacobi(&Vec6::from_column_slice(&sc.reference.initial_state)),
            },
            sdp: SdpSummary {
                status: PlanStatus::Synthetic,
                iterations: 0,
                objective: 0.0,
                relaxation_gap: 0.0,
                recursion_consistency: 0.0,
                solve_seconds: 0.0,
                p_sensitivity: None,
                p_sensitivity_skipped: None,
            },
            nodes: out,
            chaser: Vec::new(),
        }
    }

    fn dro_point() -> (Cr3bp, Vec6, Mat6) {
        let model = Cr3bp::new(0.012151);
        let mean = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0);
        let l = Mat6::from_fn(|i, j| {
            if i >= j {
                1.0 + 0.3 * ((i + 2 * j) % 3) as f64
            } else {
                0.0
            }
        });
        let mut p = l * l.transpose();
        // Position block ~ (1e-3 LU)^2, velocity block smaller.
        for i in 0..6 {
            for j in 0..6 {
                let si = if i < 3 { 1e-3 } else { 1e-4 };
                let sj = if j < 3 { 1e-3 } else { 1e-4 };
                p[(i, j)] *= si * sj;
            }
        }
        (model, mean, p)
    }

    #[test]
    fn trace_formula_matches_sampling_of_the_quadratic_remainder() {
        // g = (1/sigma^2) sum_i (dx^T H^i dx / 2)^2 sampled under N(0, P); its mean
        // equals the closed form within 4 standard errors.
        let (model, mean, p) = dro_point();
        let sigma = 1e-3;
        let want = expected_g(&model, &mean, &p, sigma);
        let l = p.cholesky().unwrap().l();
        let hs = model.hessians(&mean);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        let n = 400_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let dx = l * Vec6::from_fn(|_, _| StandardNormal.sample(&mut rng));
            let g: f64 = hs
                .iter()
                .map(|h| (0.5 * dx.dot(&(h * dx))).powi(2))
                .sum::<f64>()
                / (sigma * sigma);
            s1 += g;
            s2 += g * g;
        }
        let m = s1 / n as f64;
        let se = ((s2 / n as f64 - m * m) / n as f64).sqrt();
        assert!(
            (m - want).abs() < 4.0 * se,
            "sampled {m} vs formula {want} (se {se})"
        );
        assert!(se < 0.05 * want, "test too weak: se {se} vs {want}");
    }

    #[test]
    fn quadratic_remainder_is_the_true_linearization_error_for_small_spread() {
        // The actual residual f(mu + dx) - f(mu) - A dx (velocity rows) has
        // E||.||^2/sigma^2 ≈ E[g] when the spread is small (cubic terms are
        // O(|dx|/|r - r_moon|) relative: ~1% here), within sampling error.
        let (model, mean, mut p) = dro_point();
        p *= 0.01; // 1e-4 LU ≈ 38 km position sigma
        let sigma = 1e-3;
        let want = expected_g(&model, &mean, &p, sigma);
        let l = p.cholesky().unwrap().l();
        let a = model.jacobian(&mean);
        let f0 = model.drift(&mean);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(6);
        let n = 200_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let dx = l * Vec6::from_fn(|_, _| StandardNormal.sample(&mut rng));
            let res = model.drift(&(mean + dx)) - f0 - a * dx;
            assert!(
                res.fixed_rows::<3>(0).norm() < 1e-15,
                "position rows are linear"
            );
            let g = res.fixed_rows::<3>(3).norm_squared() / (sigma * sigma);
            s1 += g;
            s2 += g * g;
        }
        let m = s1 / n as f64;
        let se = ((s2 / n as f64 - m * m) / n as f64).sqrt();
        assert!(
            (m - want).abs() < 4.0 * se + 0.03 * want,
            "residual {m} vs quadratic {want}"
        );
    }

    #[test]
    fn rate_gradient_matches_finite_differences() {
        let (model, mean, p) = dro_point();
        let sigma = 1e-3;
        let g = rate_gradient(&model, &mean, &p, sigma);
        assert!((g - g.transpose()).abs().max() <= 1e-12 * g.abs().max());
        // Central differences along symmetric unit directions (exact up to rounding:
        // the rate is quadratic in P).
        for (i, j) in [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)] {
            let mut e = Mat6::zeros();
            e[(i, j)] = 1.0;
            e[(j, i)] = 1.0;
            let h = 1e-3 * p[(0, 0)];
            let fd = (rate(&model, &mean, &(p + e * h), sigma)
                - rate(&model, &mean, &(p - e * h), sigma))
                / (2.0 * h);
            let want = if i == j { g[(i, i)] } else { 2.0 * g[(i, j)] };
            assert!(
                (fd - want).abs() <= 1e-7 * g.abs().max(),
                "({i},{j}): {fd:e} vs {want:e}"
            );
        }
        // The velocity block does not enter the rate.
        let mut pv = p;
        pv[(4, 4)] *= 3.0;
        assert_eq!(
            rate(&model, &mean, &pv, sigma),
            rate(&model, &mean, &p, sigma)
        );
    }

    #[test]
    fn constant_rate_matches_the_closed_form_with_and_without_r0() {
        let (a, c) = (0.3, gamma_factor(2.0));
        for r0 in [0.0, 0.05, 2.0] {
            let t_end = 5.0;
            // RK4 (constant rates at the stages) converges to 4th order.
            let steps = 2000;
            let h = t_end / steps as f64;
            let mut r = r0;
            for _ in 0..steps {
                r = rbar_rk4_step(r, h, [a; 4], c);
            }
            let t_cf = constant_rate_time(r0.sqrt(), r.sqrt(), a, c);
            // From R0 = 0 the right-hand side is not Lipschitz (sqrt R), which costs RK4
            // its order on the first step only: a looser, still tight, tolerance.
            let tol = if r0 == 0.0 { 1e-5 } else { 1e-8 };
            assert!(
                (t_cf - t_end).abs() < tol,
                "R0={r0}: RK4 reaches R={r} at t={t_cf}"
            );
            // Euler converges at first order: halving the step halves the error.
            let euler = |steps: usize| {
                let h = t_end / steps as f64;
                (0..steps).fold(r0, |r, _| euler_step(r, h, a, c))
            };
            let (e1, e2) = ((euler(4000) - r).abs(), (euler(8000) - r).abs());
            assert!(
                (e1 / e2 - 2.0).abs() < 0.1,
                "R0={r0}: Euler errors {e1} {e2}"
            );
            // R0 > 0 grows faster than the rate alone (the sqrt(R) feedback term).
            assert!(r - r0 > a * t_end);
        }
    }

    #[test]
    fn bound_vanishes_as_sigma_grows_like_one_over_sigma_squared() {
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        let mut plan = synthetic_plan(&sc, 40);
        let gam = [2.0];
        let base = plan.sigma_n;
        // Linear-in-1/sigma^2 limit: Rbar_N sigma^2 -> sum_k dt trace_sum / 8.
        let model = Cr3bp::new(plan.mu);
        let lim: f64 = plan
            .nodes
            .windows(2)
            .map(|w| (w[1].t - w[0].t) * trace_sum(&model, &w[0].mean, &w[0].cov) / 8.0)
            .sum();
        let mut prev_err = f64::INFINITY;
        for f in [1.0, 10.0, 100.0, 1000.0] {
            plan.sigma_n = base * f;
            let t = bound_table(&plan, &gam, 0.0, 2).unwrap();
            let last = *t.euler[0].last().unwrap();
            let err = (last * plan.sigma_n.powi(2) / lim - 1.0).abs();
            assert!(
                err < prev_err || err < 1e-12,
                "not converging: {err} after {prev_err}"
            );
            prev_err = err;
        }
        assert!(prev_err < 1e-2, "limit not reached: {prev_err}");
    }

    #[test]
    fn fine_integration_of_a_plan_is_close_to_euler_and_converges() {
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        let plan = synthetic_plan(&sc, 150);
        let g = sc.risk.gammas.clone();
        let t4 = bound_table(&plan, &g, 0.0, 4).unwrap();
        let t8 = bound_table(&plan, &g, 0.0, 8).unwrap();
        for gi in 0..g.len() {
            let (a, b) = (t4.fine[gi].last().unwrap(), t8.fine[gi].last().unwrap());
            assert!((a - b).abs() < 1e-6 * b, "fine not converged: {a} vs {b}");
            // Monotone in time and in gamma.
            assert!(t8.euler[gi].windows(2).all(|w| w[1] >= w[0]));
            if gi > 0 {
                assert!(t8.euler[gi].last() >= t8.euler[gi - 1].last());
            }
        }
        // Same order of magnitude as Euler (the finer one captures P(t) growth).
        let d = t8.max_relative_difference();
        assert!(d < 0.9, "Euler and fine differ by {d}");
        assert!(bound_table(&plan, &[-1.0], 0.0, 4).is_err());
    }

    #[test]
    fn fine_integration_refines_where_the_rate_changes_fast() {
        // The 9:2 NRHO on 60 uniform nodes (2.7 h apart; the perilune pass at 3,260 km
        // takes a few of them) with a 1 km spread and zero gains: the rate changes by
        // orders of magnitude within the perilune intervals, which need the most
        // substeps.
        use crate::dynamics::correction::tests::nrho;
        let sc = Scenario::from_toml(PAPER, "paper").unwrap();
        let o = nrho();
        let mut plan = synthetic_plan(&sc, 60);
        let model = Cr3bp::new(plan.mu);
        let dt = o.period / 59.0;
        let mut x = o.x0;
        let s1km = 1.0 / sc.units().lu_km;
        for (k, n) in plan.nodes.iter_mut().enumerate() {
            n.t = k as f64 * dt;
            n.mean = x;
            n.cov = Mat6::identity() * (s1km * s1km);
            for _ in 0..200 {
                x = rk4_drift(&model, &x, dt / 200.0);
            }
        }
        let g = [1.5];
        let t8 = bound_table(&plan, &g, 0.0, 8).unwrap();
        let t512 = bound_table(&plan, &g, 0.0, 512).unwrap();
        let kp = 29; // the interval holding perilune (t = T/2)
                     // Measured: 32 substeps at apolune, 128 on the two perilune intervals.
        let most = *t8.fine_substeps.iter().max().unwrap();
        assert_eq!(t8.fine_substeps[kp], most, "{:?}", t8.fine_substeps);
        assert!(most >= 4 * t8.fine_substeps[0], "{:?}", t8.fine_substeps);
        let (a, b) = (*t8.fine[0].last().unwrap(), *t512.fine[0].last().unwrap());
        assert!(
            (a - b).abs() < 1e-5 * b,
            "adaptive from 8: {a}, from 512: {b}"
        );
        // A fixed 8 substeps on the perilune interval misses the rate's integral.
        let c = [gamma_factor(1.5)];
        let fixed = fine_interval(&model, &plan, kp, 8, &[0.0], &c).unwrap();
        let fine = fine_interval(&model, &plan, kp, 4096, &[0.0], &c).unwrap();
        let e = (fixed.rate_integral - fine.rate_integral).abs() / fine.rate_integral;
        assert!(
            e > 1e-4,
            "8 substeps already converged ({e:e}): the test is too weak"
        );
        // The paper's DRO needs no refinement at the monitor's 8 substeps.
        let paper = synthetic_plan(&sc, 150);
        let tp = bound_table(&paper, &g, 0.0, 8).unwrap();
        assert!(tp.fine_substeps.iter().all(|&m| m == 8));
    }
}
