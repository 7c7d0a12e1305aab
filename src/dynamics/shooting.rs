//! Multiple-shooting correction of a periodic orbit: the period is cut into N
//! segments of equal duration tau = T / N, each started from its own patch point X_i,
//! and Newton's method with the segments' state transition matrices moves the patch
//! points and the period until the segments join up and close.
//!
//! Unknowns: the free components of X_0 (the scenario's `free`; the others are held),
//! the period when it is free, and every component of the interior patch points
//! X_1 .. X_{N-1}. Residual, 6N + 1 rows:
//!
//! ```text
//! F_i = phi(X_i, tau) - X_{i+1}   (i = 0 .. N-2, continuity)
//! F_{N-1} = phi(X_{N-1}, tau) - X_0   (periodicity)
//! f(X_0^(n)) . (X_0 - X_0^(n)) = 0   (phase condition)
//! ```
//!
//! with X_0^(n) the current iterate: the step never slides X_0 along the orbit (the
//! flow direction is a null direction of the continuity and periodicity rows). The
//! Jacobian has Phi_i = Phi(t_i + tau, t_i) in block (i, X_i), -I in block
//! (i, X_{i+1 mod N}) and f(phi(X_i, tau)) / N in the period column. It is singular
//! at a periodic orbit (the Jacobi integral makes one residual row dependent, the
//! orbit family one unknown direction), so the step is the least-norm least-squares
//! one, -J^+ F, through the SVD with singular values below 1e-12 of the largest
//! dropped: with fewer unknowns than independent rows (e.g. an xz-symmetric start
//! with y0 = vx0 = vz0 held) it is the Gauss–Newton step of a consistent system, with
//! more it is the minimum-norm step. The segments are integrated in parallel.
//!
//! Against single shooting the segments are short: an error made at one patch point
//! grows only over tau, not over the period, which keeps the Newton matrix well
//! conditioned for unstable orbits (L1/L2 halos, whose monodromy has an eigenvalue of
//! a thousand) and through a close perilune. Globalization, tolerances and the
//! messages on divergence are those of the other methods (`correction`); the residual
//! named is the largest component of the continuity and periodicity rows. The
//! closure reported is that of one full-period propagation from the corrected X_0.

use rayon::prelude::*;

use crate::dynamics::correction::{
    finish, least_norm_step, tolerances, Correction, Eval, MAX_HALVINGS, MAX_ITER, NOISE_FLOOR,
    PERIOD_RANGE, TOL,
};
use crate::dynamics::cr3bp::Cr3bp;
use crate::dynamics::orbit::{propagate_stm_with, states_at, CorrectedOrbit};
use crate::error::{Error, Result};
use crate::linalg::{Mat6, Vec6};
use nalgebra::{DMatrix, DVector};

/// Segments used when a scenario names none.
pub const DEFAULT_SEGMENTS: usize = 8;

/// The iterate: the patch points and the period.
#[derive(Debug, Clone)]
struct Patches {
    x: Vec<Vec6>,
    period: f64,
}

/// Columns of the Jacobian: the free variables of X_0 (in `c.free` order), then the
/// six components of each interior patch point.
fn columns(c: &Correction, segments: usize) -> usize {
    c.free.len() + 6 * (segments - 1)
}

fn evaluate(model: &Cr3bp, c: &Correction, p: &Patches) -> Result<Eval> {
    let n = p.x.len();
    let tau = p.period / n as f64;
    let ends: Vec<(Vec6, Mat6)> =
        p.x.par_iter()
            .map(|x| propagate_stm_with(model, x, 0.0, tau, tolerances()))
            .collect::<Vec<Result<_>>>()
            .into_iter()
            .collect::<Result<_>>()?;
    let rows = 6 * n + 1;
    let mut f = DVector::zeros(rows);
    let mut j = DMatrix::zeros(rows, columns(c, n));
    // Column of interior patch point i (1..n-1), component r.
    let interior = |i: usize, r: usize| c.free.len() + 6 * (i - 1) + r;
    let f0 = model.drift(&p.x[0]);
    for (i, (xf, phi)) in ends.iter().enumerate() {
        let next = (i + 1) % n;
        let fx = model.drift(xf);
        for r in 0..6 {
            let row = 6 * i + r;
            f[row] = xf[r] - p.x[next][r];
            if i > 0 {
                for s in 0..6 {
                    j[(row, interior(i, s))] += phi[(r, s)];
                }
            }
            if next > 0 {
                j[(row, interior(next, r))] -= 1.0;
            }
            for (col, v) in c.free.iter().enumerate() {
                match v.state_index() {
                    Some(s) => {
                        if i == 0 {
                            j[(row, col)] += phi[(r, s)];
                        }
                        if next == 0 && s == r {
                            j[(row, col)] -= 1.0;
                        }
                    }
                    None => j[(row, col)] = fx[r] / n as f64,
                }
            }
        }
    }
    for (col, v) in c.free.iter().enumerate() {
        if let Some(s) = v.state_index() {
            j[(6 * n, col)] = f0[s];
        }
    }
    Ok(Eval { f, j })
}

fn apply(c: &Correction, p: &Patches, step: &DVector<f64>, alpha: f64) -> Patches {
    let mut q = p.clone();
    for (v, d) in c.free.iter().zip(step.iter()) {
        match v.state_index() {
            Some(i) => q.x[0][i] += alpha * d,
            None => q.period += alpha * d,
        }
    }
    let base = c.free.len();
    for (i, x) in q.x.iter_mut().enumerate().skip(1) {
        for r in 0..6 {
            x[r] += alpha * step[base + 6 * (i - 1) + r];
        }
    }
    q
}

fn iterate_text(c: &Correction, p: &Patches) -> String {
    let parts: Vec<String> = c
        .free
        .iter()
        .map(|v| match v.state_index() {
            Some(i) => format!("{} = {:.15}", v.name(), p.x[0][i]),
            None => format!("period = {:.15} TU", p.period),
        })
        .collect();
    parts.join(", ")
}

/// Correct `guess` (period `period_guess`) by multiple shooting with `segments`
/// segments (see the module docs). `base` is the uncorrected orbit (its closure).
pub(crate) fn correct(
    model: &Cr3bp,
    guess: &Vec6,
    period_guess: f64,
    c: &Correction,
    segments: usize,
    base: CorrectedOrbit,
) -> Result<CorrectedOrbit> {
    let what = c.what();
    let times: Vec<f64> = (1..segments)
        .map(|i| period_guess * i as f64 / segments as f64)
        .collect();
    let mut x = vec![*guess];
    x.extend(
        states_at(model, guess, 0.0, &times).map_err(|err| Error::Convergence {
            what: what.clone(),
            reason: format!("the guess cannot be propagated to its patch points: {err}"),
        })?,
    );
    let mut p = Patches {
        x,
        period: period_guess,
    };
    let mut e = evaluate(model, c, &p).map_err(|err| Error::Convergence {
        what: what.clone(),
        reason: format!("the guess's segments cannot be propagated: {err}"),
    })?;
    let fail = |it: usize, res: f64, p: &Patches, why: &str| Error::Convergence {
        what: what.clone(),
        reason: format!(
            "{why} at iteration {it}: last residual max |x_i(t_i + T/{segments}) - x_(i+1)| \
             over the {segments} segments = {res:e} (tolerance {TOL:e}); last iterate {}",
            iterate_text(c, p)
        ),
    };
    for it in 1..=MAX_ITER {
        let res = e.norm_inf();
        if res < TOL {
            return finish(model, c, base, p.x[0], p.period, it - 1);
        }
        let step =
            least_norm_step(&e).ok_or_else(|| fail(it, res, &p, "singular Newton matrix"))?;
        let mut alpha = 1.0;
        let mut accepted = None;
        for _ in 0..=MAX_HALVINGS {
            let q = apply(c, &p, &step, alpha);
            let in_range = q.period > PERIOD_RANGE.0 * period_guess
                && q.period < PERIOD_RANGE.1 * period_guess;
            if in_range && q.x.iter().all(|x| x.iter().all(|v| v.is_finite())) {
                if let Ok(eq) = evaluate(model, c, &q) {
                    if eq.norm_inf() < res {
                        accepted = Some((q, eq));
                        break;
                    }
                }
            }
            alpha *= 0.5;
        }
        match accepted {
            Some((q, eq)) => {
                p = q;
                e = eq;
            }
            None if res < NOISE_FLOOR => return finish(model, c, base, p.x[0], p.period, it - 1),
            None => {
                return Err(fail(
                    it,
                    res,
                    &p,
                    "no step reduces the residual (with the period kept within \
                     [T_guess/2, 2 T_guess]; a closer guess, more segments or other free \
                     variables may help)",
                ))
            }
        }
    }
    Err(fail(MAX_ITER, e.norm_inf(), &p, "iteration limit reached"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::correction::tests::nrho_guess;
    use crate::dynamics::correction::{correct as correct_any, FreeVariable, Method};
    use crate::dynamics::orbit::propagate_state;
    use crate::units::{Units, MU_EARTH_MOON};

    fn model() -> Cr3bp {
        Cr3bp::new(MU_EARTH_MOON)
    }

    fn with(method: Method, free: &[FreeVariable], segments: Option<usize>) -> Correction {
        Correction {
            method,
            free: free.to_vec(),
            segments,
        }
    }

    /// The largest |C(x) - C(x0)| along the orbit at `n` uniform times.
    fn jacobi_drift(o: &CorrectedOrbit, n: usize) -> f64 {
        let m = model();
        let ts: Vec<f64> = (1..=n).map(|k| o.period * k as f64 / n as f64).collect();
        states_at(&m, &o.x0, 0.0, &ts)
            .unwrap()
            .iter()
            .map(|x| (m.jacobi(x) - o.jacobi).abs())
            .fold(0.0, f64::max)
    }

    /// The Jacobian of the continuity, periodicity and phase rows against central
    /// differences of the residual, on three segments of the NRHO guess (one through
    /// perilune), every free variable and the period included.
    #[test]
    fn the_jacobian_matches_finite_differences() {
        let m = model();
        let (g, t) = nrho_guess();
        let mut c = Correction::default_for(Method::MultipleShooting, &g);
        c.segments = Some(3);
        let x: Vec<Vec6> = std::iter::once(g)
            .chain(states_at(&m, &g, 0.0, &[t / 3.0, 2.0 * t / 3.0]).unwrap())
            .collect();
        let p = Patches { x, period: t };
        let e = evaluate(&m, &c, &p).unwrap();
        assert_eq!((e.j.nrows(), e.j.ncols()), (19, 7 + 12));
        let delta = 1e-6;
        let scale = e.j.amax();
        let mut worst: f64 = 0.0;
        for col in 0..e.j.ncols() {
            let mut d = DVector::zeros(e.j.ncols());
            d[col] = delta;
            let fp = evaluate(&m, &c, &apply(&c, &p, &d, 1.0)).unwrap().f;
            let fm = evaluate(&m, &c, &apply(&c, &p, &d, -1.0)).unwrap().f;
            let fd = (fp - fm) / (2.0 * delta);
            // The phase row is linear in the step about the current iterate, with
            // residual 0 by construction: its derivative is the row itself.
            for r in 0..18 {
                worst = worst.max((fd[r] - e.j[(r, col)]).abs() / scale);
            }
        }
        eprintln!("multiple-shooting Jacobian: max entry {scale:.1}, FD mismatch {worst:e}");
        // Measured: entries up to 3.7, mismatch 2.2e-9 of the largest.
        assert!(
            scale > 2.0,
            "the segments' STMs are near the identity: {scale}"
        );
        assert!(worst < 1e-6, "Jacobian vs FD: {worst:e}");
        // The phase row is the flow direction at X_0 on the free components.
        let f0 = m.drift(&g);
        for s in 0..6 {
            assert_eq!(e.j[(18, s)], f0[s]);
        }
        assert!(e.j.row(18).columns(6, 13).iter().all(|&v| v == 0.0));
    }

    /// Started from the rounded guesses with the symmetric correction's free
    /// variables (the symmetric components held at 0), multiple shooting finds the
    /// orbit the symmetric correction finds: the planar DRO, the L2 halo and the 9:2
    /// NRHO at its fixed resonant period.
    #[test]
    fn it_reproduces_the_symmetric_corrections_orbits() {
        use FreeVariable::*;
        let u = Units::earth_moon();
        let t92 = 2.0 * 29.530589 / 9.0 * 86400.0 / u.tu_s;
        let (ng, _) = nrho_guess();
        let cases: [(&str, Vec6, f64, &[FreeVariable]); 3] = [
            (
                "DRO",
                Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0),
                3.7247,
                &[Vy0, Period],
            ),
            (
                "L2 halo",
                Vec6::new(1.1734, 0.0, -0.08, 0.0, -0.1845, 0.0),
                3.3611,
                &[X0, Vy0, Period],
            ),
            ("9:2 NRHO", ng, t92, &[X0, Z0, Vy0]),
        ];
        let m = model();
        for (name, g, t, free) in cases {
            let sym = correct_any(&m, &g, t, &with(Method::XzSymmetric, free, None)).unwrap();
            let ms = correct_any(
                &m,
                &g,
                t,
                &with(Method::MultipleShooting, free, Some(DEFAULT_SEGMENTS)),
            )
            .unwrap();
            let dx = (ms.x0 - sym.x0).amax();
            let dt = (ms.period - sym.period).abs();
            eprintln!(
                "{name}: {} iterations, closure {:e} (symmetric {:e}), |dx0| {dx:e}, |dT| {dt:e}, \
                 dC {:e}",
                ms.iterations,
                ms.closure,
                sym.closure,
                (ms.jacobi - sym.jacobi).abs()
            );
            assert!(ms.closure < 1e-10, "{name}: closure {:e}", ms.closure);
            assert!(dx < 1e-10 && dt < 1e-10, "{name}: dx0 {dx:e}, dT {dt:e}");
            assert!((ms.jacobi - sym.jacobi).abs() < 1e-11, "{name}");
            assert!(jacobi_drift(&ms, 500) < 1e-12, "{name}");
            // The held components stayed where they were.
            for (i, v) in FreeVariable::STATE.iter().enumerate() {
                if !free.contains(v) {
                    assert_eq!(ms.x0[i], g[i], "{name}: {} moved", v.name());
                }
            }
        }
    }

    /// An orbit without the symmetry: the L2 halo and the NRHO started a quarter and a
    /// third of a period in and perturbed in position and velocity (the halo by 1e-6,
    /// since its instability grows that to a closure of 1e-3 over the period; the
    /// NRHO by 1e-5), every state component free and the period held: multiple
    /// shooting returns to the orbit itself (the family member of that period), at
    /// the same phase (the phase condition), with its Jacobi constant, conserved along
    /// the corrected orbit, and the monodromy fixing the flow direction. With the
    /// period free as well the NRHO closes onto a neighbour on its family.
    #[test]
    fn it_closes_orbits_off_the_symmetry_plane() {
        let m = model();
        let halo_guess = Vec6::new(1.1734, 0.0, -0.08, 0.0, -0.1845, 0.0);
        let halo = correct_any(
            &m,
            &halo_guess,
            3.3611,
            &with(
                Method::XzSymmetric,
                &[FreeVariable::X0, FreeVariable::Vy0, FreeVariable::Period],
                None,
            ),
        )
        .unwrap();
        let nrho = crate::dynamics::correction::tests::nrho();
        let states = &FreeVariable::STATE;
        let cases = [
            ("L2 halo", &halo, 0.25, 1e-6, false),
            ("9:2 NRHO", &nrho, 1.0 / 3.0, 1e-5, false),
            ("9:2 NRHO, period free", &nrho, 1.0 / 3.0, 1e-5, true),
        ];
        for (name, o, frac, eps, period_free) in cases {
            let on = propagate_state(&m, &o.x0, 0.0, frac * o.period).unwrap();
            let mut x = on;
            x[0] += 2.0 * eps;
            x[2] -= eps;
            x[4] -= 3.0 * eps;
            let mut c = with(Method::MultipleShooting, states, Some(DEFAULT_SEGMENTS));
            let mut period = o.period;
            if period_free {
                c.free.push(FreeVariable::Period);
                period *= 1.0 + 10.0 * eps;
            }
            let s = correct_any(&m, &x, period, &c).unwrap();
            let f0 = m.drift(&s.x0);
            let fixed = (s.monodromy * f0 - f0).norm() / f0.norm();
            // The distance of the corrected X_0 from the orbit: from the nearest point
            // along it (a few Newton steps on the time from the starting phase).
            let mut t = frac * o.period;
            let mut back = f64::INFINITY;
            for _ in 0..4 {
                let y = propagate_state(&m, &o.x0, 0.0, t).unwrap();
                let fy = m.drift(&y);
                back = (s.x0 - y).norm();
                t += fy.dot(&(s.x0 - y)) / fy.norm_squared();
            }
            eprintln!(
                "{name}: {} iterations, closure {:e} (guess {:e}), T {} vs {}, |x0 - orbit| \
                 {back:e} (perturbation {:e}), dC {:e}, |Phi f - f| / |f| {fixed:e}",
                s.iterations,
                s.closure,
                s.closure_uncorrected,
                s.period,
                o.period,
                (x - on).norm(),
                (s.jacobi - o.jacobi).abs()
            );
            assert!(s.closure < 1e-10, "{name}: closure {:e}", s.closure);
            assert!(s.closure_uncorrected > 1e-5, "{name}");
            assert!(jacobi_drift(&s, 500) < 1e-12, "{name}");
            assert!(fixed < 1e-7, "{name}: {fixed:e}");
            if period_free {
                assert!((s.period - o.period).abs() < 1e-3 * o.period, "{name}");
                assert!((s.jacobi - o.jacobi).abs() < 1e-3, "{name}");
            } else {
                assert_eq!(s.period, o.period);
                assert!(back < 1e-9, "{name}: {back:e} from the orbit");
                assert!((s.jacobi - o.jacobi).abs() < 1e-11, "{name}");
            }
        }
    }

    #[test]
    fn divergence_names_the_segments_free_variables_and_last_residual() {
        // Started at rest far from any periodic orbit near the guessed period.
        let g = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.0, 0.0);
        let c = Correction::default_for(Method::MultipleShooting, &g);
        let err = correct_any(&model(), &g, 3.7247, &c)
            .unwrap_err()
            .to_string();
        for want in [
            "multiple_shooting (8 segments; free: x0, y0, z0, vx0, vy0, vz0, period)",
            "last residual max |x_i(t_i + T/8) - x_(i+1)| over the 8 segments =",
            "iteration",
            "last iterate x0 = ",
        ] {
            assert!(err.contains(want), "`{err}` lacks `{want}`");
        }
        let mut none = c.clone();
        none.segments = Some(0);
        let err = correct_any(&model(), &g, 3.7247, &none)
            .unwrap_err()
            .to_string();
        assert!(err.contains("reference.segments"), "{err}");
    }
}
