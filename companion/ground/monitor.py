"""``swarm-monitor``: a passive observer of a fleet's Zenoh bus (terminal dashboard, JSON, web view).

The monitor joins ``formation/<fleet>/**`` as a Zenoh peer (or client) that only *subscribes*: it
declares no liveliness token and no publisher on any vehicle key, so it can join and leave at any time
without the vehicles noticing (they count peers by their ``.../alive`` tokens). It speaks no MAVLink.

Layers
------
``BusView``
    A frozen copy of the bus tables: the alive set and the latest ``Received`` per (vehicle, kind).
``build_snapshot(view, now, settings, scenario)``
    Pure: the per-vehicle ``VehicleRow`` s and their ``Health`` at monitor time ``now`` (the bus clock,
    monotonic seconds). Ages are local receive ages. The autopilot-link age is the ``link_age_s`` the
    vehicle reported in its last status plus the age of that status.
``Monitor``
    Owns the passive bus, the trails (``Trails``) and the latest snapshot (thread-safe for the web view).
``main``
    The CLI (``python -m companion.ground.monitor`` / ``swarm-monitor``). A fleet with mutual TLS needs
    ``--tls-ca ca.pem --tls-cert monitor.pem --tls-key monitor.key`` (the read-only monitor certificate
    of ``companion.ground.certs --monitor``; the members' access control lets it subscribe, nothing else).
    With TLS and the fleet's members (``--scenario`` or ``--members``) the monitor applies the same access
    control as the members to what it receives, so a member's certificate cannot make it show another
    vehicle's data.

Drop counters: each row shows the input the vehicle dropped (``drops``, from its status: malformed,
foreign, unauthenticated, replayed, far-future Zenoh messages and whatever its MAVLink link counts); the
caption and ``--json`` (``monitor_bus``) also give the monitor's own bus counters.

Health rules (``flag_row``, first match wins)
----------------------------------------------
``LOST``   the vehicle's liveliness token is gone (killed process: within milliseconds; frozen process:
           after ~0.75 of *its* lease) or was never seen.
``STALE``  alive, but no state for more than ``stale_s`` (default 1 s; the peers' ``peer_stale_s``).
``WARN``   a failsafe is active, the last solve is not usable, the status is older than
           ``status_stale_s`` or the plan older than ``plan_stale_s``.
``OK``     otherwise.
"""
from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from companion.onboard.bus import Kind, Received, ZenohBus
from companion.onboard.config import ZenohConfig, ZenohMode
from companion.core.frames import ned_to_cfg
from companion.onboard.messages import Failsafe, PlanMsg, StateMsg, StatusMsg, check_name
from companion.scenario import Role, Scenario

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_NO_JOIN = 2      # the Zenoh session could not be opened
EXIT_NO_DATA = 3      # --once: joined, but heard of no vehicle within --wait-s
EXIT_BAD_ARGS = 4     # bad scenario / option


class MonitorError(RuntimeError):
    """The monitor could not join the bus."""


class Health(enum.Enum):
    """How a vehicle looks from the bus (see the module docstring for the rules)."""

    OK = "ok"
    WARN = "warn"
    STALE = "stale"
    LOST = "lost"


@dataclass(frozen=True)
class MonitorSettings:
    """Thresholds and sizes of the snapshot.

    Attributes
    ----------
    stale_s : float
        A vehicle whose latest state is older than this (local receive age, s) is ``STALE`` (default 1.0).
    status_stale_s : float
        Status is sent at 1-2 Hz: older than this (s) -> ``WARN`` (default 3.0).
    plan_stale_s : float
        A plan older than this (s) -> ``WARN`` (default 5.0; leaders and followers re-plan at ~2 Hz).
    plan_points : int
        Samples of each vehicle's current plan kept in the row (0: none), default 40.
    plan_horizon_s : float
        The sampled part of the plan: from the vehicle's current time up to this far ahead, s.
    """

    stale_s: float = 1.0
    status_stale_s: float = 3.0
    plan_stale_s: float = 5.0
    plan_points: int = 40
    plan_horizon_s: float = 30.0

    def __post_init__(self):
        for k in ("stale_s", "status_stale_s", "plan_stale_s", "plan_horizon_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"MonitorSettings.{k} must be a finite number > 0, got {v!r}")
        if self.plan_points < 0:
            raise ValueError(f"MonitorSettings.plan_points must be >= 0, got {self.plan_points}")


@dataclass(frozen=True)
class BusView:
    """A consistent-enough copy of a bus' tables (alive set, latest value per vehicle and kind)."""

    alive: frozenset[str]
    latest: Mapping[tuple[str, Kind], Received]

    @staticmethod
    def of(bus: ZenohBus) -> "BusView":
        """Read ``bus`` through its public API (a few lock round trips; arrivals may interleave)."""
        alive = bus.alive_peers()
        latest = {}
        for name in bus.known_peers():
            for kind in Kind:
                r = bus.last_received(name, kind)
                if r is not None:
                    latest[(name, kind)] = r
        return BusView(frozenset(alive), latest)

    def names(self) -> list[str]:
        return sorted(self.alive | {n for n, _ in self.latest})


@dataclass(frozen=True)
class VehicleRow:
    """One vehicle as the monitor sees it at ``Snapshot.t_s``. ``None``: not known (yet).

    Positions are in the config frame ``[x_north_m, y_east_m, alt_up_m]`` (as the plots).

    Attributes
    ----------
    name : str
    health : Health
    reasons : tuple of str
        Why the health is not OK (human readable).
    alive : bool
        Its liveliness token exists.
    role, mode, armed, phase
        From its latest state (whatever its age); enums' values as strings.
    state_age_s, plan_age_s, status_age_s : float or None
        Local receive ages, s ("Zenoh age" is ``state_age_s``).
    link_age_s : float or None
        Estimated age of its autopilot link now: reported ``link_age_s`` + ``status_age_s``.
    vehicle_t_s : float or None
        Its vehicle time now (latest state's ``t_s`` + ``state_age_s``), unix s.
    pos_cfg_m, vel_cfg_mps : tuple of 3 floats or None
    yaw_deg : float or None
    slot_error_m : float or None
        Followers with a scenario slot and a live leader plan: distance to the slot target (thesis eq.
        6.1) at its own vehicle time.
    plan_seq : int or None
    plan_cfg_m : tuple of (x, y, alt) tuples
        ``plan_points`` samples of its current plan from ``vehicle_t_s`` on (empty without plan).
    solve_ms, solve_status, failsafe, setpoint_rate_hz, overruns, detail
        From its latest status.
    drops : dict or None
        Input the vehicle dropped since it started, by reason (from its latest status).
    """

    name: str
    health: Health
    reasons: tuple[str, ...]
    alive: bool
    role: str | None = None
    mode: str | None = None
    armed: bool | None = None
    phase: str | None = None
    state_age_s: float | None = None
    plan_age_s: float | None = None
    status_age_s: float | None = None
    link_age_s: float | None = None
    vehicle_t_s: float | None = None
    pos_cfg_m: tuple[float, float, float] | None = None
    vel_cfg_mps: tuple[float, float, float] | None = None
    yaw_deg: float | None = None
    slot_error_m: float | None = None
    plan_seq: int | None = None
    plan_cfg_m: tuple[tuple[float, float, float], ...] = ()
    solve_ms: float | None = None
    solve_status: str | None = None
    failsafe: str | None = None
    setpoint_rate_hz: float | None = None
    overruns: int | None = None
    detail: str | None = None
    drops: Mapping[str, int] | None = None

    @property
    def drops_total(self) -> int | None:
        return None if self.drops is None else sum(self.drops.values())

    def to_json(self) -> dict[str, Any]:
        d = {f: getattr(self, f) for f in self.__dataclass_fields__}
        d["drops"] = None if self.drops is None else dict(self.drops)
        d["health"] = self.health.value
        d["reasons"] = list(self.reasons)
        for k in ("pos_cfg_m", "vel_cfg_mps"):
            if d[k] is not None:
                d[k] = list(d[k])
        d["plan_cfg_m"] = [list(p) for p in self.plan_cfg_m]
        return d


@dataclass(frozen=True)
class Snapshot:
    """The fleet at monitor time ``t_s`` (bus clock, monotonic s)."""

    fleet: str
    t_s: float
    vehicles: tuple[VehicleRow, ...]
    settings: MonitorSettings = field(default_factory=MonitorSettings)

    SCHEMA = 1

    def row(self, name: str) -> VehicleRow:
        for r in self.vehicles:
            if r.name == name:
                return r
        raise KeyError(name)

    def to_json(self) -> dict[str, Any]:
        return {"schema": self.SCHEMA, "fleet": self.fleet, "t_s": self.t_s, "stale_s": self.settings.stale_s,
                "counts": {h.value: sum(r.health is h for r in self.vehicles) for h in Health},
                "vehicles": [r.to_json() for r in self.vehicles]}


# ----------------------------------------------------------------------------------------------------
# pure snapshot building


def _age(r: Received | None, now: float) -> float | None:
    return None if r is None else max(0.0, now - r.recv_s)


def _cfg(v) -> tuple[float, float, float]:
    c = ned_to_cfg(np.asarray(v, float))
    return (float(c[0]), float(c[1]), float(c[2]))


def flag_row(alive: bool, state_age_s: float | None, status: StatusMsg | None, status_age_s: float | None,
             plan_age_s: float | None, settings: MonitorSettings) -> tuple[Health, tuple[str, ...]]:
    """The health rules of the module docstring; returns the health and the reasons for it."""
    if not alive:
        return Health.LOST, ("liveliness token gone",)
    if state_age_s is None:
        return Health.STALE, ("no state received",)
    if state_age_s > settings.stale_s:
        return Health.STALE, (f"state {state_age_s:.1f} s old",)
    why = []
    if status is not None:
        if status.failsafe is not Failsafe.NONE:
            why.append(f"failsafe {status.failsafe.value}")
        if status.solve_status is not None and not status.solve_status.usable:
            why.append(f"solve {status.solve_status.value}")
    if status_age_s is not None and status_age_s > settings.status_stale_s:
        why.append(f"status {status_age_s:.1f} s old")
    if plan_age_s is not None and plan_age_s > settings.plan_stale_s:
        why.append(f"plan {plan_age_s:.1f} s old")
    return (Health.WARN if why else Health.OK), tuple(why)


def _plan_samples(plan: PlanMsg, t_from_s: float | None, settings: MonitorSettings):
    traj = plan.trajectory
    if settings.plan_points <= 0:
        return ()
    t0 = traj.t0_s if t_from_s is None else min(max(traj.t0_s, t_from_s), traj.t_end_s)
    t1 = min(traj.t_end_s, t0 + settings.plan_horizon_s)
    ts = np.linspace(t0, max(t1, t0), settings.plan_points)
    pos = ned_to_cfg(traj.sample_many(ts)[0])
    return tuple((float(p[0]), float(p[1]), float(p[2])) for p in pos)


def _slot_error(state: StateMsg, vehicle_t_s: float, scenario: Scenario | None,
                leader_plan: PlanMsg | None) -> float | None:
    if scenario is None or leader_plan is None or state.role is not Role.FOLLOWER:
        return None
    try:
        spec = scenario.vehicle(state.vehicle)
    except KeyError:
        return None
    if spec.slot is None:
        return None
    from companion.core.follower import slot_positions  # casadi is heavy: only with a scenario

    tgt = slot_positions(leader_plan.trajectory, spec.slot, [vehicle_t_s])[0]
    return float(np.linalg.norm(np.asarray(state.pos_ned_m) - tgt))


def build_snapshot(view: BusView, now: float, settings: MonitorSettings = MonitorSettings(),
                   scenario: Scenario | None = None, fleet: str = "") -> Snapshot:
    """Rows for every vehicle in ``view`` (alive or heard from), sorted leader first then by name.

    Pure: ``now`` is the bus clock (monotonic seconds) the ``Received.recv_s`` stamps are in. Data of a
    lost vehicle is still shown (its last known values) but flagged ``LOST``.
    """
    names = view.names()
    latest = view.latest
    leader_plan = None
    for n in names:
        s = latest.get((n, Kind.STATE))
        p = latest.get((n, Kind.PLAN))
        if (s is not None and s.msg.role is Role.LEADER and p is not None and n in view.alive
                and now - s.recv_s <= settings.stale_s):
            leader_plan = p.msg
    rows = []
    for n in names:
        rs, rp, rst = latest.get((n, Kind.STATE)), latest.get((n, Kind.PLAN)), latest.get((n, Kind.STATUS))
        st: StateMsg | None = rs.msg if rs else None
        status: StatusMsg | None = rst.msg if rst else None
        a_state, a_plan, a_status = _age(rs, now), _age(rp, now), _age(rst, now)
        health, reasons = flag_row(n in view.alive, a_state, status, a_status, a_plan, settings)
        kw: dict[str, Any] = dict(state_age_s=a_state, plan_age_s=a_plan, status_age_s=a_status)
        vt = None
        if st is not None:
            vt = st.t_s + a_state
            kw.update(role=st.role.value, mode=st.mode.value, armed=st.armed, phase=st.phase.value,
                      vehicle_t_s=vt, pos_cfg_m=_cfg(st.pos_ned_m), vel_cfg_mps=_cfg(st.vel_ned_mps),
                      yaw_deg=math.degrees(st.yaw_rad))
            if health in (Health.OK, Health.WARN):
                kw["slot_error_m"] = _slot_error(st, vt, scenario, leader_plan)
        if rp is not None:
            kw.update(plan_seq=rp.msg.seq, plan_cfg_m=_plan_samples(rp.msg, vt, settings))
        if status is not None:
            if st is None:
                kw["phase"] = status.phase.value
            kw.update(solve_ms=status.solve_ms,
                      solve_status=status.solve_status.value if status.solve_status else None,
                      failsafe=status.failsafe.value, setpoint_rate_hz=status.setpoint_rate_hz,
                      overruns=status.overruns, detail=status.detail, drops=status.drops_dict,
                      link_age_s=None if status.link_age_s is None else status.link_age_s + a_status)
        rows.append(VehicleRow(n, health, reasons, n in view.alive, **kw))
    rows.sort(key=lambda r: (r.role != Role.LEADER.value, r.name))
    return Snapshot(fleet, now, tuple(rows), settings)


class Trails:
    """Recent positions per vehicle (config frame), kept by the monitor for the web view.

    ``update(snapshot)`` appends each row's position when it changed its state since the last point and
    at least ``min_step_s`` passed; points older than ``max_age_s`` (snapshot time) are dropped.
    Not thread-safe (the ``Monitor`` holds a lock).
    """

    def __init__(self, max_age_s: float = 30.0, min_step_s: float = 0.2):
        self.max_age_s = max_age_s
        self.min_step_s = min_step_s
        self._pts: dict[str, deque[tuple[float, tuple[float, float, float]]]] = {}

    def update(self, snap: Snapshot) -> None:
        for r in snap.vehicles:
            if r.pos_cfg_m is None or r.health in (Health.LOST, Health.STALE):
                continue
            d = self._pts.setdefault(r.name, deque())
            if not d or snap.t_s - d[-1][0] >= self.min_step_s:
                d.append((snap.t_s, r.pos_cfg_m))
        for d in self._pts.values():
            while d and snap.t_s - d[0][0] > self.max_age_s:
                d.popleft()

    def get(self, name: str) -> list[tuple[float, float, float]]:
        return [p for _, p in self._pts.get(name, ())]


# ----------------------------------------------------------------------------------------------------
# the passive bus and the monitor


class PassiveBus(ZenohBus):
    """A ``ZenohBus`` that only listens (``passive=True``): subscribers on the fleet's state/plan/status keys
    and on the liveliness tokens; no publishers, no token. ``publish_*`` raise ``RuntimeError``."""

    def __init__(self, fleet: str, zenoh_cfg: ZenohConfig, clock: Callable[[], float] = time.monotonic,
                 open_session=None, members: Sequence[str] | None = None):
        kw = {} if open_session is None else {"open_session": open_session}
        # our name only serves to drop "own" echoes: it never appears on the bus
        super().__init__(fleet, f"_monitor_{os.getpid()}", zenoh_cfg, clock=clock, passive=True, members=members,
                         **kw)


class Monitor:
    """The passive bus, the latest snapshot and the trails, refreshed by ``tick()``.

    ``tick()`` reads the bus clock; everything it computes comes from ``build_snapshot``. The web view's
    threads read ``latest()`` / ``web_payload()``.
    """

    def __init__(self, fleet: str, zenoh_cfg: ZenohConfig, settings: MonitorSettings = MonitorSettings(),
                 scenario: Scenario | None = None, clock: Callable[[], float] = time.monotonic,
                 trail_s: float = 30.0, members: Sequence[str] | None = None):
        self.fleet = check_name(fleet)
        self.settings = settings
        self.scenario = scenario
        self.clock = clock
        self.bus = PassiveBus(fleet, zenoh_cfg, clock=clock, members=members)
        self.trails = Trails(trail_s)
        self._lock = threading.Lock()
        self._snap = Snapshot(fleet, clock(), (), settings)

    def open(self) -> "Monitor":
        try:
            self.bus.open()
        except Exception as exc:  # zenoh raises ZError (a plain Exception) on bad endpoints etc.
            raise MonitorError(f"cannot join fleet {self.fleet!r}: {exc}") from exc
        return self

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> "Monitor":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def tick(self) -> Snapshot:
        snap = build_snapshot(BusView.of(self.bus), self.clock(), self.settings, self.scenario, self.fleet)
        with self._lock:
            self._snap = snap
            self.trails.update(snap)
        return snap

    def latest(self) -> Snapshot:
        with self._lock:
            return self._snap

    def web_payload(self) -> dict[str, Any]:
        """The web view's JSON (see ``companion.ground.monitor_web.payload``)."""
        from companion.ground.monitor_web import payload

        with self._lock:
            snap = self._snap
            trails = {r.name: self.trails.get(r.name) for r in snap.vehicles}
        return payload(snap, trails, self.scenario, self.bus.stats)

    def wait_for_data(self, wait_s: float, settle_s: float = 0.5, status_settle_s: float = 1.0) -> bool:
        """Block (real time) until some vehicle's state arrived, then until every alive vehicle has sent a
        state but at most ``settle_s`` longer (a silent vehicle must not hold ``--once`` up), then until
        every alive vehicle has sent a status but at most ``status_settle_s`` longer; never longer than
        ``wait_s`` in all. True if any state arrived."""
        t_end = time.monotonic() + wait_s

        def any_state(b: ZenohBus) -> bool:
            return any(b.last_received(n, Kind.STATE) is not None for n in b.known_peers())

        def all_alive_have_state(b: ZenohBus) -> bool:
            return all(b.last_received(n, Kind.STATE) is not None for n in b.alive_peers())

        if not self.bus.wait_for(any_state, wait_s):
            return False
        self.bus.wait_for(all_alive_have_state, max(0.0, min(settle_s, t_end - time.monotonic())))

        def all_alive_have_status(b: ZenohBus) -> bool:
            return all(b.last_received(n, Kind.STATUS) is not None for n in b.alive_peers())

        # statuses (health, failsafe, drop counters) come at 1-2 Hz: give them one period more
        self.bus.wait_for(all_alive_have_status, max(0.0, min(status_settle_s, t_end - time.monotonic())))
        # liveliness history and the other peers' first samples arrive over a few ms: let them in
        time.sleep(max(0.0, min(0.2, t_end - time.monotonic())))
        return True


# ----------------------------------------------------------------------------------------------------
# terminal dashboard


_HEALTH_STYLE = {Health.OK: "green", Health.WARN: "yellow", Health.STALE: "bold red", Health.LOST: "bold red"}


def _f(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def render_table(snap: Snapshot, stats=None):
    """A rich ``Table`` of the snapshot (one row per vehicle)."""
    from rich.table import Table
    from rich.text import Text

    t = Table(title=f"fleet {snap.fleet}: {len(snap.vehicles)} vehicle(s), stale after "
                    f"{snap.settings.stale_s:g} s", expand=False)
    for col in ("vehicle", "health", "role", "mode", "armed", "link age", "zenoh age", "x / y / alt [m]",
                "slot err", "plan age", "solve", "status", "failsafe", "phase", "drops"):
        t.add_column(col, no_wrap=True)
    for r in snap.vehicles:
        style = _HEALTH_STYLE[r.health]
        health = Text(r.health.value.upper(), style=style)
        pos = "-" if r.pos_cfg_m is None else "{:7.2f} {:7.2f} {:6.2f}".format(*r.pos_cfg_m)
        t.add_row(Text(r.name, style=style if r.health in (Health.LOST, Health.STALE) else ""), health,
                  r.role or "-", r.mode or "-", "-" if r.armed is None else ("yes" if r.armed else "no"),
                  _f(r.link_age_s, ".2f"), _f(r.state_age_s, ".2f"), pos, _f(r.slot_error_m, ".2f"),
                  _f(r.plan_age_s, ".1f"), "-" if r.solve_ms is None else f"{r.solve_ms:.0f} ms",
                  r.solve_status or "-", r.failsafe or "-", r.phase or "-",
                  Text(_f(r.drops_total, "d"), style="yellow" if r.drops_total else ""))
    notes = [f"{r.name}: {', '.join(r.reasons)}" for r in snap.vehicles if r.reasons]
    notes += [f"{r.name} dropped: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in r.drops.items() if v)
              for r in snap.vehicles if r.drops_total]
    if stats is not None:
        notes.append(f"monitor bus: {stats.accepted} accepted, {stats.dropped_malformed} malformed, "
                     f"{stats.dropped_foreign} foreign, {stats.dropped_replayed} replayed, "
                     f"{stats.dropped_future} future, {stats.peers_joined} joined, {stats.peers_left} left")
    if notes:
        t.caption = "\n".join(notes)
    return t


# ----------------------------------------------------------------------------------------------------
# CLI


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="swarm-monitor", description=__doc__.splitlines()[0])
    ap.add_argument("--fleet", required=True, help="fleet name (the Zenoh key chunk formation/<fleet>/...)")
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to (repeat)")
    ap.add_argument("--listen", action="append", default=[],
                    help="Zenoh endpoint to listen on (repeat; default: Zenoh's default)")
    ap.add_argument("--mode", choices=[m.value for m in ZenohMode], default=ZenohMode.PEER.value)
    ap.add_argument("--lease-ms", type=int, default=1000)
    ap.add_argument("--tls-ca", type=Path, help="fleet CA certificate (mutual TLS; with --tls-cert, --tls-key)")
    ap.add_argument("--tls-cert", type=Path, help="the monitor's certificate (certs --monitor: monitor.pem)")
    ap.add_argument("--tls-key", type=Path, help="the monitor's private key (monitor.key)")
    ap.add_argument("--members", help="comma-separated vehicle names: data of others is dropped (default with TLS: "
                    "the --scenario's vehicles); with TLS each vehicle's keys are accepted only from its certificate")
    ap.add_argument("--tls-name", default="monitor", help="common name of the monitor certificate (default monitor)")
    ap.add_argument("--no-verify-name", action="store_true",
                    help="do not check that a member's certificate names the address dialled")
    ap.add_argument("--stale-s", type=float, default=1.0, help="state older than this is STALE (default 1)")
    ap.add_argument("--scenario", help="scenario file or name: obstacles for the web view, slots for slot error")
    ap.add_argument("--once", action="store_true", help="print one snapshot and exit")
    ap.add_argument("--json", action="store_true", help="with --once: print the snapshot as JSON")
    ap.add_argument("--wait-s", type=float, default=2.0, help="--once: wait this long for data (default 2)")
    ap.add_argument("--web", type=int, metavar="PORT", help="serve the live web view on 127.0.0.1:PORT")
    ap.add_argument("--web-host", default="127.0.0.1", help=argparse.SUPPRESS)
    ap.add_argument("--no-tui", action="store_true", help="no terminal dashboard (e.g. web view only)")
    ap.add_argument("--rate-hz", type=float, default=5.0, help="dashboard refresh rate (default 5)")
    ap.add_argument("--trail-s", type=float, default=30.0, help="length of the web view's trails, s")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from rich.console import Console

    err = Console(stderr=True)
    try:
        settings = MonitorSettings(stale_s=args.stale_s)
        check_name(args.fleet)
    except ValueError as exc:
        err.print(f"swarm-monitor: {exc}", highlight=False)
        return EXIT_BAD_ARGS
    scenario = None
    if args.scenario:
        from companion import scenario as scenario_mod

        try:
            scenario = scenario_mod.load(args.scenario, base_dir=Path(os.environ.get("FLY_CWD", os.getcwd())),
                                         check_settings=False)
        except scenario_mod.ScenarioError as exc:
            err.print(f"swarm-monitor: bad scenario: {exc}", highlight=False)
            return EXIT_BAD_ARGS
    try:
        zcfg = _zenoh_cfg(args)
    except ValueError as exc:
        err.print(f"swarm-monitor: {exc}", highlight=False)
        return EXIT_BAD_ARGS
    # the members: --members, or with TLS the scenario's vehicles (without TLS the scenario only draws)
    members = ([m for m in args.members.split(",") if m] if args.members
               else [v.name for v in scenario.vehicles] if scenario is not None and zcfg.tls else None)
    if zcfg.tls and members:
        # a member certificate must not be able to show up as another member here either
        zcfg = dataclasses.replace(zcfg, access_control=True, readers=())
    elif zcfg.tls:
        err.print("swarm-monitor: warning: without --scenario or --members the monitor cannot bind each vehicle's "
                  "keys to its certificate (any fleet member could appear as another)", highlight=False)
    mon = Monitor(args.fleet, zcfg, settings, scenario, trail_s=args.trail_s, members=members)
    try:
        mon.open()
    except MonitorError as exc:
        err.print(f"swarm-monitor: {exc}", highlight=False)
        return EXIT_NO_JOIN
    try:
        if args.once:
            got = mon.wait_for_data(args.wait_s)
            snap = mon.tick()
            if args.json:
                doc = snap.to_json()
                doc["monitor_bus"] = dataclasses.asdict(mon.bus.stats)
                print(json.dumps(doc, indent=2))
            else:
                out = Console()
                if not out.is_terminal:  # piped: do not squeeze the table into 80 columns
                    out = Console(width=200)
                out.print(render_table(snap, mon.bus.stats))
            return EXIT_OK if got or snap.vehicles else EXIT_NO_DATA
        return _run_live(mon, args)
    finally:
        mon.close()


def _zenoh_cfg(args) -> ZenohConfig:
    """The monitor's session settings from the CLI; ``ValueError`` (option, problem, fix) when bad."""
    import time as _time

    from companion.onboard.zenoh_security import TLS_PROTOCOLS, endpoint_problem, tls_file_problems

    for opt, eps in (("--connect", args.connect), ("--listen", args.listen)):
        for e in eps:
            problem = endpoint_problem(e, listen=opt == "--listen")
            if problem:
                raise ValueError(f"{opt}: {problem}; fix: write <protocol>/<host>:<port>, e.g. tls/127.0.0.1:7447")
    files = (args.tls_ca, args.tls_cert, args.tls_key)
    tls = any(f is not None for f in files)
    if tls and not all(f is not None for f in files):
        raise ValueError("--tls-ca, --tls-cert and --tls-key go together; fix: give all three")
    for opt, eps in (("--connect", args.connect), ("--listen", args.listen)):
        for e in eps:
            is_tls = e.split("/", 1)[0] in TLS_PROTOCOLS
            if is_tls and not tls:
                raise ValueError(f"{opt}: {e!r} is a TLS endpoint; fix: add --tls-ca, --tls-cert and --tls-key")
            if tls and not is_tls:
                raise ValueError(f"{opt}: {e!r} is not a TLS endpoint; fix: use tls/{e.split('/', 1)[-1]}")
    if tls:
        for key, problem, fix in tls_file_problems(*files, args.tls_name, _time.time()):
            raise ValueError(f"--{key.replace('_', '-')}: {problem}; fix: {fix}")
    listen = tuple(args.listen) or (("tls/127.0.0.1:0",) if tls else ())
    return ZenohConfig(mode=ZenohMode(args.mode), listen=listen, connect=tuple(args.connect), lease_ms=args.lease_ms,
                       tls_ca=args.tls_ca, tls_cert=args.tls_cert, tls_key=args.tls_key,
                       tls_verify_name=not args.no_verify_name)


def _run_live(mon: Monitor, args) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    web = None
    if args.web is not None:
        from companion.ground.monitor_web import WebView

        web = WebView(mon.web_payload, host=args.web_host, port=args.web)
        web.start()
        print(f"swarm-monitor: web view on http://{args.web_host}:{web.port}/", flush=True)
    period = 1.0 / max(args.rate_hz, 0.1)
    try:
        if args.no_tui:
            nxt = time.monotonic()
            while not stop.is_set():
                mon.tick()
                nxt += period
                stop.wait(max(0.0, nxt - time.monotonic()))
        else:
            from rich.live import Live

            with Live(render_table(mon.tick(), mon.bus.stats), refresh_per_second=args.rate_hz,
                      screen=False) as live:
                nxt = time.monotonic()
                while not stop.is_set():
                    live.update(render_table(mon.tick(), mon.bus.stats))
                    nxt += period
                    stop.wait(max(0.0, nxt - time.monotonic()))
    finally:
        if web is not None:
            web.stop()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
