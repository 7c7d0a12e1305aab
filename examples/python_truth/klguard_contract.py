"""ctypes mirrors of klguard's IPC contract (crate ``klguard-ipc``, ``ipc/README.md``).

Everything a Python peer of a klguard run needs to talk to the Rust processes over
iceoryx2 (PyPI package ``iceoryx2`` 0.10):

- the payload types, ``ctypes.Structure`` mirrors of the ``#[repr(C)]`` Rust
  structs in ``ipc/src/messages.rs``, field for field, each with a ``type_name()``
  classmethod returning the versioned iceoryx2 type name of the Rust side (iceoryx2
  compares type name, size and alignment; the name carries the layout version because
  iceoryx2 cannot see a reordering of equal-size fields);
- service and node names, event ids and the QoS of every service
  (``ipc/src/services.rs``): iceoryx2 refuses to open a service whose QoS differs
  from the requested one, so a Python peer that creates a service first must create
  it exactly as the Rust peers would;
- :class:`Endpoint`, which opens a run's ports with that QoS, and small helpers for
  run ids, fixed text fields and liveness.

``tests/python_layout.rs`` checks this file against the Rust crate: type names,
sizes, alignments, every field's offset and type, the QoS constants and event ids.

Units are CR3BP normalized (LU, TU, VU = LU/TU), frame the rotating one with the
barycenter at the origin; states are ``[x, y, z, vx, vy, vz]``; matrices row-major.
"""

from __future__ import annotations

import ctypes
import json
import os
import sys
from typing import Any, Dict, Iterable, List, Tuple

import iceoryx2 as iox2

# --- sizes (ipc/src/runid.rs, ipc/src/messages.rs) ---------------------------------

RUN_ID_BYTES = 64
RUN_ID_MAX = 48
MAX_GAMMAS = 16
STATUS_BYTES = 32
MAX_SNAPSHOTS = 8
# Most re-plans of one run: plan versions 1..MAX_REPLANS (ipc/README.md section 13).
MAX_REPLANS = 8

u8 = ctypes.c_uint8
u64 = ctypes.c_uint64
f64 = ctypes.c_double


def _arr(t: Any, n: int) -> Any:
    return t * n


# --- payloads ----------------------------------------------------------------------


class _Payload(ctypes.Structure):
    """Base of the contract payloads: a versioned iceoryx2 type name."""

    TYPE_NAME = ""

    @classmethod
    def type_name(cls) -> str:
        """The iceoryx2 type name the Rust side registers (``#[type_name(...)]``)."""
        return cls.TYPE_NAME


class PlanHeader(_Payload):
    """Everything about the run that is not per node; travels as the user header of
    the plan sample, whose payload is the slice of all ``PlanNode``s."""

    TYPE_NAME = "klguard::PlanHeader::v2"
    _fields_ = [
        ("run_id", _arr(u8, RUN_ID_BYTES)),
        ("run_token", u64),
        ("plan_version", u64),
        ("scenario_digest", _arr(u8, 32)),
        ("node_count", u64),
        ("gamma_count", u64),
        ("gammas", _arr(f64, MAX_GAMMAS)),
        ("mu", f64),
        ("sigma_n", f64),
        ("lu_km", f64),
        ("tu_s", f64),
        ("vu_km_s", f64),
        ("keep_out_lu", f64),
        ("tolerance", f64),
        ("r0", f64),
        ("particles", u64),
        ("seed", u64),
        ("substeps", u64),
        ("orbit_x0", _arr(f64, 6)),
        ("orbit_vy0", f64),
        ("orbit_period_tu", f64),
        ("orbit_closure_error_uncorrected", f64),
        ("orbit_closure_error", f64),
        ("orbit_jacobi", f64),
        ("sdp_status", _arr(u8, STATUS_BYTES)),
        ("sdp_iterations", u64),
        ("sdp_objective", f64),
        ("sdp_relaxation_gap", f64),
        ("sdp_recursion_consistency", f64),
        ("sdp_solve_seconds", f64),
        ("plan_seconds", f64),
        ("snapshot_count", u64),
        ("snapshot_nodes", _arr(u64, MAX_SNAPSHOTS)),
        ("snapshot_cap", u64),
    ]


class PlanNode(_Payload):
    """One reference node: time, mean, planned covariance, gain, chaser state."""

    TYPE_NAME = "klguard::PlanNode::v2"
    _fields_ = [
        ("run_id", _arr(u8, RUN_ID_BYTES)),
        ("run_token", u64),
        ("plan_version", u64),
        ("k", u64),
        ("t", f64),
        ("mean", _arr(f64, 6)),
        ("cov", _arr(f64, 36)),
        ("gain", _arr(f64, 18)),
        ("chaser", _arr(f64, 6)),
    ]


class NodeStats(_Payload):
    """Empirical statistics of one producer's particles at one node."""

    TYPE_NAME = "klguard::NodeStats::v2"
    _fields_ = [
        ("run_id", _arr(u8, RUN_ID_BYTES)),
        ("run_token", u64),
        ("plan_version", u64),
        ("producer_id", u64),
        ("k", u64),
        ("particles", u64),
        ("count", u64),
        ("violations_ball", u64),
        ("violations_halfspace", u64),
        ("mean", _arr(f64, 6)),
        ("cov", _arr(f64, 36)),
    ]


class EndOfStream(_Payload):
    """Sent by a producer after its last ``NodeStats``."""

    TYPE_NAME = "klguard::EndOfStream::v3"
    _fields_ = [
        ("run_id", _arr(u8, RUN_ID_BYTES)),
        ("run_token", u64),
        ("producer_id", u64),
        ("nodes_sent", u64),
        ("status", u64),
        ("elapsed_seconds", f64),
        ("nodes_undelivered", u64),
        ("first_undelivered", u64),
        ("last_undelivered", u64),
    ]


class SnapshotHeader(_Payload):
    """User header of a snapshot sample (payload: the slice of ``SnapshotPoint``)."""

    TYPE_NAME = "klguard::SnapshotHeader::v2"
    _fields_ = [
        ("run_id", _arr(u8, RUN_ID_BYTES)),
        ("run_token", u64),
        ("plan_version", u64),
        ("producer_id", u64),
        ("k", u64),
        ("count", u64),
    ]


class SnapshotPoint(_Payload):
    """One particle's position at a snapshot node (LU, rotating frame, barycentric)."""

    TYPE_NAME = "klguard::SnapshotPoint::v2"
    _fields_ = [("r", _arr(f64, 3))]


class CloudHeader(_Payload):
    """User header of a particle-cloud sample (payload: ``count`` ``CloudPoint`` states,
    then, when ``twin`` is 1, their Gaussian twins in the same order)."""

    TYPE_NAME = "klguard::CloudHeader::v1"
    _fields_ = [
        ("run_id", _arr(u8, RUN_ID_BYTES)),
        ("run_token", u64),
        ("plan_version", u64),
        ("producer_id", u64),
        ("k", u64),
        ("count", u64),
        ("twin", u64),
    ]


class CloudPoint(_Payload):
    """One particle's 6-D state in a cloud (LU, VU; rotating frame, barycentric)."""

    TYPE_NAME = "klguard::CloudPoint::v1"
    _fields_ = [("x", _arr(f64, 6))]


# Most particles per cloud (the monitor's k-NN calibration's largest cloud).
MAX_CLOUD_POINTS = 65536


class Verdict(_Payload):
    """The monitor's verdict at one node."""

    TYPE_NAME = "klguard::Verdict::v2"
    _fields_ = [
        ("run_id", _arr(u8, RUN_ID_BYTES)),
        ("run_token", u64),
        ("plan_version", u64),
        ("k", u64),
        ("t", f64),
        ("gamma_count", u64),
        ("flags", u64),
        ("kld_bound", _arr(f64, MAX_GAMMAS)),
        ("kld_bound_fine", _arr(f64, MAX_GAMMAS)),
        ("kld_surrogate", f64),
        ("kld_floor", f64),
        ("kld_threshold", f64),
        ("kld_nongaussian", f64),
        ("kld_nongaussian_se", f64),
        ("kld_truth_estimate", f64),
        ("kld_truth_estimate_se", f64),
        ("risk_nominal_halfspace", f64),
        ("risk_nominal_ball", f64),
        ("risk_surrogate_ball", f64),
        ("risk_empirical", f64),
        ("risk_empirical_ci", _arr(f64, 2)),
        ("risk_bound_ball", _arr(f64, MAX_GAMMAS)),
        ("lambda_star_ball", _arr(f64, MAX_GAMMAS)),
        ("risk_bound_halfspace", _arr(f64, MAX_GAMMAS)),
        ("lambda_star_halfspace", _arr(f64, MAX_GAMMAS)),
    ]


class Control(_Payload):
    """A decision others act on (RUN_OVER from the monitor), token-bearing: events
    carry no sender, so they only wake a process up."""

    TYPE_NAME = "klguard::Control::v2"
    _fields_ = [
        ("run_id", _arr(u8, RUN_ID_BYTES)),
        ("run_token", u64),
        ("sender", u64),
        ("kind", u64),
        ("status", u64),
        ("complete", u64),
        ("nodes_expected", u64),
        ("nodes_received", u64),
    ]


PAYLOADS = (
    PlanHeader,
    PlanNode,
    NodeStats,
    EndOfStream,
    SnapshotHeader,
    SnapshotPoint,
    Verdict,
    Control,
    CloudHeader,
    CloudPoint,
)

# Verdict.flags: bit -> report.json name (ipc/src/messages.rs flag_bits).
FLAG_BITS = {
    "surrogate_exceeds_bound": 1 << 0,
    "robust_bound_exceeds_tolerance": 1 << 1,
    "nominal_exceeds_tolerance": 1 << 2,
    "surrogate_risk_exceeds_nominal": 1 << 3,
    "empirical_risk_exceeds_nominal": 1 << 4,
    "empirical_exceeds_tolerance": 1 << 5,
    "truth_estimate_exceeds_bound": 1 << 6,
    "bound_nearly_tight": 1 << 7,
}

# Control.kind and Control.sender.
CONTROL_RUN_OVER = 1
ROLE_CODES = {"guidance": 1, "truth": 2, "monitor": 3, "launcher": 4}

# Fewest particles a NodeStats may count (a nonsingular 6x6 sample covariance needs 7).
MIN_COUNT = 7

# EndOfStream.status
EOS_COMPLETE = 0
EOS_ABORTED = 1

# --- services (ipc/src/services.rs) ------------------------------------------------

LEAF_PLAN = "plan"
LEAF_STATS = "stats"
LEAF_END = "end"
LEAF_VERDICT = "verdict"
LEAF_SNAPSHOT = "snapshot"
LEAF_CLOUD = "cloud"
LEAF_CONTROL = "control"
LEAF_EVENTS = "events"
LEAF_CLAIM = "claim"

ROLE_GUIDANCE = "guidance"
ROLE_TRUTH = "truth"
ROLE_MONITOR = "monitor"
ROLE_LAUNCHER = "launcher"


class Event:
    """Event ids on ``klguard/<run-id>/events``. An event only says "look": after any
    wake-up re-check every subscriber and peer; decide from token-bearing messages and
    from liveness, never from an event (it carries no sender)."""

    PLAN_PUBLISHED = 1
    PLAN_REQUEST = 2
    STATS_SUBSCRIBED = 3
    STATS = 4
    END_OF_STREAM = 5
    VERDICT = 6
    RUN_OVER = 7
    PEER_DIED = 8
    GUIDANCE_FAILED = 9
    TRUTH_FAILED = 10
    MONITOR_FAILED = 11
    MAX = 15


class Qos:
    """QoS of every service, as the Rust crate defines it."""

    # Every plan version of a run (the first plan and MAX_REPLANS re-plans).
    PLAN_HISTORY = MAX_REPLANS + 1
    PLAN_BUFFER = PLAN_HISTORY
    STREAM_DEPTH = 1024
    END_DEPTH = 8
    SNAPSHOT_DEPTH = MAX_SNAPSHOTS
    CLOUD_DEPTH = 16
    CLOUD_SUBSCRIBERS = 2
    CONTROL_DEPTH = 8
    MAX_PUBLISHERS = 4
    MAX_SUBSCRIBERS = 4
    MAX_NODES = 16
    # The services every process of a run reads (plan, control): every shard
    # (MAX_SHARDS = 32), beside guidance, the monitor, the launcher and a relay.
    RUN_WIDE_SUBSCRIBERS = 36
    RUN_WIDE_NODES = 72
    MAX_NOTIFIERS = 16
    MAX_LISTENERS = 16
    BACKPRESSURE_TIMEOUT_S = 2.0
    LIVENESS_PERIOD_S = 0.25
    REANNOUNCE_S = 0.5


def service_name(run_id: str, leaf: str) -> str:
    """``klguard/<run-id>/<leaf>``."""
    return f"klguard/{run_id}/{leaf}"


def claim_name(run_id: str, role: str) -> str:
    """``klguard/<run-id>/claim/<role>``: the event service whose creation claims a role."""
    return f"klguard/{run_id}/{LEAF_CLAIM}/{role}"


def node_name(run_id: str, role: str, suffix: str = "") -> str:
    """``klguard/<run-id>/<role>[/<suffix>]``: peers find a producer by this prefix."""
    base = f"klguard/{run_id}/{role}"
    return f"{base}/{suffix}" if suffix else base


# --- run ids and fixed text ---------------------------------------------------------

_RUN_ID_CHARS = set("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789._-")


def check_run_id(text: str) -> str:
    """Validate a run id as the Rust side does; return it or raise ValueError."""
    if not 1 <= len(text) <= RUN_ID_MAX:
        raise ValueError(f"run id `{text}` must be 1 to {RUN_ID_MAX} characters long")
    bad = [c for c in text if c not in _RUN_ID_CHARS]
    if bad:
        raise ValueError(f"run id `{text}` contains {bad[0]!r}; allowed are A-Z a-z 0-9 . _ -")
    return text


def fixed_bytes(text: str, n: int) -> Any:
    """ASCII text as a NUL-padded ``c_uint8 * n`` (truncated to leave one NUL)."""
    raw = text.encode("ascii")[: n - 1]
    return (u8 * n)(*raw)


def text_of(field: Iterable[int]) -> str:
    """The text of a NUL-padded byte field."""
    raw = bytes(field)
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace")


# --- ports --------------------------------------------------------------------------


def _prop(obj: Any, name: str) -> Any:
    """Attribute that the 0.10 binding exposes either as a property or as a method."""
    v = getattr(obj, name)
    return v() if callable(v) else v


class Endpoint:
    """One process's presence in a run: its node and the run's services, opened with
    the contract's QoS (the Python twin of ``klguard_ipc::Endpoint``)."""

    def __init__(self, run_id: str, role: str, suffix: str = "") -> None:
        self.run_id = check_run_id(run_id)
        self.run_bytes = bytes(fixed_bytes(run_id, RUN_ID_BYTES))
        self.role = role
        self.name = node_name(run_id, role, suffix)
        self.node = (
            iox2.NodeBuilder.new()
            .name(iox2.NodeName.new(self.name))
            # Termination signals are left to the program, as on the Rust side.
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )

    def _builder(self, leaf: str) -> Any:
        return self.node.service_builder(iox2.ServiceName.new(service_name(self.run_id, leaf)))

    def plan_service(self) -> Any:
        return (
            self._builder(LEAF_PLAN)
            .publish_subscribe(iox2.Slice[PlanNode])
            .user_header(PlanHeader)
            .history_size(Qos.PLAN_HISTORY)
            .subscriber_max_buffer_size(Qos.PLAN_BUFFER)
            .enable_safe_overflow(True)
            .max_publishers(Qos.MAX_PUBLISHERS)
            .max_subscribers(Qos.RUN_WIDE_SUBSCRIBERS)
            .max_nodes(Qos.RUN_WIDE_NODES)
            .open_or_create()
        )

    def _stream_service(self, leaf: str, payload: Any, depth: int) -> Any:
        return (
            self._builder(leaf)
            .publish_subscribe(payload)
            .history_size(depth)
            .subscriber_max_buffer_size(depth)
            .enable_safe_overflow(False)
            .max_publishers(Qos.MAX_PUBLISHERS)
            .max_subscribers(Qos.MAX_SUBSCRIBERS)
            .max_nodes(Qos.MAX_NODES)
            .open_or_create()
        )

    def stats_service(self) -> Any:
        return self._stream_service(LEAF_STATS, NodeStats, Qos.STREAM_DEPTH)

    def end_service(self) -> Any:
        return self._stream_service(LEAF_END, EndOfStream, Qos.END_DEPTH)

    def verdict_service(self) -> Any:
        return self._stream_service(LEAF_VERDICT, Verdict, Qos.STREAM_DEPTH)

    def control_service(self) -> Any:
        return (
            self._builder(LEAF_CONTROL)
            .publish_subscribe(Control)
            .history_size(Qos.CONTROL_DEPTH)
            .subscriber_max_buffer_size(Qos.CONTROL_DEPTH)
            .enable_safe_overflow(True)
            .max_publishers(Qos.MAX_PUBLISHERS)
            .max_subscribers(Qos.RUN_WIDE_SUBSCRIBERS)
            .max_nodes(Qos.RUN_WIDE_NODES)
            .open_or_create()
        )

    def control_subscriber(self) -> Any:
        return (
            self.control_service()
            .subscriber_builder()
            .buffer_size(Qos.CONTROL_DEPTH)
            .history_request(Qos.CONTROL_DEPTH)
            .create()
        )

    def claim(self) -> Any:
        """Claim this endpoint's role in the run: create (never open) the event
        service ``klguard/<run-id>/claim/<role>`` and keep the returned object for the
        process's life. Raises if another process holds it (the run id is in use)."""
        name = iox2.ServiceName.new(claim_name(self.run_id, self.role))
        return (
            self.node.service_builder(name)
            .event()
            .max_notifiers(1)
            .max_listeners(1)
            .max_nodes(1)
            .disable_notifier_created_event()
            .disable_notifier_dropped_event()
            .create()
        )

    def snapshot_service(self) -> Any:
        return (
            self._builder(LEAF_SNAPSHOT)
            .publish_subscribe(iox2.Slice[SnapshotPoint])
            .user_header(SnapshotHeader)
            .history_size(Qos.SNAPSHOT_DEPTH)
            .subscriber_max_buffer_size(Qos.SNAPSHOT_DEPTH)
            .enable_safe_overflow(False)
            .max_publishers(Qos.MAX_PUBLISHERS)
            .max_subscribers(Qos.MAX_SUBSCRIBERS)
            .max_nodes(Qos.MAX_NODES)
            .open_or_create()
        )

    def cloud_service(self) -> Any:
        return (
            self._builder(LEAF_CLOUD)
            .publish_subscribe(iox2.Slice[CloudPoint])
            .user_header(CloudHeader)
            .history_size(Qos.CLOUD_DEPTH)
            .subscriber_max_buffer_size(Qos.CLOUD_DEPTH)
            .enable_safe_overflow(False)
            .max_publishers(Qos.MAX_PUBLISHERS)
            .max_subscribers(Qos.CLOUD_SUBSCRIBERS)
            .max_nodes(Qos.MAX_NODES)
            .open_or_create()
        )

    def events_service(self) -> Any:
        return (
            self._builder(LEAF_EVENTS)
            .event()
            .event_id_max_value(Event.MAX)
            .max_notifiers(Qos.MAX_NOTIFIERS)
            .max_listeners(Qos.MAX_LISTENERS)
            .max_nodes(Qos.MAX_NODES)
            .notifier_dead_event(iox2.EventId.new(Event.PEER_DIED))
            .disable_notifier_created_event()
            .disable_notifier_dropped_event()
            .open_or_create()
        )

    def plan_subscriber(self) -> Any:
        return (
            self.plan_service()
            .subscriber_builder()
            .buffer_size(Qos.PLAN_BUFFER)
            .history_request(Qos.PLAN_HISTORY)
            .create()
        )

    def _stream_publisher(self, service: Any) -> Any:
        # The Python binding has no backpressure handler (the Rust side retries for
        # BACKPRESSURE_TIMEOUT and then fails the send). RetryUntilDelivered would hang
        # for ever on a dead subscriber, so a full queue discards the sample for that
        # subscriber; send() then reports fewer deliveries and the consumer sees the gap.
        return (
            service.publisher_builder()
            .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
            .create()
        )

    def stats_publisher(self) -> Any:
        return self._stream_publisher(self.stats_service())

    def end_publisher(self) -> Any:
        return self._stream_publisher(self.end_service())

    def snapshot_publisher(self, cap: int) -> Any:
        """Sized for ``cap`` points per snapshot (grows by powers of two if needed)."""
        return (
            self.snapshot_service()
            .publisher_builder()
            .initial_max_slice_len(max(cap, 1))
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
            .create()
        )

    def cloud_publisher(self, cap: int) -> Any:
        """Sized for ``cap`` points per cloud (twins included)."""
        return (
            self.cloud_service()
            .publisher_builder()
            .initial_max_slice_len(max(cap, 1))
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
            .create()
        )

    def events(self) -> "Events":
        f = self.events_service()
        return Events(f.notifier_builder().create(), f.listener_builder().create())

    def peer_state(self, role: str) -> Tuple[int, int]:
        """(alive, dead) nodes of ``role`` in this run. Dead ones are cleaned up on the
        way (which notifies PEER_DIED to the run's listeners)."""
        name = node_name(self.run_id, role)
        prefix = name + "/"
        alive = dead = 0
        for state in iox2.Node.list(iox2.ServiceType.Ipc, iox2.config.global_config()):
            if isinstance(state, iox2.NodeState.Alive):
                kind = "alive"
            elif isinstance(state, iox2.NodeState.Dead):
                kind = "dead"
            else:
                continue
            view = state._0
            details = _prop(view, "details")
            if details is None:
                continue
            n = _prop(details, "name").as_str()
            if n != name and not n.startswith(prefix):
                continue
            if kind == "alive":
                alive += 1
            else:
                dead += 1
                try:
                    view.try_remove_stale_resources()
                except Exception:  # another process may be cleaning it: fine
                    pass
        return alive, dead


class Events:
    """The run's wake-up channel for one process."""

    def __init__(self, notifier: Any, listener: Any) -> None:
        self.notifier = notifier
        self.listener = listener

    def notify(self, event_id: int) -> None:
        self.notifier.notify_with_custom_event_id(iox2.EventId.new(event_id))

    def wait(self, timeout_s: float) -> List[int]:
        """Block until an event arrives or ``timeout_s`` passes; the ids received."""
        t = iox2.Duration.from_secs_f64(max(timeout_s, 0.0))
        return [a.id.as_value for a in self.listener.timed_wait(t)]


# --- layout description, for tests/python_layout.rs ---------------------------------


def _ctype_name(t: Any) -> str:
    """A field's type in Rust notation: ``u64``, ``f64``, ``[u8; 64]``."""
    if issubclass(t, ctypes.Array):
        return f"[{_ctype_name(t._type_)}; {t._length_}]"
    return {ctypes.c_uint8: "u8", ctypes.c_uint64: "u64", ctypes.c_double: "f64"}[t]


def layout() -> Dict[str, Any]:
    """Type names, sizes, alignments, field offsets and types, QoS and event ids."""
    types = {}
    for t in PAYLOADS:
        fields = []
        for name, ft in t._fields_:
            d = getattr(t, name)
            fields.append({"name": name, "offset": d.offset, "size": d.size, "type": _ctype_name(ft)})
        types[t.__name__] = {
            "type_name": iox2.get_type_name(t),
            "size": ctypes.sizeof(t),
            "align": ctypes.alignment(t),
            "fields": fields,
        }
    consts = {k: v for k, v in vars(Qos).items() if k.isupper()}
    events = {k: v for k, v in vars(Event).items() if k.isupper()}
    return {
        "types": types,
        "qos": consts,
        "events": events,
        "run_id_bytes": RUN_ID_BYTES,
        "run_id_max": RUN_ID_MAX,
        "max_gammas": MAX_GAMMAS,
        "max_snapshots": MAX_SNAPSHOTS,
        "max_cloud_points": MAX_CLOUD_POINTS,
        "max_replans": MAX_REPLANS,
        "status_bytes": STATUS_BYTES,
        "eos": {"complete": EOS_COMPLETE, "aborted": EOS_ABORTED},
        "flag_bits": FLAG_BITS,
        "control": {"RUN_OVER": CONTROL_RUN_OVER, "roles": ROLE_CODES},
        "min_count": MIN_COUNT,
        "service_names": {
            leaf: service_name("RUN", leaf)
            for leaf in (
                LEAF_PLAN,
                LEAF_STATS,
                LEAF_END,
                LEAF_VERDICT,
                LEAF_SNAPSHOT,
                LEAF_CLOUD,
                LEAF_CONTROL,
                LEAF_EVENTS,
            )
        },
        "claim_names": {r: claim_name("RUN", r) for r in (ROLE_GUIDANCE, ROLE_TRUTH, ROLE_MONITOR, ROLE_LAUNCHER)},
        "node_names": {r: node_name("RUN", r) for r in (ROLE_GUIDANCE, ROLE_TRUTH, ROLE_MONITOR, ROLE_LAUNCHER)},
    }


if __name__ == "__main__":
    if sys.argv[1:] == ["--layout"]:
        json.dump(layout(), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        sys.stderr.write(f"usage: {os.path.basename(sys.argv[0])} --layout\n")
        sys.exit(2)
