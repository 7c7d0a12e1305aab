//! The keep-out constraint of one node as robust planning sees it (the paper's
//! (11), (13)-(14)):
//! the geometry (reference mean, chaser, radius), the exact risks the monitor
//! evaluates, and the convex surrogates the SDP can carry.
//!
//! **Tangent half-space** (the paper's linearization, violation n^T (r - r_c) < r_min):
//! eps = Q(m / sqrt(v)) with margin m = d - r_min, v = n^T P_rr n. The robust
//! requirement q*(eps, R) <= delta is eps <= eps_max(R, delta), i.e.
//!
//! ```text
//! v <= V(R) = (m / z(R))^2,   z(R) = Q^-1(eps_max(R, delta)),
//! ```
//!
//! linear in P for a given R. V is convex and decreasing in R (checked by the
//! tests), so its tangent at any R lies below it: with R linearized too, the row
//! v <= V(Rbar) + V'(Rbar) (R_lin - Rbar) is conservative in V.
//!
//! **Ball** (the exact keep-out event ||r - r_c|| <= r_min): the Gaussian position
//! density is at most its value at the ball's Mahalanobis-nearest point x*, so
//!
//! ```text
//! P[ball] <= vol(ball) (2 pi)^-3/2 det(P_rr)^-1/2 exp(-D^2/2),
//! D^2 = min_{|x - r_c| <= r_min} (x - mu)^T P_rr^-1 (x - mu),
//! ```
//!
//! rigorous for every P (not an approximation), and tight when the ball is small
//! against the position spread (the paper scenario: 100 km against hundreds of km,
//! within about one nat of the exact log-probability). In ln P_rr it is convex
//! (-ln det) plus concave (-D^2/2: D^2 is a minimum of functions jointly convex in
//! (x, P), hence convex); the concave part is replaced by its tangent at the current
//! iterate Pbar, an upper bound (the convex-concave procedure):
//!
//! ```text
//! -D^2(P)/2 <= -Dbar^2 + u^T P u / 2,    u = Pbar^-1 (x* - mu),
//! ```
//!
//! so ln vol - 3/2 ln 2 pi - ln det(P_rr)/2 + u^T P u / 2 - Dbar^2 <= ln eps_max(R) is
//! convex, implies the ball bound, and is exact at Pbar.

use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3};
use crate::risk::ball::ball_probability;
use crate::risk::halfspace::halfspace_risk;
use crate::risk::keepout::KeepOut;
use crate::risk::normal::{mills_ratio, upper_quantile_ln, LN_SQRT_2PI};
use crate::scenario::RobustConstraint;

/// One node's keep-out geometry.
#[derive(Debug, Clone, Copy)]
pub struct Encounter {
    pub k: usize,
    /// Reference mean position, LU.
    pub mean: Vec3,
    pub keepout: KeepOut,
}

/// The ball's Mahalanobis-nearest point: D^2 and u = P^-1 (x* - mu).
#[derive(Debug, Clone, Copy)]
pub struct Nearest {
    pub d2: f64,
    pub u: Vec3,
}

impl Encounter {
    /// Distance from the chaser to the mean, LU.
    pub fn distance(&self) -> f64 {
        (self.mean - self.keepout.center).norm()
    }

    /// The unit normal n from the chaser to the mean and the margin d - r_min.
    pub fn tangent(&self) -> (Vec3, f64) {
        let d = self.mean - self.keepout.center;
        let dn = d.norm();
        (d / dn, dn - self.keepout.radius)
    }

    /// Whether the reference mean is inside the keep-out ball (then the tangent
    /// half-space risk is at least 1/2 whatever the covariance).
    pub fn mean_inside(&self) -> bool {
        self.distance() <= self.keepout.radius
    }

    /// ln of the exact nominal risk the monitor evaluates for this constraint.
    pub fn ln_risk(&self, kind: RobustConstraint, prr: &Mat3) -> Result<f64> {
        let r = match kind {
            RobustConstraint::Halfspace => {
                let hs = self.keepout.tangent_halfspace(&self.mean).ok_or_else(|| {
                    Error::input(format!("node {}", self.k), "mean at the chaser")
                })?;
                halfspace_risk(&hs, &self.mean, prr)?
            }
            RobustConstraint::Ball => {
                ball_probability(&self.mean, prr, &self.keepout.center, self.keepout.radius)?
            }
        };
        Ok(r.ln_p)
    }

    /// The Mahalanobis-nearest point of the ball (the mean outside it): with
    /// y = x* - r_c, stationarity gives y = (I + nu P)^-1 (mu - r_c), |y| = r_min, nu > 0,
    /// a monotone scalar equation solved by bisection in the eigenbasis of P.
    pub fn nearest(&self, prr: &Mat3) -> Nearest {
        let e = prr.symmetric_eigen();
        let (q, lam) = (e.eigenvectors, e.eigenvalues);
        let m = q.transpose() * (self.mean - self.keepout.center);
        let rho = self.keepout.radius;
        let y = |nu: f64| Vec3::from_fn(|i, _| m[i] / (1.0 + nu * lam[i]));
        let mut hi = (m.norm() / rho - 1.0) / lam.min();
        let mut lo = 0.0;
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mid <= lo || mid >= hi {
                break;
            }
            if y(mid).norm() > rho {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let w = y(hi) - m; // x* - mu in the eigenbasis
        let u = Vec3::from_fn(|i, _| w[i] / lam[i]);
        Nearest {
            d2: w.dot(&u),
            u: q * u,
        }
    }

    /// ln vol(ball) - 3/2 ln(2 pi): the constant of the density bound.
    fn ln_volume_factor(&self) -> f64 {
        (4.0 / 3.0 * std::f64::consts::PI * self.keepout.radius.powi(3)).ln() - 3.0 * LN_SQRT_2PI
    }

    /// The density bound on ln P\[ball\] (module docs).
    pub fn ln_density_bound(&self, prr: &Mat3) -> f64 {
        let near = self.nearest(prr);
        self.ln_volume_factor() - 0.5 * crate::steering::sdp::ln_det3(prr) - 0.5 * near.d2
    }

    /// The convex majorant of the density bound about `pbar`, as
    /// (u, constant): ln P\[ball\] <= constant - ln det(P_rr)/2 + u^T P_rr u / 2.
    pub fn density_majorant(&self, pbar: &Mat3) -> (Vec3, f64) {
        let near = self.nearest(pbar);
        (near.u, self.ln_volume_factor() - near.d2)
    }
}

/// V(R) = (m / z)^2 with z = Q^-1(e^l), and dV/dl, for l = ln eps_max.
pub fn variance_cap(margin: f64, ln_eps_max: f64) -> (f64, f64) {
    let z = upper_quantile_ln(ln_eps_max);
    // ln Q(z) = l  =>  dz/dl = -Q(z)/phi(z).
    let dz_dl = -mills_ratio(z);
    let v = (margin / z).powi(2);
    (v, -2.0 * v / z * dz_dl)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::risk::adjusted::{ln_eps_max, ln_eps_max_slope};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn random_spd(rng: &mut Xoshiro256PlusPlus, scale: f64) -> Mat3 {
        let l = Mat3::from_fn(|_, _| StandardNormal.sample(rng));
        (l * l.transpose() + Mat3::identity() * 0.2) * (scale * scale)
    }

    fn encounter(d: f64, rho: f64) -> Encounter {
        Encounter {
            k: 3,
            mean: Vec3::new(0.3, -0.2, 0.1) + Vec3::new(0.6, 0.64, 0.48) * d,
            keepout: KeepOut {
                center: Vec3::new(0.3, -0.2, 0.1),
                radius: rho,
            },
        }
    }

    #[test]
    fn nearest_point_is_on_the_sphere_and_minimizes_the_distance() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let enc = encounter(4.0, 0.5);
        for _ in 0..20 {
            let p = random_spd(&mut rng, 1.0);
            let near = enc.nearest(&p);
            // x* = mu + P u lies on the sphere and no sampled sphere point is nearer.
            let x = enc.mean + p * near.u;
            assert!(((x - enc.keepout.center).norm() - 0.5).abs() < 1e-12);
            let pi = p.try_inverse().unwrap();
            for _ in 0..2000 {
                let dir = Vec3::from_fn(|_, _| StandardNormal.sample(&mut rng)).normalize();
                let y = enc.keepout.center + dir * 0.5 - enc.mean;
                assert!(y.dot(&(pi * y)) >= near.d2 * (1.0 - 1e-12));
            }
        }
    }

    #[test]
    fn density_bound_is_above_the_exact_ball_and_its_majorant_above_it() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(4);
        for (d, rho, scale) in [(4.0, 0.2, 1.0), (3.0, 0.5, 0.6), (10.0, 0.3, 1.5)] {
            let enc = encounter(d, rho);
            for _ in 0..10 {
                let p = random_spd(&mut rng, scale);
                let exact = enc.ln_risk(RobustConstraint::Ball, &p).unwrap();
                let bound = enc.ln_density_bound(&p);
                assert!(bound >= exact, "bound {bound} below exact {exact}");
                // The majorant about pbar is above the bound everywhere, equal at pbar.
                let pbar = random_spd(&mut rng, scale);
                let (u, c) = enc.density_majorant(&pbar);
                let maj =
                    |q: &Mat3| c - 0.5 * crate::steering::sdp::ln_det3(q) + 0.5 * u.dot(&(q * u));
                assert!((maj(&pbar) - enc.ln_density_bound(&pbar)).abs() < 1e-9);
                assert!(
                    maj(&p) >= bound - 1e-9,
                    "majorant {} below {bound}",
                    maj(&p)
                );
            }
        }
        // A small ball far out: the bound is within a nat of the exact probability.
        let enc = encounter(6.0, 0.1);
        let p = Mat3::identity();
        let gap = enc.ln_density_bound(&p) - enc.ln_risk(RobustConstraint::Ball, &p).unwrap();
        assert!(gap > 0.0 && gap < 1.0, "gap {gap}");
    }

    #[test]
    fn variance_cap_is_convex_decreasing_and_its_slope_is_right() {
        // V(R) convex and decreasing (what makes its tangent conservative) over the
        // radii and tolerances robust planning meets.
        let margin = 2.0;
        for delta in [0.4, 0.01, 1e-4, 1e-8] {
            let rs: Vec<f64> = (0..=80)
                .map(|i| 10f64.powf(-6.0 + 9.0 * i as f64 / 80.0))
                .collect();
            let vs: Vec<f64> = rs
                .iter()
                .map(|&r| variance_cap(margin, ln_eps_max(r, delta).unwrap()).0)
                .collect();
            for i in 1..rs.len() - 1 {
                assert!(
                    vs[i] < vs[i - 1],
                    "delta {delta}: V not decreasing at R {}",
                    rs[i]
                );
                // Convex: above the chord of its neighbours.
                let (r0, r1, r2) = (rs[i - 1], rs[i], rs[i + 1]);
                let chord = vs[i - 1] + (vs[i + 1] - vs[i - 1]) * (r1 - r0) / (r2 - r0);
                assert!(
                    vs[i] <= chord * (1.0 + 1e-12),
                    "delta {delta}: V not convex at R {r1}"
                );
            }
            for &r in &[1e-4, 0.1, 3.0] {
                let l = ln_eps_max(r, delta).unwrap();
                let (_, dv_dl) = variance_cap(margin, l);
                let got = dv_dl * ln_eps_max_slope(l, delta);
                let h = 1e-6 * r;
                let v = |r: f64| variance_cap(margin, ln_eps_max(r, delta).unwrap()).0;
                let fd = (v(r + h) - v(r - h)) / (2.0 * h);
                assert!(
                    ((got - fd) / fd).abs() < 1e-5,
                    "delta {delta} R {r}: {got} vs {fd}"
                );
            }
        }
    }

    #[test]
    fn the_capped_variance_has_the_adjusted_level() {
        // At v = V(R) the tangent half-space risk is eps_max(R): q*(eps, R) = delta.
        let enc = encounter(5.0, 0.5);
        let (n, margin) = enc.tangent();
        let (delta, r) = (0.01, 0.7);
        let l = ln_eps_max(r, delta).unwrap();
        let (v, _) = variance_cap(margin, l);
        let p = Mat3::identity() * 0.3 + n * n.transpose() * (v - 0.3);
        assert!((n.dot(&(p * n)) - v).abs() < 1e-15);
        let lr = enc.ln_risk(RobustConstraint::Halfspace, &p).unwrap();
        assert!(((lr - l) / l).abs() < 1e-12, "{lr} vs {l}");
        let q = crate::risk::robust::robust_bound_ln(lr, r).unwrap().bound;
        assert!(((q - delta) / delta).abs() < 1e-8, "{q}");
    }
}
