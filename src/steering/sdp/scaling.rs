//! The state and control scaling of the SDP: the problem is solved for
//! x~_k = L_k^-1 x_k, u~ = u / s_u, with one state transformation L_k per node, so
//! that every block of the scaled problem is of order one (position variances are
//! ~1e-6 LU^2 in the paper's scenario; unscaled problems fail or stall).
//!
//! The scaled problem has the same form as the original. Interval k maps node k's
//! scaled state to node k+1's:
//!
//! ```text
//! A~_k = L_{k+1}^-1 A_k L_k,  B~±_k = s_u L_{k+1}^-1 B±_k,  Q~_k = L_{k+1}^-1 Q_k L_{k+1}^-T,
//! P~_k = L_k^-1 P_k L_k^-T,   U~_k = U_k L_k^-T / s_u,     Y~_k = Y_k / s_u^2,
//! ```
//!
//! and the cone [[P~_k, U~_k^T], [U~_k, Y~_k]] is the original one under the
//! congruence diag(L_k^-1, 1/s_u): PSD-ness, the recursion and the optimum are
//! unchanged, only the conditioning moves. The objective is s_u^-2 times the
//! original.
//!
//! Two scalings ([`ScalingMode`]; the default, `Auto`, takes the bridge scaling when
//! the data couple all six state and three control components, e.g. any spatial
//! orbit, and the diagonal one when they decouple, e.g. the planar DRO):
//! - **diagonal** (one S = diag(s_r I3, s_v I3) for all nodes; by default s_r^2,
//!   s_v^2 are the mean position and velocity variances of P0*): enough when the
//!   covariance keeps its size and shape along the horizon (the paper's DRO);
//! - **bridge**: L_k is the Cholesky factor of the "bridge" covariance
//!   R_k = (F_k^-1 + G_k^-1)^-1, the parallel sum of the free covariance propagated
//!   forward from P0* (F_{k+1} = A_k F_k A_k^T + Q_k) and backward from PN*
//!   (G_k = A_k^-1 (G_{k+1} + Q_k) A_k^-T), computed in the diagonal coordinates. It
//!   is the covariance of a Gaussian pinned at both ends by the free dynamics, close
//!   in shape to the plan's: near the perilune of a near-rectilinear halo orbit,
//!   where the covariance stretches by orders of magnitude in some directions and
//!   shrinks in others, a single diagonal S leaves the cones ill-conditioned (clarabel
//!   stalls at `AlmostSolved`) while the scaled P~_k stay within a decade of I.
//!
//! s_u = s_v / horizon (the acceleration that removes one velocity sigma over the
//! horizon) in both.
//!
//! Linear constraints on P_k (e.g. chance constraints a^T P_k a <= c) move to the
//! scaled problem through [`NodeScaling::cov_functional_to_scaled`]:
//! tr(M P_k) = tr(M~ P~_k) with M~ = L_k^T M L_k.

use crate::error::{Error, Result};
use crate::linalg::{Mat3, Mat36, Mat6, Mat63, Vec6};
use crate::steering::FohInterval;

/// A diagonal state and control scaling (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    /// Position scale s_r, LU.
    pub pos: f64,
    /// Velocity scale s_v, VU.
    pub vel: f64,
    /// Control scale s_u, LU/TU^2.
    pub control: f64,
}

/// Which scaling the SDP uses.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum ScalingMode {
    /// One diagonal scaling from P0* and the horizon ([`Scaling::from_boundary`]).
    Boundary,
    /// One given diagonal scaling.
    Fixed(Scaling),
    /// Per-node Cholesky factors of the bridge covariance (see the module docs), on
    /// top of the boundary scaling.
    Bridge,
    /// `Bridge` when the data couple all nine components (one coupling group),
    /// `Boundary` otherwise. Measured (`cargo run --release --example sdp_tolerance`):
    /// on the 9:2 NRHO the diagonal scaling stalls at `AlmostSolved` at every
    /// tolerance, the bridge one solves in 12 iterations; on the paper's planar DRO
    /// both solve, and the diagonal one keeps the paper scenarios' plans.
    #[default]
    Auto,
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

    fn cov_to_scaled(&self, p: &Mat6) -> Mat6 {
        let s = self.state();
        Mat6::from_fn(|i, j| p[(i, j)] / (s[i] * s[j]))
    }
}

/// The scaling of every node: the diagonal S (the same at all nodes) and, for the
/// bridge scaling, a lower-triangular L~_k per node on top of it (L_k = S L~_k).
#[derive(Debug, Clone)]
pub struct NodeScaling {
    pub diag: Scaling,
    /// L~_k and its inverse, k = 0..N-1; empty for a diagonal scaling.
    per_node: Vec<(Mat6, Mat6)>,
}

impl NodeScaling {
    /// The scaling `mode` asks for, for these intervals and boundary covariances.
    pub fn new(mode: ScalingMode, intervals: &[FohInterval], p0: &Mat6, pn: &Mat6) -> Result<Self> {
        let horizon: f64 = intervals.iter().map(|iv| iv.dt).sum();
        let diag = match mode {
            ScalingMode::Fixed(s) => s,
            _ => Scaling::from_boundary(p0, horizon),
        };
        let mode = match mode {
            ScalingMode::Auto => {
                let groups = super::coupling_groups(intervals, p0, pn);
                if groups.len() == 1 && groups[0].state.len() == 6 {
                    ScalingMode::Bridge
                } else {
                    ScalingMode::Boundary
                }
            }
            m => m,
        };
        diag.check()?;
        let mut out = NodeScaling {
            diag,
            per_node: Vec::new(),
        };
        if mode == ScalingMode::Bridge {
            out.per_node = bridge_factors(&out, intervals, p0, pn);
        }
        Ok(out)
    }

    /// x = L_k x~.
    fn l(&self, k: usize) -> Option<&Mat6> {
        self.per_node.get(k).map(|(l, _)| l)
    }

    /// P~_k = L_k^-1 P L_k^-T.
    pub(super) fn cov_to_scaled(&self, k: usize, p: &Mat6) -> Mat6 {
        let pd = self.diag.cov_to_scaled(p);
        match self.per_node.get(k) {
            Some((_, li)) => sym(&(li * pd * li.transpose())),
            None => pd,
        }
    }

    /// P = L_k P~ L_k^T.
    pub(super) fn cov_from_scaled(&self, k: usize, p: &Mat6) -> Mat6 {
        let p = match self.l(k) {
            Some(l) => sym(&(l * p * l.transpose())),
            None => *p,
        };
        let s = self.diag.state();
        Mat6::from_fn(|i, j| p[(i, j)] * s[i] * s[j])
    }

    /// M~ = L_k^T M L_k, so that tr(M P_k) = tr(M~ P~_k): a linear functional of
    /// P_k (symmetric M) in the scaled variables.
    pub fn cov_functional_to_scaled(&self, k: usize, m: &Mat6) -> Mat6 {
        let s = self.diag.state();
        let md = Mat6::from_fn(|i, j| m[(i, j)] * s[i] * s[j]);
        match self.l(k) {
            Some(l) => sym(&(l.transpose() * md * l)),
            None => md,
        }
    }

    /// ln det of the position block of L_k. L_k is lower triangular, so the position
    /// block of P = L_k P~ L_k^T is L_k,rr P~_rr L_k,rr^T and
    /// ln det P_rr = ln det P~_rr + 2 (this).
    pub(super) fn ln_det_pos_factor(&self, k: usize) -> f64 {
        let diag = 3.0 * self.diag.pos.ln();
        match self.l(k) {
            Some(l) => diag + (0..3).map(|i| l[(i, i)].ln()).sum::<f64>(),
            None => diag,
        }
    }

    /// The FOH matrices of interval k (node k to node k+1) in the scaled coordinates.
    pub(super) fn interval_to_scaled(&self, k: usize, iv: &FohInterval) -> Scaled {
        let (s, su) = (self.diag.state(), self.diag.control);
        let a = Mat6::from_fn(|i, j| iv.a[(i, j)] * s[j] / s[i]);
        let bm = Mat63::from_fn(|i, c| iv.bm[(i, c)] * su / s[i]);
        let bp = Mat63::from_fn(|i, c| iv.bp[(i, c)] * su / s[i]);
        let q = self.diag.cov_to_scaled(&iv.q);
        match (self.per_node.get(k), self.per_node.get(k + 1)) {
            (Some((l0, _)), Some((_, li1))) => Scaled {
                dt: iv.dt,
                a: li1 * a * l0,
                bm: li1 * bm,
                bp: li1 * bp,
                q: sym(&(li1 * q * li1.transpose())),
            },
            _ => Scaled {
                dt: iv.dt,
                a,
                bm,
                bp,
                q,
            },
        }
    }

    /// U = s_u U~ L_k^T.
    pub(super) fn u_from_scaled(&self, k: usize, u: &Mat36) -> Mat36 {
        let u = match self.l(k) {
            Some(l) => u * l.transpose(),
            None => *u,
        };
        let s = self.diag.state();
        Mat36::from_fn(|c, d| u[(c, d)] * self.diag.control * s[d])
    }

    /// Y = s_u^2 Y~.
    pub(super) fn y_from_scaled(&self, y: &Mat3) -> Mat3 {
        y * (self.diag.control * self.diag.control)
    }

    /// K = s_u K~ L_k^-1.
    pub(super) fn gain_from_scaled(&self, k: usize, g: &Mat36) -> Mat36 {
        let g = match self.per_node.get(k) {
            Some((_, li)) => g * li,
            None => *g,
        };
        let s = self.diag.state();
        Mat36::from_fn(|c, d| g[(c, d)] * self.diag.control / s[d])
    }
}

fn sym(m: &Mat6) -> Mat6 {
    0.5 * (m + m.transpose())
}

/// Cholesky factors of the bridge covariances, in the diagonal coordinates. A node
/// whose bridge covariance is not numerically positive definite keeps L~ = I.
fn bridge_factors(
    sc: &NodeScaling,
    intervals: &[FohInterval],
    p0: &Mat6,
    pn: &Mat6,
) -> Vec<(Mat6, Mat6)> {
    let diag: Vec<Scaled> = intervals
        .iter()
        .enumerate()
        .map(|(k, iv)| sc.interval_to_scaled(k, iv))
        .collect();
    let n = intervals.len() + 1;
    let mut fwd = Vec::with_capacity(n);
    fwd.push(sc.diag.cov_to_scaled(p0));
    for iv in &diag {
        let f = fwd.last().expect("non-empty");
        fwd.push(sym(&(iv.a * f * iv.a.transpose() + iv.q)));
    }
    let mut bwd = vec![Mat6::zeros(); n];
    bwd[n - 1] = sc.diag.cov_to_scaled(pn);
    for k in (0..n - 1).rev() {
        let ai = diag[k].a.try_inverse().unwrap_or_else(Mat6::identity);
        bwd[k] = sym(&(ai * (bwd[k + 1] + diag[k].q) * ai.transpose()));
    }
    let inv = |m: &Mat6| m.cholesky().map(|c| c.inverse());
    fwd.iter()
        .zip(&bwd)
        .map(|(f, g)| {
            let r = match (inv(f), inv(g)) {
                (Some(fi), Some(gi)) => inv(&sym(&(fi + gi))),
                _ => None,
            };
            r.and_then(|r| r.cholesky())
                .map(|c| c.l())
                .and_then(|l| l.try_inverse().map(|li| (l, li)))
                .filter(|(l, li)| l.iter().chain(li.iter()).all(|v| v.is_finite()))
                .unwrap_or((Mat6::identity(), Mat6::identity()))
        })
        .collect()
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
