//! The uncontrolled chaser spacecraft, defined by its conjunction with the reference
//! (the paper does not say where its chaser is; this is our definition): at t_c its
//! state is the reference state plus a miss vector (km in the scenario) and a relative
//! velocity (km/s) given in the local frame of the reference, then it follows the
//! CR3BP, uncontrolled and without noise, backward to t_0 and forward to T. The paper
//! scenario meets it at t_c = 0.85 T, 1500 km along n, +10 m/s along z.
//!
//! Local frame at t_c, columns [t, n, w]: the along-track axis t = v/|v|, the
//! horizontal normal n = ẑ × t / |ẑ × t| and w = t × n. For a planar reference
//! velocity (the DRO) this is the planar frame [v/|v|, ẑ × v / |ẑ × v|, ẑ] exactly;
//! for a velocity with a z component (halo orbits, NRHOs) it is the 3-D conjunction
//! frame that keeps t along the velocity, n horizontal and w the cross-track axis
//! closest to ẑ (our choice: the paper's orbit is planar). It is orthonormal, so |miss| is the
//! distance whatever the direction, and a miss in the (n, w) plane is perpendicular
//! to the velocity. When v is (within 1e-6 rad) along ẑ, x̂ takes ẑ's place.

use crate::dynamics::cr3bp::Cr3bp;
use crate::dynamics::orbit::{propagate_state, states_at};
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3, Vec6};

/// The conjunction, in normalized units and local-frame coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conjunction {
    /// Conjunction time, TU.
    pub t_c: f64,
    /// Miss vector [t, n, w], LU.
    pub miss: Vec3,
    /// Relative velocity [t, n, w], VU.
    pub rel_velocity: Vec3,
}

/// The local frame [t, n, w] (columns) of a reference velocity.
pub fn local_frame(v: &Vec3) -> Result<Mat3> {
    let speed = v.norm();
    if !(speed.is_finite() && speed > 0.0) {
        return Err(Error::input(
            "reference velocity at the conjunction",
            format!(
                "{:?}: the along-track axis v/|v| is undefined",
                v.as_slice()
            ),
        ));
    }
    let z = Vec3::z();
    if v[2] == 0.0 {
        // The planar frame [n x z, n, z] with n = z x v/|z x v| (t = n x z is v/|v|).
        let n = z.cross(v).normalize();
        return Ok(Mat3::from_columns(&[n.cross(&z), n, z]));
    }
    let t = v / speed;
    let up = if z.cross(&t).norm() < 1e-6 {
        Vec3::x()
    } else {
        z
    };
    let n = up.cross(&t).normalize();
    let w = t.cross(&n);
    Ok(Mat3::from_columns(&[t, n, w]))
}

/// The chaser state at t_c from the reference state there.
pub fn chaser_at_conjunction(reference: &Vec6, c: &Conjunction) -> Result<Vec6> {
    let v = Vec3::new(reference[3], reference[4], reference[5]);
    let r = local_frame(&v)?;
    let dr = r * c.miss;
    let dv = r * c.rel_velocity;
    Ok(reference + Vec6::new(dr[0], dr[1], dr[2], dv[0], dv[1], dv[2]))
}

/// Chaser states at the given (ascending) times, for the reference that starts at
/// x_ref0 at t = 0: the reference is propagated to t_c, the chaser built there and
/// propagated backward to the times before t_c and forward to those after.
pub fn chaser_states(
    model: &Cr3bp,
    x_ref0: &Vec6,
    c: &Conjunction,
    times: &[f64],
) -> Result<Vec<Vec6>> {
    if !c.t_c.is_finite()
        || c.miss
            .iter()
            .chain(c.rel_velocity.iter())
            .any(|v| !v.is_finite())
    {
        return Err(Error::input(
            "chaser conjunction",
            format!("non-finite value in {c:?}"),
        ));
    }
    for (i, w) in times.windows(2).enumerate() {
        if w[0].is_nan() || w[1].is_nan() || w[1] < w[0] {
            return Err(Error::input(
                format!("chaser times[{}]", i + 1),
                format!("{} must not be below {}", w[1], w[0]),
            ));
        }
    }
    let x_ref_c = propagate_state(model, x_ref0, 0.0, c.t_c)?;
    let xc = chaser_at_conjunction(&x_ref_c, c)?;
    let split = times.partition_point(|&t| t < c.t_c);
    let before: Vec<f64> = times[..split].iter().rev().copied().collect();
    let mut back = states_at(model, &xc, c.t_c, &before)?;
    back.reverse();
    let fwd = states_at(model, &xc, c.t_c, &times[split..])?;
    back.extend(fwd);
    Ok(back)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::orbit::correct_symmetric;
    use crate::steering::nodes::uniform_times;
    use crate::units::{Units, MU_EARTH_MOON};

    #[test]
    fn frame_is_orthonormal_and_right_handed() {
        let vs = [
            Vec3::new(0.3, -0.5, 0.0),
            Vec3::new(-1.0, 0.2, 0.4),
            Vec3::new(0.0, 0.0, -2.0),
        ];
        for v in vs {
            let r = local_frame(&v).unwrap();
            assert!((r.transpose() * r - Mat3::identity()).norm() < 1e-15);
            assert!((r.determinant() - 1.0).abs() < 1e-15);
            // t along v, n and w perpendicular to it; n horizontal unless v is vertical.
            assert!((r.column(0) - v.normalize()).norm() < 1e-15);
            assert!(r.column(1).dot(&v).abs() < 1e-15 && r.column(2).dot(&v).abs() < 1e-15);
            if v[0] != 0.0 || v[1] != 0.0 {
                assert!(r[(2, 1)].abs() < 1e-15);
                // w is the cross-track axis closest to z: its z component is positive.
                assert!(r[(2, 2)] > 0.0);
            }
        }
        // The 3-D frame tends to the planar one [v/|v|, z x v/|z x v|, z] as v_z
        // tends to 0 (no jump between planar and spatial references).
        let planar = local_frame(&Vec3::new(0.3, -0.5, 0.0)).unwrap();
        let near = local_frame(&Vec3::new(0.3, -0.5, 1e-9)).unwrap();
        assert!((planar - near).norm() < 1e-8, "{planar} vs {near}");
        assert_eq!(Vec3::from(planar.column(2)), Vec3::z());
        assert!(local_frame(&Vec3::zeros()).is_err());
    }

    #[test]
    fn paper_chaser_misses_by_1500_km_at_t_c_and_that_is_its_closest_approach() {
        let m = Cr3bp::new(MU_EARTH_MOON);
        let u = Units::earth_moon();
        let o = correct_symmetric(&m, &Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0), 3.7247)
            .unwrap();
        let t_c = 0.85 * o.period;
        let c = Conjunction {
            t_c,
            miss: Vec3::new(0.0, 1500.0, 0.0) / u.lu_km,
            rel_velocity: Vec3::new(0.0, 0.0, 0.01) / u.vu_km_s,
        };
        // A fine grid (1500 points, ~3.7 min of TU / 1500 ≈ 15 min apart) with t_c on it.
        let mut times = uniform_times(o.period, 1500);
        times.push(t_c);
        times.sort_by(f64::total_cmp);
        let chaser = chaser_states(&m, &o.x0, &c, &times).unwrap();
        let reference = states_at(&m, &o.x0, 0.0, &times).unwrap();
        let dist: Vec<f64> = chaser
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).fixed_rows::<3>(0).norm() * u.lu_km)
            .collect();
        let kc = times.iter().position(|&t| t == t_c).unwrap();
        assert!(
            (dist[kc] - 1500.0).abs() < 1e-6,
            "miss at t_c = {} km",
            dist[kc]
        );
        let (kmin, dmin) =
            dist.iter().enumerate().fold(
                (0, f64::INFINITY),
                |a, (k, &d)| if d < a.1 { (k, d) } else { a },
            );
        println!(
            "closest approach {dmin:.3} km at t = {:.5} (t_c = {t_c:.5}); at t = 0: {:.0} km",
            times[kmin], dist[0]
        );
        // Relative velocity ⟂ miss at t_c: t_c is a stationary point of the distance,
        // and the closest approach over the whole revolution.
        assert!(
            (times[kmin] - t_c).abs() <= 2.0 * o.period / 1499.0,
            "t_min = {}",
            times[kmin]
        );
        assert!(dmin > 1500.0 - 1.0);
    }

    #[test]
    fn backward_then_forward_returns_the_conjunction_state() {
        let m = Cr3bp::new(MU_EARTH_MOON);
        let x0 = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0);
        let c = Conjunction {
            t_c: 1.0,
            miss: Vec3::new(1e-3, 2e-3, 0.0),
            rel_velocity: Vec3::new(0.0, 0.0, 1e-2),
        };
        let xs = chaser_states(&m, &x0, &c, &[0.0, 1.0]).unwrap();
        // Chaser at 0 propagated forward to t_c equals the state built there.
        let xc = propagate_state(&m, &xs[0], 0.0, 1.0).unwrap();
        assert!((xc - xs[1]).norm() < 1e-11);
        let xr = propagate_state(&m, &x0, 0.0, 1.0).unwrap();
        assert!(((xs[1] - xr).fixed_rows::<3>(0).norm() - c.miss.norm()).abs() < 1e-15);
        assert!(chaser_states(&m, &x0, &c, &[1.0, 0.0]).is_err());
    }
}
