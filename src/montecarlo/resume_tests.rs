//! Tests of a run through a schedule of plans (a re-plan's resume): against the
//! uninterrupted run with the same gains, bit for bit, whatever the thread count;
//! nodes before the re-plan untouched; and, under the linearized dynamics, the
//! second moments after it against the closed-loop covariance propagated from the
//! measured state (`steering::closed_loop`), within sampling error.

use super::engine::{run, run_schedule, McConfig, NodeReport, Segment};
use super::sde::Dynamics;
use crate::linalg::{Mat6, Vec3};
use crate::scenario::{PaperCase, Scenario};
use crate::steering::planner::{assemble_plan, plan_with};
use crate::steering::replan::tail;
use crate::steering::sdp::{self, SdpOptions};
use crate::steering::{closed_loop, Plan, Reference};

fn coarse() -> (Scenario, Plan, Reference) {
    let mut s = Scenario::paper(PaperCase::Sigma5e6);
    s.set_nodes(40);
    let (plan, r, _) = plan_with(&s, &SdpOptions::default()).unwrap();
    (s, plan, r)
}

fn positions(r: &Reference) -> Vec<Vec3> {
    r.chaser
        .iter()
        .map(|c| Vec3::new(c[0], c[1], c[2]))
        .collect()
}

fn reports(
    segments: &[Segment],
    from: usize,
    chaser: &[Vec3],
    r_min: f64,
    cfg: &McConfig,
    threads: usize,
) -> Vec<NodeReport> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let mut out = Vec::new();
    let mut progress = Vec::new();
    pool.install(|| {
        run_schedule(
            segments,
            from,
            chaser,
            r_min,
            cfg,
            |r| out.push(r),
            |d, t| progress.push((d, t)),
        )
    })
    .unwrap();
    let n = segments[0].plan.nodes.len();
    assert_eq!(progress.last(), Some(&(n - from, n - from)));
    assert!(out.iter().enumerate().all(|(i, r)| r.stats.k == from + i));
    out
}

/// The tail of `plan` from node `f` as a re-plan's plan (nodes k = f..N-1), with the
/// SDP's gains steering from `p_f` to `pn`.
fn replanned(r: &Reference, f: usize, p_f: &Mat6, pn: &Mat6) -> Plan {
    let t = tail(r, f);
    let sol = sdp::solve(&t.intervals, p_f, pn, &SdpOptions::default()).unwrap();
    let mut p = assemble_plan(&t, &sol);
    for nd in &mut p.nodes {
        nd.k += f;
    }
    p
}

#[test]
fn a_schedule_of_the_same_gains_is_the_uninterrupted_run() {
    let (s, plan, r) = coarse();
    let c = positions(&r);
    let mut cfg = McConfig::new(1000, 77);
    cfg.substeps = 2;
    cfg.cloud_cap = 50;
    cfg.snapshot_nodes = vec![3, 25];
    let f = 17;
    let mut same = plan.clone();
    same.nodes.drain(..f);
    let whole = reports(
        &[Segment {
            first: 0,
            plan: &plan,
        }],
        0,
        &c,
        s.keep_out_lu(),
        &cfg,
        2,
    );
    let segments = [
        Segment {
            first: 0,
            plan: &plan,
        },
        Segment {
            first: f,
            plan: &same,
        },
    ];
    for threads in [1, 2] {
        let resumed = reports(&segments, f, &c, s.keep_out_lu(), &cfg, threads);
        assert_eq!(resumed.len(), 40 - f);
        assert_eq!(resumed[..], whole[f..], "threads {threads}");
    }
    let all = reports(&segments, 0, &c, s.keep_out_lu(), &cfg, 1);
    assert_eq!(all, whole);
    // And `run` is the one-segment schedule.
    let mut direct = Vec::new();
    run(
        &plan,
        &c,
        s.keep_out_lu(),
        &cfg,
        |r| direct.push(r),
        |_, _| {},
    )
    .unwrap();
    assert_eq!(direct, whole);
}

#[test]
fn a_replan_changes_the_run_from_its_first_node_on_only() {
    let (s, plan, r) = coarse();
    let c = positions(&r);
    let mut cfg = McConfig::new(2000, 5);
    cfg.substeps = 2;
    let f = 12;
    let whole = reports(
        &[Segment {
            first: 0,
            plan: &plan,
        }],
        0,
        &c,
        s.keep_out_lu(),
        &cfg,
        2,
    );
    let st = &whole[f].stats;
    let d = st.mean - r.means[f];
    let tail_plan = replanned(&r, f, &(st.cov + d * d.transpose()), &(s.pn() * 0.25));
    let segments = [
        Segment {
            first: 0,
            plan: &plan,
        },
        Segment {
            first: f,
            plan: &tail_plan,
        },
    ];
    let one = reports(&segments, 0, &c, s.keep_out_lu(), &cfg, 1);
    let two = reports(&segments, 0, &c, s.keep_out_lu(), &cfg, 2);
    assert_eq!(one, two, "thread count");
    assert_eq!(one[..f], whole[..f], "nodes before the re-plan");
    // Node f: the same particles, measured against the re-plan's P_f (another
    // fixed-point scale: the moments agree to the quantum, 2^-28 of a sigma).
    let (a, b) = (&one[f].stats, &whole[f].stats);
    assert_eq!((a.count, a.violations_ball), (b.count, b.violations_ball));
    for i in 0..6 {
        let sd = b.cov[(i, i)].sqrt();
        assert!((a.mean[i] - b.mean[i]).abs() <= 1e-7 * sd, "mean {i}");
        for j in 0..6 {
            let sj = b.cov[(j, j)].sqrt();
            assert!(
                (a.cov[(i, j)] - b.cov[(i, j)]).abs() <= 1e-7 * sd * sj,
                "cov {i} {j}"
            );
        }
    }
    // After it, the new gains: the final spread is a quarter of the old target's.
    let (na, nb) = (&one[39].stats, &whole[39].stats);
    for i in 0..6 {
        let ratio = na.cov[(i, i)] / nb.cov[(i, i)];
        assert!((0.15..0.4).contains(&ratio), "axis {i}: {ratio}");
    }
}

/// Under the linearized dynamics the deviation from the reference obeys a linear
/// recursion, so from the particles' second moment M_f at node f the closed-loop
/// covariance ODE of the re-plan's gains gives the expected second moment at every
/// later node: the resumed run meets it within sampling error.
#[test]
fn a_resumed_linearized_run_follows_the_closed_loop_covariance_of_the_replan() {
    let (s, plan, r) = coarse();
    let c = positions(&r);
    let n = 8000usize;
    let mut cfg = McConfig::new(n, 99);
    cfg.substeps = 8;
    cfg.dynamics = Dynamics::Linearized;
    let f = 15;
    let before = reports(
        &[Segment {
            first: 0,
            plan: &plan,
        }],
        0,
        &c,
        s.keep_out_lu(),
        &cfg,
        2,
    );
    let st = &before[f].stats;
    let d = st.mean - r.means[f];
    // The particles' own second moment about the reference (biased divisor).
    let m_f = st.cov * ((n as f64 - 1.0) / n as f64) + d * d.transpose();
    let tail_plan = replanned(&r, f, &m_f, &(s.pn() * 0.25));
    let segments = [
        Segment {
            first: 0,
            plan: &plan,
        },
        Segment {
            first: f,
            plan: &tail_plan,
        },
    ];
    let after = reports(&segments, f, &c, s.keep_out_lu(), &cfg, 2);
    let mut local = tail_plan.clone();
    for (i, nd) in local.nodes.iter_mut().enumerate() {
        nd.k = i;
    }
    let causal = closed_loop::covariances(&local, 32).unwrap();
    let mut z = 0.0f64;
    let mut moved = 0.0f64;
    for (i, rep) in after.iter().enumerate().skip(1) {
        let k = f + i;
        let st = &rep.stats;
        let d = st.mean - r.means[k];
        let m = st.cov * ((n as f64 - 1.0) / n as f64) + d * d.transpose();
        let p = causal[i];
        for a in 0..6 {
            for b in 0..6 {
                let se = ((p[(a, a)] * p[(b, b)] + p[(a, b)] * p[(a, b)]) / n as f64).sqrt();
                z = z.max((m[(a, b)] - p[(a, b)]).abs() / se);
                let old = plan.nodes[k].cov;
                moved = moved.max((old[(a, b)] - p[(a, b)]).abs() / se);
            }
        }
    }
    eprintln!("resumed linearized run vs closed loop: {z} SE (old plan {moved} SE away)");
    // 24 nodes x 36 entries, correlated: 5 SE is rare for any of them.
    assert!(z < 5.0, "{z} SE");
    // The test can tell the gains apart: the old plan's covariances are far off.
    assert!(moved > 50.0, "{moved}");
}
