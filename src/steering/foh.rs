//! First-order-hold discretization of the linearized dynamics along the reference
//! (the paper's (39)-(44)).
//!
//! Per interval k: x_{k+1} = A_k x_k + B_k^- u_k + B_k^+ u_{k+1} + w_k, w_k ~ N(0, Q_k),
//! with the control interpolated linearly between the node values u_k and u_{k+1}:
//!
//! ```text
//! A_k   = Phi(t_{k+1}, t_k)
//! B_k^- = ∫ (t_{k+1} - τ)/dt  Phi(t_{k+1}, τ) B dτ      over [t_k, t_{k+1}], dt = t_{k+1} - t_k
//! B_k^+ = ∫ (τ - t_k)/dt      Phi(t_{k+1}, τ) B dτ
//! Q_k   = ∫ Phi(t_{k+1}, τ) G G^T Phi(t_{k+1}, τ)^T dτ,   G = [0; sigma_n I3]
//! ```
//!
//! (the paper's (42)-(43) write A_k Phi^-1(τ, t_k), which is Phi(t_{k+1}, τ)). Phi is
//! the state transition matrix of A(t) = df/dx along the reference; times in TU, the
//! state in LU and VU, the control in LU/TU², so B_k^± map LU/TU² to the state's units
//! and Q_k is a covariance in the state's units.
//!
//! How: per interval one DOP853 integration (rtol = atol = 1e-12) of the reference
//! state, Psi(τ) = Phi(t_k, τ) (Psi' = -Psi A, so no inversion inside the loop) and the
//! integrals ∫ Psi B, ∫ s Psi B (s = (τ - t_k)/dt) and ∫ Psi B B^T Psi^T; then, with
//! A_k = Psi(t_{k+1})^-1 and Phi(t_{k+1}, τ) = A_k Psi(τ):
//! B_k^+ = A_k ∫ s Psi B, B_k^- = A_k ∫ (1 - s) Psi B, Q_k = sigma_n² A_k (∫ Psi B B^T Psi^T) A_k^T
//! (symmetrized). D = G G^T = sigma_n² B B^T, so the noise integral is sigma-free.
//! The integrator keeps its step size from interval to interval.
//!
//! Accuracy reached (tests): against Van Loan's block exponentials for a frozen CR3BP
//! Jacobian, 1e-16 to 7e-13 relative on every matrix; along the paper orbit (150 nodes)
//! the product A_148 ... A_0 matches a single-integration monodromy matrix to 1.5e-13
//! relative; one interval over [t_0, t_2] matches the two composed to 1e-11. On
//! non-uniform grids (steps jumping by 150x) every interval matches Van Loan to 3e-12;
//! along the 9:2 NRHO on 150 Sundman nodes the product matches the monodromy to 5e-11.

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

use crate::dynamics::cr3bp::Cr3bp;
use crate::dynamics::integrate::{Integrator, Tolerances};
use crate::error::{Error, Result};
use crate::linalg::Vec6;
use nalgebra::SVector;

/// Augmented state of one interval: x (6), Psi = Phi(t_k, τ) (36), ∫ Psi_v (18),
/// ∫ s Psi_v (18) with s = (τ - t_k)/dt, ∫ Psi_v Psi_v^T (36); Psi_v = Psi B, the
/// velocity columns of Psi (B = [0; I3]). All matrices column-major.
type Aug = SVector<f64, 114>;

const X: usize = 0;
const PSI: usize = 6;
const I0: usize = 42;
const I1: usize = 60;
const S: usize = 78;

/// Tolerances of the FOH integrations (rtol = atol = 1e-12; see `integrate`).
pub fn foh_tolerances() -> Tolerances {
    Tolerances::uniform(1e-12)
}

/// Right-hand side of the augmented interval equations, given the drift and the
/// Jacobian at the state: Psi' = -Psi A, and the three integrands.
#[inline(always)]
fn aug_rhs(tau: f64, t_k: f64, dt: f64, y: &Aug, f: &Vec6, a: &Mat6) -> Aug {
    let psi = Mat6::from_column_slice(&y.as_slice()[PSI..PSI + 36]);
    let dpsi = -(psi * a);
    let psi_v = psi.fixed_columns::<3>(3).into_owned();
    let s = (tau - t_k) / dt;
    let pp = psi_v * psi_v.transpose();
    let mut d = Aug::zeros();
    let ds = d.as_mut_slice();
    ds[X..X + 6].copy_from_slice(f.as_slice());
    ds[PSI..PSI + 36].copy_from_slice(dpsi.as_slice());
    ds[I0..I0 + 18].copy_from_slice(psi_v.as_slice());
    for (o, v) in ds[I1..I1 + 18].iter_mut().zip(psi_v.iter()) {
        *o = s * v;
    }
    ds[S..S + 36].copy_from_slice(pp.as_slice());
    d
}

/// One interval [t_k, t_k1] from the state x_k, with `model(x) = (f(x), A(x))`.
/// Returns x(t_k1) and the FOH matrices.
fn interval<M>(
    integ: &mut Integrator,
    model: &M,
    x_k: &Vec6,
    t_k: f64,
    t_k1: f64,
    sigma_n: f64,
) -> Result<(Vec6, FohInterval)>
where
    M: Fn(&Vec6) -> (Vec6, Mat6),
{
    let dt = t_k1 - t_k;
    let mut y = Aug::zeros();
    y.as_mut_slice()[X..X + 6].copy_from_slice(x_k.as_slice());
    y.as_mut_slice()[PSI..PSI + 36].copy_from_slice(Mat6::identity().as_slice());
    let mut rhs = |tau: f64, y: &Aug| {
        let x = Vec6::from_column_slice(&y.as_slice()[X..X + 6]);
        let (f, a) = model(&x);
        aug_rhs(tau, t_k, dt, y, &f, &a)
    };
    let mut t = t_k;
    integ.advance(&mut rhs, &mut t, &mut y, t_k1)?;
    let ys = y.as_slice();
    let x1 = Vec6::from_column_slice(&ys[X..X + 6]);
    let psi = Mat6::from_column_slice(&ys[PSI..PSI + 36]);
    // A_k = Phi(t_k1, t_k) = Psi(t_k1)^-1; over one interval Psi is near the
    // identity, so the inverse is well conditioned.
    let a_k = psi.try_inverse().ok_or_else(|| Error::Convergence {
        what: "FOH discretization".into(),
        reason: format!("singular Phi(t_k, t_k+1) on [{t_k}, {t_k1}]"),
    })?;
    let i0 = Mat63::from_column_slice(&ys[I0..I0 + 18]);
    let i1 = Mat63::from_column_slice(&ys[I1..I1 + 18]);
    let sm = Mat6::from_column_slice(&ys[S..S + 36]);
    // Phi(t_k1, τ) = A_k Psi(τ): B^+ = A_k ∫ s Psi_v, B^- = A_k ∫ (1 - s) Psi_v.
    let bp = a_k * i1;
    let bm = a_k * (i0 - i1);
    let q = a_k * sm * a_k.transpose() * (sigma_n * sigma_n);
    let q = 0.5 * (q + q.transpose());
    let out = FohInterval {
        dt,
        a: a_k,
        bm,
        bp,
        q,
    };
    let finite = out.a.iter().chain(out.q.iter()).all(|v| v.is_finite())
        && out.bm.iter().chain(out.bp.iter()).all(|v| v.is_finite())
        && x1.iter().all(|v| v.is_finite());
    if !finite {
        return Err(Error::Convergence {
            what: "FOH discretization".into(),
            reason: format!("non-finite matrices on [{t_k}, {t_k1}]"),
        });
    }
    Ok((x1, out))
}

fn check_sigma(sigma_n: f64) -> Result<()> {
    if sigma_n.is_finite() && sigma_n >= 0.0 {
        Ok(())
    } else {
        Err(Error::input(
            "sigma_n",
            format!("{sigma_n} must be finite and >= 0"),
        ))
    }
}

/// FOH discretization along the CR3BP reference from x(times\[0\]) = x0:
/// the reference means at every node and the N - 1 intervals' matrices, with
/// B = [0; I3] and G = [0; sigma_n I3]. `times` must be finite and strictly
/// increasing; the spacing may be anything (each interval has its own dt, and the
/// integrator lands on every node exactly).
pub fn discretize(
    model: &Cr3bp,
    x0: &Vec6,
    times: &[f64],
    sigma_n: f64,
) -> Result<(Vec<Vec6>, Vec<FohInterval>)> {
    let f = |x: &Vec6| (model.drift(x), model.jacobian(x));
    discretize_model(&f, x0, times, sigma_n)
}

/// FOH matrices of the time-invariant system x' = a x + B u + G w on the grid
/// `times` (the same integration, for checks against closed forms).
pub fn discretize_linear(a: &Mat6, times: &[f64], sigma_n: f64) -> Result<Vec<FohInterval>> {
    if a.iter().any(|v| !v.is_finite()) {
        return Err(Error::input("system matrix", "non-finite entry"));
    }
    let f = |_: &Vec6| (Vec6::zeros(), *a);
    discretize_model(&f, &Vec6::zeros(), times, sigma_n).map(|(_, ivs)| ivs)
}

/// The discretization for `model(x) = (f(x), A(x))`.
fn discretize_model<M>(
    model: &M,
    x0: &Vec6,
    times: &[f64],
    sigma_n: f64,
) -> Result<(Vec<Vec6>, Vec<FohInterval>)>
where
    M: Fn(&Vec6) -> (Vec6, Mat6),
{
    check_sigma(sigma_n)?;
    if times.len() < 2 {
        return Err(Error::input(
            "node times",
            format!("{} given, at least 2 needed", times.len()),
        ));
    }
    for (i, w) in times.windows(2).enumerate() {
        if !(w[0].is_finite() && w[1].is_finite() && w[1] > w[0]) {
            return Err(Error::input(
                format!("node times[{}]", i + 1),
                format!("{} must be finite and greater than {}", w[1], w[0]),
            ));
        }
    }
    if x0.iter().any(|v| !v.is_finite()) {
        return Err(Error::input(
            "reference initial state",
            "non-finite component",
        ));
    }
    let mut integ = Integrator::new(foh_tolerances())?;
    let mut means = Vec::with_capacity(times.len());
    let mut intervals = Vec::with_capacity(times.len() - 1);
    let mut x = *x0;
    means.push(x);
    for w in times.windows(2) {
        let (x1, iv) = interval(&mut integ, model, &x, w[0], w[1], sigma_n)?;
        x = x1;
        means.push(x);
        intervals.push(iv);
    }
    Ok((means, intervals))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::orbit::{correct_symmetric, propagate_stm, states_at};
    use crate::steering::nodes::uniform_times;
    use crate::units::MU_EARTH_MOON;
    use nalgebra::SMatrix;

    /// exp(m) by scaling and squaring with a 24-term Taylor series: after scaling
    /// |m| <= 1/2 the truncation is below 0.5^25/25! ~ 1e-33.
    fn expm<const K: usize>(m: &SMatrix<f64, K, K>) -> SMatrix<f64, K, K> {
        let norm = m.abs().row_sum().max();
        let mut sq = 0;
        let mut scale = 1.0;
        while norm * scale > 0.5 {
            scale *= 0.5;
            sq += 1;
        }
        let ms = m * scale;
        let mut term = SMatrix::<f64, K, K>::identity();
        let mut sum = term;
        for j in 1..=24 {
            term = term * ms / j as f64;
            sum += term;
        }
        for _ in 0..sq {
            sum = sum * sum;
        }
        sum
    }

    /// FOH matrices by Van Loan's block exponentials (independent of the integrator).
    fn van_loan(a: &Mat6, dt: f64, sigma_n: f64) -> FohInterval {
        // [x; u; r]' = [[A, B, 0], [0, 0, I], [0, 0, 0]] [x; u; r] with u(τ) = u_k + r τ,
        // r = (u_{k+1} - u_k)/dt: x(dt) = Φ x0 + Γ1 u_k + Γ2 r, so B^+ = Γ2/dt and
        // B^- = Γ1 - Γ2/dt.
        let mut m = SMatrix::<f64, 12, 12>::zeros();
        m.fixed_view_mut::<6, 6>(0, 0).copy_from(a);
        for i in 0..3 {
            m[(3 + i, 6 + i)] = 1.0;
            m[(6 + i, 9 + i)] = 1.0;
        }
        let e = expm(&(m * dt));
        let phi: Mat6 = e.fixed_view::<6, 6>(0, 0).into_owned();
        let g1: Mat63 = e.fixed_view::<6, 3>(0, 6).into_owned();
        let g2: Mat63 = e.fixed_view::<6, 3>(0, 9).into_owned();
        // Q: exp([[-A, D], [0, A^T]] dt) = [[., Φ^-1 Q], [0, Φ^T]].
        let mut c = SMatrix::<f64, 12, 12>::zeros();
        c.fixed_view_mut::<6, 6>(0, 0).copy_from(&(-a));
        c.fixed_view_mut::<6, 6>(6, 6).copy_from(&a.transpose());
        for i in 3..6 {
            c[(i, 6 + i)] = sigma_n * sigma_n;
        }
        let ec = expm(&(c * dt));
        let phi_t: Mat6 = ec.fixed_view::<6, 6>(6, 6).into_owned();
        let e12: Mat6 = ec.fixed_view::<6, 6>(0, 6).into_owned();
        FohInterval {
            dt,
            a: phi,
            bm: g1 - g2 / dt,
            bp: g2 / dt,
            q: phi_t.transpose() * e12,
        }
    }

    fn rel<const R: usize, const C: usize>(x: &SMatrix<f64, R, C>, y: &SMatrix<f64, R, C>) -> f64 {
        (x - y).norm() / y.norm()
    }

    fn paper_orbit() -> (Cr3bp, crate::dynamics::orbit::CorrectedOrbit) {
        let m = Cr3bp::new(MU_EARTH_MOON);
        let x0 = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0);
        let o = correct_symmetric(&m, &x0, 3.7247).unwrap();
        (m, o)
    }

    #[test]
    fn constant_system_matches_van_loan() {
        let m = Cr3bp::new(MU_EARTH_MOON);
        // The CR3BP Jacobian on the DRO and near the Moon (stiffer), frozen in time.
        let states = [
            Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0),
            Vec6::new(1.0, 0.05, 0.01, 0.1, -0.3, 0.0),
        ];
        for x in &states {
            let a = m.jacobian(x);
            for dt in [0.025, 0.3] {
                let sigma_n = 3e-3;
                let got = discretize_linear(&a, &[0.0, dt], sigma_n).unwrap()[0];
                let want = van_loan(&a, dt, sigma_n);
                let e = [
                    rel(&got.a, &want.a),
                    rel(&got.bm, &want.bm),
                    rel(&got.bp, &want.bp),
                    rel(&got.q, &want.q),
                ];
                // Integration at 1e-12 vs a series exact to rounding: measured 1e-16 to
                // 7e-13 relative (swapping B^- and B^+ would give 2e-2 to 2).
                assert!(e.iter().all(|v| *v < 1e-10), "dt {dt}: rel errors {e:?}");
            }
        }
    }

    #[test]
    fn non_uniform_grid_matches_van_loan_interval_by_interval() {
        // One integration across a grid whose steps jump by up to 150x in both
        // directions (the integrator carries its step proposal from node to node):
        // every interval must still match Van Loan's formulas for its own dt. The
        // Jacobian is frozen at a point 0.01 LU from the Moon (the stiffness of an
        // NRHO perilune, eigenvalues of A about ±156 per TU: the steps there are ten
        // times shorter, so that e^{A dt} stays below ~1e2) and on the DRO.
        let m = Cr3bp::new(MU_EARTH_MOON);
        let near_moon = Vec6::new(1.0 - MU_EARTH_MOON, 0.0, 0.01, 0.0, 1.2, 0.0);
        let base = [0.3, 0.002, 0.05, 0.3, 0.004, 0.004, 0.1, 0.0025, 0.2];
        let dro = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0);
        for (x, scale) in [(near_moon, 0.1), (dro, 1.0)] {
            let steps = base.map(|dt| dt * scale);
            let mut times = vec![0.0];
            for dt in steps {
                times.push(times.last().unwrap() + dt);
            }
            let a = m.jacobian(&x);
            let sigma_n = 3e-3;
            let got = discretize_linear(&a, &times, sigma_n).unwrap();
            assert_eq!(got.len(), steps.len());
            for (k, (iv, dt)) in got.iter().zip(&steps).enumerate() {
                let want = van_loan(&a, iv.dt, sigma_n);
                assert!((iv.dt - dt).abs() < 1e-15);
                let e = [
                    rel(&iv.a, &want.a),
                    rel(&iv.bm, &want.bm),
                    rel(&iv.bp, &want.bp),
                    rel(&iv.q, &want.q),
                ];
                // Measured 1e-14 to 3e-12 relative.
                assert!(
                    e.iter().all(|v| *v < 1e-10),
                    "interval {k} (dt {dt}): {e:?}"
                );
            }
        }
    }

    #[test]
    fn sundman_nodes_along_the_nrho_compose_to_the_monodromy() {
        // The NRHO on 150 nodes dense at perilune (dt ∝ r_2^1.5: steps from 2.4 min to
        // 4.1 h; uniform would be 64 min): the A_k compose to the monodromy matrix, the means are the orbit,
        // and two uneven neighbouring intervals compose as one.
        use crate::dynamics::correction::tests::nrho;
        use crate::steering::nodes::{node_times, NodeSpacing};
        let m = Cr3bp::new(MU_EARTH_MOON);
        let o = nrho();
        let sp = NodeSpacing::Sundman { exponent: 1.5 };
        let times = node_times(&m, &o.x0, o.period, 150, &sp).unwrap();
        let sigma_n = 3e-3;
        let (means, ivs) = discretize(&m, &o.x0, &times, sigma_n).unwrap();
        let prod = ivs.iter().fold(Mat6::identity(), |p, iv| iv.a * p);
        let e = rel(&prod, &o.monodromy);
        // Measured 4.6e-11 (the monodromy itself is integrated at 1e-13).
        assert!(e < 2e-10, "product vs monodromy: {e:e}");
        let xs = states_at(&m, &o.x0, 0.0, &times[1..]).unwrap();
        for (a, b) in means[1..].iter().zip(&xs) {
            assert!((a - b).norm() < 1e-10);
        }
        // The pair of intervals with the most uneven steps around perilune.
        let k = (0..ivs.len() - 1)
            .max_by(|&i, &j| {
                let r = |k: usize| (ivs[k].dt / ivs[k + 1].dt).ln().abs();
                r(i).total_cmp(&r(j))
            })
            .unwrap();
        let (_, one) = discretize(&m, &means[k], &[times[k], times[k + 2]], sigma_n).unwrap();
        let (a0, a1) = (&ivs[k], &ivs[k + 1]);
        assert!(rel(&(a1.a * a0.a), &one[0].a) < 1e-11);
        let q2 = a1.a * a0.q * a1.a.transpose() + a1.q;
        assert!(rel(&q2, &one[0].q) < 1e-10, "{:e}", rel(&q2, &one[0].q));
        let g2 = a1.a * (a0.bm + a0.bp) + a1.bm + a1.bp;
        assert!(rel(&g2, &(one[0].bm + one[0].bp)) < 1e-10);
    }

    #[test]
    fn product_of_a_k_is_the_monodromy_matrix() {
        let (m, o) = paper_orbit();
        let times = uniform_times(o.period, 150);
        assert_eq!(times.len(), 150);
        let (means, ivs) = discretize(&m, &o.x0, &times, 3e-3).unwrap();
        assert_eq!(ivs.len(), 149);
        assert_eq!(means.len(), 150);
        let mut prod = Mat6::identity();
        for iv in &ivs {
            prod = iv.a * prod;
        }
        let (_, mono) = propagate_stm(&m, &o.x0, 0.0, o.period).unwrap();
        let e = rel(&prod, &mono);
        // Measured 1.5e-13 relative (|Phi(T)| = 56).
        assert!(e < 1e-11, "product vs monodromy: {e:e}");
        // The means are the orbit: they match a separate propagation and close.
        let xs = states_at(&m, &o.x0, 0.0, &times[1..]).unwrap();
        for (a, b) in means[1..].iter().zip(&xs) {
            assert!((a - b).norm() < 1e-10);
        }
        assert!((means[149] - means[0]).norm() < 1e-10);
    }

    #[test]
    fn q_is_symmetric_psd_and_intervals_compose() {
        let (m, o) = paper_orbit();
        let sigma_n = 3e-3;
        let times = uniform_times(o.period, 150);
        let (_, ivs) = discretize(&m, &o.x0, &times, sigma_n).unwrap();
        for (k, iv) in ivs.iter().enumerate() {
            assert_eq!(iv.q, iv.q.transpose());
            let ev = iv.q.symmetric_eigen().eigenvalues;
            let max = ev.max();
            assert!(
                max > 0.0 && ev.min() >= -1e-12 * max,
                "Q_{k} eigenvalues {ev:?}"
            );
            // Noise only in velocity over dt: the velocity block ≈ sigma_n^2 dt I.
            let qv = iv.q[(4, 4)] / (sigma_n * sigma_n * iv.dt);
            assert!((qv - 1.0).abs() < 0.05, "Q_{k}[vy,vy] / (s^2 dt) = {qv}");
        }
        // Semigroup: one interval over [t_0, t_2] equals two composed.
        let (_, one) = discretize(&m, &o.x0, &[times[0], times[2]], sigma_n).unwrap();
        let (a0, a1) = (&ivs[0], &ivs[1]);
        assert!(rel(&(a1.a * a0.a), &one[0].a) < 1e-11);
        let q2 = a1.a * a0.q * a1.a.transpose() + a1.q;
        assert!(rel(&q2, &one[0].q) < 1e-10, "{:e}", rel(&q2, &one[0].q));
        // Zero-order-hold parts (B^- + B^+) compose as Γ = A_1 Γ_0 + Γ_1.
        let g2 = a1.a * (a0.bm + a0.bp) + a1.bm + a1.bp;
        assert!(rel(&g2, &(one[0].bm + one[0].bp)) < 1e-10);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let m = Cr3bp::new(MU_EARTH_MOON);
        let x0 = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0);
        assert!(discretize(&m, &x0, &[0.0], 1e-3).is_err());
        let err = discretize(&m, &x0, &[0.0, 1.0, 1.0], 1e-3)
            .unwrap_err()
            .to_string();
        assert!(err.contains("times[2]"), "{err}");
        assert!(discretize(&m, &x0, &[0.0, 1.0], f64::NAN).is_err());
        assert!(discretize_linear(&Mat6::identity(), &[0.0, 0.0], 1.0).is_err());
    }
}
