//! The ray rule for the ball probability: exact along each ray from the chaser,
//! adaptive over the directions. Used where the ball is large against the
//! distribution's smallest sigma (the spherical rule would need ever more nodes).
//!
//! With x = r - r_c = s w (|w| = 1, 0 <= s <= rho) the Gaussian exponent along a ray is
//! a quadratic in s: with q = w^T P^-1 w, a = g . w, tau = q^-1/2, c = a tau,
//!
//! ```text
//! (x - m)^T P^-1 (x - m) = (s/tau - c)^2 + E(w),   E(w) = min_s (s w - m)^T P^-1 (s w - m),
//! P = (2 pi)^-3/2 det(P)^-1/2 ∫_{S^2} e^{-E(w)/2} tau^3 H(c, rho/tau) dw,
//! H(c, b) = ∫_0^b x^2 e^{-(x - c)^2 / 2} dx,
//! ```
//!
//! and H is closed form (`ln_scaled_h`): a difference of two one-sided Gaussian moments,
//! each e^{-d^2/2} times the moments K_0..K_2 of e^{-d w - w^2/2} on w >= 0 (Mills'
//! ratio through erfc, or Laplace's continued fraction for d >= 4), formed as the
//! larger one times one less their ratio (at most 1), its factor e^{-d^2/2} kept as an
//! exponent and one logarithm taken with the ray's tau^3, so that a ball thousands of
//! sigmas away keeps its log-probability. Where both moments nearly
//! cancel (a ray segment short against the Gaussian's scale) H is taken by
//! Gauss–Legendre instead, which is exact there to rounding.
//!
//! The directions: spherical coordinates (theta, phi) with the pole at the peak of
//! the integrand (the direction of the mean, or for a ball away from the mean its
//! point of least Mahalanobis distance, whichever is larger there), the integrand
//! scaled by its value at the pole, and nested adaptive Gauss–Kronrod rules in theta
//! and phi to a relative tolerance. The integrand is smooth (every ray meets the ball
//! from its centre, so there are no edges); its peak, however narrow, sits at
//! theta = 0, and each theta integral starts from intervals growing geometrically
//! from the peak's width along that azimuth, so no rule can miss it. A budget of
//! evaluations bounds the cost; a case that would exceed it is an error, not a
//! silent approximation. The inner (theta) integrals of each outer rule run in
//! parallel (rayon), and the budget is checked between outer rules, so the result
//! and the decision to refuse are the same for any thread count.

use std::f64::consts::PI;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::{gauss_legendre, kronrod, Geometry};
use crate::error::{Error, Result};
use crate::linalg::{Mat3, Vec3};
use crate::risk::halfspace::Risk;
use crate::risk::normal::{self, LN_SQRT_2PI};

/// Most integrand evaluations of one probability (about 0.2 s).
pub(crate) const MAX_EVALS: usize = 400_000;
/// Most 15-point rules per one-dimensional integral.
const MAX_RULES: usize = 400;
/// Most evaluations of one inner integral: its rules and the bracketing of its peak
/// (at most 2 log2(pi / 1e-12) halvings or doublings).
#[cfg(test)]
pub(crate) const MAX_INNER_EVALS: usize = 15 * MAX_RULES + 90;

/// The moments K_n(d) = ∫_0^∞ w^n e^{-d w - w^2/2} dw, n = 0, 1, 2, for d >= 0.
pub(super) fn moments(d: f64) -> [f64; 3] {
    debug_assert!(d >= 0.0);
    if d < 4.0 {
        // K_0 is Mills' ratio; K_1 = 1 - d K_0 and K_2 = K_0 - d K_1 by parts (they
        // lose at most three digits to cancellation below d = 4).
        let k0 = normal::upper_tail(d) / normal::pdf(d);
        let k1 = 1.0 - d * k0;
        [k0, k1, k0 - d * k1]
    } else {
        // The ratios r_n = K_n / K_{n-1} obey r_n = n / (d + r_{n+1}) (from
        // K_{n+1} = n K_{n-1} - d K_n, by parts), and d K_0 + K_1 = 1: Laplace's
        // continued fraction for Mills' ratio, K_0 = 1 / (d + 1/(d + 2/(d + ...))),
        // evaluated from the tail. Every step is a positive sum, so there is no
        // cancellation. Levels that reach rounding: 40 at d = 4, 30 at 5, 20 at 7, 12
        // at 16.
        let depth = match d {
            d if d < 5.0 => 40,
            d if d < 7.0 => 30,
            d if d < 16.0 => 20,
            _ => 12,
        };
        let r2 = if d < 1e8 {
            // As a ratio r_n = p_n / q_n with p_n = n q_{n+1}, q_n = d q_{n+1} + p_{n+1}
            // (r_{depth+1} = 0): products and positive sums, one division at the end,
            // instead of a chain of dependent divisions (the ray rule's slowest part).
            // q stays below (d + depth)^depth, at most about 1e96 here.
            let (mut p, mut q) = (0.0, 1.0);
            for k in (2..=depth).rev() {
                (p, q) = (k as f64 * q, d * q + p);
            }
            p / q
        } else {
            let mut r = 0.0;
            for k in (2..=depth).rev() {
                r = k as f64 / (d + r);
            }
            r
        };
        let r1 = 1.0 / (d + r2);
        let k0 = 1.0 / (d + r1);
        [k0, r1 * k0, r2 * r1 * k0]
    }
}

/// ∫_t^∞ x^2 e^{-(x-c)^2/2} dx = e^{-d^2/2} S for t >= 0 and t >= c, d = t - c:
/// (d^2 / 2, S), every term of S positive.
fn upper(t: f64, c: f64) -> (f64, f64) {
    let d = t - c;
    let [k0, k1, k2] = moments(d);
    (0.5 * d * d, t * t * k0 + 2.0 * t * k1 + k2)
}

/// ∫_{-∞}^t x^2 e^{-(x-c)^2/2} dx = e^{-d^2/2} S for t >= 0 and t <= c, d = c - t:
/// (d^2 / 2, S).
fn lower(t: f64, c: f64) -> (f64, f64) {
    let d = c - t;
    let [k0, k1, k2] = moments(d);
    // = ∫_0^∞ (t - w)^2 e^{-d w - w^2/2} dw >= 0: at most a mild cancellation.
    (0.5 * d * d, (t * t * k0 - 2.0 * t * k1 + k2).max(0.0))
}

/// ln(scale x) for positive scale and x, as one logarithm where the product is a
/// normal number.
fn ln_scaled(scale: f64, x: f64) -> f64 {
    let p = scale * x;
    if p.is_normal() {
        p.ln()
    } else {
        scale.ln() + x.ln()
    }
}

/// ln H(c, b), H(c, b) = ∫_0^b x^2 e^{-(x - c)^2 / 2} dx, b > 0 (module docs).
pub(super) fn ln_h(c: f64, b: f64) -> f64 {
    ln_scaled_h(c, b, 1.0)
}

/// ln(scale H(c, b)) for scale > 0 (the ray's tau^3: one logarithm for both).
///
/// H is a minuend less a subtrahend, e^{-a} A - e^{-s} S with a <= s: the ratio
/// X = e^{a-s} S / A is at most 1 and never overflows, and H = e^{-a} A (1 - X).
/// The exponent a - s is formed as a product (a difference of squares), which keeps
/// its digits when both are large.
fn ln_scaled_h(c: f64, b: f64, scale: f64) -> f64 {
    let ((a, big_a), x) = if c <= 0.0 {
        // a = c^2 / 2, s = (b - c)^2 / 2.
        let (m, s) = (upper(0.0, c), upper(b, c));
        (m, (-0.5 * b * (b - 2.0 * c)).exp() * (s.1 / m.1))
    } else if c >= b {
        // a = (c - b)^2 / 2, s = c^2 / 2.
        let (m, s) = (lower(b, c), lower(0.0, c));
        (m, (-0.5 * b * (2.0 * c - b)).exp() * (s.1 / m.1))
    } else {
        // The whole line less both tails.
        let total = (2.0 * PI).sqrt() * (c * c + 1.0);
        let (l, u) = (lower(0.0, c), upper(b, c));
        (
            (0.0, total),
            ((-l.0).exp() * l.1 + (-u.0).exp() * u.1) / total,
        )
    };
    if x < 1.0 - 1e-3 && big_a > 0.0 && big_a.is_finite() {
        return ln_scaled(scale, big_a * (1.0 - x)) - a;
    }
    // A segment short against the Gaussian's scale: Gauss–Legendre, scaled by the
    // integrand's maximum on [0, b] (at the root of s^2 - c s - 2 = 0, clamped), so
    // that no term overflows and the largest is of order one.
    let root = if c >= 0.0 {
        0.5 * (c + (c * c + 8.0).sqrt())
    } else {
        4.0 / ((c * c + 8.0).sqrt() - c)
    };
    let peak = root.min(b);
    let top = 2.0 * peak.ln() - 0.5 * (peak - c) * (peak - c);
    let (x, w) = gauss_legendre(24);
    let h = 0.5 * b;
    let mut sum = 0.0;
    for (xi, wi) in x.iter().zip(w) {
        let s = h * (1.0 + xi);
        sum += wi * (s * s) * (-0.5 * (s - c) * (s - c) - top).exp();
    }
    top + ln_scaled(scale, h * sum)
}

/// The log-integrand over directions, without the constant factor.
struct Rays<'a> {
    geo: &'a Geometry,
}

impl Rays<'_> {
    /// The size of the terms of `ln_f` at `w` and of what they are computed from
    /// (in sigmas: the distance of the mean, the radius): the scale of its rounding
    /// error.
    fn magnitude(&self, w: &Vec3) -> f64 {
        let g = self.geo;
        let q = w.dot(&(g.pinv * w));
        let tau = 1.0 / q.sqrt();
        let (c, b) = (g.g.dot(w) * tau, g.rho / tau);
        let r = g.m - w * (g.g.dot(w) / q);
        let e = r.dot(&(g.pinv * r));
        0.5 * e + (3.0 * tau.ln()).abs() + ln_h(c, b).abs() + g.e.sqrt() + b + c.abs()
    }

    fn ln_f(&self, w: &Vec3) -> f64 {
        let g = self.geo;
        let pw = g.pinv * w;
        let q = w.dot(&pw);
        if !(q > 0.0 && q.is_finite()) {
            return f64::NEG_INFINITY;
        }
        let a = g.g.dot(w);
        let tau = 1.0 / q.sqrt();
        let s_star = a / q;
        let r = g.m - w * s_star;
        let e = r.dot(&(g.pinv * r)).max(0.0);
        -0.5 * e + ln_scaled_h(a * tau, g.rho / tau, tau * tau * tau)
    }
}

/// The point of the sphere |x| = rho of least Mahalanobis distance from m, as a
/// direction (for m outside the ball): x_i = b_i / (1 + nu lambda_i) in the
/// eigenbasis of P with nu >= 0 such that |x| = rho.
fn design_direction(cov: &Mat3, m: &Vec3, rho: f64) -> Option<Vec3> {
    let eig = cov.symmetric_eigen();
    let b = eig.eigenvectors.transpose() * m;
    let lam = eig.eigenvalues;
    let norm2 = |nu: f64| -> f64 { (0..3).map(|i| (b[i] / (1.0 + nu * lam[i])).powi(2)).sum() };
    let (mut lo, mut hi) = (0.0, b.norm() / rho / lam.min());
    if !(hi.is_finite() && hi > 0.0 && norm2(0.0) > rho * rho) {
        return None;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if norm2(mid) > rho * rho {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let nu = 0.5 * (lo + hi);
    let x = eig.eigenvectors * Vec3::from_fn(|i, _| b[i] / (1.0 + nu * lam[i]));
    let n = x.norm();
    (n > 0.0).then(|| x / n)
}

/// The ball probability by the ray rule, to relative tolerance `tol`.
#[cfg(test)]
pub(super) fn probability(geo: &Geometry, tol: f64) -> Result<Risk> {
    probability_until(geo, tol, &|| false)
}

/// The same, given up (an error) as soon as `stop` says so after an outer rule.
pub(super) fn probability_until(
    geo: &Geometry,
    tol: f64,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<Risk> {
    integrate(geo, tol, &AtomicUsize::new(0), stop)
}

/// The same, with the integrand evaluations it took.
#[cfg(test)]
pub(super) fn counted(geo: &Geometry, tol: f64) -> (Result<Risk>, usize) {
    let evals = AtomicUsize::new(0);
    let r = integrate(geo, tol, &evals, &|| false);
    (r, evals.into_inner())
}

fn integrate(
    geo: &Geometry,
    tol: f64,
    evals: &AtomicUsize,
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<Risk> {
    let rays = Rays { geo };
    let cov = geo.chol.l() * geo.chol.l().transpose();
    let mut poles: Vec<Vec3> = [geo.m, geo.g]
        .iter()
        .filter(|v| v.norm() > 0.0)
        .map(|v| v.normalize())
        .collect();
    if geo.m.norm() > geo.rho {
        poles.extend(design_direction(&cov, &geo.m, geo.rho));
    }
    if poles.is_empty() {
        poles.push(Vec3::z());
    }
    let (pole, l0) = poles
        .iter()
        .map(|p| (*p, rays.ln_f(p)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .expect("a pole");
    if !l0.is_finite() {
        return Err(Error::input(
            "keep-out ball",
            "the ray rule's integrand is not finite at its peak",
        ));
    }
    // The log-integrand carries a rounding error of a few ulp of its terms (the
    // exponent E is up to (distance / sigma)^2): no quadrature resolves the integrand
    // finer than that, which bounds the error of ln P by it, not of P.
    let tol = tol.max(8.0 * f64::EPSILON * rays.magnitude(&pole));
    let trial = if pole[0].abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let t1 = (trial - pole * pole.dot(&trial)).normalize();
    let t2 = pole.cross(&t1);
    // The peak's shape in the tangent plane: the Hessian of ln f at the pole, by
    // central differences at a step below its narrowest width. Its eigenvectors give
    // the azimuth phi = 0 (the direction of slowest decay: a ridge, when the peak is
    // elongated) and its aspect, the scale of the azimuthal peaks of the inner
    // integrals.
    let along = |x: f64, y: f64| {
        let v = pole + t1 * x + t2 * y;
        rays.ln_f(&v.normalize()) - l0
    };
    let mut h = 1e-12;
    while h < 0.5
        && [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]
            .iter()
            .all(|d| along(h * d.0, h * d.1) > -0.5)
    {
        h *= 2.0;
    }
    let h = 0.25 * h;
    let (fxx, fyy) = (
        (along(h, 0.0) + along(-h, 0.0)) / (h * h),
        (along(0.0, h) + along(0.0, -h)) / (h * h),
    );
    let fxy = (along(h, h) - along(h, -h) - along(-h, h) + along(-h, -h)) / (4.0 * h * h);
    let hess = nalgebra::Matrix2::new(-fxx, -fxy, -fxy, -fyy);
    // (axis, aspect, the curvatures along e1 and e2 below; NaN when not a peak).
    let (axis, aspect, slow, fast) = match hess.symmetric_eigen() {
        e if e.eigenvalues.iter().all(|l| l.is_finite() && *l > 0.0) => {
            let (slow, fast) = if e.eigenvalues[0] <= e.eigenvalues[1] {
                (0, 1)
            } else {
                (1, 0)
            };
            let v = e.eigenvectors.column(slow);
            (
                v[1].atan2(v[0]),
                (e.eigenvalues[slow] / e.eigenvalues[fast]).sqrt(),
                e.eigenvalues[slow],
                e.eigenvalues[fast],
            )
        }
        _ => (0.0, 1.0, f64::NAN, f64::NAN),
    };
    let e1 = t1 * axis.cos() + t2 * axis.sin();
    let e2 = pole.cross(&e1);
    // Azimuthal breaks: geometric from the aspect about phi = 0 and phi = pi (the
    // ridge), both sides.
    let mut phi_breaks = vec![0.0, 0.5 * PI, PI, 1.5 * PI, 2.0 * PI];
    let mut b = 0.25 * aspect.clamp(1e-12, 1.0);
    while b < 0.5 * PI {
        phi_breaks.extend([b, PI - b, PI + b, 2.0 * PI - b]);
        b *= 4.0;
    }
    phi_breaks.sort_by(f64::total_cmp);

    // Polar angle theta from the pole (smooth through the pole, unlike cos theta) and
    // azimuth phi. For each phi the scale of the peak is found first (where ln f has
    // dropped by 2 from the pole, doubling from 1e-12 rad), and the theta integral
    // starts from intervals that grow geometrically from that scale.
    let inner = |phi: f64| -> f64 {
        let (sp, cp) = phi.sin_cos();
        let dir = e1 * cp + e2 * sp;
        // Counted here, added to the shared count once per inner integral.
        let count = std::cell::Cell::new(0usize);
        // ln f - l0 at theta, with sin(theta).
        let at_sin = |theta: f64| {
            count.set(count.get() + 1);
            let (st, ct) = theta.sin_cos();
            (rays.ln_f(&(pole * ct + dir * st)) - l0, st)
        };
        let at = |theta: f64| at_sin(theta).0;
        // Bracket the drop to within a factor of two, from the width the pole's
        // Hessian predicts along this azimuth (a few evaluations instead of a
        // doubling from 1e-12).
        let curv = slow * cp * cp + fast * sp * sp;
        let mut w = if curv.is_finite() && curv > 0.0 {
            (0.5 * (4.0 / curv).sqrt()).clamp(1e-12, 0.5 * PI)
        } else {
            1e-12
        };
        if at(w) > -2.0 {
            while w < PI && at(w) > -2.0 {
                w *= 2.0;
            }
        } else {
            while w > 1e-12 && at(0.5 * w) <= -2.0 {
                w *= 0.5;
            }
        }
        let mut breaks = vec![0.0];
        let mut b = 0.25 * w;
        while b < PI {
            breaks.push(b);
            b *= 4.0;
        }
        breaks.push(PI);
        let f = |theta: f64| {
            let (l, st) = at_sin(theta);
            l.exp() * st
        };
        let v = kronrod::integrate(f, &breaks, tol, MAX_RULES).unwrap_or(f64::NAN);
        evals.fetch_add(count.get(), Ordering::Relaxed);
        v
    };
    let exhausted = || evals.load(Ordering::Relaxed) > MAX_EVALS || stop();
    let total = kronrod::integrate_par(inner, &phi_breaks, tol, MAX_RULES, exhausted);
    let total = match total {
        Some(t) if t.is_finite() && t > 0.0 => t,
        None if stop() => {
            return Err(Error::Stopped {
                what: "the keep-out ball's ray rule".into(),
            })
        }
        _ => {
            return Err(Error::input(
                "keep-out ball",
                format!(
                    "the ray rule did not reach its accuracy within {MAX_EVALS} evaluations \
                     (rho^2 / lambda_min = {:.3e}, mean {:.3e} from the chaser)",
                    2.0 * geo.qv,
                    geo.m.norm()
                ),
            ))
        }
    };
    let ln_p = (-3.0 * LN_SQRT_2PI - geo.ln_det_half + l0 + total.ln()).min(0.0);
    Ok(Risk {
        p: ln_p.exp(),
        ln_p,
    })
}
