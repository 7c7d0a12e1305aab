//! The state and control scaling of the SDP: the problem is solved for x~ = S^-1 x,
//! u~ = u / s_u with S = diag(s_r I3, s_v I3), so that every block of the scaled
//! problem is of order one (position variances are ~1e-6 LU^2 in the paper's
//! scenario; unscaled problems fail or stall).

use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat36, Mat6, Mat63, Vec6};
use crate::steering::FohInterval;

/// The state and control scaling of the SDP (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    /// Position scale s_r, LU.
    pub pos: f64,
    /// Velocity scale s_v, VU.
    pub vel: f64,
    /// Control scale s_u, LU/TU^2.
    pub control: f64,
}

impl Scaling {
    /// The default: s_r, s_v from the mean position and velocity variances of `p0`,
    /// s_u = s_v / horizon.
    pub fn from_boundary(p0: &Mat6, horizon: f64) -> Self {
        let pos = ((p0[(0, 0)] + p0[(1, 1)] + p0[(2, 2)]) / 3.0).sqrt();
        let vel = ((p0[(3, 3)] + p0[(4, 4)] + p0[(5, 5)]) / 3.0).sqrt();
        Scaling {
            pos,
            vel,
            control: vel / horizon,
        }
    }

    /// The diagonal of S.
    pub(super) fn state(&self) -> Vec6 {
        Vec6::new(self.pos, self.pos, self.pos, self.vel, self.vel, self.vel)
    }

    /// A scaling that can be applied: every scale finite and positive.
    pub(super) fn check(&self) -> Result<()> {
        if [self.pos, self.vel, self.control]
            .iter()
            .all(|s| s.is_finite() && *s > 0.0)
        {
            Ok(())
        } else {
            Err(Error::input(
                "SDP scaling",
                format!("{self:?} must be positive"),
            ))
        }
    }

    /// P~ = S^-1 P S^-1.
    pub(super) fn cov_to_scaled(&self, p: &Mat6) -> Mat6 {
        let s = self.state();
        Mat6::from_fn(|i, j| p[(i, j)] / (s[i] * s[j]))
    }

    /// The FOH matrices of one interval in the scaled coordinates.
    pub(super) fn interval_to_scaled(&self, iv: &FohInterval) -> Scaled {
        let (s, su) = (self.state(), self.control);
        Scaled {
            dt: iv.dt,
            a: Mat6::from_fn(|i, j| iv.a[(i, j)] * s[j] / s[i]),
            bm: Mat63::from_fn(|i, c| iv.bm[(i, c)] * su / s[i]),
            bp: Mat63::from_fn(|i, c| iv.bp[(i, c)] * su / s[i]),
            q: self.cov_to_scaled(&iv.q),
        }
    }

    /// P = S P~ S.
    pub(super) fn cov_from_scaled(&self, p: &Mat6) -> Mat6 {
        let s = self.state();
        Mat6::from_fn(|i, j| p[(i, j)] * s[i] * s[j])
    }

    /// U = s_u U~ S.
    pub(super) fn u_from_scaled(&self, u: &Mat36) -> Mat36 {
        let s = self.state();
        Mat36::from_fn(|c, d| u[(c, d)] * self.control * s[d])
    }

    /// Y = s_u^2 Y~.
    pub(super) fn y_from_scaled(&self, y: &Mat3) -> Mat3 {
        y * (self.control * self.control)
    }

    /// K = s_u K~ S^-1.
    pub(super) fn gain_from_scaled(&self, k: &Mat36) -> Mat36 {
        let s = self.state();
        Mat36::from_fn(|c, d| k[(c, d)] * self.control / s[d])
    }
}

/// FOH matrices in the scaled coordinates.
#[derive(Debug, Clone, Copy)]
pub(super) struct Scaled {
    pub(super) dt: f64,
    pub(super) a: Mat6,
    pub(super) bm: Mat63,
    pub(super) bp: Mat63,
    pub(super) q: Mat6,
}
