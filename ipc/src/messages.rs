//! The payloads: `#[repr(C)]` structs of fixed-size fields only (no pointers, no
//! padding: every field is 8 bytes or an array of 8-byte multiples), sent by value
//! through iceoryx2 shared memory. Their iceoryx2 type names carry the layout version
//! (`klguard::<Type>::v<N>`), because iceoryx2 compares the name, size and alignment
//! but not the field order: a reordered layout must get a new name.
//!
//! Units are CR3BP normalized (LU, TU, VU = LU/TU), frame the rotating frame with the
//! origin at the barycenter, Earth at (-mu, 0, 0), Moon at (1 - mu, 0, 0). States are
//! `[x, y, z, vx, vy, vz]`. Matrices are row-major: `cov[6 * i + j]` = P_ij.
//! `ipc/README.md` documents every field.

use iceoryx2::prelude::ZeroCopySend;

use crate::runid::RUN_ID_BYTES;

/// Largest number of gammas a plan carries.
pub const MAX_GAMMAS: usize = 16;
/// Bytes of the fixed solver-status text in [`PlanHeader::sdp_status`].
pub const STATUS_BYTES: usize = 32;
/// Largest number of snapshot nodes a plan asks for.
pub const MAX_SNAPSHOTS: usize = 8;

/// Iceoryx2 type names (with the layout version) of every payload.
pub mod type_names {
    pub const PLAN_HEADER: &str = "klguard::PlanHeader::v2";
    pub const PLAN_NODE: &str = "klguard::PlanNode::v2";
    pub const NODE_STATS: &str = "klguard::NodeStats::v2";
    pub const END_OF_STREAM: &str = "klguard::EndOfStream::v3";
    pub const VERDICT: &str = "klguard::Verdict::v2";
    pub const SNAPSHOT_HEADER: &str = "klguard::SnapshotHeader::v2";
    pub const SNAPSHOT_POINT: &str = "klguard::SnapshotPoint::v2";
    pub const CONTROL: &str = "klguard::Control::v2";
    pub const SHARD_SUMS: &str = "klguard::ShardSums::v1";
    pub const CLOUD_HEADER: &str = "klguard::CloudHeader::v1";
    pub const CLOUD_POINT: &str = "klguard::CloudPoint::v1";
}

/// Most particles per cloud (the k-NN calibration's largest cloud).
pub const MAX_CLOUD_POINTS: u64 = 65536;

/// The plan's header: everything about the run that is not per node. It travels as
/// the iceoryx2 user header of the plan sample, whose payload is the `[PlanNode]`
/// slice of all nodes (so a late joiner gets the whole plan, atomically, from history).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::PlanHeader::v2")]
#[repr(C)]
pub struct PlanHeader {
    /// Run id, ASCII, NUL-padded.
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token: random, non-zero, chosen once per launch; every message of the
    /// run carries it (see [`crate::runid::RunToken`]).
    pub run_token: u64,
    /// Version of this plan; every per-node message names the version it refers to.
    pub plan_version: u64,
    /// SHA-256 of the canonical scenario (klguard's `Scenario::digest`).
    pub scenario_digest: [u8; 32],
    /// Number of nodes N; the payload slice holds exactly N `PlanNode`s, k = 0..N-1.
    pub node_count: u64,
    /// Number of valid entries in `gammas`.
    pub gamma_count: u64,
    /// Heuristic factors gamma of the relative-entropy bound; unused entries are 0.
    pub gammas: [f64; MAX_GAMMAS],
    /// CR3BP mass parameter m2 / (m1 + m2).
    pub mu: f64,
    /// Velocity random-walk intensity, normalized: over dt the velocity gains
    /// N(0, sigma_n^2 dt I3) (VU^2).
    pub sigma_n: f64,
    /// Length unit, km.
    pub lu_km: f64,
    /// Time unit, s.
    pub tu_s: f64,
    /// Velocity unit, km/s.
    pub vu_km_s: f64,
    /// Keep-out radius r_min around the chaser, LU.
    pub keep_out_lu: f64,
    /// Chance-constraint tolerance eps.
    pub tolerance: f64,
    /// Initial relative entropy R0.
    pub r0: f64,
    /// Suggested number of particles (the scenario's, or the launcher's override).
    pub particles: u64,
    /// Suggested seed.
    pub seed: u64,
    /// Suggested fixed integration steps per interval.
    pub substeps: u64,
    /// Corrected initial state of the reference orbit.
    pub orbit_x0: [f64; 6],
    /// Corrected initial vy.
    pub orbit_vy0: f64,
    /// Corrected period, TU.
    pub orbit_period_tu: f64,
    /// Closure error of the published (rounded) initial state.
    pub orbit_closure_error_uncorrected: f64,
    /// Closure error after correction.
    pub orbit_closure_error: f64,
    /// Jacobi constant of the corrected orbit.
    pub orbit_jacobi: f64,
    /// SDP solver status, ASCII, NUL-padded ("Solved" on success).
    pub sdp_status: [u8; STATUS_BYTES],
    /// SDP iterations.
    pub sdp_iterations: u64,
    /// SDP objective (expected control energy).
    pub sdp_objective: f64,
    /// max_k ||Y_k - U_k P_k^-1 U_k^T|| / ||Y_k||.
    pub sdp_relaxation_gap: f64,
    /// max_k ||P_k(recursion) - P_k(SDP)|| / ||P_k(SDP)||.
    pub sdp_recursion_consistency: f64,
    /// Wall time of the SDP solve, s.
    pub sdp_solve_seconds: f64,
    /// Wall time of the whole planning stage (orbit, FOH, SDP), s.
    pub plan_seconds: f64,
    /// Number of valid entries in `snapshot_nodes`.
    pub snapshot_count: u64,
    /// Nodes at which the truth side should publish particle positions (for the
    /// figures), increasing; unused entries are 0.
    pub snapshot_nodes: [u64; MAX_SNAPSHOTS],
    /// Most particle positions per snapshot.
    pub snapshot_cap: u64,
}

/// One reference node of the plan.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::PlanNode::v2")]
#[repr(C)]
pub struct PlanNode {
    /// Run id, ASCII, NUL-padded (same as the header's).
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token (same as the header's).
    pub run_token: u64,
    /// The plan version (same as the header's).
    pub plan_version: u64,
    /// Node index k, 0..N-1; the slice is sorted by k and element i has k = i.
    pub k: u64,
    /// Node time t_k, TU (t_0 = 0, strictly increasing).
    pub t: f64,
    /// Reference mean mu_k (LU, VU).
    pub mean: [f64; 6],
    /// Planned covariance P_k, row-major 6x6, symmetric positive definite.
    pub cov: [f64; 36],
    /// Feedback gain K_k, row-major 3x6: u = K_k (x - mu_k), acceleration in VU/TU.
    pub gain: [f64; 18],
    /// The chaser's state at t_k (LU, VU): the keep-out sphere is centred at its
    /// position.
    pub chaser: [f64; 6],
}

/// The empirical statistics of the particles at one node, from one producer.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::NodeStats::v2")]
#[repr(C)]
pub struct NodeStats {
    /// Run id, ASCII, NUL-padded.
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token of the plan these statistics were computed from.
    pub run_token: u64,
    /// The plan version these statistics were computed from.
    pub plan_version: u64,
    /// Producer id: chosen by the producer, unique per producer instance (random);
    /// a restarted producer uses a new one.
    pub producer_id: u64,
    /// Node index k, 0..N-1.
    pub k: u64,
    /// Particles launched by this producer (the same in every message of a stream).
    pub particles: u64,
    /// Particles that reached node k (7 <= count <= particles).
    pub count: u64,
    /// Particles inside the keep-out ball: ||r - r_c|| <= r_min.
    pub violations_ball: u64,
    /// Particles violating the tangent half-space: n^T (r - r_c) < r_min, with
    /// n = (mu_r - r_c) / ||mu_r - r_c|| from the plan's mean.
    pub violations_halfspace: u64,
    /// Sample mean (LU, VU).
    pub mean: [f64; 6],
    /// Unbiased sample covariance (divisor count - 1), row-major 6x6.
    pub cov: [f64; 36],
}

/// Sent by a producer after its last `NodeStats`, on the `end` service.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::EndOfStream::v3")]
#[repr(C)]
pub struct EndOfStream {
    /// Run id, ASCII, NUL-padded.
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token.
    pub run_token: u64,
    /// The producer whose stream ends (it must have sent statistics).
    pub producer_id: u64,
    /// Number of `NodeStats` messages this producer sent.
    pub nodes_sent: u64,
    /// 0: the producer finished; 1: it gave up (its stream is incomplete).
    pub status: u64,
    /// Wall time of the producer's simulation, s.
    pub elapsed_seconds: f64,
    /// Of the `nodes_sent` data messages, those that did not reach every subscriber
    /// connected when they were sent (a queue full for the whole back-pressure wait).
    pub nodes_undelivered: u64,
    /// The first and the last node of those (both 0 when there are none): the
    /// consumer names the nodes it lacks between them as lost to back-pressure.
    pub first_undelivered: u64,
    pub last_undelivered: u64,
}

/// User header of a snapshot sample (payload: `[SnapshotPoint]`, one per particle).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::SnapshotHeader::v2")]
#[repr(C)]
pub struct SnapshotHeader {
    /// Run id, ASCII, NUL-padded.
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token.
    pub run_token: u64,
    /// The plan version.
    pub plan_version: u64,
    /// The producer (as in its NodeStats).
    pub producer_id: u64,
    /// Node index k (one of the plan's snapshot nodes).
    pub k: u64,
    /// Number of points in the payload slice.
    pub count: u64,
}

/// One particle's position at a snapshot node (LU, rotating frame, barycentric).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::SnapshotPoint::v2")]
#[repr(C)]
pub struct SnapshotPoint {
    pub r: [f64; 3],
}

/// Fractional bits of the fixed-point deviations in [`ShardSums`]: a particle's
/// deviation z (in planned sigmas) travels as q = round(z 2^28).
pub const SUMS_FRAC_BITS: u64 = 28;
/// Distinct entries of a symmetric 6x6 matrix (upper triangle, row-major).
pub const SUMS_OUTER: usize = 21;

/// One shard's exact partial sums at one node: what a shard of a run (a contiguous
/// range of its particles) publishes instead of moments, so that the consumer merges
/// the shards exactly (integer additions) and gets the very bits of an unsharded run.
///
/// Each in-range particle contributes z_i = (x_i - center_i) / scale_i, rounded to
/// q_i = round(z_i 2^28) (ties to even). `sum` holds the sums of q (6 numbers),
/// `sum_outer` the sums of q_i q_j over the upper triangle in row-major order
/// ((0,0), (0,1), ..., (0,5), (1,1), ..., (5,5); 21 numbers). Each is a signed 128-bit
/// integer written as two 64-bit words, **low word first**: `sum[2 m]` is the low 64
/// bits, `sum[2 m + 1]` the high 64 bits (two's complement over the 128 bits), so on
/// a little-endian machine each pair has exactly the bytes of an i128. Plain u64
/// pairs because i128 has alignment 16 in Rust and no C or Python equivalent.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::ShardSums::v1")]
#[repr(C)]
pub struct ShardSums {
    /// Run id, ASCII, NUL-padded.
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token of the plan these sums were computed from.
    pub run_token: u64,
    /// The plan version these sums were computed from.
    pub plan_version: u64,
    /// Producer id (random, per producer instance; a restarted shard uses a new one).
    pub producer_id: u64,
    /// Node index k, 0..N-1.
    pub k: u64,
    /// This shard's index, 0..shard_count.
    pub shard: u64,
    /// Shards of the run.
    pub shard_count: u64,
    /// First particle index of the shard's range (see [`crate::shard::range`]).
    pub first: u64,
    /// One past the last particle index of the range.
    pub end: u64,
    /// Particles of the whole run (all shards).
    pub particles: u64,
    /// Particles of the range in range at node k.
    pub count: u64,
    /// Particles of the range that left the statistics at node k or before
    /// (count + diverged = end - first).
    pub diverged: u64,
    /// Counted particles inside the keep-out ball.
    pub violations_ball: u64,
    /// Counted particles beyond the tangent half-space.
    pub violations_halfspace: u64,
    /// Fractional bits of q ([`SUMS_FRAC_BITS`]).
    pub frac_bits: u64,
    /// Centre of the deviations: the plan's mean at node k (LU, VU).
    pub center: [f64; 6],
    /// Scales of the deviations: sqrt(P_k,ii) of the plan's covariance.
    pub scale: [f64; 6],
    /// Sums of q, as (low, high) word pairs.
    pub sum: [u64; 12],
    /// Sums of q_i q_j, packed upper triangle, as (low, high) word pairs.
    pub sum_outer: [u64; 2 * SUMS_OUTER],
}

/// An i128 as its (low, high) 64-bit words.
pub fn i128_words(v: i128) -> [u64; 2] {
    [v as u64, (v >> 64) as u64]
}

/// The i128 of (low, high) 64-bit words.
pub fn i128_of_words(w: [u64; 2]) -> i128 {
    (i128::from(w[1] as i64) << 64) | i128::from(w[0])
}

/// User header of a particle cloud (payload: `[CloudPoint]`, the `count` particles'
/// states, then, when `twin` is 1, their exactly Gaussian twins in the same order).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::CloudHeader::v1")]
#[repr(C)]
pub struct CloudHeader {
    /// Run id, ASCII, NUL-padded.
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token.
    pub run_token: u64,
    /// The plan version.
    pub plan_version: u64,
    /// The producer (as in its NodeStats).
    pub producer_id: u64,
    /// Node index k.
    pub k: u64,
    /// Particles in the cloud: the producer's first ones by particle index that
    /// reached node k, in index order (1..=[`MAX_CLOUD_POINTS`]).
    pub count: u64,
    /// 1 when the payload also holds the twin cloud (the same particles' random draws
    /// through the linearized dynamics), else 0.
    pub twin: u64,
}

/// One particle's state in a cloud (LU, VU; rotating frame, barycentric).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::CloudPoint::v1")]
#[repr(C)]
pub struct CloudPoint {
    pub x: [f64; 6],
}

/// `EndOfStream::status`: the producer finished normally.
pub const EOS_COMPLETE: u64 = 0;
/// `EndOfStream::status`: the producer gave up.
pub const EOS_ABORTED: u64 = 1;

/// The monitor's verdict at one node (the numbers of klguard's `Verdict`).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::Verdict::v2")]
#[repr(C)]
pub struct Verdict {
    /// Run id, ASCII, NUL-padded.
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token.
    pub run_token: u64,
    /// The plan version the verdict was made against.
    pub plan_version: u64,
    /// Node index k.
    pub k: u64,
    /// Node time, TU.
    pub t: f64,
    /// Valid entries of the per-gamma arrays (= PlanHeader::gamma_count).
    pub gamma_count: u64,
    /// Flag bits, see [`flag_bits`].
    pub flags: u64,
    /// Relative-entropy bound per gamma, Euler at the nodes (nats).
    pub kld_bound: [f64; MAX_GAMMAS],
    /// Relative-entropy bound per gamma, fine integration (nats).
    pub kld_bound_fine: [f64; MAX_GAMMAS],
    /// Gaussian KLD of the Monte Carlo moments from the plan (surrogate truth), nats.
    pub kld_surrogate: f64,
    /// Expected surrogate under exact sampling (bias floor), nats.
    pub kld_floor: f64,
    /// Level above which the surrogate counts as exceeding a bound, nats.
    pub kld_threshold: f64,
    /// Non-Gaussian part of the relative entropy (k-NN estimate), nats; NaN where
    /// unavailable.
    pub kld_nongaussian: f64,
    /// Its standard error, nats; NaN where unavailable.
    pub kld_nongaussian_se: f64,
    /// Estimate of the truth's relative entropy (surrogate plus non-Gaussian part),
    /// nats; NaN where unavailable.
    pub kld_truth_estimate: f64,
    /// Its standard error, nats; NaN where unavailable.
    pub kld_truth_estimate_se: f64,
    /// Nominal risk of the tangent half-space.
    pub risk_nominal_halfspace: f64,
    /// Nominal risk of the keep-out ball.
    pub risk_nominal_ball: f64,
    /// Ball risk under N(mean_MC, cov_MC).
    pub risk_surrogate_ball: f64,
    /// Fraction of particles inside the ball.
    pub risk_empirical: f64,
    /// Binomial confidence interval of `risk_empirical`.
    pub risk_empirical_ci: [f64; 2],
    /// Robust ball-risk bound per gamma, in [0, 1].
    pub risk_bound_ball: [f64; MAX_GAMMAS],
    /// lambda* of the ball bound per gamma; +infinity where there is no finite
    /// minimizer.
    pub lambda_star_ball: [f64; MAX_GAMMAS],
    /// Robust half-space bound per gamma, in [0, 1].
    pub risk_bound_halfspace: [f64; MAX_GAMMAS],
    /// lambda* of the half-space bound per gamma; +infinity where there is no finite
    /// minimizer, NaN where unavailable.
    pub lambda_star_halfspace: [f64; MAX_GAMMAS],
}

/// Bits of [`Verdict::flags`]. Each flag has one bit and one name, the name it has
/// in report.json; [`flag_bits::ALL`] lists them in bit order.
pub mod flag_bits {
    pub const SURROGATE_EXCEEDS_BOUND: u64 = 1 << 0;
    pub const ROBUST_BOUND_EXCEEDS_TOLERANCE: u64 = 1 << 1;
    pub const NOMINAL_EXCEEDS_TOLERANCE: u64 = 1 << 2;
    pub const SURROGATE_RISK_EXCEEDS_NOMINAL: u64 = 1 << 3;
    pub const EMPIRICAL_RISK_EXCEEDS_NOMINAL: u64 = 1 << 4;
    pub const EMPIRICAL_EXCEEDS_TOLERANCE: u64 = 1 << 5;
    pub const TRUTH_ESTIMATE_EXCEEDS_BOUND: u64 = 1 << 6;
    pub const BOUND_NEARLY_TIGHT: u64 = 1 << 7;

    /// Every flag: (bit, name).
    pub const ALL: [(u64, &str); 8] = [
        (SURROGATE_EXCEEDS_BOUND, "surrogate_exceeds_bound"),
        (
            ROBUST_BOUND_EXCEEDS_TOLERANCE,
            "robust_bound_exceeds_tolerance",
        ),
        (NOMINAL_EXCEEDS_TOLERANCE, "nominal_exceeds_tolerance"),
        (
            SURROGATE_RISK_EXCEEDS_NOMINAL,
            "surrogate_risk_exceeds_nominal",
        ),
        (
            EMPIRICAL_RISK_EXCEEDS_NOMINAL,
            "empirical_risk_exceeds_nominal",
        ),
        (EMPIRICAL_EXCEEDS_TOLERANCE, "empirical_exceeds_tolerance"),
        (TRUTH_ESTIMATE_EXCEEDS_BOUND, "truth_estimate_exceeds_bound"),
        (BOUND_NEARLY_TIGHT, "bound_nearly_tight"),
    ];

    /// The bit of a flag name.
    pub fn bit(name: &str) -> Option<u64> {
        ALL.iter().find(|(_, n)| *n == name).map(|(b, _)| *b)
    }
}

/// A decision of a process that others act on, on the `control` service. Events
/// carry no sender, so a decision travels as this token-bearing message and the
/// event only wakes the others up.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("klguard::Control::v2")]
#[repr(C)]
pub struct Control {
    /// Run id, ASCII, NUL-padded.
    pub run_id: [u8; RUN_ID_BYTES],
    /// The run token.
    pub run_token: u64,
    /// Role of the sender, see [`role_code`].
    pub sender: u64,
    /// What happened, see [`control_kind`].
    pub kind: u64,
    /// The exit status the sender is about to exit with.
    pub status: u64,
    /// 1 when the run is complete (every node evaluated), else 0.
    pub complete: u64,
    /// Nodes of the plan.
    pub nodes_expected: u64,
    /// Nodes evaluated.
    pub nodes_received: u64,
}

/// `Control::kind` values.
pub mod control_kind {
    /// The monitor wrote its report (complete or partial): everybody may exit.
    pub const RUN_OVER: u64 = 1;
}

/// `Control::sender` values (the roles of a run).
pub mod role_code {
    pub const GUIDANCE: u64 = 1;
    pub const TRUTH: u64 = 2;
    pub const MONITOR: u64 = 3;
    pub const LAUNCHER: u64 = 4;
    /// The relay between hosts (it sends no control message of its own).
    pub const RELAY: u64 = 5;
}

/// Fixed ASCII text, NUL-padded (truncated to leave one NUL).
pub fn fixed_text<const N: usize>(s: &str) -> [u8; N] {
    let mut b = [0u8; N];
    let n = s.len().min(N - 1);
    b[..n].copy_from_slice(&s.as_bytes()[..n]);
    b
}

/// Text of a NUL-padded field.
pub fn text_of(b: &[u8]) -> String {
    let end = b.iter().position(|&x| x == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

macro_rules! zeroed_default {
    ($($t:ty),*) => {$(
        impl $t {
            /// All fields zero (a starting point to fill in).
            pub fn zeroed() -> Self {
                // SAFETY: every field is an integer, a float or an array of them, for
                // which the all-zero bit pattern is a valid value.
                unsafe { core::mem::zeroed() }
            }
        }

        impl Default for $t {
            fn default() -> Self {
                Self::zeroed()
            }
        }
    )*};
}
zeroed_default!(
    PlanHeader,
    PlanNode,
    NodeStats,
    EndOfStream,
    Verdict,
    SnapshotHeader,
    Control,
    ShardSums,
    CloudHeader
);

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn type_names_carry_the_layout_version() {
        // SAFETY: type_name only returns the static name.
        unsafe {
            assert_eq!(PlanHeader::type_name(), type_names::PLAN_HEADER);
            assert_eq!(PlanNode::type_name(), type_names::PLAN_NODE);
            assert_eq!(NodeStats::type_name(), type_names::NODE_STATS);
            assert_eq!(EndOfStream::type_name(), type_names::END_OF_STREAM);
            assert_eq!(Verdict::type_name(), type_names::VERDICT);
            assert_eq!(SnapshotHeader::type_name(), type_names::SNAPSHOT_HEADER);
            assert_eq!(SnapshotPoint::type_name(), type_names::SNAPSHOT_POINT);
            assert_eq!(Control::type_name(), type_names::CONTROL);
            assert_eq!(ShardSums::type_name(), type_names::SHARD_SUMS);
            assert_eq!(CloudHeader::type_name(), type_names::CLOUD_HEADER);
            assert_eq!(CloudPoint::type_name(), type_names::CLOUD_POINT);
        }
    }

    /// The sizes and offsets documented in README.md: the sum of the field sizes
    /// (no padding anywhere), computed here from the field list independently.
    #[test]
    fn layouts_have_no_padding_and_match_the_readme() {
        // run_id, run_token, plan_version, then the fields of each message.
        const ID: usize = 64 + 8 + 8;
        assert_eq!(size_of::<PlanNode>(), ID + 8 + 8 + 8 * (6 + 36 + 18 + 6));
        assert_eq!(size_of::<PlanNode>(), 624);
        assert_eq!(offset_of!(PlanNode, run_token), 64);
        assert_eq!(offset_of!(PlanNode, plan_version), 72);
        assert_eq!(offset_of!(PlanNode, k), 80);
        assert_eq!(offset_of!(PlanNode, mean), 96);
        assert_eq!(offset_of!(PlanNode, cov), 144);
        assert_eq!(offset_of!(PlanNode, gain), 432);
        assert_eq!(offset_of!(PlanNode, chaser), 576);
        assert_eq!(size_of::<NodeStats>(), ID + 6 * 8 + 8 * (6 + 36));
        assert_eq!(size_of::<NodeStats>(), 464);
        assert_eq!(offset_of!(NodeStats, producer_id), 80);
        assert_eq!(offset_of!(NodeStats, mean), 128);
        assert_eq!(offset_of!(NodeStats, cov), 176);
        assert_eq!(size_of::<EndOfStream>(), 64 + 8 + 7 * 8);
        assert_eq!(offset_of!(EndOfStream, elapsed_seconds), 96);
        assert_eq!(offset_of!(EndOfStream, nodes_undelivered), 104);
        assert_eq!(offset_of!(EndOfStream, last_undelivered), 120);
        let header_fields =
            ID + 32 + 8 * 2 + 8 * MAX_GAMMAS + 8 * 8 + 8 * 3 + 8 * 6 + 8 * 5 + STATUS_BYTES + 8 * 6;
        let header_fields = header_fields + 8 + 8 * MAX_SNAPSHOTS + 8;
        assert_eq!(size_of::<PlanHeader>(), header_fields);
        assert_eq!(size_of::<PlanHeader>(), 592);
        assert_eq!(offset_of!(PlanHeader, scenario_digest), 80);
        assert_eq!(offset_of!(PlanHeader, gammas), 128);
        assert_eq!(offset_of!(PlanHeader, mu), 256);
        assert_eq!(offset_of!(PlanHeader, keep_out_lu), 296);
        assert_eq!(offset_of!(PlanHeader, particles), 320);
        assert_eq!(offset_of!(PlanHeader, sdp_status), 432);
        assert_eq!(offset_of!(PlanHeader, plan_seconds), 504);
        assert_eq!(offset_of!(PlanHeader, snapshot_nodes), 520);
        assert_eq!(size_of::<SnapshotHeader>(), ID + 8 * 3);
        assert_eq!(size_of::<SnapshotPoint>(), 24);
        assert_eq!(size_of::<CloudHeader>(), ID + 8 * 4);
        assert_eq!(size_of::<CloudHeader>(), 112);
        assert_eq!(offset_of!(CloudHeader, producer_id), 80);
        assert_eq!(offset_of!(CloudHeader, k), 88);
        assert_eq!(offset_of!(CloudHeader, count), 96);
        assert_eq!(offset_of!(CloudHeader, twin), 104);
        assert_eq!(size_of::<CloudPoint>(), 48);
        let verdict_fields = ID + 8 * 4 + 8 * MAX_GAMMAS * 2 + 8 * 11 + 8 * 2 + 8 * MAX_GAMMAS * 4;
        assert_eq!(size_of::<Verdict>(), verdict_fields);
        assert_eq!(size_of::<Verdict>(), 984);
        assert_eq!(offset_of!(Verdict, kld_surrogate), 368);
        assert_eq!(offset_of!(Verdict, kld_nongaussian), 392);
        assert_eq!(offset_of!(Verdict, risk_bound_ball), 472);
        assert_eq!(offset_of!(Verdict, risk_bound_halfspace), 728);
        assert_eq!(offset_of!(Verdict, lambda_star_halfspace), 856);
        assert_eq!(size_of::<Control>(), 64 + 8 * 7);
        // Identity, 12 counters, centre and scale, 6 + 21 words pairs.
        assert_eq!(
            size_of::<ShardSums>(),
            ID + 8 * 12 + 8 * 12 + 8 * 2 * (6 + SUMS_OUTER)
        );
        assert_eq!(size_of::<ShardSums>(), 704);
        assert_eq!(offset_of!(ShardSums, producer_id), 80);
        assert_eq!(offset_of!(ShardSums, k), 88);
        assert_eq!(offset_of!(ShardSums, shard), 96);
        assert_eq!(offset_of!(ShardSums, first), 112);
        assert_eq!(offset_of!(ShardSums, particles), 128);
        assert_eq!(offset_of!(ShardSums, count), 136);
        assert_eq!(offset_of!(ShardSums, frac_bits), 168);
        assert_eq!(offset_of!(ShardSums, center), 176);
        assert_eq!(offset_of!(ShardSums, scale), 224);
        assert_eq!(offset_of!(ShardSums, sum), 272);
        assert_eq!(offset_of!(ShardSums, sum_outer), 368);
        for a in [
            align_of::<PlanHeader>(),
            align_of::<PlanNode>(),
            align_of::<NodeStats>(),
            align_of::<EndOfStream>(),
            align_of::<Verdict>(),
            align_of::<Control>(),
            align_of::<ShardSums>(),
            align_of::<CloudHeader>(),
            align_of::<CloudPoint>(),
        ] {
            assert_eq!(a, 8);
        }
    }

    #[test]
    fn flags_have_distinct_bits_and_names() {
        let mut seen = 0u64;
        for (i, (bit, name)) in flag_bits::ALL.iter().enumerate() {
            assert_eq!(*bit, 1 << i, "{name}");
            assert_eq!(flag_bits::bit(name), Some(*bit));
            seen |= bit;
        }
        assert_eq!(seen, 0xff);
        assert_eq!(flag_bits::bit("no_such_flag"), None);
    }

    /// The word pairs are the i128's two's complement halves, low first: checked
    /// against the i128's own little-endian bytes, at the extremes and around 2^64.
    #[test]
    fn i128_words_are_low_then_high() {
        for v in [
            0i128,
            1,
            -1,
            i128::MAX,
            i128::MIN,
            (1i128 << 64) - 1,
            1i128 << 64,
            -(1i128 << 64),
            -(1i128 << 64) - 1,
            0x0123_4567_89ab_cdef_fedc_ba98_7654_3210,
            -0x0123_4567_89ab_cdef_fedc_ba98_7654_3210,
        ] {
            let w = i128_words(v);
            let b = v.to_le_bytes();
            assert_eq!(w[0].to_le_bytes(), b[..8], "{v}");
            assert_eq!(w[1].to_le_bytes(), b[8..], "{v}");
            assert_eq!(i128_of_words(w), v);
        }
    }

    #[test]
    fn fixed_text_round_trip() {
        let b: [u8; STATUS_BYTES] = fixed_text("Solved");
        assert_eq!(text_of(&b), "Solved");
        let long: [u8; 4] = fixed_text("abcdef");
        assert_eq!(text_of(&long), "abc");
    }
}
