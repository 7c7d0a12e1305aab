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
//! - `scaling`: the problem is solved for x~_k = L_k^-1 x_k, u~ = u / s_u, with
//!   L_k = S L~_k: S = diag(s_r I3, s_v I3) from the mean position and velocity
//!   variances of P0*, s_u = s_v / horizon, and, where the data couple all nine
//!   components (spatial orbits), L~_k the Cholesky factor of the "bridge" covariance
//!   (the free covariance pinned at P0* and PN*), so that every block of the scaled
//!   problem is of order one at every node, also where the covariance stretches by
//!   orders of magnitude (the perilune of an NRHO);
//! - `groups`: when the data never couple some state/control components to the
//!   others (the planar DRO: z, vz, uz), each block gets its own, smaller cones; by the
//!   sign-flip symmetry this is exact, and on the paper problem it is 4-5x faster than
//!   the full 9x9 cones;
//! - `layout` and `assembly`: where the variables sit, and the sparse conic program
//!   (P_0 and P_{N-1} are constants: they move to the right-hand side of the recursion
//!   and of their PSD cones);
//! - `constraints`: optional convex constraints on the P_k (variance caps, linearized
//!   bounds, log-determinants), pushed through the node scaling
//!   ([`NodeScaling::cov_functional_to_scaled`]) and appended below and right of the
//!   steering problem ([`solve_constrained`]);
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
//!
//! The optimum is flat in P_k, so P_k is determined only to the accuracy the solve
//! reaches; every plan carries that accuracy, measured
//! ([`PSensitivity`](crate::steering::PSensitivity): a second solve at 1e-10 on
//! another thread). Why 1e-8 stays the default (`cargo run --release --example
//! sdp_tolerance -- scenarios/*.toml`, against the tightest `Solved` solve): on the
//! paper's DRO (diagonal scaling) 1e-8 moves P_k by 6e-5 and the final bound by
//! 1.4e-4 relative, 1e-10 by 1.6e-6 and 4e-6; on the 9:2 NRHO (bridge scaling) 1e-8
//! moves P_k by 4e-6 and the bound by 3e-7; on the L2 halo by 4e-5 and 6e-5. These
//! are far below the Monte Carlo's own error on the surrogate (a few percent at 4000
//! particles), and 1e-12 comes back `AlmostSolved` everywhere: a tighter default
//! would buy no accuracy the verdict can use.

mod assembly;
mod constraints;
mod diagnostics;
mod groups;
mod inputs;
mod layout;
mod recovery;
mod scaling;
mod sensitivity;
#[cfg(test)]
mod tests;

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverError, SolverStatus};

use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat36, Mat6};
use crate::steering::{FohInterval, PlanStatus, SdpSummary};

pub(crate) use constraints::ln_det3;
pub use constraints::CovConstraint;
pub use groups::{coupling_groups, coupling_groups_with, Group};
pub use scaling::{NodeScaling, Scaling, ScalingMode};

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
    /// Scaling (see `scaling`): per-node bridge factors for coupled data, the
    /// diagonal boundary scaling otherwise, by default.
    pub scaling: ScalingMode,
    /// Interior-point iteration limit.
    pub max_iter: u32,
    /// Absolute and relative duality-gap tolerance.
    pub tol_gap: f64,
    /// Primal and dual feasibility tolerance.
    pub tol_feas: f64,
    /// Measure the determinacy of P_k with a second solve at this (tighter) gap and
    /// feasibility tolerance, run in parallel
    /// ([`PSensitivity`](crate::steering::PSensitivity)); `None` skips it.
    pub sensitivity_tolerance: Option<f64>,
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
            scaling: ScalingMode::Auto,
            max_iter: 200,
            tol_gap: 1e-8,
            tol_feas: 1e-8,
            sensitivity_tolerance: Some(1e-10),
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
         (primal residual {primal_residual:e}, dual residual {dual_residual:e}){}",
        status_hint(*status)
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

/// What a user can do about a status other than `Solved`.
fn status_hint(status: SolverStatus) -> &'static str {
    match status {
        SolverStatus::AlmostSolved
        | SolverStatus::InsufficientProgress
        | SolverStatus::NumericalError => {
            "; hint: the interior point stalled short of the tolerances, which points to a \
             badly conditioned problem: boundary covariances far from what the dynamics and \
             the noise produce, or nodes too sparse where the orbit is fast (try \
             steering.spacing = { kind = \"sundman\", exponent = 1.5 } near a close \
             perilune)"
        }
        SolverStatus::MaxIterations | SolverStatus::MaxTime => {
            "; hint: raise the iteration limit, or condition the problem better (see \
             AlmostSolved)"
        }
        SolverStatus::PrimalInfeasible
        | SolverStatus::AlmostPrimalInfeasible
        | SolverStatus::DualInfeasible
        | SolverStatus::AlmostDualInfeasible => {
            "; hint: no control meets the boundary covariances: relax the targets or \
             lengthen the horizon"
        }
        _ => "",
    }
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
/// the boundary covariances `p0` (node 0) and `pn` (node N-1). With
/// `options.sensitivity_tolerance`, a second solve at that tolerance runs on another
/// thread and the summary carries the measured
/// [`PSensitivity`](crate::steering::PSensitivity) (`None` if that solve fails: it
/// never fails the plan; `p_sensitivity_skipped` then holds its error).
pub fn solve(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    options: &SdpOptions,
) -> Result<SdpSolution> {
    let (mut main, compared) = solve_deferred(intervals, p0, pn, options)?;
    if let Some(c) = compared {
        c.attach(&mut main);
    }
    Ok(main)
}

/// [`solve`] without waiting for the comparison solve: the solution as soon as it
/// is there (no `p_sensitivity` yet) and, with `options.sensitivity_tolerance`, the
/// comparison still running on a thread of its own, for [`Comparison::attach`] once
/// the solution has been put to use. The comparison starts first and the two run in
/// parallel, as in [`solve`]; the solution and the measure are the same.
pub fn solve_deferred(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    options: &SdpOptions,
) -> Result<(SdpSolution, Option<Comparison>)> {
    let comparison = start_comparison(intervals, p0, pn, &[], options);
    let main = solve_with_settings(intervals, p0, pn, options, options.settings())?;
    Ok((main, comparison))
}

/// Start the comparison solve of the problem of [`solve_constrained`] with
/// `constraints` at `options.sensitivity_tolerance` (None without one) on a thread of
/// its own, for [`Comparison::attach`] to the solution at `options`' tolerance.
pub fn start_comparison(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    constraints: &[CovConstraint],
    options: &SdpOptions,
) -> Option<Comparison> {
    let other = options.sensitivity_tolerance?;
    let compared_options = compared_options(options, other);
    let (tx, rx) = std::sync::mpsc::channel();
    let (iv, a, b, rows) = (intervals.to_vec(), *p0, *pn, constraints.to_vec());
    let spawned = std::thread::Builder::new()
        .name("comparison".into())
        .spawn(move || {
            let _ = tx.send(solve_full(
                &iv,
                &a,
                &b,
                &rows,
                &compared_options,
                compared_options.settings(),
            ));
        });
    Some(Comparison {
        result: match spawned {
            Ok(_) => Pending::Running(rx),
            Err(e) => Pending::NotStarted(e.to_string()),
        },
        p0: *p0,
        horizon: intervals.iter().map(|iv| iv.dt).sum(),
        options: options.clone(),
        other,
    })
}

/// The comparison solve of [`solve_deferred`] or [`start_comparison`], at
/// `options.sensitivity_tolerance`.
#[derive(Debug)]
pub struct Comparison {
    result: Pending,
    p0: Mat6,
    horizon: f64,
    options: SdpOptions,
    other: f64,
}

#[derive(Debug)]
enum Pending {
    Running(std::sync::mpsc::Receiver<Result<SdpSolution>>),
    /// The thread could not be started (why).
    NotStarted(String),
}

impl Comparison {
    /// Wait for the comparison and record its measure on `main` (or, if it failed,
    /// why there is none in `p_sensitivity_skipped`).
    pub fn attach(self, main: &mut SdpSolution) {
        let _ = self.attach_within(main, None);
    }

    /// As [`Comparison::attach`], waiting at most `timeout` (None: as long as it
    /// takes); gives the comparison back, `main` untouched, if it is still running.
    pub fn attach_within(
        self,
        main: &mut SdpSolution,
        timeout: Option<std::time::Duration>,
    ) -> Option<Self> {
        use std::sync::mpsc::RecvTimeoutError;
        let got = match &self.result {
            Pending::NotStarted(why) => Err(format!("its thread did not start: {why}")),
            Pending::Running(rx) => {
                let r = match timeout {
                    Some(t) => rx.recv_timeout(t),
                    None => rx.recv().map_err(|_| RecvTimeoutError::Disconnected),
                };
                match r {
                    Ok(Ok(c)) => Ok(c),
                    Ok(Err(e)) => Err(e.to_string()),
                    Err(RecvTimeoutError::Timeout) => return Some(self),
                    Err(RecvTimeoutError::Disconnected) => {
                        Err("its thread ended without a result".to_string())
                    }
                }
            }
        };
        match got {
            Ok(c) => {
                attach_sensitivity(main, &c, self.horizon, &self.p0, &self.options, self.other)
            }
            Err(e) => {
                main.summary.p_sensitivity_skipped = Some(format!(
                    "the comparison solve at {:e} failed: {e}",
                    self.other
                ))
            }
        }
        None
    }

    /// The comparison's tolerance.
    pub fn tolerance(&self) -> f64 {
        self.other
    }
}

fn compared_options(options: &SdpOptions, other: f64) -> SdpOptions {
    SdpOptions {
        tol_gap: other,
        tol_feas: other,
        sensitivity_tolerance: None,
        ..options.clone()
    }
}

fn attach_sensitivity(
    main: &mut SdpSolution,
    compared: &SdpSolution,
    horizon: f64,
    p0: &Mat6,
    options: &SdpOptions,
    other: f64,
) {
    let diag = Scaling::from_boundary(p0, horizon);
    main.summary.p_sensitivity = Some(sensitivity::measure(
        main,
        options.tol_gap.max(options.tol_feas),
        compared,
        other,
        &diag,
    ));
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
    solve_full(intervals, p0, pn, &[], options, settings)
}

/// [`solve`] with convex constraints on the covariances appended (see
/// [`CovConstraint`]). The objective is still the control energy alone.
pub fn solve_constrained(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    constraints: &[CovConstraint],
    options: &SdpOptions,
) -> Result<SdpSolution> {
    solve_full(intervals, p0, pn, constraints, options, options.settings())
}

/// The steering problem with `constraints`, minimizing the left-hand side of `target`
/// (linear part and log-determinant) instead of the control energy: how far a
/// constraint can be pushed given the others. The summary's objective is still the
/// plan's control energy.
pub fn minimize_constrained(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    constraints: &[CovConstraint],
    target: &CovConstraint,
    options: &SdpOptions,
) -> Result<SdpSolution> {
    let mut all = constraints.to_vec();
    all.push(target.clone());
    solve_general(intervals, p0, pn, &all, true, options, options.settings())
}

fn solve_full(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    constraints: &[CovConstraint],
    options: &SdpOptions,
    settings: DefaultSettings<f64>,
) -> Result<SdpSolution> {
    solve_general(intervals, p0, pn, constraints, false, options, settings)
}

/// The solve; with `epigraph`, the last constraint's row gets a free variable tau
/// (lhs - tau <= rhs) and the objective is tau alone.
fn solve_general(
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
    constraints: &[CovConstraint],
    epigraph: bool,
    options: &SdpOptions,
    settings: DefaultSettings<f64>,
) -> Result<SdpSolution> {
    let t_start = Instant::now();
    inputs::check_inputs(intervals, p0, pn)?;
    constraints::check_all(constraints, intervals.len() + 1)?;
    let scaling = NodeScaling::new(options.scaling, intervals, p0, pn)?;
    let scaled: Vec<scaling::Scaled> = intervals
        .iter()
        .enumerate()
        .map(|(k, iv)| scaling.interval_to_scaled(k, iv))
        .collect();
    let p0s = scaling.cov_to_scaled(0, p0);
    let pns = scaling.cov_to_scaled(intervals.len(), pn);
    let groups = if options.decouple {
        coupling_groups_with(intervals, p0, pn, &constraints::couplings(constraints))
    } else {
        vec![Group::all()]
    };
    let mut conic = assembly::assemble(&scaled, &p0s, &pns, &groups);
    let nodes = scaled.len() + 1;
    let scaled_constraints: Vec<_> = constraints
        .iter()
        .map(|c| scaling.constraint_to_scaled(c))
        .collect();
    let fixed = |k: usize| {
        if k == 0 {
            Some(p0s)
        } else if k == nodes - 1 {
            Some(pns)
        } else {
            None
        }
    };
    let appended = constraints::build(
        &scaled_constraints,
        &conic.layout,
        &fixed,
        conic.a.m,
        conic.a.n,
        epigraph,
    );
    conic.a = constraints::stack(&conic.a, &appended);
    conic.b.extend_from_slice(appended.b());
    conic.cones.extend_from_slice(appended.cones());
    if epigraph {
        conic.c = vec![0.0; conic.a.n];
        conic.c[conic.a.n - 1] = 1.0;
    } else {
        conic.c.resize(conic.a.n, 0.0);
    }
    let t_assembled = Instant::now();

    single_threaded_blas();
    let zero_p = CscMatrix::zeros((conic.a.n, conic.a.n));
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
            p_sensitivity: None,
            p_sensitivity_skipped: None,
        },
        timing: SdpTiming {
            assemble: (t_assembled - t_start).as_secs_f64(),
            solver: (t_solved - t_assembled).as_secs_f64(),
            recover: (t_end - t_solved).as_secs_f64(),
        },
    })
}
