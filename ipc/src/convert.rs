//! Conversions between the klguard library's types (`steering::Plan`,
//! `montecarlo::NodeStats`, `verdict::Verdict`) and the contract's fixed-layout
//! messages (feature `convert`). Lossless for every number that travels; matrices
//! row-major.

use klguard::linalg::{rowmajor, Mat6, Vec6};
use klguard::montecarlo::{NodeStats, NodeSums};
use klguard::scenario::Scenario;
use klguard::steering::{OrbitSummary, Plan, PlanNode, PlanStatus, SdpSummary};
use klguard::units::Units;
use klguard::verdict::{Flag, Verdict};

use crate::error::ContractError;
use crate::messages::{self as msg, fixed_text, text_of, MAX_GAMMAS};
use crate::runid::RunIdentity;

fn refuse(field: &str, reason: String) -> ContractError {
    ContractError::new(None, field, reason)
}

/// Most particle positions per snapshot (enough for a figure).
pub const SNAPSHOT_CAP: u64 = 2000;

/// What the truth side may be told to do, beyond the plan itself.
#[derive(Debug, Clone, Copy)]
pub struct Suggestions {
    pub particles: u64,
    pub seed: u64,
    pub substeps: u64,
}

fn arr<const N: usize>(v: &[f64]) -> [f64; N] {
    let mut a = [0.0; N];
    a.copy_from_slice(&v[..N]);
    a
}

/// The plan as messages: header and one `PlanNode` per node, with the chaser state
/// (position, velocity) at each node.
pub fn plan_to_messages(
    run: &RunIdentity,
    scenario: &Scenario,
    plan: &Plan,
    chaser: &[[f64; 6]],
    sugg: Suggestions,
    plan_seconds: f64,
) -> Result<(msg::PlanHeader, Vec<msg::PlanNode>), ContractError> {
    if chaser.len() != plan.nodes.len() {
        return Err(refuse(
            "chaser",
            format!(
                "the chaser has {} states for {} plan nodes",
                chaser.len(),
                plan.nodes.len()
            ),
        ));
    }
    let gammas = &scenario.risk.gammas;
    if gammas.is_empty() || gammas.len() > MAX_GAMMAS {
        return Err(refuse(
            "risk.gammas",
            format!(
                "{} gammas: the contract carries 1 to {MAX_GAMMAS}",
                gammas.len()
            ),
        ));
    }
    let mut h = msg::PlanHeader::zeroed();
    h.run_id = run.id.to_bytes();
    h.run_token = run.token.get();
    h.plan_version = run.plan_version;
    h.scenario_digest = scenario.digest();
    h.node_count = plan.nodes.len() as u64;
    h.gamma_count = gammas.len() as u64;
    h.gammas[..gammas.len()].copy_from_slice(gammas);
    h.mu = plan.mu;
    h.sigma_n = plan.sigma_n;
    h.lu_km = plan.units.lu_km;
    h.tu_s = plan.units.tu_s;
    h.vu_km_s = plan.units.vu_km_s;
    h.keep_out_lu = scenario.keep_out_lu();
    h.tolerance = scenario.risk.tolerance;
    h.r0 = scenario.risk.r0;
    h.particles = sugg.particles;
    h.seed = sugg.seed;
    h.substeps = sugg.substeps;
    let o = &plan.orbit;
    h.orbit_x0 = o.x0;
    h.orbit_vy0 = o.vy0;
    h.orbit_period_tu = o.period_tu;
    h.orbit_closure_error_uncorrected = o.closure_error_uncorrected;
    h.orbit_closure_error = o.closure_error;
    h.orbit_jacobi = o.jacobi;
    let s = &plan.sdp;
    h.sdp_status = fixed_text(s.status.as_str());
    h.sdp_iterations = s.iterations as u64;
    h.sdp_objective = s.objective;
    h.sdp_relaxation_gap = s.relaxation_gap;
    h.sdp_recursion_consistency = s.recursion_consistency;
    h.sdp_solve_seconds = s.solve_seconds;
    h.plan_seconds = plan_seconds;
    let snaps = &scenario.montecarlo.snapshot_nodes;
    if snaps.len() > msg::MAX_SNAPSHOTS {
        return Err(refuse(
            "montecarlo.snapshot_nodes",
            format!(
                "{} nodes: the contract carries at most {}",
                snaps.len(),
                msg::MAX_SNAPSHOTS
            ),
        ));
    }
    let mut sorted = snaps.clone();
    sorted.sort_unstable();
    sorted.dedup();
    h.snapshot_count = sorted.len() as u64;
    for (o, k) in h.snapshot_nodes.iter_mut().zip(&sorted) {
        *o = *k as u64;
    }
    h.snapshot_cap = SNAPSHOT_CAP;
    let nodes = plan
        .nodes
        .iter()
        .zip(chaser)
        .map(|(n, c)| {
            let mut m = msg::PlanNode::zeroed();
            m.run_id = h.run_id;
            m.run_token = h.run_token;
            m.plan_version = h.plan_version;
            m.k = n.k as u64;
            m.t = n.t;
            m.mean = arr(n.mean.as_slice());
            m.cov = arr(&rowmajor::to_vec(&n.cov));
            m.gain = arr(&rowmajor::to_vec(&n.gain));
            m.chaser = *c;
            m
        })
        .collect();
    Ok((h, nodes))
}

/// The plan back from (validated) messages, with the chaser states.
pub fn plan_from_messages(h: &msg::PlanHeader, nodes: &[msg::PlanNode]) -> (Plan, Vec<[f64; 6]>) {
    let plan = Plan {
        units: Units {
            lu_km: h.lu_km,
            tu_s: h.tu_s,
            vu_km_s: h.vu_km_s,
        },
        mu: h.mu,
        sigma_n: h.sigma_n,
        orbit: OrbitSummary {
            x0: h.orbit_x0,
            vy0: h.orbit_vy0,
            period_tu: h.orbit_period_tu,
            closure_error_uncorrected: h.orbit_closure_error_uncorrected,
            closure_error: h.orbit_closure_error,
            jacobi: h.orbit_jacobi,
        },
        sdp: SdpSummary {
            // check_plan accepts only a solved plan's status.
            status: PlanStatus::from_name(&text_of(&h.sdp_status)).unwrap_or(PlanStatus::Solved),
            iterations: h.sdp_iterations as u32,
            objective: h.sdp_objective,
            relaxation_gap: h.sdp_relaxation_gap,
            recursion_consistency: h.sdp_recursion_consistency,
            solve_seconds: h.sdp_solve_seconds,
            p_sensitivity: None,
            p_sensitivity_skipped: None,
        },
        nodes: nodes
            .iter()
            .map(|m| PlanNode {
                k: m.k as usize,
                t: m.t,
                mean: Vec6::from_column_slice(&m.mean),
                cov: rowmajor::from_slice::<6, 6>(&m.cov).expect("36 numbers"),
                gain: rowmajor::from_slice::<3, 6>(&m.gain).expect("18 numbers"),
            })
            .collect(),
        chaser: nodes.iter().map(|m| Vec6::from(m.chaser)).collect(),
    };
    let chaser = nodes.iter().map(|m| m.chaser).collect();
    (plan, chaser)
}

/// Library statistics to the wire.
pub fn stats_to_message(
    run: &RunIdentity,
    producer: u64,
    particles: u64,
    s: &NodeStats,
) -> msg::NodeStats {
    let mut m = msg::NodeStats::zeroed();
    m.run_id = run.id.to_bytes();
    m.run_token = run.token.get();
    m.plan_version = run.plan_version;
    m.producer_id = producer;
    m.k = s.k as u64;
    m.particles = particles;
    m.count = s.count;
    m.violations_ball = s.violations_ball;
    m.violations_halfspace = s.violations_halfspace;
    m.mean = arr(s.mean.as_slice());
    m.cov = arr(&rowmajor::to_vec(&s.cov));
    m
}

/// Wire statistics (validated) to the library's type.
pub fn stats_from_message(m: &msg::NodeStats) -> NodeStats {
    NodeStats {
        k: m.k as usize,
        count: m.count,
        mean: Vec6::from_column_slice(&m.mean),
        cov: rowmajor::from_slice::<6, 6>(&m.cov).unwrap_or_else(Mat6::zeros),
        violations_ball: m.violations_ball,
        violations_halfspace: m.violations_halfspace,
    }
}

/// One shard's exact sums at a node to the wire (`shard` of a run of `particles`, its
/// range `range`).
pub fn sums_to_message(
    run: &RunIdentity,
    producer: u64,
    shard: crate::shard::ShardOf,
    particles: u64,
    s: &NodeSums,
) -> msg::ShardSums {
    let r = shard.range(particles);
    let mut m = msg::ShardSums::zeroed();
    m.run_id = run.id.to_bytes();
    m.run_token = run.token.get();
    m.plan_version = run.plan_version;
    m.producer_id = producer;
    m.k = s.k as u64;
    m.shard = shard.index;
    m.shard_count = shard.count;
    (m.first, m.end) = (r.start, r.end);
    m.particles = particles;
    m.count = s.count;
    m.diverged = s.diverged;
    m.violations_ball = s.violations_ball;
    m.violations_halfspace = s.violations_halfspace;
    m.frac_bits = msg::SUMS_FRAC_BITS;
    m.center = arr(s.center.as_slice());
    m.scale = s.scale;
    for (i, v) in s.sum.iter().enumerate() {
        m.sum[2 * i..2 * i + 2].copy_from_slice(&msg::i128_words(*v));
    }
    for (p, v) in s.sum_outer.iter().enumerate() {
        m.sum_outer[2 * p..2 * p + 2].copy_from_slice(&msg::i128_words(*v));
    }
    m
}

/// Wire sums (validated) to the library's type, checked against the plan's node:
/// the deviations must be centred on its mean and scaled by its standard deviations
/// (the same bits the library computes), or the shard worked on another plan.
pub fn sums_from_message(m: &msg::ShardSums, node: &PlanNode) -> Result<NodeSums, ContractError> {
    let k = Some(m.k);
    let scale: [f64; 6] = std::array::from_fn(|i| node.cov[(i, i)].sqrt());
    if let Some(i) = (0..6).find(|&i| m.center[i].to_bits() != node.mean[i].to_bits()) {
        return Err(ContractError::new(
            k,
            format!("center[{i}]"),
            format!(
                "{:e} is not the plan's mean {:e}",
                m.center[i], node.mean[i]
            ),
        ));
    }
    if let Some(i) = (0..6).find(|&i| m.scale[i].to_bits() != scale[i].to_bits()) {
        return Err(ContractError::new(
            k,
            format!("scale[{i}]"),
            format!(
                "{:e} is not the plan's standard deviation {:e}",
                m.scale[i], scale[i]
            ),
        ));
    }
    let mut s = NodeSums::empty(m.k as usize, node.mean, scale);
    s.count = m.count;
    s.diverged = m.diverged;
    s.violations_ball = m.violations_ball;
    s.violations_halfspace = m.violations_halfspace;
    for (i, v) in s.sum.iter_mut().enumerate() {
        *v = msg::i128_of_words([m.sum[2 * i], m.sum[2 * i + 1]]);
    }
    for (p, v) in s.sum_outer.iter_mut().enumerate() {
        *v = msg::i128_of_words([m.sum_outer[2 * p], m.sum_outer[2 * p + 1]]);
    }
    Ok(s)
}

/// Every shard's sums of one node merged exactly, then the moments of the merge:
/// the statistics an unsharded run computes, bit for bit.
pub fn merged_stats(parts: &[msg::ShardSums], node: &PlanNode) -> Result<NodeStats, ContractError> {
    let k = parts.first().map(|p| p.k);
    let mut total: Option<NodeSums> = None;
    for p in parts {
        let s = sums_from_message(p, node)?;
        match &mut total {
            None => total = Some(s),
            Some(t) => t
                .merge(&s)
                .map_err(|e| ContractError::new(k, "shard", e.to_string()))?,
        }
    }
    let total = total.ok_or_else(|| ContractError::new(k, "shard", "no shard sums"))?;
    total.stats().map_err(|e| {
        ContractError::new(
            k,
            "count",
            format!("the merged shards give no moments: {e}"),
        )
    })
}

fn per_gamma(v: &[f64]) -> [f64; MAX_GAMMAS] {
    let mut a = [0.0; MAX_GAMMAS];
    for (o, x) in a.iter_mut().zip(v) {
        *o = *x;
    }
    a
}

/// A verdict to the wire (lambda* = +inf where the library says None; the fields
/// the library's verdict does not have are NaN: unavailable).
pub fn verdict_to_message(run: &RunIdentity, v: &Verdict) -> msg::Verdict {
    let mut m = msg::Verdict::zeroed();
    m.run_id = run.id.to_bytes();
    m.run_token = run.token.get();
    m.plan_version = run.plan_version;
    m.k = v.k as u64;
    m.t = v.t_tu;
    m.gamma_count = v.kld_bound.len().min(MAX_GAMMAS) as u64;
    m.flags = Flag::bits(&v.flags);
    m.kld_bound = per_gamma(&v.kld_bound);
    m.kld_bound_fine = per_gamma(&v.kld_bound_fine);
    m.kld_surrogate = v.kld_surrogate;
    m.kld_floor = v.kld_floor;
    m.kld_threshold = v.kld_threshold;
    // Unavailable (no cloud, or a refused one) travels as NaN.
    let or_nan = |x: Option<f64>| x.unwrap_or(f64::NAN);
    m.kld_nongaussian = or_nan(v.kld_nongaussian);
    m.kld_nongaussian_se = or_nan(v.kld_nongaussian_se);
    m.kld_truth_estimate = or_nan(v.kld_truth_estimate);
    m.kld_truth_estimate_se = or_nan(v.kld_truth_estimate_se);
    m.risk_nominal_halfspace = v.risk_nominal_halfspace;
    m.risk_nominal_ball = v.risk_nominal_ball;
    m.risk_surrogate_ball = v.risk_surrogate_ball;
    m.risk_empirical = v.risk_empirical;
    m.risk_empirical_ci = v.risk_empirical_ci;
    m.risk_bound_ball = per_gamma(&v.risk_bound_ball);
    // No finite minimizer (lambda* infinite) travels as +inf.
    let lam =
        |l: &[Option<f64>]| -> Vec<f64> { l.iter().map(|l| l.unwrap_or(f64::INFINITY)).collect() };
    m.lambda_star_ball = per_gamma(&lam(&v.lambda_star_ball));
    m.risk_bound_halfspace = per_gamma(&v.risk_bound_halfspace);
    m.lambda_star_halfspace = per_gamma(&lam(&v.lambda_star_halfspace));
    m
}

/// A verdict from the wire, for a consumer's decisions (a re-plan's trigger): NaN
/// back to None, +inf lambda* to None, the flags from their bits; `gammas` entries
/// per gamma. The text fields (not on the wire) are None.
pub fn verdict_from_message(m: &msg::Verdict) -> Verdict {
    let g = (m.gamma_count as usize).min(MAX_GAMMAS);
    let opt = |x: f64| (!x.is_nan()).then_some(x);
    let lam = |l: &[f64]| -> Vec<Option<f64>> {
        l[..g].iter().map(|&x| x.is_finite().then_some(x)).collect()
    };
    Verdict {
        k: m.k as usize,
        t_tu: m.t,
        kld_bound: m.kld_bound[..g].to_vec(),
        kld_bound_fine: m.kld_bound_fine[..g].to_vec(),
        kld_surrogate: m.kld_surrogate,
        kld_floor: m.kld_floor,
        kld_threshold: m.kld_threshold,
        kld_nongaussian: opt(m.kld_nongaussian),
        kld_nongaussian_se: opt(m.kld_nongaussian_se),
        kld_truth_estimate: opt(m.kld_truth_estimate),
        kld_truth_estimate_se: opt(m.kld_truth_estimate_se),
        kld_nongaussian_error: None,
        kld_nongaussian_calibration: None,
        risk_nominal_halfspace: m.risk_nominal_halfspace,
        risk_nominal_ball: m.risk_nominal_ball,
        risk_surrogate_ball: m.risk_surrogate_ball,
        risk_empirical: m.risk_empirical,
        risk_empirical_ci: m.risk_empirical_ci,
        risk_bound_ball: m.risk_bound_ball[..g].to_vec(),
        lambda_star_ball: lam(&m.lambda_star_ball),
        risk_bound_halfspace: m.risk_bound_halfspace[..g].to_vec(),
        lambda_star_halfspace: lam(&m.lambda_star_halfspace),
        flags: Flag::ALL
            .into_iter()
            .filter(|f| m.flags & f.bit() != 0)
            .collect(),
        plan_version: m.plan_version as usize,
        replan: None,
    }
}

/// A re-plan as messages (ipc/README.md section 13): the header of the run's
/// `node_count` nodes with the re-plan's version (`run.plan_version`) and its
/// restarted relative entropy `r0`, and the nodes f..N-1 of `tail` (node i has
/// k = f + i) with the chaser states at them.
#[allow(clippy::too_many_arguments)]
pub fn replan_to_messages(
    run: &RunIdentity,
    scenario: &Scenario,
    tail: &Plan,
    r0: f64,
    node_count: u64,
    chaser: &[[f64; 6]],
    sugg: Suggestions,
    plan_seconds: f64,
) -> Result<(msg::PlanHeader, Vec<msg::PlanNode>), ContractError> {
    let (mut h, nodes) = plan_to_messages(run, scenario, tail, chaser, sugg, plan_seconds)?;
    h.node_count = node_count;
    h.r0 = r0;
    Ok((h, nodes))
}

/// A refused message as the report lists it.
pub fn rejection(r: &crate::assemble::Rejection) -> klguard::report::Rejection {
    klguard::report::Rejection {
        message: r.message.name().to_string(),
        k: r.error.k,
        field: r.error.field.clone(),
        reason: r.error.reason.clone(),
    }
}

/// A refusal of the library's evaluation of a (valid) message, for the report.
pub fn evaluation_refused(k: u64, e: &klguard::error::Error) -> ContractError {
    ContractError::new(
        Some(k),
        "stats",
        format!("the monitor cannot evaluate it: {e}"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::flag_bits;
    use klguard::linalg::Mat36;

    use crate::runid::{RunId, RunToken};

    const PAPER: &str = include_str!("../../scenarios/paper-sigma5e-6.toml");

    /// A scenario may ask for no more re-plans than the contract takes up.
    #[test]
    fn the_scenarios_replan_limit_is_the_contracts() {
        assert_eq!(
            klguard::scenario::MAX_REPLANS as u64,
            crate::versions::MAX_REPLANS
        );
    }

    fn run() -> RunIdentity {
        RunIdentity {
            id: RunId::new("conv").unwrap(),
            token: RunToken::from_wire(0x1234_5678_9abc_def0).unwrap(),
            plan_version: 0,
        }
    }

    /// The contract's limits are the library's (each side states them for itself:
    /// the contract has no library without this feature).
    #[test]
    fn the_limits_of_both_sides_agree() {
        use crate::validate;
        use klguard::scenario as sc;
        assert_eq!(validate::MAX_NODES, sc::MAX_NODES as u64);
        assert_eq!(validate::MAX_PARTICLES, sc::MAX_PARTICLES as u64);
        assert_eq!(validate::MIN_COUNT, sc::MIN_PARTICLES as u64);
        assert_eq!(validate::MAX_SUBSTEPS, sc::MAX_SUBSTEPS as u64);
        assert_eq!(msg::MAX_GAMMAS, sc::MAX_GAMMAS);
        assert_eq!(msg::MAX_SNAPSHOTS, sc::MAX_SNAPSHOT_NODES);
        assert_eq!(
            validate::MAX_POSITION_LU,
            klguard::report::figdata::MAX_POSITION_LU
        );
    }

    fn plan(n: usize) -> Plan {
        let s = Scenario::from_toml(PAPER, "paper").unwrap();
        Plan {
            units: s.units(),
            mu: s.system.mu,
            sigma_n: s.sigma_n(),
            orbit: OrbitSummary {
                x0: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
                vy0: 0.5,
                period_tu: 3.7,
                closure_error_uncorrected: 1e-7,
                closure_error: 1e-12,
                jacobi: 2.9,
            },
            sdp: SdpSummary {
                status: PlanStatus::Solved,
                iterations: 12,
                objective: 1.5e-3,
                relaxation_gap: 1e-9,
                recursion_consistency: 6e-10,
                solve_seconds: 0.4,
                p_sensitivity: None,
                p_sensitivity_skipped: None,
            },
            nodes: (0..n)
                .map(|k| PlanNode {
                    k,
                    t: k as f64 * 0.25,
                    mean: Vec6::from_fn(|i, _| k as f64 + i as f64 / 10.0),
                    cov: {
                        let a = Mat6::from_fn(|i, j| ((i * 7 + j * 3 + k) % 5) as f64 * 1e-4);
                        a * a.transpose() + Mat6::identity() * 1e-6
                    },
                    gain: Mat36::from_fn(|i, j| (10 * i + j) as f64 + k as f64 / 100.0),
                })
                .collect(),
            chaser: (0..n).map(|k| Vec6::repeat(k as f64)).collect(),
        }
    }

    #[test]
    fn plan_survives_the_contract_bit_for_bit_and_row_major() {
        let s = Scenario::from_toml(PAPER, "paper").unwrap();
        let p = plan(150);
        let chaser: Vec<[f64; 6]> = (0..150).map(|k| [k as f64; 6]).collect();
        let run = run();
        let sugg = Suggestions {
            particles: 1000,
            seed: 7,
            substeps: 8,
        };
        let (h, m) = plan_to_messages(&run, &s, &p, &chaser, sugg, 0.5).unwrap();
        let id = crate::validate::check_plan(&h, &m, &run.id, Some(run.token)).unwrap();
        assert_eq!(id, run);
        // Row-major: K_(1,4) sits at 6*1 + 4 = 10, and K_ij = 10 i + j + k/100.
        assert_eq!(m[2].gain[10], 14.02);
        assert_eq!(m[3].cov[6 * 2 + 5], p.nodes[3].cov[(2, 5)]);
        assert_eq!(h.gamma_count as usize, s.risk.gammas.len());
        assert_eq!(h.snapshot_count, 3);
        assert_eq!(&h.snapshot_nodes[..3], &[0, 74, 127]);
        let (back, ch) = plan_from_messages(&h, &m);
        assert_eq!(back, p);
        assert_eq!(ch, chaser);
    }

    #[test]
    fn stats_and_flags_round_trip() {
        let run = run();
        let p = plan(2);
        let st = NodeStats {
            k: 1,
            count: 990,
            mean: p.nodes[1].mean,
            cov: p.nodes[1].cov,
            violations_ball: 3,
            violations_halfspace: 9,
        };
        let m = stats_to_message(&run, 42, 1000, &st);
        crate::validate::check_stats(&m, &run, 2).unwrap();
        assert_eq!(stats_from_message(&m), st);
    }

    /// A node's sums split over three shards, sent through the contract and merged,
    /// give the very moments of the unsplit sums; sums against another plan are
    /// refused by field.
    #[test]
    fn shard_sums_merge_to_the_unsplit_moments() {
        let run = run();
        let p = plan(3);
        let node = &p.nodes[2];
        let scale: [f64; 6] = std::array::from_fn(|i| node.cov[(i, i)].sqrt());
        let inv: [f64; 6] = std::array::from_fn(|i| 1.0 / scale[i]);
        let c: [f64; 6] = std::array::from_fn(|i| node.mean[i]);
        let n = 300u64;
        let mut whole = NodeSums::empty(2, node.mean, scale);
        let mut parts: Vec<NodeSums> = (0..3).map(|_| whole).collect();
        for i in 0..n {
            let t = i as f64;
            let x: [f64; 6] =
                std::array::from_fn(|d| c[d] + scale[d] * ((t * (0.7 + d as f64)).sin() * 3.0));
            let q = klguard::montecarlo::sums::quantize(&x, &c, &inv).unwrap();
            whole.add(&q, i % 11 == 0, i % 5 == 0);
            let shard = crate::shard::range(n, 3, 0).end <= i;
            let s = usize::from(shard) + usize::from(crate::shard::range(n, 3, 1).end <= i);
            parts[s].add(&q, i % 11 == 0, i % 5 == 0);
        }
        let msgs: Vec<msg::ShardSums> = parts
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let m = sums_to_message(
                    &run,
                    7 + i as u64,
                    crate::shard::ShardOf::new(i as u64, 3).unwrap(),
                    n,
                    s,
                );
                crate::validate::check_sums(&m, &run, 3, 3).unwrap();
                m
            })
            .collect();
        let merged = merged_stats(&msgs, node).unwrap();
        let want = whole.stats().unwrap();
        assert_eq!(merged, want, "not the unsplit moments, bit for bit");
        let mut other = msgs.clone();
        other[1].center[3] += 1e-9;
        assert_eq!(merged_stats(&other, node).unwrap_err().field, "center[3]");
        let mut other = msgs;
        other[2].scale[0] *= 2.0;
        assert_eq!(merged_stats(&other, node).unwrap_err().field, "scale[0]");
        assert_eq!(
            msg::SUMS_FRAC_BITS,
            u64::from(klguard::montecarlo::sums::FRAC_BITS)
        );
    }

    /// The contract names every library flag with the library's bit, and nothing else.
    #[test]
    fn every_library_flag_has_its_contract_bit() {
        for f in Flag::ALL {
            assert_eq!(flag_bits::bit(f.name()), Some(f.bit()), "{f:?}");
        }
        assert_eq!(flag_bits::ALL.len(), Flag::ALL.len());
        for (bit, name) in flag_bits::ALL {
            assert_eq!(Flag::from_name(name).map(Flag::bit), Some(bit), "{name}");
        }
    }
}
