"""The Zenoh bus between vehicles: publish own state/plan/status, keep the peers' latest values.

Key space (``docs/ARCHITECTURE.md``)::

    formation/<fleet>/<vehicle>/state    StateMsg, >= 10 Hz
    formation/<fleet>/<vehicle>/plan     PlanMsg, every re-plan
    formation/<fleet>/<vehicle>/status   StatusMsg, 1-2 Hz
    formation/<fleet>/<vehicle>/alive    liveliness token (present while the vehicle's session lives)

Usage::

    with ZenohBus(cfg.fleet, cfg.name, cfg.zenoh) as bus:
        bus.publish_state(msg)
        leader = bus.peer_state("leader", now=time.monotonic(), max_age_s=cfg.timeouts.peer_stale_s)

Received payloads are decoded in Zenoh's callback threads; malformed ones (``MessageError``), ones whose
sender name differs from their key (``dropped_foreign``), ones on the keys of a vehicle that is not a
fleet member (``dropped_unauthenticated``, when ``members`` is given), replayed ones (publication number
not above the last accepted one of that sender and kind, or an older vehicle time: ``dropped_replayed``),
far-future ones (vehicle time more than ``zenoh.max_future_s`` ahead of ours: ``dropped_future``) and
our own echoes are dropped and counted, never raised. Drops are logged as a WARNING summary at most
every ``drop_log_period_s`` (and once at close); ``drop_counts()`` is what the vehicle publishes in its
status. The bus stamps every message it puts with its own publication number (``pub_seq``, from 1 per
kind). When a peer's liveliness token goes, its replay window is forgotten (a restarted process counts
from 1 again).

With ``zenoh.tls_*`` set the session speaks mutual TLS only; with ``zenoh.access_control`` it also
loads the access-control document of ``zenoh_security.access_control`` (each member may put only on its
own keys and token), which needs the fleet's ``members``. The latest value per peer and kind is kept with its local receive time (``clock``,
monotonic seconds, injectable for tests) under a lock. A peer counts as alive while its liveliness
token exists (a killed process vanishes in milliseconds, a frozen one after ~0.75 of its lease); data of
a peer that is not alive is never returned by ``peer_state``/``peer_plan``/``peer_status``.

``python -m companion.onboard.bus peer ...`` runs a small demo/test peer (see ``main``); ``benchmark`` measures
latency and CPU cost on loopback.
"""
from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import logging
import os
import resource
import signal
import statistics
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import zenoh

from companion.onboard.config import ZenohConfig, ZenohMode
from companion.onboard.messages import (FlightMode, Message, MessageError, Phase, PlanMsg, StateMsg, StatusMsg, check_name,
                                decode)
from companion.onboard.zenoh_security import ReplayGuard, Verdict, access_control

log = logging.getLogger(__name__)

KEY_ROOT = "formation"


class BusError(RuntimeError):
    """The Zenoh session could not be opened (e.g. a listen address that is not on this host)."""


class Kind(enum.Enum):
    """The per-vehicle keys of the bus."""

    STATE = "state"
    PLAN = "plan"
    STATUS = "status"


_MSG_TYPES = {Kind.STATE: StateMsg, Kind.PLAN: PlanMsg, Kind.STATUS: StatusMsg}


def key(fleet: str, vehicle: str, kind: Kind | str) -> str:
    """``formation/<fleet>/<vehicle>/<kind>`` (kind ``"alive"`` for the liveliness token)."""
    return f"{KEY_ROOT}/{fleet}/{vehicle}/{kind.value if isinstance(kind, Kind) else kind}"


def zenoh_config(cfg: ZenohConfig, fleet: str | None = None, members: Sequence[str] | None = None) -> zenoh.Config:
    """Build the session config from the deployment config.

    Multicast scouting and shared memory follow ``cfg`` (both off by default), gossip scouting is on
    unless disabled, ``transport/link/tx/lease`` is ``cfg.lease_ms`` (the lease that decides how fast
    *this* node is declared dead when it freezes). Empty ``listen``/``connect`` keep Zenoh's defaults.
    With ``cfg.tls``: ``transport/link/tls`` with the CA, our certificate and key for both directions,
    ``enable_mtls`` and ``verify_name_on_connect``; only the ``tls`` and ``quic`` link protocols. With
    ``cfg.access_control``: the document of ``zenoh_security.access_control(fleet, members, readers)``
    (``ValueError`` without ``fleet`` and ``members``).
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode.value))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(cfg.gossip))
    if not cfg.gossip:
        conf.insert_json5("scouting/delay", "0")  # else open() waits 0.5 s for scouting replies
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shm))
    conf.insert_json5("transport/link/tx/lease", str(int(cfg.lease_ms)))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if cfg.tls:
        conf.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": str(cfg.tls_ca),
            "listen_certificate": str(cfg.tls_cert), "listen_private_key": str(cfg.tls_key),
            "connect_certificate": str(cfg.tls_cert), "connect_private_key": str(cfg.tls_key),
            "enable_mtls": True, "verify_name_on_connect": bool(cfg.tls_verify_name)}))
        conf.insert_json5("transport/link/protocols", json.dumps(["tls", "quic"]))
    if cfg.access_control:
        if fleet is None or not members:
            raise ValueError("access control needs the fleet name and its members")
        conf.insert_json5("access_control", json.dumps(access_control(fleet, list(members), list(cfg.readers))))
    return conf


@dataclass(frozen=True)
class Received:
    """A peer's latest message of one kind and when it arrived (``clock`` seconds)."""

    msg: Message
    recv_s: float


@dataclass(frozen=True)
class BusStats:
    """Counters since the bus opened (a snapshot).

    Attributes
    ----------
    published : int
        Messages we put.
    received : int
        Samples that arrived on peers' state/plan/status keys (before any check).
    accepted : int
        Of those, decoded and stored.
    dropped_malformed : int
        Undecodable payloads, or a message kind that does not match its key.
    dropped_foreign : int
        Valid messages whose sender name differs from the key's vehicle (misconfigured or spoofed).
    dropped_unauthenticated : int
        Samples on the keys, and liveliness tokens, of a vehicle that is not a fleet member (only counted
        when the bus knows the members; with access control Zenoh itself already refuses them).
    dropped_replayed : int
        Messages whose publication number is not above the last accepted one of that sender and kind,
        or whose vehicle time is older than the last accepted one.
    dropped_future : int
        Messages stamped more than ``max_future_s`` ahead of our vehicle time (out of range).
    dropped_own : int
        Our own publications echoed back by the session.
    callback_errors : int
        Unexpected exceptions caught in callbacks (should stay 0).
    peers_joined, peers_left : int
        Liveliness token appearances / disappearances.
    """

    published: int = 0
    received: int = 0
    accepted: int = 0
    dropped_malformed: int = 0
    dropped_foreign: int = 0
    dropped_unauthenticated: int = 0
    dropped_replayed: int = 0
    dropped_future: int = 0
    dropped_own: int = 0
    callback_errors: int = 0
    peers_joined: int = 0
    peers_left: int = 0


class ZenohBus:
    """One vehicle's Zenoh session with its publishers, liveliness token and peer tables.

    Parameters
    ----------
    fleet : str
        Key prefix chunk (``VehicleConfig.fleet``).
    vehicle : str
        Our name (``VehicleConfig.name``).
    zenoh_cfg : ZenohConfig
        Session settings (``VehicleConfig.zenoh``).
    clock : callable, optional
        Monotonic seconds used to stamp arrivals (default ``time.monotonic``).
    open_session : callable, optional
        ``zenoh.Config -> session`` (default ``zenoh.open``), injectable for tests.
    passive : bool
        Listen only: no publishers and no liveliness token, so the fleet cannot see this session (the
        swarm monitor); ``publish_*`` raise ``RuntimeError``.
    members : sequence of str, optional
        The fleet's vehicle names: data and tokens of anyone else are dropped (``dropped_unauthenticated``);
        required with ``zenoh_cfg.access_control``.
    vehicle_time : callable, optional
        Our vehicle time now (unix s, or None while unknown), for the far-future check; without it only
        the order of each sender's messages is checked.
    drop_log_period_s : float
        At most one WARNING summary of the drop counters per this many seconds.

    Nothing opens in the constructor: use ``with ZenohBus(...) as bus:`` (or ``open()``/``close()``).
    """

    def __init__(self, fleet: str, vehicle: str, zenoh_cfg: ZenohConfig,
                 clock: Callable[[], float] = time.monotonic,
                 open_session: Callable[[zenoh.Config], zenoh.Session] = zenoh.open, passive: bool = False,
                 members: Sequence[str] | None = None, vehicle_time: Callable[[], float | None] | None = None,
                 drop_log_period_s: float = 10.0):
        self.passive = passive
        self.members = frozenset(check_name(m) for m in members) if members is not None else None
        self._vehicle_time = vehicle_time
        self._guard = ReplayGuard(zenoh_cfg.max_future_s)
        self._pub_seq = {k: 0 for k in Kind}
        self._drop_log_period_s = drop_log_period_s
        self._drop_logged_at: float | None = None
        self._drops_logged: dict[str, int] = {}
        self.fleet = check_name(fleet)
        self.vehicle = check_name(vehicle)
        self.zenoh_cfg = zenoh_cfg
        self._clock = clock
        self._open_session = open_session
        self._session: zenoh.Session | None = None
        self._pubs: dict[Kind, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._latest: dict[tuple[str, Kind], Received] = {}
        self._plan_at_state: dict[str, Received | None] = {}   # a peer's latest plan when its latest state came
        self._alive: set[str] = set()
        self._counts = {f: 0 for f in BusStats.__dataclass_fields__}
        self._prefix = f"{KEY_ROOT}/{fleet}/"

    # -- lifecycle ---------------------------------------------------------------------------------
    def open(self) -> "ZenohBus":
        if self._session is not None:
            return self
        conf = zenoh_config(self.zenoh_cfg, self.fleet, sorted(self.members) if self.members is not None else None)
        try:
            session = self._open_session(conf)
        except Exception as exc:  # zenoh raises ZError, a plain Exception
            msg = str(exc).split(" at /", 1)[0]  # drop the Rust source location
            raise BusError(f"cannot open the Zenoh session (listen {list(self.zenoh_cfg.listen)}, connect "
                           f"{list(self.zenoh_cfg.connect)}): {msg}; fix: listen on an address of this host "
                           "(or port 0) and check zenoh.listen / zenoh.connect") from None
        self._session = session
        try:
            for kind in Kind if not self.passive else ():
                # express: do not batch, state and plans are latency-sensitive and small
                self._pubs[kind] = session.declare_publisher(
                    key(self.fleet, self.vehicle, kind), express=True,
                    priority=zenoh.Priority.INTERACTIVE_HIGH if kind is not Kind.STATUS else zenoh.Priority.DATA)
            for kind in Kind:
                session.declare_subscriber(key(self.fleet, "*", kind), self._make_handler(kind))
            lv = session.liveliness()
            lv.declare_subscriber(key(self.fleet, "*", "alive"), self._on_liveliness, history=True)
            if not self.passive:
                self._token = lv.declare_token(key(self.fleet, self.vehicle, "alive"))
        except BaseException:
            self.close()
            raise
        log.info("bus %s/%s open (zid %s, mode %s)", self.fleet, self.vehicle, session.zid(),
                 self.zenoh_cfg.mode.value)
        return self

    def close(self) -> None:
        """Close the session (undeclares everything; peers see our token vanish). Idempotent."""
        session, self._session = self._session, None
        self._pubs = {}
        if session is not None:
            self._log_drops(force=True)
            try:
                session.close()
            except Exception:  # noqa: BLE001 - closing must not mask the caller's exception
                log.exception("closing the Zenoh session failed")

    def __enter__(self) -> "ZenohBus":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None

    # -- publishing ----------------------------------------------------------------------------------
    def _put(self, kind: Kind, msg: Message) -> None:
        if self.passive:
            raise RuntimeError("this bus is passive: it publishes nothing")
        if msg.vehicle != self.vehicle:
            raise ValueError(f"bus of {self.vehicle!r} cannot publish a message of {msg.vehicle!r}")
        pub = self._pubs.get(kind)
        if pub is None:
            raise RuntimeError("bus is not open")
        with self._lock:
            self._pub_seq[kind] += 1
            n = self._pub_seq[kind]
        pub.put(msg.encode(pub_seq=n))
        with self._lock:
            self._counts["published"] += 1

    def publish_state(self, msg: StateMsg) -> None:
        self._put(Kind.STATE, msg)

    def publish_plan(self, msg: PlanMsg) -> None:
        self._put(Kind.PLAN, msg)

    def publish_status(self, msg: StatusMsg) -> None:
        self._put(Kind.STATUS, msg)

    # -- reading -------------------------------------------------------------------------------------
    def _get(self, name: str, kind: Kind, now: float, max_age_s: float):
        with self._lock:
            if name not in self._alive:
                return None
            r = self._latest.get((name, kind))
        if r is None or now - r.recv_s > max_age_s:
            return None
        return r.msg

    def peer_state(self, name: str, now: float, max_age_s: float) -> StateMsg | None:
        """The peer's latest state if it is alive and the state arrived at most ``max_age_s`` before
        ``now`` (``clock`` seconds); else None."""
        return self._get(name, Kind.STATE, now, max_age_s)

    def peer_plan(self, name: str, now: float, max_age_s: float) -> PlanMsg | None:
        """Like ``peer_state`` for the peer's plan."""
        return self._get(name, Kind.PLAN, now, max_age_s)

    def peer_status(self, name: str, now: float, max_age_s: float) -> StatusMsg | None:
        """Like ``peer_state`` for the peer's status."""
        return self._get(name, Kind.STATUS, now, max_age_s)

    def last_received(self, name: str, kind: Kind) -> Received | None:
        """The latest message of ``kind`` from ``name`` whatever its age or liveliness (e.g. the last
        known position of a lost peer, to keep it as a stopped obstacle)."""
        with self._lock:
            return self._latest.get((name, kind))

    def plan_at_last_state(self, name: str) -> Received | None:
        """The plan of ``name`` that was its latest when its latest state arrived (``None``: none then):
        the plan its vehicle was flying when last heard, which later plans (a companion still publishing
        while it no longer hears its autopilot) do not replace."""
        with self._lock:
            return self._plan_at_state.get(name)

    def alive_peers(self) -> frozenset[str]:
        """Names of the other vehicles whose liveliness token exists now."""
        with self._lock:
            return frozenset(self._alive)

    def known_peers(self) -> frozenset[str]:
        """Every peer ever heard from (alive or not)."""
        with self._lock:
            return frozenset(n for n, _ in self._latest) | frozenset(self._alive)

    @property
    def stats(self) -> BusStats:
        with self._lock:
            return BusStats(**self._counts)

    DROP_REASONS = ("malformed", "foreign", "unauthenticated", "replayed", "future")

    def drop_counts(self) -> dict[str, int]:
        """Dropped input by reason, ``{"zenoh_<reason>": count}`` (what the status message carries)."""
        with self._lock:
            return {f"zenoh_{r}": self._counts[f"dropped_{r}"] for r in self.DROP_REASONS}

    def _drop(self, reason: str, what: str) -> None:
        with self._lock:
            self._counts[f"dropped_{reason}"] += 1
        log.debug("dropped %s: %s", reason, what)
        self._log_drops()

    def _log_drops(self, force: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            counts = {r: self._counts[f"dropped_{r}"] for r in self.DROP_REASONS}
            due = force or self._drop_logged_at is None or now - self._drop_logged_at >= self._drop_log_period_s
            if not due or counts == self._drops_logged or not any(counts.values()):
                return
            self._drop_logged_at, self._drops_logged = now, counts
        log.warning("bus %s/%s dropped input: %s", self.fleet, self.vehicle,
                    ", ".join(f"{k} {v}" for k, v in counts.items()))

    def wait_for(self, predicate: Callable[["ZenohBus"], bool], timeout_s: float) -> bool:
        """Block (real time) until ``predicate(bus)`` holds, re-checked on every arrival; True if it did."""
        deadline = time.monotonic() + timeout_s
        while True:
            if predicate(self):
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            with self._changed:  # woken by arrivals; the 50 ms cap covers a notify between check and wait
                self._changed.wait(min(left, 0.05))

    # -- callbacks (Zenoh threads: never raise) ------------------------------------------------------
    def _peer_of(self, key_expr: str) -> str | None:
        if not key_expr.startswith(self._prefix):
            return None
        rest = key_expr[len(self._prefix):].split("/")
        return rest[0] if len(rest) == 2 else None

    def _make_handler(self, kind: Kind) -> Callable[[zenoh.Sample], None]:
        def handler(sample: zenoh.Sample) -> None:
            try:
                self._on_sample(kind, sample)
            except Exception:  # noqa: BLE001 - a callback must never raise into Zenoh
                log.exception("bus callback failed")
                with self._lock:
                    self._counts["callback_errors"] += 1
        return handler

    def _on_sample(self, kind: Kind, sample: zenoh.Sample) -> None:
        now = self._clock()
        name = self._peer_of(str(sample.key_expr))
        if name == self.vehicle:
            with self._lock:
                self._counts["dropped_own"] += 1
            return
        with self._lock:
            self._counts["received"] += 1
        if sample.kind != zenoh.SampleKind.PUT or name is None:
            self._drop("malformed", f"{sample.kind} on {sample.key_expr}")
            return
        if self.members is not None and name not in self.members:
            self._drop("unauthenticated", f"{kind.value} on the key of non-member {name!r}")
            return
        try:
            msg = decode(sample.payload.to_bytes())
            if not isinstance(msg, _MSG_TYPES[kind]):
                raise MessageError(f"{type(msg).__name__} on a {kind.value} key")
        except MessageError as exc:
            self._drop("malformed", f"{kind.value} from {name}: {exc}")
            return
        if msg.vehicle != name:
            self._drop("foreign", f"{kind.value} of {msg.vehicle!r} published on {name!r}'s key")
            return
        own_t = self._vehicle_time() if self._vehicle_time is not None else None
        with self._lock:
            verdict = self._guard.check(name, kind, msg.pub_seq, msg.t_s, own_t)
        if verdict is Verdict.REPLAYED:
            self._drop("replayed", f"{kind.value} #{msg.pub_seq} t={msg.t_s:.3f} from {name}")
            return
        if verdict is Verdict.FUTURE:
            self._drop("future", f"{kind.value} from {name} stamped {msg.t_s - own_t:.1f} s ahead")
            return
        with self._changed:
            self._latest[(name, kind)] = Received(msg, now)
            if kind is Kind.STATE:
                self._plan_at_state[name] = self._latest.get((name, Kind.PLAN))
            self._counts["accepted"] += 1
            self._changed.notify_all()

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            ke = str(sample.key_expr)
            name = self._peer_of(ke)
            if name is None or not ke.endswith("/alive") or name == self.vehicle:
                return
            if self.members is not None and name not in self.members:
                self._drop("unauthenticated", f"liveliness token of non-member {name!r}")
                return
            with self._changed:
                if sample.kind == zenoh.SampleKind.PUT:
                    if name not in self._alive:
                        self._counts["peers_joined"] += 1
                        log.info("peer %s alive", name)
                    self._alive.add(name)
                else:
                    if name in self._alive:
                        self._counts["peers_left"] += 1
                        log.warning("peer %s lost (liveliness)", name)
                    self._alive.discard(name)
                    self._guard.forget(name, Kind)
                self._changed.notify_all()
        except Exception:  # noqa: BLE001
            log.exception("liveliness callback failed")
            with self._lock:
                self._counts["callback_errors"] += 1


# ----------------------------------------------------------------------------------------------------
# demo peer and benchmark


def _demo_state(name: str, t_s: float, role) -> StateMsg:
    return StateMsg(name, t_s, (t_s % 10.0, 0.0, -2.5), (1.0, 0.0, 0.0), 0.0, role, FlightMode.OFFBOARD,
                    True, Phase.FORMATION)


def _demo_plan(name: str, t_s: float, seq: int) -> PlanMsg:
    from companion.core.elements import Element, Trajectory

    els = tuple(Element(1.0, 0.0, 0.1 * (i % 3), 0.5) for i in range(10))
    return PlanMsg.from_trajectory(name, t_s, seq, Trajectory(t_s, (0.0, 0.0, -2.5), 0.0, els))


def run_peer(fleet: str, name: str, zcfg: ZenohConfig, rate_hz: float, plan_hz: float,
             stop_state_after_s: float | None, stop: threading.Event,
             members: Sequence[str] | None = None) -> BusStats:
    """Publish demo state (``t_s`` = sender's ``time.monotonic()``, so a receiver on the same host can
    measure one-way latency) at ``rate_hz`` and a 10-element plan at ``plan_hz`` until ``stop`` is set.
    After ``stop_state_after_s`` the peer stays alive but publishes nothing (a "stale" peer)."""
    from companion.scenario import Role

    with ZenohBus(fleet, name, zcfg, members=members) as bus:
        t_start = time.monotonic()
        nxt = t_start
        next_plan = t_start
        seq = 0
        while not stop.is_set():
            now = time.monotonic()
            if stop_state_after_s is None or now - t_start < stop_state_after_s:
                bus.publish_state(_demo_state(name, time.monotonic(), Role.FOLLOWER))
                if plan_hz > 0 and now >= next_plan:
                    bus.publish_plan(_demo_plan(name, time.monotonic(), seq))
                    seq += 1
                    next_plan += 1.0 / plan_hz
            nxt += 1.0 / rate_hz  # deadline loop: no drift
            stop.wait(max(0.0, nxt - time.monotonic()))
        return bus.stats


def benchmark(n_msgs: int = 2000, rate_hz: float = 500.0, plan_every: int = 10, certs_dir=None) -> dict:
    """One-way latency and CPU cost of the bus between two sessions of this process on loopback.

    The publisher bus listens on a free loopback TCP port, the subscriber connects to it. State messages carry the send
    time; every ``plan_every``-th message is followed by a 10-element plan. With ``certs_dir`` (a directory
    that ``companion.ground.certs.make_fleet_certs`` fills for ``bench_tx``/``bench_rx``) both sessions
    speak mutual TLS with access control, as a secure fleet does.

    Returns
    -------
    dict
        ``latency_ms`` {p50, p90, p99, max}, ``lost``, ``cpu_us_per_msg`` (both buses' callbacks and the
        publishing, process CPU time / messages sent), ``bytes_state``, ``bytes_plan``, ``startup_s`` (from
        opening the first session until the second sees the first's liveliness token: sessions, link,
        handshakes).
    """
    import socket

    from companion.scenario import Role

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proto = "tcp" if certs_dir is None else "tls"
    ep = f"{proto}/127.0.0.1:{port}"
    lat: list[float] = []
    seen = threading.Event()
    a_cfg = ZenohConfig(listen=(ep,), lease_ms=1000)
    b_cfg = ZenohConfig(listen=(f"{proto}/127.0.0.1:0",), connect=(ep,), lease_ms=1000)
    members = None
    if certs_dir is not None:
        from pathlib import Path

        d = Path(certs_dir)
        members = ["bench_tx", "bench_rx"]
        a_cfg = dataclasses.replace(a_cfg, tls_ca=d / "ca.pem", tls_cert=d / "bench_tx.pem", tls_key=d / "bench_tx.key",
                                    access_control=True)
        b_cfg = dataclasses.replace(b_cfg, tls_ca=d / "ca.pem", tls_cert=d / "bench_rx.pem", tls_key=d / "bench_rx.key",
                                    access_control=True)

    class _Rx(ZenohBus):
        def _on_sample(self, kind, sample):
            super()._on_sample(kind, sample)
            if kind is Kind.STATE:
                r = self.last_received("bench_tx", Kind.STATE)
                if r is not None:
                    lat.append(r.recv_s - r.msg.t_s)
                    seen.set()

    t_open = time.perf_counter()
    with ZenohBus("bench", "bench_tx", a_cfg, members=members) as tx, \
            _Rx("bench", "bench_rx", b_cfg, members=members) as rx:
        if not rx.wait_for(lambda b: "bench_tx" in b.alive_peers(), 5.0):
            raise RuntimeError("benchmark buses did not connect")
        startup_s = time.perf_counter() - t_open
        # warm-up until messages flow (routes are declared asynchronously)
        deadline = time.monotonic() + 5.0
        while not seen.is_set() and time.monotonic() < deadline:
            tx.publish_state(_demo_state("bench_tx", time.monotonic(), Role.LEADER))
            time.sleep(0.01)
        lat.clear()
        plan = _demo_plan("bench_tx", 0.0, 0)
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        nxt = time.monotonic()
        for i in range(n_msgs):
            tx.publish_state(_demo_state("bench_tx", time.monotonic(), Role.LEADER))
            if plan_every and i % plan_every == 0:
                tx.publish_plan(plan)
            nxt += 1.0 / rate_hz
            time.sleep(max(0.0, nxt - time.monotonic()))
        time.sleep(0.2)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        stats = rx.stats
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    ms = sorted(x * 1e3 for x in lat)

    def q(p):
        return ms[min(len(ms) - 1, int(p * len(ms)))] if ms else float("nan")

    return {"messages": n_msgs, "rate_hz": rate_hz, "received": len(ms), "lost": n_msgs - len(ms),
            "latency_ms": {"p50": q(0.5), "p90": q(0.9), "p99": q(0.99), "max": ms[-1] if ms else float("nan"),
                           "mean": statistics.fmean(ms) if ms else float("nan")},
            "cpu_us_per_msg": 1e6 * cpu / n_msgs, "cpu_fraction_of_core": cpu / (n_msgs / rate_hz),
            "bytes_state": len(_demo_state("bench_tx", 0.0, Role.LEADER).encode()),
            "bytes_plan": len(plan.encode()), "dropped_malformed": stats.dropped_malformed,
            "startup_s": startup_s, "transport": "mtls+acl" if certs_dir is not None else "tcp"}


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m companion.onboard.bus peer --fleet F --name N [--listen EP] [--connect EP] ...`` runs a
    demo peer until SIGINT/SIGTERM; ``python -m companion.onboard.bus bench`` prints the benchmark as JSON."""
    ap = argparse.ArgumentParser(prog="python -m companion.onboard.bus", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("peer", help="run a demo peer publishing state and plans")
    p.add_argument("--fleet", required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--lease-ms", type=int, default=1000)
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--plan-hz", type=float, default=2.0)
    p.add_argument("--stop-state-after-s", type=float, default=None)
    p.add_argument("--tls-ca", help="mutual TLS: fleet CA certificate (with --tls-cert, --tls-key)")
    p.add_argument("--tls-cert")
    p.add_argument("--tls-key")
    p.add_argument("--members", help="comma-separated fleet members (enables access control with TLS)")
    b = sub.add_parser("bench", help="measure latency and CPU on loopback")
    b.add_argument("--messages", type=int, default=2000)
    b.add_argument("--rate-hz", type=float, default=500.0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.cmd == "bench":
        print(json.dumps(benchmark(args.messages, args.rate_hz), indent=2))
        return 0
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    from pathlib import Path

    members = args.members.split(",") if args.members else None
    zcfg = ZenohConfig(mode=ZenohMode.PEER, listen=tuple(args.listen), connect=tuple(args.connect),
                       lease_ms=args.lease_ms, tls_ca=Path(args.tls_ca) if args.tls_ca else None,
                       tls_cert=Path(args.tls_cert) if args.tls_cert else None,
                       tls_key=Path(args.tls_key) if args.tls_key else None,
                       access_control=bool(args.tls_ca and members))
    print(f"peer {args.name} pid {os.getpid()} up", flush=True)
    stats = run_peer(args.fleet, args.name, zcfg, args.rate_hz, args.plan_hz, args.stop_state_after_s, stop,
                     members)
    print(f"peer {args.name} done: {stats}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
