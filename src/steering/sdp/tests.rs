//! Worked examples of the SDP. FOH matrices here come from closed forms (double
//! integrator) or from matrix exponentials (Clohessy–Wiltshire), computed in the tests.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{Matrix2, SMatrix};

use super::assembly::assemble;
use super::layout::tri;
use super::scaling::Scaled;
use super::*;
use crate::linalg::{Mat63, Vec6};

/// FOH of the decoupled double integrator r'' = u + noise (three axes), closed form.
pub(super) fn double_integrator(dt: f64, sigma: f64) -> FohInterval {
    let i3 = Mat3::identity();
    let mut a = Mat6::identity();
    a.fixed_view_mut::<3, 3>(0, 3).copy_from(&(i3 * dt));
    let mut bm = Mat63::zeros();
    bm.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(i3 * (dt * dt / 3.0)));
    bm.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(i3 * (dt / 2.0)));
    let mut bp = Mat63::zeros();
    bp.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(i3 * (dt * dt / 6.0)));
    bp.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(i3 * (dt / 2.0)));
    let s2 = sigma * sigma;
    let mut q = Mat6::zeros();
    q.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(i3 * (s2 * dt.powi(3) / 3.0)));
    q.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(i3 * (s2 * dt * dt / 2.0)));
    q.fixed_view_mut::<3, 3>(3, 0)
        .copy_from(&(i3 * (s2 * dt * dt / 2.0)));
    q.fixed_view_mut::<3, 3>(3, 3).copy_from(&(i3 * (s2 * dt)));
    FohInterval { dt, a, bm, bp, q }
}

/// FOH of a constant-A system x' = A x + B u + G w by matrix exponentials:
/// exp([[A, B, 0], [0, 0, I], [0, 0, 0]] dt) holds Gamma = ∫ e^{A s} B ds and
/// F = ∫ e^{A(dt - s)} B s ds, so B+ = F / dt and B- = Gamma - F / dt; Van Loan's
/// exp([[-A, G G^T], [0, A^T]] dt) gives Q = E22^T E12.
pub(super) fn constant_foh(ac: &Mat6, dt: f64, sigma: f64) -> FohInterval {
    let mut m = SMatrix::<f64, 12, 12>::zeros();
    m.fixed_view_mut::<6, 6>(0, 0).copy_from(ac);
    m.fixed_view_mut::<3, 3>(3, 6).copy_from(&Mat3::identity());
    m.fixed_view_mut::<3, 3>(6, 9).copy_from(&Mat3::identity());
    let e = (m * dt).exp();
    let a: Mat6 = e.fixed_view::<6, 6>(0, 0).into();
    let gamma: Mat63 = e.fixed_view::<6, 3>(0, 6).into();
    let f: Mat63 = e.fixed_view::<6, 3>(0, 9).into();
    let mut d = Mat6::zeros();
    d.fixed_view_mut::<3, 3>(3, 3)
        .copy_from(&(Mat3::identity() * sigma * sigma));
    let mut v = SMatrix::<f64, 12, 12>::zeros();
    v.fixed_view_mut::<6, 6>(0, 0).copy_from(&(-ac));
    v.fixed_view_mut::<6, 6>(0, 6).copy_from(&d);
    v.fixed_view_mut::<6, 6>(6, 6).copy_from(&ac.transpose());
    let ev = (v * dt).exp();
    let e12: Mat6 = ev.fixed_view::<6, 6>(0, 6).into();
    let e22: Mat6 = ev.fixed_view::<6, 6>(6, 6).into();
    let q = e22.transpose() * e12;
    FohInterval {
        dt,
        a,
        bm: gamma - f / dt,
        bp: f / dt,
        q: 0.5 * (q + q.transpose()),
    }
}

/// Clohessy–Wiltshire (Hill) relative motion about a circular orbit of rate n.
pub(super) fn hill(n: f64) -> Mat6 {
    let mut ac = Mat6::zeros();
    ac.fixed_view_mut::<3, 3>(0, 3).copy_from(&Mat3::identity());
    ac[(3, 0)] = 3.0 * n * n;
    ac[(5, 2)] = -n * n;
    ac[(3, 4)] = 2.0 * n;
    ac[(4, 3)] = -2.0 * n;
    ac
}

pub(super) fn diag(r: [f64; 3], v: [f64; 3]) -> Mat6 {
    Mat6::from_diagonal(&Vec6::new(r[0], r[1], r[2], v[0], v[1], v[2]))
}

fn sqrtm2(m: &Matrix2<f64>) -> Matrix2<f64> {
    let e = m.symmetric_eigen();
    let d = Matrix2::from_diagonal(&e.eigenvalues.map(f64::sqrt));
    e.eigenvectors * d * e.eigenvectors.transpose()
}

fn assert_spd(p: &Mat6, what: &str) {
    assert!(
        (p - p.transpose()).abs().max() <= 1e-14 * p.abs().max(),
        "{what} asymmetric"
    );
    let ev = p.symmetric_eigen().eigenvalues;
    assert!(ev.min() > 0.0, "{what} not PD: eigenvalues {ev:?}");
}

#[test]
fn clarabel_svec_convention_scales_off_diagonals_by_sqrt2() {
    // minimize t subject to [[1, 1], [1, t]] >= 0: the answer is t = 1 exactly.
    // The cone vector is (z00, sqrt2 z01, z11) = b - A x with x = t.
    let sqrt2 = std::f64::consts::SQRT_2;
    let a = CscMatrix::new(3, 1, vec![0, 1], vec![2], vec![-1.0]);
    let b = [1.0, sqrt2 * 1.0, 0.0];
    let settings = DefaultSettings {
        verbose: false,
        ..DefaultSettings::default()
    };
    let mut s = DefaultSolver::new(
        &CscMatrix::zeros((1, 1)),
        &[1.0],
        &a,
        &b,
        &[SupportedConeT::PSDTriangleConeT(2)],
        settings,
    )
    .unwrap();
    s.solve();
    assert_eq!(s.solution.status, SolverStatus::Solved);
    assert!(
        (s.solution.x[0] - 1.0).abs() < 1e-7,
        "t = {}",
        s.solution.x[0]
    );
}

#[test]
fn assembly_reproduces_the_matrix_recursion_and_cones() {
    // A feasible point built from arbitrary gains through the exact recursion, and
    // Y = U P^-1 U^T: the equality rows must vanish and the cone slacks must be the
    // scaled svec of [[P, U^T], [U, Y]], enumerated independently here.
    let ivs: Vec<FohInterval> = (0..4)
        .map(|k| constant_foh(&hill(0.7 + 0.1 * k as f64), 0.3 + 0.05 * k as f64, 0.2))
        .collect();
    let gains: Vec<Mat36> = (0..5)
        .map(|k| Mat36::from_fn(|c, d| 0.1 * ((3 * k + 5 * c + 7 * d) % 11) as f64 - 0.5))
        .collect();
    let p0 = Mat6::from_fn(|i, j| {
        if i == j {
            2.0
        } else {
            0.1 / (1 + i + j) as f64
        }
    });
    let mut p = vec![p0];
    for (k, iv) in ivs.iter().enumerate() {
        let acl = iv.a + iv.bm * gains[k];
        let inv = (Mat6::identity() - iv.bp * gains[k + 1])
            .try_inverse()
            .unwrap();
        let next = inv * (acl * p[k] * acl.transpose() + iv.q) * inv.transpose();
        p.push(0.5 * (next + next.transpose()));
    }
    let scaled: Vec<Scaled> = ivs
        .iter()
        .map(|iv| Scaled {
            dt: iv.dt,
            a: iv.a,
            bm: iv.bm,
            bp: iv.bp,
            q: iv.q,
        })
        .collect();
    let all = Group {
        state: (0..6).collect(),
        control: (0..3).collect(),
    };
    assert_eq!(coupling_groups(&ivs, &p[0], &p[4]), vec![all.clone()]);
    let conic = assemble(&scaled, &p[0], &p[4], &[all]);
    let lay = &conic.layout.groups[0];
    let mut x = vec![0.0; conic.layout.n];
    let mut zs = Vec::new();
    for k in 0..5 {
        let u = gains[k] * p[k];
        let y = u * p[k].try_inverse().unwrap() * u.transpose();
        if let Some(o) = lay.p[k] {
            for j in 0..6 {
                for i in 0..=j {
                    x[o + tri(i, j)] = p[k][(i, j)];
                }
            }
        }
        x[lay.u[k]..lay.u[k] + 18].copy_from_slice(u.as_slice());
        for j in 0..3 {
            for i in 0..=j {
                x[lay.y[k] + tri(i, j)] = y[(i, j)];
            }
        }
        let mut z = SMatrix::<f64, 9, 9>::zeros();
        z.fixed_view_mut::<6, 6>(0, 0).copy_from(&p[k]);
        z.fixed_view_mut::<3, 6>(6, 0).copy_from(&u);
        z.fixed_view_mut::<6, 3>(0, 6).copy_from(&u.transpose());
        z.fixed_view_mut::<3, 3>(6, 6).copy_from(&y);
        zs.push(z);
    }
    // A x by walking the CSC columns.
    let a = &conic.a;
    let mut ax = vec![0.0; a.m];
    for (col, xc) in x.iter().enumerate() {
        for idx in a.colptr[col]..a.colptr[col + 1] {
            ax[a.rowval[idx]] += a.nzval[idx] * xc;
        }
    }
    let n_eq = 21 * 4;
    for (r, (axr, br)) in ax.iter().zip(&conic.b).take(n_eq).enumerate() {
        assert!((axr - br).abs() < 1e-12, "recursion row {r}: {axr} vs {br}");
    }
    for (k, z) in zs.iter().enumerate() {
        let mut idx = n_eq + 45 * k;
        for col in 0..9 {
            for row in 0..=col {
                let want = if row == col {
                    z[(row, col)]
                } else {
                    std::f64::consts::SQRT_2 * z[(row, col)]
                };
                let got = conic.b[idx] - ax[idx];
                assert!(
                    (got - want).abs() < 1e-12,
                    "cone {k} ({row},{col}): {got} vs {want}"
                );
                idx += 1;
            }
        }
    }
}

#[test]
fn free_evolution_target_needs_no_control() {
    // If PN* is what the noisy double integrator reaches uncontrolled, U = Y = 0 is
    // feasible with zero energy, hence optimal; the SDP must find P_k = free P_k.
    let ivs: Vec<FohInterval> = (0..20).map(|_| double_integrator(0.05, 0.3)).collect();
    let p0 = diag([1.0, 2.0, 0.5], [0.5, 1.0, 2.0]);
    let mut free = vec![p0];
    for iv in &ivs {
        let last = *free.last().unwrap();
        free.push(iv.a * last * iv.a.transpose() + iv.q);
    }
    let sol = solve(&ivs, &p0, &free[20], &SdpOptions::default()).unwrap();
    assert_eq!(sol.summary.status, PlanStatus::Solved);
    assert!(
        sol.summary.objective.abs() < 1e-7,
        "objective {}",
        sol.summary.objective
    );
    for (k, (p, f)) in sol.p.iter().zip(&free).enumerate() {
        let err = (p - f).norm() / f.norm();
        // Interior-point accuracy at the default 1e-8 tolerances.
        assert!(err < 1e-5, "node {k}: relative error {err:e}");
    }
}

/// Continuous-time minimum energy E ∫ |u|^2 dt steering the noiseless double
/// integrator from N(0, S0) to N(0, S1) over T, per axis (2x2 blocks [r, v]):
/// the optimal transport cost for c(x0, x1) = (x1 - Phi x0)^T G^-1 (x1 - Phi x0),
/// G the controllability Gramian, i.e. the squared Wasserstein distance between
/// N(0, G^-1/2 Phi S0 Phi^T G^-1/2) and N(0, G^-1/2 S1 G^-1/2).
pub(super) fn double_integrator_energy(s0: &Matrix2<f64>, s1: &Matrix2<f64>, t: f64) -> f64 {
    let phi = Matrix2::new(1.0, t, 0.0, 1.0);
    let g = Matrix2::new(t.powi(3) / 3.0, t * t / 2.0, t * t / 2.0, t);
    let gi = sqrtm2(&g).try_inverse().unwrap();
    let a = gi * phi * s0 * phi.transpose() * gi;
    let b = gi * s1 * gi;
    let ra = sqrtm2(&a);
    a.trace() + b.trace() - 2.0 * sqrtm2(&(ra * b * ra)).trace()
}

#[test]
fn noiseless_double_integrator_matches_optimal_transport_energy() {
    let t = 1.0;
    // Per axis (position variance, covariance, velocity variance) at 0 and T.
    let start = [(1.0, 0.0, 1.0), (0.5, 0.1, 2.0), (2.0, -0.3, 0.4)];
    let end = [(2.0, -0.5, 0.5), (1.5, 0.4, 1.0), (0.3, 0.0, 0.3)];
    let to6 = |ax: &[(f64, f64, f64); 3]| {
        let mut p = Mat6::zeros();
        for (i, (rr, rv, vv)) in ax.iter().enumerate() {
            p[(i, i)] = *rr;
            p[(i, i + 3)] = *rv;
            p[(i + 3, i)] = *rv;
            p[(i + 3, i + 3)] = *vv;
        }
        p
    };
    let exact: f64 = start
        .iter()
        .zip(end.iter())
        .map(|(a, b)| {
            let s0 = Matrix2::new(a.0, a.1, a.1, a.2);
            let s1 = Matrix2::new(b.0, b.1, b.1, b.2);
            double_integrator_energy(&s0, &s1, t)
        })
        .sum();
    let mut errors = Vec::new();
    for n in [20, 40] {
        let ivs: Vec<FohInterval> = (0..n)
            .map(|_| double_integrator(t / n as f64, 0.0))
            .collect();
        let sol = solve(&ivs, &to6(&start), &to6(&end), &SdpOptions::default()).unwrap();
        errors.push((sol.summary.objective - exact).abs() / exact);
        assert!(
            sol.summary.relaxation_gap < 1e-5,
            "gap {}",
            sol.summary.relaxation_gap
        );
    }
    // Second-order convergence of the FOH + trapezoid discretization.
    assert!(errors[1] < 2e-3, "relative error {errors:?}");
    assert!(errors[0] / errors[1] > 3.0, "convergence {errors:?}");
}

#[test]
fn hill_problem_relaxation_is_tight_and_gains_reproduce_the_plan() {
    let n_rate = 1.0;
    let nodes = 60;
    let dt = 2.0 * std::f64::consts::PI / (nodes - 1) as f64;
    let ivs: Vec<FohInterval> = (0..nodes - 1)
        .map(|_| constant_foh(&hill(n_rate), dt, 0.05))
        .collect();
    let p0 = diag([1.0, 1.0, 1.0], [0.1, 0.1, 0.1]);
    let pn = diag([0.25, 0.5, 0.25], [0.02, 0.05, 0.02]);
    // The residual gap is the interior point's distance from the cone boundary,
    // which shrinks with the tolerance (about 1e-4 at 1e-8, 1e-6 at 1e-10).
    let options = SdpOptions {
        tol_gap: 1e-10,
        tol_feas: 1e-10,
        ..SdpOptions::default()
    };
    let sol = solve(&ivs, &p0, &pn, &options).unwrap();
    let s = &sol.summary;
    assert_eq!(s.status, PlanStatus::Solved);
    assert!(s.objective > 0.0);
    assert!(
        s.relaxation_gap < 2e-5,
        "relaxation gap {:e}",
        s.relaxation_gap
    );
    assert!(
        s.recursion_consistency < 1e-5,
        "recursion consistency {:e}",
        s.recursion_consistency
    );
    assert_eq!(sol.p[0], p0);
    assert_eq!(sol.p[nodes - 1], pn);
    for (k, p) in sol.p.iter().enumerate() {
        assert_spd(p, &format!("P_{k}"));
    }
    // The gains are U P^-1 of the returned (unscaled) solution.
    for k in 0..nodes {
        let err = (sol.gains[k] * sol.p[k] - sol.u[k]).norm() / sol.u[k].norm();
        assert!(err < 1e-9, "K_{k} P_{k} != U_{k}: {err:e}");
    }
}

#[test]
fn separable_blocks_solve_as_the_coupled_problem() {
    // Hill's out-of-plane motion (z, vz, uz) is decoupled from the in-plane one, so
    // the block-diagonal problem (6x6 and 3x3 cones) must reproduce the full one.
    let dt = 2.0 * std::f64::consts::PI / 30.0;
    let ivs: Vec<FohInterval> = (0..30)
        .map(|_| constant_foh(&hill(1.0), dt, 0.05))
        .collect();
    let p0 = diag([1.0, 1.0, 1.0], [0.1, 0.1, 0.1]);
    let pn = diag([0.25, 0.5, 0.25], [0.02, 0.05, 0.02]);
    let groups = coupling_groups(&ivs, &p0, &pn);
    assert_eq!(
        groups,
        vec![
            Group {
                state: vec![0, 1, 3, 4],
                control: vec![0, 1]
            },
            Group {
                state: vec![2, 5],
                control: vec![2]
            },
        ]
    );
    let split = solve(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
    let full = solve(
        &ivs,
        &p0,
        &pn,
        &SdpOptions {
            decouple: false,
            ..SdpOptions::default()
        },
    )
    .unwrap();
    let (js, jf) = (split.summary.objective, full.summary.objective);
    assert!((js - jf).abs() < 1e-6 * jf, "objectives {js} vs {jf}");
    for k in 0..31 {
        let err = (split.p[k] - full.p[k]).norm() / full.p[k].norm();
        assert!(err < 1e-5, "P_{k} differs by {err:e}");
        assert_eq!(split.p[k][(0, 2)], 0.0);
    }
}

#[test]
fn unactuated_system_with_unreachable_target_is_infeasible() {
    // B- = B+ = 0: the covariance evolves on its own, so any other PN* contradicts it.
    let ivs: Vec<FohInterval> = (0..10)
        .map(|_| {
            let mut iv = double_integrator(0.1, 0.1);
            iv.bm = Mat63::zeros();
            iv.bp = Mat63::zeros();
            iv
        })
        .collect();
    let p0 = diag([1.0; 3], [1.0; 3]);
    let err = solve(&ivs, &p0, &p0, &SdpOptions::default()).unwrap_err();
    match &err {
        Error::Solver(f) => assert!(
            matches!(
                f.status(),
                Some(
                    SolverStatus::PrimalInfeasible
                        | SolverStatus::AlmostPrimalInfeasible
                        | SolverStatus::DualInfeasible
                        | SolverStatus::AlmostDualInfeasible
                )
            ),
            "{err}"
        ),
        other => panic!("expected a solver error, got {other}"),
    }
    assert!(err.to_string().contains("Infeasible"), "{err}");
}

#[test]
fn iteration_limit_is_an_error_not_a_plan() {
    let ivs: Vec<FohInterval> = (0..10).map(|_| double_integrator(0.1, 0.1)).collect();
    let p0 = diag([1.0; 3], [1.0; 3]);
    let pn = diag([0.5; 3], [0.5; 3]);
    let options = SdpOptions {
        max_iter: 2,
        ..SdpOptions::default()
    };
    let err = solve(&ivs, &p0, &pn, &options).unwrap_err();
    let text = err.to_string();
    assert!(
        text.contains("MaxIterations") && text.contains("hint: raise the iteration limit"),
        "{err}"
    );
}

/// Hill's equations on 40 uneven steps (dt from 0.2 to 1.8 times the mean).
fn uneven_hill() -> (Vec<FohInterval>, Mat6, Mat6) {
    let mean = 2.0 * std::f64::consts::PI / 40.0;
    let ivs = (0..40)
        .map(|k| {
            constant_foh(
                &hill(1.0),
                mean * (1.0 + 0.8 * (0.7 * k as f64).sin()),
                0.05,
            )
        })
        .collect();
    let p0 = diag([1.0, 1.0, 1.0], [0.1, 0.1, 0.1]);
    let pn = diag([0.25, 0.5, 0.25], [0.02, 0.05, 0.02]);
    (ivs, p0, pn)
}

#[test]
fn bridge_scaling_is_a_change_of_variables() {
    // The per-node scaling moves the conditioning, not the problem: both scalings
    // reach the same optimum (at 1e-10, so that both are close to it), and the bridge
    // factors really differ from node to node.
    let (ivs, p0, pn) = uneven_hill();
    let with = |scaling| SdpOptions {
        scaling,
        tol_gap: 1e-10,
        tol_feas: 1e-10,
        sensitivity_tolerance: None,
        ..SdpOptions::default()
    };
    let diag_sol = solve(&ivs, &p0, &pn, &with(ScalingMode::Boundary)).unwrap();
    let bridge = solve(&ivs, &p0, &pn, &with(ScalingMode::Bridge)).unwrap();
    let (jd, jb) = (diag_sol.summary.objective, bridge.summary.objective);
    // Measured 1.8e-8 relative (the diagonal scaling stops further from the optimum).
    assert!((jd - jb).abs() < 1e-7 * jb, "objectives {jd} vs {jb}");
    for k in 0..ivs.len() + 1 {
        let e = (diag_sol.p[k] - bridge.p[k]).norm() / bridge.p[k].norm();
        assert!(e < 1e-5, "P_{k}: {e:e}");
    }
    assert!(
        bridge.summary.relaxation_gap < 1e-6,
        "{:e}",
        bridge.summary.relaxation_gap
    );
    let sc = NodeScaling::new(ScalingMode::Bridge, &ivs, &p0, &pn).unwrap();
    let (a, b) = (sc.cov_to_scaled(0, &p0), sc.cov_to_scaled(20, &p0));
    assert!((a - b).norm() > 1e-2 * a.norm(), "the factors do not vary");
}

#[test]
fn scaled_functionals_reproduce_linear_functions_of_p() {
    // The seam for linear constraints on P_k: tr(M P) = tr(M~ P~) at every node, for
    // a symmetric M that is not diagonal, with both scalings.
    let (ivs, p0, pn) = uneven_hill();
    let p = Mat6::from_fn(|i, j| {
        if i == j {
            2.0
        } else {
            0.3 / (1.0 + (i + 2 * j) as f64)
        }
    });
    let p = 0.5 * (p + p.transpose());
    let m = Mat6::from_fn(|i, j| ((i * 7 + j * 3) % 5) as f64 - 2.0);
    let m = m + m.transpose();
    for mode in [ScalingMode::Boundary, ScalingMode::Bridge] {
        let sc = NodeScaling::new(mode, &ivs, &p0, &pn).unwrap();
        for k in [0, 7, 40] {
            let want = (m * p).trace();
            let got = (sc.cov_functional_to_scaled(k, &m) * sc.cov_to_scaled(k, &p)).trace();
            assert!(
                (got - want).abs() < 1e-12 * want.abs(),
                "{mode:?} node {k}: {got} vs {want}"
            );
            let back = sc.cov_from_scaled(k, &sc.cov_to_scaled(k, &p));
            assert!((back - p).norm() < 1e-13 * p.norm());
        }
    }
}

#[test]
fn plan_carries_its_measured_p_sensitivity() {
    // The summary's sensitivity is the change to the second solve at the tighter
    // tolerance: re-measured here from an independent solve at that tolerance.
    let (ivs, p0, pn) = uneven_hill();
    let sol = solve(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
    let ps = sol.summary.p_sensitivity.clone().expect("measured");
    assert_eq!((ps.tolerance, ps.compared_tolerance), (1e-8, 1e-10));
    let tight = SdpOptions {
        tol_gap: 1e-10,
        tol_feas: 1e-10,
        sensitivity_tolerance: None,
        ..SdpOptions::default()
    };
    let other = solve(&ivs, &p0, &pn, &tight).unwrap();
    let s = Scaling::from_boundary(&p0, ivs.iter().map(|iv| iv.dt).sum()).state();
    let sc = |p: &Mat6| Mat6::from_fn(|i, j| p[(i, j)] / (s[i] * s[j]));
    let (mut worst, mut at) = (0.0f64, 0);
    for (k, (a, b)) in sol.p.iter().zip(&other.p).enumerate() {
        let e = sc(&(b - a)).norm() / sc(a).norm();
        if e > worst {
            (worst, at) = (e, k);
        }
    }
    assert_eq!((ps.max_rel_change, ps.node), (worst, at));
    assert!(worst > 0.0 && worst < 1e-3, "{worst:e}");
    assert!(ps.max_whitened_change >= worst * 1e-3 && ps.max_whitened_change < 1e-2);
    let dj = (other.summary.objective - sol.summary.objective).abs() / sol.summary.objective;
    assert_eq!(ps.objective_rel_change, dj);
    let none = SdpOptions {
        sensitivity_tolerance: None,
        ..SdpOptions::default()
    };
    assert!(solve(&ivs, &p0, &pn, &none)
        .unwrap()
        .summary
        .p_sensitivity
        .is_none());
}

#[test]
fn a_deferred_comparison_gives_the_plan_and_the_measure_of_the_joined_solve() {
    // The solution comes without its measure, and the measure attached later is the
    // joined solve's: the same solves, bit for bit.
    let (ivs, p0, pn) = uneven_hill();
    let joined = solve(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
    let (mut first, comparison) = solve_deferred(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
    assert!(first.summary.p_sensitivity.is_none());
    assert_eq!((&first.p, &first.gains), (&joined.p, &joined.gains));
    let mut c = comparison.expect("a comparison at 1e-10");
    assert_eq!(c.tolerance(), 1e-10);
    let mut polls = 0;
    while let Some(left) = c.attach_within(&mut first, Some(std::time::Duration::ZERO)) {
        assert!(first.summary.p_sensitivity.is_none());
        c = left;
        polls += 1;
        std::thread::sleep(std::time::Duration::from_millis(1));
        assert!(polls < 60_000, "the comparison never ended");
    }
    // Wall-clock times aside, the summaries agree.
    first.summary.solve_seconds = joined.summary.solve_seconds;
    assert_eq!(first.summary, joined.summary);
    assert!(first.summary.p_sensitivity.is_some());
    // Without a comparison tolerance nothing is left running.
    let none = SdpOptions {
        sensitivity_tolerance: None,
        ..SdpOptions::default()
    };
    assert!(solve_deferred(&ivs, &p0, &pn, &none).unwrap().1.is_none());
}

#[test]
fn bad_inputs_are_named() {
    let ivs: Vec<FohInterval> = (0..3).map(|_| double_integrator(0.1, 0.1)).collect();
    let good = diag([1.0; 3], [1.0; 3]);
    let mut indefinite = good;
    indefinite[(2, 2)] = -1.0;
    let err = solve(&ivs, &good, &indefinite, &SdpOptions::default()).unwrap_err();
    assert!(err.to_string().contains("PN*"), "{err}");
    let mut nan = ivs.clone();
    nan[1].q[(0, 0)] = f64::NAN;
    let err = solve(&nan, &good, &good, &SdpOptions::default()).unwrap_err();
    assert!(err.to_string().contains("interval 1 Q"), "{err}");
    let err = solve(&[], &good, &good, &SdpOptions::default()).unwrap_err();
    assert!(err.to_string().contains("interval"), "{err}");
}

#[test]
fn auto_scaling_keeps_the_diagonal_one_for_decoupled_data() {
    // Hill's equations never couple z with the plane: `Auto` must be the diagonal
    // scaling there, bit for bit (the paper scenarios' plans rest on it).
    let (ivs, p0, pn) = uneven_hill();
    assert!(coupling_groups(&ivs, &p0, &pn).len() > 1);
    let with = |scaling| SdpOptions {
        scaling,
        sensitivity_tolerance: None,
        ..SdpOptions::default()
    };
    let auto = solve(&ivs, &p0, &pn, &with(ScalingMode::Auto)).unwrap();
    let diag = solve(&ivs, &p0, &pn, &with(ScalingMode::Boundary)).unwrap();
    assert_eq!(auto.p, diag.p);
    assert_eq!(auto.gains, diag.gains);
}

#[test]
fn covariance_constraints_hold_under_both_scalings() {
    // The constraint rows go through the node scaling (G~ = L_k^T G L_k and the
    // log-determinant's shift by 2 ln det L_k,rr): a binding variance cap and a binding
    // log-determinant floor give the same plan with the diagonal and the bridge scaling.
    let (ivs, p0, pn) = uneven_hill();
    let with = |scaling| SdpOptions {
        scaling,
        tol_gap: 1e-10,
        tol_feas: 1e-10,
        sensitivity_tolerance: None,
        ..SdpOptions::default()
    };
    let free = solve(&ivs, &p0, &pn, &with(ScalingMode::Boundary)).unwrap();
    let a = Vec6::new(0.6, 0.8, 0.0, 0.0, 0.0, 0.0);
    let (kc, kd) = (20, 35);
    let cap = 0.8 * (a.transpose() * free.p[kc] * a)[(0, 0)];
    let prr = |p: &Mat6| p.fixed_view::<3, 3>(0, 0).into_owned();
    let floor = super::ln_det3(&prr(&free.p[kd])) + 0.3;
    let cons = [
        CovConstraint::variance_cap(kc, &a, cap),
        CovConstraint {
            terms: vec![],
            log_det: Some((kd, 1.0)),
            rhs: -floor,
        },
    ];
    let mut objectives = Vec::new();
    for mode in [ScalingMode::Boundary, ScalingMode::Bridge] {
        let sol = solve_constrained(&ivs, &p0, &pn, &cons, &with(mode)).unwrap();
        let v = (a.transpose() * sol.p[kc] * a)[(0, 0)];
        assert!(v <= cap * (1.0 + 1e-6), "{mode:?}: cap {v} > {cap}");
        assert!(
            v >= cap * (1.0 - 1e-4),
            "{mode:?}: the cap does not bind ({v} < {cap})"
        );
        let ld = super::ln_det3(&prr(&sol.p[kd]));
        assert!(ld >= floor - 1e-6, "{mode:?}: ln det {ld} < {floor}");
        assert!(
            ld <= floor + 1e-3,
            "{mode:?}: the floor does not bind ({ld} > {floor})"
        );
        assert!(sol.summary.objective > free.summary.objective);
        objectives.push(sol.summary.objective);
    }
    let (jd, jb) = (objectives[0], objectives[1]);
    assert!((jd - jb).abs() < 1e-6 * jb, "objectives {jd} vs {jb}");
}
