"""Fakes for driving ``CompanionService`` in-process (its ``link_factory`` / ``bus_factory`` hooks).

``FakeLink`` stands in for ``MavlinkLink``: a vehicle that does what it is told at once (arms, takes off
to the asked altitude, enters OFFBOARD once the attitude stream runs, HOLD, LAND then disarms) and whose
position the test sets. Tests inject the faults: heartbeats stop (``silence()``), someone else takes
the mode (``take_mode()``). ``FakeBus`` stands in for ``ZenohBus``: it records what the service
publishes and serves the peers' messages the test injects (``put``), with liveliness set by the test.
``FakeMPC`` replaces ``FollowerMPC``: it returns hover plans with the status the test asks for.

Every public name of the fakes exists on the real class with the same parameters
(``tests/test_service_failsafes.py::test_fakes_match_the_real_classes``), so the service cannot call
something the real link or bus does not have.
"""
from __future__ import annotations

import math
import threading
import time
from types import SimpleNamespace

import numpy as np

from companion.core.elements import Trajectory
from companion.core.follower import FollowerResult
from companion.core.results import SolveStatus
from companion.onboard.bus import Kind, Received
from companion.onboard.mavlink_link import (Autopilot, FlightMode, LandedState, LinkError, ParamError, Px4MainMode,
                                            VehicleTelemetry)

PARAMS = {"MPC_THR_HOVER": 0.5, "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0, "RTL_RETURN_ALT": 5.0}


class FakeLink:
    """A perfectly obedient vehicle behind a MAVLink-link interface (see the module docstring)."""

    def __init__(self, home_ned_m, link_loss_s: float = 3.0, clock=time.monotonic):
        self.clock = clock
        self.home = np.asarray(home_ned_m, float)
        self.link_loss_s = link_loss_s
        self.healthy = threading.Event()
        self.vehicle_clock = SimpleNamespace(rate=1.0)
        self.target_system = 1
        self._epoch = time.time() - clock()
        self._lock = threading.Lock()
        self.pos_ned_m = np.zeros(3)            # relative to home, as LOCAL_POSITION_NED
        self.armed = False
        self.mode = FlightMode.HOLD
        self.landed = LandedState.ON_GROUND
        self._hb_silent_since: float | None = None
        self._in_control = False
        self._taken = False
        self.commands: list[tuple[float, str]] = []   # (clock, what) of every command the service sent
        self.params = dict(PARAMS)              # the autopilot's parameters (set_param changes them)
        self._claim_on_setpoint = False
        self.setpoints = 0
        self.stream_ok_from_s = -math.inf     # the test's side: the stream counts as starved until then
        self.last_setpoint_s: float | None = None

    # -- faults the test injects --------------------------------------------------------------------
    def silence(self) -> None:
        """The autopilot's heartbeats (and everything else) stop arriving."""
        self._hb_silent_since = self.clock()

    def take_mode(self, mode: FlightMode = FlightMode.POSCTL) -> None:
        """A pilot / GCS switches the mode away from OFFBOARD."""
        with self._lock:
            self.mode = mode
            if self._in_control:
                self._taken = True

    def move_to_world(self, pos_world_ned_m) -> None:
        self.pos_ned_m = np.asarray(pos_world_ned_m, float) - self.home

    def sent(self, what: str) -> list[float]:
        return [t for t, w in self.commands if w == what]

    def drop_counts(self) -> dict[str, int]:
        """Input dropped by the link, by reason: a perfect vehicle sends nothing bad."""
        return {}

    @property
    def pinned_endpoint(self):
        return ("127.0.0.1", 14580)

    # -- MavlinkLink interface --------------------------------------------------------------------------
    def _cmd(self, what: str) -> None:
        if self.link_lost:
            raise LinkError(f"{what}: link lost")
        self.commands.append((self.clock(), what))

    def telemetry(self) -> VehicleTelemetry:
        now = self.clock()
        hb_age = 0.05 if self._hb_silent_since is None else now - self._hb_silent_since + 0.05
        return VehicleTelemetry(now, self._epoch + now, self.pos_ned_m.copy(), np.zeros(3), now,
                                np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), self.armed, self.mode,
                                Px4MainMode.UNKNOWN, 0, 0, 0, 0, self.landed, hb_age, hb_age, Autopilot.PX4,
                                prearm_ok=True)

    def vehicle_time_unix_s(self, local_s: float | None = None) -> float | None:
        return self._epoch + (self.clock() if local_s is None else local_s)

    @property
    def link_lost(self) -> bool:
        return self._hb_silent_since is not None and self.clock() - self._hb_silent_since > self.link_loss_s

    @property
    def in_control(self) -> bool:
        return self._in_control and not self._taken

    @property
    def offboard_lost_to_other(self) -> bool:
        return self._taken

    def reset_control(self) -> None:
        self._in_control = self._taken = False

    def wait_for(self, predicate, timeout_s: float):
        deadline = self.clock() + timeout_s
        while True:
            tel = self.telemetry()
            if predicate(tel):
                return tel
            if self.clock() > deadline:
                return None
            time.sleep(0.02)

    def connect(self, timeout_s: float = 10.0) -> VehicleTelemetry:
        return self.telemetry()

    def request_intervals(self, rates_hz, timeout_s: float = 2.0, strict: bool = True):
        return {k: SimpleNamespace(name="ACCEPTED") for k in rates_hz}

    def read_params(self, names, timeout_s: float = 1.0, retries: int = 3) -> dict[str, float]:
        names = list(names)
        got = {n: self.params[n] for n in names if n in self.params}
        if len(got) < len(names):
            raise ParamError([n for n in names if n not in got], got)
        return got

    def param_type(self, name: str) -> int | None:
        return 9 if name in self.params else None          # MAV_PARAM_TYPE_REAL32

    def set_param(self, name: str, value: float, timeout_s: float = 1.0, retries: int = 3) -> float:
        self._cmd(f"param {name}")
        self.params[name] = float(value)
        return float(value)

    def set_mode(self, params, expected: FlightMode, timeout_s: float = 3.0) -> None:
        self._cmd(f"mode {expected.name}")
        self.mode = expected

    def expect_control_from_setpoints(self) -> None:
        self._claim_on_setpoint = True

    def arm(self, timeout_s: float = 3.0) -> None:
        self._cmd("arm")
        self.armed = True

    def takeoff(self, alt_above_home_m: float | None = None, timeout_s: float = 3.0) -> None:
        self._cmd("takeoff")
        self.pos_ned_m = np.array([0.0, 0.0, -float(alt_above_home_m)])
        self.landed, self.mode = LandedState.IN_AIR, FlightMode.HOLD

    def attitude_stream_ok(self, min_duration_s: float = 1.0, min_rate_hz: float = 20.0) -> bool:
        """Enough setpoints sent, and not before ``stream_ok_from_s`` (the test's starved stream)."""
        return self.setpoints >= 10 and self.clock() >= self.stream_ok_from_s

    def start_offboard(self, timeout_s: float = 3.0, min_stream_s: float = 1.0, min_rate_hz: float = 20.0) -> None:
        if not self.attitude_stream_ok(min_stream_s, min_rate_hz):
            raise LinkError("no attitude stream")
        self._cmd("offboard")
        self.mode, self._in_control = FlightMode.OFFBOARD, True

    def hold(self, timeout_s: float = 3.0) -> None:
        self._cmd("hold")
        self.mode, self._in_control = FlightMode.HOLD, False
        self._claim_on_setpoint = False

    def land(self, timeout_s: float = 3.0) -> None:
        self._cmd("land")
        self.mode, self._in_control = FlightMode.LAND, False
        self._claim_on_setpoint = False

        def touch_down():
            time.sleep(0.3)
            self.pos_ned_m = np.array([self.pos_ned_m[0], self.pos_ned_m[1], 0.0])
            self.landed, self.armed = LandedState.ON_GROUND, False
        threading.Thread(target=touch_down, daemon=True).start()

    def send_attitude_target(self, quat_wxyz, thrust: float, body_rates=None) -> None:
        assert np.all(np.isfinite(quat_wxyz)) and np.isfinite(thrust), "a NaN setpoint was sent"
        self.setpoints += 1
        self.last_setpoint_s = self.clock()
        if self._claim_on_setpoint:                # ArduPilot-style: the first setpoint takes control
            self._claim_on_setpoint = False
            self._in_control, self._taken = True, False

    def close(self) -> None:
        pass


class FakeBus:
    """The Zenoh bus as the service sees it (see the module docstring)."""

    def __init__(self, clock=time.monotonic):
        self.clock = clock
        self._lock = threading.Lock()
        self._latest: dict[tuple[str, Kind], Received] = {}
        self._alive: set[str] = set()
        self.published: list[tuple[float, Kind, object]] = []

    # -- the test's side --------------------------------------------------------------------------------
    def put(self, name: str, kind: Kind, msg) -> None:
        with self._lock:
            self._latest[(name, kind)] = Received(msg, self.clock())

    def set_alive(self, names) -> None:
        with self._lock:
            self._alive = set(names)

    def mine(self, kind: Kind) -> list:
        with self._lock:
            return [m for _, k, m in self.published if k is kind]

    # -- ZenohBus interface -----------------------------------------------------------------------------
    def __enter__(self) -> "FakeBus":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def _pub(self, kind: Kind, msg) -> None:
        with self._lock:
            self.published.append((self.clock(), kind, msg))

    def publish_state(self, msg) -> None:
        self._pub(Kind.STATE, msg)

    def publish_plan(self, msg) -> None:
        self._pub(Kind.PLAN, msg)

    def publish_status(self, msg) -> None:
        self._pub(Kind.STATUS, msg)

    def _get(self, name, kind, now, max_age_s):
        with self._lock:
            if name not in self._alive:
                return None
            r = self._latest.get((name, kind))
        return None if r is None or now - r.recv_s > max_age_s else r.msg

    def peer_state(self, name: str, now: float, max_age_s: float):
        return self._get(name, Kind.STATE, now, max_age_s)

    def peer_plan(self, name: str, now: float, max_age_s: float):
        return self._get(name, Kind.PLAN, now, max_age_s)

    def last_received(self, name: str, kind: Kind):
        with self._lock:
            return self._latest.get((name, kind))

    def alive_peers(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._alive)

    def wait_for(self, predicate, timeout_s: float) -> bool:
        deadline = self.clock() + timeout_s
        while not predicate(self):
            if self.clock() > deadline:
                return False
            time.sleep(0.02)
        return True


class FakeMPC:
    """Answers ``FollowerMPC.solve`` with a stop-and-hover plan and the status in ``status``."""

    def __init__(self, limits, n_elements: int = 5, dt_s: float = 0.5):
        self.limits = limits
        self.horizon_s = n_elements * dt_s
        self.status = SolveStatus.OK
        # the parameters of the real solve, in order (checked by the tests)
        self.calls: list[tuple[float, int, int]] = []   # (t_s, predicted neighbours, stopped neighbours)
        self.regions: list[tuple] = []                   # the lost vehicles' regions of every call
        self.obstacles: tuple = ()                       # the boxes it knows (re-timed by the planner loop)

    def solve(self, t_s, state, leader_plan, neighbours=(), stopped=(), previous=None, regions=()):
        self.calls.append((t_s, len(neighbours), len(stopped)))
        self.regions.append(tuple(regions))
        st = self.status
        if st is SolveStatus.FALLBACK and previous is not None:
            traj = previous.trajectory.shifted_tail(t_s)
        else:
            traj = Trajectory.stop_from_state(state, self.horizon_s, self.limits)
        return FollowerResult(st, traj, traj.elements, 0.001, 3, 0.0, 1.0, "fake", t_s)
