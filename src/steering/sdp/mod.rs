//! The covariance-steering SDP (the paper's (45)-(49)) assembled directly as a
//! clarabel conic program, and the recovery of the feedback gains K_k = U_k P_k^-1.
//!
//! Decision variables per node k = 0..N-1: P_k (6x6 symmetric), U_k = E[u x^T] (3x6),
//! Y_k (3x3 symmetric, the relaxation of U_k P_k^-1 U_k^T). Constraints: the convex
//! FOH covariance recursion for every interval, the 9x9 PSD cone
//! [[P_k, U_k^T], [U_k, Y_k]] for every node, and P_0 = P0*, P_{N-1} = PN*. Objective:
//! sum_k dt_k/2 (tr Y_k + tr Y_{k+1}), the trapezoidal expected control energy
//! (LU²/TU³, the paper's (49) over the N - 1 intervals k = 0..N-2). The recursion is
//! the paper's (47):
//!
//! ```text
//! P_{k+1} = A_k P_k A_k^T + A_k U_k^T B_k^-T + B_k^- U_k A_k^T + B_k^- Y_k B_k^-T
//!           + B_k^+ U_{k+1} + U_{k+1}^T B_k^+T - B_k^+ Y_{k+1} B_k^+T + Q_k
//! ```
//!
//! with U_k = K_k P_k and Y_k >= U_k P_k^-1 U_k^T (the PSD cone (48); (46) writes an
//! equality, but the cone makes it a relaxation, whose tightness `diagnostics`
//! measures).
//!
//! The pieces, in the order of a solve ([`solve`]):
//! - `inputs`: finite FOH matrices, positive steps, SPD boundary covariances;
//! - `scaling`: the problem is solved for x~ = S^-1 x, u~ = u / s_u with
//!   S = diag(s_r I3, s_v I3). By default s_r^2, s_v^2 are the mean position and
//!   velocity variances of P0* and s_u = s_v / horizon (the acceleration that removes
//!   one velocity sigma over the horizon), so every block of the scaled problem is of
//!   order one;
//! - `groups`: when the data never couple some state/control components to the
//!   others (the planar DRO: z, vz, uz), each block gets its own, smaller cones; by the
//!   sign-flip symmetry this is exact, and on the paper problem it is 4-5x faster than
//!   the full 9x9 cones;
//! - `layout` and `assembly`: where the variables sit, and the sparse conic program
//!   (P_0 and P_{N-1} are constants: they move to the right-hand side of the recursion
//!   and of their PSD cones);
//! - clarabel; only `Solved` is accepted, everything else (including `AlmostSolved`)
//!   is [`Error::Solver`] with the typed [`SolveFailure`];
//! - `recovery`: gains and the unscaled solution;
//! - `diagnostics`: the relaxation gap and the consistency of the gains with the
//!   exact FOH recursion (the paper's (40)).
//!
//! `solve_seconds` is the wall time of the whole [`solve`] (checks, assembly,
//! clarabel, recovery); [`SdpTiming`] splits it.
//!
//! Solver settings: clarabel's defaults (tolerances 1e-8, equilibration) except:
//! chordal decomposition off (the cones are small and dense), one iterative
//! refinement step instead of up to ten. OpenBLAS runs single-threaded.

mod assembly;
mod diagnostics;
mod groups;
mod inputs;
mod layout;
mod recovery;
mod scaling;
#[cfg(test)]
mod tests;

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverError, SolverStatus};

use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat36, Mat6};
use crate::steering::{FohInterval, PlanStatus, SdpSummary};

pub use groups::{coupling_groups, Group};
pub use scaling::Scaling;

// The distribution's OpenBLAS (linked by build.rs for clarabel's `sdp` cones).
extern "C" {
    fn openblas_set_num_threads(n: std::os::raw::c_int);
}

/// clarabel's BLAS calls work on 9x9 cone blocks, where OpenBLAS's thread pool only
/// adds spin-waiting (about half the solve time on two cores): use one thread.
fn single_threaded_blas() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    // SAFETY: a plain setter of OpenBLAS's global thread count, called once, before
    // any BLAS call of this crate.
    ONCE.call_once(|| unsafe { openblas_set_num_threads(1) });
}

/// Solver options. The defaults are those used for the paper scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct SdpOptions {
    /// Scaling; `None` derives it from P0* and the horizon.
    pub scaling: Option<Scaling>,
    /// Interior-point iteration limit.
    pub max_iter: u32,
    /// Absolute and relative duality-gap tolerance.
    pub tol_gap: f64,
    /// Primal and dual feasibility tolerance.
    pub tol_feas: f64,
    /// Let clarabel print its iteration log.
    pub verbose: bool,
    /// Solve independent blocks of the data as separate cones ([`coupling_groups`]);
    /// `false` forces the full 9x9 cones.
    pub decouple: bool,
    /// One step of iterative refinement of each KKT solve. On by default: turning it
    /// off saves about 10 % more of the solve on the paper problem but degrades the
    /// final iterate beyond the nominal tolerance (objective off by ~2e-6 relative on
    /// a Hill test problem, recursion consistency 2e-8 instead of 6e-10).
    pub iterative_refinement: bool,
}

impl Default for SdpOptions {
    fn default() -> Self {
        SdpOptions {
            scaling: None,
            max_iter: 200,
            tol_gap: 1e-8,
            tol_feas: 1e-8,
            verbose: false,
            decouple: true,
            iterative_refinement: true,
        }
    }
}

impl SdpOptions {
    /// The clarabel settings these options stand for.
    pub fn settings(&self) -> DefaultSettings<f64> {
        DefaultSettings {
            max_iter: self.max_iter,
            verbose: self.verbose,
            tol_gap_abs: self.tol_gap,
            tol_gap_rel: self.tol_gap,
            tol_feas: self.tol_feas,
            // The cones are at most 9x9 and dense: chordal decomposition finds nothing
            // worth splitting (only the fixed boundary blocks look sparse) and costs
            // its analysis.
            chordal_decomposition_enable: false,
            iterative_refinement_enable: self.iterative_refinement,
            // One refinement step already reaches the accuracy of clarabel's default
            // (up to 10): same objective to 1e-11 on the paper problem, ~12 % faster.
            iterative_refinement_max_iter: 1,
            ..DefaultSettings::default()
        }
    }
}

/// Wall time of the phases of one solve, seconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SdpTiming {
    /// Scaling and sparse assembly of the conic program.
    pub assemble: f64,
    /// clarabel: setup (equilibration, KKT symbolic factorization) and iterations.
    pub solver: f64,
    /// Unscaling, gains and the diagnostics.
    pub recover: f64,
}

/// The solved SDP, unscaled (normalized CR3BP units).
#[derive(Debug, Clone, PartialEq)]
pub struct SdpSolution {
    /// P_k, k = 0..N-1.
    pub p: Vec<Mat6>,
    /// U_k = E[u x^T].
    pub u: Vec<Mat36>,
    /// Y_k >= U_k P_k^-1 U_k^T.
    pub y: Vec<Mat3>,
    /// K_k = U_k P_k^-1.
    pub gains: Vec<Mat36>,
    /// Status, iterations, objective, relaxation gap, recursion consistency, time.
    pub summary: SdpSummary,
    pub timing: SdpTiming,
}

/// Why a solve produced no plan. A typed value until a person reads it.
#[derive(Debug, thiserror::Error)]
pub enum SolveFailure {
    /// clarabel refused the problem data or the settings.
    #[error("solver status SetupError after 0 iterations: {0}")]
    Setup(#[source] SolverError),
    /// clarabel stopped with a status other than `Solved`.
    #[error(
        "solver status {status:?} after {iterations} iterations \
         (primal residual {primal_residual:e}, dual residual {dual_residual:e})"
    )]
    Status {
        status: SolverStatus,
        iterations: u32,
        primal_residual: f64,
        dual_residual: f64,
    },
    /// clarabel said `Solved`, but the solution cannot be used.
    #[error("solver status Solved after {iterations} iterations, but {reason}")]
    Unusable { iterations: u32, reason: Unusable },
}

impl SolveFailure {
    /// clarabel's status, where it ran.
    pub fn status(&self) -> Option<SolverStatus> {
        match self {
            SolveFailure::Setup(_) => None,
            SolveFailure::Status { status, .. } => Some(*status),
            SolveFailure::Unusable { .. } => Some(SolverStatus::Solved),
        }
    }
}

/// What is wrong with a solution clarabel called `Solved`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Unusable {
    #[error("the solution has non-finite entries")]
    NonFinite,
    #[error("P_{k} is not positive definite")]
    NotPositiveDefinite { k: usize },
    #[error("I - B+_{} K_{k} is singular", k - 1)]
    SingularGainRecursion { k: usize },
}

/// Solve the covariance-steering SDP for the FOH `intervals` (N-1 of them) between
/// the boundary covariances `p0` (node 0) and `pn` (node N-1).
pub fn solve(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    options: &SdpOptions,
) -> Result<SdpSolution> {
    solve_with_settings(intervals, p0, pn, options, options.settings())
}

/// [`solve`] with explicit clarabel settings (start from [`SdpOptions::settings`]);
/// `options` still supplies the scaling and the decoupling.
pub fn solve_with_settings(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    options: &SdpOptions,
    settings: DefaultSettings<f64>,
) -> Result<SdpSolution> {
    let t_start = Instant::now();
    inputs::check_inputs(intervals, p0, pn)?;
    let horizon: f64 = intervals.iter().map(|iv| iv.dt).sum();
    let scaling = options
        .scaling
        .unwrap_or_else(|| Scaling::from_boundary(p0, horizon));
    scaling.check()?;
    let scaled: Vec<scaling::Scaled> = intervals
        .iter()
        .map(|iv| scaling.interval_to_scaled(iv))
        .collect();
    let p0s = scaling.cov_to_scaled(p0);
    let pns = scaling.cov_to_scaled(pn);
    let groups = if options.decouple {
        coupling_groups(intervals, p0, pn)
    } else {
        vec![Group::all()]
    };
    let conic = assembly::assemble(&scaled, &p0s, &pns, &groups);
    let t_assembled = Instant::now();

    single_threaded_blas();
    let zero_p = CscMatrix::zeros((conic.layout.n, conic.layout.n));
    let mut solver = DefaultSolver::new(
        &zero_p,
        &conic.c,
        &conic.a,
        &conic.b,
        &conic.cones,
        settings,
    )
    .map_err(|e| Error::Solver(SolveFailure::Setup(e)))?;
    solver.solve();
    let t_solved = Instant::now();
    let sol = &solver.solution;
    if sol.status != SolverStatus::Solved {
        return Err(Error::Solver(SolveFailure::Status {
            status: sol.status,
            iterations: sol.iterations,
            primal_residual: sol.r_prim,
            dual_residual: sol.r_dual,
        }));
    }
    if sol.x.iter().any(|v| !v.is_finite()) {
        return Err(Error::Solver(SolveFailure::Unusable {
            iterations: sol.iterations,
            reason: Unusable::NonFinite,
        }));
    }

    let nodes = scaled.len() + 1;
    let sc = recovery::read_solution(&conic.layout, &sol.x, nodes, &p0s, &pns, sol.iterations)?;
    let gap = diagnostics::relaxation_gap(&sc);
    let consistency = diagnostics::recursion_consistency(&scaled, &sc, &p0s, sol.iterations)?;
    let (p, u, y, gains) = recovery::unscale(&sc, &scaling, p0, pn);
    let objective: f64 = intervals
        .iter()
        .enumerate()
        .map(|(k, iv)| 0.5 * iv.dt * (y[k].trace() + y[k + 1].trace()))
        .sum();
    let t_end = Instant::now();

    Ok(SdpSolution {
        p,
        u,
        y,
        gains,
        summary: SdpSummary {
            status: PlanStatus::Solved,
            iterations: sol.iterations,
            objective,
            relaxation_gap: gap,
            recursion_consistency: consistency,
            solve_seconds: (t_end - t_start).as_secs_f64(),
        },
        timing: SdpTiming {
            assemble: (t_assembled - t_start).as_secs_f64(),
            solver: (t_solved - t_assembled).as_secs_f64(),
            recover: (t_end - t_solved).as_secs_f64(),
        },
    })
}
