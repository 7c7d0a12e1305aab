//! The circular restricted three-body problem in the rotating frame (SPEC 2):
//! drift f(x), its Jacobian A(x) = df/dx and Hessians H^i = d²f_i/dx², in closed form,
//! and the Jacobi constant.
//!
//! Primaries: m1 (Earth) at (-mu, 0, 0), m2 (Moon) at (1 - mu, 0, 0). Only the
//! gravitational terms are nonlinear, so the Hessians of the position rows vanish and
//! those of the velocity rows live in their position-position 3x3 block.

use crate::linalg::{Mat3, Mat6, Vec3, Vec6};

/// The CR3BP with mass parameter `mu`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cr3bp {
    /// Mass parameter m2 / (m1 + m2).
    pub mu: f64,
}

/// Point-mass terms -m d/|d|^3 and their derivatives, with d = r - r_primary.
#[inline(always)]
fn point_mass(m: f64, d: &Vec3) -> Vec3 {
    let s2 = d.norm_squared();
    let s = s2.sqrt();
    -m * d / (s2 * s)
}

#[inline(always)]
fn point_mass_jacobian(m: f64, d: &Vec3) -> Mat3 {
    let s2 = d.norm_squared();
    let s = s2.sqrt();
    let s3 = s2 * s;
    let s5 = s3 * s2;
    // d/dd [-m d/s^3] = -m (I/s^3 - 3 d d^T / s^5)
    -m * (Mat3::identity() / s3 - 3.0 * d * d.transpose() / s5)
}

/// Second derivatives of the point-mass term: out[i][(j,k)] = d² g_i / dd_j dd_k,
/// g = -m d / s^3:  3m/s^5 (δij dk + δik dj + δjk di) - 15 m di dj dk / s^7.
#[inline(always)]
fn point_mass_hessians(m: f64, d: &Vec3, out: &mut [Mat3; 3]) {
    let s2 = d.norm_squared();
    let s = s2.sqrt();
    let s5 = s2 * s2 * s;
    let s7 = s5 * s2;
    let c1 = 3.0 * m / s5;
    let c2 = 15.0 * m / s7;
    for (i, h) in out.iter_mut().enumerate() {
        for j in 0..3 {
            for k in 0..3 {
                let dij = if i == j { d[k] } else { 0.0 };
                let dik = if i == k { d[j] } else { 0.0 };
                let djk = if j == k { d[i] } else { 0.0 };
                h[(j, k)] += c1 * (dij + dik + djk) - c2 * d[i] * d[j] * d[k];
            }
        }
    }
}

impl Cr3bp {
    /// A CR3BP with the given mass parameter.
    pub fn new(mu: f64) -> Self {
        Cr3bp { mu }
    }

    /// Offsets of a position from the two primaries.
    #[inline(always)]
    fn offsets(&self, r: &Vec3) -> (Vec3, Vec3) {
        let d1 = Vec3::new(r[0] + self.mu, r[1], r[2]);
        let d2 = Vec3::new(r[0] + self.mu - 1.0, r[1], r[2]);
        (d1, d2)
    }

    /// Acceleration a(r, v) of SPEC 2 (gravity, centrifugal and Coriolis terms).
    #[inline(always)]
    pub fn accel(&self, r: &Vec3, v: &Vec3) -> Vec3 {
        let (d1, d2) = self.offsets(r);
        let g = point_mass(1.0 - self.mu, &d1) + point_mass(self.mu, &d2);
        Vec3::new(g[0] + 2.0 * v[1] + r[0], g[1] - 2.0 * v[0] + r[1], g[2])
    }

    /// Drift f(x) = [v; a(r, v)] with zero control.
    #[inline(always)]
    pub fn drift(&self, x: &Vec6) -> Vec6 {
        let r = Vec3::new(x[0], x[1], x[2]);
        let v = Vec3::new(x[3], x[4], x[5]);
        let a = self.accel(&r, &v);
        Vec6::new(v[0], v[1], v[2], a[0], a[1], a[2])
    }

    /// Gravity-gradient matrix d a / d r (includes the centrifugal identity on x, y).
    #[inline(always)]
    pub fn gravity_gradient(&self, r: &Vec3) -> Mat3 {
        let (d1, d2) = self.offsets(r);
        let mut g = point_mass_jacobian(1.0 - self.mu, &d1) + point_mass_jacobian(self.mu, &d2);
        g[(0, 0)] += 1.0;
        g[(1, 1)] += 1.0;
        g
    }

    /// Jacobian A(x) = df/dx: [[0, I], [dA/dr, Ω]] with Ω the Coriolis matrix.
    #[inline(always)]
    pub fn jacobian(&self, x: &Vec6) -> Mat6 {
        let r = Vec3::new(x[0], x[1], x[2]);
        let gg = self.gravity_gradient(&r);
        let mut a = Mat6::zeros();
        for i in 0..3 {
            a[(i, i + 3)] = 1.0;
            for j in 0..3 {
                a[(i + 3, j)] = gg[(i, j)];
            }
        }
        a[(3, 4)] = 2.0;
        a[(4, 3)] = -2.0;
        a
    }

    /// Position-position blocks of the Hessians of the velocity rows:
    /// out[i] = d² a_i / dr² for i = x, y, z (the nonzero 3x3 block of H^{4+i}).
    #[inline(always)]
    pub fn accel_hessians(&self, r: &Vec3) -> [Mat3; 3] {
        let (d1, d2) = self.offsets(r);
        let mut out = [Mat3::zeros(); 3];
        point_mass_hessians(1.0 - self.mu, &d1, &mut out);
        point_mass_hessians(self.mu, &d2, &mut out);
        out
    }

    /// All six Hessians H^i = d² f_i / dx² as full 6x6 matrices (H^1..H^3 are zero).
    pub fn hessians(&self, x: &Vec6) -> [Mat6; 6] {
        let r = Vec3::new(x[0], x[1], x[2]);
        let blocks = self.accel_hessians(&r);
        let mut out = [Mat6::zeros(); 6];
        for (i, b) in blocks.iter().enumerate() {
            out[i + 3].fixed_view_mut::<3, 3>(0, 0).copy_from(b);
        }
        out
    }

    /// Effective potential U = (x² + y²)/2 + (1-mu)/r1 + mu/r2.
    pub fn potential(&self, r: &Vec3) -> f64 {
        let (d1, d2) = self.offsets(r);
        0.5 * (r[0] * r[0] + r[1] * r[1]) + (1.0 - self.mu) / d1.norm() + self.mu / d2.norm()
    }

    /// Jacobi constant C = 2U - |v|², conserved along uncontrolled noiseless motion.
    pub fn jacobi(&self, x: &Vec6) -> f64 {
        let r = Vec3::new(x[0], x[1], x[2]);
        let v2 = x[3] * x[3] + x[4] * x[4] + x[5] * x[5];
        2.0 * self.potential(&r) - v2
    }

    /// Position of the Moon (m2) in the rotating frame.
    pub fn moon(&self) -> Vec3 {
        Vec3::new(1.0 - self.mu, 0.0, 0.0)
    }
}
