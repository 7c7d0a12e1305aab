//! The keep-out constraint against the chaser ([`crate::dynamics::chaser`]): the ball
//! ||r - r_c|| <= r_min is the violation set; its linearization is the tangent
//! half-space facing the reference mean, {r : n^T (r - r_c) <= r_min} with
//! n = (mu_r - r_c)/||mu_r - r_c|| (conservative: the ball lies inside it), the
//! half-space S of the paper's (13) with a = -n, b = -(n^T r_c + r_min). Positions and
//! r_min in LU.
//!
//! Both the truth side (counting violating particles) and the monitor (nominal risks)
//! use these definitions, so they can never disagree about what a violation is.

use crate::linalg::Vec3;

/// The keep-out sphere at one node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeepOut {
    /// Chaser position r_c, LU.
    pub center: Vec3,
    /// Keep-out radius r_min, LU.
    pub radius: f64,
}

/// The half-space constraint a^T r <= b; a violation is a^T r > b.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfSpace {
    pub a: Vec3,
    pub b: f64,
}

impl HalfSpace {
    /// True when r violates a^T r <= b.
    #[inline(always)]
    pub fn violates(&self, r: &Vec3) -> bool {
        self.a.dot(r) > self.b
    }
}

impl KeepOut {
    /// True when r is inside the keep-out ball (a violation).
    #[inline(always)]
    pub fn violates_ball(&self, r: &Vec3) -> bool {
        (r - self.center).norm_squared() <= self.radius * self.radius
    }

    /// The tangent half-space of the ball facing `mean_r`, as the constraint
    /// (-n)^T r <= -(n^T r_c + r_min), i.e. violation when n^T (r - r_c) < r_min.
    /// `None` when the mean sits at the chaser (no direction is defined).
    pub fn tangent_halfspace(&self, mean_r: &Vec3) -> Option<HalfSpace> {
        let d = mean_r - self.center;
        let dn = d.norm();
        if dn <= 0.0 || !dn.is_finite() {
            return None;
        }
        let n = d / dn;
        Some(HalfSpace {
            a: -n,
            b: -(n.dot(&self.center) + self.radius),
        })
    }
}
