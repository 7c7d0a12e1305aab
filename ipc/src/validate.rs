//! Checks every consumer runs on every message before believing it: run id, run token
//! and plan version, node index in range, finite numbers, symmetric positive-definite
//! covariances, counts consistent with what the producer announced. Each failure
//! names the node and the field (`cov[2][3]`, `count`, ...), so a rejection can be
//! counted and reported.

use crate::error::ContractError;
use crate::messages::{
    control_kind, i128_of_words, role_code, Control, EndOfStream, NodeStats, PlanHeader, PlanNode,
    ShardSums, SnapshotHeader, SnapshotPoint, EOS_ABORTED, MAX_GAMMAS, MAX_SNAPSHOTS,
    SUMS_FRAC_BITS, SUMS_OUTER,
};
use crate::messages::{CloudHeader, CloudPoint, MAX_CLOUD_POINTS};
use crate::runid::{run_id_lossy, RunId, RunIdentity, RunToken};

/// Relative asymmetry tolerated in a covariance: |P_ij - P_ji| <= SYM_TOL sqrt(P_ii P_jj).
pub const SYM_TOL: f64 = 1e-8;

/// Fewest particles that give a nonsingular 6x6 sample covariance.
pub const MIN_COUNT: u64 = 7;

/// Most nodes a plan may have (the scenario's own limit).
pub const MAX_NODES: u64 = 100_000;

/// Most particles of a producer's stream, and the most a plan may suggest (the
/// scenario's own limit).
pub const MAX_PARTICLES: u64 = 1_000_000_000;

/// Most integration steps per interval a plan may suggest (the scenario's limit).
pub const MAX_SUBSTEPS: u64 = 10_000;

/// Largest |coordinate| of a snapshot point, LU (a thousand Earth–Moon distances:
/// nothing of a cislunar run is there, and the figures' arithmetic stays finite).
pub const MAX_POSITION_LU: f64 = 1e3;

fn err(k: Option<u64>, field: impl Into<String>, reason: impl Into<String>) -> ContractError {
    ContractError::new(k, field, reason)
}

fn check_run(k: Option<u64>, run: &RunId, field: &[u8; 64]) -> Result<(), ContractError> {
    if run.matches(field) {
        Ok(())
    } else {
        Err(err(
            k,
            "run_id",
            format!("`{}` is not this run `{run}`", run_id_lossy(field)),
        ))
    }
}

/// Run id, then token, then (for per-node messages, `plan_version` given) plan
/// version: the identity every message of a run carries.
pub fn check_identity(
    k: Option<u64>,
    run: &RunIdentity,
    id: &[u8; 64],
    token: u64,
    plan_version: Option<u64>,
) -> Result<(), ContractError> {
    check_run(k, &run.id, id)?;
    if token != run.token.get() {
        return Err(err(
            k,
            "run_token",
            format!(
                "{token:016x} is not this launch's token {} (a message of another launch \
                 of run `{}`)",
                run.token, run.id
            ),
        ));
    }
    match plan_version {
        Some(v) if v != run.plan_version => Err(err(
            k,
            "plan_version",
            format!("{v} is not the plan in use (version {})", run.plan_version),
        )),
        _ => Ok(()),
    }
}

fn finite(k: Option<u64>, name: &str, v: &[f64]) -> Result<(), ContractError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) if v.len() == 1 => Err(err(k, name, format!("{} is not finite", v[i]))),
        Some(i) => Err(err(
            k,
            format!("{name}[{i}]"),
            format!("{} is not finite", v[i]),
        )),
    }
}

fn positive(k: Option<u64>, name: &str, v: f64) -> Result<(), ContractError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(err(k, name, format!("{v} must be a finite number > 0")))
    }
}

/// A 6x6 row-major covariance: finite, symmetric (to [`SYM_TOL`]), positive definite
/// (a Cholesky factorization with positive pivots exists).
pub fn check_covariance(k: Option<u64>, name: &str, c: &[f64; 36]) -> Result<(), ContractError> {
    finite(k, name, c)?;
    for i in 0..6 {
        for j in (i + 1)..6 {
            let (a, b) = (c[6 * i + j], c[6 * j + i]);
            let scale = (c[7 * i].abs() * c[7 * j].abs()).sqrt();
            if (a - b).abs() > SYM_TOL * scale {
                return Err(err(
                    k,
                    format!("{name}[{i}][{j}]"),
                    format!("not symmetric: {a:e} vs {name}[{j}][{i}] = {b:e}"),
                ));
            }
        }
    }
    // Cholesky of the symmetric part, lower triangle, in place on a copy.
    let mut l = [0.0f64; 36];
    for i in 0..6 {
        for j in 0..=i {
            let mut s = 0.5 * (c[6 * i + j] + c[6 * j + i]);
            for p in 0..j {
                s -= l[6 * i + p] * l[6 * j + p];
            }
            if i == j {
                if s.is_nan() || s <= 0.0 || !s.is_finite() {
                    return Err(err(
                        k,
                        name.to_string(),
                        format!("not positive definite (Cholesky pivot {i} = {s:e})"),
                    ));
                }
                l[6 * i + i] = s.sqrt();
            } else {
                l[6 * i + j] = s / l[6 * j + j];
            }
        }
    }
    Ok(())
}

/// The plan header: this run (and this launch's token when it is known), sane
/// counts, finite positive physics. Returns the identity every later message of the
/// run must carry.
pub fn check_header(
    h: &PlanHeader,
    run: &RunId,
    token: Option<RunToken>,
) -> Result<RunIdentity, ContractError> {
    check_run(None, run, &h.run_id)?;
    let got = RunToken::from_wire(h.run_token)?;
    if let Some(t) = token.filter(|t| *t != got) {
        return Err(err(
            None,
            "run_token",
            format!(
                "{got} is not this launch's token {t} (a plan of another launch of run `{run}`)"
            ),
        ));
    }
    if h.node_count < 2 || h.node_count > MAX_NODES {
        return Err(err(
            None,
            "node_count",
            format!("{} must be in 2..={MAX_NODES}", h.node_count),
        ));
    }
    let g = h.gamma_count as usize;
    if g == 0 || g > MAX_GAMMAS {
        return Err(err(
            None,
            "gamma_count",
            format!("{g} must be in 1..={MAX_GAMMAS}"),
        ));
    }
    for (i, v) in h.gammas[..g].iter().enumerate() {
        positive(None, &format!("gammas[{i}]"), *v)?;
    }
    if !(h.mu > 0.0 && h.mu < 0.5) {
        return Err(err(None, "mu", format!("{} must be in (0, 0.5)", h.mu)));
    }
    positive(None, "sigma_n", h.sigma_n)?;
    let status = crate::messages::text_of(&h.sdp_status);
    if status != "Solved" {
        return Err(err(
            None,
            "sdp_status",
            format!("{status:?}: only a solved plan may be published"),
        ));
    }
    positive(None, "lu_km", h.lu_km)?;
    positive(None, "tu_s", h.tu_s)?;
    positive(None, "vu_km_s", h.vu_km_s)?;
    positive(None, "keep_out_lu", h.keep_out_lu)?;
    if !(h.tolerance > 0.0 && h.tolerance < 1.0) {
        return Err(err(
            None,
            "tolerance",
            format!("{} must be in (0, 1)", h.tolerance),
        ));
    }
    if !(h.r0.is_finite() && h.r0 >= 0.0) {
        return Err(err(None, "r0", format!("{} must be finite and >= 0", h.r0)));
    }
    if !(MIN_COUNT..=MAX_PARTICLES).contains(&h.particles) {
        return Err(err(
            None,
            "particles",
            format!("{} must be in {MIN_COUNT}..={MAX_PARTICLES}", h.particles),
        ));
    }
    if !(1..=MAX_SUBSTEPS).contains(&h.substeps) {
        return Err(err(
            None,
            "substeps",
            format!("{} must be in 1..={MAX_SUBSTEPS}", h.substeps),
        ));
    }
    finite(None, "orbit_x0", &h.orbit_x0)?;
    let sc = h.snapshot_count as usize;
    if sc > MAX_SNAPSHOTS {
        return Err(err(
            None,
            "snapshot_count",
            format!("{sc} must be at most {MAX_SNAPSHOTS}"),
        ));
    }
    for i in 0..sc {
        let k = h.snapshot_nodes[i];
        if k >= h.node_count || (i > 0 && k <= h.snapshot_nodes[i - 1]) {
            return Err(err(
                None,
                format!("snapshot_nodes[{i}]"),
                format!("{k} must be a node index, increasing"),
            ));
        }
    }
    if sc > 0 && h.snapshot_cap == 0 {
        return Err(err(None, "snapshot_cap", "0 must be >= 1"));
    }
    Ok(RunIdentity {
        id: run.clone(),
        token: got,
        plan_version: h.plan_version,
    })
}

/// A snapshot of particle positions against the plan header.
pub fn check_snapshot(
    s: &SnapshotHeader,
    points: &[SnapshotPoint],
    run: &RunIdentity,
    plan: &PlanHeader,
) -> Result<(), ContractError> {
    let k = Some(s.k);
    check_identity(k, run, &s.run_id, s.run_token, Some(s.plan_version))?;
    let asked = &plan.snapshot_nodes[..(plan.snapshot_count as usize).min(MAX_SNAPSHOTS)];
    if !asked.contains(&s.k) {
        return Err(err(
            k,
            "k",
            format!("{} is not a snapshot node of the plan ({asked:?})", s.k),
        ));
    }
    if s.count != points.len() as u64 || s.count > plan.snapshot_cap {
        return Err(err(
            k,
            "count",
            format!(
                "{} (payload holds {}, cap {})",
                s.count,
                points.len(),
                plan.snapshot_cap
            ),
        ));
    }
    for (i, p) in points.iter().enumerate() {
        let field = format!("points[{i}].r");
        finite(k, &field, &p.r)?;
        if let Some(j) = p.r.iter().position(|v| v.abs() > MAX_POSITION_LU) {
            return Err(err(
                k,
                format!("{field}[{j}]"),
                format!(
                    "{:e} LU is beyond {MAX_POSITION_LU:e} LU (not a position of this run)",
                    p.r[j]
                ),
            ));
        }
    }
    Ok(())
}

/// A particle cloud of a plan of `node_count` nodes: this run's identity, k in
/// range, 1 <= count <= [`MAX_CLOUD_POINTS`], twin 0 or 1, a payload of exactly
/// count (1 + twin) points, every coordinate finite (field `states[i][j]`, or
/// `twin[i][j]` for the twin cloud). What the estimator needs beyond this (enough
/// points, no duplicates, a nonsingular covariance) is its own per-node diagnostic.
pub fn check_cloud(
    h: &CloudHeader,
    points: &[CloudPoint],
    run: &RunIdentity,
    node_count: u64,
) -> Result<(), ContractError> {
    let k = Some(h.k);
    check_identity(k, run, &h.run_id, h.run_token, Some(h.plan_version))?;
    if h.k >= node_count {
        return Err(err(
            k,
            "k",
            format!("node {} out of range (plan has {node_count} nodes)", h.k),
        ));
    }
    if h.twin > 1 {
        return Err(err(k, "twin", format!("{} must be 0 or 1", h.twin)));
    }
    if !(1..=MAX_CLOUD_POINTS).contains(&h.count) {
        return Err(err(
            k,
            "count",
            format!("{} must be in 1..={MAX_CLOUD_POINTS}", h.count),
        ));
    }
    let want = h.count * (1 + h.twin);
    if points.len() as u64 != want {
        return Err(err(
            k,
            "count",
            format!(
                "{} particles{} need {want} points; the payload holds {}",
                h.count,
                if h.twin == 1 { " and their twins" } else { "" },
                points.len()
            ),
        ));
    }
    let n = h.count as usize;
    for (i, p) in points.iter().enumerate() {
        if let Some(j) = p.x.iter().position(|v| !v.is_finite()) {
            let (name, i) = if i < n {
                ("states", i)
            } else {
                ("twin", i - n)
            };
            return Err(err(
                k,
                format!("{name}[{i}][{j}]"),
                format!("{} is not finite", p.x[j]),
            ));
        }
    }
    Ok(())
}

/// One plan node at slice position `i` of a plan of `node_count` nodes.
pub fn check_plan_node(
    n: &PlanNode,
    run: &RunIdentity,
    i: u64,
    node_count: u64,
) -> Result<(), ContractError> {
    let k = Some(n.k);
    check_identity(k, run, &n.run_id, n.run_token, Some(n.plan_version))?;
    if n.k != i || n.k >= node_count {
        return Err(err(
            k,
            "k",
            format!(
                "{} at slice position {i} of {node_count} nodes (must equal it)",
                n.k
            ),
        ));
    }
    finite(k, "t", &[n.t])?;
    finite(k, "mean", &n.mean)?;
    check_covariance(k, "cov", &n.cov)?;
    finite(k, "gain", &n.gain)?;
    finite(k, "chaser", &n.chaser)?;
    Ok(())
}

/// A whole plan: header, then every node (with the header's token and version),
/// times strictly increasing from 0. `token`: this launch's, when known (given to
/// the process by its launcher); otherwise the plan's own is adopted.
pub fn check_plan(
    h: &PlanHeader,
    nodes: &[PlanNode],
    run: &RunId,
    token: Option<RunToken>,
) -> Result<RunIdentity, ContractError> {
    let identity = check_header(h, run, token)?;
    if nodes.len() as u64 != h.node_count {
        return Err(err(
            None,
            "node_count",
            format!(
                "header says {} but the plan holds {} nodes",
                h.node_count,
                nodes.len()
            ),
        ));
    }
    for (i, n) in nodes.iter().enumerate() {
        check_plan_node(n, &identity, i as u64, h.node_count)?;
        if i == 0 && n.t != 0.0 {
            return Err(err(
                Some(0),
                "t",
                format!("{} must be 0 at the first node", n.t),
            ));
        }
        if i > 0 && (n.t <= nodes[i - 1].t || n.t.is_nan()) {
            return Err(err(
                Some(n.k),
                "t",
                format!(
                    "{} does not follow node {} at {}",
                    n.t,
                    i - 1,
                    nodes[i - 1].t
                ),
            ));
        }
    }
    Ok(identity)
}

/// One node's statistics for a plan of `node_count` nodes.
pub fn check_stats(s: &NodeStats, run: &RunIdentity, node_count: u64) -> Result<(), ContractError> {
    let k = Some(s.k);
    check_identity(k, run, &s.run_id, s.run_token, Some(s.plan_version))?;
    if s.k >= node_count {
        return Err(err(
            k,
            "k",
            format!(
                "{} out of range: the plan has nodes 0..{}",
                s.k,
                node_count - 1
            ),
        ));
    }
    if !(MIN_COUNT..=MAX_PARTICLES).contains(&s.particles) {
        return Err(err(
            k,
            "particles",
            format!("{} must be in {MIN_COUNT}..={MAX_PARTICLES}", s.particles),
        ));
    }
    if s.count < MIN_COUNT || s.count > s.particles {
        return Err(err(
            k,
            "count",
            format!(
                "{} must be in {MIN_COUNT}..={} (the particles announced)",
                s.count, s.particles
            ),
        ));
    }
    if s.violations_ball > s.count {
        return Err(err(
            k,
            "violations_ball",
            format!("{} exceeds count {}", s.violations_ball, s.count),
        ));
    }
    if s.violations_halfspace > s.count {
        return Err(err(
            k,
            "violations_halfspace",
            format!("{} exceeds count {}", s.violations_halfspace, s.count),
        ));
    }
    finite(k, "mean", &s.mean)?;
    check_covariance(k, "cov", &s.cov)?;
    Ok(())
}

/// Most particles of a run whose exact sums cannot overflow (|q| < 2^48, so each
/// product is below 2^96 and 2^31 of them below 2^127).
pub const MAX_SUM_PARTICLES: u64 = 1 << 31;

/// Position of (i, i) in the packed upper triangle (rows 0..i hold 6 + 5 + ...).
fn diag_at(i: usize) -> usize {
    i * 6 - i * (i + 1) / 2 + i
}

/// One shard's partial sums at one node, for a plan of `node_count` nodes split into
/// `shards` shards: this run, its node, its shard and range (the partition of
/// [`crate::shard::range`]), counts that add up to the range, and sums within what
/// `count` particles of |q| < 2^48 can make.
pub fn check_sums(
    m: &ShardSums,
    run: &RunIdentity,
    node_count: u64,
    shards: u64,
) -> Result<(), ContractError> {
    let k = Some(m.k);
    check_identity(k, run, &m.run_id, m.run_token, Some(m.plan_version))?;
    if m.k >= node_count {
        return Err(err(
            k,
            "k",
            format!(
                "{} out of range: the plan has nodes 0..{}",
                m.k,
                node_count - 1
            ),
        ));
    }
    if m.shard_count != shards {
        return Err(err(
            k,
            "shard_count",
            format!("{} is not this run's {shards} shards", m.shard_count),
        ));
    }
    if m.shard >= m.shard_count {
        return Err(err(
            k,
            "shard",
            format!(
                "{} must be below the shard count {}",
                m.shard, m.shard_count
            ),
        ));
    }
    if m.particles < MIN_COUNT.max(m.shard_count) || m.particles > MAX_SUM_PARTICLES {
        return Err(err(
            k,
            "particles",
            format!(
                "{} must be in {}..={MAX_SUM_PARTICLES}",
                m.particles,
                MIN_COUNT.max(m.shard_count)
            ),
        ));
    }
    let r = crate::shard::range(m.particles, m.shard_count, m.shard);
    if m.first != r.start || m.end != r.end {
        return Err(err(
            k,
            "first",
            format!(
                "range {}..{} is not shard {} of {} of {} particles ({}..{})",
                m.first, m.end, m.shard, m.shard_count, m.particles, r.start, r.end
            ),
        ));
    }
    if m.count.checked_add(m.diverged) != Some(r.end - r.start) {
        return Err(err(
            k,
            "count",
            format!(
                "{} counted + {} diverged is not the range's {} particles",
                m.count,
                m.diverged,
                r.end - r.start
            ),
        ));
    }
    for (name, v) in [
        ("violations_ball", m.violations_ball),
        ("violations_halfspace", m.violations_halfspace),
    ] {
        if v > m.count {
            return Err(err(k, name, format!("{v} exceeds count {}", m.count)));
        }
    }
    if m.frac_bits != SUMS_FRAC_BITS {
        return Err(err(
            k,
            "frac_bits",
            format!("{} is not the contract's {SUMS_FRAC_BITS}", m.frac_bits),
        ));
    }
    finite(k, "center", &m.center)?;
    for (i, v) in m.scale.iter().enumerate() {
        positive(k, &format!("scale[{i}]"), *v)?;
    }
    let n = u128::from(m.count);
    for i in 0..6 {
        let v = i128_of_words([m.sum[2 * i], m.sum[2 * i + 1]]);
        if v.unsigned_abs() > n << 48 {
            return Err(err(
                k,
                format!("sum[{i}]"),
                format!("{v} is beyond what {} particles can sum to", m.count),
            ));
        }
    }
    for p in 0..SUMS_OUTER {
        let v = i128_of_words([m.sum_outer[2 * p], m.sum_outer[2 * p + 1]]);
        let diagonal = (0..6).any(|i| diag_at(i) == p);
        if v.unsigned_abs() > n << 96 || (diagonal && v < 0) {
            return Err(err(
                k,
                format!("sum_outer[{p}]"),
                format!("{v} is beyond what {} particles can sum to", m.count),
            ));
        }
    }
    Ok(())
}

/// An end-of-stream marker (who may send one is the assembler's rule).
pub fn check_end(e: &EndOfStream, run: &RunIdentity) -> Result<(), ContractError> {
    check_identity(None, run, &e.run_id, e.run_token, None)?;
    if e.status > EOS_ABORTED {
        return Err(err(None, "status", format!("{} must be 0 or 1", e.status)));
    }
    if e.nodes_sent > MAX_NODES {
        return Err(err(
            None,
            "nodes_sent",
            format!("{} is implausible", e.nodes_sent),
        ));
    }
    if e.nodes_undelivered > e.nodes_sent {
        let why = format!(
            "{} is more than nodes_sent ({})",
            e.nodes_undelivered, e.nodes_sent
        );
        return Err(err(None, "nodes_undelivered", why));
    }
    let (first, last) = (e.first_undelivered, e.last_undelivered);
    if e.nodes_undelivered == 0 && (first, last) != (0, 0) {
        let why = format!("{first} (last {last}) with no undelivered nodes: both must be 0");
        return Err(err(None, "first_undelivered", why));
    }
    if first > last || last >= MAX_NODES {
        let why = format!("{last} is below first_undelivered ({first}) or implausible");
        return Err(err(None, "last_undelivered", why));
    }
    Ok(())
}

/// A control message: this launch, a known sender and kind.
pub fn check_control(c: &Control, run: &RunIdentity) -> Result<(), ContractError> {
    check_identity(None, run, &c.run_id, c.run_token, None)?;
    if !(role_code::GUIDANCE..=role_code::LAUNCHER).contains(&c.sender) {
        return Err(err(None, "sender", format!("{} is not a role", c.sender)));
    }
    if c.kind != control_kind::RUN_OVER {
        return Err(err(
            None,
            "kind",
            format!("{} is not a control kind", c.kind),
        ));
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn run() -> RunIdentity {
        RunIdentity {
            id: RunId::new("t1").unwrap(),
            token: RunToken::from_wire(0xfeed).unwrap(),
            plan_version: 0,
        }
    }

    fn diag(d: [f64; 6]) -> [f64; 36] {
        let mut c = [0.0; 36];
        for i in 0..6 {
            c[7 * i] = d[i];
        }
        c
    }

    fn stats() -> NodeStats {
        let mut s = NodeStats::zeroed();
        s.run_id = run().id.to_bytes();
        s.run_token = run().token.get();
        s.k = 3;
        s.particles = 100;
        s.count = 100;
        s.cov = diag([1e-6, 1e-6, 1e-6, 3e-5, 3e-5, 3e-5]);
        s
    }

    fn cloud(count: u64, twin: u64) -> (CloudHeader, Vec<CloudPoint>) {
        let mut h = CloudHeader::zeroed();
        h.run_id = run().id.to_bytes();
        h.run_token = run().token.get();
        h.k = 4;
        h.count = count;
        h.twin = twin;
        let pts = (0..count * (1 + twin))
            .map(|i| CloudPoint {
                x: [0.8 + i as f64 * 1e-6, 0.0, 0.0, 0.0, 0.5, i as f64],
            })
            .collect();
        (h, pts)
    }

    #[test]
    fn clouds_are_checked_field_by_field() {
        let (h, p) = cloud(50, 1);
        check_cloud(&h, &p, &run(), 10).unwrap();
        let (h0, p0) = cloud(50, 0);
        check_cloud(&h0, &p0, &run(), 10).unwrap();
        let named = |h: &CloudHeader, p: &[CloudPoint]| {
            let e = check_cloud(h, p, &run(), 10).unwrap_err();
            assert_eq!(e.k, Some(h.k), "{e}");
            (e.field.clone(), e.to_string())
        };
        // A NaN in a particle and an infinity in a twin, named by cloud, index and
        // coordinate.
        let mut bad = p.clone();
        bad[17].x[3] = f64::NAN;
        assert_eq!(named(&h, &bad).0, "states[17][3]");
        let mut bad = p.clone();
        bad[50 + 9].x[1] = f64::INFINITY;
        assert_eq!(named(&h, &bad).0, "twin[9][1]");
        // Counts: the payload must match count (1 + twin); 0 and too many refused.
        let (f, e) = named(&h, &p[..99]);
        assert!(
            f == "count" && e.contains("need 100") && e.contains("99"),
            "{e}"
        );
        let (f, _) = named(&h0, &p);
        assert_eq!(f, "count");
        let mut z = h;
        z.count = 0;
        assert_eq!(named(&z, &[]).0, "count");
        let mut big = h0;
        big.count = MAX_CLOUD_POINTS + 1;
        assert_eq!(named(&big, &p0).0, "count");
        let mut t = h;
        t.twin = 2;
        assert_eq!(named(&t, &p).0, "twin");
        // The node and the identity.
        let mut far = h;
        far.k = 10;
        assert_eq!(named(&far, &p).0, "k");
        let mut other = h;
        other.run_token = 0xbeef;
        assert_eq!(named(&other, &p).0, "run_token");
        let mut other = h;
        other.run_id = RunId::new("t2").unwrap().to_bytes();
        assert_eq!(named(&other, &p).0, "run_id");
        let mut other = h;
        other.plan_version = 1;
        assert_eq!(named(&other, &p).0, "plan_version");
    }

    #[test]
    fn good_stats_pass() {
        check_stats(&stats(), &run(), 10).unwrap();
    }

    #[test]
    fn each_bad_field_is_named_with_its_node() {
        type Mutation = Box<dyn Fn(&mut NodeStats)>;
        let cases: Vec<(Mutation, &str)> = vec![
            (Box::new(|s| s.mean[2] = f64::NAN), "mean[2]"),
            (Box::new(|s| s.cov[7] = f64::INFINITY), "cov[7]"),
            (Box::new(|s| s.cov[6 + 4] = 1e-7), "cov[1][4]"),
            (Box::new(|s| s.cov[7 * 3] = -1.0), "cov"),
            (Box::new(|s| s.count = 0), "count"),
            (Box::new(|s| s.count = 101), "count"),
            (Box::new(|s| s.violations_ball = 101), "violations_ball"),
            (Box::new(|s| s.k = 10), "k"),
            (
                Box::new(|s| s.run_id = RunId::new("t2").unwrap().to_bytes()),
                "run_id",
            ),
            (Box::new(|s| s.run_token = 0xbeef), "run_token"),
            (Box::new(|s| s.run_token = 0), "run_token"),
            (Box::new(|s| s.plan_version = 1), "plan_version"),
            // Counts beyond the documented maximum (a count of 1e16 once overflowed
            // the monitor's stack).
            (
                Box::new(|s| {
                    (s.particles, s.count) = (10_000_000_000_000_000, 10_000_000_000_000_000)
                }),
                "particles",
            ),
            (Box::new(|s| s.particles = 6), "particles"),
        ];
        for (mutate, field) in cases {
            let mut s = stats();
            mutate(&mut s);
            let e = check_stats(&s, &run(), 10).unwrap_err();
            assert_eq!(e.field, field, "{e}");
            assert_eq!(e.k, Some(s.k), "{e}");
        }
    }

    /// Header counts within the documented limits; snapshot points finite and within
    /// [`MAX_POSITION_LU`], named by index and coordinate.
    #[test]
    fn counts_and_points_are_bounded() {
        let (mut h, nodes) = plan(3, 0xfeed);
        for (particles, substeps, field) in [
            (6, 4, "particles"),
            (MAX_PARTICLES + 1, 4, "particles"),
            (100, 0, "substeps"),
            (100, MAX_SUBSTEPS + 1, "substeps"),
        ] {
            (h.particles, h.substeps) = (particles, substeps);
            let e = check_plan(&h, &nodes, &run().id, None).unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
        (h.particles, h.substeps) = (MAX_PARTICLES, MAX_SUBSTEPS);
        check_plan(&h, &nodes, &run().id, None).unwrap();
        h.snapshot_count = 1;
        h.snapshot_nodes[0] = 1;
        h.snapshot_cap = 4;
        let mut sh = SnapshotHeader::zeroed();
        sh.run_id = run().id.to_bytes();
        sh.run_token = run().token.get();
        (sh.k, sh.count) = (1, 2);
        let ok = [SnapshotPoint { r: [0.9, 0.1, 0.0] }; 2];
        check_snapshot(&sh, &ok, &run(), &h).unwrap();
        for (r, field) in [
            ([1e308, -1e308, 0.0], "points[1].r[0]"),
            ([0.0, -2e3, 0.0], "points[1].r[1]"),
            ([0.0, 0.0, f64::NAN], "points[1].r[2]"),
        ] {
            let pts = [ok[0], SnapshotPoint { r }];
            let e = check_snapshot(&sh, &pts, &run(), &h).unwrap_err();
            assert_eq!((e.k, e.field.as_str()), (Some(1), field), "{e}");
        }
    }

    /// A valid plan of `n` nodes under `token` (version 0), for the tests.
    pub(crate) fn plan(n: usize, token: u64) -> (PlanHeader, Vec<PlanNode>) {
        let mut h = PlanHeader::zeroed();
        h.run_id = run().id.to_bytes();
        h.run_token = token;
        h.node_count = n as u64;
        h.sdp_status = crate::messages::fixed_text("Solved");
        h.gamma_count = 1;
        h.gammas[0] = 2.0;
        h.mu = 0.012;
        (h.sigma_n, h.lu_km, h.tu_s, h.vu_km_s) = (1e-3, 384400.0, 375190.0, 1.02);
        (h.keep_out_lu, h.tolerance, h.particles, h.substeps) = (1e-4, 0.01, 100, 4);
        let nodes = (0..n)
            .map(|k| {
                let mut p = PlanNode::zeroed();
                p.run_id = h.run_id;
                p.run_token = token;
                p.k = k as u64;
                p.t = k as f64;
                p.cov = diag([1.0; 6]);
                p
            })
            .collect();
        (h, nodes)
    }

    /// The plan's token is adopted, or must equal the launch's when that is known;
    /// every node repeats the header's token and version.
    #[test]
    fn a_plan_carries_one_token_and_version() {
        let (h, nodes) = plan(3, 0xfeed);
        let id = check_plan(&h, &nodes, &run().id, None).unwrap();
        assert_eq!(id, run());
        check_plan(&h, &nodes, &run().id, Some(run().token)).unwrap();
        let other = RunToken::from_wire(0xabc).unwrap();
        let e = check_plan(&h, &nodes, &run().id, Some(other)).unwrap_err();
        assert_eq!((e.k, e.field.as_str()), (None, "run_token"), "{e}");
        let (h0, n0) = plan(3, 0);
        assert_eq!(
            check_plan(&h0, &n0, &run().id, None).unwrap_err().field,
            "run_token"
        );
        let mut bad = nodes.clone();
        bad[2].run_token = 0xabc;
        let e = check_plan(&h, &bad, &run().id, None).unwrap_err();
        assert_eq!((e.k, e.field.as_str()), (Some(2), "run_token"), "{e}");
        let mut bad = nodes;
        bad[1].plan_version = 3;
        let e = check_plan(&h, &bad, &run().id, None).unwrap_err();
        assert_eq!((e.k, e.field.as_str()), (Some(1), "plan_version"), "{e}");
    }

    #[test]
    fn control_and_end_markers_need_this_launch() {
        let mut c = Control::zeroed();
        c.run_id = run().id.to_bytes();
        c.run_token = run().token.get();
        c.sender = role_code::MONITOR;
        c.kind = control_kind::RUN_OVER;
        check_control(&c, &run()).unwrap();
        for (mutate, field) in [
            (
                Box::new(|c: &mut Control| c.run_token = 1) as Box<dyn Fn(&mut Control)>,
                "run_token",
            ),
            (Box::new(|c: &mut Control| c.sender = 9), "sender"),
            (Box::new(|c: &mut Control| c.kind = 0), "kind"),
        ] {
            let mut bad = c;
            mutate(&mut bad);
            assert_eq!(check_control(&bad, &run()).unwrap_err().field, field);
        }
        let mut e = EndOfStream::zeroed();
        e.run_id = run().id.to_bytes();
        e.run_token = run().token.get();
        check_end(&e, &run()).unwrap();
        // The undelivered count and range: at most what was sent, a range in order,
        // none without a count.
        (e.nodes_sent, e.nodes_undelivered) = (2000, 976);
        (e.first_undelivered, e.last_undelivered) = (1024, 1999);
        check_end(&e, &run()).unwrap();
        for (mutate, field) in [
            (
                Box::new(|e: &mut EndOfStream| e.nodes_undelivered = 2001)
                    as Box<dyn Fn(&mut EndOfStream)>,
                "nodes_undelivered",
            ),
            (
                Box::new(|e: &mut EndOfStream| e.first_undelivered = 2000),
                "last_undelivered",
            ),
            (
                Box::new(|e: &mut EndOfStream| e.last_undelivered = MAX_NODES),
                "last_undelivered",
            ),
            (
                Box::new(|e: &mut EndOfStream| e.nodes_undelivered = 0),
                "first_undelivered",
            ),
        ] {
            let mut bad = e;
            mutate(&mut bad);
            assert_eq!(check_end(&bad, &run()).unwrap_err().field, field);
        }
        e.run_token += 1;
        assert_eq!(check_end(&e, &run()).unwrap_err().field, "run_token");
    }

    #[test]
    fn positive_definiteness_is_decided_by_cholesky() {
        // [[1, 2], [2, 1]] in the top-left block: symmetric, eigenvalues 3 and -1.
        let mut c = diag([1.0; 6]);
        c[1] = 2.0;
        c[6] = 2.0;
        let e = check_covariance(Some(0), "cov", &c).unwrap_err();
        assert!(e.reason.contains("positive definite"), "{e}");
        // [[1, 0.999], [0.999, 1]]: eigenvalues 1.999 and 0.001, positive definite.
        c[1] = 0.999;
        c[6] = 0.999;
        check_covariance(Some(0), "cov", &c).unwrap();
    }
}
