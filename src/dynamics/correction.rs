//! Differential correction of a periodic orbit guess, by Newton's method
//! with the state transition matrix.
//!
//! Two methods, chosen in the scenario:
//!
//! - **xz-symmetric half-period correction** (the default). The CR3BP is invariant
//!   under (x, y, z, vx, vy, vz, t) -> (x, -y, z, -vx, vy, -vz, -t), reflection in the
//!   xz plane with time reversal. An orbit that crosses the xz plane perpendicularly
//!   (y = vx = vz = 0) twice is periodic, with the second crossing at T/2. Halo
//!   orbits, near-rectilinear halo orbits (NRHOs), axial and vertical orbits and the
//!   planar families (DROs, Lyapunov orbits) all have such crossings. The guess must
//!   lie on one: y0 = vx0 = vz0 = 0. The residual is F = [y, vx, vz] at T/2 (for a
//!   planar guess, z0 = vz0 = 0 with z0 held, vz stays 0 identically and F = [y, vx]);
//!   the unknowns are the free variables among x0, z0, vy0 and the period.
//! - **single shooting** over the full period, for orbits without that symmetry (or
//!   started off the symmetry plane): F = x(T) - x0 (six rows), the unknowns any of
//!   the six initial components and the period.
//! - **multiple shooting** over N segments of the period, with continuity,
//!   periodicity and a phase condition ([`crate::dynamics::shooting`]): any periodic
//!   orbit, and the more robust alternative to single shooting for unstable ones.
//!
//! Newton step. With Phi = Phi(t_f, 0) at the end of the arc and f the drift there,
//! the columns of dF/dv are the rows of F taken from Phi's column j (initial state
//! component j; minus e_j for single shooting) and from f/2 (period, symmetric
//! method: the arc is T/2) or f (single shooting). With as many unknowns as residual
//! rows the step solves dF dv = -F; with more (e.g. x0 free as well) it is the
//! minimum-norm step, through the pseudo-inverse. Single shooting is always
//! rank-deficient by one at a periodic orbit (the Jacobi integral: grad C^T (Phi - I)
//! = 0 and grad C^T f = 0 along the orbit), so it also uses the pseudo-inverse, with
//! singular values below 1e-12 of the largest dropped; the residual's component
//! along the dropped direction is of second order, so the step stays bounded.
//!
//! Globalization: a step that does not reduce |F| is halved, up to 8 times, and so
//! is a step that takes the period out of [T_guess/2, 2 T_guess] (the trivial
//! solution T -> 0 of the symmetric conditions attracts poor guesses). The
//! iteration stops when |F|_inf < 1e-13 (LU, VU), or when no step reduces |F| any
//! more while |F|_inf < 1e-10 (the floor set by the integration at rtol = 1e-13; the
//! closure reported then says what was reached). Anything else is an
//! [`Error::Convergence`] naming the method, the free variables, the iteration and
//! the last residual.

use serde::{Deserialize, Serialize};

use crate::dynamics::cr3bp::Cr3bp;
use crate::dynamics::integrate::Tolerances;
use crate::dynamics::orbit::{
    check_state, closure, orbit_tolerances, propagate_stm_with, uncorrected, CorrectedOrbit,
};
use crate::error::{Error, Result};
use crate::linalg::{Mat6, Vec6};
use nalgebra::{DMatrix, DVector};

/// An unknown of the correction: a component of the initial state, or the period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FreeVariable {
    X0,
    Y0,
    Z0,
    Vx0,
    Vy0,
    Vz0,
    Period,
}

impl FreeVariable {
    /// The six state components, in state order.
    pub const STATE: [FreeVariable; 6] = [
        FreeVariable::X0,
        FreeVariable::Y0,
        FreeVariable::Z0,
        FreeVariable::Vx0,
        FreeVariable::Vy0,
        FreeVariable::Vz0,
    ];

    /// The name used in scenarios and messages.
    pub fn name(self) -> &'static str {
        match self {
            FreeVariable::X0 => "x0",
            FreeVariable::Y0 => "y0",
            FreeVariable::Z0 => "z0",
            FreeVariable::Vx0 => "vx0",
            FreeVariable::Vy0 => "vy0",
            FreeVariable::Vz0 => "vz0",
            FreeVariable::Period => "period",
        }
    }

    /// The state index of a state component, `None` for the period.
    pub fn state_index(self) -> Option<usize> {
        FreeVariable::STATE.iter().position(|&v| v == self)
    }
}

/// How the orbit is corrected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Half-period correction of an orbit symmetric about the xz plane.
    #[default]
    XzSymmetric,
    /// Full-period single shooting, x(T) = x0.
    SingleShooting,
    /// Multiple shooting over `Correction::segments` segments of the period.
    MultipleShooting,
}

impl Method {
    /// The name used in scenarios and messages.
    pub fn name(self) -> &'static str {
        match self {
            Method::XzSymmetric => "xz_symmetric",
            Method::SingleShooting => "single_shooting",
            Method::MultipleShooting => "multiple_shooting",
        }
    }
}

/// What to correct: the method and its unknowns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Correction {
    pub method: Method,
    /// The unknowns among the initial state (for multiple shooting: of its first patch
    /// point; the interior patch points are always free) and the period.
    pub free: Vec<FreeVariable>,
    /// Segments of multiple shooting (`None` for the other methods).
    pub segments: Option<usize>,
}

impl Correction {
    /// The unknowns used when a scenario names none: for the symmetric method vy0 and
    /// the period with x0 held, plus z0 for a spatial guess (z0 != 0), which is the
    /// classical choice for halo orbits and NRHOs; for single shooting every initial
    /// component and the period (the minimum-norm Newton step then picks the nearest
    /// periodic orbit), and so for multiple shooting, with
    /// [`DEFAULT_SEGMENTS`](crate::dynamics::shooting::DEFAULT_SEGMENTS) segments.
    pub fn default_for(method: Method, guess: &Vec6) -> Self {
        let free = match method {
            Method::XzSymmetric if guess[2] != 0.0 => {
                vec![FreeVariable::Z0, FreeVariable::Vy0, FreeVariable::Period]
            }
            Method::XzSymmetric => vec![FreeVariable::Vy0, FreeVariable::Period],
            Method::SingleShooting | Method::MultipleShooting => {
                let mut v = FreeVariable::STATE.to_vec();
                v.push(FreeVariable::Period);
                v
            }
        };
        let segments = (method == Method::MultipleShooting)
            .then_some(crate::dynamics::shooting::DEFAULT_SEGMENTS);
        Correction {
            method,
            free,
            segments,
        }
    }

    /// "xz_symmetric (free: z0, vy0, period)", "multiple_shooting (8 segments; free:
    /// x0, ...)".
    pub fn describe(&self) -> String {
        let names: Vec<&str> = self.free.iter().map(|v| v.name()).collect();
        let segments = match self.segments {
            Some(n) => format!("{n} segments; "),
            None => String::new(),
        };
        format!(
            "{} ({segments}free: {})",
            self.method.name(),
            names.join(", ")
        )
    }

    pub(crate) fn what(&self) -> String {
        format!("orbit correction {}", self.describe())
    }

    /// The free variables must be distinct, allowed by the method, and at least as
    /// many as the residual rows.
    fn validate(&self, guess: &Vec6) -> Result<usize> {
        let field = "reference.free";
        let bad = |reason: String| Error::Scenario {
            field: field.into(),
            value: format!(
                "{:?}",
                self.free.iter().map(|v| v.name()).collect::<Vec<_>>()
            ),
            reason,
        };
        for (i, v) in self.free.iter().enumerate() {
            if self.free[..i].contains(v) {
                return Err(bad(format!("{} is listed twice", v.name())));
            }
        }
        let rows =
            match self.method {
                Method::XzSymmetric => {
                    for (i, name) in [(1, "y0"), (3, "vx0"), (5, "vz0")] {
                        if guess[i] != 0.0 {
                            return Err(Error::input(
                                "reference.initial_state",
                                format!(
                                    "{name} = {} must be 0 for the xz-symmetric correction \
                                 (a perpendicular crossing of the xz plane: y = vx = vz = 0); \
                                 use method = \"single_shooting\" for other orbits",
                                    guess[i]
                                ),
                            ));
                        }
                    }
                    if let Some(v) = self.free.iter().find(|v| {
                        matches!(v, FreeVariable::Y0 | FreeVariable::Vx0 | FreeVariable::Vz0)
                    }) {
                        return Err(bad(format!(
                            "{} cannot be free in the xz-symmetric correction (it must stay 0); \
                         the choices are x0, z0, vy0 and period",
                            v.name()
                        )));
                    }
                    if symmetric_rows(guess, &self.free) == 3 {
                        3
                    } else {
                        2
                    }
                }
                Method::SingleShooting => 6,
                Method::MultipleShooting => {
                    // Continuity and periodicity hold for any free set: an X_0 with
                    // fewer free components than independent rows is corrected by
                    // Gauss-Newton, which converges where the orbit through it exists
                    // (e.g. by the xz symmetry) and otherwise stops with its residual.
                    let n = self.segments.unwrap_or(0);
                    if !(1..=MAX_SEGMENTS).contains(&n) {
                        return Err(Error::Scenario {
                            field: "reference.segments".into(),
                            value: n.to_string(),
                            reason: format!("multiple shooting needs 1 to {MAX_SEGMENTS} segments"),
                        });
                    }
                    return Ok(6 * n + 1);
                }
            };
        // Single shooting loses one equation to the Jacobi integral.
        let needed = if self.method == Method::SingleShooting {
            rows - 1
        } else {
            rows
        };
        if self.free.len() < needed {
            return Err(bad(format!(
                "{} free variable(s) for {needed} independent equations of the {} correction",
                self.free.len(),
                self.method.name()
            )));
        }
        Ok(rows)
    }
}

/// Residual rows of the symmetric method: [y, vx, vz] for a spatial problem, [y, vx]
/// for a planar one (z0 = vz0 = 0 and z0 held: vz stays 0).
fn symmetric_rows(guess: &Vec6, free: &[FreeVariable]) -> usize {
    if guess[2] != 0.0 || free.contains(&FreeVariable::Z0) {
        3
    } else {
        2
    }
}

/// Most segments of multiple shooting.
pub const MAX_SEGMENTS: usize = 200;

pub(crate) const MAX_ITER: usize = 40;
/// Converged when |F|_inf is below this (LU, VU).
pub(crate) const TOL: f64 = 1e-13;
/// Accepted as converged when no step reduces |F| any more and |F|_inf is below this.
pub(crate) const NOISE_FLOOR: f64 = 1e-10;
pub(crate) const MAX_HALVINGS: usize = 8;
/// The period may move within this factor range of the guess: y = vx = vz = 0 holds
/// trivially at T/2 -> 0, which a free period would otherwise slide towards from a
/// poor guess.
pub(crate) const PERIOD_RANGE: (f64, f64) = (0.5, 2.0);
/// Step budget of one propagation: the orbits of interest take a few hundred to a few
/// thousand DOP853 steps per period (the 9:2 NRHO about 600); a trial that needs far
/// more is grazing a primary and is treated as a failed trial, quickly.
const MAX_STEPS: usize = 20_000;

pub(crate) fn tolerances() -> Tolerances {
    Tolerances {
        max_steps: MAX_STEPS,
        ..orbit_tolerances()
    }
}

/// One evaluation: the residual and its Jacobian with respect to the free variables.
pub(crate) struct Eval {
    pub(crate) f: DVector<f64>,
    pub(crate) j: DMatrix<f64>,
}

impl Eval {
    pub(crate) fn norm_inf(&self) -> f64 {
        self.f.amax()
    }
}

/// Rows of the symmetric residual in the state.
const SYM_ROWS: [usize; 3] = [1, 3, 5];

fn evaluate(model: &Cr3bp, c: &Correction, rows: usize, x0: &Vec6, period: f64) -> Result<Eval> {
    let (arc, sym) = match c.method {
        Method::XzSymmetric => (0.5 * period, true),
        Method::SingleShooting | Method::MultipleShooting => (period, false),
    };
    let (xf, phi) = propagate_stm_with(model, x0, 0.0, arc, tolerances())?;
    let fx = model.drift(&xf);
    let row_of = |r: usize| if sym { SYM_ROWS[r] } else { r };
    let f = DVector::from_fn(rows, |r, _| {
        let i = row_of(r);
        if sym {
            xf[i]
        } else {
            xf[i] - x0[i]
        }
    });
    let j = DMatrix::from_fn(rows, c.free.len(), |r, col| {
        let i = row_of(r);
        match c.free[col].state_index() {
            Some(s) => phi[(i, s)] - if !sym && i == s { 1.0 } else { 0.0 },
            None => fx[i] * if sym { 0.5 } else { 1.0 },
        }
    });
    Ok(Eval { f, j })
}

/// The Newton step -J^+ F (a plain solve when J is square and well conditioned).
fn newton_step(e: &Eval) -> Option<DVector<f64>> {
    let j = &e.j;
    if j.nrows() == j.ncols() {
        if let Some(s) = j.clone().lu().solve(&e.f) {
            if s.iter().all(|v| v.is_finite()) {
                return Some(-s);
            }
        }
    }
    least_norm_step(e)
}

/// The least-norm least-squares step -J^+ F, singular values below 1e-12 of the
/// largest dropped.
pub(crate) fn least_norm_step(e: &Eval) -> Option<DVector<f64>> {
    let j = &e.j;
    let svd = j.clone().svd(true, true);
    let smax = svd.singular_values.max();
    if !(smax.is_finite() && smax > 0.0) {
        return None;
    }
    let s = svd.solve(&e.f, 1e-12 * smax).ok()?;
    s.iter().all(|v| v.is_finite()).then(|| -s)
}

fn apply(c: &Correction, x0: &Vec6, period: f64, step: &DVector<f64>, alpha: f64) -> (Vec6, f64) {
    let (mut x, mut t) = (*x0, period);
    for (v, d) in c.free.iter().zip(step.iter()) {
        match v.state_index() {
            Some(i) => x[i] += alpha * d,
            None => t += alpha * d,
        }
    }
    (x, t)
}

fn iterate_text(c: &Correction, x0: &Vec6, period: f64) -> String {
    let parts: Vec<String> = c
        .free
        .iter()
        .map(|v| match v.state_index() {
            Some(i) => format!("{} = {:.15}", v.name(), x0[i]),
            None => format!("period = {period:.15} TU"),
        })
        .collect();
    parts.join(", ")
}

/// Correct `guess` (period `period_guess`) into a periodic orbit (see the module docs).
pub fn correct(
    model: &Cr3bp,
    guess: &Vec6,
    period_guess: f64,
    c: &Correction,
) -> Result<CorrectedOrbit> {
    check_state("reference.initial_state", guess)?;
    let base = uncorrected(model, guess, period_guess)?;
    let rows = c.validate(guess)?;
    let residual_name = match (c.method, rows) {
        (Method::XzSymmetric, 3) => "|y, vx, vz| at T/2",
        (Method::XzSymmetric, _) => "|y, vx| at T/2",
        (Method::SingleShooting, _) => "|x(T) - x0|",
        (Method::MultipleShooting, _) => {
            let n = c.segments.expect("validated");
            return crate::dynamics::shooting::correct(model, guess, period_guess, c, n, base);
        }
    };
    let (mut x0, mut period) = (*guess, period_guess);
    let mut e = evaluate(model, c, rows, &x0, period).map_err(|err| Error::Convergence {
        what: c.what(),
        reason: format!("the guess cannot be propagated over the arc: {err}"),
    })?;
    let fail = |it: usize, res: f64, x0: &Vec6, period: f64, why: &str| Error::Convergence {
        what: c.what(),
        reason: format!(
            "{why} at iteration {it}: last residual {residual_name} = {res:e} (max norm; \
             tolerance {TOL:e}); last iterate {}",
            iterate_text(c, x0, period)
        ),
    };
    for it in 1..=MAX_ITER {
        let res = e.norm_inf();
        if res < TOL {
            return finish(model, c, base, x0, period, it - 1);
        }
        let step =
            newton_step(&e).ok_or_else(|| fail(it, res, &x0, period, "singular Newton matrix"))?;
        let mut alpha = 1.0;
        let mut accepted = None;
        for _ in 0..=MAX_HALVINGS {
            let (xt, tt) = apply(c, &x0, period, &step, alpha);
            let in_range = tt > PERIOD_RANGE.0 * period_guess && tt < PERIOD_RANGE.1 * period_guess;
            if in_range && xt.iter().all(|v| v.is_finite()) {
                // A trial that leaves the domain (e.g. into a primary) is halved too.
                if let Ok(et) = evaluate(model, c, rows, &xt, tt) {
                    if et.norm_inf() < res {
                        accepted = Some((xt, tt, et));
                        break;
                    }
                }
            }
            alpha *= 0.5;
        }
        match accepted {
            Some((xt, tt, et)) => {
                x0 = xt;
                period = tt;
                e = et;
            }
            None if res < NOISE_FLOOR => return finish(model, c, base, x0, period, it - 1),
            None => {
                return Err(fail(
                    it,
                    res,
                    &x0,
                    period,
                    "no step reduces the residual (with the period kept within \
                     [T_guess/2, 2 T_guess]; a closer guess or other free variables may help)",
                ))
            }
        }
    }
    Err(fail(
        MAX_ITER,
        e.norm_inf(),
        &x0,
        period,
        "iteration limit reached",
    ))
}

pub(crate) fn finish(
    model: &Cr3bp,
    c: &Correction,
    base: CorrectedOrbit,
    x0: Vec6,
    period: f64,
    iterations: usize,
) -> Result<CorrectedOrbit> {
    let (closure, monodromy): (f64, Mat6) = closure(model, &x0, period)?;
    Ok(CorrectedOrbit {
        x0,
        period,
        closure,
        iterations,
        jacobi: model.jacobi(&x0),
        monodromy,
        correction: Some(c.clone()),
        ..base
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::dynamics::orbit::{propagate_state, states_at};
    use crate::units::{Units, MU_EARTH_MOON};

    /// A 9:2 L2 southern NRHO at its apolune (rounded digits, as published guesses
    /// are): x0 held, z0, vy0 and the period corrected.
    pub(crate) fn nrho_guess() -> (Vec6, f64) {
        (Vec6::new(1.0221, 0.0, -0.1821, 0.0, -0.1033, 0.0), 1.5111)
    }

    fn model() -> Cr3bp {
        Cr3bp::new(MU_EARTH_MOON)
    }

    pub(crate) fn nrho() -> CorrectedOrbit {
        let (g, t) = nrho_guess();
        correct(
            &model(),
            &g,
            t,
            &Correction::default_for(Method::XzSymmetric, &g),
        )
        .unwrap()
    }

    /// Distances from the Moon along the orbit at `n` uniform times, km.
    fn moon_distances(o: &CorrectedOrbit, n: usize) -> Vec<(f64, f64)> {
        let m = model();
        let u = Units::earth_moon();
        let ts: Vec<f64> = (0..=n).map(|k| o.period * k as f64 / n as f64).collect();
        let xs = states_at(&m, &o.x0, 0.0, &ts[1..]).unwrap();
        std::iter::once(&o.x0)
            .chain(&xs)
            .zip(&ts)
            .map(|(x, &t)| (t, (x.fixed_rows::<3>(0) - m.moon()).norm() * u.lu_km))
            .collect()
    }

    #[test]
    fn nrho_matches_the_published_9_2_resonance() {
        // Published: the 9:2 synodic-resonant L2 southern NRHO (the Gateway's) has a
        // period of 2/9 of a synodic month, 6.562 days (29.5306 d x 2/9), a perilune
        // radius of about 3,200 to 3,300 km over the north pole and an apolune of
        // about 70,000 km over the south.
        let o = nrho();
        let u = Units::earth_moon();
        let days = o.period * u.tu_s / 86400.0;
        let d = moon_distances(&o, 4000);
        let (tp, rp) = d
            .iter()
            .copied()
            .fold((0.0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
        let ra = d.iter().map(|p| p.1).fold(0.0, f64::max);
        eprintln!(
            "NRHO: x0 {:?}, T = {:.12} TU = {days:.4} d, {} iterations, closure {:e} \
             (guess {:e}), C = {:.12}, perilune {rp:.1} km at t = {tp:.4}, apolune {ra:.1} km",
            o.x0.as_slice(),
            o.period,
            o.iterations,
            o.closure,
            o.closure_uncorrected,
            o.jacobi
        );
        assert!((days - 6.562).abs() < 0.02, "period {days} d");
        assert!(rp > 3000.0 && rp < 3500.0, "perilune {rp} km");
        assert!(ra > 65_000.0 && ra < 75_000.0, "apolune {ra} km");
        // Perilune half a period after apolune, over the north pole (z > 0).
        assert!((tp - 0.5 * o.period).abs() < 2.0 * o.period / 4000.0);
        let xp = propagate_state(&model(), &o.x0, 0.0, 0.5 * o.period).unwrap();
        assert!(xp[2] > 0.0 && o.x0[2] < 0.0);
        // x0 held, the others moved by the correction of rounded digits only.
        assert_eq!(o.x0[0], 1.0221);
        assert!((o.x0[2] + 0.1821).abs() < 1e-3 && (o.x0[4] + 0.1033).abs() < 1e-3);
        assert!(o.closure < 1e-10, "closure {:e}", o.closure);
        assert!(o.closure_uncorrected > 1e3 * o.closure);
        // The symmetric conditions at T/2, re-checked by an independent propagation.
        assert!(xp[1].abs() < 1e-11 && xp[3].abs() < 1e-11 && xp[5].abs() < 1e-11);
    }

    #[test]
    fn nrho_conserves_the_jacobi_constant() {
        let o = nrho();
        let m = model();
        let ts: Vec<f64> = (1..=2000).map(|k| o.period * k as f64 / 2000.0).collect();
        let xs = states_at(&m, &o.x0, 0.0, &ts).unwrap();
        let worst = xs
            .iter()
            .map(|x| (m.jacobi(x) - o.jacobi).abs())
            .fold(0.0, f64::max);
        // Measured 8e-15 (DOP853 at 1e-13 through a perilune at 3,250 km).
        assert!(worst < 1e-12, "Jacobi drift {worst:e}");
        assert!((o.jacobi - 3.0464).abs() < 1e-3, "C = {}", o.jacobi);
    }

    #[test]
    fn stm_matches_finite_differences_through_perilune() {
        // Phi(t_p + h, t_p - h) across the perilune, where the gravity gradient is
        // largest, against central differences of the flow. Step delta = 1e-6 (LU,
        // VU): truncation (delta / r_p)^2 ~ 1.4e-8 relative, integration noise
        // 1e-13 / delta = 1e-7 absolute against entries up to ~1e2. Measured: max |Phi|
        // = 51, mismatch 1.9e-9 of it.
        let o = nrho();
        let m = model();
        let (tp, h) = (0.5 * o.period, 0.05);
        let x_start = propagate_state(&m, &o.x0, 0.0, tp - h).unwrap();
        let (_, phi) = crate::dynamics::orbit::propagate_stm(&m, &x_start, 0.0, 2.0 * h).unwrap();
        let delta = 1e-6;
        let scale = phi.abs().max();
        let mut worst: f64 = 0.0;
        for j in 0..6 {
            let (mut xp, mut xm) = (x_start, x_start);
            xp[j] += delta;
            xm[j] -= delta;
            let col = (propagate_state(&m, &xp, 0.0, 2.0 * h).unwrap()
                - propagate_state(&m, &xm, 0.0, 2.0 * h).unwrap())
                / (2.0 * delta);
            for i in 0..6 {
                worst = worst.max((phi[(i, j)] - col[i]).abs() / scale);
            }
        }
        eprintln!(
            "STM through perilune: max |Phi| = {scale:.1}, worst FD mismatch {worst:e} of it"
        );
        assert!(scale > 10.0, "the arc is not stiff: max |Phi| = {scale}");
        assert!(worst < 1e-6, "STM vs FD: {worst:e}");
        assert!((phi.determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn fixed_period_nrho_is_the_9_2_resonance_exactly() {
        // Hold the period at 2/9 of the synodic month and free x0 instead.
        let u = Units::earth_moon();
        let t92 = 2.0 * 29.530589 / 9.0 * 86400.0 / u.tu_s;
        let (g, _) = nrho_guess();
        let c = Correction {
            method: Method::XzSymmetric,
            free: vec![FreeVariable::X0, FreeVariable::Z0, FreeVariable::Vy0],
            segments: None,
        };
        let o = correct(&model(), &g, t92, &c).unwrap();
        assert_eq!(o.period, t92);
        assert!(o.closure < 1e-10, "closure {:e}", o.closure);
        let free_period = nrho();
        // The resonant orbit is the x0 = 1.0221 one moved a little along the family.
        assert!((o.x0[0] - free_period.x0[0]).abs() < 1e-3);
        assert!((o.jacobi - free_period.jacobi).abs() < 1e-3);
        assert_eq!(o.correction.as_ref(), Some(&c));
    }

    #[test]
    fn l2_halo_with_z0_held() {
        let g = Vec6::new(1.1734, 0.0, -0.08, 0.0, -0.1845, 0.0);
        let c = Correction {
            method: Method::XzSymmetric,
            free: vec![FreeVariable::X0, FreeVariable::Vy0, FreeVariable::Period],
            segments: None,
        };
        let o = correct(&model(), &g, 3.3611, &c).unwrap();
        assert_eq!(o.x0[2], -0.08);
        assert!(o.closure < 1e-10, "closure {:e}", o.closure);
        let days = o.period * Units::earth_moon().tu_s / 86400.0;
        // An L2 halo: a period of about two weeks, beyond L2 (x = 1.1557) at x0.
        assert!(days > 13.0 && days < 16.0, "{days} d");
        assert!(o.x0[0] > 1.1557);
        // Unstable: the monodromy has a real eigenvalue far above 1.
        let lmax = o
            .monodromy
            .complex_eigenvalues()
            .iter()
            .map(|e| e.norm())
            .fold(0.0, f64::max);
        assert!(lmax > 100.0, "largest |eigenvalue| {lmax}");
    }

    #[test]
    fn single_shooting_closes_an_orbit_started_off_the_symmetry_plane() {
        // Start the NRHO a third of a period in (no symmetry there), perturb the state
        // and the period, and let full-period single shooting find a periodic orbit.
        let o = nrho();
        let m = model();
        let mut x = propagate_state(&m, &o.x0, 0.0, o.period / 3.0).unwrap();
        x[0] += 2e-5;
        x[4] -= 3e-5;
        let period = o.period * (1.0 + 1e-4);
        let c = Correction::default_for(Method::SingleShooting, &x);
        assert_eq!(c.free.len(), 7);
        let s = correct(&m, &x, period, &c).unwrap();
        eprintln!(
            "single shooting: {} iterations, closure {:e} (guess {:e}), T {} vs {}",
            s.iterations, s.closure, s.closure_uncorrected, s.period, o.period
        );
        assert!(s.closure < 1e-10, "closure {:e}", s.closure);
        assert!(s.closure_uncorrected > 1e-5);
        // A neighbour on the NRHO family: nearly the same period and energy.
        assert!((s.period - o.period).abs() < 1e-3 * o.period);
        assert!((s.jacobi - o.jacobi).abs() < 1e-3);
        // And really periodic: the monodromy maps the flow direction to itself.
        let f0 = m.drift(&s.x0);
        assert!((s.monodromy * f0 - f0).norm() < 1e-7 * f0.norm());
    }

    #[test]
    fn divergence_names_the_free_variables_and_the_last_residual() {
        // A guess far from any symmetric periodic orbit with x0 held.
        let g = Vec6::new(1.16, 0.0, -0.08, 0.0, -0.18, 0.0);
        let c = Correction::default_for(Method::XzSymmetric, &g);
        let err = correct(&model(), &g, 3.3, &c).unwrap_err().to_string();
        for want in [
            "free: z0, vy0, period",
            "last residual |y, vx, vz| at T/2 =",
            "iteration",
        ] {
            assert!(err.contains(want), "`{err}` lacks `{want}`");
        }
    }

    #[test]
    fn bad_free_variables_are_named() {
        let (g, t) = nrho_guess();
        let m = model();
        let cases: [(&[FreeVariable], &str); 3] = [
            (
                &[FreeVariable::Z0, FreeVariable::Z0, FreeVariable::Period],
                "listed twice",
            ),
            (
                &[FreeVariable::Y0, FreeVariable::Vy0, FreeVariable::Period],
                "y0 cannot be free",
            ),
            (
                &[FreeVariable::Vy0, FreeVariable::Period],
                "2 free variable(s) for 3",
            ),
        ];
        for (free, want) in cases {
            let c = Correction {
                method: Method::XzSymmetric,
                free: free.to_vec(),
                segments: None,
            };
            let err = correct(&m, &g, t, &c).unwrap_err().to_string();
            assert!(
                err.contains(want) && err.contains("reference.free"),
                "{err}"
            );
        }
        let mut off = g;
        off[3] = 0.01;
        let c = Correction::default_for(Method::XzSymmetric, &off);
        let err = correct(&m, &off, t, &c).unwrap_err().to_string();
        assert!(
            err.contains("vx0") && err.contains("single_shooting"),
            "{err}"
        );
    }
}
