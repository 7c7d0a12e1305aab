//! KL-robust planning (the paper's conclusion names it as the
//! next step): a covariance-steering plan whose distributionally robust keep-out bound
//! (the paper's (11), minimized over lambda) at the design gamma stays at or
//! below a tolerance delta at a set of nodes, for every law within the relative-entropy
//! bound R_k of the plan ((34)-(35), Euler at the nodes (50)-(51), as the
//! monitor integrates it).
//!
//! The requirement at node k is q*(eps_k, R_k) <= delta, i.e. ln eps_k <=
//! ln eps_max(R_k, delta) ([`crate::risk::adjusted`]). Both sides depend on the plan:
//! eps_k on P_k, R_k on the earlier P_j through the bound's quadratic rate (not convex
//! in general). Successive convexification:
//!
//! 1. iteration 0 is the Gaussian plan (the SDP of the paper's (45)-(49)); if it already meets the
//!    tolerance, it is the answer;
//! 2. about the current linearization point Pbar, R_k is linearized in the P_j
//!    ([`ambiguity`]) and the requirement in R_k by its tangent at Rbar_k (V and
//!    ln eps_max are convex in R, so the tangent is conservative); the risk side is the
//!    half-space's variance cap (linear) or the ball's density bound with its concave
//!    part linearized (convex, conservative) ([`keepout`]): one row per node;
//! 3. the SDP with these rows (minimum control energy) gives the next plan; its true
//!    R_k and exact risks are computed, and it is the next linearization point.
//!
//! Every row is exact at its linearization point, so a fixed point is a plan whose
//! bound meets delta (1 - [`DESIGN_MARGIN`]), hence delta itself, with the first-order
//! optimality of the true problem. Two safeguards make the iteration reach one:
//!
//! - **the first point**: about the Gaussian plan, whose R is hundreds of times the
//!   robust plan's, the tangent of the strongly convex V (half-space) would ask for
//!   far too small a variance; the half-space iteration therefore starts from the
//!   Gaussian plan's interior covariances scaled by the largest factor that meets the
//!   tolerance (evaluated exactly). The ball's requirement, nearly linear in R, starts
//!   from the Gaussian plan itself;
//! - **the trust region**: R_k is quadratic in the covariances with an indefinite
//!   gradient, so from the second iteration on each position variance may change by at
//!   most a factor [`TRUST_FACTOR`] (covariances in proportion) from the last plan;
//!   without it, a small tolerance makes the iteration alternate between a plan that
//!   overshoots and one that falls short. If no plan meets the rows within it, the
//!   iteration solves without it.
//!
//! It stops:
//!
//! - **converged**: every constrained node's robust bound (computed exactly as the
//!   monitor does) is at most delta and the control energy changed by less than the
//!   scenario's `convergence` (relative) since the previous iteration;
//! - **iteration limit**: the lowest-energy iterate that meets delta is returned and
//!   the stop says so; none meets it: an error naming the worst node;
//! - **unreachable**: an iteration's SDP fails (infeasible or numerically); an error
//!   names the first node in time order whose row cannot be met with the earlier ones
//!   (bisection over the constrained nodes) and the smallest robust bound reachable
//!   there: that of the plan of least variance along the node's constraint direction
//!   subject to the earlier rows, with its own R. If that bound meets delta, the error
//!   says that the iteration, not the request, failed.
//!
//! Which nodes: interior nodes only (the boundary covariances P0* and PN* are given,
//! not planned; the report lists them, with every other unconstrained node, if their
//! bound exceeds delta). By default the conjunction window: the interior nodes where
//! the Gaussian plan's position uncertainty reaches the keep-out ball, i.e. whose
//! Mahalanobis distance from the reference mean to the ball is at most `window_sigma`
//! (8: a nominal risk of at most Q(8) = 6e-16 outside). Or every interior node, or a
//! range of them.
//!
//! Blocks: a planar orbit's out-of-plane motion separates from the in-plane one
//! ([`sdp::coupling_groups`]), but a constraint direction with both components would
//! join them (9x9 cones, about 3x slower). With `keep_blocks` (the default) the rows'
//! matrices are projected onto the blocks: the plan's cross-block covariances stay zero,
//! a restriction of the problem, so every plan it returns meets the true requirement.

pub mod ambiguity;
pub mod keepout;
mod report;

use std::time::Instant;

use crate::dynamics::Cr3bp;
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat6, Vec3};
use crate::risk::adjusted::{ln_eps_max, ln_eps_max_slope};
use crate::risk::keepout::KeepOut;
use crate::risk::robust::robust_bound_ln;
use crate::scenario::{NodeSet, RobustConstraint, RobustNodes, Scenario};
use crate::steering::sdp::{self, CovConstraint, SdpOptions, SdpSolution};
use crate::steering::Reference;

pub use ambiguity::Ambiguity;
pub use keepout::Encounter;
pub use report::{NodeBound, RobustIteration, RobustReport, StopReason};

/// Relative margin of the rows' tolerance under delta.
pub const DESIGN_MARGIN: f64 = 1e-3;

/// The trust region's factor on the position variances (see `Planner::trust_rows`).
pub const TRUST_FACTOR: f64 = 4.0;

/// Share of delta above which a node counts as active (its constraint binding).
pub const ACTIVE_SHARE: f64 = 0.99;

/// Why robust planning produced no plan.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobustFailure {
    /// Some node's constraint cannot be met.
    #[error(
        "node {k} (t = {t_tu:.4} TU) cannot meet the robust tolerance {delta:e} \
         ({constraint} keep-out bound at gamma = {gamma}): the smallest robust bound \
         reachable there is {best:e} ({how})"
    )]
    Unreachable {
        k: usize,
        t_tu: f64,
        delta: f64,
        gamma: f64,
        constraint: &'static str,
        best: f64,
        how: String,
    },
    /// Some node's constraint cannot be met with the earlier ones, and the diagnosis
    /// of how far it can be pushed failed as well: both failures are named.
    #[error(
        "node {k} (t = {t_tu:.4} TU) cannot meet the robust tolerance {delta:e} \
         ({constraint} keep-out bound at gamma = {gamma}) with the constraints of the \
         earlier nodes (iteration {iteration}: {cause}); the smallest robust bound \
         reachable there is unknown: minimizing the variance along the constraint \
         direction there, subject to the earlier constraints, failed too ({diagnosis})"
    )]
    Undiagnosed {
        k: usize,
        t_tu: f64,
        delta: f64,
        gamma: f64,
        constraint: &'static str,
        iteration: usize,
        cause: String,
        diagnosis: String,
    },
    /// An iteration's convexified problem failed although the node it names can meet
    /// the tolerance on its own: the iteration, not the request, failed.
    #[error(
        "iteration {iteration}: the convexified problem has no solution ({cause}), although \
         node {k} (its first node that fails) reaches a robust bound of {best:e} <= {delta:e} \
         on its own (the plan of least variance there)"
    )]
    Stalled {
        iteration: usize,
        k: usize,
        best: f64,
        delta: f64,
        cause: String,
    },
    /// The iteration limit came with no iterate meeting the tolerance.
    #[error(
        "no plan met the robust tolerance {delta:e} within {iterations} iterations: \
         the last has a robust bound of {bound:e} at node {k}"
    )]
    IterationLimit {
        iterations: usize,
        delta: f64,
        k: usize,
        bound: f64,
    },
}

/// The `[robust]` settings in normalized form.
#[derive(Debug, Clone, PartialEq)]
pub struct RobustSettings {
    pub gamma: f64,
    pub delta: f64,
    pub constraint: RobustConstraint,
    pub nodes: RobustNodes,
    pub window_sigma: f64,
    pub max_iterations: usize,
    pub convergence: f64,
    pub keep_blocks: bool,
    pub r0: f64,
}

impl RobustSettings {
    /// The scenario's settings; `None` when there is no `[robust]` table or it is off.
    pub fn from_scenario(s: &Scenario) -> Option<Self> {
        let rb = s.robust.as_ref().filter(|rb| rb.enabled)?;
        Some(RobustSettings {
            gamma: rb.gamma,
            delta: rb.delta(&s.risk),
            constraint: rb.constraint,
            nodes: rb.nodes.clone(),
            window_sigma: rb.window_sigma,
            max_iterations: rb.max_iterations,
            convergence: rb.convergence,
            keep_blocks: rb.keep_blocks,
            r0: s.risk.r0,
        })
    }
}

/// A robust plan: the SDP solution of the last accepted iteration and the report.
#[derive(Debug)]
pub struct RobustSolution {
    pub solution: SdpSolution,
    pub report: RobustReport,
    /// The kept plan's comparison solve, still running (with a sensitivity
    /// tolerance): [`sdp::Comparison::attach`] records its measure on `solution`.
    pub comparison: Option<sdp::Comparison>,
}

/// What one plan gives at the constrained nodes (and everywhere).
struct Evaluation {
    ambiguity: Ambiguity,
    ln_risk: Vec<f64>,
    bound: Vec<f64>,
}

fn prr(p: &Mat6) -> Mat3 {
    p.fixed_view::<3, 3>(0, 0).into_owned()
}

/// A position-block matrix as a symmetric 6x6 one.
fn embed(g: &Mat3) -> Mat6 {
    let mut m = Mat6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&((g + g.transpose()) * 0.5));
    m
}

/// The robust planner of one reference.
struct Planner<'a> {
    r: &'a Reference,
    p0: Mat6,
    pn: Mat6,
    set: &'a RobustSettings,
    options: &'a SdpOptions,
    model: Cr3bp,
    encounters: Vec<Encounter>,
    /// The constrained nodes, increasing.
    nodes: Vec<usize>,
    design: f64,
    /// Block of each state component when the plan keeps the dynamics' blocks.
    block: Option<[usize; 6]>,
}

impl Planner<'_> {
    fn evaluate(&self, p: &[Mat6]) -> Result<Evaluation> {
        let r = &self.r;
        let ambiguity = Ambiguity::new(
            &self.model,
            &r.times,
            &r.means,
            p,
            r.sigma_n,
            self.set.gamma,
            self.set.r0,
        );
        let mut ln_risk = Vec::with_capacity(p.len());
        let mut bound = Vec::with_capacity(p.len());
        for (k, enc) in self.encounters.iter().enumerate() {
            let l = enc.ln_risk(self.set.constraint, &prr(&p[k]))?;
            ln_risk.push(l);
            bound.push(robust_bound_ln(l, ambiguity.r[k])?.bound);
        }
        Ok(Evaluation {
            ambiguity,
            ln_risk,
            bound,
        })
    }

    /// The row of node k linearized at `pbar` (module docs): the requirement with R
    /// linearized about Rbar_k.
    fn row(&self, k: usize, pbar: &[Mat6], ev: &Evaluation) -> Result<CovConstraint> {
        let enc = &self.encounters[k];
        let rbar = ev.ambiguity.r[k];
        let l = ln_eps_max(rbar, self.design)?;
        let (dl_dr, grad) = if rbar > 0.0 {
            (ln_eps_max_slope(l, self.design), ev.ambiguity.gradient(k))
        } else {
            (0.0, Vec::new())
        };
        // R_lin - Rbar = sum tr(g_j (P_j - Pbar_j)); `along` is the Pbar part.
        let along: f64 = grad.iter().map(|(j, g)| (g * prr(&pbar[*j])).trace()).sum();
        // The R-terms with coefficient `w` (>= 0): w tr(g_j P_j).
        let r_terms = |w: f64| -> Vec<(usize, Mat6)> {
            grad.iter().map(|(j, g)| (*j, embed(&(g * w)))).collect()
        };
        Ok(match self.set.constraint {
            RobustConstraint::Halfspace => {
                // v <= V(Rbar) + V'(Rbar) (R_lin - Rbar), V' = dV/dl dl/dR < 0.
                let (n, margin) = enc.tangent();
                let (cap, dv_dl) = keepout::variance_cap(margin, l);
                let w = -dv_dl * dl_dr;
                let mut terms = vec![(k, embed(&(n * n.transpose())))];
                terms.extend(r_terms(w));
                CovConstraint {
                    terms,
                    log_det: None,
                    rhs: cap + w * along,
                }
            }
            RobustConstraint::Ball => {
                // majorant <= L(Rbar) + L'(Rbar) (R_lin - Rbar), L' < 0.
                let (u, c) = enc.density_majorant(&prr(&pbar[k]));
                let w = -dl_dr;
                let mut terms = vec![(k, embed(&(u * u.transpose() * 0.5)))];
                terms.extend(r_terms(w));
                CovConstraint {
                    terms,
                    log_det: Some((k, 0.5)),
                    rhs: l + w * along - c,
                }
            }
        })
    }

    /// The trust region about an SDP solution `pbar`: each interior position variance
    /// within a factor [`TRUST_FACTOR`] of its value, each covariance within
    /// (TRUST_FACTOR - 1) sqrt(Pbar_ii Pbar_jj) of its value (within the blocks the
    /// plan keeps). It keeps a step where the linearized R is a fair model of R.
    fn trust_rows(&self, pbar: &[Mat6]) -> Vec<CovConstraint> {
        let n = pbar.len();
        let f = TRUST_FACTOR;
        let mut rows = Vec::new();
        for (k, pk) in pbar.iter().enumerate().take(n - 1).skip(1) {
            for j in 0..3 {
                for i in 0..=j {
                    if self.block.is_some_and(|b| b[i] != b[j]) {
                        continue;
                    }
                    let mut g = Mat6::zeros();
                    g[(i, j)] = 0.5;
                    g[(j, i)] += 0.5;
                    let (lo, hi) = if i == j {
                        (pk[(i, i)] / f, pk[(i, i)] * f)
                    } else {
                        let r = (f - 1.0) * (pk[(i, i)] * pk[(j, j)]).sqrt();
                        (pk[(i, j)] - r, pk[(i, j)] + r)
                    };
                    rows.push(CovConstraint {
                        terms: vec![(k, g)],
                        log_det: None,
                        rhs: hi,
                    });
                    rows.push(CovConstraint {
                        terms: vec![(k, -g)],
                        log_det: None,
                        rhs: -lo,
                    });
                }
            }
        }
        rows
    }

    fn solve(&self, rows: &[CovConstraint]) -> Result<SdpSolution> {
        sdp::solve_constrained(&self.r.intervals, &self.p0, &self.pn, rows, self.options)
    }

    /// The kept plan's determinacy, by the same problem solved at the tighter
    /// tolerance (the iterations themselves are not measured: only the one kept is),
    /// started and left running.
    fn measure(&self, rows: &[CovConstraint]) -> Option<sdp::Comparison> {
        sdp::start_comparison(&self.r.intervals, &self.p0, &self.pn, rows, self.options)
    }

    /// Drop the entries of a row's matrices that join two of the dynamics' blocks
    /// (where the covariance of a block-diagonal plan is zero).
    fn restrict(&self, mut c: CovConstraint) -> CovConstraint {
        if let Some(block) = self.block {
            for (_, g) in &mut c.terms {
                for i in 0..6 {
                    for j in 0..6 {
                        if block[i] != block[j] {
                            g[(i, j)] = 0.0;
                        }
                    }
                }
            }
        }
        c
    }

    fn unreachable(&self, k: usize, best: f64, how: String) -> Error {
        Error::Robust(RobustFailure::Unreachable {
            k,
            t_tu: self.r.times[k],
            delta: self.set.delta,
            gamma: self.set.gamma,
            constraint: self.set.constraint.as_str(),
            best,
            how,
        })
    }

    /// The first constrained node whose rows cannot be met with the earlier ones, and
    /// the smallest robust bound a plan reaches there: the plan of least variance along
    /// the node's constraint direction (the tangent normal, or the ball's nearest-point
    /// direction) subject to the earlier rows, with its own R.
    fn diagnose(
        &self,
        rows: &[CovConstraint],
        pbar: &[Mat6],
        iteration: usize,
        cause: &Error,
    ) -> Error {
        // Nodes [..lo] solve; nodes [..hi] do not (the failed solve).
        let (mut lo, mut hi) = (0, self.nodes.len());
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if self.solve(&rows[..mid]).is_ok() {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let k = self.nodes[hi - 1];
        let enc = &self.encounters[k];
        let dir = match self.set.constraint {
            RobustConstraint::Halfspace => enc.tangent().0,
            RobustConstraint::Ball => enc.nearest(&prr(&pbar[k])).u.normalize(),
        };
        let target = CovConstraint {
            terms: vec![(k, embed(&(dir * dir.transpose())))],
            log_det: None,
            rhs: 0.0,
        };
        let how = format!(
            "the plan of least variance along the constraint direction there, subject to \
             the constraints of the earlier nodes linearized at iteration {iteration}; the \
             full problem failed: {cause}"
        );
        match sdp::minimize_constrained(
            &self.r.intervals,
            &self.p0,
            &self.pn,
            &rows[..hi - 1],
            &target,
            self.options,
        )
        .and_then(|sol| self.evaluate(&sol.p))
        {
            Ok(ev) if ev.bound[k] <= self.set.delta => Error::Robust(RobustFailure::Stalled {
                iteration,
                k,
                best: ev.bound[k],
                delta: self.set.delta,
                cause: cause.to_string(),
            }),
            Ok(ev) => self.unreachable(k, ev.bound[k], how),
            Err(e) => Error::Robust(RobustFailure::Undiagnosed {
                k,
                t_tu: self.r.times[k],
                delta: self.set.delta,
                gamma: self.set.gamma,
                constraint: self.set.constraint.as_str(),
                iteration,
                cause: cause.to_string(),
                diagnosis: e.to_string(),
            }),
        }
    }

    fn record(
        &self,
        iteration: usize,
        sol: &SdpSolution,
        ev: &Evaluation,
        design: &[f64],
    ) -> RobustIteration {
        let at = |v: &[f64]| self.nodes.iter().map(|&k| v[k]).collect::<Vec<f64>>();
        let (worst_node, max_bound) = self.nodes.iter().map(|&k| (k, ev.bound[k])).fold(
            (self.nodes[0], f64::NEG_INFINITY),
            |a, b| {
                if b.1 > a.1 {
                    b
                } else {
                    a
                }
            },
        );
        RobustIteration {
            iteration,
            energy: sol.summary.objective,
            sdp_iterations: sol.summary.iterations,
            solve_seconds: sol.summary.solve_seconds,
            max_bound,
            worst_node,
            r: at(&ev.ambiguity.r),
            ln_eps_max: design.to_vec(),
            ln_risk: at(&ev.ln_risk),
            bound: at(&ev.bound),
            active: self
                .nodes
                .iter()
                .copied()
                .filter(|&k| ev.bound[k] >= ACTIVE_SHARE * self.set.delta)
                .collect(),
        }
    }

    fn ln_eps_max_at(&self, ev: &Evaluation) -> Result<Vec<f64>> {
        self.nodes
            .iter()
            .map(|&k| ln_eps_max(ev.ambiguity.r[k], self.set.delta))
            .collect()
    }

    fn meets(&self, ev: &Evaluation) -> bool {
        self.nodes.iter().all(|&k| ev.bound[k] <= self.set.delta)
    }

    /// The first linearization point of the half-space constraint: the plan's interior
    /// covariances scaled by the largest t in (0, 1] whose (exactly evaluated) robust
    /// bounds meet the design tolerance (halving t, then bisecting in ln t). A uniform
    /// shrink is no steering plan, but it lowers R and the risks together, which is
    /// where the robust plan goes; about the Gaussian plan, the tangent of the strongly
    /// convex V at its large R would ask for far too small a variance. (The ball's
    /// requirement is nearly linear in R and starts from the Gaussian plan.)
    fn predictor(&self, p: &[Mat6]) -> Vec<Mat6> {
        let n = p.len();
        let scaled = |t: f64| -> Vec<Mat6> {
            p.iter()
                .enumerate()
                .map(|(k, pk)| if k == 0 || k == n - 1 { *pk } else { pk * t })
                .collect()
        };
        let ok = |t: f64| -> bool {
            self.evaluate(&scaled(t))
                .is_ok_and(|ev| self.nodes.iter().all(|&k| ev.bound[k] <= self.design))
        };
        let (mut lo, mut hi) = (0.0_f64, 0.0_f64);
        while !ok(lo.exp()) {
            hi = lo;
            lo -= std::f64::consts::LN_2;
            if lo < -30.0 {
                return p.to_vec();
            }
        }
        for _ in 0..12 {
            let mid = 0.5 * (lo + hi);
            if ok(mid.exp()) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        scaled(lo.exp())
    }
}

/// The conjunction window of a plan (module docs).
fn window(encounters: &[Encounter], p: &[Mat6], sigma: f64) -> Vec<usize> {
    let interior = &encounters[1..encounters.len() - 1];
    interior
        .iter()
        .filter(|e| {
            e.distance() <= e.keepout.radius || e.nearest(&prr(&p[e.k])).d2 <= sigma * sigma
        })
        .map(|e| e.k)
        .collect()
}

/// Plan `r` robustly between `p0` and `pn`, starting from the Gaussian solution
/// `gaussian` of the same problem (with its comparison solve, if one runs: the kept
/// plan's, should the Gaussian plan be kept).
#[allow(clippy::too_many_arguments)]
pub fn plan_robust(
    r: &Reference,
    p0: &Mat6,
    pn: &Mat6,
    keep_out: f64,
    gaussian: SdpSolution,
    gaussian_comparison: Option<sdp::Comparison>,
    set: &RobustSettings,
    options: &SdpOptions,
) -> Result<RobustSolution> {
    let t0 = Instant::now();
    let encounters: Vec<Encounter> = r
        .means
        .iter()
        .zip(&r.chaser)
        .enumerate()
        .map(|(k, (m, c))| Encounter {
            k,
            mean: Vec3::new(m[0], m[1], m[2]),
            keepout: KeepOut {
                center: Vec3::new(c[0], c[1], c[2]),
                radius: keep_out,
            },
        })
        .collect();
    let n = r.times.len();
    let nodes: Vec<usize> = match set.nodes {
        RobustNodes::Named(NodeSet::Window) => window(&encounters, &gaussian.p, set.window_sigma),
        RobustNodes::Named(NodeSet::All) => (1..n - 1).collect(),
        RobustNodes::Range([a, b]) => (a.max(1)..=b.min(n - 2)).collect(),
    };
    let planner = Planner {
        r,
        p0: *p0,
        pn: *pn,
        set,
        options,
        model: Cr3bp::new(r.model.mu),
        encounters,
        nodes,
        design: set.delta * (1.0 - DESIGN_MARGIN),
        block: if set.keep_blocks {
            let groups = sdp::coupling_groups(&r.intervals, p0, pn);
            let mut b = [0; 6];
            for (gi, g) in groups.iter().enumerate() {
                for &i in &g.state {
                    b[i] = gi;
                }
            }
            Some(b)
        } else {
            None
        },
    };
    let gaussian_energy = gaussian.summary.objective;
    let report = |iterations: Vec<RobustIteration>,
                  stop: StopReason,
                  sol: &SdpSolution,
                  ev: &Evaluation|
     -> Result<RobustReport> {
        let ln_eps_max_all: Vec<f64> = ev
            .ambiguity
            .r
            .iter()
            .map(|&rk| ln_eps_max(rk, set.delta))
            .collect::<Result<_>>()?;
        Ok(RobustReport {
            gamma: set.gamma,
            tolerance: set.delta,
            design_tolerance: planner.design,
            constraint: set.constraint,
            window_sigma: matches!(set.nodes, RobustNodes::Named(NodeSet::Window))
                .then_some(set.window_sigma),
            nodes: planner.nodes.clone(),
            gaussian_energy,
            energy: sol.summary.objective,
            iterations,
            stop,
            final_nodes: (0..n)
                .map(|k| NodeBound {
                    k,
                    r: ev.ambiguity.r[k],
                    ln_eps_max: ln_eps_max_all[k],
                    ln_risk: ev.ln_risk[k],
                    bound: ev.bound[k],
                    constrained: planner.nodes.binary_search(&k).is_ok(),
                })
                .collect(),
            seconds: t0.elapsed().as_secs_f64(),
        })
    };

    let mut pbar = gaussian.p.clone();
    let mut ev = planner.evaluate(&pbar)?;
    if let Some(&k) = planner
        .nodes
        .iter()
        .find(|&&k| planner.encounters[k].mean_inside())
    {
        let enc = &planner.encounters[k];
        let lu = r.units.lu_km;
        let (best, why) = match set.constraint {
            RobustConstraint::Halfspace => (0.5, "its tangent half-space risk is at least 1/2"),
            RobustConstraint::Ball => (
                ev.bound[k],
                "only spreading the distribution would lower its ball risk; the Gaussian \
                 plan's bound is given",
            ),
        };
        return Err(planner.unreachable(
            k,
            best,
            format!(
                "the reference mean passes {:.1} km from the chaser, inside the keep-out \
                 radius {:.1} km: whatever the covariance, {why}",
                enc.distance() * lu,
                enc.keepout.radius * lu
            ),
        ));
    }
    let mut iterations = vec![planner.record(0, &gaussian, &ev, &planner.ln_eps_max_at(&ev)?)];
    if planner.nodes.is_empty() || planner.meets(&ev) {
        let stop = StopReason::Converged {
            tolerance: set.convergence,
            energy_change: 0.0,
            detail: "the Gaussian plan already meets the tolerance at every constrained node"
                .into(),
        };
        let rep = report(iterations, stop, &gaussian, &ev)?;
        return Ok(RobustSolution {
            solution: gaussian,
            report: rep,
            comparison: gaussian_comparison,
        });
    }
    if set.constraint == RobustConstraint::Halfspace {
        pbar = planner.predictor(&pbar);
        ev = planner.evaluate(&pbar)?;
    }
    let mut energy_prev = gaussian_energy;
    let mut best: Option<(SdpSolution, usize, Vec<CovConstraint>)> = None;
    for it in 1..=set.max_iterations {
        let rows: Vec<CovConstraint> = planner
            .nodes
            .iter()
            .map(|&k| planner.row(k, &pbar, &ev).map(|c| planner.restrict(c)))
            .collect::<Result<_>>()?;
        let design: Vec<f64> = planner
            .nodes
            .iter()
            .map(|&k| ln_eps_max(ev.ambiguity.r[k], planner.design))
            .collect::<Result<_>>()?;
        // From the second iteration on, within the trust region about the last plan;
        // if that has no solution, without it.
        let trusted = if it > 1 {
            let mut all = rows.clone();
            all.extend(planner.trust_rows(&pbar));
            planner.solve(&all).ok().map(|s| (s, all))
        } else {
            None
        };
        let (sol, used) =
            match trusted.map_or_else(|| planner.solve(&rows).map(|s| (s, rows.clone())), Ok) {
                Ok(s) => s,
                Err(e @ Error::Solver(_)) => return Err(planner.diagnose(&rows, &pbar, it, &e)),
                Err(e) => return Err(e),
            };
        let ev_new = planner.evaluate(&sol.p)?;
        iterations.push(planner.record(it, &sol, &ev_new, &design));
        let energy = sol.summary.objective;
        let change = (energy - energy_prev).abs() / energy.abs().max(f64::MIN_POSITIVE);
        let feasible = planner.meets(&ev_new);
        if feasible
            && best
                .as_ref()
                .is_none_or(|(b, _, _)| energy < b.summary.objective)
        {
            best = Some((sol.clone(), it, used.clone()));
        }
        if feasible && change <= set.convergence {
            let stop = StopReason::Converged {
                tolerance: set.convergence,
                energy_change: change,
                detail: format!(
                    "every constrained node meets the tolerance and the control energy \
                     changed by {change:.1e} (relative) in the last iteration"
                ),
            };
            let rep = report(iterations, stop, &sol, &ev_new)?;
            return Ok(RobustSolution {
                solution: sol,
                report: rep,
                comparison: planner.measure(&used),
            });
        }
        energy_prev = energy;
        pbar = sol.p;
        ev = ev_new;
    }
    match best {
        Some((sol, it, used)) => {
            let comparison = planner.measure(&used);
            let ev_best = planner.evaluate(&sol.p)?;
            let stop = StopReason::IterationLimit {
                iterations: set.max_iterations,
                accepted: it,
                detail: format!(
                    "the energy had not settled to {:.0e} after {} iterations; iteration {it}, \
                     the lowest-energy plan that meets the tolerance, is returned",
                    set.convergence, set.max_iterations
                ),
            };
            let rep = report(iterations, stop, &sol, &ev_best)?;
            Ok(RobustSolution {
                solution: sol,
                report: rep,
                comparison,
            })
        }
        None => {
            let worst = iterations.last().expect("at least one iteration");
            Err(Error::Robust(RobustFailure::IterationLimit {
                iterations: set.max_iterations,
                delta: set.delta,
                k: worst.worst_node,
                bound: worst.max_bound,
            }))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::montecarlo::NodeStats;
    use crate::steering::planner::{plan_scenario, Planned};
    use crate::verdict::{Monitor, Verdict};

    const ROBUST: &str = include_str!("../../../scenarios/paper-robust.toml");

    /// The robust paper scenario on a coarser grid (the tests' cost), with edits.
    fn scenario(edits: &[(&str, &str)]) -> Scenario {
        let mut text = ROBUST
            .replace("nodes = 150", "nodes = 60")
            .replace("snapshot_nodes = [0, 74, 127]", "snapshot_nodes = [0, 30]");
        for (from, to) in edits {
            assert!(text.contains(from), "fixture lacks {from}");
            text = text.replace(from, to);
        }
        Scenario::from_toml(&text, "robust test").unwrap()
    }

    /// The monitor's verdict at every node, for a Monte Carlo that reproduces the plan.
    fn verdicts(p: &Planned, s: &Scenario) -> Vec<Verdict> {
        let chaser: Vec<Vec3> = p
            .reference
            .chaser
            .iter()
            .map(|c| Vec3::new(c[0], c[1], c[2]))
            .collect();
        let m = Monitor::new(&p.plan, s, &chaser).unwrap();
        p.plan
            .nodes
            .iter()
            .map(|nd| {
                m.evaluate(
                    &NodeStats {
                        k: nd.k,
                        count: 4000,
                        mean: nd.mean,
                        cov: nd.cov,
                        violations_ball: 0,
                        violations_halfspace: 0,
                    },
                    None,
                )
                .unwrap()
            })
            .collect()
    }

    fn gamma_index(s: &Scenario) -> usize {
        let g = s.robust.as_ref().unwrap().gamma;
        s.risk.gammas.iter().position(|&x| x == g).unwrap()
    }

    #[test]
    fn halfspace_plan_meets_the_tolerance_where_the_monitor_looks() {
        let s = scenario(&[]);
        let p = plan_scenario(&s, &SdpOptions::default()).unwrap();
        let rep = p.robust.as_ref().unwrap();
        assert!(
            matches!(rep.stop, StopReason::Converged { .. }),
            "{:?}",
            rep.stop
        );
        assert_eq!(p.plan.sdp.status, crate::steering::PlanStatus::Solved);
        let g = gamma_index(&s);
        let v = verdicts(&p, &s);
        // The Gaussian plan breaks the tolerance in the window; the robust one meets it
        // at every constrained node, by the monitor's own evaluation.
        assert!(rep.iterations[0].max_bound > 0.5);
        assert!(!rep.nodes.is_empty());
        for &k in &rep.nodes {
            let b = v[k].risk_bound_halfspace[g];
            assert!(b <= rep.tolerance, "node {k}: monitor's bound {b:e}");
            // The ball lies inside the tangent half-space's violation set.
            assert!(v[k].risk_bound_ball[g] <= b);
            let own = &rep.final_nodes[k];
            assert!((own.bound - b).abs() <= 1e-12 * b, "{} vs {b}", own.bound);
        }
        // Binding somewhere (the constraint is not trivially met), at a price.
        let top = rep
            .nodes
            .iter()
            .map(|&k| v[k].risk_bound_halfspace[g])
            .fold(0.0, f64::max);
        assert!(top >= ACTIVE_SHARE * rep.tolerance, "largest bound {top:e}");
        assert!(rep.energy > 1.5 * rep.gaussian_energy);
        // The kept plan's determinacy, measured by its own problem solved at 1e-10:
        // two optimal solves of one problem agree on the energy far below the plan's
        // 1e-8 tolerance.
        let ps = p.plan.sdp.p_sensitivity.as_ref().expect("measured");
        assert_eq!((ps.tolerance, ps.compared_tolerance), (1e-8, 1e-10));
        assert!(ps.objective_rel_change < 1e-6, "{ps:?}");
        assert!(ps.max_rel_change.is_finite() && ps.max_whitened_change.is_finite());
        assert_eq!(rep.iterations[0].energy, rep.gaussian_energy);
        assert_eq!(rep.iterations.last().unwrap().energy, rep.energy);
        assert_eq!(p.plan.sdp.objective, rep.energy);
        // R fell by orders of magnitude: the planner shrank the ambiguity, not only the
        // variance along the constraint.
        let r_last = rep
            .iterations
            .last()
            .unwrap()
            .r
            .iter()
            .cloned()
            .fold(0.0, f64::max);
        let r_first = rep.iterations[0].r.iter().cloned().fold(0.0, f64::max);
        assert!(r_last < 0.01 * r_first, "R {r_first} -> {r_last}");
        // The window: interior, contiguous, around the closest approach.
        let n = p.plan.nodes.len();
        assert!(rep.nodes[0] > 0 && *rep.nodes.last().unwrap() < n - 1);
        assert!(rep.nodes.windows(2).all(|w| w[1] == w[0] + 1));
        let closest = (0..n)
            .min_by(|&a, &b| {
                let d = |k: usize| {
                    (Vec3::from_column_slice(&p.plan.nodes[k].mean.as_slice()[..3])
                        - Vec3::from_column_slice(&p.reference.chaser[k].as_slice()[..3]))
                    .norm()
                };
                d(a).total_cmp(&d(b))
            })
            .unwrap();
        assert!(rep.nodes.contains(&closest));
    }

    /// The truth side of the robust plan, in process: the nonlinear Monte Carlo under
    /// the plan's feedback, each constrained node's particle cloud handed to the
    /// monitor with its linearized twin (the k-NN estimate of the non-Gaussian part).
    /// The truth estimate of the relative entropy (surrogate + non-Gaussian part) must
    /// lie inside the ball the plan was designed against (R_k at the design gamma), to
    /// the surrogate's sampling floor plus three of its standard errors, and the particles'
    /// keep-out fraction must sit
    /// below the tolerance (its Wilson interval's lower end at most delta).
    #[test]
    fn truth_estimate_and_particles_stay_inside_the_design_ball() {
        use crate::montecarlo::engine::{run, McConfig};
        use crate::montecarlo::{Cloud, Dynamics};
        use crate::verdict::NodeCloud;

        let s = scenario(&[]);
        let p = plan_scenario(&s, &SdpOptions::default()).unwrap();
        let rep = p.robust.as_ref().unwrap();
        let chaser: Vec<Vec3> = p
            .reference
            .chaser
            .iter()
            .map(|c| Vec3::new(c[0], c[1], c[2]))
            .collect();
        let m = Monitor::new(&p.plan, &s, &chaser).unwrap();
        let mut cfg = McConfig::new(s.montecarlo.particles, s.montecarlo.seed);
        cfg.substeps = s.montecarlo.substeps;
        cfg.snapshot_nodes.clear();
        cfg.cloud_cap = s.monitor.knn_cloud(s.montecarlo.particles);
        let mut lin = cfg.clone();
        lin.dynamics = Dynamics::Linearized;
        let n = p.plan.nodes.len();
        let mut twins: Vec<Option<Cloud>> = vec![None; n];
        run(
            &p.plan,
            &chaser,
            s.keep_out_lu(),
            &lin,
            |node| twins[node.stats.k] = node.cloud,
            |_, _| {},
        )
        .unwrap();
        let mut verdicts: Vec<Option<Verdict>> = vec![None; n];
        run(
            &p.plan,
            &chaser,
            s.keep_out_lu(),
            &cfg,
            |node| {
                let k = node.stats.k;
                if rep.nodes.binary_search(&k).is_err() {
                    return;
                }
                let (cloud, twin) = (node.cloud.unwrap(), twins[k].as_ref().unwrap());
                assert_eq!(
                    cloud.index, twin.index,
                    "node {k}: the twin pairs particle by particle"
                );
                let nc = NodeCloud {
                    states: &cloud.states,
                    twin: Some(&twin.states),
                };
                verdicts[k] = Some(m.evaluate(&node.stats, Some(nc)).unwrap());
            },
            |_, _| {},
        )
        .unwrap();
        let g = gamma_index(&s);
        for &k in &rep.nodes {
            let v = verdicts[k].as_ref().unwrap();
            let r = v.kld_bound[g];
            assert!((r - rep.final_nodes[k].r).abs() <= 1e-12 * r, "node {k}: R");
            let truth = v.kld_truth_estimate.unwrap();
            let se = v.kld_truth_estimate_se.unwrap();
            // The estimate contains the surrogate, whose bias floor (kld_floor, 3.4e-3
            // nats at 4000 particles) is of the order of R here: allow it.
            assert!(
                truth <= r + v.kld_floor + 3.0 * se,
                "node {k}: truth estimate {truth:e} (se {se:e}) above R = {r:e}"
            );
            assert!(v.risk_bound_halfspace[g] <= rep.tolerance);
            assert!(
                v.risk_empirical_ci[0] <= rep.tolerance,
                "node {k}: empirical {:e}",
                v.risk_empirical
            );
        }
    }

    #[test]
    fn ball_plan_meets_the_exact_ball_more_cheaply() {
        let hs = plan_scenario(&scenario(&[]), &SdpOptions::default()).unwrap();
        let s = scenario(&[("constraint = \"halfspace\"", "constraint = \"ball\"")]);
        let p = plan_scenario(&s, &SdpOptions::default()).unwrap();
        let rep = p.robust.as_ref().unwrap();
        assert!(
            matches!(rep.stop, StopReason::Converged { .. }),
            "{:?}",
            rep.stop
        );
        let g = gamma_index(&s);
        let v = verdicts(&p, &s);
        for &k in &rep.nodes {
            let b = v[k].risk_bound_ball[g];
            assert!(b <= rep.tolerance, "node {k}: monitor's ball bound {b:e}");
        }
        // The density bound is tight where the tangent half-space is not: less energy,
        // and the half-space bound of the ball plan exceeds delta somewhere.
        assert!(rep.energy < hs.robust.as_ref().unwrap().energy);
        assert!(rep
            .nodes
            .iter()
            .any(|&k| v[k].risk_bound_halfspace[g] > rep.tolerance));
    }

    #[test]
    fn blocks_kept_cost_at_most_a_little_energy() {
        let kept = plan_scenario(&scenario(&[]), &SdpOptions::default()).unwrap();
        let s = scenario(&[(
            "nodes = \"window\"",
            "nodes = \"window\"\nkeep_blocks = false",
        )]);
        let coupled = plan_scenario(&s, &SdpOptions::default()).unwrap();
        let (a, b) = (
            kept.robust.as_ref().unwrap().energy,
            coupled.robust.as_ref().unwrap().energy,
        );
        // The restriction can only cost (to the iterations' tolerance).
        assert!(b <= a * (1.0 + 1e-3), "coupled {b} vs kept {a}");
        assert!(a <= 1.1 * b, "kept {a} vs coupled {b}");
        // The coupled plan correlates in-plane and out-of-plane positions; the kept one not.
        let k = coupled.robust.as_ref().unwrap().nodes[10];
        assert_eq!(kept.plan.nodes[k].cov[(0, 2)], 0.0);
        assert_ne!(coupled.plan.nodes[k].cov[(0, 2)], 0.0);
    }

    #[test]
    fn a_plan_that_already_meets_the_tolerance_is_the_gaussian_one() {
        // Early nodes, far from the chaser: the Gaussian plan meets delta there.
        let s = scenario(&[("nodes = \"window\"", "nodes = [3, 10]")]);
        let p = plan_scenario(&s, &SdpOptions::default()).unwrap();
        let rep = p.robust.as_ref().unwrap();
        assert_eq!(rep.iterations.len(), 1);
        assert_eq!(rep.nodes, (3..=10).collect::<Vec<_>>());
        assert!(matches!(rep.stop, StopReason::Converged { .. }));
        let gaussian = crate::steering::planner::plan(&s).unwrap();
        assert_eq!(p.plan.nodes, gaussian.nodes);
        assert_eq!(p.plan.sdp.objective, gaussian.sdp.objective);
        // Off, the section plans the Gaussian way and reports nothing.
        let off = scenario(&[("gamma = 10.0", "gamma = 10.0\nenabled = false")]);
        let p = plan_scenario(&off, &SdpOptions::default()).unwrap();
        assert!(p.robust.is_none());
    }

    #[test]
    fn a_reference_through_the_keep_out_ball_is_unreachable() {
        let s = scenario(&[("miss_km = [0.0, 1500.0, 0.0]", "miss_km = [0.0, 50.0, 0.0]")]);
        let err = plan_scenario(&s, &SdpOptions::default()).unwrap_err();
        let msg = err.to_string();
        match err {
            Error::Robust(RobustFailure::Unreachable { k, best, .. }) => {
                assert_eq!(best, 0.5);
                assert!(msg.contains(&format!("node {k} ")), "{msg}");
            }
            other => panic!("expected an unreachable tolerance, got {other}"),
        }
        assert!(msg.contains("inside the keep-out radius 100.0 km"), "{msg}");
        assert!(
            msg.contains("smallest robust bound reachable there is 5e-1"),
            "{msg}"
        );
    }

    /// A re-plan of the tail from a state measured worse than planned (covariance
    /// 1.5 times, a non-Gaussian part) is planned robustly from the R measured there
    /// and meets the tolerance at its constrained nodes.
    #[test]
    fn a_robust_replan_starts_from_the_measured_ambiguity() {
        use crate::steering::replan::{replan, Measured};
        let s = scenario(&[]);
        let p = plan_scenario(&s, &SdpOptions::default()).unwrap();
        let k = 30;
        let m = Measured {
            k,
            mean: p.reference.means[k],
            cov: p.plan.nodes[k].cov * 1.5,
            nongaussian: Some(0.002),
        };
        let rp = replan(&s, &p.reference, &m, &SdpOptions::default()).unwrap();
        assert_eq!(rp.r0, 0.002);
        let rep = rp.robust.as_ref().expect("robust");
        assert!(
            matches!(rep.stop, StopReason::Converged { .. }),
            "{:?}",
            rep.stop
        );
        assert_eq!(rep.final_nodes[0].r, 0.002);
        assert!(!rep.nodes.is_empty());
        for &i in &rep.nodes {
            let b = rep.final_nodes[i].bound;
            assert!(b <= rep.tolerance, "node {}: {b:e}", i + k);
        }
        assert_eq!(rp.plan.nodes[0].cov, p.plan.nodes[k].cov * 1.5);
        assert_eq!(rp.plan.nodes[0].k, k);
    }

    #[test]
    fn an_undiagnosed_failure_names_both_failures_and_no_nan() {
        let e = RobustFailure::Undiagnosed {
            k: 51,
            t_tu: 1.27,
            delta: 1e-6,
            gamma: 10.0,
            constraint: "halfspace",
            iteration: 2,
            cause: "solver status NumericalError".into(),
            diagnosis: "solver status InsufficientProgress".into(),
        }
        .to_string();
        assert!(e.contains("node 51 "), "{e}");
        assert!(
            e.contains("NumericalError") && e.contains("InsufficientProgress"),
            "{e}"
        );
        assert!(e.contains("is unknown"), "{e}");
        assert!(!e.contains("NaN"), "{e}");
    }

    #[test]
    fn a_tolerance_below_reach_names_the_node_and_the_smallest_bound() {
        let s = scenario(&[("gamma = 10.0", "gamma = 10.0\ntolerance = 1e-30")]);
        let err = plan_scenario(&s, &SdpOptions::default()).unwrap_err();
        let msg = err.to_string();
        match err {
            Error::Robust(RobustFailure::Unreachable { k, best, delta, .. }) => {
                assert_eq!(delta, 1e-30);
                assert!(best > delta && best < 1.0, "{msg}");
                assert!(msg.contains(&format!("node {k} ")), "{msg}");
            }
            other => panic!("expected an unreachable tolerance, got {other}"),
        }
        assert!(
            msg.contains("cannot meet the robust tolerance 1e-30"),
            "{msg}"
        );
        assert!(
            msg.contains("smallest robust bound reachable there"),
            "{msg}"
        );
    }
}
