//! Reference-orbit propagation, the state transition matrix, and the corrected orbit
//! (the paper's Sec. VI-B gives the DRO's mu_0 = [0.77819, 0, 0, 0, 0.55593, 0] and
//! T = 3.7247 TU, both rounded); the differential corrections themselves are in
//! [`crate::dynamics::correction`].
//!
//! The published initial state and period are rounded. A planar orbit symmetric about
//! the x axis that crosses it perpendicularly at t = 0 is periodic when it crosses it
//! perpendicularly again at T/2: y(T/2) = vx(T/2) = 0. Holding x0 we solve these two
//! equations for (vy0, T/2) by Newton's method with the STM (the z, vz components are
//! zero and stay zero): [`correct_symmetric`], the planar case of the xz-symmetric
//! correction. Closure is measured as |x(T) - x(0)| (Euclidean over the six
//! normalized components) by a full-period integration.
//!
//! Integration uses DOP853 at rtol = atol = 1e-13 (see `integrate`). Paper scenario:
//! the published digits close to 2.5e-5; after 2 Newton iterations vy0 =
//! 0.555928321619083, T = 3.724593305321273 TU and the closure is 1.3e-14.

use crate::dynamics::correction::{correct, Correction, FreeVariable, Method};
use crate::dynamics::cr3bp::Cr3bp;
use crate::dynamics::integrate::{Integrator, Tolerances};
use crate::error::{Error, Result};
use crate::linalg::{Mat6, Vec6};
use nalgebra::SVector;
use serde::{Deserialize, Serialize};

/// State and STM packed for integration: x (6) then Phi column-major (36).
pub type StateStm = SVector<f64, 42>;

/// Tolerances used for the reference orbit and its STM.
pub fn orbit_tolerances() -> Tolerances {
    Tolerances::uniform(1e-13)
}

/// Pack a state and an STM.
pub fn pack_stm(x: &Vec6, phi: &Mat6) -> StateStm {
    let mut y = StateStm::zeros();
    y.fixed_rows_mut::<6>(0).copy_from(x);
    y.fixed_rows_mut::<36>(6).copy_from_slice(phi.as_slice());
    y
}

/// Unpack a state and an STM.
pub fn unpack_stm(y: &StateStm) -> (Vec6, Mat6) {
    let x = Vec6::from(y.fixed_rows::<6>(0));
    let phi = Mat6::from_column_slice(&y.as_slice()[6..42]);
    (x, phi)
}

/// Right-hand side of the state + STM equations: x' = f(x), Phi' = A(x) Phi.
#[inline(always)]
pub fn stm_rhs(model: &Cr3bp, y: &StateStm) -> StateStm {
    let (x, phi) = unpack_stm(y);
    let a = model.jacobian(&x);
    pack_stm(&model.drift(&x), &(a * phi))
}

pub(crate) fn check_state(what: &str, x: &Vec6) -> Result<()> {
    if x.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Error::input(
            what,
            format!("non-finite state {:?}", x.as_slice()),
        ))
    }
}

/// Propagate a state from t0 to t1 (either direction).
pub fn propagate_state(model: &Cr3bp, x0: &Vec6, t0: f64, t1: f64) -> Result<Vec6> {
    check_state("initial state", x0)?;
    let mut integ = Integrator::new(orbit_tolerances())?;
    let mut f = |_: f64, x: &Vec6| model.drift(x);
    let (mut t, mut x) = (t0, *x0);
    integ.advance(&mut f, &mut t, &mut x, t1)?;
    Ok(x)
}

/// Propagate a state and its STM Phi(t1, t0) from t0 to t1.
pub fn propagate_stm(model: &Cr3bp, x0: &Vec6, t0: f64, t1: f64) -> Result<(Vec6, Mat6)> {
    propagate_stm_with(model, x0, t0, t1, orbit_tolerances())
}

/// [`propagate_stm`] with explicit tolerances (e.g. a smaller step budget).
pub fn propagate_stm_with(
    model: &Cr3bp,
    x0: &Vec6,
    t0: f64,
    t1: f64,
    tol: Tolerances,
) -> Result<(Vec6, Mat6)> {
    check_state("initial state", x0)?;
    let mut integ = Integrator::new(tol)?;
    let mut f = |_: f64, y: &StateStm| stm_rhs(model, y);
    let (mut t, mut y) = (t0, pack_stm(x0, &Mat6::identity()));
    integ.advance(&mut f, &mut t, &mut y, t1)?;
    Ok(unpack_stm(&y))
}

/// States at the given times, starting from x(t0) = x0. The times must be sorted
/// (ascending or descending) and lie on one side of t0 in that order.
pub fn states_at(model: &Cr3bp, x0: &Vec6, t0: f64, times: &[f64]) -> Result<Vec<Vec6>> {
    check_state("initial state", x0)?;
    let mut integ = Integrator::new(orbit_tolerances())?;
    let mut f = |_: f64, x: &Vec6| model.drift(x);
    let (mut t, mut x) = (t0, *x0);
    let mut out = Vec::with_capacity(times.len());
    let mut dir = 0.0f64;
    for (i, &tk) in times.iter().enumerate() {
        if !tk.is_finite() {
            return Err(Error::input(
                format!("times[{i}]"),
                format!("{tk} is not finite"),
            ));
        }
        let d = (tk - t).signum();
        if tk != t && dir != 0.0 && d != dir {
            return Err(Error::input(
                format!("times[{i}]"),
                format!("{tk} is out of order (times must move away from t0 = {t0})"),
            ));
        }
        if tk != t {
            dir = d;
        }
        integ.advance(&mut f, &mut t, &mut x, tk)?;
        out.push(x);
    }
    Ok(out)
}

/// The corrected reference orbit.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectedOrbit {
    /// Corrected initial state.
    pub x0: Vec6,
    /// Corrected period, TU.
    pub period: f64,
    /// The state and period as given (rounded).
    pub x0_guess: Vec6,
    pub period_guess: f64,
    /// |x(T) - x(0)| of the given state and period.
    pub closure_uncorrected: f64,
    /// |x(T) - x(0)| of the corrected state and period.
    pub closure: f64,
    /// Newton iterations used (0 when not corrected).
    pub iterations: usize,
    /// Jacobi constant of the corrected state.
    pub jacobi: f64,
    /// Monodromy matrix Phi(T, 0) of the corrected orbit.
    pub monodromy: Mat6,
    /// The correction applied (`None` when the orbit is taken as given).
    pub correction: Option<Correction>,
}

/// |x(T) - x(0)| and the monodromy matrix over [0, period].
pub(crate) fn closure(model: &Cr3bp, x0: &Vec6, period: f64) -> Result<(f64, Mat6)> {
    let (xt, phi) = propagate_stm(model, x0, 0.0, period)?;
    Ok(((xt - x0).norm(), phi))
}

/// Take the given orbit as it is (no correction) and report its closure.
pub fn uncorrected(model: &Cr3bp, x0: &Vec6, period: f64) -> Result<CorrectedOrbit> {
    check_state("reference.initial_state", x0)?;
    if !(period.is_finite() && period > 0.0) {
        return Err(Error::input(
            "reference.period_tu",
            format!("{period} must be > 0"),
        ));
    }
    let (c, mono) = closure(model, x0, period)?;
    Ok(CorrectedOrbit {
        x0: *x0,
        period,
        x0_guess: *x0,
        period_guess: period,
        closure_uncorrected: c,
        closure: c,
        iterations: 0,
        jacobi: model.jacobi(x0),
        monodromy: mono,
        correction: None,
    })
}

/// Symmetric half-period differential correction of a planar orbit: hold x0, adjust
/// vy0 and T/2 so that y = vx = 0 at T/2. The guess must lie on the x axis with a
/// perpendicular velocity (y = z = vx = vz = 0).
pub fn correct_symmetric(model: &Cr3bp, guess: &Vec6, period_guess: f64) -> Result<CorrectedOrbit> {
    if guess[2] != 0.0 {
        return Err(Error::input(
            "reference.initial_state",
            format!(
                "z = {} must be 0 for the planar symmetric correction (x-axis crossing)",
                guess[2]
            ),
        ));
    }
    let c = Correction {
        method: Method::XzSymmetric,
        free: vec![FreeVariable::Vy0, FreeVariable::Period],
        segments: None,
    };
    correct(model, guess, period_guess, &c)
}

/// The reference orbit's correction (what plan.json and the report publish).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OrbitSummary {
    /// Corrected initial state.
    pub x0: [f64; 6],
    /// Corrected initial vy.
    pub vy0: f64,
    /// Corrected period, TU.
    pub period_tu: f64,
    /// |x(T) - x(0)| of the published (rounded) state and period.
    pub closure_error_uncorrected: f64,
    /// |x(T) - x(0)| after correction.
    pub closure_error: f64,
    /// Jacobi constant of the corrected orbit.
    pub jacobi: f64,
}

impl From<&CorrectedOrbit> for OrbitSummary {
    fn from(o: &CorrectedOrbit) -> Self {
        let mut x0 = [0.0; 6];
        x0.copy_from_slice(o.x0.as_slice());
        OrbitSummary {
            x0,
            vy0: o.x0[4],
            period_tu: o.period,
            closure_error_uncorrected: o.closure_uncorrected,
            closure_error: o.closure,
            jacobi: o.jacobi,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::units::MU_EARTH_MOON;

    fn paper() -> (Cr3bp, Vec6, f64) {
        (
            Cr3bp::new(MU_EARTH_MOON),
            Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0),
            3.7247,
        )
    }

    #[test]
    fn paper_dro_closes_after_correction() {
        let (m, x0, t) = paper();
        let o = correct_symmetric(&m, &x0, t).unwrap();
        println!(
            "vy0 = {:?}, T = {:?}, closure {:e} (uncorrected {:e}), {} iterations, C = {:.15}",
            o.x0[4], o.period, o.closure, o.closure_uncorrected, o.iterations, o.jacobi
        );
        assert!(o.closure < 1e-10, "closure {:e}", o.closure);
        // The rounded digits miss by orders of magnitude more.
        assert!(
            o.closure_uncorrected > 1e3 * o.closure.max(1e-13),
            "uncorrected {:e} vs corrected {:e}",
            o.closure_uncorrected,
            o.closure
        );
        // The correction is small: the published digits are rounded, not wrong.
        assert!((o.x0[4] - 0.55593).abs() < 1e-3, "vy0 = {}", o.x0[4]);
        assert!((o.period - 3.7247).abs() < 1e-2, "T = {}", o.period);
        assert_eq!(o.x0[0], 0.77819);
        assert!(o.iterations >= 1 && o.iterations < 10);
        // Jacobi constant and the half-period conditions, independently re-checked.
        let xh = propagate_state(&m, &o.x0, 0.0, 0.5 * o.period).unwrap();
        assert!(xh[1].abs() < 1e-11 && xh[3].abs() < 1e-11, "{xh:?}");
        assert!((m.jacobi(&xh) - o.jacobi).abs() < 1e-12);
        let s = OrbitSummary::from(&o);
        assert_eq!(s.vy0, o.x0[4]);
        assert_eq!(s.closure_error, o.closure);
    }

    #[test]
    fn monodromy_of_a_periodic_orbit_has_unit_eigenvalue_pair_and_unit_determinant() {
        // Phi(T) f(x0) = f(x(T)) = f(x0): the flow direction is an eigenvector with
        // eigenvalue 1 (an independent property of any periodic orbit's monodromy).
        let (m, x0, t) = paper();
        let o = correct_symmetric(&m, &x0, t).unwrap();
        let f0 = m.drift(&o.x0);
        let e = (o.monodromy * f0 - f0).norm() / f0.norm();
        assert!(e < 1e-9, "|Phi f - f| / |f| = {e:e}");
        assert!((o.monodromy.determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn correction_rejects_non_symmetric_guess() {
        let (m, mut x0, t) = paper();
        x0[3] = 0.01;
        let err = correct_symmetric(&m, &x0, t).unwrap_err().to_string();
        assert!(err.contains("vx"), "{err}");
        assert!(uncorrected(&m, &x0, -1.0).is_err());
    }

    #[test]
    fn states_at_matches_single_propagations() {
        let (m, x0, _) = paper();
        let times = [0.3, 0.9, 2.0];
        let xs = states_at(&m, &x0, 0.0, &times).unwrap();
        for (x, &t) in xs.iter().zip(&times) {
            let y = propagate_state(&m, &x0, 0.0, t).unwrap();
            assert!((x - y).norm() < 1e-11);
        }
        assert!(states_at(&m, &x0, 0.0, &[1.0, 0.5]).is_err());
    }
}
