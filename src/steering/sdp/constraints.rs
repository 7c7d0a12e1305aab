//! Convex constraints on the planned covariances, appended to the steering SDP: each
//! is
//!
//! ```text
//! sum_j tr(G_j P_{k_j}) - w ln det(P_{k,rr}) <= rhs,     G_j symmetric, w >= 0,
//! ```
//!
//! linear in the P_k when w = 0 (a variance cap a^T P_k a <= c, or a linearized bound
//! that involves many nodes), convex for w > 0 (the log-determinant of a node's 3x3
//! position block: a Gaussian density bound). Robust planning
//! ([`crate::steering::robust`]) builds them; the SDP only appends them:
//!
//! - the linear parts are pushed through the node's state scaling
//!   (G~ = L_k^T G L_k, so that tr(G P_k) = tr(G~ P~_k): the diagonal S or the bridge
//!   factor, whichever the SDP chose) and each row is divided by its largest
//!   coefficient;
//! - one nonnegative-cone row per constraint, after all the steering rows; terms at the
//!   fixed boundary nodes move to the right-hand side;
//! - a log-determinant is t_1 + t_2 + t_3 <= ln det X with the standard lifting (one
//!   per node, shared by the rows that name it)
//!   (Ben-Tal and Nemirovski): [[X, Z], [Z^T, Diag(Z)]] PSD with Z lower triangular and
//!   t_i <= ln Z_ii, each an exponential cone (t_i, 1, Z_ii) (clarabel's cone
//!   s_3 >= s_2 e^(s_1 / s_2)). Z and t are new variables after the steering ones;
//!   -w (t_1 + t_2 + t_3) stands for -w ln det X in the row, exact at the optimum.
//!
//! The sign-flip argument that splits the SDP into independent blocks
//! ([`super::coupling_groups`]) needs the constraints to be invariant too: a G_j with
//! an entry that joins two blocks (a variance cap along a direction with in-plane and
//! out-of-plane components) joins them, which [`couplings`] tells the grouping. The
//! log-determinant is invariant under the flip and joins nothing.

use clarabel::algebra::CscMatrix;
use clarabel::solver::SupportedConeT;

use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat6};
use crate::steering::sdp::layout::{tri, Layout};
use crate::steering::sdp::scaling::NodeScaling;

/// One convex constraint on the covariances (see the module docs), normalized units.
#[derive(Debug, Clone, PartialEq)]
pub struct CovConstraint {
    /// (node k, G): the term tr(G P_k); G symmetric.
    pub terms: Vec<(usize, Mat6)>,
    /// (node k, w >= 0): the term -w ln det P_{k,rr}.
    pub log_det: Option<(usize, f64)>,
    pub rhs: f64,
}

impl CovConstraint {
    /// The variance cap a^T P_k a <= cap.
    pub fn variance_cap(k: usize, a: &crate::linalg::Vec6, cap: f64) -> Self {
        CovConstraint {
            terms: vec![(k, a * a.transpose())],
            log_det: None,
            rhs: cap,
        }
    }

    /// The left-hand side at the covariances `p` (node by node).
    pub fn lhs(&self, p: &[Mat6]) -> f64 {
        let lin: f64 = self.terms.iter().map(|(k, g)| (g * p[*k]).trace()).sum();
        match self.log_det {
            Some((k, w)) => {
                let prr: Mat3 = p[k].fixed_view::<3, 3>(0, 0).into_owned();
                lin - w * ln_det3(&prr)
            }
            None => lin,
        }
    }

    fn check(&self, c: usize, nodes: usize) -> Result<()> {
        let what = || format!("covariance constraint {c}");
        if !self.rhs.is_finite() {
            return Err(Error::input(
                what(),
                format!("rhs {} is not finite", self.rhs),
            ));
        }
        for (k, g) in &self.terms {
            if *k >= nodes {
                return Err(Error::input(what(), format!("node {k} of {nodes}")));
            }
            if !g.iter().all(|v| v.is_finite()) || (g - g.transpose()).abs().max() > 0.0 {
                return Err(Error::input(
                    what(),
                    format!("the matrix of node {k} is not finite and symmetric"),
                ));
            }
        }
        if let Some((k, w)) = self.log_det {
            if k >= nodes || !(w.is_finite() && w >= 0.0) {
                return Err(Error::input(
                    what(),
                    format!("log-det term (node {k}, weight {w}) needs a node and w >= 0"),
                ));
            }
        }
        Ok(())
    }
}

/// ln det of a symmetric 3x3 matrix, -inf unless positive definite.
pub(crate) fn ln_det3(m: &Mat3) -> f64 {
    match m.cholesky() {
        Some(c) => 2.0 * c.l().diagonal().iter().map(|d| d.ln()).sum::<f64>(),
        None => f64::NEG_INFINITY,
    }
}

/// The matrices whose nonzero pattern the block grouping must respect.
pub(super) fn couplings(constraints: &[CovConstraint]) -> Vec<Mat6> {
    constraints
        .iter()
        .flat_map(|c| c.terms.iter().map(|(_, g)| *g))
        .collect()
}

/// A constraint in the scaled coordinates, its row divided by its largest coefficient.
#[derive(Debug, Clone)]
pub(super) struct ScaledConstraint {
    terms: Vec<(usize, Mat6)>,
    log_det: Option<(usize, f64)>,
    rhs: f64,
}

impl NodeScaling {
    /// tr(G P_k) - w ln det P_k,rr <= rhs in the scaled coordinates: G~ = L_k^T G L_k
    /// ([`NodeScaling::cov_functional_to_scaled`]) and
    /// ln det P_k,rr = ln det P~_k,rr + 2 ln det L_k,rr (L_k lower triangular; 6 ln s_r
    /// for the diagonal scaling); then the row over its largest coefficient.
    pub(super) fn constraint_to_scaled(&self, c: &CovConstraint) -> ScaledConstraint {
        let terms: Vec<(usize, Mat6)> = c
            .terms
            .iter()
            .map(|(k, g)| (*k, self.cov_functional_to_scaled(*k, g)))
            .collect();
        let mut rhs = c.rhs;
        if let Some((k, w)) = c.log_det {
            rhs += 2.0 * w * self.ln_det_pos_factor(k);
        }
        let mut norm = c.log_det.map_or(0.0, |(_, w)| w);
        for (_, g) in &terms {
            norm = norm.max(g.abs().max());
        }
        if norm == 0.0 {
            norm = 1.0;
        }
        ScaledConstraint {
            terms: terms.into_iter().map(|(k, g)| (k, g / norm)).collect(),
            log_det: c.log_det.map(|(k, w)| (k, w / norm)),
            rhs: rhs / norm,
        }
    }
}

/// Check every constraint against the number of nodes.
pub(super) fn check_all(constraints: &[CovConstraint], nodes: usize) -> Result<()> {
    for (c, con) in constraints.iter().enumerate() {
        con.check(c, nodes)?;
    }
    Ok(())
}

/// The variable of entry (i, j) of P~_k, if it is one (not at a fixed boundary node,
/// not across two independent blocks).
fn p_entry(layout: &Layout, k: usize, i: usize, j: usize) -> Option<usize> {
    layout.groups.iter().find_map(|gl| {
        let o = gl.p[k]?;
        let ii = gl.group.state.iter().position(|&s| s == i)?;
        let jj = gl.group.state.iter().position(|&s| s == j)?;
        Some(o + tri(ii.min(jj), ii.max(jj)))
    })
}

/// The appended rows and columns: A's new entries as (column, row, value), the new
/// right-hand sides, cones and the number of new variables.
pub(super) struct Appended {
    entries: Vec<(usize, usize, f64)>,
    b: Vec<f64>,
    cones: Vec<SupportedConeT<f64>>,
    new_vars: usize,
}

/// Rows and cones of the scaled constraints below `m0` existing rows and right of `n0`
/// existing variables. `fixed(k)` is the scaled P~_k of a boundary node. With
/// `epigraph`, the last row gets a free variable tau, the last of all variables:
/// lhs - tau <= rhs.
pub(super) fn build(
    constraints: &[ScaledConstraint],
    layout: &Layout,
    fixed: &dyn Fn(usize) -> Option<Mat6>,
    m0: usize,
    n0: usize,
    epigraph: bool,
) -> Appended {
    let sqrt2 = std::f64::consts::SQRT_2;
    let mut out = Appended {
        entries: Vec::new(),
        b: Vec::new(),
        cones: Vec::new(),
        new_vars: 0,
    };
    if constraints.is_empty() {
        return out;
    }
    let n_rows = constraints.len();
    out.cones.push(SupportedConeT::NonnegativeConeT(n_rows));
    // Right-hand sides of the nonnegative rows, then of the liftings.
    let mut b_rows = Vec::with_capacity(n_rows);
    let mut b_lift = Vec::new();
    // Log-det liftings, one after another below the nonnegative rows: 21 PSD rows and
    // 3 exponential cones each; variables Z (6, lower triangle by columns) and t (3).
    let mut next_row = m0 + n_rows;
    let mut next_var = n0;
    // One lifting per node, shared by the rows that hold its log-determinant.
    let mut lifted: Vec<(usize, usize)> = Vec::new();
    for (r, c) in constraints.iter().enumerate() {
        let row = m0 + r;
        let mut rhs = c.rhs;
        for (k, g) in &c.terms {
            match fixed(*k) {
                Some(pk) => rhs -= (g * pk).trace(),
                None => {
                    for j in 0..6 {
                        for i in 0..=j {
                            let coef = if i == j { g[(i, i)] } else { 2.0 * g[(i, j)] };
                            if coef == 0.0 {
                                continue;
                            }
                            // A structural zero across blocks cannot carry a coefficient:
                            // the grouping joined the blocks this matrix couples.
                            let v = p_entry(layout, *k, i, j)
                                .expect("the grouping sees every constraint's coupling");
                            out.entries.push((v, row, coef));
                        }
                    }
                }
            }
        }
        if let Some((k, w)) = c.log_det {
            match fixed(k) {
                Some(pk) => {
                    let prr: Mat3 = pk.fixed_view::<3, 3>(0, 0).into_owned();
                    rhs += w * ln_det3(&prr);
                }
                None => {
                    if let Some(&(_, base)) = lifted.iter().find(|(node, _)| *node == k) {
                        for i in 0..3 {
                            out.entries.push((base + 6 + i, row, -w));
                        }
                        b_rows.push(rhs);
                        continue;
                    }
                    lifted.push((k, next_var));
                    let z = |a: usize, b: usize| next_var + tri_lower(a, b);
                    let t = |i: usize| next_var + 6 + i;
                    for i in 0..3 {
                        out.entries.push((t(i), row, -w));
                    }
                    // [[X, Z], [Z^T, Diag(Z)]] by the scaled svec of its upper triangle.
                    let psd0 = next_row;
                    for j in 0..6 {
                        for i in 0..=j {
                            let idx = psd0 + tri(i, j);
                            let ws = if i == j { 1.0 } else { sqrt2 };
                            if j < 3 {
                                if let Some(v) = p_entry(layout, k, i, j) {
                                    out.entries.push((v, idx, -ws));
                                }
                            } else if i < 3 {
                                // M(i, j) = Z(i, j - 3), Z lower triangular.
                                if i >= j - 3 {
                                    out.entries.push((z(i, j - 3), idx, -ws));
                                }
                            } else if i == j {
                                out.entries.push((z(i - 3, i - 3), idx, -1.0));
                            }
                        }
                    }
                    out.cones.push(SupportedConeT::PSDTriangleConeT(6));
                    b_lift.extend_from_slice(&[0.0; 21]);
                    next_row += 21;
                    for i in 0..3 {
                        // (t_i, 1, Z_ii) in the exponential cone.
                        out.entries.push((t(i), next_row, -1.0));
                        out.entries.push((z(i, i), next_row + 2, -1.0));
                        out.cones.push(SupportedConeT::ExponentialConeT());
                        b_lift.extend_from_slice(&[0.0, 1.0, 0.0]);
                        next_row += 3;
                    }
                    next_var += 9;
                }
            }
        }
        b_rows.push(rhs);
    }
    out.b = b_rows;
    out.b.extend(b_lift);
    if epigraph {
        out.entries.push((next_var, m0 + n_rows - 1, -1.0));
        next_var += 1;
    }
    out.new_vars = next_var - n0;
    out
}

/// Index of Z(a, b), a >= b, in Z's lower triangle listed column by column.
#[inline]
const fn tri_lower(a: usize, b: usize) -> usize {
    // Columns of lengths 3, 2, 1: column b starts at 3b - b(b-1)/2.
    3 * b - b * (b.saturating_sub(1)) / 2 + (a - b)
}

/// A with the appended rows (below) and variables (right).
pub(super) fn stack(a: &CscMatrix<f64>, app: &Appended) -> CscMatrix<f64> {
    let m = a.m + app.b.len();
    let n = a.n + app.new_vars;
    let mut extra = app.entries.clone();
    extra.sort_by_key(|&(col, row, _)| (col, row));
    let mut colptr = Vec::with_capacity(n + 1);
    let mut rowval = Vec::with_capacity(a.nzval.len() + extra.len());
    let mut nzval = Vec::with_capacity(a.nzval.len() + extra.len());
    colptr.push(0);
    let mut e = 0;
    for col in 0..n {
        if col < a.n {
            for idx in a.colptr[col]..a.colptr[col + 1] {
                rowval.push(a.rowval[idx]);
                nzval.push(a.nzval[idx]);
            }
        }
        while e < extra.len() && extra[e].0 == col {
            rowval.push(extra[e].1);
            nzval.push(extra[e].2);
            e += 1;
        }
        colptr.push(rowval.len());
    }
    debug_assert_eq!(e, extra.len());
    CscMatrix::new(m, n, colptr, rowval, nzval)
}

impl Appended {
    pub(super) fn b(&self) -> &[f64] {
        &self.b
    }
    pub(super) fn cones(&self) -> &[SupportedConeT<f64>] {
        &self.cones
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Matrix2;

    use super::super::tests::{
        constant_foh, diag, double_integrator, double_integrator_energy, hill,
    };
    use super::super::{coupling_groups_with, solve, solve_constrained, Group, SdpOptions};
    use super::*;
    use crate::linalg::Vec6;
    use crate::steering::FohInterval;

    #[test]
    fn lower_triangle_index_lists_columns() {
        let order: Vec<usize> = [(0, 0), (1, 0), (2, 0), (1, 1), (2, 1), (2, 2)]
            .iter()
            .map(|&(a, b)| tri_lower(a, b))
            .collect();
        assert_eq!(order, vec![0, 1, 2, 3, 4, 5]);
    }

    /// Golden-section minimum of a unimodal f on [lo, hi].
    fn golden(mut lo: f64, mut hi: f64, f: &dyn Fn(f64) -> f64) -> (f64, f64) {
        let g = 0.5 * (5f64.sqrt() - 1.0);
        let (mut a, mut b) = (hi - g * (hi - lo), lo + g * (hi - lo));
        let (mut fa, mut fb) = (f(a), f(b));
        for _ in 0..90 {
            if fa < fb {
                hi = b;
                b = a;
                fb = fa;
                a = hi - g * (hi - lo);
                fa = f(a);
            } else {
                lo = a;
                a = b;
                fa = fb;
                b = lo + g * (hi - lo);
                fb = f(b);
            }
        }
        let x = 0.5 * (lo + hi);
        (x, f(x))
    }

    /// Minimum continuous-time energy of one noiseless double-integrator axis from s0
    /// (t = 0) through a covariance with position variance `rr` at T/2 to s1 (t = T):
    /// the two optimal-transport energies, minimized over the free (rv, vv) of the
    /// middle covariance (the sum is jointly convex in them, so nested golden sections
    /// find it).
    fn through_midpoint(s0: &Matrix2<f64>, s1: &Matrix2<f64>, rr: f64, t: f64) -> f64 {
        let cost = |rv: f64, vv: f64| {
            let m = Matrix2::new(rr, rv, rv, vv);
            double_integrator_energy(s0, &m, t / 2.0) + double_integrator_energy(&m, s1, t / 2.0)
        };
        let inner =
            |rv: f64| golden(rv * rv / rr * (1.0 + 1e-9) + 1e-9, 50.0, &|vv| cost(rv, vv)).1;
        let lim = (rr * 50.0).sqrt();
        golden(-lim, lim, &inner).1
    }

    fn axes(p: &[(f64, f64, f64); 3]) -> Mat6 {
        let mut m = Mat6::zeros();
        for (i, (rr, rv, vv)) in p.iter().enumerate() {
            m[(i, i)] = *rr;
            m[(i, i + 3)] = *rv;
            m[(i + 3, i)] = *rv;
            m[(i + 3, i + 3)] = *vv;
        }
        m
    }

    fn m2(a: &(f64, f64, f64)) -> Matrix2<f64> {
        Matrix2::new(a.0, a.1, a.1, a.2)
    }

    #[test]
    fn capped_midpoint_variance_matches_the_continuous_optimum() {
        // The noiseless double integrator between two covariances (a closed form per
        // axis, optimal transport), with the x-position variance at the midpoint capped
        // at half its free value: the cap is active and met to the solver's tolerance,
        // and the energy is the continuous optimum through a capped midpoint.
        let t = 1.0;
        let n = 40;
        let start = [(1.0, 0.0, 1.0), (0.5, 0.1, 2.0), (2.0, -0.3, 0.4)];
        let end = [(2.0, -0.5, 0.5), (1.5, 0.4, 1.0), (0.3, 0.0, 0.3)];
        let ivs: Vec<FohInterval> = (0..n)
            .map(|_| double_integrator(t / n as f64, 0.0))
            .collect();
        let (p0, pn) = (axes(&start), axes(&end));
        let free = solve(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
        let mid = n / 2;
        let a = Vec6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        let cap = 0.5 * free.p[mid][(0, 0)];
        let con = CovConstraint::variance_cap(mid, &a, cap);
        let sol = solve_constrained(
            &ivs,
            &p0,
            &pn,
            std::slice::from_ref(&con),
            &SdpOptions::default(),
        )
        .unwrap();
        let got = sol.p[mid][(0, 0)];
        // Met to the solver's feasibility tolerance (1e-8 on the scaled rows).
        assert!(
            (got - cap).abs() <= 1e-6 * cap,
            "capped variance {got} vs cap {cap}"
        );
        assert!((con.lhs(&sol.p) - got).abs() < 1e-15);
        let exact: f64 = (0..3)
            .map(|ax| {
                let (s0, s1) = (m2(&start[ax]), m2(&end[ax]));
                if ax == 0 {
                    through_midpoint(&s0, &s1, cap, t)
                } else {
                    double_integrator_energy(&s0, &s1, t)
                }
            })
            .sum();
        let (j, j_free) = (sol.summary.objective, free.summary.objective);
        // FOH + trapezoid error at 40 intervals is below 2e-3 without the cap.
        assert!(
            ((j - exact) / exact).abs() < 3e-3,
            "capped energy {j} vs continuous {exact}"
        );
        assert!(
            (j - j_free) / j_free > 0.05,
            "the cap must cost: {j} vs {j_free}"
        );
        assert!(sol.summary.relaxation_gap < 1e-5 && sol.summary.recursion_consistency < 1e-5);
    }

    #[test]
    fn log_det_floor_is_active_and_matches_the_symmetric_optimum() {
        // Identical axes and ln det P_rr >= L at the midpoint (above its free value): by
        // symmetry and convexity each axis carries e^(L/3), so the energy is three
        // capped-midpoint optima with rr = e^(L/3); the SDP converges to it at second
        // order in the step.
        let t = 1.0;
        let ax0 = (1.0, 0.1, 0.8);
        let ax1 = (0.6, -0.2, 1.2);
        let (p0, pn) = (axes(&[ax0; 3]), axes(&[ax1; 3]));
        let prr = |p: &Mat6| -> Mat3 { p.fixed_view::<3, 3>(0, 0).into_owned() };
        let grid = |n: usize| -> Vec<FohInterval> {
            (0..n)
                .map(|_| double_integrator(t / n as f64, 0.0))
                .collect()
        };
        // One floor for both resolutions: 1.5 above the free value at 40 intervals.
        let coarse = solve(&grid(40), &p0, &pn, &SdpOptions::default()).unwrap();
        let l = ln_det3(&prr(&coarse.p[20])) + 1.5;
        let mut errors = Vec::new();
        for n in [40, 80] {
            let ivs = grid(n);
            let free = solve(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
            let mid = n / 2;
            let con = CovConstraint {
                terms: vec![],
                log_det: Some((mid, 1.0)),
                rhs: -l,
            };
            let sol = solve_constrained(
                &ivs,
                &p0,
                &pn,
                std::slice::from_ref(&con),
                &SdpOptions::default(),
            )
            .unwrap();
            let got = ln_det3(&prr(&sol.p[mid]));
            assert!((got - l).abs() < 1e-6, "ln det {got} vs floor {l}");
            assert!(ln_det3(&prr(&free.p[mid])) < l - 0.5);
            assert!((con.lhs(&sol.p) + got).abs() < 1e-12);
            let exact = 3.0 * through_midpoint(&m2(&ax0), &m2(&ax1), (l / 3.0).exp(), t);
            let j = sol.summary.objective;
            assert!(j > 1.05 * free.summary.objective);
            errors.push(((j - exact) / exact).abs());
        }
        assert!(errors[1] < 2e-3, "relative errors {errors:?}");
        assert!(errors[0] / errors[1] > 3.0, "convergence {errors:?}");
    }

    #[test]
    fn a_cap_across_blocks_joins_them_and_matches_the_full_cones() {
        // Hill's out-of-plane motion separates; a variance cap along x + z couples it
        // to the in-plane block. The grouping must see it, and the result must equal
        // the solve with the full 9x9 cones.
        let dt = 2.0 * std::f64::consts::PI / 30.0;
        let ivs: Vec<FohInterval> = (0..30)
            .map(|_| constant_foh(&hill(1.0), dt, 0.05))
            .collect();
        let p0 = diag([1.0, 1.0, 1.0], [0.1, 0.1, 0.1]);
        let pn = diag([0.25, 0.5, 0.25], [0.02, 0.05, 0.02]);
        let a = Vec6::new(1.0, 0.0, 1.0, 0.0, 0.0, 0.0) / 2f64.sqrt();
        let free = solve(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
        let cap = 0.3 * (a.transpose() * free.p[12] * a)[0];
        let con = CovConstraint::variance_cap(12, &a, cap);
        let g = coupling_groups_with(&ivs, &p0, &pn, &couplings(std::slice::from_ref(&con)));
        assert_eq!(g, vec![Group::all()]);
        let split = solve_constrained(
            &ivs,
            &p0,
            &pn,
            std::slice::from_ref(&con),
            &SdpOptions::default(),
        )
        .unwrap();
        let full = solve_constrained(
            &ivs,
            &p0,
            &pn,
            &[con],
            &SdpOptions {
                decouple: false,
                ..SdpOptions::default()
            },
        )
        .unwrap();
        let (js, jf) = (split.summary.objective, full.summary.objective);
        assert!((js - jf).abs() < 1e-5 * jf, "{js} vs {jf}");
        // The optimum correlates x and z to meet the cap cheaply.
        assert!(split.p[12][(0, 2)].abs() > 1e-3, "{}", split.p[12][(0, 2)]);
        let v = (a.transpose() * split.p[12] * a)[0];
        assert!((v - cap).abs() < 1e-6 * cap, "{v} vs {cap}");
    }

    #[test]
    fn constraints_on_fixed_nodes_move_to_the_right_hand_side() {
        let ivs: Vec<FohInterval> = (0..10).map(|_| double_integrator(0.1, 0.1)).collect();
        let p0 = diag([1.0; 3], [1.0; 3]);
        let pn = diag([0.5; 3], [0.5; 3]);
        let a = Vec6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        let free = solve(&ivs, &p0, &pn, &SdpOptions::default()).unwrap();
        // Met at the fixed initial node: nothing changes.
        let met = CovConstraint::variance_cap(0, &a, 2.0);
        let sol = solve_constrained(&ivs, &p0, &pn, &[met], &SdpOptions::default()).unwrap();
        let d = (sol.summary.objective - free.summary.objective).abs();
        assert!(d < 1e-6 * free.summary.objective, "{d}");
        // Broken at the fixed final node: infeasible.
        let broken = CovConstraint::variance_cap(10, &a, 0.25);
        let err = solve_constrained(&ivs, &p0, &pn, &[broken], &SdpOptions::default()).unwrap_err();
        assert!(err.to_string().contains("Infeasible"), "{err}");
        // A node out of range and a NaN are input errors.
        let bad = CovConstraint::variance_cap(11, &a, 1.0);
        let err = solve_constrained(&ivs, &p0, &pn, &[bad], &SdpOptions::default()).unwrap_err();
        assert!(err.to_string().contains("constraint 0"), "{err}");
        let nan = CovConstraint::variance_cap(3, &a, f64::NAN);
        assert!(solve_constrained(&ivs, &p0, &pn, &[nan], &SdpOptions::default()).is_err());
    }
}
