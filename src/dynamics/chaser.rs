//! The uncontrolled chaser spacecraft, defined by its conjunction with the reference
//! (the paper does not say where its chaser is; this is our definition): at t_c its
//! state is the reference state plus a miss vector (km in the scenario) and a relative
//! velocity (km/s) given in the local frame of the reference, then it follows the
//! CR3BP, uncontrolled and without noise, backward to t_0 and forward to T. The paper
//! scenario meets it at t_c = 0.85 T, 1500 km along n, +10 m/s along z.
//!
//! Local frame at t_c, columns [t, n, z]: n = ẑ × v / |ẑ × v| (in-plane normal) and
//! z = ẑ; for the along-track axis we take t = n × ẑ, the unit in-plane projection of
//! v. For a planar reference (ours) this is exactly v/|v|; for a velocity with a z
//! component it keeps the frame orthonormal, so |miss| is the distance whatever the
//! direction.

use crate::dynamics::cr3bp::Cr3bp;
use crate::dynamics::orbit::{propagate_state, states_at};
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3, Vec6};

/// The conjunction, in normalized units and local-frame coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conjunction {
    /// Conjunction time, TU.
    pub t_c: f64,
    /// Miss vector [t, n, z], LU.
    pub miss: Vec3,
    /// Relative velocity [t, n, z], VU.
    pub rel_velocity: Vec3,
}

/// The local frame [t, n, z] (columns) of a reference velocity.
pub fn local_frame(v: &Vec3) -> Result<Mat3> {
    let z = Vec3::z();
    let zxv = z.cross(v);
    let s = zxv.norm();
    if !(s.is_finite() && s > 1e-12 * v.norm().max(1e-300)) {
        return Err(Error::input(
            "reference velocity at the conjunction",
            format!(
                "{:?} has no in-plane component: the local frame n = z x v / |z x v| is undefined",
                v.as_slice()
            ),
        ));
    }
    let n = zxv / s;
    let t = n.cross(&z);
    Ok(Mat3::from_columns(&[t, n, z]))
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
    use crate::steering::foh::uniform_times;
    use crate::units::{Units, MU_EARTH_MOON};

    #[test]
    fn frame_is_orthonormal_and_right_handed() {
        for v in [Vec3::new(0.3, -0.5, 0.0), Vec3::new(-1.0, 0.2, 0.4)] {
            let r = local_frame(&v).unwrap();
            assert!((r.transpose() * r - Mat3::identity()).norm() < 1e-15);
            assert!((r.determinant() - 1.0).abs() < 1e-15);
            // n ⟂ v, t has the in-plane direction of v.
            assert!(r.column(1).dot(&v).abs() < 1e-15);
            let vp = Vec3::new(v[0], v[1], 0.0).normalize();
            assert!((r.column(0) - vp).norm() < 1e-15);
        }
        assert!(local_frame(&Vec3::new(0.0, 0.0, 1.0)).is_err());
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
