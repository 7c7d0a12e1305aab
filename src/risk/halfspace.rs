//! Nominal risk of a half-space constraint a^T r <= b under a Gaussian position
//! N(mu_r, P_rr) (the paper's (13)-(14)): eps_hat = Q((b - a^T mu) / sqrt(a^T P a)),
//! Q(z) = Phi(-z) the standard normal upper tail, with the tail from `erfc` (never
//! 1 - Phi) and its logarithm kept for the robust bound. a is a unit vector, b and the
//! positions in LU, P_rr in LU².

use super::keepout::HalfSpace;
use super::normal;
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3};

/// A violation probability and its logarithm (finite even where the probability
/// underflows).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Risk {
    pub p: f64,
    pub ln_p: f64,
}

/// P[a^T r > b] for r ~ N(mean, cov).
pub fn halfspace_risk(hs: &HalfSpace, mean: &Vec3, cov: &Mat3) -> Result<Risk> {
    let var = hs.a.dot(&(cov * hs.a));
    if !(var.is_finite() && var > 0.0) {
        return Err(Error::input(
            "half-space risk",
            format!("variance a^T P a = {var} along the constraint normal must be finite and > 0"),
        ));
    }
    let z = (hs.b - hs.a.dot(mean)) / var.sqrt();
    if !z.is_finite() {
        return Err(Error::input(
            "half-space risk",
            format!("margin {z} is not finite"),
        ));
    }
    Ok(Risk {
        p: normal::upper_tail(z),
        ln_p: normal::ln_upper_tail(z),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::risk::keepout::KeepOut;

    #[test]
    fn tangent_halfspace_risk_is_the_paper_formula() {
        // eps = Phi(-(d - r_min)/sqrt(n^T P n)) with n the unit vector from the chaser.
        let ko = KeepOut {
            center: Vec3::new(1.0, 2.0, 0.5),
            radius: 0.3,
        };
        let mean = Vec3::new(2.0, 2.5, 0.0);
        let cov = Mat3::new(0.2, 0.05, 0.0, 0.05, 0.3, 0.01, 0.0, 0.01, 0.1);
        let hs = ko.tangent_halfspace(&mean).unwrap();
        let d = (mean - ko.center).norm();
        let n = (mean - ko.center) / d;
        let want = normal::cdf(-(d - ko.radius) / n.dot(&(cov * n)).sqrt());
        let got = halfspace_risk(&hs, &mean, &cov).unwrap();
        assert!((got.p - want).abs() < 1e-15 && (got.ln_p - want.ln()).abs() < 1e-13);
    }

    #[test]
    fn far_tail_keeps_its_log_and_degenerate_input_is_an_error() {
        let hs = HalfSpace {
            a: Vec3::new(1.0, 0.0, 0.0),
            b: 100.0,
        };
        let r = halfspace_risk(&hs, &Vec3::zeros(), &Mat3::identity()).unwrap();
        assert_eq!(r.p, 0.0);
        assert!((r.ln_p - normal::ln_upper_tail(100.0)).abs() < 1e-12 && r.ln_p < -5000.0);
        assert!(halfspace_risk(&hs, &Vec3::zeros(), &Mat3::zeros()).is_err());
    }
}
