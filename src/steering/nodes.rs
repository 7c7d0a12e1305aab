//! Node times over the planning horizon (uniform unless the scenario configures a spacing).
//!
//! Two spacings:
//! - **uniform**: t_k = k H / (N - 1), the paper's grid;
//! - **Sundman**: uniform in the Sundman variable s with ds/dt = r_2(t)^-alpha, r_2
//!   the distance of the reference from the smaller primary (the Moon). The step is
//!   then dt ∝ r_2^alpha: for a Kepler orbit alpha = 1 gives steps uniform in the
//!   eccentric anomaly, alpha = 3/2 in the intermediate anomaly and alpha = 2 in the
//!   true anomaly. Near the perilune of a near-rectilinear halo orbit, where the
//!   Hessians of the gravity field (which scale as r_2^-4) grow by orders of
//!   magnitude, the nodes gather; at apolune they spread out.
//!
//! How the Sundman grid is computed: one DOP853 integration of (x, s) in t gives the
//! total S = s(H); a second one of (x, t) in s, with d/ds = r_2^alpha d/dt, stops at
//! s_k = k S / (N - 1) exactly and reads t_k off. The last node is set to H; the two
//! integrations must agree on it to 1e-9 H (measured: 1e-14 TU on a 9:2 NRHO; a
//! larger gap is an error).

use serde::{Deserialize, Serialize};

use crate::dynamics::cr3bp::Cr3bp;
use crate::dynamics::integrate::{Integrator, Tolerances};
use crate::error::{Error, Result};
use crate::linalg::Vec6;
use nalgebra::SVector;

/// How the nodes are spread over the horizon.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum NodeSpacing {
    /// Equal steps in time.
    #[default]
    Uniform,
    /// Equal steps in the Sundman variable: dt ∝ r_2^exponent.
    Sundman {
        /// alpha >= 0 (0 is uniform).
        exponent: f64,
    },
}

impl NodeSpacing {
    /// The exponent must be finite, in [0, 3].
    pub fn validate(&self) -> std::result::Result<(), String> {
        match self {
            NodeSpacing::Uniform => Ok(()),
            NodeSpacing::Sundman { exponent } => {
                if exponent.is_finite() && (0.0..=3.0).contains(exponent) {
                    Ok(())
                } else {
                    Err(format!("exponent {exponent} must be in [0, 3]"))
                }
            }
        }
    }
}

/// n nodes uniform over [0, horizon], the last exactly `horizon` (n - 1 intervals).
/// Fewer than two nodes give fewer than two times (and the discretization rejects them).
pub fn uniform_times(horizon: f64, n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![0.0],
        _ => (0..n)
            .map(|k| {
                if k == n - 1 {
                    horizon
                } else {
                    horizon * k as f64 / (n - 1) as f64
                }
            })
            .collect(),
    }
}

/// Distance from the smaller primary.
fn r2(model: &Cr3bp, x: &Vec6) -> f64 {
    let m = model.moon();
    ((x[0] - m[0]).powi(2) + x[1] * x[1] + x[2] * x[2]).sqrt()
}

/// Largest relative disagreement of the two integrations on the horizon's end.
const END_GAP_TOL: f64 = 1e-9;

fn tolerances() -> Tolerances {
    Tolerances::uniform(1e-12)
}

/// The node times of `spacing` for the reference starting at `x0`, n nodes over
/// [0, horizon].
pub fn node_times(
    model: &Cr3bp,
    x0: &Vec6,
    horizon: f64,
    n: usize,
    spacing: &NodeSpacing,
) -> Result<Vec<f64>> {
    if !(horizon.is_finite() && horizon > 0.0) {
        return Err(Error::input(
            "horizon",
            format!("{horizon} must be finite and > 0"),
        ));
    }
    spacing
        .validate()
        .map_err(|reason| Error::input("steering.spacing", reason))?;
    let alpha = match spacing {
        NodeSpacing::Sundman { exponent } if *exponent > 0.0 && n > 2 => *exponent,
        _ => return Ok(uniform_times(horizon, n)),
    };
    // s(H) by integrating ds/dt = r^-alpha along the reference.
    type Y = SVector<f64, 7>;
    let pack = |x: &Vec6, last: f64| {
        let mut y = Y::zeros();
        y.fixed_rows_mut::<6>(0).copy_from(x);
        y[6] = last;
        y
    };
    let state = |y: &Y| Vec6::from(y.fixed_rows::<6>(0));
    let mut in_t = |_: f64, y: &Y| {
        let x = state(y);
        pack(&model.drift(&x), r2(model, &x).powf(-alpha))
    };
    let mut integ = Integrator::new(tolerances())?;
    let (mut t, mut y) = (0.0, pack(x0, 0.0));
    integ.advance(&mut in_t, &mut t, &mut y, horizon)?;
    let s_total = y[6];
    if !(s_total.is_finite() && s_total > 0.0) {
        return Err(Error::Convergence {
            what: "Sundman node spacing".into(),
            reason: format!("the Sundman length of the horizon is {s_total}"),
        });
    }
    // t(s) by integrating dt/ds = r^alpha, stopping at the uniform s_k.
    let mut in_s = |_: f64, y: &Y| {
        let x = state(y);
        let w = r2(model, &x).powf(alpha);
        pack(&(model.drift(&x) * w), w)
    };
    let mut integ = Integrator::new(tolerances())?;
    let (mut s, mut y) = (0.0, pack(x0, 0.0));
    let mut times = Vec::with_capacity(n);
    times.push(0.0);
    for k in 1..n {
        integ.advance(
            &mut in_s,
            &mut s,
            &mut y,
            s_total * k as f64 / (n - 1) as f64,
        )?;
        times.push(y[6]);
    }
    // The s-integration ends where the t-integration did, up to their tolerances.
    let end_gap = times[n - 1] - horizon;
    let close = end_gap.abs() <= END_GAP_TOL * horizon;
    if !close {
        return Err(Error::Convergence {
            what: "Sundman node spacing".into(),
            reason: format!(
                "the integration in s ends at t = {} instead of the horizon {horizon}",
                times[n - 1]
            ),
        });
    }
    times[n - 1] = horizon;
    for (k, w) in times.windows(2).enumerate() {
        if w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater) {
            return Err(Error::Convergence {
                what: "Sundman node spacing".into(),
                reason: format!("node {} at t = {} is not after t = {}", k + 1, w[1], w[0]),
            });
        }
    }
    Ok(times)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::correction::{correct, Correction};
    use crate::dynamics::orbit::states_at;
    use crate::units::MU_EARTH_MOON;

    #[test]
    fn uniform_grid_is_exact_at_both_ends() {
        assert_eq!(uniform_times(2.0, 3), vec![0.0, 1.0, 2.0]);
        assert_eq!(uniform_times(2.0, 1), vec![0.0]);
        let m = Cr3bp::new(MU_EARTH_MOON);
        let x0 = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0);
        let t = node_times(&m, &x0, 3.0, 7, &NodeSpacing::Sundman { exponent: 0.0 }).unwrap();
        assert_eq!(t, uniform_times(3.0, 7));
        let bad = NodeSpacing::Sundman { exponent: -1.0 };
        assert!(node_times(&m, &x0, 3.0, 7, &bad).is_err());
        assert!(node_times(&m, &x0, f64::NAN, 7, &NodeSpacing::Uniform).is_err());
    }

    #[test]
    fn sundman_steps_are_proportional_to_the_moon_distance_power() {
        // An NRHO: r_2 varies by a factor of 22 over a revolution, so the steps must too.
        let m = Cr3bp::new(MU_EARTH_MOON);
        let guess = Vec6::new(1.0221, 0.0, -0.1821, 0.0, -0.1033, 0.0);
        let c = Correction::default_for(Default::default(), &guess);
        let o = correct(&m, &guess, 1.5111, &c).unwrap();
        let n = 301;
        for alpha in [1.0, 1.5] {
            let sp = NodeSpacing::Sundman { exponent: alpha };
            let t = node_times(&m, &o.x0, o.period, n, &sp).unwrap();
            assert_eq!((t[0], t[n - 1], t.len()), (0.0, o.period, n));
            // The grid is uniform in s: at interval midpoints, dt_k r_2^-alpha is
            // constant to the midpoint rule's O(dt^2) error.
            let mids: Vec<f64> = t.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
            let xs = states_at(&m, &o.x0, 0.0, &mids).unwrap();
            let ds: Vec<f64> = t
                .windows(2)
                .zip(&xs)
                .map(|(w, x)| (w[1] - w[0]) * r2(&m, x).powf(-alpha))
                .collect();
            let mean = ds.iter().sum::<f64>() / ds.len() as f64;
            let worst = ds
                .iter()
                .map(|d| (d / mean - 1.0).abs())
                .fold(0.0, f64::max);
            assert!(worst < 2e-3, "alpha {alpha}: ds varies by {worst:e}");
            let dts: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
            let ratio = dts.iter().fold(0.0, |a: f64, &b| a.max(b))
                / dts.iter().fold(f64::INFINITY, |a: f64, &b| a.min(b));
            // r_2 ranges over 3250 .. 71000 km: a step ratio of about 22^alpha.
            let want = 21.9f64.powf(alpha);
            assert!(
                (ratio / want - 1.0).abs() < 0.1,
                "alpha {alpha}: step ratio {ratio} vs {want}"
            );
        }
    }
}
