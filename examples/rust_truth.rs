//! A minimal truth simulator in Rust, written against `klguard-ipc` and nalgebra
//! only: it takes `klguard-truth`'s place in a run the way any simulator of yours
//! would, and gets every rule of the contract (claim, plan wait, token, ordering, end
//! marker, staying for a late monitor, the end of the run) from the crate.
//!
//! Run it with guidance and monitor started by hand on the same run id:
//!
//! ```sh
//! cargo run --release -p klguard-ipc --example rust_truth -- --run-id R --particles 1000
//! ```
//!
//! The dynamics are those of ipc/README.md section 9: particles from N(mean_0,
//! cov_0), `dx = [v; a(r, v) + K(t)(x - mu(t))] dt + [0; sigma_n dW]` with the CR3BP
//! acceleration, K(t) linear between node gains, mu(t) the reference restarted from
//! the plan's mean at every node; RK4 for the drift with half noise kicks around it;
//! a splitmix64 generator with Box-Muller deviates.

use std::time::{Duration, Instant};

use klguard_ipc::produce::Producer;
use klguard_ipc::session::{self, Linger};
use klguard_ipc::{Endpoint, Failure, NodeStats, PlanNode, Role, RunId};
use nalgebra::{SMatrix, SVector};

type V6 = SVector<f64, 6>;
type M6 = SMatrix<f64, 6, 6>;
type K36 = SMatrix<f64, 3, 6>;

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

/// splitmix64 with Box-Muller normal deviates.
struct Rng(u64, Option<f64>);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        if let Some(z) = self.1.take() {
            return z;
        }
        let (u, v) = (1.0 - self.next(), self.next());
        let r = (-2.0 * u.ln()).sqrt();
        self.1 = Some(r * (std::f64::consts::TAU * v).sin());
        r * (std::f64::consts::TAU * v).cos()
    }
}

/// CR3BP drift plus the feedback u = K (x - m).
fn drift(x: &V6, m: &V6, k: &K36, mu: f64) -> V6 {
    let (r1, r2) = (
        ((x[0] + mu).powi(2) + x[1] * x[1] + x[2] * x[2]).powf(1.5),
        ((x[0] - 1.0 + mu).powi(2) + x[1] * x[1] + x[2] * x[2]).powf(1.5),
    );
    let u = k * (x - m);
    V6::new(
        x[3],
        x[4],
        x[5],
        2.0 * x[4] + x[0] - (1.0 - mu) * (x[0] + mu) / r1 - mu * (x[0] - 1.0 + mu) / r2 + u[0],
        -2.0 * x[3] + x[1] - (1.0 - mu) * x[1] / r1 - mu * x[1] / r2 + u[1],
        -(1.0 - mu) * x[2] / r1 - mu * x[2] / r2 + u[2],
    )
}

fn rk4(x: &V6, m: &V6, ka: &K36, kb: &K36, kc: &K36, mu: f64, h: f64) -> V6 {
    let z = K36::zeros();
    let (m1, k1) = (drift(m, m, &z, mu), drift(x, m, ka, mu));
    let (mm, xm) = (m + m1 * (h / 2.0), x + k1 * (h / 2.0));
    let (m2, k2) = (drift(&mm, &mm, &z, mu), drift(&xm, &mm, kb, mu));
    let (mm, xm) = (m + m2 * (h / 2.0), x + k2 * (h / 2.0));
    let (m3, k3) = (drift(&mm, &mm, &z, mu), drift(&xm, &mm, kb, mu));
    let (mm, xm) = (m + m3 * h, x + k3 * h);
    let k4 = drift(&xm, &mm, kc, mu);
    x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0)
}

/// count, mean, unbiased covariance and the violation counts at node `n`.
fn stats(p: &[V6], n: &PlanNode, r_min: f64, particles: u64) -> NodeStats {
    let count = p.len() as f64;
    let mean = p.iter().fold(V6::zeros(), |a, x| a + x) / count;
    let cov = p
        .iter()
        .fold(M6::zeros(), |a, x| a + (x - mean) * (x - mean).transpose())
        / (count - 1.0);
    let rc = SVector::<f64, 3>::from_column_slice(&n.chaser[..3]);
    let towards = SVector::<f64, 3>::from_column_slice(&n.mean[..3]) - rc;
    let normal = towards / towards.norm();
    let mut m = NodeStats::zeroed();
    m.k = n.k;
    m.particles = particles;
    m.count = p.len() as u64;
    for x in p {
        let d = x.fixed_rows::<3>(0) - rc;
        m.violations_ball += u64::from(d.norm() <= r_min);
        m.violations_halfspace += u64::from(normal.dot(&d) < r_min);
    }
    m.mean.copy_from_slice(mean.as_slice());
    for i in 0..6 {
        for j in 0..6 {
            m.cov[6 * i + j] = 0.5 * (cov[(i, j)] + cov[(j, i)]);
        }
    }
    m
}

fn main() {
    klguard_ipc::init_iceoryx_logging();
    if let Err(e) = simulate() {
        eprintln!("rust_truth: error: {e}");
        std::process::exit(e.status.code());
    }
}

fn simulate() -> Result<(), Failure> {
    let usage = |what: &str| Failure::new(klguard_ipc::ExitStatus::Usage, what.to_string());
    let run: RunId = arg("--run-id")
        .ok_or_else(|| usage("--run-id R is required"))?
        .parse()
        .map_err(|e| usage(&format!("{e}")))?;
    let ep = Endpoint::new(&run, Role::Truth)?;
    let _claim = ep.claim()?;
    let events = ep.events()?;
    let (plan_sub, control) = (ep.plan_subscriber()?, ep.control_subscriber()?);
    let timeout = Duration::from_secs(60);
    let plan = session::wait_for_plan(&ep, &events, &plan_sub, None, timeout, |e| {
        eprintln!("rust_truth: plan refused: {e}")
    })?;
    let (h, nodes) = (&plan.header, &plan.nodes);
    let particles = arg("--particles")
        .and_then(|p| p.parse().ok())
        .unwrap_or(h.particles);
    let mut rng = Rng(
        arg("--seed").and_then(|s| s.parse().ok()).unwrap_or(h.seed),
        None,
    );
    let mut producer = Producer::new(&ep, &events, plan.identity.clone(), 1)?;
    let chol = M6::from_row_slice(&nodes[0].cov)
        .cholesky()
        .ok_or_else(|| usage("the plan's first covariance is not positive definite"))?;
    let mean0 = V6::from_column_slice(&nodes[0].mean);
    let mut p: Vec<V6> = (0..particles)
        .map(|_| mean0 + chol.l() * V6::from_fn(|_, _| rng.normal()))
        .collect();
    let t0 = Instant::now();
    for (k, n) in nodes.iter().enumerate() {
        if k > 0 {
            let prev = &nodes[k - 1];
            let steps = h.substeps.max(1);
            let dt = (n.t - prev.t) / steps as f64;
            let (g0, g1) = (
                K36::from_row_slice(&prev.gain),
                K36::from_row_slice(&n.gain),
            );
            let gain = |s: f64| g0 + (g1 - g0) * (s / steps as f64);
            let mut m = V6::from_column_slice(&prev.mean);
            for j in 0..steps {
                let (ka, kb, kc) = (gain(j as f64), gain(j as f64 + 0.5), gain(j as f64 + 1.0));
                for x in p.iter_mut() {
                    let kick = SVector::<f64, 3>::from_fn(|_, _| rng.normal())
                        * (0.5 * h.sigma_n * dt.sqrt());
                    let mut v = x.fixed_rows_mut::<3>(3);
                    v += kick;
                    *x = rk4(x, &m, &ka, &kb, &kc, h.mu, dt);
                    let mut v = x.fixed_rows_mut::<3>(3);
                    v += kick;
                }
                m = rk4(
                    &m,
                    &m,
                    &K36::zeros(),
                    &K36::zeros(),
                    &K36::zeros(),
                    h.mu,
                    dt,
                );
            }
        }
        p.retain(|x| x.iter().all(|v| v.is_finite()));
        if let Err(e) = producer.send_stats(stats(&p, n, h.keep_out_lu, particles)) {
            eprintln!("rust_truth: node {k}: {e}");
        }
    }
    producer.end(true, t0.elapsed().as_secs_f64())?;
    eprintln!("rust_truth: {} nodes published", producer.sent());
    let linger = Linger {
        timeout,
        monitor_seen: producer.delivered_any(),
    };
    session::wait_for_run_over(
        &ep,
        &events,
        &control,
        &plan.identity,
        linger,
        |woke| Ok(producer.redeliver(woke)?),
        |e| eprintln!("rust_truth: control message refused: {e}"),
    )?;
    Ok(())
}
