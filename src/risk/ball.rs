//! The exact Gaussian keep-out probability P[||r - r_c|| <= r_min] for
//! r ~ N(mu_r, P_rr) (positions in LU, P_rr in LU²), by deterministic quadrature, in
//! log form. This is the keep-out risk the paper writes P[||r - r_c|| <= r_min] (with
//! the mean mu_r where the random r is meant) and then linearizes ([`super::keepout`]).
//!
//! With m = mu_r - r_c, g = P^-1 m and x = r - r_c,
//!
//! ```text
//! P = (2 pi)^{-3/2} det(P)^{-1/2} e^{-m^T P^-1 m / 2} ∫_{|x|<=rho} e^{g·x - x^T P^-1 x / 2} dx.
//! ```
//!
//! The integral is taken in spherical coordinates about the chaser with the pole along
//! g, so the dominant factor e^{kappa s cos(theta)} (kappa = |g|) does not depend on
//! the azimuth: Gauss–Legendre in the radius s and in u = cos(theta), the periodic
//! trapezoid rule in the azimuth (exponentially convergent for this smooth periodic
//! integrand). Node counts grow with the exponent's range over the ball, kappa rho
//! (how far the ball sits in the tail) and rho^2 / lambda_min(P) (how much the density
//! curves across it). Where the integrand is below e^-60 of its maximum the domain is
//! truncated (in u and s, with a bound that is rigorous: the exponent never exceeds
//! kappa s u), so a ball thousands of sigmas away costs no more than a near one and its
//! log-probability stays accurate although the probability underflows.
//!
//! Stated accuracy (checked in the tests against the isotropic closed form, a
//! doubled-resolution rule and a seeded Monte Carlo): relative error below 1e-9 while
//! rho / sqrt(lambda_min) <= 10. Beyond that (a ball much larger than the
//! distribution's smallest sigma) the node counts reach their cap (160) and the
//! accuracy degrades; the keep-out problems here have rho / sigma ≈ 0.2.

use std::f64::consts::PI;
use std::sync::OnceLock;

use super::halfspace::Risk;
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3};

/// Supported Gauss–Legendre orders (node counts are rounded up to one of these).
const LADDER: [usize; 12] = [8, 12, 16, 20, 24, 32, 40, 48, 64, 96, 128, 160];

/// Gauss–Legendre nodes and weights on [-1, 1], computed once per order.
fn gauss_legendre(n: usize) -> &'static (Vec<f64>, Vec<f64>) {
    static TABLES: [OnceLock<(Vec<f64>, Vec<f64>)>; 12] = [const { OnceLock::new() }; 12];
    let idx = LADDER
        .iter()
        .position(|&m| m == n)
        .expect("order on the ladder");
    TABLES[idx].get_or_init(|| {
        let mut x = vec![0.0; n];
        let mut w = vec![0.0; n];
        for i in 0..n.div_ceil(2) {
            // Newton on P_n from the Tricomi initial guess.
            let mut z = (PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
            let mut dp = 0.0;
            for _ in 0..100 {
                let (mut p0, mut p1) = (1.0, z);
                for k in 2..=n {
                    let p2 = ((2 * k - 1) as f64 * z * p1 - (k - 1) as f64 * p0) / k as f64;
                    p0 = p1;
                    p1 = p2;
                }
                dp = n as f64 * (z * p1 - p0) / (z * z - 1.0);
                let dz = p1 / dp;
                z -= dz;
                if dz.abs() < 1e-16 {
                    break;
                }
            }
            x[i] = -z;
            x[n - 1 - i] = z;
            let wi = 2.0 / ((1.0 - z * z) * dp * dp);
            w[i] = wi;
            w[n - 1 - i] = wi;
        }
        (x, w)
    })
}

fn ladder(n: f64) -> usize {
    LADDER
        .iter()
        .copied()
        .find(|&m| m as f64 >= n)
        .unwrap_or(LADDER[LADDER.len() - 1])
}

/// P[||r - center|| <= radius] for r ~ N(mean, cov), with its logarithm.
pub fn ball_probability(mean: &Vec3, cov: &Mat3, center: &Vec3, radius: f64) -> Result<Risk> {
    ball_probability_with(mean, cov, center, radius, 1.0)
}

/// The same with node counts scaled by `resolution` (>= 1; tests use 2 to check
/// convergence).
pub fn ball_probability_with(
    mean: &Vec3,
    cov: &Mat3,
    center: &Vec3,
    radius: f64,
    resolution: f64,
) -> Result<Risk> {
    if !(radius.is_finite() && radius > 0.0) {
        return Err(Error::input(
            "keep-out ball",
            format!("radius {radius} must be finite and > 0"),
        ));
    }
    if !(mean.iter().all(|v| v.is_finite()) && center.iter().all(|v| v.is_finite())) {
        return Err(Error::input(
            "keep-out ball",
            "mean or center is not finite",
        ));
    }
    let chol = nalgebra::Cholesky::new(*cov).ok_or_else(|| {
        Error::input(
            "keep-out ball",
            "position covariance is not positive definite",
        )
    })?;
    let pinv = chol.inverse();
    let ln_det_half: f64 = (0..3).map(|i| chol.l_dirty()[(i, i)].ln()).sum();
    let m = mean - center;
    let g = pinv * m;
    let e = m.dot(&g);
    let kappa = g.norm();
    let rho = radius;

    // Orthonormal frame (e1, e2, pole) with the pole along g.
    let pole = if kappa > 0.0 { g / kappa } else { Vec3::z() };
    let trial = if pole[0].abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let e1 = (trial - pole * pole.dot(&trial)).normalize();
    let e2 = pole.cross(&e1);
    let rot = Mat3::from_columns(&[e1, e2, pole]);
    let mq = rot.transpose() * pinv * rot;

    let lmax_inv = pinv.symmetric_eigenvalues().max();
    let qv = 0.5 * rho * rho * lmax_inv;
    // Truncation: where kappa s u < max - 60 the integrand is negligible. The maximum
    // is at least kappa rho - rho^2 q(pole)/2 >= kappa rho - qv.
    let t = 60.0 + qv;
    let kr = kappa * rho;
    let u_min = if kr > t {
        (1.0 - 2.0 * t / kr).max(-1.0)
    } else {
        -1.0
    };
    let s_min = if kr > t {
        (rho - 2.0 * t / kappa).max(0.0)
    } else {
        0.0
    };
    let lu = kr * (1.0 - u_min);
    let ls = kappa * (rho - s_min);
    // Gauss–Legendre on e^{c x} errs by ~ c^{2n} (n!)^4 / ((2n)!)^3: 8 nodes are
    // exact to 1e-16 for c <= 1, and each unit of c needs ~1/2 node more.
    let nu = ladder(resolution * (8.0 + 0.35 * lu + 1.5 * qv));
    let ns = ladder(resolution * (8.0 + 0.35 * ls + 1.5 * qv));
    let nphi = ((resolution * (12.0 + 2.0 * qv)).ceil() as usize).clamp(8, 512);

    // Shift: the exponent at (s = rho, u = 1), bounded above by the true maximum;
    // the true maximum exceeds it by at most qv.
    let e_ref = (kr - 0.5 * rho * rho * mq[(2, 2)]).max(0.0);

    let (xs, ws) = gauss_legendre(ns);
    let (xu, wu) = gauss_legendre(nu);
    let hs = 0.5 * (rho - s_min);
    let cs = 0.5 * (rho + s_min);
    let hu = 0.5 * (1.0 - u_min);
    let cu = 0.5 * (1.0 + u_min);
    let dphi = 2.0 * PI / nphi as f64;
    // Azimuthal pieces of q: q = sin^2 (a cos^2 + 2 b sc + c sin^2) + 2 sin cos (d cos + f sin) + cos^2 h.
    let (qa, qb, qc, qd, qf, qh) = (
        mq[(0, 0)],
        mq[(0, 1)],
        mq[(1, 1)],
        mq[(0, 2)],
        mq[(1, 2)],
        mq[(2, 2)],
    );

    let mut total = 0.0;
    for (iu, &xu_i) in xu.iter().enumerate() {
        let u = cu + hu * xu_i;
        let sin = (1.0 - u * u).max(0.0).sqrt();
        let mut acc_u = 0.0;
        for j in 0..nphi {
            let (sp, cp) = (j as f64 * dphi).sin_cos();
            let q = sin * sin * (qa * cp * cp + 2.0 * qb * sp * cp + qc * sp * sp)
                + 2.0 * sin * u * (qd * cp + qf * sp)
                + u * u * qh;
            let mut acc = 0.0;
            for (is, &xs_i) in xs.iter().enumerate() {
                let s = cs + hs * xs_i;
                acc += ws[is] * s * s * (kappa * s * u - 0.5 * s * s * q - e_ref).exp();
            }
            acc_u += acc;
        }
        total += wu[iu] * acc_u;
    }
    let integral_scaled = total * hs * hu * dphi;
    if !(integral_scaled.is_finite() && integral_scaled > 0.0) {
        return Err(Error::input(
            "keep-out ball",
            format!("quadrature produced {integral_scaled} (covariance too ill-conditioned for the ball)"),
        ));
    }
    let ln_p =
        (-1.5 * (2.0 * PI).ln() - ln_det_half - 0.5 * e + e_ref + integral_scaled.ln()).min(0.0);
    Ok(Risk {
        p: ln_p.exp(),
        ln_p,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::risk::normal::{pdf, upper_tail};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// Noncentral chi with 3 dof: P[|z + a e| <= x] = Q(a-x) - Q(a+x) - (phi(a-x) - phi(a+x))/a.
    fn iso_cdf(a: f64, x: f64) -> f64 {
        if a == 0.0 {
            1.0 - 2.0 * upper_tail(x) - 2.0 * x * pdf(x)
        } else {
            upper_tail(a - x) - upper_tail(a + x) - (pdf(a - x) - pdf(a + x)) / a
        }
    }

    /// ln of the same for large a, from the Mills ratio series R(y) = Q(y)/phi(y).
    fn iso_ln_cdf_far(a: f64, x: f64) -> f64 {
        let mills = |y: f64| {
            let y2 = y * y;
            let (mut t, mut s) = (1.0, 1.0);
            for k in 1..=20 {
                t *= -((2 * k - 1) as f64) / y2;
                s += t;
            }
            s / y
        };
        let y = a - x;
        let rest = mills(y) - 1.0 / a + (-2.0 * a * x).exp() * (1.0 / a - mills(a + x));
        -0.5 * y * y - 0.5 * (2.0 * PI).ln() + rest.ln()
    }

    #[test]
    fn gauss_legendre_integrates_polynomials_exactly() {
        for &n in &LADDER {
            let (x, w) = gauss_legendre(n);
            let deg = 2 * n - 2; // even, below the exactness limit 2n - 1
            let s: f64 = x.iter().zip(w).map(|(x, w)| w * x.powi(deg as i32)).sum();
            assert!((s - 2.0 / (deg as f64 + 1.0)).abs() < 1e-13, "n={n}");
        }
    }

    #[test]
    fn isotropic_matches_closed_form() {
        let sigma = 0.3;
        let cov = Mat3::identity() * sigma * sigma;
        let c = Vec3::new(0.1, -0.2, 0.05);
        for &a in &[0.0, 0.5, 2.0, 5.0, 10.0, 30.0] {
            for &x in &[0.1, 0.5, 1.0, 3.0, 10.0] {
                let dir = Vec3::new(1.0, 2.0, -0.5).normalize();
                let mean = c + dir * a * sigma;
                let got = ball_probability(&mean, &cov, &c, x * sigma).unwrap();
                let want = iso_cdf(a, x);
                assert!(
                    ((got.p - want) / want).abs() < 1e-9,
                    "a={a} x={x}: {:e} vs {want:e}",
                    got.p
                );
            }
        }
    }

    #[test]
    fn far_tail_log_probability_matches_closed_form() {
        let cov = Mat3::identity();
        for &a in &[50.0, 200.0, 1000.0, 1e4] {
            for &x in &[0.5, 1.0, 2.0] {
                let mean = Vec3::new(a, 0.0, 0.0);
                let got = ball_probability(&mean, &cov, &Vec3::zeros(), x).unwrap();
                let want = iso_ln_cdf_far(a, x);
                assert!(
                    (got.ln_p - want).abs() < 1e-8 * want.abs().max(1.0),
                    "a={a} x={x}: {} vs {want}",
                    got.ln_p
                );
            }
        }
    }

    fn aniso_cov() -> Mat3 {
        // Eigenvalues 1, 0.1, 0.01 in a rotated frame.
        let r = nalgebra::Rotation3::from_euler_angles(0.4, -0.7, 1.1).into_inner();
        r * Mat3::from_diagonal(&Vec3::new(1.0, 0.1, 0.01)) * r.transpose()
    }

    #[test]
    fn anisotropic_converges_under_doubled_resolution() {
        let cov = aniso_cov();
        let c = Vec3::zeros();
        for (mean, rho) in [
            (Vec3::new(0.3, 0.1, 0.0), 0.2),
            (Vec3::new(1.0, -1.0, 0.5), 0.1),
            (Vec3::new(5.0, 3.0, -2.0), 0.3),
            (Vec3::new(0.0, 0.0, 0.0), 0.5),
            (Vec3::new(40.0, 0.0, 10.0), 0.05),
            // rho / sqrt(lambda_min) = 10, the edge of the stated domain.
            (Vec3::new(0.3, 0.2, 0.1), 1.0),
            (Vec3::new(2.0, 0.0, 0.0), 1.0),
        ] {
            let a = ball_probability(&mean, &cov, &c, rho).unwrap();
            let b = ball_probability_with(&mean, &cov, &c, rho, 2.0).unwrap();
            assert!(
                (a.ln_p - b.ln_p).abs() < 1e-9,
                "mean={mean:?}: {} vs {}",
                a.ln_p,
                b.ln_p
            );
        }
    }

    #[test]
    fn anisotropic_matches_seeded_monte_carlo() {
        let cov = aniso_cov();
        let l = cov.cholesky().unwrap().l();
        let c = Vec3::new(0.2, 0.0, -0.1);
        let mean = Vec3::new(0.5, 0.3, 0.0);
        let rho = 0.35;
        let p = ball_probability(&mean, &cov, &c, rho).unwrap().p;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        let n = 2_000_000u64;
        let mut hits = 0u64;
        for _ in 0..n {
            let z = Vec3::from_fn(|_, _| StandardNormal.sample(&mut rng));
            if (mean + l * z - c).norm_squared() <= rho * rho {
                hits += 1;
            }
        }
        let f = hits as f64 / n as f64;
        let se = (p * (1.0 - p) / n as f64).sqrt();
        assert!(
            p > 0.01,
            "test should probe a non-trivial probability, got {p}"
        );
        assert!(
            (f - p).abs() < 4.0 * se,
            "MC {f} vs quadrature {p} (se {se:e})"
        );
    }

    #[test]
    fn bad_input_is_an_error() {
        let c = Vec3::zeros();
        assert!(ball_probability(&c, &Mat3::zeros(), &c, 1.0).is_err());
        assert!(ball_probability(&c, &Mat3::identity(), &c, 0.0).is_err());
        assert!(
            ball_probability(&Vec3::new(f64::NAN, 0.0, 0.0), &Mat3::identity(), &c, 1.0).is_err()
        );
    }
}
