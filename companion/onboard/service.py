"""The deployed companion service: one process per vehicle (``python -m companion --config FILE``).

Sequence (``CompanionService.run``)
-----------------------------------
1. Build the planner (leader: ``LeaderPlanner`` and its initial plan from the formation's start hover
   position, re-stamped later; follower: ``FollowerMPC``): a vehicle that cannot plan never takes off.
2. Open the Zenoh bus (``with`` block), connect the MAVLink link, request the telemetry intervals, read
   ``MPC_THR_HOVER`` / ``COM_OF_LOSS_T`` / ``COM_OBL_RC_ACT``, wait for vehicle time (SYSTEM_TIME).
3. Start the publisher thread (state at ``state_rate_hz``, status at ``status_rate_hz``), wait until every
   scenario vehicle is alive on Zenoh (``fleet_timeout_s``).
4. Arm, take off (AUTO.TAKEOFF) to the formation's start altitude (``[formation].start_alt_m``, followers
   ``+ r``; at least ``[formation].min_takeoff_alt_m``, the autopilot's minimum: a lower start hover is
   reached in offboard, step 5), wait for the hold at that altitude.
5. Start the attitude stream (``SetpointStreamer`` at ``stream.rate_hz``): the callback samples the
   current plan at vehicle time and ``SetpointController`` closes the loop on the measured world state
   (LOCAL_POSITION_NED + ``home_ned_m``); the hover-thrust estimator is fed while in control. Only after
   the stream has run for ``offboard_after_s`` is OFFBOARD requested (``MavlinkLink.start_offboard``).
6. Formation. The leader waits (``ready_timeout_s``) until every follower hovers at its start, then
   announces its initial plan starting ``start_delay_s`` later; that plan's ``t0`` is the formation's
   flight-time origin (``[[fault]].at_s`` counts from it). The planner thread re-plans every
   ``replan_period_s`` of vehicle time: the leader ``LeaderPlanner.replan`` (with the goal braking of the
   fast loop: it brakes to a hover once its stopping point is inside the goal zone), the followers
   ``FollowerMPC.solve`` with the leader's trajectory and every other vehicle as an obstacle, both through
   the formation step shared with the fast loop (``companion.core.formation``).
7. End. The leader, hovering at the goal, waits until every active follower is within
   ``goal.follower_tolerance_m`` of its slot for ``goal.settle_s`` (or the time limit), then switches to
   phase LANDING; followers land when they see the leader's LANDING/LANDED phase. Landing: a vehicle of
   a vertical column first moves sideways to its landing point (``Scenario.landing_offsets``), then
   HOLD, then LAND, wait until disarmed.

The leader's flown history (design choice)
-------------------------------------------
The followers' slot targets (eq. 6.1) need the leader's path over its last ``p`` metres. The leader
publishes, on its ``plan`` key, the *composite* trajectory: the elements it has executed since the
formation start spliced exactly with its current plan (``fastloop.History``). Its ``t0_s`` is the
formation start; sampling it at future times gives the current plan, so neighbours use it unchanged. It
grows by one or two elements per re-plan (~250 elements for a minute, far below ``PLAN_MAX_ELEMENTS``).
If the leader's tracking error ever exceeds ``reset_m``, its next plan starts from the measured state and
the history restarts there (the followers then see a straight history behind the restart point).

Plans start ``lookahead_s`` after the solve starts (from the state the current plan predicts then, or
the measured state when they differ by more than ``reset_m``); until a plan's ``t0_s`` the streamer keeps
sampling the previous plan, so a plan switch never jumps.

Failures (``companion.onboard.safety``)
-------------------------------
Link loss: the streamer stops by itself, the service stops commanding, reports LINK_LOST and ends
(outcome ``LINK_LOST``); the autopilot's offboard-loss failsafe flies the vehicle. Mode taken by someone
else: stop commanding, never fight, keep publishing the state (an obstacle to the others) until disarmed
or the link is lost. Leader lost: hover in place, then land (or land at once). MPC failures: the solver's
checked fallback (tail or stop-and-hover), then hover, then land. Geofence: HOLD, then LAND after
``failsafe.geofence_land_after_s`` (failsafe ``GEOFENCE``). A ``stop`` fault: at its time the vehicle
stops planning and publishing plans, switches to HOLD, publishes its state (phase STOPPED) until it has
come to rest and then nothing at all; it lands with the fleet.

Logs: ``<log_dir>/<name>.log`` (the logging output), ``<log_dir>/<name>.tlog`` (every MAVLink frame both ways,
standard tlog) and ``<log_dir>/<name>.jsonl``: one JSON object per
line with ``ev`` (start, clock, phase, leader_initial, formation_start, plan, solve, decision, status,
stream_started, offboard_requested, offboard, fault, stream, end) and ``t_mono`` (local monotonic s);
vehicle times are ``t_v`` (unix s); plans carry ``traj`` = base64 of ``Trajectory.to_bytes()``.
"""
from __future__ import annotations

import dataclasses
import enum
import logging
import math
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mav

from companion.core import formation
from companion.core.lost import LossAction, LossBehaviour, PeerMode, px4_loss_action
from companion.onboard import safety
from companion.onboard.bus import Kind, ZenohBus
from companion.onboard.events import EventLog, _clean, restamp, traj_b64, traj_from_b64  # noqa: F401
from companion.onboard.config import VehicleConfig
from companion.core.elements import Trajectory, TrajState
from companion.core.frames import euler_from_quat
from companion.onboard.mavlink_link import (CommandRejected, FlightMode as LinkMode, LandedState, LinkError, MavlinkLink,
                                    ParamError, SetpointStreamer, SigningSettings, StopReason)
from companion.onboard.messages import DROPS_MAX_REASONS, Failsafe, FlightMode, Phase, PlanMsg, StateMsg, StatusMsg
from companion.core.results import SolveStatus
from companion.scenario import FaultKind, Role, Scenario
from companion.onboard.setpoint import (HoverEstimatorSettings, HoverThrustEstimator, SetpointController, SetpointGains,
                                SetpointLimits)

log = logging.getLogger(__name__)

HOVER_S = formation.HOVER_S   # hover plans last "for ever"
NEEDED_PARAMS = ("MPC_THR_HOVER", "COM_OF_LOSS_T", "COM_OBL_RC_ACT")
TELEMETRY_RATES_HZ = {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
                      mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, mav.MAVLINK_MSG_ID_SYSTEM_TIME: 2.0,
                      mav.MAVLINK_MSG_ID_HOME_POSITION: 1.0}
_MODE_MAP = {LinkMode.MANUAL: FlightMode.MANUAL, LinkMode.ALTCTL: FlightMode.POSITION,
             LinkMode.POSCTL: FlightMode.POSITION, LinkMode.OFFBOARD: FlightMode.OFFBOARD,
             LinkMode.GUIDED: FlightMode.OFFBOARD, LinkMode.HOLD: FlightMode.HOLD,
             LinkMode.TAKEOFF: FlightMode.TAKEOFF, LinkMode.LAND: FlightMode.LAND, LinkMode.RTL: FlightMode.RTL,
             LinkMode.UNKNOWN: FlightMode.UNKNOWN}


_PEER_MODE = {FlightMode.OFFBOARD: PeerMode.OFFBOARD, FlightMode.HOLD: PeerMode.HOLD, FlightMode.LAND: PeerMode.LAND,
              FlightMode.RTL: PeerMode.RETURN}


class ServiceError(Exception):
    """Base of the service's errors."""


class StartupError(ServiceError):
    """The service could not get the vehicle ready to fly (no autopilot, fleet incomplete, takeoff failed)."""


class Outcome(enum.Enum):
    """How a service run ended (the CLI maps it to an exit code)."""

    LANDED = "landed"                      # formation flown, landed and disarmed
    LANDED_FAILSAFE = "landed_failsafe"    # landed by a failsafe (leader lost, MPC failure, geofence)
    STOPPED_FAULT = "stopped_fault"        # the scenario's stop fault was executed, then landed
    LINK_LOST = "link_lost"                # stopped commanding: the autopilot's failsafe flies it
    CONTROL_TAKEN = "control_taken"        # someone else took the mode: stopped commanding
    INTERRUPTED = "interrupted"            # SIGINT/SIGTERM
    LAND_FAILED = "land_failed"            # could not land / disarm in time

    @property
    def ok(self) -> bool:
        return self in (Outcome.LANDED, Outcome.STOPPED_FAULT)


@dataclass(frozen=True)
class ServiceOptions:
    """Process-level knobs of the service (the vehicle's behaviour is in ``VehicleConfig``).

    Attributes
    ----------
    log_dir : Path
        Where ``<name>.log`` and ``<name>.jsonl`` go.
    connect_timeout_s, fleet_timeout_s, ready_timeout_s, takeoff_timeout_s, landing_timeout_s : float
        Local seconds to wait for the autopilot heartbeat, for every vehicle alive on Zenoh, for every
        vehicle hovering at its start (leader) / for the leader's first plan (followers), for the takeoff,
        for the landing and disarm.
    offboard_after_s : float
        The attitude stream runs this long before OFFBOARD is requested (>= 1 s, docs/MAVLINK.md B.4 and C).
    start_delay_s : float
        Vehicle seconds between the leader's announcement of its initial plan and the plan's start.
    lookahead_s : float
        Plans start this many vehicle seconds after their solve starts (covers the solve time).
    reset_m : float
        Plan-vs-measured position difference above which a plan starts from the measured state, m.
    state_rate_hz, status_rate_hz : float
        Publication rates (>= 10 Hz state, 1-2 Hz status per the contract).
    pos_max_age_s : float
        Older position telemetry sends nothing (the autopilot's offboard-loss failsafe then acts).
    inject_faults : bool
        Execute the scenario's ``[[fault]]`` tables (``--inject-faults``, simulated fleets only; see
        ``companion/onboard/fault_gate.py``). False: they are ignored.
    """

    log_dir: Path
    connect_timeout_s: float = 30.0
    fleet_timeout_s: float = 180.0
    ready_timeout_s: float = 90.0
    takeoff_timeout_s: float = 40.0
    landing_timeout_s: float = 60.0
    offboard_after_s: float = 1.2
    start_delay_s: float = 1.5
    lookahead_s: float = 0.1
    reset_m: float = 0.6
    state_rate_hz: float = 10.0
    status_rate_hz: float = 2.0
    pos_max_age_s: float = 0.5
    inject_faults: bool = False


Neighbours = formation.Obstacles   # the other vehicles as this follower's MPC sees them (eq. 6.3)


def peer_views_from_bus(bus, names, now_s: float, leader_name: str | None = None) -> dict[str, formation.PeerView]:
    """What the bus knows of each peer in ``names`` (``formation.PeerView``); ``now_s`` is the bus clock
    (local monotonic). A peer that published a plan but never a state stands where that plan put it
    when it was published."""
    alive = bus.alive_peers()
    out = {}
    for n in names:
        st = bus.last_received(n, Kind.STATE)
        pl = bus.last_received(n, Kind.PLAN)
        pos = None
        if st is not None:
            pos = np.asarray(st.msg.pos_ned_m, float)
        elif pl is not None:
            pos = np.asarray(pl.msg.trajectory.sample(pl.msg.t_s).pos_ned_m, float)
        sts = bus.last_received(n, Kind.STATUS)
        loss = LossBehaviour() if sts is None else LossBehaviour(sts.msg.loss_action, sts.msg.return_alt_m,
                                                                 sts.msg.home_ned_m)
        out[n] = formation.PeerView(
            n, pos, None if st is None else now_s - st.recv_s, None if pl is None else pl.msg.trajectory,
            None if pl is None else now_s - pl.recv_s, alive=n in alive,
            planning=st is None or st.msg.phase not in safety.NOT_PLANNING_PHASES, is_leader=n == leader_name,
            vel_ned_mps=None if st is None else np.asarray(st.msg.vel_ned_mps, float),
            mode=PeerMode.OTHER if st is None else _PEER_MODE.get(st.msg.mode, PeerMode.OTHER), loss=loss)
    return out


def neighbours_from_bus(bus, names, now_s: float, timeouts) -> Neighbours:
    """The peers in ``names`` as obstacles (``formation.peer_obstacles``) from the bus' latest values.

    Fresh, alive, planning peers contribute their published plan; stale, dead, stopped or plan-less
    peers heard before are static obstacles at their last known state position; unknown ones nothing.
    ``now_s`` is the bus clock (local monotonic).
    """
    views = peer_views_from_bus(bus, names, now_s)
    cfg = formation.StepConfig((0.0, 0.0, 0.0), 0.0, peer_stale_s=timeouts.peer_stale_s,
                               plan_stale_s=timeouts.plan_stale_s)
    return formation.peer_obstacles(list(views.values()), 0.0, cfg)


class CompanionService:
    """One vehicle's companion (see the module docstring).

    Parameters
    ----------
    cfg : VehicleConfig
    scenario : Scenario
        The fleet's scenario (``cfg.load_scenario()``).
    options : ServiceOptions
    clock : callable
        Local monotonic seconds (injectable).
    link_factory, bus_factory : callable, optional
        Build the ``MavlinkLink`` / ``ZenohBus`` (tests inject fakes).
    """

    def __init__(self, cfg: VehicleConfig, scenario: Scenario, options: ServiceOptions,
                 clock: Callable[[], float] = time.monotonic, link_factory=None, bus_factory=None):
        self.cfg, self.sc, self.opts, self.clock = cfg, scenario, options, clock
        self.spec = scenario.vehicle(cfg.name)
        self.is_leader = cfg.role is Role.LEADER
        self.leader_name = scenario.leader.name
        self.followers = [v.name for v in scenario.followers]
        self.others = [v.name for v in scenario.vehicles if v.name != cfg.name]
        self.period_s = cfg.replan_period_s(scenario)
        self.home = np.asarray(cfg.home_ned_m, float)
        self.hover_target = scenario.hover_start_ned_m(cfg.name)
        self.yaw0 = scenario.start_yaw_rad
        self.goal = np.asarray(scenario.goal.pos_ned_m, float)
        self._link_factory = link_factory or (lambda: MavlinkLink(
            cfg.mavlink.url, cfg.mavlink.source_system, cfg.mavlink.source_component, cfg.mavlink.target_system,
            cfg.timeouts.link_loss_s, clock=clock,
            tlog_path=Path(options.log_dir) / f"{cfg.name}.tlog", baud=cfg.mavlink.baud,
            signing=signing_settings(cfg.mavlink), autopilot_endpoint=cfg.mavlink.autopilot_endpoint))
        # members: data and tokens of anyone else are dropped; vehicle time: far-future stamps are dropped
        self._bus_factory = bus_factory or (lambda: ZenohBus(
            cfg.fleet, cfg.name, cfg.zenoh, clock=clock, members=[v.name for v in scenario.vehicles],
            vehicle_time=lambda: self.link.vehicle_time_unix_s() if self.link is not None else None))
        self.events = EventLog(Path(options.log_dir) / f"{cfg.name}.jsonl", clock)
        self.link: MavlinkLink | None = None
        self.bus: ZenohBus | None = None
        self.streamer: SetpointStreamer | None = None
        self._stop_req = threading.Event()
        self._pub_stop = threading.Event()
        self._planner_stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._plans: tuple[Trajectory | None, Trajectory | None] = (None, None)   # (previous, current)
        self._lock = threading.Lock()
        self.phase = Phase.INIT
        self.failsafe = Failsafe.NONE
        self.detail = ""
        self.silent = False               # stop fault: publish nothing at all
        self.publish_plans = True
        self.t_formation0: float | None = None
        self.finish_reason: str | None = None    # leader: why the fleet lands
        self.land_request: tuple[Failsafe, str] | None = None
        self.plan_seq = 0
        self.last_solve: tuple[float, SolveStatus] | None = None
        self._last_decision = None
        self._composite: Trajectory | None = None
        self._sp_last_t = None
        self._track_err_sq, self._track_n, self._track_max = 0.0, 0, 0.0
        self._rate_hz = 0.0
        self.limits = None
        self.planner = None
        self.mpc = None
        self.leader_initial = None
        self.ctrl = SetpointController(
            SetpointGains(kp_xy_ps2=cfg.stream.kp_xy_1ps2, kp_z_ps2=cfg.stream.kp_z_1ps2,
                          kv_xy_ps=cfg.stream.kv_xy_1ps, kv_z_ps=cfg.stream.kv_z_1ps),
            0.5, SetpointLimits(tilt_max_rad=cfg.limits.tilt_max_rad, v_xy_max_mps=cfg.limits.v_xy_max_mps,
                                v_up_max_mps=cfg.limits.v_up_max_mps, v_down_max_mps=cfg.limits.v_down_max_mps,
                                yaw_rate_max_radps=cfg.limits.yaw_rate_max_radps))
        self.hover_est: HoverThrustEstimator | None = None
        self.loss = LossBehaviour()       # the autopilot's offboard-loss behaviour, read at start-up
        self.acting_leader: str | None = None

    # -- public ---------------------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ask the service to end (signal handler): it leaves control through HOLD and returns."""
        self._stop_req.set()

    def run(self) -> Outcome:
        """Fly the vehicle's part of the scenario; returns the outcome. Raises StartupError/LinkError when
        the vehicle cannot be made ready (nothing has flown then, or it was left in the autopilot's hold)."""
        self.events.write("start", name=self.cfg.name, role=self.cfg.role.value, scenario=self.sc.name,
                          fleet=self.cfg.fleet, url=self.cfg.mavlink.url, period_s=self.period_s)
        self._set_phase(Phase.INIT)
        outcome = Outcome.INTERRUPTED
        try:
            # plan before joining the bus: the others wait on the ground (cheap) until the leader has its
            # initial plan, which can take a minute for long paths on a loaded machine (fleet_timeout_s)
            self._build_planner()
            with self._bus_factory() as bus:
                self.bus = bus
                link = self._link_factory()
                self.link = link
                try:
                    outcome = self._run_with(link, bus)
                finally:
                    self._shutdown_threads()
                    link.close()
        finally:
            self.events.write("end", outcome=outcome.value, phase=self.phase.value, failsafe=self.failsafe.value,
                              detail=self.detail,
                              mavlink_drops=self.link.drop_counts() if self.link is not None else None)
            self.events.close()
        return outcome

    # -- set-up -----------------------------------------------------------------------------------------
    def _build_planner(self) -> None:
        sc, cfg = self.sc, self.cfg
        t0 = time.perf_counter()
        if self.is_leader:
            from companion.core.leader import LeaderPlanner

            ls = cfg.leader_settings(sc)
            self.limits = ls.limits
            self.planner = LeaderPlanner(ls, sc.obstacles)
            res = self.planner.initial_plan(0.0, self.hover_target, self.yaw0, self.goal)
            self._log_solve(0.0, res, used=res.status.usable, kind="initial")
            if not res.status.usable or res.trajectory is None:
                raise StartupError(f"the leader found no initial plan: {res.status.value} {res.message}")
            self.leader_initial = res
        else:
            from companion.core.follower import FollowerMPC, Slot as MpcSlot

            fs = cfg.follower_settings(sc)
            radii = {v.name: v.radius_m for v in sc.vehicles}
            others = max((r for n, r in radii.items() if n != cfg.name), default=self.spec.radius_m)
            fs = dataclasses.replace(fs, radius_m=self.spec.radius_m, neighbour_radius_m=others)
            self.limits = fs.limits
            slot = cfg.slot
            self.mpc = FollowerMPC(fs, MpcSlot(slot.p_m, slot.q_m, slot.r_m), sc.follower_boxes())
        log.info("planner ready in %.2f s", time.perf_counter() - t0)

    def _wait(self, pred: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
        deadline = self.clock() + timeout_s
        while True:
            if pred():
                return True
            if self._stop_req.is_set() or self.clock() > deadline:
                return False
            time.sleep(step_s)

    def _run_with(self, link: MavlinkLink, bus: ZenohBus) -> Outcome:
        o = self.opts
        try:
            link.connect(o.connect_timeout_s)
        except LinkError as exc:
            raise StartupError(str(exc)) from exc
        res = link.request_intervals(TELEMETRY_RATES_HZ, strict=False)
        bad = {k: v.name for k, v in res.items() if v.name != "ACCEPTED"}
        if bad:
            log.warning("message intervals not accepted: %s", bad)
        try:
            params = link.read_params(NEEDED_PARAMS)
        except ParamError as exc:
            raise StartupError(f"cannot read {exc.missing}: the hover thrust is never guessed") from exc
        self.events.write("params", **params)
        self._read_loss_behaviour(link, params)
        log.info("params %s; offboard loss: after COM_OF_LOSS_T %.1f s action COM_OBL_RC_ACT %d (%s)",
                 params, params["COM_OF_LOSS_T"], int(params["COM_OBL_RC_ACT"]), self.cfg.failsafe.autopilot_expectation)
        hover = float(params["MPC_THR_HOVER"])
        self.ctrl.set_hover_thrust(hover)
        self.hover_est = HoverThrustEstimator(HoverEstimatorSettings(initial=min(0.9, max(0.1, hover))))
        tel = link.wait_for(lambda t: t.vehicle_time_unix_s is not None and t.pos_ned_m is not None
                            and t.time_boot_s is not None, o.connect_timeout_s)
        if tel is None:
            raise StartupError("no SYSTEM_TIME/LOCAL_POSITION_NED from the autopilot")
        self.events.write("clock", boot_epoch_unix_s=tel.vehicle_time_unix_s - tel.time_boot_s,
                          sysid=link.target_system)
        link.healthy.set()
        self._start_thread(self._publisher, "publisher")
        self._set_phase(Phase.READY)
        # every vehicle of the fleet alive on Zenoh
        if not bus.wait_for(lambda b: set(self.others) <= b.alive_peers(), o.fleet_timeout_s):
            if self._stop_req.is_set():
                return Outcome.INTERRUPTED
            raise StartupError(f"fleet incomplete after {o.fleet_timeout_s} s: alive {sorted(bus.alive_peers())}, "
                               f"need {sorted(self.others)}")
        self.events.write("fleet_alive", peers=sorted(bus.alive_peers()))
        self._takeoff(link)
        if self._stop_req.is_set():
            return self._interrupted()
        self._start_stream(link)
        return self._fly(link, bus)

    def _read_loss_behaviour(self, link: MavlinkLink, params: dict) -> None:
        """What the autopilot does if this companion's setpoints stop, published in every status so that
        the others model this vehicle by it if it goes silent (``companion.core.lost``)."""
        action = px4_loss_action(params.get("COM_OBL_RC_ACT"))
        ret_alt = None
        if action is LossAction.RETURN:
            try:
                ret_alt = float(link.read_params(("RTL_RETURN_ALT",))["RTL_RETURN_ALT"])
            except (ParamError, LinkError, KeyError) as exc:
                log.warning("cannot read RTL_RETURN_ALT (%s): peers will model a loss as unknown", exc)
        self.loss = LossBehaviour(action, ret_alt, tuple(float(x) for x in self.home) if ret_alt is not None else None)
        self.events.write("loss_behaviour", action=action.value, return_alt_m=ret_alt)

    def _takeoff(self, link: MavlinkLink) -> None:
        o = self.opts
        self._set_phase(Phase.TAKEOFF)
        deadline = self.clock() + 15.0
        while True:   # prearm (home) may become valid a little after boot
            try:
                link.arm()
                break
            except CommandRejected as exc:
                if self.clock() > deadline or self._stop_req.is_set():
                    raise StartupError(f"arming refused: {exc}") from exc
                time.sleep(0.3)
        # a start hover below the autopilot's minimum take-off altitude ([formation].min_takeoff_alt_m):
        # take off to that altitude, then the offboard stream's start hover brings the vehicle down to it
        alt_above_home = max(float(self.home[2] - self.hover_target[2]), float(self.sc.min_takeoff_alt_m))
        link.takeoff(alt_above_home)
        self.events.write("takeoff", alt_above_home_m=alt_above_home)
        ok = link.wait_for(lambda t: t.mode == LinkMode.HOLD and t.landed_state == LandedState.IN_AIR
                           and t.pos_ned_m is not None and abs(-t.pos_ned_m[2] - alt_above_home) < 0.3
                           and float(np.linalg.norm(t.vel_ned_mps)) < 0.3, o.takeoff_timeout_s)
        if ok is None:
            tel = link.telemetry()
            raise StartupError(f"takeoff did not end hovering at {alt_above_home:.2f} m (mode {tel.mode.name}, "
                               f"pos {tel.pos_ned_m})")

    def _start_stream(self, link: MavlinkLink) -> None:
        vt = link.vehicle_time_unix_s()
        self._plans = (None, Trajectory.hover(vt, self.hover_target, self.yaw0, HOVER_S, limits=self.limits))
        self.ctrl.reset()
        self.streamer = SetpointStreamer(link, self.cfg.stream.rate_hz, self._setpoint)
        self.streamer.start()
        t_stream = self.clock()
        self.events.write("stream_started", rate_hz=self.cfg.stream.rate_hz)
        self._wait(lambda: self.clock() - t_stream >= self.opts.offboard_after_s, self.opts.offboard_after_s + 1)
        st = self.streamer.stats()
        self.events.write("offboard_requested", stream_s=self.clock() - t_stream, sent=st.sent)
        try:
            link.start_offboard(timeout_s=3.0, min_stream_s=1.0,
                                min_rate_hz=min(20.0, 0.5 * self.cfg.stream.rate_hz))
        except LinkError as exc:
            self.streamer.stop()
            raise StartupError(f"offboard refused: {exc}") from exc
        self.ctrl.reset()
        self.events.write("offboard")
        self._set_phase(Phase.HOVER_START)

    # -- threads ------------------------------------------------------------------------------------------
    def _start_thread(self, fn, name: str) -> None:
        th = threading.Thread(target=self._guard(fn), name=name, daemon=True)
        self._threads.append(th)
        th.start()

    def _guard(self, fn):
        def run():
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - a thread bug is a failsafe with its reason on the bus
                name = threading.current_thread().name
                log.exception("thread %s failed", name)
                why = f"{name} thread failed: {type(exc).__name__}: {exc}"[:200]
                self.events.write("thread_failed", thread=name, error=why)
                self.land_request = (Failsafe.THREAD_FAILED, why)
                self._publish_failure(why)
        return run

    def _publish_failure(self, why: str) -> None:
        """Tell the fleet at once (the publisher itself may be the thread that died)."""
        try:
            vt = self.link.vehicle_time_unix_s() if self.link is not None else None
            if self.bus is not None and vt is not None and not self.silent:
                self.bus.publish_status(StatusMsg(self.cfg.name, vt, self.phase, Failsafe.THREAD_FAILED,
                                                  detail=why))
        except Exception:  # noqa: BLE001 - best effort: the land request is what matters
            log.exception("could not publish the thread failure")

    def _shutdown_threads(self) -> None:
        self._planner_stop.set()
        if self.streamer is not None:
            self.streamer.stop()
            self.events.write("stream", **_stats_dict(self.streamer.stats()),
                              track_err_rms_m=_clean(math.sqrt(self._track_err_sq / self._track_n))
                              if self._track_n else None, track_err_max_m=self._track_max,
                              hover_thrust=self.ctrl.hover_thrust_frac)
        self._pub_stop.set()
        for th in self._threads:
            th.join(3.0)

    # -- the setpoint callback (streamer thread) ------------------------------------------------------------
    def _setpoint(self, t_mono: float):
        link = self.link
        tel = link.telemetry()
        if tel.pos_ned_m is None or tel.vel_ned_mps is None or tel.pos_age_s > self.opts.pos_max_age_s:
            return None   # no fresh position: send nothing (the autopilot's offboard-loss failsafe acts)
        vt = link.vehicle_time_unix_s(t_mono)
        prev, cur = self._plans
        if vt is None or cur is None:
            return None
        plan = prev if (prev is not None and vt < cur.t0_s) else cur
        ref = plan.sample(vt)
        dt = 0.02 if self._sp_last_t is None else vt - self._sp_last_t
        self._sp_last_t = vt
        pos_w = tel.pos_ned_m + self.home
        sp = self.ctrl.step(vt, dt, ref, pos_w, tel.vel_ned_mps, tel.quat_wxyz)
        if link.in_control:
            err = float(np.linalg.norm(ref.pos_ned_m - pos_w))
            self._track_err_sq += err * err
            self._track_n += 1
            self._track_max = max(self._track_max, err)
            if tel.quat_wxyz is not None and self.hover_est is not None:
                h = self.hover_est.update(vt, sp.thrust, tel.quat_wxyz, float(tel.vel_ned_mps[2]),
                                          tel.landed_state == LandedState.IN_AIR)
                self.ctrl.set_hover_thrust(h)
        return sp

    # -- publisher thread -----------------------------------------------------------------------------------
    def _world_state(self):
        tel = self.link.telemetry()
        if tel.pos_ned_m is None or tel.vel_ned_mps is None:
            return tel, None, None, 0.0
        yaw = euler_from_quat(tel.quat_wxyz)[2] if tel.quat_wxyz is not None else 0.0
        return tel, tel.pos_ned_m + self.home, tel.vel_ned_mps.copy(), float(yaw)

    def _publisher(self) -> None:
        period = 1.0 / self.opts.state_rate_hz
        every = max(1, int(round(self.opts.state_rate_hz / self.opts.status_rate_hz)))
        k = 0
        next_s = self.clock()
        win_t, win_sent = self.clock(), 0
        while not self._pub_stop.is_set():
            tel, pos, vel, yaw = self._world_state()
            vt = tel.vehicle_time_unix_s
            fresh = pos is not None and vt is not None and tel.pos_age_s <= self.opts.pos_max_age_s
            if not self.silent and fresh:
                # a stale position is never published as if it were current (peers age it by arrival)
                self.bus.publish_state(StateMsg(self.cfg.name, vt, pos, vel, yaw, self.cfg.role,
                                                _MODE_MAP.get(tel.mode, FlightMode.OTHER), tel.armed, self.phase))
            k += 1
            if k % every == 0:
                now = self.clock()
                st = self.streamer.stats() if self.streamer is not None else None
                running = self.streamer is not None and self.streamer.running
                sent = st.sent if st is not None else 0
                rate = (sent - win_sent) / (now - win_t) if now > win_t else 0.0
                full_window = running and getattr(self, "_win_running", False)
                self._win_running = running
                win_t, win_sent = now, sent
                self._rate_hz = rate if running else 0.0
                hb = tel.heartbeat_age_s if math.isfinite(tel.heartbeat_age_s) else None
                solve_ms = status = None
                if self.last_solve is not None:
                    solve_ms, status = self.last_solve[0] * 1e3, self.last_solve[1]
                if not self.silent and vt is not None:
                    self.bus.publish_status(StatusMsg(self.cfg.name, vt, self.phase, self.failsafe, solve_ms, status,
                                                      hb, max(0.0, self._rate_hz), st.overruns if st else 0,
                                                      self.detail[:200], self.loss.action, self.loss.return_alt_m,
                                                      self.loss.home_ned_m, drops=self._drop_counts()))
                self.events.write("status", t_v=vt, phase=self.phase.value, failsafe=self.failsafe.value,
                                  pos=pos, mode=tel.mode.name, armed=tel.armed, sp_rate_hz=round(rate, 2),
                                  sp_window_full=full_window, sent=sent, overruns=st.overruns if st else 0,
                                  jitter_p99_ms=_clean(st.jitter_p99_ms) if st else None,
                                  hover_thrust=round(self.ctrl.hover_thrust_frac, 4), link_age_s=hb)
            next_s += period
            self._pub_stop.wait(max(0.0, next_s - self.clock()))

    def _drop_counts(self) -> dict[str, int]:
        """Dropped input by reason for the status message: the bus' and, if it counts any, the link's."""
        drops = dict(self.bus.drop_counts()) if hasattr(self.bus, "drop_counts") else {}
        link_drops = getattr(self.link, "drop_counts", None)
        if callable(link_drops):
            drops.update(link_drops())
        # only what StatusMsg accepts (a bad counter must never stop the publisher thread)
        ok = {k: v for k, v in drops.items() if isinstance(k, str) and re.fullmatch(r"[a-z0-9_]{1,40}", k)
              and isinstance(v, int) and not isinstance(v, bool) and v >= 0}
        return dict(sorted(ok.items())[:DROPS_MAX_REASONS])

    # -- planner thread ---------------------------------------------------------------------------------------
    def _planner_loop(self) -> None:
        next_local = self.clock()
        while not self._planner_stop.is_set():
            self._plan_tick()
            rate = max(0.05, self.link.vehicle_clock.rate)
            next_local += self.period_s / rate
            now = self.clock()
            if now > next_local + self.period_s / rate:
                next_local = now   # far behind (slow solves): do not burst
            self._planner_stop.wait(max(0.0, next_local - now))

    def _adopt(self, plan: Trajectory) -> None:
        prev, cur = self._plans
        self._plans = (cur, plan)

    def _plan_start_state(self, t_plan: float) -> tuple[TrajState, bool]:
        """State at which the next plan starts: the current plan's prediction, or the measurement when the
        vehicle is more than ``reset_m`` away from where its plan says (returns ``(state, reset)``)."""
        cur = self._plans[1]
        pred = cur.sample(t_plan)
        tel, pos, vel, yaw = self._world_state()
        if pos is None:
            return pred, False
        now_pred = cur.sample(self.link.vehicle_time_unix_s() or t_plan)
        if float(np.linalg.norm(now_pred.pos_ned_m - pos)) <= self.opts.reset_m:
            return pred, False
        lead = max(0.0, t_plan - (self.link.vehicle_time_unix_s() or t_plan))
        return TrajState(t_plan, pos + vel * lead, vel, np.zeros(3), pred.yaw_rad, 0.0), True

    def _publish_plan(self, vt: float, traj: Trajectory) -> None:
        if self.silent or not self.publish_plans:
            return
        self.bus.publish_plan(PlanMsg.from_trajectory(self.cfg.name, vt, self.plan_seq, traj))

    def _new_plan(self, vt: float, t_plan: float, traj: Trajectory, why: str) -> None:
        self._adopt(traj)
        self.plan_seq += 1
        self.events.write("plan", t_v=vt, t_plan=t_plan, seq=self.plan_seq, why=why, traj=traj_b64(traj))

    def _log_solve(self, t_plan: float, res, used: bool, kind: str | None = None) -> None:
        self.last_solve = (float(res.solve_time_s), res.status)
        kind = kind or ("replan" if getattr(res, "solved", True) else "non_solve")
        self.events.write("solve", t_v=t_plan, kind=kind, status=res.status.value,
                          solve_ms=float(res.solve_time_s) * 1e3,
                          iterations=int(res.iterations), min_clearance_m=_clean(getattr(res, "min_clearance_m", None)),
                          message=str(getattr(res, "message", ""))[:200], used=used)

    def _decision(self, d: safety.Decision, vt: float | None) -> None:
        self.failsafe = d.failsafe
        if (d.action, d.failsafe) != self._last_decision:
            self._last_decision = (d.action, d.failsafe)
            self.detail = d.reason
            self.events.write("decision", t_v=vt, action=d.action.value, failsafe=d.failsafe.value, reason=d.reason)
            log.info("decision: %s (%s): %s", d.action.value, d.failsafe.value, d.reason)

    def _apply_step(self, out: formation.StepOut, vt: float, t_plan: float, why: str) -> None:
        """Act on one formation step: log its solve, adopt its plan, report its decision, ask to land."""
        self._mem = out.memory
        if out.result is not None:
            self._log_solve(t_plan, out.result, used=not out.failed)
        if out.plan is not None:
            self._new_plan(vt, t_plan, out.plan, why if out.action is formation.Action.REPLAN else out.reason)
        if out.action not in (formation.Action.WAIT, formation.Action.AT_GOAL):
            d = safety.decision_from_step(out.action, out.reason)
            self._decision(d, vt)
            if out.action in formation.LANDING_ACTIONS:
                self.land_request = (d.failsafe, d.reason)

    def _plan_tick(self) -> None:
        if self.phase is not Phase.FORMATION and not (not self.is_leader and self.phase is Phase.HOVER_START):
            return
        vt = self.link.vehicle_time_unix_s()
        if vt is None:
            return
        t_plan = vt + self.opts.lookahead_s
        if self.is_leader:
            self._leader_tick(vt, t_plan)
        else:
            self._follower_tick(vt, t_plan)

    # leader
    def _leader_tick(self, vt: float, t_plan: float) -> None:
        from companion.core.history import History

        cur = self._plans[1]
        st, reset = self._plan_start_state(t_plan) if t_plan >= cur.t0_s else (cur.sample(t_plan), False)
        out = formation.leader_step(t_plan, st, cur, self._mem, self._step_cfg,
                                    lambda: self.planner.replan(t_plan, st, cur, self.goal))
        self._apply_step(out, vt, t_plan, "replan")
        if out.plan is not None:
            if reset and out.action is formation.Action.REPLAN:
                self._history = History(out.plan)
                self.events.write("history_restart", t_v=vt)
            else:
                self._history.adopt(t_plan, out.plan)
        if out.action is formation.Action.BRAKE_AT_GOAL:
            self._arrived_v = vt
            self.events.write("leader_arrived", t_v=vt)
        elif out.action is formation.Action.AT_GOAL:
            self._check_finish(vt)
        self._publish_plan(vt, self._history.composite())

    def _check_finish(self, vt: float, comp: Trajectory | None = None, names=None) -> None:
        from companion.core.follower import Slot as MpcSlot, slot_target

        if self.finish_reason is not None:
            return
        comp = self._history.composite() if comp is None else comp
        names = self.followers if names is None else names
        nb = neighbours_from_bus(self.bus, names, self.clock(), self.cfg.timeouts)
        settled = True
        for v in self.sc.followers:
            if v.name not in names or nb.uses.get(v.name) is not formation.PeerUse.PREDICTED:
                continue   # stopped, stale or lost: not waited for
            st = self.bus.last_received(v.name, Kind.STATE)
            tgt = slot_target(comp, MpcSlot(v.slot.p_m, v.slot.q_m, v.slot.r_m), vt).pos_ned_m
            if float(np.linalg.norm(np.asarray(st.msg.pos_ned_m) - tgt)) > self.sc.goal.follower_tolerance_m:
                settled = False
        if settled:
            self._settled_since = vt if self._settled_since is None else self._settled_since
            if vt - self._settled_since >= self.sc.goal.settle_s:
                self.finish_reason = "reached"
        else:
            self._settled_since = None
        if self.finish_reason is None and vt - self.t_formation0 > self.sc.goal.time_limit_s:
            self.finish_reason = "time_limit"
        if self.finish_reason is not None:
            self.events.write("finish", t_v=vt, reason=self.finish_reason)

    # follower
    def _follower_tick(self, vt: float, t_plan: float) -> None:
        now = self.clock()
        rec = self.bus.last_received(self.leader_name, Kind.PLAN)
        if self.phase is Phase.HOVER_START:
            if rec is None:
                return   # waiting for the leader's initial plan (the supervisor times out)
            self.t_formation0 = rec.msg.trajectory.t0_s
            self.events.write("formation_start", t_v=vt, t0_v=self.t_formation0)
            self._mem = formation.Memory(last_good_t_s=t_plan)
            self._set_phase(Phase.FORMATION)
        views = peer_views_from_bus(self.bus, self.others, now, self.leader_name)
        leader = views[self.leader_name]
        peers = [v for n, v in views.items() if n != self.leader_name]
        st, reset = self._plan_start_state(t_plan)

        def solve(leader_plan, obs, previous):
            return self.mpc.solve(t_plan, st, leader_plan, obs.plans, obs.stopped_ned_m, previous,
                                  regions=obs.regions)

        def solve_lead(ref, obs, previous):
            return self._leading_mpc().solve(t_plan, st, ref, obs.plans, obs.stopped_ned_m, previous,
                                             regions=obs.regions)

        out = formation.follower_step(t_plan, st, self._plans[1], self._mem, self._step_cfg, leader, peers, solve,
                                      me=self.cfg.name, solve_lead=solve_lead,
                                      slot=self._recovery_slot(), boxes=self.sc.obstacles)   # dead ends
        self._apply_step(out, vt, t_plan, "mpc" + (" (reset to measured)" if reset else ""))
        if out.acting_leader != self.acting_leader and out.acting_leader is not None:
            self.acting_leader = out.acting_leader
            self.events.write("succession", t_v=vt, acting_leader=out.acting_leader)
            log.warning("leader lost: %s leads the formation", out.acting_leader)
        if out.lead_plan is not None:   # this follower leads: the formation follows the lost leader's plan
            self._publish_plan(vt, out.lead_plan)
            self._check_succession_finish(vt, out.lead_plan)
        else:
            self._publish_plan(vt, self._plans[1])

    def _recovery_slot(self):
        """This follower's slot as the MPC's ``Slot`` (the formation step's dead-end watch needs it)."""
        from companion.core.follower import Slot as MpcSlot

        slot = self.cfg.slot
        return None if slot is None else MpcSlot(slot.p_m, slot.q_m, slot.r_m)

    def _leading_mpc(self):
        """The MPC a successor flies the lost leader's plan with: its slot is the leader's own place."""
        if self._lead_mpc is None:
            from companion.core.follower import FollowerMPC, Slot as MpcSlot

            self._lead_mpc = FollowerMPC(self.mpc.settings, MpcSlot(0.0, 0.0, 0.0), self.sc.follower_boxes())
        return self._lead_mpc

    def _check_succession_finish(self, vt: float, ref: Trajectory) -> None:
        """A successor ends the formation as the leader would: braked at the goal (its reference hovers),
        itself within tolerance of it, the others settled in their slots (``goal.settle_s``)."""
        if self.finish_reason is not None or np.linalg.norm(ref.sample(vt).vel_ned_mps) > 1e-6:
            return
        _, pos, _, _ = self._world_state()
        if pos is None or np.linalg.norm(pos - ref.sample(vt).pos_ned_m) > self.sc.goal.follower_tolerance_m:
            self._settled_since = None
            return
        self._check_finish(vt, ref, [n for n in self.followers if n != self.cfg.name])

    # -- flight supervision (main thread) -----------------------------------------------------------------
    def _set_phase(self, phase: Phase) -> None:
        if phase is not self.phase:
            self.phase = phase
            vt = self.link.vehicle_time_unix_s() if self.link is not None else None
            self.events.write("phase", phase=phase.value, t_v=vt)
            log.info("phase %s", phase.value)

    def _flight_time(self, vt: float | None) -> float | None:
        if vt is None or self.t_formation0 is None:
            return None
        return vt - self.t_formation0

    def _fly(self, link: MavlinkLink, bus: ZenohBus) -> Outcome:
        o = self.opts
        self._arrived_v = None
        self._settled_since = None
        self._mem = formation.Memory()
        self._step_cfg = safety.step_config(self.goal, self.sc.goal.radius_m, self.cfg.timeouts, self.cfg.failsafe,
                                            self.cfg.limits, self.sc.ground_alt_m,
                                            self.cfg.failsafe.succession or tuple(self.followers))
        self.acting_leader: str | None = None   # after a leader loss with succession: who leads now
        self._lead_mpc = None
        fault = next((f for f in self.sc.faults if f.kind is FaultKind.STOP and f.vehicle == self.cfg.name
                      and self.opts.inject_faults), None)
        t_wait0 = self.clock()
        if self.is_leader:
            from companion.core.history import History

            def ready():
                for n in self.followers:
                    st = bus.peer_state(n, self.clock(), self.cfg.timeouts.peer_stale_s)
                    if st is None or st.phase not in (Phase.HOVER_START, Phase.FORMATION):
                        return False
                return True

            if not self._wait(ready, o.ready_timeout_s, 0.1):
                if self._stop_req.is_set():
                    return self._interrupted()
                log.warning("not every follower is hovering at its start after %.0f s: starting anyway",
                            o.ready_timeout_s)
            vt = link.vehicle_time_unix_s()
            t0 = vt + o.start_delay_s
            res = self.leader_initial
            plan = restamp(res.trajectory, t0)
            self.t_formation0 = t0
            self._history = History(plan)
            self._mem = formation.Memory(last_good_t_s=t0)
            self.events.write("leader_initial", t0_v=t0, traj=traj_b64(plan),
                              initial=traj_b64(restamp(res.initial_trajectory, t0))
                              if res.initial_trajectory is not None else None,
                              path_ned_m=np.asarray(res.path_ned_m, float).tolist())
            self.events.write("formation_start", t_v=vt, t0_v=t0)
            self._new_plan(vt, t0, plan, "initial")
            self._set_phase(Phase.FORMATION)
            self._publish_plan(vt, self._history.composite())
        self._start_thread(self._planner_loop, "planner")

        while True:
            time.sleep(0.05)
            tel = link.telemetry()
            vt = link.vehicle_time_unix_s()
            if self._stop_req.is_set():
                return self._interrupted()
            control_taken = link.offboard_lost_to_other or (
                self.streamer is not None and self.streamer.stop_reason is StopReason.CONTROL_TAKEN)
            _, pos, _, _ = self._world_state()
            fence = safety.FenceAction.INSIDE
            if self.cfg.limits.geofence is not None and pos is not None:
                if self.cfg.limits.geofence.contains(pos):
                    self._outside_since = None
                else:
                    self._outside_since = getattr(self, "_outside_since", None) or self.clock()
                fence = safety.fence_action(self.cfg.limits.geofence, pos,
                                            0.0 if getattr(self, "_outside_since", None) is None
                                            else self.clock() - self._outside_since,
                                            self.cfg.failsafe.geofence_land_after_s)
            d = safety.decide(safety.SafetyInputs(tel.heartbeat_age_s, control_taken, fence), self.cfg.timeouts)
            if d.action is safety.Action.STOP_COMMANDING:
                self._decision(d, vt)
                return self._stop_commanding(d)
            if d.action is safety.Action.HOLD:
                self._decision(d, vt)
                return self._fence_hold(d)
            if d.action is safety.Action.LAND:
                self._decision(d, vt)
                return self._land(d.failsafe, via_hold_s=0.0)
            if self.land_request is not None:
                fs, why = self.land_request
                self.detail = why
                return self._land(fs)
            ft = self._flight_time(vt)
            if fault is not None and ft is not None and ft >= fault.at_s:
                return self._stop_fault(fault)
            if (self.is_leader or self.acting_leader == self.cfg.name) and self.finish_reason is not None:
                return self._land(Failsafe.NONE, normal=True)
            if not self.is_leader:
                for lead in {self.leader_name, self.acting_leader} - {None, self.cfg.name}:
                    lst = bus.peer_state(lead, self.clock(), self.cfg.timeouts.leader_lost_s)
                    if lst is not None and lst.phase in (Phase.LANDING, Phase.LANDED):
                        return self._land(Failsafe.NONE, normal=True)
                if self.t_formation0 is None and self.clock() - t_wait0 > o.ready_timeout_s:
                    self.detail = "the leader never started the formation"
                    return self._land(Failsafe.LEADER_LOST)
                if ft is not None and ft > self.sc.goal.time_limit_s + 30.0:
                    self.detail = "flight time limit"
                    return self._land(Failsafe.NONE, normal=True)

    def _fence_hold(self, d: safety.Decision) -> Outcome:
        """Outside the geofence: leave offboard through the autopilot's HOLD, hold for
        ``failsafe.geofence_land_after_s``, then land (reported as ``Failsafe.GEOFENCE`` throughout)."""
        link = self.link
        self._planner_stop.set()
        self.failsafe = d.failsafe
        try:
            link.hold()
        except LinkError as exc:
            log.warning("hold at the geofence failed: %s", exc)
        if self.streamer is not None:
            self.streamer.stop()
        self._set_phase(Phase.HOLD)
        self.events.write("geofence_hold", t_v=link.vehicle_time_unix_s(),
                          land_after_s=self.cfg.failsafe.geofence_land_after_s)
        self._wait(lambda: link.link_lost, self.cfg.failsafe.geofence_land_after_s, 0.05)
        if self._stop_req.is_set():
            return self._interrupted()
        if link.link_lost:
            return self._stop_commanding(safety.decide(safety.SafetyInputs(None), self.cfg.timeouts))
        self.detail = "outside the geofence: landing after the hold"
        return self._land(d.failsafe, via_hold_s=0.0, in_control=False)

    def _interrupted(self) -> Outcome:
        self.detail = "interrupted"
        if self.link is not None and self.link.in_control:
            try:
                self.link.hold()   # leave deliberately: no offboard-loss failsafe
            except LinkError as exc:
                log.warning("hold on interrupt failed: %s", exc)
        self._set_phase(Phase.HOLD)
        return Outcome.INTERRUPTED

    def _stop_commanding(self, d: safety.Decision) -> Outcome:
        self._planner_stop.set()
        if self.streamer is not None:
            self.streamer.stop()
        self._set_phase(Phase.STOPPED)
        link = self.link
        if d.failsafe is Failsafe.LINK_LOST:
            log.error("link lost: stopped commanding; the autopilot's failsafe (%s) flies the vehicle",
                      self.cfg.failsafe.autopilot_expectation)
            time.sleep(0.3)   # let the status go out
            return Outcome.LINK_LOST
        log.error("control taken by someone else (mode %s): stopped commanding", link.telemetry().mode.name)
        # keep publishing the state (an obstacle to the others) until disarmed or the link is lost
        self._wait(lambda: not link.telemetry().armed or link.link_lost, self.opts.landing_timeout_s * 5, 0.2)
        link.reset_control()
        return Outcome.CONTROL_TAKEN

    def _stop_fault(self, fault) -> Outcome:
        link = self.link
        vt = link.vehicle_time_unix_s()
        self.events.write("fault", t_v=vt, kind=fault.kind.value, at_s=fault.at_s)
        log.warning("stop fault at flight time %.1f s: holding, no more plans", fault.at_s)
        self.publish_plans = False
        self._planner_stop.set()
        self._set_phase(Phase.STOPPED)
        self.failsafe = Failsafe.NONE
        self.detail = "stop fault"
        try:
            link.hold()
        except LinkError as exc:
            log.error("hold failed: %s", exc)
        if self.streamer is not None:
            self.streamer.stop()
        # publish the state until at rest (others place the stopped obstacle there), then nothing at all
        self._wait(lambda: float(np.linalg.norm(link.telemetry().vel_ned_mps)) < 0.05, 4.0, 0.1)
        time.sleep(0.3)
        self.silent = True
        self.events.write("silent", t_v=link.vehicle_time_unix_s(), pos=self._world_state()[1])
        # land with the fleet (or when the leader is gone for good)
        bus = self.bus

        def fleet_lands():
            st = bus.last_received(self.leader_name, Kind.STATE)
            if st is not None and st.msg.phase in (Phase.LANDING, Phase.LANDED):
                return True
            return st is None or self.clock() - st.recv_s > self.cfg.failsafe.leader_lost_land_after_s

        if not self._wait(fleet_lands, self.sc.goal.time_limit_s + 60.0, 0.2) and self._stop_req.is_set():
            return self._interrupted()
        out = self._land(Failsafe.NONE, normal=True, in_control=False)
        return Outcome.STOPPED_FAULT if out is Outcome.LANDED else out

    def _landing_move(self, vt: float) -> None:
        """Before a normal landing, a vehicle of a vertical column moves sideways to its landing point
        (``Scenario.landing_offsets``, ``companion.core.landing``) in offboard, so that nobody lands onto
        another vehicle; vehicles with a clear footprint descend where they hover."""
        from companion.core.landing import landing_plan

        off = self.sc.landing_offsets().get(self.cfg.name)
        if off is None or float(np.linalg.norm(off)) < 0.05:
            return
        _, pos = self._world_state()[:2]
        if pos is None:
            return
        cur = self._plans[1]
        yaw = cur.sample(vt).yaw_rad if cur is not None else self.yaw0
        plan = landing_plan(vt, np.asarray(pos, float), yaw, off, limits=self.limits)
        self._plans = (cur, plan)
        t_move = float(plan.element_start_times_s[-1]) - vt + 1.0
        self.events.write("landing_move", t_v=vt, offset_m=[float(x) for x in off], move_s=t_move)
        self._wait(lambda: self.link.link_lost or self._stop_req.is_set()
                   or self.link.vehicle_time_unix_s() >= vt + t_move, t_move + 2.0, 0.05)

    def _land(self, fs: Failsafe, normal: bool = False, via_hold_s: float = 0.5, in_control: bool = True) -> Outcome:
        link = self.link
        self._planner_stop.set()
        self.failsafe = fs
        self._set_phase(Phase.LANDING)
        vt = link.vehicle_time_unix_s()
        self.events.write("landing", t_v=vt, failsafe=fs.value, normal=normal, detail=self.detail)
        if normal and in_control and link.in_control and self.streamer is not None:
            self._landing_move(vt)
        if in_control and link.in_control:
            try:
                link.hold()
            except LinkError as exc:
                log.warning("hold before landing failed: %s", exc)
        if self.streamer is not None:
            self.streamer.stop()
        if via_hold_s > 0:
            time.sleep(via_hold_s)
        try:
            link.land()
        except LinkError as exc:
            log.error("land command failed: %s", exc)
            return Outcome.LAND_FAILED
        tel = link.wait_for(lambda t: not t.armed, self.opts.landing_timeout_s)
        if tel is None:
            log.error("not disarmed %.0f s after LAND", self.opts.landing_timeout_s)
            return Outcome.LAND_FAILED
        self._set_phase(Phase.LANDED)
        time.sleep(0.3)   # the LANDED state goes out
        return Outcome.LANDED if normal else Outcome.LANDED_FAILSAFE


def signing_settings(m) -> SigningSettings | None:
    """The link's signing settings from ``[mavlink]`` (the key file was validated at load)."""
    if m.signing_key_file is None:
        return None
    from mavsign import read_key

    return SigningSettings(read_key(m.signing_key_file), require=m.require_signing,
                           max_skew_s=m.signing_max_skew_s)


def _stats_dict(st) -> dict:
    d = dataclasses.asdict(st)
    d["stop_reason"] = st.stop_reason.value
    return {k: (_clean(v) if isinstance(v, float) else v) for k, v in d.items()}
