//! The exact Gaussian keep-out probability P[||r - r_c|| <= r_min] for
//! r ~ N(mu_r, P_rr) (positions in LU, P_rr in LU²), by deterministic quadrature, in
//! log form, for any radius (two rules, each where it is accurate and cheap). This
//! is the keep-out risk the paper writes P[||r - r_c|| <= r_min] (with the mean mu_r
//! where the random r is meant) and then linearizes ([`super::keepout`]).
//!
//! With m = mu_r - r_c, g = P^-1 m and x = r - r_c,
//!
//! ```text
//! P = (2 pi)^{-3/2} det(P)^{-1/2} e^{-m^T P^-1 m / 2} ∫_{|x|<=rho} e^{g·x - x^T P^-1 x / 2} dx.
//! ```
//!
//! **The spherical rule** (a ball small against the distribution, rho^2 / lambda_min(P)
//! <= 25): the integral in spherical coordinates about the chaser with the pole along
//! g, so the dominant factor e^{kappa s cos(theta)} (kappa = |g|) does not depend on
//! the azimuth: Gauss–Legendre in the radius s and in u = cos(theta), the periodic
//! trapezoid rule in the azimuth (exponentially convergent for this smooth periodic
//! integrand). Node counts grow with the exponent's range over the ball, kappa rho
//! (how far the ball sits in the tail) and rho^2 / lambda_min(P) (how much the density
//! curves across it). Where the integrand is below e^-60 of its maximum the domain is
//! truncated (in u and s, with a bound that is rigorous: the exponent never exceeds
//! kappa s u), so a ball thousands of sigmas away costs no more than a near one and its
//! log-probability stays accurate although the probability underflows. At the
//! largest rho / sigma_min it is used for it takes 48 x 62 x 48 exponentials.
//!
//! **The ray rule** (any larger ball, `rays`): along each ray from the chaser the
//! Gaussian is one-dimensional and its integral over the segment [0, rho] is closed
//! form (erfc, in logs); the directions are integrated by adaptive Gauss–Kronrod
//! around the integrand's peak, to a relative tolerance, within a bounded number of
//! evaluations. Its cost does not grow with the radius (a keep-out radius of one
//! Earth–Moon distance takes a few thousand evaluations).
//!
//! Stated accuracy: relative error below 1e-9 in P (in ln P where P underflows) for
//! radii and distances up to 1e4 sigmas, checked in the tests against the isotropic
//! closed form from 1e-3 to 1e4 sigmas of radius, each rule against the other where
//! both apply, a doubled-resolution rule and seeded Monte Carlo. Beyond that the
//! geometry itself is known only to about 1e-15 (rho + |m|) / sigma in double
//! precision, and so is P. A case the ray rule cannot bring to its tolerance within
//! its budget is an error naming it, never a silent approximation: in the tests every
//! ball within 1e3 of the smallest sigma (radius and distance, condition numbers up
//! to 1e6) is evaluated; beyond, a needle-thin distribution far from the chaser may be
//! refused (`klguard plan` then refuses `chaser.keep_out_km` by name).

use std::f64::consts::PI;
use std::sync::OnceLock;

mod kronrod;
mod rays;

use super::halfspace::Risk;
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3};

/// Supported Gauss–Legendre orders (node counts are rounded up to one of these).
const LADDER: [usize; 12] = [8, 12, 16, 20, 24, 32, 40, 48, 64, 96, 128, 160];

/// Gauss–Legendre nodes and weights on [-1, 1], computed once per order.
pub(crate) fn gauss_legendre(n: usize) -> &'static (Vec<f64>, Vec<f64>) {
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
    ball_probability_until(mean, cov, center, radius, &|| false)
}

/// [`ball_probability`], given up ([`Error::Stopped`]) as soon as `stop` says so: the
/// ray rule asks it after each of its outer rules (at most one rule's inner integrals,
/// milliseconds, past the request), so a caller that must stop in bounded time can
/// wait for the answer. The result, when there is one, has the same bits.
pub fn ball_probability_until(
    mean: &Vec3,
    cov: &Mat3,
    center: &Vec3,
    radius: f64,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<Risk> {
    resolved(mean, cov, center, radius, 1.0, stop)
}

/// The same with the resolution scaled by `resolution` (>= 1; tests use 2 to check
/// convergence): node counts of the spherical rule, a tighter tolerance of the ray
/// rule.
pub fn ball_probability_with(
    mean: &Vec3,
    cov: &Mat3,
    center: &Vec3,
    radius: f64,
    resolution: f64,
) -> Result<Risk> {
    resolved(mean, cov, center, radius, resolution, &|| false)
}

/// The rule that fits the ball at `resolution`, given up when `stop` says so.
fn resolved(
    mean: &Vec3,
    cov: &Mat3,
    center: &Vec3,
    radius: f64,
    resolution: f64,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<Risk> {
    let g = Geometry::new(mean, cov, center, radius)?;
    if g.spherical_fits() {
        spherical(&g, resolution)
    } else {
        rays::probability_until(&g, (RAYS_TOL / resolution).max(1e-13), stop)
    }
}

/// Largest rho^2 lambda_max(P^-1) / 2 the spherical rule is used for (rho /
/// sigma_min <= 5: well inside its stated accuracy, at a few thousand exponentials).
const QV_SPHERICAL: f64 = 12.5;

/// Relative tolerance of the ray rule's adaptive quadrature.
const RAYS_TOL: f64 = 1e-11;

/// What both rules need: the ball in the frame of the chaser, m = mu_r - r_c,
/// g = P^-1 m.
pub(crate) struct Geometry {
    chol: nalgebra::Cholesky<f64, nalgebra::U3>,
    pinv: Mat3,
    ln_det_half: f64,
    m: Vec3,
    g: Vec3,
    e: f64,
    rho: f64,
    /// rho^2 lambda_max(P^-1) / 2: how much the density curves across the ball.
    qv: f64,
}

impl Geometry {
    fn new(mean: &Vec3, cov: &Mat3, center: &Vec3, radius: f64) -> Result<Self> {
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
        let qv = 0.5 * radius * radius * pinv.symmetric_eigenvalues().max();
        if ![ln_det_half, e, qv].iter().all(|v| v.is_finite()) || !g.iter().all(|v| v.is_finite()) {
            return Err(Error::input(
                "keep-out ball",
                "the covariance is too ill-conditioned (its inverse overflows)",
            ));
        }
        Ok(Geometry {
            chol,
            pinv,
            ln_det_half,
            m,
            g,
            e,
            rho: radius,
            qv,
        })
    }

    fn spherical_fits(&self) -> bool {
        self.qv <= QV_SPHERICAL
    }
}

/// The spherical rule about the chaser (module docs).
fn spherical(geo: &Geometry, resolution: f64) -> Result<Risk> {
    let (pinv, ln_det_half, g, e, rho) = (&geo.pinv, geo.ln_det_half, geo.g, geo.e, geo.rho);
    let kappa = g.norm();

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

    let qv = geo.qv;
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

    fn geo(mean: &Vec3, cov: &Mat3, c: &Vec3, rho: f64) -> Geometry {
        Geometry::new(mean, cov, c, rho).unwrap()
    }

    /// ln H(c, b) of the ray rule against brute force: composite Gauss–Legendre over
    /// the window where the integrand is within e^-80 of its maximum (the log-integrand
    /// is concave), in logs. Covers tails, bulks, short segments, far centres.
    #[test]
    fn ray_segment_integral_matches_brute_force() {
        let reference = |c: f64, b: f64| -> f64 {
            let l = |x: f64| 2.0 * x.ln() - 0.5 * (x - c) * (x - c);
            let xp = (0.5 * (c + (c * c + 8.0).sqrt())).clamp(0.0, b);
            let top = l(xp.max(1e-300));
            let edge = |mut inside: f64, mut outside: f64| {
                for _ in 0..200 {
                    let mid = 0.5 * (inside + outside);
                    if l(mid) > top - 80.0 {
                        inside = mid
                    } else {
                        outside = mid
                    }
                }
                inside
            };
            let lo = if l(0.0) > top - 80.0 {
                0.0
            } else {
                edge(xp, 0.0)
            };
            let hi = if l(b) > top - 80.0 { b } else { edge(xp, b) };
            let (x, w) = gauss_legendre(20);
            let panels = 400;
            let hw = (hi - lo) / panels as f64;
            let mut sum = 0.0;
            for p in 0..panels {
                let a = lo + p as f64 * hw;
                for (xi, wi) in x.iter().zip(w) {
                    let s = a + 0.5 * hw * (1.0 + xi);
                    sum += wi * 0.5 * hw * (l(s) - top).exp();
                }
            }
            top + sum.ln()
        };
        for c in [-1e3, -30.0, -3.0, -0.1, 0.0, 0.5, 3.0, 30.0, 1e3] {
            for b in [1e-6, 1e-2, 0.5, 3.0, 30.0, 1e3, 1e5] {
                let (got, want) = (rays::ln_h(c, b), reference(c, b));
                assert!(
                    (got - want).abs() < 1e-11 * want.abs().max(1.0),
                    "c={c} b={b}: {got} vs {want}"
                );
            }
        }
    }

    /// The moments K_0..K_2 of the ray rule (Mills' ratio through erfc below d = 4,
    /// Laplace's continued fraction above) against brute-force quadrature of
    /// ∫_0^∞ w^n e^{-d w - w^2/2} dw, on both sides of the switch and far out.
    #[test]
    fn ray_moments_match_brute_force() {
        for d in [
            0.0, 0.5, 3.0, 3.99, 4.0, 4.5, 4.99, 5.0, 6.0, 6.99, 7.0, 8.99, 11.0, 15.99, 16.0,
            40.0, 1e3, 1e6, 9.9e7, 1e8, 1e12,
        ] {
            let got = rays::moments(d);
            // The integrand lives on w < 60 / max(d, 1): 2000 panels of 20 points.
            let hi = 60.0 / f64::max(d, 1.0);
            let (x, w) = gauss_legendre(20);
            let panels = 2000;
            let hw = hi / panels as f64;
            let mut want = [0.0; 3];
            for p in 0..panels {
                for (xi, wi) in x.iter().zip(w) {
                    let t = (p as f64 + 0.5 * (1.0 + xi)) * hw;
                    let f = wi * 0.5 * hw * (-d * t - 0.5 * t * t).exp();
                    want[0] += f;
                    want[1] += f * t;
                    want[2] += f * t * t;
                }
            }
            for n in 0..3 {
                // Below d = 4 the recurrence for K_1, K_2 loses up to three digits.
                let tol = if d < 4.0 { 1e-12 } else { 1e-13 };
                assert!(
                    ((got[n] - want[n]) / want[n]).abs() < tol,
                    "d={d} K_{n}: {:e} vs {:e}",
                    got[n],
                    want[n]
                );
            }
        }
    }

    /// The NRHO's perilune geometry (the plan's position covariance 15.6 km x 0.52 km
    /// x 31 m, a 5 km ball 40 km away, near the needle's axis): (mean, covariance,
    /// ball centre, radius), in Earth-Moon units.
    fn perilune_needle() -> (Vec3, Mat3, Vec3, f64) {
        let lu = 384_400.0;
        let r = nalgebra::Rotation3::from_euler_angles(0.4, 0.2, -0.3).into_inner();
        let sig = Vec3::new(15.632, 0.031, 0.521) / lu;
        let cov = r * Mat3::from_diagonal(&sig.component_mul(&sig)) * r.transpose();
        let mean = Vec3::new(0.9, 0.1, -0.02);
        let c = mean + r * Vec3::new(0.999, 0.03, 0.02).normalize() * (40.0 / lu);
        (mean, cov, c, 5.0 / lu)
    }

    /// A stop asked for is honoured at the next outer rule of the ray rule (an
    /// error naming it, after fewer looks than the whole integral takes), and a stop
    /// never asked for leaves the result's bits as they are.
    #[test]
    fn a_stopped_ray_rule_gives_up_at_its_next_outer_rule() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let (mean, cov, c, rho) = perilune_needle();
        assert!(!geo(&mean, &cov, &c, rho).spherical_fits());
        let looks = AtomicUsize::new(0);
        let never = || {
            looks.fetch_add(1, Ordering::Relaxed);
            false
        };
        let full = ball_probability_until(&mean, &cov, &c, rho, &never).unwrap();
        let plain = ball_probability(&mean, &cov, &c, rho).unwrap();
        assert_eq!(full.p.to_bits(), plain.p.to_bits());
        assert_eq!(full.ln_p.to_bits(), plain.ln_p.to_bits());
        let whole = looks.load(Ordering::Relaxed);
        assert!(whole > 4, "{whole} outer rules");
        // Asked for after the second rule.
        let asked = AtomicUsize::new(0);
        let soon = || asked.fetch_add(1, Ordering::Relaxed) >= 2;
        let e = ball_probability_until(&mean, &cov, &c, rho, &soon).unwrap_err();
        assert!(matches!(e, Error::Stopped { .. }), "{e}");
        assert!(e.to_string().contains("stopped before it finished"), "{e}");
        // Two looks that said go on, the one that said stop, the one naming why.
        assert_eq!(asked.load(Ordering::Relaxed), 4);
    }

    /// The NRHO's perilune geometry ([`perilune_needle`]): the ray rule against
    /// its own doubled resolution (its stated 1e-9) and against 1e6 seeded samples.
    #[test]
    fn a_needle_against_a_small_ball_matches_monte_carlo() {
        let (mean, cov, c, rho) = perilune_needle();
        assert!(!geo(&mean, &cov, &c, rho).spherical_fits());
        let p = ball_probability(&mean, &cov, &c, rho).unwrap();
        let tight = ball_probability_with(&mean, &cov, &c, rho, 4.0).unwrap();
        assert!(
            ((p.p - tight.p) / tight.p).abs() < 1e-9,
            "{:e} vs {:e}",
            p.p,
            tight.p
        );
        let l = cov.cholesky().unwrap().l();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(15);
        let n = 1_000_000u64;
        let hits = (0..n)
            .filter(|_| {
                let z = Vec3::from_fn(|_, _| StandardNormal.sample(&mut rng));
                (mean + l * z - c).norm_squared() <= rho * rho
            })
            .count() as f64;
        let f = hits / n as f64;
        let se = (p.p * (1.0 - p.p) / n as f64).sqrt();
        assert!(p.p > 1e-3 && p.p < 0.1, "{:e}", p.p);
        assert!((f - p.p).abs() < 4.0 * se, "MC {f:e} vs rays {:e}", p.p);
    }

    /// The isotropic closed form across the ray rule's whole range: radius from 6 to
    /// 1e4 sigmas, the mean at the chaser, inside, on the surface, outside, far away.
    #[test]
    fn large_balls_match_the_isotropic_closed_form() {
        let sigma = 0.02;
        let cov = Mat3::identity() * sigma * sigma;
        let c = Vec3::new(0.3, -0.1, 0.2);
        let dir = Vec3::new(-0.3, 1.0, 0.4).normalize();
        for x in [6.0, 20.0, 100.0, 1e3, 1e4] {
            for a in [
                0.0,
                0.5 * x,
                x - 3.0,
                x,
                x + 3.0,
                x + 20.0,
                2.0 * x,
                10.0 * x,
            ] {
                let g = geo(&(c + dir * a * sigma), &cov, &c, x * sigma);
                assert!(!g.spherical_fits(), "x={x}");
                let got = rays::probability(&g, RAYS_TOL).unwrap();
                if a - x > 12.0 {
                    let want = iso_ln_cdf_far(a, x);
                    assert!(
                        (got.ln_p - want).abs() < 1e-9 * want.abs(),
                        "x={x} a={a}: ln {} vs {want}",
                        got.ln_p
                    );
                } else {
                    let want = iso_cdf(a, x);
                    assert!(
                        ((got.p - want) / want).abs() < 1e-9,
                        "x={x} a={a}: {:e} vs {want:e}",
                        got.p
                    );
                }
            }
        }
    }

    /// Where both rules apply (rho / sigma_min up to 10, the spherical rule's stated
    /// domain) they agree, on anisotropic covariances near and far.
    #[test]
    fn the_two_rules_agree_where_both_apply() {
        let cov = aniso_cov();
        let c = Vec3::zeros();
        for (mean, rho) in [
            (Vec3::new(0.3, 0.2, 0.1), 1.0),
            (Vec3::new(2.0, 0.0, 0.0), 1.0),
            (Vec3::new(0.0, 0.0, 0.0), 0.6),
            (Vec3::new(-1.0, 1.5, 0.5), 0.8),
            (Vec3::new(6.0, -3.0, 1.0), 0.9),
        ] {
            let g = geo(&mean, &cov, &c, rho);
            let a = spherical(&g, 2.0).unwrap();
            let b = rays::probability(&g, RAYS_TOL).unwrap();
            assert!(
                (a.ln_p - b.ln_p).abs() < 1e-9 * a.ln_p.abs().max(1.0),
                "mean={mean:?} rho={rho}: spherical {} vs rays {}",
                a.ln_p,
                b.ln_p
            );
        }
    }

    /// A large ball over a thin, tilted distribution that straddles its surface,
    /// against 2e6 seeded samples; the ray rule's answer converges under a tighter
    /// tolerance.
    #[test]
    fn a_large_ball_matches_seeded_monte_carlo() {
        let r = nalgebra::Rotation3::from_euler_angles(0.9, 0.3, -0.6).into_inner();
        let cov = r * Mat3::from_diagonal(&Vec3::new(4e-2, 1e-2, 1e-6)) * r.transpose();
        let l = cov.cholesky().unwrap().l();
        let c = Vec3::new(0.1, 0.0, 0.0);
        let rho = 1.0;
        let mean = c + Vec3::new(0.6, 0.8, 0.0) * (rho + 0.05);
        let p = ball_probability(&mean, &cov, &c, rho).unwrap().p;
        let tight = ball_probability_with(&mean, &cov, &c, rho, 4.0).unwrap().p;
        assert!(((p - tight) / tight).abs() < 1e-9, "{p} vs {tight}");
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(12);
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
        assert!(p > 0.05 && p < 0.95, "a non-trivial probability: {p}");
        assert!((f - p).abs() < 4.0 * se, "MC {f} vs rays {p} (se {se:e})");
    }

    /// The cost stays within the budget for any radius: from 1e-3 to 1e6 of the
    /// largest sigma, covariances with condition number up to 1e6, the mean anywhere
    /// from the chaser to far outside. Within 1e3 of the smallest sigma every case is
    /// evaluated; beyond, a case is evaluated or refused by name, never approximated.
    /// (The keep-out radius of one Earth–Moon distance once took 160 x 512 x 160
    /// exponentials per call.)
    #[test]
    fn every_radius_is_evaluated_within_the_budget() {
        let r = nalgebra::Rotation3::from_euler_angles(0.2, -1.1, 0.7).into_inner();
        let mut worst = 0;
        for cond in [1.0f64, 1e2, 1e6] {
            let cov = r
                * Mat3::from_diagonal(&Vec3::new(1.0, 1.0 / cond.sqrt(), 1.0 / cond))
                * r.transpose();
            for rho in [1e-3, 0.1, 1.0, 3.0, 30.0, 1e3, 1e6] {
                for off in [0.0, 0.5, 1.0, 1.5, 5.0] {
                    let mean = Vec3::new(0.48, 0.6, 0.64) * (off * rho + 0.3);
                    let g = geo(&mean, &cov, &Vec3::zeros(), rho);
                    let got = if g.spherical_fits() {
                        spherical(&g, 1.0)
                    } else {
                        let (got, n) = rays::counted(&g, RAYS_TOL);
                        worst = worst.max(n);
                        got
                    };
                    // sigma_min = 1e-3 at cond = 1e6.
                    let reach = rho.max(mean.norm()) * cond.sqrt();
                    match got {
                        Ok(got) => assert!(got.ln_p <= 0.0 && got.ln_p.is_finite(), "{got:?}"),
                        // Refused by name, only outside the stated domain.
                        Err(e) => {
                            let e = e.to_string();
                            assert!(reach > 1e3, "cond={cond} rho={rho} off={off}: {e}");
                            assert!(e.contains("did not reach its accuracy"), "{e}");
                        }
                    }
                }
            }
        }
        // The budget is checked between outer rules: a call stops at most one rule's
        // 15 inner integrals past it.
        assert!(
            worst <= rays::MAX_EVALS + 15 * rays::MAX_INNER_EVALS,
            "worst case took {worst} evaluations"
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
