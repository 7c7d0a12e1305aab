//! The strong (pathwise) error of the Monte Carlo's step with and without the
//! noise terms beyond its kicks, measured independently of the engine: each
//! particle integrated one at a time (nalgebra, the same kick-drift-kick RK4 as
//! `src/montecarlo/sde.rs`; its step 4 left out, with the bridge area's
//! first-order terms only, or whole, written here from the model's Jacobian)
//! along a Brownian path drawn at 64 increments per interval, the coarser steps
//! taking its increments' sums and its exact areas; against 32 substeps of the
//! whole step, on the real plans of both paper scenarios. Prints per configuration the largest change of the nodes'
//! means and covariances (in standard errors of N particles) and the particles'
//! root-mean-square error (in planned standard deviations, worst node). `QUIET=1`
//! turns the noise off (the drift's own error, means in standard errors of 1e6).
//!
//! `cargo run --release --example mc_strong_order [-- N]` (default N = 2000)

use klguard::dynamics::Cr3bp;
use klguard::linalg::{Mat36, Mat6, Vec3, Vec6};
use klguard::scenario::Scenario;
use klguard::steering::planner::plan_with;
use klguard::steering::sdp::SdpOptions;

fn closed(model: &Cr3bp, x: &Vec6, m: &Vec6, k: &Mat36) -> Vec6 {
    let mut f = model.drift(x);
    let u = k * (x - m);
    for i in 0..3 {
        f[3 + i] += u[i];
    }
    f
}

struct Rng(u64);
impl Rng {
    fn u(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn n(&mut self) -> f64 {
        let (a, b) = (self.u(), self.u());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    }
}

const FINE: usize = 64;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(2000);
    for (name, text) in [
        ("5e-6", include_str!("../scenarios/paper-sigma5e-6.toml")),
        ("1e-6", include_str!("../scenarios/paper-sigma1e-6.toml")),
    ] {
        let sc = Scenario::from_toml(text, name).unwrap();
        let (plan, _, _) = plan_with(&sc, &SdpOptions::default()).unwrap();
        let model = Cr3bp::new(plan.mu);
        let sig = if std::env::var("QUIET").is_ok() {
            0.0
        } else {
            plan.sigma_n
        };
        let l0 = plan.nodes[0].cov.cholesky().unwrap().l();
        // configs: (substeps, step 4: 0 none, 1 the area's first-order terms, 2 whole)
        let cfgs: [(usize, u8); 7] = [(32, 2), (4, 0), (2, 1), (4, 1), (1, 2), (2, 2), (4, 2)];
        let nn = plan.nodes.len();
        // per config, per node: sum x, sum xx^T
        let mut sums = vec![vec![(Vec6::zeros(), klguard::linalg::Mat6::zeros()); nn]; cfgs.len()];
        let mut errs = vec![vec![0.0f64; nn]; cfgs.len()];
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        for _p in 0..n {
            let z = Vec6::from_fn(|_, _| rng.n());
            let x0 = plan.nodes[0].mean + l0 * z;
            let mut xs = vec![x0; cfgs.len()];
            for c in 0..cfgs.len() {
                let d = xs[c] - plan.nodes[0].mean;
                sums[c][0].0 += d;
                sums[c][0].1 += d * d.transpose();
            }
            for k in 0..nn - 1 {
                let (a, b) = (&plan.nodes[k], &plan.nodes[k + 1]);
                let dt = b.t - a.t;
                let hf = dt / FINE as f64;
                // fine Brownian path W at FINE+1 points, per axis
                let mut w = vec![Vec3::zeros(); FINE + 1];
                for j in 0..FINE {
                    w[j + 1] = w[j] + Vec3::from_fn(|_, _| rng.n() * hf.sqrt());
                }
                // integral of W from 0 to j*hf (trapezoid of the piecewise linear path)
                let mut iw = vec![Vec3::zeros(); FINE + 1];
                for j in 0..FINE {
                    iw[j + 1] = iw[j] + (w[j] + w[j + 1]) * (0.5 * hf);
                }
                let gk = |th: f64| a.gain + (b.gain - a.gain) * th;
                for (c, &(s, o15)) in cfgs.iter().enumerate() {
                    let x = &mut xs[c];
                    let h = dt / s as f64;
                    let m_per = FINE / s;
                    let mut m = a.mean;
                    for j in 0..s {
                        let (j0, j1) = (j * m_per, (j + 1) * m_per);
                        let dw = w[j1] - w[j0];
                        // bridge area: int_{t0}^{t1} (W - W(t0)) ds - h dW / 2
                        let area = (iw[j1] - iw[j0]) - w[j0] * h - dw * (0.5 * h);
                        for i in 0..3 {
                            x[3 + i] += 0.5 * sig * dw[i];
                        }
                        let t0 = j as f64 / s as f64;
                        let tm = (j as f64 + 0.5) / s as f64;
                        let t1 = (j as f64 + 1.0) / s as f64;
                        let km1 = model.drift(&m);
                        let k1 = closed(&model, x, &m, &gk(t0));
                        let m2 = m + km1 * (0.5 * h);
                        let x2 = *x + k1 * (0.5 * h);
                        let km2 = model.drift(&m2);
                        let k2 = closed(&model, &x2, &m2, &gk(tm));
                        let m3 = m + km2 * (0.5 * h);
                        let x3 = *x + k2 * (0.5 * h);
                        let km3 = model.drift(&m3);
                        let k3 = closed(&model, &x3, &m3, &gk(tm));
                        let m4 = m + km3 * h;
                        let x4 = *x + k3 * h;
                        let km4 = model.drift(&m4);
                        let k4 = closed(&model, &x4, &m4, &gk(t1));
                        m += (km1 + (km2 + km3) * 2.0 + km4) * (h / 6.0);
                        *x += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
                        for i in 0..3 {
                            x[3 + i] += 0.5 * sig * dw[i];
                        }
                        if o15 > 0 {
                            // A at mid-substep: the Jacobian at the reference plus
                            // the gain; A' from the gain's rate (linear in time).
                            let mut a6 = model.jacobian(&m2);
                            let mut rate = Mat6::zeros();
                            let kv = gk(tm);
                            for r in 0..3 {
                                for c in 0..6 {
                                    a6[(3 + r, c)] += kv[(r, c)];
                                    rate[(3 + r, c)] = (b.gain[(r, c)] - a.gain[(r, c)]) / dt;
                                }
                            }
                            let g = |v: Vec3| Vec6::new(0.0, 0.0, 0.0, v[0], v[1], v[2]);
                            let (ga, gw) = (g(area * sig), g(dw * sig));
                            *x += a6 * ga;
                            if o15 > 1 {
                                *x += a6 * (a6 * ga) * (0.5 * h)
                                    + (rate - a6 * a6) * gw * (h * h / 12.0);
                            }
                        }
                    }
                    let d = *x - b.mean;
                    sums[c][k + 1].0 += d;
                    sums[c][k + 1].1 += d * d.transpose();
                }
                for c in 1..cfgs.len() {
                    let e = xs[c] - xs[0];
                    let mut q = 0.0;
                    for i in 0..6 {
                        q += (e[i] * e[i]) / b.cov[(i, i)];
                    }
                    errs[c][k + 1] += q;
                }
            }
        }
        for (c, &(s, o15)) in cfgs.iter().enumerate().skip(1) {
            let (mut zm, mut zc, mut pe) = (0.0f64, 0.0f64, 0.0f64);
            for k in 1..nn {
                let nf = n as f64;
                let (ma, pa) = (sums[c][k].0 / nf, sums[c][k].1 / nf);
                let (mb, pb) = (sums[0][k].0 / nf, sums[0][k].1 / nf);
                let cb = pb - mb * mb.transpose();
                let ca = pa - ma * ma.transpose();
                for i in 0..6 {
                    let se = (cb[(i, i)] / nf).sqrt();
                    zm = zm.max((ma[i] - mb[i]).abs() / se);
                    for j in 0..6 {
                        let sec = ((cb[(i, i)] * cb[(j, j)] + cb[(i, j)] * cb[(i, j)]) / nf).sqrt();
                        zc = zc.max((ca[(i, j)] - cb[(i, j)]).abs() / sec);
                    }
                }
                pe = pe.max((errs[c][k] / nf / 6.0).sqrt());
            }
            // Without noise the means' change is a bias: in standard errors of 1e6.
            let quiet = if sig == 0.0 {
                format!(
                    " (means {:.4} SE at N = 1e6)",
                    zm * (1e6f64 / n as f64).sqrt()
                )
            } else {
                String::new()
            };
            println!(
                "{name} s={s} {}: against 32 substeps of the whole step, means {:.2} %, cov {:.2} % of SE (N = {n}){quiet}; paths {:.2e} sd (rms)",
                ["kicks only", "with the area", "whole step"][o15 as usize],
                100.0 * zm,
                100.0 * zc,
                pe
            );
        }
    }
}
