//! The stochastic step of the Monte Carlo ([`crate::montecarlo`]) for a block of
//! particles:
//! dx = [f(x) + B K(t) (x - mu(t))] dt + G dW, B = [0; I3], G = [0; sigma_n I3].
//!
//! Scheme (per substep of length h, increment dW ~ N(0, h I3)):
//!
//! 1. half kick: v += sigma_n dW / 2,
//! 2. one classical RK4 step of the deterministic drift, with the reference mean
//!    integrated alongside by the same RK4 (the augmented system (x, mu)), so every
//!    stage sees the reference's own stage value and the gain interpolated linearly
//!    in time to the stage time,
//! 3. half kick with the same increment,
//! 4. the noise terms the kicks miss, linear in dW and in the bridge area
//!    I = int_0^h (W(s) - W(0)) ds - h dW / 2 ~ N(0, h^3 / 12 I3), independent of
//!    dW (the area of the Brownian bridge):
//!
//!    ```text
//!    r += (I3 + h/2 C) sigma_n I - h^2/12 C sigma_n dW
//!    v += (C + h/2 M) sigma_n I + h^2/12 (K_v' - M) sigma_n dW
//!    ```
//!
//!    with, at the reference at mid-substep, C = dv'/dv (the Coriolis terms and
//!    the gain's velocity columns K_v), M = A_vr + C^2 (A_vr = dv'/dr: the gravity
//!    gradient with the centrifugal terms, plus the gain's position columns), and
//!    K_v' the rate of the gain's velocity columns (the gain is linear in time over
//!    an interval). [`Substep::noise`] holds these coefficients.
//!
//! Why this scheme. The noise is additive, so the kicks place dW exactly, and what
//! steps 1 to 3 miss is how the noise spreads inside the substep. For the
//! linearized dynamics d' = A(t) d + G w the exact noise of a substep is
//! int_0^h Phi(h, s) G dW(s), Phi(h, s) = I + int_s^h A + (int_s^h A)^2 / 2 + ...
//! With A(t) = A + A' (t - h/2) about mid-substep, its terms are stochastic
//! integrals of dW(s) against polynomials in s; the step draws two Gaussians per
//! axis, dW = int dW(s) and I = int (h/2 - s) dW(s) (orthogonal), so each term is
//! replaced by its projection on them:
//!
//! ```text
//! int (h - s) dW(s)                    = h/2 dW + I               (exact)
//! int (h - s)^2 / 2 dW(s)              = h^2/6 dW + h/2 I + e     (var e = h^5/720)
//! int (h^2/4 - (s - h/2)^2) / 2 dW(s)  = h^2/12 dW + e'           (the A' term)
//! ```
//!
//! The kicks around the RK4 step give (R_h + I) G dW / 2, R_h the RK4 propagator
//! (the particle's own, through the nonlinear drift), whose expansion is
//! (I + h/2 A + h^2/4 A^2 + ...) G dW, so their dW terms are right at first order and h^2/12 A^2
//! too large at second; step 4 adds the difference, (h^2/12)(A' - A^2) G dW, and
//! the I terms, (A + h/2 A^2) G I, which is the displayed formula (A G = [sigma_n I3;
//! sigma_n C], A^2 G = [sigma_n C; sigma_n M], A' G = [0; sigma_n K_v']). The
//! covariance a substep adds is then right to O(h^4) locally, weak order 3 for the
//! second moments where the kicks alone have order 2: against the closed-loop
//! Lyapunov ODE on the real plan, linearized, the scheme's covariance is off by
//! 7.7e-3, 9.5e-4 and 1.2e-4 standard errors of a million-particle run at 1, 2
//! and 4 substeps (8 times less per halving; without the second-order terms 0.30,
//! 0.076 and 0.019; the test
//! `the_scheme_covariance_converges_at_third_order`). Pathwise the step has
//! strong order 1.5: the I term is O(h^1.5) and what is left is O(h^2) in mean
//! square per substep; without I the scheme has strong order 1 (Euler-Maruyama's
//! for additive noise). On the real plan, against 16 substeps on the same paths
//! and areas, the particles' states are off by 2.6e-5 planned standard
//! deviations (root mean square, worst node) at 2 substeps and 6.7e-6 at 4
//! (the test `the_step_converges_pathwise_faster_than_first_order`); without the
//! areas the error is 2.7e-3 at 4 substeps and halves per halving
//! (`examples/mc_strong_order.rs`, against 32 substeps). The nonlinear part of
//! A along a particle's path (A at the particle rather than at the reference)
//! enters step 4 at O(h^2 |x - mu|), far below both. Step 4 costs 3 more
//! deviates (from a second stream per particle, so the increments dW are those of
//! a run without it) and 36 multiply-adds per substep. The convergence
//! measurement (`examples/mc_step_check.rs`: real plan, nonlinear dynamics, same
//! Brownian paths and areas, paper scenario sigma = 5e-6): halving the step moves
//! every node's moments by at most, in standard errors (means, covariances),
//!
//! ```text
//! substeps   1 -> 2       2 -> 4       4 -> 8
//! N = 4000   0.09, 0.05   0.01, 0.01   0.00, 0.00   (% of SE)
//! N = 64000  0.41, 0.19   0.03, 0.02   0.00, 0.00
//! ```
//!
//! (with the bridge area's first-order terms only, 1 -> 2 gave 0.39, 5.3 and
//! 2 -> 4 0.02, 1.4 at N = 64000; with the kicks only, 2 -> 4 gave 2.0, 3.6 at
//! N = 4000). Both changes grow as sqrt(N) from 4000 to 64000 particles (a bias
//! of the step), so about 1.6 % and 0.8 % of a standard error at N = 1e6 for one
//! substep; the drift's own truncation error, without the noise, is 1.75 % of a
//! million-particle standard error in the means at one substep and 0.11 % at 2.
//! The paper scenarios take 4 substeps (h = 6.3e-3 TU; the test
//! `halving_the_scenario_step_changes_the_moments_far_less_than_sampling_error`
//! asserts it); `scenarios/paper-scale.toml`, made for a million particles,
//! takes one.
//!
//! Layout: particles in blocks of [`LANES`], structure of arrays (`[component][lane]`),
//! so each line of the drift is a loop over lanes that the compiler vectorizes
//! (sqrt and division included). No heap allocation: all temporaries are arrays on
//! the stack. Multiply-adds are written as `f64::mul_add` (IEEE fma, one rounding):
//! the AVX2+FMA build of the engine turns them into `vfmadd`, the portable build
//! into the exact software fma, so both give the same bits for a seed (a test checks).
//!
//! Feedback of planar plans ([`Feedback::Planar`]): a plan about a planar reference
//! with mirror-symmetric boundaries has gains that never couple the in-plane
//! components (x, y, vx, vy; accelerations x, y) to the out-of-plane ones (z, vz;
//! acceleration z), so 8 of the 18 entries of K(t) are zero. When every stage's gain
//! has exact zeros there, the nonlinear step leaves those 8 multiply-adds out and
//! gives the same bits as the full product: with p finite, fma(+-0, p, a) is a
//! exactly except for the sign of a zero a, so both sums agree in value after every
//! term, and the feedback is taken as the sum plus 0.0 (a zero of either sign
//! becomes +0, any other value is unchanged) in both kernels. A non-finite stage
//! value (where the full product would give NaN for a zero entry) puts a
//! non-finite value into the same stage's drift in both kernels (the velocity
//! itself, or the gravity of an infinite position), hence into the substep's
//! result, which stays non-finite to the node, where the particle is retired
//! either way (its state reset, never counted again).
//!
//! [`Dynamics::Linearized`] replaces f by f(mu) + A(mu)(x - mu) (the paper's (5)-(7):
//! the consistency check against the planned covariances); the rotating-frame terms are linear already, so only the
//! gravity is linearized.

use serde::{Deserialize, Serialize};

use crate::dynamics::Cr3bp;
use crate::linalg::{Mat36, Vec3, Vec6};
#[cfg(test)]
use crate::linalg::{Mat6, Mat63};

/// Particles per block.
pub const LANES: usize = 8;

/// State of a block, `[component][lane]`.
pub type Soa = [[f64; LANES]; 6];

/// Which drift the particles follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Dynamics {
    /// The CR3BP (the truth model).
    #[default]
    Nonlinear,
    /// Its linearization about the reference mean (for the consistency check).
    Linearized,
}

/// Which entries of the gain K(t) the nonlinear step multiplies (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feedback {
    /// All 18.
    Full,
    /// The in-plane block (accelerations x, y from x, y, vx, vy) and the
    /// out-of-plane block (acceleration z from z, vz): 10 of 18, for gains whose
    /// other entries are zero, with the same bits as [`Feedback::Full`].
    Planar,
}

/// Whether entry (i, j) of the gain is in the in-plane or out-of-plane block.
pub(crate) const IN_BLOCK: [[bool; 6]; 3] = {
    let plane = [true, true, false, true, true, false];
    let out = [false, false, true, false, false, true];
    [plane, plane, out]
};

impl Feedback {
    /// [`Feedback::Planar`] when every stage's gain is zero outside the two blocks.
    pub fn for_stages(steps: &[Substep]) -> Self {
        let planar = steps
            .iter()
            .flat_map(|s| &s.stages)
            .all(|s| (0..3).all(|i| (0..6).all(|j| IN_BLOCK[i][j] || s.k[i][j] == 0.0)));
        if planar {
            Feedback::Planar
        } else {
            Feedback::Full
        }
    }
}

/// What every particle needs at one RK4 stage.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stage {
    /// Reference mean at the stage.
    pub m: [f64; 6],
    /// Gain at the stage time.
    pub k: [[f64; 6]; 3],
    /// The gain plus the rotating frame's linear terms of the acceleration
    /// (centrifugal x, y; Coriolis 2 v_y, -2 v_x): the linear part of the
    /// nonlinear drift's velocity rows is `kc x - km`, one fma per entry.
    pub kc: [[f64; 6]; 3],
    /// Gain times reference mean, K m.
    pub km: [f64; 3],
    /// Acceleration of the reference (linearized dynamics only).
    pub am: [f64; 3],
    /// Gravity gradient at the reference, incl. centrifugal (the linearized drift,
    /// and [`Substep::noise`] for either dynamics).
    pub gg: [[f64; 3]; 3],
}

impl Stage {
    /// The stage at reference state `x` with gain `gain`.
    pub fn new(model: &Cr3bp, x: &Vec6, gain: &Mat36) -> Self {
        let r = Vec3::new(x[0], x[1], x[2]);
        let v = Vec3::new(x[3], x[4], x[5]);
        let a = model.accel(&r, &v);
        let g = model.gravity_gradient(&r);
        let k: [[f64; 6]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| gain[(i, j)]));
        let mut kc = k;
        kc[0][0] += 1.0;
        kc[0][4] += 2.0;
        kc[1][1] += 1.0;
        kc[1][3] -= 2.0;
        Stage {
            m: std::array::from_fn(|i| x[i]),
            k,
            kc,
            km: std::array::from_fn(|i| (gain * x)[i]),
            am: std::array::from_fn(|i| a[i]),
            gg: std::array::from_fn(|i| std::array::from_fn(|j| g[(i, j)])),
        }
    }
}

/// One substep of an interval: its four RK4 stages and the linear map of its
/// noise beyond the two half kicks (module docs, step 4).
#[derive(Debug, Clone, Copy, Default)]
pub struct Substep {
    /// The RK4 stages: start, two at mid-substep, end.
    pub stages: [Stage; 4],
    /// Row i: the increment of state component i per unit of the bridge area
    /// sigma_n I (columns 0 to 2) and of the half kick sigma_n dW / 2 (columns 3
    /// to 5): `[I + h/2 C, -h^2/6 C; C + h/2 M, h^2/6 (K_v' - M)]`, M = A_vr + C^2,
    /// at mid-substep.
    pub noise: [[f64; 6]; 6],
}

impl Substep {
    /// The noise map of a substep of length `h` with these stages, the gain's
    /// velocity columns changing at the rate `kv_rate` (per unit time).
    fn new(stages: [Stage; 4], h: f64, kv_rate: &[[f64; 3]; 3]) -> Self {
        let mid = &stages[1];
        let c: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| mid.kc[i][3 + j]));
        // M = A_vr + C^2, A_vr the gravity gradient (centrifugal included) plus the
        // gain's position columns.
        let m: [[f64; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                mid.gg[i][j] + mid.k[i][j] + (0..3).map(|l| c[i][l] * c[l][j]).sum::<f64>()
            })
        });
        let (h2, h26) = (0.5 * h, h * h / 6.0);
        let mut noise = [[0.0; 6]; 6];
        for i in 0..3 {
            for j in 0..3 {
                let id = if i == j { 1.0 } else { 0.0 };
                noise[i][j] = id + h2 * c[i][j];
                noise[i][3 + j] = -h26 * c[i][j];
                noise[3 + i][j] = c[i][j] + h2 * m[i][j];
                noise[3 + i][3 + j] = h26 * (kv_rate[i][j] - m[i][j]);
            }
        }
        Substep { stages, noise }
    }
}

/// Fill `out` with the substeps of one interval [t0, t1] split into `substeps` RK4
/// steps of length `h`, starting the reference from `mean0`; returns the reference
/// at t1.
pub fn interval_stages(
    model: &Cr3bp,
    mean0: &Vec6,
    gain0: &Mat36,
    gain1: &Mat36,
    substeps: usize,
    h: f64,
    out: &mut Vec<Substep>,
) -> Vec6 {
    out.clear();
    let mut m = *mean0;
    let n = substeps as f64;
    let stage = |x: &Vec6, theta: f64| Stage::new(model, x, &(gain0 + (gain1 - gain0) * theta));
    // The gain is linear in time over the interval (length n h).
    let kv_rate: [[f64; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| (gain1[(i, 3 + j)] - gain0[(i, 3 + j)]) / (n * h))
    });
    for j in 0..substeps {
        let jf = j as f64;
        let k1 = model.drift(&m);
        let m2 = m + k1 * (0.5 * h);
        let k2 = model.drift(&m2);
        let m3 = m + k2 * (0.5 * h);
        let k3 = model.drift(&m3);
        let m4 = m + k3 * h;
        let k4 = model.drift(&m4);
        let stages = [
            stage(&m, jf / n),
            stage(&m2, (jf + 0.5) / n),
            stage(&m3, (jf + 0.5) / n),
            stage(&m4, (jf + 1.0) / n),
        ];
        out.push(Substep::new(stages, h, &kv_rate));
        m += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
    }
    m
}

/// Drift of a block at one stage; `PLANAR` multiplies only the gain's two blocks.
#[inline(always)]
fn drift<const LIN: bool, const PLANAR: bool>(mu: f64, s: &Stage, x: &Soa, out: &mut Soa) {
    let m1 = 1.0 - mu;
    for l in 0..LANES {
        let p = [x[0][l], x[1][l], x[2][l], x[3][l], x[4][l], x[5][l]];
        // The linear part L x - K m with L = K (linearized: its own terms below)
        // or K plus the rotating-frame terms (nonlinear): one fma per gain entry
        // and no subtraction x - m; the cancellation costs eps |K| |x|, 1e-13 of
        // the feedback for |x - m| ~ 1e-3.
        let lin = if LIN { &s.k } else { &s.kc };
        let mut u = [0.0; 3];
        for (i, ((ui, ki), kmi)) in u.iter_mut().zip(lin).zip(&s.km).enumerate() {
            let mut acc = -kmi;
            for j in 0..6 {
                if !PLANAR || IN_BLOCK[i][j] {
                    acc = ki[j].mul_add(p[j], acc);
                }
            }
            // +0 for a zero of either sign, so both kernels agree to the bit.
            *ui = acc + 0.0;
        }
        let a = if LIN {
            let d: [f64; 6] = std::array::from_fn(|i| p[i] - s.m[i]);
            let g = &s.gg;
            [
                s.am[0] + g[0][0] * d[0] + g[0][1] * d[1] + g[0][2] * d[2] + 2.0 * d[4] + u[0],
                s.am[1] + g[1][0] * d[0] + g[1][1] * d[1] + g[1][2] * d[2] - 2.0 * d[3] + u[1],
                s.am[2] + g[2][0] * d[0] + g[2][1] * d[1] + g[2][2] * d[2] + u[2],
            ]
        } else {
            let dx1 = p[0] + mu;
            let dx2 = dx1 - 1.0;
            let yz = p[1].mul_add(p[1], p[2] * p[2]);
            let r1s = dx1.mul_add(dx1, yz);
            let r2s = dx2.mul_add(dx2, yz);
            let c1 = m1 / (r1s * r1s.sqrt());
            let c2 = mu / (r2s * r2s.sqrt());
            let cs = c1 + c2;
            [
                (-c2).mul_add(dx2, (-c1).mul_add(dx1, u[0])),
                (-cs).mul_add(p[1], u[1]),
                (-cs).mul_add(p[2], u[2]),
            ]
        };
        out[0][l] = p[3];
        out[1][l] = p[4];
        out[2][l] = p[5];
        out[3][l] = a[0];
        out[4][l] = a[1];
        out[5][l] = a[2];
    }
}

/// y = x + c k.
#[inline(always)]
fn axpy(x: &Soa, c: f64, k: &Soa, y: &mut Soa) {
    for i in 0..6 {
        for l in 0..LANES {
            y[i][l] = c.mul_add(k[i][l], x[i][l]);
        }
    }
}

/// 2 k + a rounded once, as `2.0f64.mul_add(k, a)`: k + k is exact (a power-of-two
/// scaling), so one rounded addition follows, the same bits for finite 2 k. Two
/// additions instead of one fma, because the step is bound by the multiply-add
/// units and leaves the adders idle.
#[inline(always)]
fn twice_plus(k: f64, a: f64) -> f64 {
    a + (k + k)
}

/// One RK4 step of the drift.
#[inline(always)]
fn rk4<const LIN: bool, const PLANAR: bool>(mu: f64, st: &[Stage; 4], h: f64, x: &mut Soa) {
    let mut k = [[0.0; LANES]; 6];
    let mut y = [[0.0; LANES]; 6];
    drift::<LIN, PLANAR>(mu, &st[0], x, &mut k);
    let mut acc = k;
    axpy(x, 0.5 * h, &k, &mut y);
    drift::<LIN, PLANAR>(mu, &st[1], &y, &mut k);
    for i in 0..6 {
        for l in 0..LANES {
            acc[i][l] = twice_plus(k[i][l], acc[i][l]);
        }
    }
    axpy(x, 0.5 * h, &k, &mut y);
    drift::<LIN, PLANAR>(mu, &st[2], &y, &mut k);
    for i in 0..6 {
        for l in 0..LANES {
            acc[i][l] = twice_plus(k[i][l], acc[i][l]);
        }
    }
    axpy(x, h, &k, &mut y);
    drift::<LIN, PLANAR>(mu, &st[3], &y, &mut k);
    let c = h / 6.0;
    for i in 0..6 {
        for l in 0..LANES {
            x[i][l] = c.mul_add(acc[i][l] + k[i][l], x[i][l]);
        }
    }
}

/// One substep: half kick, RK4 drift, half kick, then the noise terms beyond the
/// kicks. `kick[a][l]` = sigma_n dW_a / 2, `area[a][l]` = sigma_n I_a with I the
/// Brownian bridge's area over the substep (module docs). `feedback`
/// [`Feedback::Planar`] only for stages where [`Feedback::for_stages`] gives it (the
/// linearized drift always multiplies the whole gain).
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the step's inputs, each used once
pub fn substep(
    dynamics: Dynamics,
    feedback: Feedback,
    mu: f64,
    sub: &Substep,
    h: f64,
    kick: &[[f64; LANES]; 3],
    area: &[[f64; LANES]; 3],
    x: &mut Soa,
) {
    let st = &sub.stages;
    for a in 0..3 {
        for l in 0..LANES {
            x[3 + a][l] += kick[a][l];
        }
    }
    match (dynamics, feedback) {
        (Dynamics::Nonlinear, Feedback::Full) => rk4::<false, false>(mu, st, h, x),
        (Dynamics::Nonlinear, Feedback::Planar) => rk4::<false, true>(mu, st, h, x),
        (Dynamics::Linearized, _) => rk4::<true, false>(mu, st, h, x),
    }
    for a in 0..3 {
        for l in 0..LANES {
            x[3 + a][l] += kick[a][l];
        }
    }
    // Lanes innermost, so each line is one vector fma per group of lanes.
    let nz = &sub.noise;
    for j in 0..3 {
        for i in 0..6 {
            for l in 0..LANES {
                x[i][l] = nz[i][j].mul_add(area[j][l], x[i][l]);
            }
        }
    }
    for j in 0..3 {
        for i in 0..6 {
            for l in 0..LANES {
                x[i][l] = nz[i][3 + j].mul_add(kick[j][l], x[i][l]);
            }
        }
    }
}

/// The linear maps of one substep under the linearized dynamics, built from the
/// model's Jacobian (not from the stages' precomputed terms), for the tests: a
/// deviation d from the reference becomes r d + wg sigma_n dW + wa sigma_n I.
#[cfg(test)]
pub(crate) struct LinearMaps {
    /// The RK4 propagator.
    pub r: Mat6,
    /// A at mid-substep (Jacobian plus the gain).
    pub a_mid: Mat6,
    /// The map of the increment: (r + I) G / 2 + (h^2/12)(A' - A^2) G.
    pub wg: Mat63,
    /// The map of the area: A G + (h/2) A^2 G.
    pub wa: Mat63,
}

#[cfg(test)]
pub(crate) fn linear_maps(model: &Cr3bp, sub: &Substep, h: f64) -> LinearMaps {
    let a: [Mat6; 4] = std::array::from_fn(|j| {
        let s = &sub.stages[j];
        let mut a = model.jacobian(&Vec6::from_column_slice(&s.m));
        for r in 0..3 {
            for c in 0..6 {
                a[(3 + r, c)] += s.k[r][c];
            }
        }
        a
    });
    let i6 = Mat6::identity();
    let k2 = a[1] * (i6 + a[0] * (0.5 * h));
    let k3 = a[2] * (i6 + k2 * (0.5 * h));
    let k4 = a[3] * (i6 + k3 * h);
    let r = i6 + (a[0] + (k2 + k3) * 2.0 + k4) * (h / 6.0);
    let g = Mat63::from_fn(|i, j| if i == 3 + j { 1.0 } else { 0.0 });
    // The gain is linear in time, so A' = (A(end) - A(start)) / h in the rows
    // that matter here (those of B K, applied to G).
    let rate = (a[3] - a[0]) / h;
    let e = a[1] * g;
    LinearMaps {
        r,
        a_mid: a[1],
        wg: (r + i6) * g * 0.5 + (rate - a[1] * a[1]) * g * (h * h / 12.0),
        wa: e + a[1] * e * (0.5 * h),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block_of(x: &Vec6) -> Soa {
        std::array::from_fn(|i| [x[i]; LANES])
    }

    #[test]
    fn twice_plus_is_the_fused_multiply_add_by_two() {
        // Against the fma itself, on values across the exponent range with both
        // signs, cancellation (a = -2 k) and rounding ties included.
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for _ in 0..200_000 {
            let (u, v) = (next(), next());
            // Finite values with exponents from 2^-600 to 2^600.
            let k = f64::from_bits((u & !(0x7ffu64 << 52)) | ((423 + u % 1200) << 52));
            let a = f64::from_bits((v & !(0x7ffu64 << 52)) | ((423 + v % 1200) << 52));
            for (k, a) in [(k, a), (k, -2.0 * k), (k, 2.0 * k * (1.0 + f64::EPSILON))] {
                assert_eq!(twice_plus(k, a).to_bits(), 2.0f64.mul_add(k, a).to_bits());
            }
        }
        // A tie (1 + eps / 2 rounds to even) and an exact cancellation.
        assert_eq!(twice_plus(f64::EPSILON / 4.0, 1.0), 1.0);
        assert_eq!(twice_plus(0.75, -1.5).to_bits(), 0.0f64.to_bits());
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // lane index into several arrays
    fn planar_feedback_gives_the_bits_of_the_full_product() {
        // Block-diagonal gains (zeros of both signs outside the blocks) about a
        // planar reference, the full and the planar kernel over two substeps, on
        // lanes that include the exact reference (z = vz = 0: sums of signed
        // zeros), exact zeros in single components, and lanes that become
        // non-finite (an infinite or NaN component, a huge state, a particle on the
        // Moon's centre): finite lanes agree to the bit, the others are non-finite
        // in both.
        let model = Cr3bp::new(0.012151);
        let m = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0);
        let mut seed = 0x853c_49e6_748f_ea9bu64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let mut uniform = move || (next() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0;
        let (mut finite, mut odd) = (0, 0);
        let h = 0.025 / 2.0;
        let mut st = Vec::new();
        for trial in 0..3000 {
            let mut gain = || {
                Mat36::from_fn(|i, j| {
                    let v = uniform();
                    if IN_BLOCK[i][j] {
                        3.0 * v
                    } else if v < 0.0 {
                        -0.0
                    } else {
                        0.0
                    }
                })
            };
            let (g0, g1) = (gain(), gain());
            interval_stages(&model, &m, &g0, &g1, 2, h, &mut st);
            assert_eq!(Feedback::for_stages(&st), Feedback::Planar);
            let mut x = block_of(&m);
            for l in 1..LANES {
                for i in 0..6 {
                    x[i][l] += 1e-3 * uniform();
                }
            }
            // Lane 0 on the reference; then a zero in one component.
            let c = trial % 6;
            x[c][1] = if trial % 2 == 0 { 0.0 } else { -0.0 };
            match trial % 5 {
                0 => x[c][7] = f64::INFINITY,
                1 => x[c][7] = f64::NAN,
                2 => x[c][7] = 1e200,
                3 => (x[0][7], x[1][7], x[2][7]) = (-model.mu, 0.0, 0.0),
                _ => {}
            }
            let kick: [[f64; LANES]; 3] =
                std::array::from_fn(|_| std::array::from_fn(|l| if l == 0 { 0.0 } else { 1e-6 }));
            let (mut full, mut planar) = (x, x);
            for s in &st {
                substep(
                    Dynamics::Nonlinear,
                    Feedback::Full,
                    model.mu,
                    s,
                    h,
                    &kick,
                    &kick,
                    &mut full,
                );
                substep(
                    Dynamics::Nonlinear,
                    Feedback::Planar,
                    model.mu,
                    s,
                    h,
                    &kick,
                    &kick,
                    &mut planar,
                );
            }
            for l in 0..LANES {
                let ok = |y: &Soa| (0..6).all(|i| y[i][l].is_finite());
                assert_eq!(ok(&full), ok(&planar), "trial {trial} lane {l}");
                if ok(&full) {
                    finite += 1;
                    for i in 0..6 {
                        assert_eq!(
                            full[i][l].to_bits(),
                            planar[i][l].to_bits(),
                            "trial {trial} lane {l} component {i}"
                        );
                    }
                } else {
                    odd += 1;
                }
            }
        }
        assert!(finite > 20_000 && odd > 1000, "{finite} finite, {odd} not");
        // Any nonzero coupling entry at any stage takes the full product.
        let mut coupled = st.clone();
        coupled[1].stages[2].k[2][3] = 1e-300;
        assert_eq!(Feedback::for_stages(&coupled), Feedback::Full);
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // lane index into several arrays
    fn the_linearized_substep_is_the_documented_linear_map_of_its_noise() {
        // Independent check of the noise terms: with the linearized drift a
        // substep is linear in the deviation from the reference, so from the
        // reference itself a kick g = [0; sigma dW] (lanes 0 to 2, one axis each)
        // and an area a (lanes 3 to 5) must come out as
        // (R + I) g / 2 + (h^2/12)(A' - A^2) G dW and (E + (h/2) A E) a, E = A [0; I3],
        // with R the RK4 propagator and A, A' built here from the model's Jacobian.
        let model = Cr3bp::new(0.012151);
        let m = Vec6::new(0.81, 0.02, 0.01, 0.01, 0.5, -0.02);
        let g0 = Mat36::from_fn(|i, j| 0.4 * ((i * 7 + j * 3) % 5) as f64 - 0.8);
        let g1 = Mat36::from_fn(|i, j| 0.3 * ((i * 5 + j * 2) % 7) as f64 - 0.9);
        let h = 0.025;
        let mut st = Vec::new();
        let end = interval_stages(&model, &m, &g0, &g1, 1, h, &mut st);
        let eps = 1e-6;
        let mut kick = [[0.0; LANES]; 3];
        let mut area = [[0.0; LANES]; 3];
        for a in 0..3 {
            kick[a][a] = 0.5 * eps;
            area[a][3 + a] = eps;
        }
        let mut x = block_of(&m);
        substep(
            Dynamics::Linearized,
            Feedback::Full,
            model.mu,
            &st[0],
            h,
            &kick,
            &area,
            &mut x,
        );
        let lm = linear_maps(&model, &st[0], h);
        let g3 = Mat63::from_fn(|i, j| if i == 3 + j { 1.0 } else { 0.0 });
        let second = lm.wg - (lm.r + Mat6::identity()) * g3 * 0.5;
        let area_second = lm.wa - lm.a_mid * g3;
        let (wg, wa) = (lm.wg, lm.wa);
        for c in 0..3 {
            for (lane, col, part) in [
                (c, wg.column(c) * eps, second.column(c) * eps),
                (3 + c, wa.column(c) * eps, area_second.column(c) * eps),
            ] {
                let got = Vec6::from_fn(|i, _| x[i][lane] - end[i]);
                let tol = 1e-9 * col.norm();
                assert!((got - col).norm() < tol, "lane {lane}: {got} against {col}");
                // The test sees the second-order terms: leaving them out misses.
                assert!(part.norm() > 100.0 * tol, "lane {lane}: {}", part.norm());
            }
        }
        // The noiseless lanes stay on the reference.
        for i in 0..6 {
            assert!((x[i][7] - end[i]).abs() < 1e-15);
        }
    }

    #[test]
    fn lane_drift_matches_the_model() {
        // Independent check: the block drift with zero gain against Cr3bp::drift,
        // and the linearized drift against f(m) + A(m)(x - m) built from the
        // closed-form Jacobian.
        let model = Cr3bp::new(0.012151);
        let m = Vec6::new(0.77819, 0.01, 0.002, 0.003, 0.55593, -0.001);
        let dx = Vec6::new(1e-3, -2e-3, 5e-4, 3e-3, -1e-3, 2e-3);
        let x = m + dx;
        let z = Mat36::zeros();
        let mut st = Vec::new();
        interval_stages(&model, &m, &z, &z, 1, 0.01, &mut st);
        let s = st[0].stages[0];
        let mut out = [[0.0; LANES]; 6];
        drift::<false, false>(model.mu, &s, &block_of(&x), &mut out);
        let f = model.drift(&x);
        let mut lin = [[0.0; LANES]; 6];
        drift::<true, false>(model.mu, &s, &block_of(&x), &mut lin);
        let fl = model.drift(&m) + model.jacobian(&m) * dx;
        for i in 0..6 {
            assert!((out[i][3] - f[i]).abs() < 1e-13, "nonlinear {i}");
            assert!((lin[i][5] - fl[i]).abs() < 1e-13, "linearized {i}");
        }
    }

    #[test]
    fn feedback_enters_the_velocity_rows() {
        let model = Cr3bp::new(0.012151);
        let m = Vec6::new(0.8, 0.0, 0.0, 0.0, 0.5, 0.0);
        let dx = Vec6::new(1e-3, 2e-3, -1e-3, 1e-3, 0.0, 4e-3);
        let g = Mat36::from_fn(|i, j| (i as f64 + 1.0) * 0.1 + j as f64 * 0.01);
        let mut st = Vec::new();
        interval_stages(&model, &m, &g, &g, 1, 0.01, &mut st);
        let mut with = [[0.0; LANES]; 6];
        let mut without = [[0.0; LANES]; 6];
        drift::<false, false>(model.mu, &st[0].stages[0], &block_of(&(m + dx)), &mut with);
        let s0 = Stage::new(&model, &m, &Mat36::zeros());
        drift::<false, false>(model.mu, &s0, &block_of(&(m + dx)), &mut without);
        let u = g * dx;
        for i in 0..3 {
            assert_eq!(with[i][0], without[i][0]);
            assert!((with[3 + i][0] - without[3 + i][0] - u[i]).abs() < 1e-15);
        }
    }

    #[test]
    fn noiseless_particle_on_the_reference_stays_on_it() {
        // With zero noise and x = mu the augmented RK4 makes x follow the reference
        // stage for stage: the deviation stays exactly zero (here to 1e-15).
        let model = Cr3bp::new(0.012151);
        let m = Vec6::new(0.77819, 0.0, 0.0, 0.0, 0.55593, 0.0);
        let g = Mat36::from_fn(|i, j| 0.3 * (i + j) as f64);
        let h = 0.025 / 8.0;
        let mut st = Vec::new();
        let end = interval_stages(&model, &m, &g, &g, 8, h, &mut st);
        let mut x = block_of(&m);
        for s in &st {
            substep(
                Dynamics::Nonlinear,
                Feedback::Full,
                model.mu,
                s,
                h,
                &[[0.0; LANES]; 3],
                &[[0.0; LANES]; 3],
                &mut x,
            );
        }
        for i in 0..6 {
            assert!((x[i][2] - end[i]).abs() < 1e-15);
        }
        // And the reference itself is a 4th-order solution: halving h changes the
        // end state by ~(1/16) of the (tiny) error; both agree to 1e-12.
        let mut st2 = Vec::new();
        let end2 = interval_stages(&model, &m, &g, &g, 16, h / 2.0, &mut st2);
        assert!((end - end2).norm() < 1e-12);
    }
}
