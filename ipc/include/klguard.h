/*
 * klguard.h -- the klguard IPC contract (version 2) for C and C++ peers.
 *
 * The payloads of every klguard service as C structs, field for field the
 * #[repr(C)] structs of the Rust crate klguard-ipc (ipc/src/messages.rs), and the
 * names and numbers a peer needs to talk to klguard over iceoryx2 0.10: iceoryx2 type
 * names (they carry the layout version), service and node names, event ids, QoS,
 * flag bits, limits, exit statuses. ipc/README.md is the contract in prose: the
 * meaning and unit of every field, the rules of a run, and how to use this header
 * with iceoryx2's C and C++ bindings.
 *
 * A test of the repository compiles this header as C11 and as C++17 and compares
 * the size, alignment and offset of every struct and field, every field's type, and
 * every constant with the Rust crate.
 *
 * Units are CR3BP normalized (LU, TU, VU = LU/TU) in the rotating frame, origin at
 * the Earth-Moon barycenter; states are [x, y, z, vx, vy, vz]; matrices row-major
 * (cov[6*i + j] is P_ij; gain[6*i + j] is K_ij, 3 rows, 6 columns). Text fields are
 * ASCII, NUL-padded, with at least one NUL. Every field is 8 bytes wide or an array
 * of them (the two byte arrays are 64 and 32 long): no padding, alignment 8.
 *
 * C++: every struct carries `static constexpr const char* IOX2_TYPE_NAME`, which
 * iceoryx2's C++ binding reads for the payload and user-header type names (a static
 * member does not change the layout).
 */
#ifndef KLGUARD_H
#define KLGUARD_H

#include <stddef.h>
#include <stdint.h>

/* ---- version and limits -------------------------------------------------------- */

#define KLGUARD_CONTRACT_VERSION 2
/* Bytes of the run_id field of every message; a run id has at most 48 characters
   of [A-Za-z0-9._-], not starting with '-'. */
#define KLGUARD_RUN_ID_BYTES 64
#define KLGUARD_RUN_ID_MAX 48
/* Entries of the per-gamma arrays (the plan's gamma_count of them are valid). */
#define KLGUARD_MAX_GAMMAS 16
/* Bytes of PlanHeader.sdp_status. */
#define KLGUARD_STATUS_BYTES 32
/* Entries of PlanHeader.snapshot_nodes. */
#define KLGUARD_MAX_SNAPSHOTS 8
/* Fewest particles a NodeStats may count (a nonsingular 6x6 covariance needs 7). */
#define KLGUARD_MIN_COUNT 7
/* Most nodes a plan may have. */
#define KLGUARD_MAX_NODES 100000
/* ShardSums: fractional bits of the fixed-point deviations, entries of the packed
   upper triangle of their products, most shards of a run. */
#define KLGUARD_SUMS_FRAC_BITS 28
#define KLGUARD_SUMS_OUTER 21
#define KLGUARD_MAX_SHARDS 32
/* Most re-plans of one run: plan versions 1..KLGUARD_MAX_REPLANS (ipc/README.md
   section 13). */
#define KLGUARD_MAX_REPLANS 8

/* ---- iceoryx2 type names (payloads and user headers) --------------------------- */

#define KLGUARD_PLAN_HEADER_TYPE_NAME "klguard::PlanHeader::v2"
#define KLGUARD_PLAN_NODE_TYPE_NAME "klguard::PlanNode::v2"
#define KLGUARD_NODE_STATS_TYPE_NAME "klguard::NodeStats::v2"
#define KLGUARD_VERDICT_TYPE_NAME "klguard::Verdict::v2"
#define KLGUARD_SNAPSHOT_HEADER_TYPE_NAME "klguard::SnapshotHeader::v2"
#define KLGUARD_SNAPSHOT_POINT_TYPE_NAME "klguard::SnapshotPoint::v2"
#define KLGUARD_CONTROL_TYPE_NAME "klguard::Control::v2"
/* The end marker, with its own layout version, 3 (the undelivered count and range). */
#define KLGUARD_END_OF_STREAM_TYPE_NAME "klguard::EndOfStream::v3"
/* A sharded run's truth processes (its own layout version, 1). */
#define KLGUARD_SHARD_SUMS_TYPE_NAME "klguard::ShardSums::v1"
/* The user header of the services without one (what Rust's `()` is called). */
#define KLGUARD_NO_USER_HEADER_TYPE_NAME "()"

/* ---- names ----------------------------------------------------------------------- */

/* Service names: snprintf(buf, n, KLGUARD_SERVICE_FMT, run_id, KLGUARD_LEAF_STATS). */
#define KLGUARD_SERVICE_FMT "klguard/%s/%s"
#define KLGUARD_LEAF_PLAN "plan"
#define KLGUARD_LEAF_STATS "stats"
#define KLGUARD_LEAF_END "end"
#define KLGUARD_LEAF_VERDICT "verdict"
#define KLGUARD_LEAF_SNAPSHOT "snapshot"
#define KLGUARD_LEAF_CONTROL "control"
#define KLGUARD_LEAF_EVENTS "events"
/* The services of a sharded run's truth processes (klguard-truth --shard I/S); an
   outside simulator uses the single-producer services above. */
#define KLGUARD_LEAF_SHARD_SUMS "shards/sums"
#define KLGUARD_LEAF_SHARD_END "shards/end"
#define KLGUARD_LEAF_SHARD_SNAPSHOT "shards/snapshot"
/* The claim of a role: the event service snprintf(buf, n, KLGUARD_CLAIM_FMT, run_id,
   KLGUARD_ROLE_TRUTH), created (never opened) and held for the process's life. */
#define KLGUARD_CLAIM_FMT "klguard/%s/claim/%s"
/* Node names: snprintf(buf, n, KLGUARD_NODE_FMT, run_id, KLGUARD_ROLE_TRUTH); a
   foreign truth simulator may append "/<anything>". */
#define KLGUARD_NODE_FMT "klguard/%s/%s"
#define KLGUARD_ROLE_GUIDANCE "guidance"
#define KLGUARD_ROLE_TRUTH "truth"
#define KLGUARD_ROLE_MONITOR "monitor"
#define KLGUARD_ROLE_LAUNCHER "launcher"

/* The environment of a simulator started by `klguard run --truth-cmd`. */
#define KLGUARD_ENV_RUN_ID "KLGUARD_RUN_ID"
#define KLGUARD_ENV_RUN_TOKEN "KLGUARD_RUN_TOKEN"
#define KLGUARD_ENV_SCENARIO "KLGUARD_SCENARIO"
#define KLGUARD_ENV_OUT "KLGUARD_OUT"

/* ---- event ids on klguard/<run-id>/events (each only means "look now") ----------- */

#define KLGUARD_EVENT_PLAN_PUBLISHED 1
#define KLGUARD_EVENT_PLAN_REQUEST 2
#define KLGUARD_EVENT_STATS_SUBSCRIBED 3
#define KLGUARD_EVENT_STATS 4
#define KLGUARD_EVENT_END_OF_STREAM 5
#define KLGUARD_EVENT_VERDICT 6
#define KLGUARD_EVENT_RUN_OVER 7
#define KLGUARD_EVENT_PEER_DIED 8 /* the service's notifier-dead event */
#define KLGUARD_EVENT_GUIDANCE_FAILED 9
#define KLGUARD_EVENT_TRUTH_FAILED 10
#define KLGUARD_EVENT_MONITOR_FAILED 11
#define KLGUARD_EVENT_ID_MAX 15 /* the service's event id max value */

/* ---- QoS: open every service with exactly these (ipc/README.md section 3) -------- */

#define KLGUARD_QOS_PLAN_HISTORY 9 /* every plan version: KLGUARD_MAX_REPLANS + 1 */
#define KLGUARD_QOS_PLAN_BUFFER 9 /* plan: safe overflow on */
#define KLGUARD_QOS_STREAM_DEPTH 1024 /* stats, verdict: history = buffer */
#define KLGUARD_QOS_END_DEPTH 8
#define KLGUARD_QOS_SNAPSHOT_DEPTH 8
#define KLGUARD_QOS_CONTROL_DEPTH 8 /* control: safe overflow on */
#define KLGUARD_QOS_MAX_PUBLISHERS 4
#define KLGUARD_QOS_MAX_SUBSCRIBERS 4
#define KLGUARD_QOS_MAX_NODES 16
/* Subscribers and nodes of the plan and control services: every shard reads them. */
#define KLGUARD_QOS_RUN_WIDE_SUBSCRIBERS 36
#define KLGUARD_QOS_RUN_WIDE_NODES 72
#define KLGUARD_QOS_MAX_NOTIFIERS 16
#define KLGUARD_QOS_MAX_LISTENERS 16
/* A publisher retries into a full queue at most this long, then drops that sample. */
#define KLGUARD_QOS_BACKPRESSURE_TIMEOUT_MS 2000
/* Liveness checks while waiting; re-announcement of a subscriber until data comes. */
#define KLGUARD_QOS_LIVENESS_PERIOD_MS 250
#define KLGUARD_QOS_REANNOUNCE_MS 500

/* ---- values of fields ------------------------------------------------------------ */

/* EndOfStream.status */
#define KLGUARD_EOS_COMPLETE 0
#define KLGUARD_EOS_ABORTED 1
/* Control.kind */
#define KLGUARD_CONTROL_RUN_OVER 1
/* Control.sender */
#define KLGUARD_ROLE_CODE_GUIDANCE 1
#define KLGUARD_ROLE_CODE_TRUTH 2
#define KLGUARD_ROLE_CODE_MONITOR 3
#define KLGUARD_ROLE_CODE_LAUNCHER 4
/* Verdict.flags bits (their report.json names in lower case). */
#define KLGUARD_FLAG_SURROGATE_EXCEEDS_BOUND (UINT64_C(1) << 0)
#define KLGUARD_FLAG_ROBUST_BOUND_EXCEEDS_TOLERANCE (UINT64_C(1) << 1)
#define KLGUARD_FLAG_NOMINAL_EXCEEDS_TOLERANCE (UINT64_C(1) << 2)
#define KLGUARD_FLAG_SURROGATE_RISK_EXCEEDS_NOMINAL (UINT64_C(1) << 3)
#define KLGUARD_FLAG_EMPIRICAL_RISK_EXCEEDS_NOMINAL (UINT64_C(1) << 4)
#define KLGUARD_FLAG_EMPIRICAL_EXCEEDS_TOLERANCE (UINT64_C(1) << 5)
#define KLGUARD_FLAG_TRUTH_ESTIMATE_EXCEEDS_BOUND (UINT64_C(1) << 6)
#define KLGUARD_FLAG_BOUND_NEARLY_TIGHT (UINT64_C(1) << 7)

/* Exit statuses of every klguard process (a foreign simulator should use them). */
#define KLGUARD_EXIT_OK 0
#define KLGUARD_EXIT_FAILURE 1
#define KLGUARD_EXIT_USAGE 2
#define KLGUARD_EXIT_PEER_DIED 3
#define KLGUARD_EXIT_TIMEOUT 4
#define KLGUARD_EXIT_INCOMPLETE 5
#define KLGUARD_EXIT_IN_USE 6
/* Stopped by SIGHUP, SIGINT, SIGTERM: 128 + the signal. */
#define KLGUARD_EXIT_HUNG_UP 129
#define KLGUARD_EXIT_INTERRUPTED 130
#define KLGUARD_EXIT_TERMINATED 143

#ifdef __cplusplus
#define KLGUARD_TYPE_NAME(name) static constexpr const char* IOX2_TYPE_NAME = name;
#else
#define KLGUARD_TYPE_NAME(name)
#endif

#ifdef __cplusplus
extern "C" {
#endif

/* ---- payloads ---------------------------------------------------------------------- */

/* User header of the plan sample (whose payload is the slice of node_count PlanNodes):
   everything about the run that is not per node. */
typedef struct KlguardPlanHeader {
    KLGUARD_TYPE_NAME(KLGUARD_PLAN_HEADER_TYPE_NAME)
    uint8_t run_id[KLGUARD_RUN_ID_BYTES];
    uint64_t run_token;    /* this launch's token, non-zero: repeat it in every message */
    uint64_t plan_version; /* repeat it in every per-node message */
    uint8_t scenario_digest[32];
    uint64_t node_count; /* N */
    uint64_t gamma_count;
    double gammas[KLGUARD_MAX_GAMMAS];
    double mu;          /* CR3BP mass parameter: the one to integrate with */
    double sigma_n;     /* velocity random walk, VU/sqrt(TU) */
    double lu_km;
    double tu_s;
    double vu_km_s;
    double keep_out_lu; /* r_min, LU */
    double tolerance;
    double r0;
    uint64_t particles; /* suggested */
    uint64_t seed;      /* suggested */
    uint64_t substeps;  /* suggested fixed steps per interval */
    double orbit_x0[6];
    double orbit_vy0;
    double orbit_period_tu;
    double orbit_closure_error_uncorrected;
    double orbit_closure_error;
    double orbit_jacobi;
    uint8_t sdp_status[KLGUARD_STATUS_BYTES];
    uint64_t sdp_iterations;
    double sdp_objective;
    double sdp_relaxation_gap;
    double sdp_recursion_consistency;
    double sdp_solve_seconds;
    double plan_seconds;
    uint64_t snapshot_count;
    uint64_t snapshot_nodes[KLGUARD_MAX_SNAPSHOTS]; /* increasing */
    uint64_t snapshot_cap;                          /* most points per snapshot */
} KlguardPlanHeader;

/* One node of the plan slice; element i has k = i. */
typedef struct KlguardPlanNode {
    KLGUARD_TYPE_NAME(KLGUARD_PLAN_NODE_TYPE_NAME)
    uint8_t run_id[KLGUARD_RUN_ID_BYTES];
    uint64_t run_token;
    uint64_t plan_version;
    uint64_t k;
    double t;         /* TU; t_0 = 0, strictly increasing */
    double mean[6];   /* reference mean on the natural orbit */
    double cov[36];   /* planned covariance, row-major */
    double gain[18];  /* feedback gain, 3x6 row-major: u = K (x - mean) */
    double chaser[6]; /* chaser state; the keep-out ball is centred on its position */
} KlguardPlanNode;

/* One node's statistics from one producer (payload of klguard/<run-id>/stats). */
typedef struct KlguardNodeStats {
    KLGUARD_TYPE_NAME(KLGUARD_NODE_STATS_TYPE_NAME)
    uint8_t run_id[KLGUARD_RUN_ID_BYTES];
    uint64_t run_token;
    uint64_t plan_version;
    uint64_t producer_id; /* random per producer instance */
    uint64_t k;
    uint64_t particles; /* launched by this producer, the same in every message */
    uint64_t count;     /* reached node k: KLGUARD_MIN_COUNT <= count <= particles */
    uint64_t violations_ball;
    uint64_t violations_halfspace;
    double mean[6];
    double cov[36]; /* unbiased (divisor count - 1), row-major */
} KlguardNodeStats;

/* After a producer's last NodeStats (payload of klguard/<run-id>/end). */
typedef struct KlguardEndOfStream {
    KLGUARD_TYPE_NAME(KLGUARD_END_OF_STREAM_TYPE_NAME)
    uint8_t run_id[KLGUARD_RUN_ID_BYTES];
    uint64_t run_token;
    uint64_t producer_id;
    uint64_t nodes_sent;
    uint64_t status; /* KLGUARD_EOS_COMPLETE or KLGUARD_EOS_ABORTED */
    double elapsed_seconds;
    /* Of the nodes_sent NodeStats, those that reached fewer subscribers than were
       connected (send_copy's count), and the first and last such node (0 if none). */
    uint64_t nodes_undelivered;
    uint64_t first_undelivered;
    uint64_t last_undelivered;
} KlguardEndOfStream;

/* User header of a snapshot sample (payload: count KlguardSnapshotPoints). */
typedef struct KlguardSnapshotHeader {
    KLGUARD_TYPE_NAME(KLGUARD_SNAPSHOT_HEADER_TYPE_NAME)
    uint8_t run_id[KLGUARD_RUN_ID_BYTES];
    uint64_t run_token;
    uint64_t plan_version;
    uint64_t producer_id;
    uint64_t k;     /* one of the plan's snapshot_nodes */
    uint64_t count; /* = the slice length, <= snapshot_cap */
} KlguardSnapshotHeader;

/* One particle's position (LU, rotating frame, barycentric). */
typedef struct KlguardSnapshotPoint {
    KLGUARD_TYPE_NAME(KLGUARD_SNAPSHOT_POINT_TYPE_NAME)
    double r[3];
} KlguardSnapshotPoint;

/* The monitor's verdict at one node (payload of klguard/<run-id>/verdict). */
typedef struct KlguardVerdict {
    KLGUARD_TYPE_NAME(KLGUARD_VERDICT_TYPE_NAME)
    uint8_t run_id[KLGUARD_RUN_ID_BYTES];
    uint64_t run_token;
    uint64_t plan_version;
    uint64_t k;
    double t;
    uint64_t gamma_count;
    uint64_t flags; /* KLGUARD_FLAG_* bits */
    double kld_bound[KLGUARD_MAX_GAMMAS];
    double kld_bound_fine[KLGUARD_MAX_GAMMAS];
    double kld_surrogate;
    double kld_floor;
    double kld_threshold;
    double kld_nongaussian;
    double kld_nongaussian_se;
    double kld_truth_estimate;
    double kld_truth_estimate_se;
    double risk_nominal_halfspace;
    double risk_nominal_ball;
    double risk_surrogate_ball;
    double risk_empirical;
    double risk_empirical_ci[2];
    double risk_bound_ball[KLGUARD_MAX_GAMMAS];
    double lambda_star_ball[KLGUARD_MAX_GAMMAS];
    double risk_bound_halfspace[KLGUARD_MAX_GAMMAS];
    double lambda_star_halfspace[KLGUARD_MAX_GAMMAS];
} KlguardVerdict;

/* A decision others act on (payload of klguard/<run-id>/control). */
typedef struct KlguardControl {
    KLGUARD_TYPE_NAME(KLGUARD_CONTROL_TYPE_NAME)
    uint8_t run_id[KLGUARD_RUN_ID_BYTES];
    uint64_t run_token;
    uint64_t sender; /* KLGUARD_ROLE_CODE_* */
    uint64_t kind;   /* KLGUARD_CONTROL_RUN_OVER */
    uint64_t status;
    uint64_t complete;
    uint64_t nodes_expected;
    uint64_t nodes_received;
} KlguardControl;

/* One shard's exact partial sums at one node (payload of
   klguard/<run-id>/shards/sums): each in-range particle contributes
   q_i = round((x_i - center_i) / scale_i * 2^frac_bits); sum holds the 6 sums of q,
   sum_outer the 21 sums of q_i q_j over the upper triangle, row-major. Each sum is a
   signed 128-bit integer as two words, low word first (two's complement). */
typedef struct KlguardShardSums {
    KLGUARD_TYPE_NAME(KLGUARD_SHARD_SUMS_TYPE_NAME)
    uint8_t run_id[KLGUARD_RUN_ID_BYTES];
    uint64_t run_token;
    uint64_t plan_version;
    uint64_t producer_id; /* random per producer instance (a restart uses a new one) */
    uint64_t k;
    uint64_t shard;       /* 0..shard_count */
    uint64_t shard_count;
    uint64_t first;       /* the shard's particle range [first, end) */
    uint64_t end;
    uint64_t particles;   /* of the whole run */
    uint64_t count;       /* of the range, in the statistics at node k */
    uint64_t diverged;    /* count + diverged = end - first */
    uint64_t violations_ball;
    uint64_t violations_halfspace;
    uint64_t frac_bits;   /* KLGUARD_SUMS_FRAC_BITS */
    double center[6];     /* the plan's mean at node k */
    double scale[6];      /* sqrt of the plan's covariance diagonal at node k */
    uint64_t sum[12];
    uint64_t sum_outer[2 * KLGUARD_SUMS_OUTER];
} KlguardShardSums;

#ifdef __cplusplus
} /* extern "C" */
#define KLGUARD_STATIC_ASSERT(cond, msg) static_assert(cond, msg)
#else
#define KLGUARD_STATIC_ASSERT(cond, msg) _Static_assert(cond, msg)
#endif

/* The sizes of ipc/README.md section 4. */
KLGUARD_STATIC_ASSERT(sizeof(KlguardPlanHeader) == 592, "PlanHeader is 592 bytes");
KLGUARD_STATIC_ASSERT(sizeof(KlguardPlanNode) == 624, "PlanNode is 624 bytes");
KLGUARD_STATIC_ASSERT(sizeof(KlguardNodeStats) == 464, "NodeStats is 464 bytes");
KLGUARD_STATIC_ASSERT(sizeof(KlguardEndOfStream) == 128, "EndOfStream is 128 bytes");
KLGUARD_STATIC_ASSERT(sizeof(KlguardSnapshotHeader) == 104, "SnapshotHeader is 104 bytes");
KLGUARD_STATIC_ASSERT(sizeof(KlguardSnapshotPoint) == 24, "SnapshotPoint is 24 bytes");
KLGUARD_STATIC_ASSERT(sizeof(KlguardVerdict) == 984, "Verdict is 984 bytes");
KLGUARD_STATIC_ASSERT(sizeof(KlguardControl) == 120, "Control is 120 bytes");
KLGUARD_STATIC_ASSERT(sizeof(KlguardShardSums) == 704, "ShardSums is 704 bytes");

#endif /* KLGUARD_H */
