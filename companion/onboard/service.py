"""The deployed companion service: one process per vehicle (``python -m companion --config FILE``).

Parts
-----
``CompanionService`` is assembled from parts named by what they do; each module holds one:

- ``companion/onboard/supervisor.py`` (``Supervisor``, main thread): the flight sequence of steps 2-7
  below and every exit (landing, stop commanding, interruption), acting on ``companion.onboard.safety``;
- ``companion/onboard/planner_loop.py`` (``PlannerLoop``, planner thread): the planners and one formation
  step (``companion.core.formation``) per re-plan period, what the bus knows of the peers;
- ``companion/onboard/publisher.py`` (``Publisher``, publisher thread): state, status and plans on Zenoh;
- ``companion/onboard/events.py``: the JSONL event log;
- this module: the service's state, its threads, the setpoint callback of the streamer thread.


Sequence (``CompanionService.run``)
-----------------------------------
1. Build the planner (leader: ``LeaderPlanner`` and its initial plan from the formation's start hover
   position, re-stamped later; follower: ``FollowerMPC``): a vehicle that cannot plan never takes off.
2. Open the Zenoh bus (``with`` block), connect the MAVLink link (the heartbeat must name
   ``mavlink.autopilot``, whose ``Personality`` answers every autopilot-specific question), request the
   telemetry intervals, read the hover thrust and failsafe parameters, wait for vehicle time. A vehicle
   already armed, airborne or in RTL/LAND makes the service passive (``_passive``; ``--rejoin``:
   ``_rejoin``). Audit the failsafe (``startup.audit_autopilot``), wait for readiness.
3. Start the publisher thread (state at ``state_rate_hz``, status at ``status_rate_hz``), wait until every
   scenario vehicle is alive on Zenoh (``fleet_timeout_s``). Latch the world frame on the ground
   (``startup.latch_frame``).
4. Arm (ArduPilot: in GUIDED), take off to the formation's start altitude (``[formation].start_alt_m``,
   followers ``+ r``), wait for the hover there. A failure from here on lands (or disarms) the vehicle.
5. Start the attitude stream (``SetpointStreamer`` at ``stream.rate_hz``): the callback samples the
   current plan at vehicle time and ``SetpointController`` closes the loop on the measured world state
   (LOCAL_POSITION_NED + the latched frame offset); the hover-thrust estimator is fed while in control. Only after
   the stream has run for ``offboard_after_s`` is OFFBOARD requested (``MavlinkLink.start_offboard``);
   a stream that has not yet run 1 s at the rate offboard needs (a starved computer) is waited for up to
   ``offboard_stream_wait_s`` more before start-up gives up and lands.
6. Formation. The leader waits (``StartupBudgets.leader_wait_s``) until every follower hovers at its start, then
   announces its initial plan starting ``start_delay_s`` later; that plan's ``t0`` is the formation's
   flight-time origin (``[[fault]].at_s`` counts from it). The planner thread re-plans every
   ``replan_period_s`` of vehicle time: the leader ``LeaderPlanner.replan`` (with the goal braking of the
   fast loop: once its stopping point is inside the goal zone it brakes to a hover at the goal), the followers
   ``FollowerMPC.solve`` with the leader's trajectory and every other vehicle as an obstacle, both through
   the formation step shared with the fast loop (``companion.core.formation``).
7. End. The leader, hovering at the goal, waits until it is itself within ``goal.radius_m`` of the goal
   and every active follower within ``goal.follower_tolerance_m`` of its slot target on the leader's
   flown path (``companion.core.arrival.arrival`` on its own state history and the followers' latest
   states: the definition the flight metrics use), continuously for ``goal.settle_s`` (or the time
   limit), then switches to phase LANDING; followers land when they see the leader's LANDING/LANDED
   phase. Landing: HOLD, then LAND, wait until disarmed.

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
line with ``ev`` (start, clock, phase, leader_initial, formation_start, step, plan, solve, decision, status,
stream_started, offboard_requested, offboard, fault, stream, end) and ``t_mono`` (local monotonic s);
vehicle times are ``t_v`` (unix s); plans carry ``traj`` = base64 of ``Trajectory.to_bytes()``.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from companion.core.lost import LossBehaviour
from companion.onboard.bus import ZenohBus
from companion.onboard.events import EventLog, _clean, restamp, traj_b64, traj_from_b64  # noqa: F401
from companion.onboard.config import VehicleConfig
from companion.core.elements import Trajectory
from companion.onboard.mavlink_link import (LandedState, MavlinkLink,
                                    SetpointStreamer, SigningSettings, personality_for)
from companion.onboard.frame_origin import FrameOffset
from companion.onboard.messages import Failsafe, Phase
from companion.core.results import SolveStatus
from companion.scenario import Role, Scenario
from companion.onboard.setpoint import (HoverThrustEstimator, SetpointController, SetpointGains,
                                SetpointLimits)

from companion.onboard.planner_loop import (PlannerLoop, _round_or_none, neighbours_from_bus,  # noqa: F401
                                            peer_views_from_bus)
from companion.onboard.publisher import Publisher
from companion.onboard.solve_timing import SolveTimer
from companion.onboard.supervisor import (HOVER_S, TELEMETRY_RATES_HZ, Outcome,  # noqa: F401
                                          ServiceError, StartupError, Supervisor)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServiceOptions:
    """Process-level knobs of the service (the vehicle's behaviour is in ``VehicleConfig``).

    Attributes
    ----------
    log_dir : Path
        Where ``<name>.log`` and ``<name>.jsonl`` go.
    fleet_timeout_s, landing_timeout_s : float
        Local seconds to wait for every vehicle alive on Zenoh, for the landing and disarm. The waits for
        the autopilot, arming, take-off and the other vehicles are the config's ``[startup]``
        (``StartupConfig.budgets``: per autopilot, and derived from each other between the roles).
    rejoin : bool
        The operator asked to take control of a vehicle that is already flying (``--rejoin``).
    offboard_after_s : float
        The attitude stream runs this long before OFFBOARD is requested (>= 1 s, docs/MAVLINK.md B.4 and C).
    offboard_stream_wait_s : float
        After ``offboard_after_s``, how long start-up waits (local seconds) for the stream to have run 1 s
        at the rate offboard needs (``min(20 Hz, stream.rate_hz / 2)``) before it gives up ("offboard
        refused", the vehicle lands); 0: check once.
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
    fleet_timeout_s: float = 180.0
    landing_timeout_s: float = 60.0
    offboard_after_s: float = 1.2
    offboard_stream_wait_s: float = 5.0
    start_delay_s: float = 1.5
    lookahead_s: float = 0.1
    reset_m: float = 0.6
    state_rate_hz: float = 10.0
    status_rate_hz: float = 2.0
    pos_max_age_s: float = 0.5
    inject_faults: bool = False
    rejoin: bool = False


class CompanionService(Supervisor, PlannerLoop, Publisher):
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
        self.pers = personality_for(cfg.mavlink.autopilot.value)
        self.budgets = cfg.startup.budgets(cfg.mavlink.autopilot, options.start_delay_s)
        #: world = local + offset; assumed at the configured home until latched on the ground
        self.frame = FrameOffset.assumed(self.home)
        self.frame_path = Path(options.log_dir) / f"{cfg.name}.frame.json"
        self._link_factory = link_factory or (lambda: MavlinkLink(
            cfg.mavlink.url, cfg.mavlink.source_system, cfg.mavlink.source_component, cfg.mavlink.target_system,
            cfg.timeouts.link_loss_s, clock=clock, personality=self.pers, link_loss_max_s=cfg.timeouts.link_loss_max_s,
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
        # (vehicle time s, world NED m) of this vehicle's fresh states from the formation start on: the
        # leader's flown path for its finish check (companion.core.arrival); appended by the publisher
        self._own_track: list[tuple[float, np.ndarray]] = []
        self.finish_reason: str | None = None    # leader: why the fleet lands
        self.land_request: tuple[Failsafe, str] | None = None
        self.plan_seq = 0
        self._plan_lock = threading.Lock()
        self._plan_sent: tuple[float, float, Trajectory, int] | None = None   # last sent: local s, vehicle s, plan, seq
        self.plan_republished = 0
        self._plan_rep_last: Trajectory | None = None
        self.last_solve: tuple[float, SolveStatus] | None = None
        self.solve_timer = SolveTimer()   # wall and CPU time of each planner call (the solve events)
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
                                yaw_rate_max_radps=cfg.limits.yaw_rate_max_radps),
            tilt_compensation=self.pers.thrust_tilt_compensation)
        self.hover_est: HoverThrustEstimator | None = None
        self.loss = LossBehaviour()       # the autopilot's offboard-loss behaviour, read at start-up
        self.acting_leader: str | None = None
        self.failsafe_text: str | None = None     # the autopilot's audited failsafe, in words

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
                              mavlink_drops=self.link.drop_counts() if self.link is not None else None,
                              zenoh_drops=self.bus.drop_counts() if hasattr(self.bus, "drop_counts") else None)
            self.events.close()
        return outcome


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
        ref = plan.sample_fast(vt)   # the scalar closed form: the stream runs at 60 Hz
        dt = 0.02 if self._sp_last_t is None else vt - self._sp_last_t
        self._sp_last_t = vt
        pos_w = self.frame.to_world(tel.pos_ned_m)
        sp = self.ctrl.step(vt, dt, ref, pos_w, tel.vel_ned_mps, tel.quat_wxyz)
        if link.in_control:
            err = float(np.linalg.norm(ref.pos_ned_m - pos_w))
            self._track_err_sq += err * err
            self._track_n += 1
            self._track_max = max(self._track_max, err)
            if tel.quat_wxyz is not None and self.hover_est is not None:
                # the estimator's model is thrust * cos(tilt) = hover share; where the autopilot applies its
                # own angle boost, the thrust it produces is ours / cos(tilt)
                thr = sp.thrust if self.ctrl.tilt_compensation else sp.thrust / max(0.5, math.cos(sp.tilt_rad))
                h = self.hover_est.update(vt, thr, tel.quat_wxyz, float(tel.vel_ned_mps[2]),
                                          tel.landed_state == LandedState.IN_AIR)
                self.ctrl.set_hover_thrust(h)
        return sp


def signing_settings(m) -> SigningSettings | None:
    """The link's signing settings from ``[mavlink]`` (the key file was validated at load)."""
    if m.signing_key_file is None:
        return None
    from mavsign import read_key

    return SigningSettings(read_key(m.signing_key_file), require=m.require_signing,
                           max_skew_s=m.signing_max_skew_s, reorder_window_s=m.signing_reorder_window_s)


def _stats_dict(st) -> dict:
    d = dataclasses.asdict(st)
    d["stop_reason"] = st.stop_reason.value
    return {k: (_clean(v) if isinstance(v, float) else v) for k, v in d.items()}
