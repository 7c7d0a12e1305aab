//! The circular restricted three-body problem in the rotating frame (the paper's
//! (52)-(53)): drift f(x), its Jacobian A(x) = df/dx (the linearization of (5)-(6))
//! and Hessians H^i = d²f_i/dx² (the quadratic remainder of (30)), in closed form, and
//! the Jacobi constant.
//!
//! With x = [r; v] (r in LU, v in LU/TU = VU, time in TU) and mu = m2 / (m1 + m2),
//! f(x) = [v; a(r, v)] + B u, B = [0; I3], u in LU/TU², where
//!
//! ```text
//! ax =  2 vy + x - (1 - mu)(x + mu)/r1^3 - mu (x + mu - 1)/r2^3
//! ay = -2 vx + y - (1 - mu) y/r1^3       - mu y/r2^3
//! az =           - (1 - mu) z/r1^3       - mu z/r2^3
//! r1^2 = (x + mu)^2 + y^2 + z^2,   r2^2 = (x + mu - 1)^2 + y^2 + z^2
//! ```
//!
//! Primaries: m1 (Earth) at (-mu, 0, 0), m2 (Moon) at (1 - mu, 0, 0). Only the
//! gravitational terms are nonlinear, so the Hessians of the position rows vanish and
//! those of the velocity rows live in their position-position 3x3 block. The tests
//! check A and H against finite differences.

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

    /// Acceleration a(r, v) of the paper's (52) (gravity, centrifugal and Coriolis
    /// terms), LU/TU².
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
    /// out\[i\] = d² a_i / dr² for i = x, y, z (the nonzero 3x3 block of H^{4+i}).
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

#[cfg(test)]
mod tests {
    //! Closed-form derivatives against central finite differences, and the integrals
    //! of motion the integrator must preserve.
    //!
    //! Step: h = 1e-5 d in each position coordinate, d the distance to the nearer
    //! primary (the length scale of the gravity terms). The central-difference
    //! truncation error is ~ (h/d)^2 = 1e-10 relative to the entries of the block (times a
    //! power-law constant of order 10) and the rounding error ~ eps d/h = 2e-11, so a
    //! relative tolerance of 1e-7 of the block's largest entry has a wide margin yet
    //! catches any wrong term (which would be an O(1) relative error).
    use super::*;
    use crate::dynamics::orbit::{propagate_stm, states_at};
    use crate::units::MU_EARTH_MOON;

    /// splitmix64: a seeded, dependency-free generator for test states.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64
        }
        fn uniform(&mut self, a: f64, b: f64) -> f64 {
            a + (b - a) * self.next()
        }
        fn unit3(&mut self) -> Vec3 {
            loop {
                let v = Vec3::new(
                    self.uniform(-1.0, 1.0),
                    self.uniform(-1.0, 1.0),
                    self.uniform(-1.0, 1.0),
                );
                let n = v.norm();
                if n > 0.1 && n <= 1.0 {
                    return v / n;
                }
            }
        }
    }

    fn model() -> Cr3bp {
        Cr3bp::new(MU_EARTH_MOON)
    }

    /// 120 states in a box around both primaries plus 60 at 0.01 LU from the Moon
    /// and 20 at 0.01 LU from the Earth.
    fn test_states() -> Vec<Vec6> {
        let m = model();
        let mut rng = Rng(0x6b6c_6775_6172_6421);
        let mut out = Vec::new();
        let vel = |rng: &mut Rng| {
            Vec3::new(
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
                rng.uniform(-1.0, 1.0),
            )
        };
        while out.len() < 120 {
            let r = Vec3::new(
                rng.uniform(-1.5, 1.5),
                rng.uniform(-1.5, 1.5),
                rng.uniform(-0.5, 0.5),
            );
            let (d1, d2) = m.offsets(&r);
            if d1.norm() < 0.005 || d2.norm() < 0.005 {
                continue;
            }
            let v = vel(&mut rng);
            out.push(Vec6::new(r[0], r[1], r[2], v[0], v[1], v[2]));
        }
        let earth = Vec3::new(-m.mu, 0.0, 0.0);
        for (center, count) in [(m.moon(), 60), (earth, 20)] {
            for _ in 0..count {
                let r = center + 0.01 * rng.unit3();
                let v = vel(&mut rng);
                out.push(Vec6::new(r[0], r[1], r[2], v[0], v[1], v[2]));
            }
        }
        out
    }

    fn step(m: &Cr3bp, x: &Vec6) -> f64 {
        let r = Vec3::new(x[0], x[1], x[2]);
        let (d1, d2) = m.offsets(&r);
        1e-5 * d1.norm().min(d2.norm()).min(1.0)
    }

    fn close(what: &str, x: &Vec6, got: f64, fd: f64, scale: f64) {
        let tol = 1e-7 * scale.max(1e-300);
        assert!(
            (got - fd).abs() <= tol,
            "{what} at {:?}: closed form {got:e}, FD {fd:e}, tol {tol:e}",
            x.as_slice()
        );
    }

    #[test]
    fn jacobian_matches_central_differences() {
        let m = model();
        let states = test_states();
        assert!(states.len() >= 100);
        for x in &states {
            let a = m.jacobian(x);
            let h = step(&m, x);
            let scale = a.abs().max();
            for j in 0..6 {
                let mut xp = *x;
                let mut xm = *x;
                xp[j] += h;
                xm[j] -= h;
                let col = (m.drift(&xp) - m.drift(&xm)) / (2.0 * h);
                for i in 0..6 {
                    close(&format!("A[{i},{j}]"), x, a[(i, j)], col[i], scale);
                }
            }
        }
    }

    #[test]
    fn hessians_match_central_differences_of_the_jacobian() {
        // H^i[j][k] = d A[i][j] / d x_k; A is itself checked against f above.
        let m = model();
        for x in &test_states() {
            let hs = m.hessians(x);
            let r = Vec3::new(x[0], x[1], x[2]);
            let blocks = m.accel_hessians(&r);
            let h = step(&m, x);
            let scale = hs.iter().map(|hi| hi.abs().max()).fold(0.0, f64::max);
            for k in 0..6 {
                let mut xp = *x;
                let mut xm = *x;
                xp[k] += h;
                xm[k] -= h;
                let da = (m.jacobian(&xp) - m.jacobian(&xm)) / (2.0 * h);
                for i in 0..6 {
                    for j in 0..6 {
                        close(
                            &format!("H^{i}[{j},{k}]"),
                            x,
                            hs[i][(j, k)],
                            da[(i, j)],
                            scale,
                        );
                    }
                }
            }
            for (i, hi) in hs.iter().enumerate() {
                // Symmetric up to the rounding of d_i d_j d_k in different orders.
                let asym = (hi - hi.transpose()).abs().max();
                assert!(asym <= 1e-14 * scale, "H^{i} asymmetry {asym:e}");
                if i < 3 {
                    assert_eq!(*hi, Mat6::zeros());
                } else {
                    assert_eq!(hi.fixed_view::<3, 3>(0, 0), blocks[i - 3]);
                }
            }
        }
    }

    #[test]
    fn drift_is_gradient_of_potential_plus_coriolis() {
        // Independent of the hand-written accelerations: a = grad U + [2vy, -2vx, 0].
        let m = model();
        for x in &test_states() {
            let r = Vec3::new(x[0], x[1], x[2]);
            let h = step(&m, x);
            let f = m.drift(x);
            let scale = f.abs().max();
            for i in 0..3 {
                let mut rp = r;
                let mut rm = r;
                rp[i] += h;
                rm[i] -= h;
                let g = (m.potential(&rp) - m.potential(&rm)) / (2.0 * h);
                let cor = [2.0 * x[4], -2.0 * x[3], 0.0][i];
                // Differencing U also loses eps U / h <= 1e-10 |a| to rounding here.
                close(&format!("a[{i}]"), x, f[i + 3], g + cor, scale);
                assert_eq!(f[i], x[i + 3]);
            }
        }
    }

    #[test]
    fn trace_of_jacobian_is_zero() {
        // Liouville: the flow preserves phase volume, so det(STM) = 1 (tested below).
        let m = model();
        for x in &test_states() {
            assert!(m.jacobian(x).trace().abs() < 1e-12);
        }
    }

    #[test]
    fn jacobi_constant_and_stm_determinant_are_conserved() {
        let m = model();
        // The paper's DRO (rounded digits: conservation does not need periodicity)
        // and a 3D state that passes closer to the Moon.
        let starts = [
            Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0),
            Vec6::new(0.9, 0.02, 0.05, 0.05, 0.4, -0.1),
        ];
        for x0 in &starts {
            let c0 = m.jacobi(x0);
            let times: Vec<f64> = (1..=40).map(|k| 0.1 * k as f64).collect();
            let xs = states_at(&m, x0, 0.0, &times).unwrap();
            for (x, t) in xs.iter().zip(&times) {
                let dc = (m.jacobi(x) - c0).abs();
                assert!(dc < 1e-11, "Jacobi drift {dc:e} at t = {t}");
            }
            for t in [0.5, 1.9, 3.7247] {
                let (_, phi) = propagate_stm(&m, x0, 0.0, t).unwrap();
                let d = phi.determinant();
                // Entries of Phi grow to ~100 along these arcs; measured |det - 1| is
                // 4e-15 on the DRO and 1e-12 on the 3D arc.
                assert!((d - 1.0).abs() < 1e-10, "det STM = {d} at t = {t}");
            }
        }
    }
}
