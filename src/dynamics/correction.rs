//! Differential correction of a periodic orbit guess (SPEC 3), by Newton's method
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
}

impl Method {
    /// The name used in scenarios and messages.
    pub fn name(self) -> &'static str {
        match self {
            Method::XzSymmetric => "xz_symmetric",
            Method::SingleShooting => "single_shooting",
        }
    }
}

/// What to correct: the method and its unknowns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Correction {
    pub method: Method,
    pub free: Vec<FreeVariable>,
}

impl Correction {
    /// The unknowns used when a scenario names none: for the symmetric method vy0 and
    /// the period with x0 held, plus z0 for a spatial guess (z0 != 0), which is the
    /// classical choice for halo orbits and NRHOs; for single shooting every initial
    /// component and the period (the minimum-norm Newton step then picks the nearest
    /// periodic orbit).
    pub fn default_for(method: Method, guess: &Vec6) -> Self {
        let free = match method {
            Method::XzSymmetric if guess[2] != 0.0 => {
                vec![FreeVariable::Z0, FreeVariable::Vy0, FreeVariable::Period]
            }
            Method::XzSymmetric => vec![FreeVariable::Vy0, FreeVariable::Period],
            Method::SingleShooting => {
                let mut v = FreeVariable::STATE.to_vec();
                v.push(FreeVariable::Period);
                v
            }
        };
        Correction { method, free }
    }

    /// "xz_symmetric (free: z0, vy0, period)".
    pub fn describe(&self) -> String {
        let names: Vec<&str> = self.free.iter().map(|v| v.name()).collect();
        format!("{} (free: {})", self.method.name(), names.join(", "))
    }

    fn what(&self) -> String {
        format!("orbit correction {}", self.describe())
    }

    /// The free variables must be distinct, allowed by the method, and at least as
    /// many as the residual rows.
    fn validate(&self, guess: &Vec6) -> Result<usize> {
        let field = "reference.free";
        let bad = |reason: String| Error::Scenario {
            field: field.into(),
            value: format!("{:?}", self.free.iter().map(|v| v.name()).collect::<Vec<_>>()),
            reason,
        };
        for (i, v) in self.free.iter().enumerate() {
            if self.free[..i].contains(v) {
                return Err(bad(format!("{} is listed twice", v.name())));
            }
        }
        let rows = match self.method {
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
                if let Some(v) = self
                    .free
                    .iter()
                    .find(|v| matches!(v, FreeVariable::Y0 | FreeVariable::Vx0 | FreeVariable::Vz0))
                {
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

const MAX_ITER: usize = 40;
/// Converged when |F|_inf is below this (LU, VU).
const TOL: f64 = 1e-13;
/// Accepted as converged when no step reduces |F| any more and |F|_inf is below this.
const NOISE_FLOOR: f64 = 1e-10;
const MAX_HALVINGS: usize = 8;
/// The period may move within this factor range of the guess: y = vx = vz = 0 holds
/// trivially at T/2 -> 0, which a free period would otherwise slide towards from a
/// poor guess.
const PERIOD_RANGE: (f64, f64) = (0.5, 2.0);
/// Step budget of one propagation: the orbits of interest take a few hundred to a few
/// thousand DOP853 steps per period (the 9:2 NRHO about 600); a trial that needs far
/// more is grazing a primary and is treated as a failed trial, quickly.
const MAX_STEPS: usize = 20_000;

fn tolerances() -> Tolerances {
    Tolerances {
        max_steps: MAX_STEPS,
        ..orbit_tolerances()
    }
}

/// One evaluation: the residual and its Jacobian with respect to the free variables.
struct Eval {
    f: DVector<f64>,
    j: DMatrix<f64>,
}

impl Eval {
    fn norm_inf(&self) -> f64 {
        self.f.amax()
    }
}

/// Rows of the symmetric residual in the state.
const SYM_ROWS: [usize; 3] = [1, 3, 5];

fn evaluate(
    model: &Cr3bp,
    c: &Correction,
    rows: usize,
    x0: &Vec6,
    period: f64,
) -> Result<Eval> {
    let (arc, sym) = match c.method {
        Method::XzSymmetric => (0.5 * period, true),
        Method::SingleShooting => (period, false),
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
        let step = newton_step(&e)
            .ok_or_else(|| fail(it, res, &x0, period, "singular Newton matrix"))?;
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

fn finish(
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
