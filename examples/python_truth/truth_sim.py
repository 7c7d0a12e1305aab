#!/usr/bin/env python3
"""An external truth simulator for klguard, in Python: takes ``klguard-truth``'s place
in a run through the IPC contract (``ipc/README.md``) alone.

It waits for the plan of a run on ``klguard/<run-id>/plan``, propagates particles
through the nonlinear CR3BP SDE under the plan's feedback (as `klguard::montecarlo`),

    dx = [ f(x) + B K(t) (x - mu(t)) ] dt + G dW,   B = [0; I3],  G = [0; sigma_n I3],

and publishes each node's statistics on ``klguard/<run-id>/stats`` as soon as the
particles reach it, then an ``EndOfStream`` on ``klguard/<run-id>/end``; it then stays
(re-delivering the history to late subscribers) until the monitor announces the end
of the run.

Numerics (vectorized across particles with NumPy; state array (6, particles + 1)):

- K(t): linear in time between the node gains K_k and K_k+1 over each interval.
- mu(t): integrated alongside the particles by the same RK4 (it is the last column of
  the state array and feels no control, since x - mu = 0 there), restarted at every
  node from the plan's mean, so the feedback sees the reference the plan assumed.
- Step (``substeps`` per interval, length h): half noise kick v += sigma_n dW / 2, one
  classical RK4 step of the drift, half kick with the same dW ~ N(0, h I3). The noise
  is additive, so this splitting is strong order 1 with a fourth-order drift.
- Statistics at node k: count, sample mean, unbiased covariance (divisor count - 1),
  computed on deviations from the plan's mean (no cancellation), symmetrized.
- Violations, exactly as ``src/risk/keepout.rs`` defines them: ball
  ||r - r_c||^2 <= r_min^2; tangent half-space with n = (mu_r - r_c)/||mu_r - r_c|| from
  the plan's mean, violated when (-n).r > -(n.r_c + r_min); none when mu_r = r_c.
- Divergence: a particle whose state becomes non-finite, or leaves 2^20 planned
  standard deviations, stops contributing (count drops below particles).
- Snapshots: at the nodes the plan header asks for, the positions of the first
  ``snapshot_cap`` live particles go out on ``klguard/<run-id>/snapshot`` before that
  node's statistics (for the figures).
- Clouds: at every node, the 6-D states of the first ``--cloud-points`` live
  particles (default 16384; 0: none) go out on ``klguard/<run-id>/cloud`` before that
  node's statistics, for the monitor's estimate of the non-Gaussian part. No Gaussian
  twin (``twin`` = 0): the monitor calibrates by its table. Clouds are too large to
  keep a run's worth in shared memory, so the simulator waits up to ``--cloud-wait``
  seconds for the monitor's subscription before it starts.
- Randomness: one NumPy PCG64 stream from ``--seed`` (default: the plan's suggestion);
  reproducible for a given seed and particle count, not bit-identical to the Rust one.

Identity: the simulator claims the truth role of the run (exit 6 if another process
holds it), takes the run token from the plan (or requires the one given with
``--run-token``) and repeats it, with the plan version, in every message it sends.

Exit statuses are those of the Rust binaries: 0 ok, 1 failure, 2 usage, 3 a peer died,
4 a wait timed out, 6 the run id is in use.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import sys
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

import iceoryx2 as iox2

import klguard_contract as kc

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_PEER_DIED = 3
EXIT_TIMEOUT = 4
EXIT_IN_USE = 6

PROG = "truth_sim.py"

# A deviation beyond this many planned standard deviations counts as a divergence.
DIVERGED_SIGMAS = 2.0**20


class Failure(Exception):
    """A failure that carries its exit status."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def log(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr, flush=True)


# --- the plan ------------------------------------------------------------------------


@dataclass
class Plan:
    """The plan as received, copied out of shared memory (normalized units)."""

    header: kc.PlanHeader
    t: np.ndarray  # (N,)
    mean: np.ndarray  # (N, 6)
    cov: np.ndarray  # (N, 6, 6)
    gain: np.ndarray  # (N, 3, 6)
    chaser: np.ndarray  # (N, 6)

    @property
    def n(self) -> int:
        return len(self.t)


def _contract_error(k: Optional[int], field: str, reason: str) -> Failure:
    where = f"node {k}: " if k is not None else ""
    return Failure(EXIT_FAILURE, f"the plan is unusable: {where}field `{field}`: {reason}")


def _check_spd(k: int, c: np.ndarray) -> None:
    """Symmetric to the contract's tolerance and positive definite (Cholesky)."""
    scale = np.sqrt(np.abs(np.outer(np.diag(c), np.diag(c))))
    asym = np.abs(c - c.T) > 1e-8 * scale
    if asym.any():
        i, j = np.argwhere(asym)[0]
        raise _contract_error(k, f"cov[{i}][{j}]", f"not symmetric: {c[i, j]:e} vs {c[j, i]:e}")
    try:
        np.linalg.cholesky(0.5 * (c + c.T))
    except np.linalg.LinAlgError:
        raise _contract_error(k, "cov", "not positive definite") from None


def plan_from_sample(sample, run_bytes: bytes, token: Optional[int]) -> Plan:
    """Copy a plan sample out of shared memory and check it as the Rust consumers do
    (``klguard_ipc::validate::check_plan``, the parts this simulator relies on)."""
    h = kc.PlanHeader.from_buffer_copy(sample.user_header().contents)
    # 0.10 binding: Slice.len() counts bytes; the header's number_of_elements counts
    # elements.
    count = sample.header.number_of_elements
    size = ctypes.sizeof(kc.PlanNode)
    if sample.payload().len() != count * size:
        raise _contract_error(
            None, "payload", f"{sample.payload().len()} bytes for {count} nodes of {size} bytes"
        )
    raw = ctypes.string_at(sample.payload().as_ptr(), count * size)
    nodes = (kc.PlanNode * count).from_buffer_copy(raw)

    if bytes(h.run_id) != run_bytes:
        raise _contract_error(None, "run_id", f"`{kc.text_of(h.run_id)}` is not this run")
    if h.run_token == 0 or (token is not None and h.run_token != token):
        raise _contract_error(None, "run_token", f"{h.run_token:016x} is not this launch's token")
    if h.node_count != count or count < 2:
        raise _contract_error(
            None, "node_count", f"header says {h.node_count} but the plan holds {count} nodes"
        )
    if not 0.0 < h.mu < 0.5:
        raise _contract_error(None, "mu", f"{h.mu} must be in (0, 0.5)")
    for name in ("sigma_n", "keep_out_lu"):
        v = getattr(h, name)
        if not (np.isfinite(v) and v > 0.0):
            raise _contract_error(None, name, f"{v} must be a finite number > 0")
    if h.particles < 2:
        raise _contract_error(None, "particles", f"{h.particles} must be >= 2")
    if h.substeps < 1:
        raise _contract_error(None, "substeps", "0 must be >= 1")
    if h.snapshot_count > kc.MAX_SNAPSHOTS:
        raise _contract_error(None, "snapshot_count", f"{h.snapshot_count} must be at most {kc.MAX_SNAPSHOTS}")
    snaps = list(h.snapshot_nodes[: h.snapshot_count])
    for i, k in enumerate(snaps):
        if k >= count or (i > 0 and k <= snaps[i - 1]):
            raise _contract_error(None, f"snapshot_nodes[{i}]", f"{k} must be a node index, increasing")
    if snaps and h.snapshot_cap == 0:
        raise _contract_error(None, "snapshot_cap", "0 must be >= 1")

    t = np.empty(count)
    mean = np.empty((count, 6))
    cov = np.empty((count, 6, 6))
    gain = np.empty((count, 3, 6))
    chaser = np.empty((count, 6))
    for i, nd in enumerate(nodes):
        if bytes(nd.run_id) != run_bytes:
            raise _contract_error(nd.k, "run_id", f"`{kc.text_of(nd.run_id)}` is not this run")
        if nd.k != i:
            raise _contract_error(nd.k, "k", f"{nd.k} at slice position {i} (must equal it)")
        if nd.run_token != h.run_token:
            raise _contract_error(nd.k, "run_token", "differs from the header's")
        if nd.plan_version != h.plan_version:
            raise _contract_error(nd.k, "plan_version", "differs from the header's")
        t[i] = nd.t
        mean[i] = nd.mean[:]
        cov[i] = np.array(nd.cov[:]).reshape(6, 6)
        gain[i] = np.array(nd.gain[:]).reshape(3, 6)
        chaser[i] = nd.chaser[:]
        for name, v in (("t", t[i : i + 1]), ("mean", mean[i]), ("gain", gain[i]), ("chaser", chaser[i])):
            if not np.isfinite(v).all():
                raise _contract_error(i, name, "not finite")
        _check_spd(i, cov[i])
    if t[0] != 0.0:
        raise _contract_error(0, "t", f"{t[0]} must be 0 at the first node")
    bad = np.nonzero(np.diff(t) <= 0.0)[0]
    if bad.size:
        k = int(bad[0]) + 1
        raise _contract_error(k, "t", f"{t[k]} does not follow node {k - 1} at {t[k - 1]}")
    return Plan(h, t, mean, cov, gain, chaser)


def wait_for_plan(ep: kc.Endpoint, events: kc.Events, sub, timeout_s: float, token: Optional[int]) -> Plan:
    """Announce the subscriber (PLAN_REQUEST), block on the run's events, watch
    guidance's liveness, give up after ``timeout_s`` saying what was awaited."""
    start = time.monotonic()
    last_announce = -1e9
    last_liveness = -1e9
    guidance_seen = False
    while True:
        sample = sub.receive()
        if sample is not None:
            try:
                plan = plan_from_sample(sample, ep.run_bytes, token)
            except Failure as e:
                # Perhaps a leftover of another launch of this run id: keep waiting.
                log(f"plan refused: {e}")
                plan = None
            finally:
                sample.delete()
            if plan is not None:
                given = " (the one given)" if token is not None else ""
                log(
                    f"plan received after {time.monotonic() - start:.3f} s: {plan.n} nodes, "
                    f"run token {plan.header.run_token:016x}{given}"
                )
                return plan
        now = time.monotonic()
        if now - last_announce >= kc.Qos.REANNOUNCE_S:
            events.notify(kc.Event.PLAN_REQUEST)
            last_announce = now
        if now - last_liveness >= kc.Qos.LIVENESS_PERIOD_S:
            last_liveness = now
            alive, dead = ep.peer_state(kc.ROLE_GUIDANCE)
            if alive > 0:
                guidance_seen = True
            elif dead > 0 or guidance_seen:
                raise Failure(
                    EXIT_PEER_DIED,
                    f"klguard-guidance of run {ep.run_id} {'died' if dead else 'exited'} "
                    "before publishing the plan",
                )
        elapsed = time.monotonic() - start
        if elapsed >= timeout_s:
            raise Failure(
                EXIT_TIMEOUT,
                f"timed out after {elapsed:.1f} s waiting for the plan on service "
                f"{kc.service_name(ep.run_id, kc.LEAF_PLAN)} "
                f"(is klguard-guidance running with --run-id {ep.run_id}?)",
            )
        if kc.Event.GUIDANCE_FAILED in events.wait(min(timeout_s - elapsed, kc.Qos.LIVENESS_PERIOD_S)):
            raise Failure(
                EXIT_PEER_DIED, f"klguard-guidance of run {ep.run_id} gave up before publishing the plan"
            )


# --- the Monte Carlo ---------------------------------------------------------------


@dataclass
class Stats:
    k: int
    count: int
    mean: np.ndarray
    cov: np.ndarray
    violations_ball: int
    violations_halfspace: int


def drift(X: np.ndarray, mu: float, K: np.ndarray) -> np.ndarray:
    """f(x) + B K (x - m) for every column of X (6, M), the last column being the
    reference m (whose control is zero)."""
    x, y, z, vx, vy, vz = X
    dx1 = x + mu
    dx2 = dx1 - 1.0
    yz = y * y + z * z
    r1s = dx1 * dx1 + yz
    r2s = dx2 * dx2 + yz
    c1 = (1.0 - mu) / (r1s * np.sqrt(r1s))
    c2 = mu / (r2s * np.sqrt(r2s))
    cs = c1 + c2
    u = K @ (X - X[:, -1:])
    out = np.empty_like(X)
    out[0:3] = X[3:6]
    out[3] = 2.0 * vy + x - c1 * dx1 - c2 * dx2 + u[0]
    out[4] = -2.0 * vx + y - cs * y + u[1]
    out[5] = -cs * z + u[2]
    return out


def rk4(X: np.ndarray, mu: float, h: float, ka: np.ndarray, kb: np.ndarray, kc_: np.ndarray) -> np.ndarray:
    """One classical RK4 step; ka, kb, kc_ are the gains at t, t + h/2, t + h."""
    k1 = drift(X, mu, ka)
    k2 = drift(X + (0.5 * h) * k1, mu, kb)
    k3 = drift(X + (0.5 * h) * k2, mu, kb)
    k4 = drift(X + h * k3, mu, kc_)
    return X + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def node_stats(plan: Plan, k: int, P: np.ndarray) -> Stats:
    """Statistics of the particle columns P (6, n) at node k."""
    n = P.shape[1]
    m_plan = plan.mean[k]
    D = P - m_plan[:, None]
    dm = D.mean(axis=1)
    Dc = D - dm[:, None]
    C = (Dc @ Dc.T) / (n - 1)
    C = 0.5 * (C + C.T)
    rmin = plan.header.keep_out_lu
    rc = plan.chaser[k, :3]
    dx, dy, dz = P[0] - rc[0], P[1] - rc[1], P[2] - rc[2]
    ball = int(np.count_nonzero(dx * dx + dy * dy + dz * dz <= rmin * rmin))
    d = m_plan[:3] - rc
    dn = float(np.sqrt(d @ d))
    if dn > 0.0 and np.isfinite(dn):
        nv = d / dn
        a = -nv
        b = -(float(nv @ rc) + rmin)
        half = int(np.count_nonzero(a[0] * P[0] + a[1] * P[1] + a[2] * P[2] > b))
    else:
        half = 0
    return Stats(k, n, m_plan + dm, C, ball, half)


def simulate(
    plan: Plan,
    particles: int,
    seed: int,
    substeps: int,
    on_node: Callable[[Stats, np.ndarray], None],
) -> float:
    """Run the Monte Carlo; call ``on_node(stats, particles)`` once per node, in order,
    as soon as every particle has reached it (``particles``: the live states, 6 x n). Returns the largest distance between the reference
    integrated over an interval and the plan's mean at its end (a check that the
    plan's means lie on the natural orbit the truth integrates)."""
    rng = np.random.Generator(np.random.PCG64(seed))
    mu = plan.header.mu
    sig = plan.header.sigma_n
    L = np.linalg.cholesky(plan.cov[0])
    P0 = plan.mean[0][:, None] + L @ rng.standard_normal((6, particles))
    X = np.concatenate([P0, plan.mean[0][:, None]], axis=1)
    ref_gap = 0.0
    with np.errstate(all="ignore"):
        for k in range(plan.n):
            if k > 0:
                X[:, -1] = plan.mean[k]  # restart the reference on the plan
            # Divergence: drop particles that are non-finite or absurdly far away.
            sd = np.sqrt(np.diag(plan.cov[k]))
            P = X[:, :-1]
            ok = np.isfinite(P).all(axis=0) & (
                np.abs(P - plan.mean[k][:, None]) <= DIVERGED_SIGMAS * sd[:, None]
            ).all(axis=0)
            if not ok.all():
                X = np.concatenate([P[:, ok], X[:, -1:]], axis=1)
                P = X[:, :-1]
            if P.shape[1] < kc.MIN_COUNT:
                raise Failure(
                    EXIT_FAILURE,
                    f"node {k}: {P.shape[1]} particles left, fewer than {kc.MIN_COUNT} (diverged)",
                )
            on_node(node_stats(plan, k, P), P)
            if k + 1 == plan.n:
                break
            h = (plan.t[k + 1] - plan.t[k]) / substeps
            K0, K1 = plan.gain[k], plan.gain[k + 1]
            npart = X.shape[1] - 1
            sq = np.sqrt(h)
            for j in range(substeps):
                ka = K0 + (K1 - K0) * (j / substeps)
                kb = K0 + (K1 - K0) * ((j + 0.5) / substeps)
                kc_ = K0 + (K1 - K0) * ((j + 1.0) / substeps)
                kick = (0.5 * sig * sq) * rng.standard_normal((3, npart))
                X[3:6, :npart] += kick
                X = rk4(X, mu, h, ka, kb, kc_)
                X[3:6, :npart] += kick
            ref_gap = max(ref_gap, float(np.max(np.abs(X[:, -1] - plan.mean[k + 1]))))
    return ref_gap


# --- the process ----------------------------------------------------------------------


def stats_message(run_bytes: bytes, h: kc.PlanHeader, producer_id: int, particles: int, s: Stats) -> kc.NodeStats:
    m = kc.NodeStats()
    ctypes.memmove(m.run_id, run_bytes, kc.RUN_ID_BYTES)
    m.run_token = h.run_token
    m.plan_version = h.plan_version
    m.producer_id = producer_id
    m.k = s.k
    m.particles = particles
    m.count = s.count
    m.violations_ball = s.violations_ball
    m.violations_halfspace = s.violations_halfspace
    m.mean[:] = s.mean.tolist()
    m.cov[:] = s.cov.ravel().tolist()
    return m


def send_snapshot(publisher, run_bytes: bytes, h: kc.PlanHeader, producer_id: int, k: int, r: np.ndarray) -> int:
    """Publish particle positions r (n x 3, LU) of node k; the number of subscribers
    reached."""
    n = r.shape[0]
    sample = publisher.loan_slice_uninit(n)
    hdr = sample.user_header().contents
    ctypes.memmove(hdr.run_id, run_bytes, kc.RUN_ID_BYTES)
    hdr.run_token = h.run_token
    hdr.plan_version = h.plan_version
    hdr.producer_id = producer_id
    hdr.k = k
    hdr.count = n
    data = np.ascontiguousarray(r, dtype=np.float64)
    ctypes.memmove(sample.payload().as_ptr(), data.ctypes.data, data.nbytes)
    return sample.assume_init().send()


def send_cloud(publisher, run_bytes: bytes, h: kc.PlanHeader, producer_id: int, k: int, x: np.ndarray) -> int:
    """Publish the states x (n x 6, LU and VU) of node k's first particles, without a
    twin; the number of subscribers reached."""
    n = x.shape[0]
    sample = publisher.loan_slice_uninit(n)
    hdr = sample.user_header().contents
    ctypes.memmove(hdr.run_id, run_bytes, kc.RUN_ID_BYTES)
    hdr.run_token = h.run_token
    hdr.plan_version = h.plan_version
    hdr.producer_id = producer_id
    hdr.k = k
    hdr.count = n
    hdr.twin = 0
    data = np.ascontiguousarray(x, dtype=np.float64)
    ctypes.memmove(sample.payload().as_ptr(), data.ctypes.data, data.nbytes)
    return sample.assume_init().send()


def wait_for_subscriber(ep: kc.Endpoint, events: kc.Events, service, timeout_s: float) -> None:
    """Until the stats service has a subscriber (only needed beyond the history depth)."""
    start = time.monotonic()
    while service.dynamic_config.number_of_subscribers == 0:
        elapsed = time.monotonic() - start
        if elapsed >= timeout_s:
            raise Failure(
                EXIT_TIMEOUT,
                f"timed out after {elapsed:.1f} s waiting for a subscriber on "
                f"{kc.service_name(ep.run_id, kc.LEAF_STATS)} (is klguard-monitor running?)",
            )
        if kc.Event.MONITOR_FAILED in events.wait(min(timeout_s - elapsed, kc.Qos.LIVENESS_PERIOD_S)):
            raise Failure(EXIT_PEER_DIED, "klguard-monitor gave up")


def run_over(control, run_bytes: bytes, token: int) -> bool:
    """Whether the monitor's RUN_OVER message (this run, this token) has arrived."""
    over = False
    while True:
        sample = control.receive()
        if sample is None:
            return over
        c = kc.Control.from_buffer_copy(sample.payload().contents)
        sample.delete()
        if (
            bytes(c.run_id) == run_bytes
            and c.run_token == token
            and c.sender == kc.ROLE_CODES[kc.ROLE_MONITOR]
            and c.kind == kc.CONTROL_RUN_OVER
        ):
            over = True


def linger(ep: kc.Endpoint, events: kc.Events, control, token: int, publishers, timeout_s: float) -> None:
    """Keep the stream's history available (delivering it to late subscribers) until
    the monitor announces RUN_OVER (its control message; the event only wakes us),
    exits, dies, or ``timeout_s`` passes."""
    start = time.monotonic()
    monitor_seen = False
    while True:
        if run_over(control, ep.run_bytes, token):
            return
        for p in publishers:
            p.update_connections()
        alive, dead = ep.peer_state(kc.ROLE_MONITOR)
        if alive > 0:
            monitor_seen = True
        elif dead > 0 or monitor_seen:
            # The announcement precedes the monitor's exit: look once more.
            if run_over(control, ep.run_bytes, token):
                return
            what = "died" if dead > 0 else "is gone (killed or exited)"
            raise Failure(EXIT_PEER_DIED, f"klguard-monitor {what} before announcing the end of the run")
        elapsed = time.monotonic() - start
        if elapsed >= timeout_s:
            log(
                f"no end of run announced within {timeout_s:.0f} s "
                "(awaited RUN_OVER from klguard-monitor); exiting"
            )
            return
        ids = events.wait(min(timeout_s - elapsed, kc.Qos.LIVENESS_PERIOD_S))
        if kc.Event.STATS_SUBSCRIBED in ids:
            # A late monitor: deliver the history now and tell it to look.
            for p in publishers:
                p.update_connections()
            events.notify(kc.Event.END_OF_STREAM)


def run(args: argparse.Namespace) -> None:
    ep = kc.Endpoint(args.run_id, kc.ROLE_TRUTH, "python")
    try:
        claim = ep.claim()
    except Exception as e:
        raise Failure(
            EXIT_IN_USE,
            f"run id {args.run_id} is in use: another truth simulator holds "
            f"{kc.claim_name(args.run_id, kc.ROLE_TRUTH)} ({e})",
        ) from None
    events = ep.events()
    done = {"stream_complete": False}
    try:
        produce(ep, events, args, done)
    except BaseException:
        # Giving up before the stream was complete: say so, so that peers waiting on
        # this stream stop at once (a failure while lingering concerns nobody else).
        if not done["stream_complete"]:
            try:
                events.notify(kc.Event.TRUTH_FAILED)
            except Exception:
                pass
        raise
    finally:
        del claim


def produce(ep: kc.Endpoint, events: kc.Events, args: argparse.Namespace, done: dict) -> None:
    plan_sub = ep.plan_subscriber()
    stats_service = ep.stats_service()
    stats_pub = ep.stats_publisher()
    end_pub = ep.end_publisher()
    snapshot_service = ep.snapshot_service()
    control = ep.control_subscriber()
    # Unique per producer instance (random, non-zero): a restarted simulator gets a new one.
    producer_id = int.from_bytes(os.urandom(8), "little") or 1
    log(f"node {ep.name}: waiting for the plan on {kc.service_name(ep.run_id, kc.LEAF_PLAN)}")

    plan = wait_for_plan(ep, events, plan_sub, args.timeout, args.run_token)
    plan_sub.delete()
    h = plan.header
    particles = args.particles if args.particles is not None else h.particles
    seed = args.seed if args.seed is not None else h.seed
    substeps = args.substeps if args.substeps is not None else h.substeps
    if particles < kc.MIN_COUNT:
        raise Failure(
            EXIT_USAGE, f"{particles} particles: a NodeStats needs at least {kc.MIN_COUNT}"
        )
    if plan.n > kc.Qos.STREAM_DEPTH:
        # Beyond the history depth a late monitor would miss the first nodes.
        wait_for_subscriber(ep, events, stats_service, args.timeout)
    snapshot_nodes = set(h.snapshot_nodes[: min(h.snapshot_count, kc.MAX_SNAPSHOTS)])
    snap_pub = ep.snapshot_publisher(h.snapshot_cap)
    cloud_points = min(args.cloud_points, particles, kc.MAX_CLOUD_POINTS)
    cloud_service = ep.cloud_service() if cloud_points > 0 else None
    cloud_pub = ep.cloud_publisher(cloud_points) if cloud_points > 0 else None
    if cloud_service is not None:
        start = time.monotonic()
        while cloud_service.dynamic_config.number_of_subscribers == 0 and time.monotonic() - start < args.cloud_wait:
            time.sleep(0.005)
        if cloud_service.dynamic_config.number_of_subscribers == 0:
            log(
                f"no subscriber to {kc.service_name(ep.run_id, kc.LEAF_CLOUD)} after {args.cloud_wait:.1f} s: "
                "a monitor that joins later gets only the last clouds"
            )
    log(
        f"Monte Carlo: {particles} particles, seed {seed}, {substeps} substeps, {plan.n} nodes, "
        f"snapshots at {sorted(snapshot_nodes)}"
    )

    sent = 0
    # The nodes whose statistics reached fewer subscribers than were connected.
    undelivered: list = []

    def publish(s: Stats, P: np.ndarray) -> None:
        nonlocal sent
        if s.k in snapshot_nodes:
            # Before the node's statistics: a monitor with every node has every snapshot.
            cap = min(h.snapshot_cap, P.shape[1])
            reached = send_snapshot(snap_pub, ep.run_bytes, h, producer_id, s.k, P[0:3, :cap].T)
            wanted = snapshot_service.dynamic_config.number_of_subscribers
            if reached < wanted:
                log(f"node {s.k}: snapshot delivered to {reached} of {wanted} subscribers")
        if cloud_pub is not None:
            n = min(cloud_points, P.shape[1])
            reached = send_cloud(cloud_pub, ep.run_bytes, h, producer_id, s.k, P[:, :n].T)
            wanted = cloud_service.dynamic_config.number_of_subscribers
            if reached < wanted:
                log(f"node {s.k}: particle cloud delivered to {reached} of {wanted} subscribers")
        subscribers = stats_service.dynamic_config.number_of_subscribers
        delivered = stats_pub.send_copy(stats_message(ep.run_bytes, h, producer_id, particles, s))
        if delivered < subscribers:
            undelivered.append(s.k)
            log(f"node {s.k}: statistics delivered to {delivered} of {subscribers} subscribers")
        sent += 1
        events.notify(kc.Event.STATS)

    t0 = time.monotonic()
    outcome: Optional[BaseException] = None
    ref_gap = float("nan")
    try:
        ref_gap = simulate(plan, particles, seed, substeps, publish)
    except BaseException as e:  # the stream must still be ended, then re-raised
        outcome = e
    elapsed = time.monotonic() - t0

    eos = kc.EndOfStream()
    ctypes.memmove(eos.run_id, ep.run_bytes, kc.RUN_ID_BYTES)
    eos.run_token = h.run_token
    eos.producer_id = producer_id
    eos.nodes_sent = sent
    eos.status = kc.EOS_COMPLETE if outcome is None else kc.EOS_ABORTED
    eos.elapsed_seconds = elapsed
    eos.nodes_undelivered = len(undelivered)
    if undelivered:
        eos.first_undelivered = min(undelivered)
        eos.last_undelivered = max(undelivered)
    end_pub.send_copy(eos)
    events.notify(kc.Event.END_OF_STREAM)
    if outcome is not None:
        raise outcome
    done["stream_complete"] = True
    extra = f" ({len(undelivered)} not delivered to every subscriber)" if undelivered else ""
    log(
        f"{sent} nodes published in {elapsed:.3f} s{extra}; reference vs plan means: "
        f"max gap {ref_gap:.2e} over an interval"
    )
    linger(ep, events, control, h.run_token, tuple(p for p in (stats_pub, end_pub, snap_pub, cloud_pub) if p is not None), args.timeout)


def _positive_seconds(s: str) -> float:
    v = float(s)
    if not (np.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"`{s}` must be a positive number of seconds")
    return v


def _positive_int(minimum: int) -> Callable[[str], int]:
    def parse(s: str) -> int:
        v = int(s)
        if v < minimum:
            raise argparse.ArgumentTypeError(f"`{s}` must be >= {minimum}")
        return v

    return parse


def _run_token(s: str) -> int:
    try:
        v = int(s, 16)
    except ValueError:
        v = 0
    if not 0 < v < 2**64 or len(s) > 16:
        raise argparse.ArgumentTypeError(f"`{s}` must be 1 to 16 hex digits, not 0")
    return v


def _run_id(s: str) -> str:
    try:
        return kc.check_run_id(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog=PROG, description="Python Monte Carlo truth simulator for a klguard run"
    )
    # Started by `klguard run --truth-cmd`, the run id and token are in the environment.
    env_run_id = os.environ.get("KLGUARD_RUN_ID")
    env_token = os.environ.get("KLGUARD_RUN_TOKEN")
    ap.add_argument(
        "--run-id",
        required=env_run_id is None,
        default=_run_id(env_run_id) if env_run_id else None,
        type=_run_id,
        help="run id shared by the processes of this run (default: $KLGUARD_RUN_ID)",
    )
    ap.add_argument(
        "--particles", type=_positive_int(kc.MIN_COUNT), help="particles (default: the plan's suggestion)"
    )
    ap.add_argument(
        "--run-token",
        type=_run_token,
        default=_run_token(env_token) if env_token else None,
        help="this launch's run token, hex (default: $KLGUARD_RUN_TOKEN, else the plan's)",
    )
    ap.add_argument(
        "--cloud-points",
        type=_positive_int(0),
        default=16384,
        help="particles per published cloud, the first live ones (0: no clouds; default 16384)",
    )
    ap.add_argument(
        "--cloud-wait",
        type=float,
        default=5.0,
        help="seconds to wait for a cloud subscriber before the Monte Carlo starts (default 5)",
    )
    ap.add_argument("--seed", type=_positive_int(0), help="seed (default: the plan's suggestion)")
    ap.add_argument("--substeps", type=_positive_int(1), help="RK4 steps per interval (default: the plan's)")
    ap.add_argument(
        "--timeout",
        type=_positive_seconds,
        default=60.0,
        help="give up waiting for the plan (and for the monitor) after this long, seconds",
    )
    args = ap.parse_args(argv)
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)

    def terminate(signum, _frame):
        raise Failure(EXIT_FAILURE, f"terminated by signal {signum}")

    # Unwind on SIGTERM so the iceoryx2 node is released cleanly, not left stale.
    signal.signal(signal.SIGTERM, terminate)
    try:
        run(args)
        return EXIT_OK
    except Failure as e:
        log(f"error: {e}")
        return e.code
    except KeyboardInterrupt:
        log("error: interrupted")
        return EXIT_FAILURE
    except Exception as e:
        log(f"error: {type(e).__name__}: {e}")
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
