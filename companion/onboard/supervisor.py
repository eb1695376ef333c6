"""The flight sequence of a companion: connect, checks, take-off, offboard, formation, landing, exits.

``Supervisor`` is one part of ``CompanionService`` (``companion/onboard/service.py``); it runs on the
main thread. ``_run_with`` connects the MAVLink link and checks that the autopilot is the configured one,
requests the telemetry, reads the hover thrust (never guessed) and audits the autopilot's failsafe
parameters (``companion.onboard.startup``); it goes passive (``_passive``) when someone else already
flies the vehicle, or takes it back on ``--rejoin`` (``_rejoin``); otherwise it waits for the autopilot
to be ready and for the whole fleet on Zenoh, latches the world frame on the ground, takes off
(``_takeoff``), starts the setpoint stream and only then asks for OFFBOARD (``_start_stream``); a start-up
that fails after arming lands or disarms (``_abort_startup``). ``_fly`` supervises the formation: it
applies the pure failsafe decisions of ``companion.onboard.safety`` (link lost, mode taken, leader lost,
geofence, MPC ladder, thread failure, stop fault, interruption) and ends in ``_land`` or
``_stop_commanding``. ``Outcome`` is the result (exit codes in ``companion/__main__.py``);
``StartupError`` means the vehicle could not be made ready.
"""
from __future__ import annotations

import dataclasses
import enum
import logging
import math
import time
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mav

from companion.core import formation
from companion.core.lost import LossAction, LossBehaviour, px4_loss_action
from companion.onboard import safety
from companion.onboard.bus import Kind, ZenohBus
from companion.onboard.events import restamp, traj_b64
from companion.onboard.config import OffboardLossAction
from companion.core.elements import Trajectory
from companion.onboard.mavlink_link import (CommandRejected, LandedState, LinkError, MavlinkLink,
                                    ParamError, SetpointStreamer, StopReason)
from companion.onboard.frame_origin import OriginSettings
from companion.onboard import startup as su
from companion.onboard.messages import Failsafe, Phase
from companion.scenario import FaultKind
from companion.onboard.setpoint import (HoverEstimatorSettings, HoverThrustEstimator)

log = logging.getLogger(__name__)


HOVER_S = formation.HOVER_S   # hover plans last "for ever"


TELEMETRY_RATES_HZ = {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
                      mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, mav.MAVLINK_MSG_ID_SYSTEM_TIME: 2.0,
                      mav.MAVLINK_MSG_ID_HOME_POSITION: 1.0}


# the audited failsafe (ArduPilot) as the behaviour peers model (PX4 reads COM_OBL_RC_ACT itself: px4_loss_action)
_LOSS_ACTION = {OffboardLossAction.LAND: LossAction.LAND, OffboardLossAction.HOLD: LossAction.HOLD,
                OffboardLossAction.RETURN: LossAction.RETURN}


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
    PASSIVE = "passive"                    # found the vehicle flown by someone else: never took over
    INTERRUPTED = "interrupted"            # SIGINT/SIGTERM
    LAND_FAILED = "land_failed"            # could not land / disarm in time

    @property
    def ok(self) -> bool:
        return self in (Outcome.LANDED, Outcome.STOPPED_FAULT)


class Supervisor:
    """The flight sequence of ``CompanionService`` (main thread): start-up, take-off, offboard, supervision, landing."""

    def _wait(self, pred: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
        deadline = self.clock() + timeout_s
        while True:
            if pred():
                return True
            if self._stop_req.is_set() or self.clock() > deadline:
                return False
            time.sleep(step_s)

    def _run_with(self, link: MavlinkLink, bus: ZenohBus) -> Outcome:
        o, b, pers = self.opts, self.budgets, self.pers
        try:
            tel = link.connect(b.connect_timeout_s)
        except LinkError as exc:
            raise StartupError(str(exc)) from exc
        if tel.autopilot is not pers.autopilot:
            raise su.PreflightRefused(
                f"{self.cfg.files[0] if self.cfg.files else 'config'}: mavlink.autopilot: "
                f"{self.cfg.mavlink.autopilot.value!r} but the vehicle's heartbeat says {tel.autopilot.name}; fix: set "
                f"mavlink.autopilot to the autopilot on {self.cfg.mavlink.url}")
        rates = {**TELEMETRY_RATES_HZ, **pers.extra_rates_hz}
        if self.cfg.geodetic is not None:     # the start is also checked by GPS (config [geodetic])
            rates[mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] = 5.0
            rates[mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN] = 1.0
        res = link.request_intervals(rates, strict=False)
        bad = {k: v.name for k, v in res.items() if v.name != "ACCEPTED"}
        if bad:
            log.warning("message intervals not accepted: %s", bad)
        # unknown names are answered with PARAM_ERROR by PX4 and not at all by ArduPilot: every name times
        # out on its own, and only the hover thrust is needed to fly (the rest is audited below)
        names = (pers.hover_thrust_param, *pers.failsafe_params, *pers.thrust_params)
        try:   # a silent autopilot costs a timeout per retry for every unknown name: fewer retries there
            params = link.read_params(names, retries=3 if pers.answers_unknown_params else 2)
        except ParamError as exc:
            params = exc.got
        if pers.hover_thrust_param not in params:
            raise StartupError(f"cannot read {pers.hover_thrust_param}: the hover thrust is never guessed")
        self.events.write("params", **params)
        hover = float(params[pers.hover_thrust_param])
        self.ctrl.set_hover_thrust(min(0.9, max(0.1, hover)))
        self.hover_est = HoverThrustEstimator(HoverEstimatorSettings(initial=min(0.9, max(0.1, hover))))
        tel = link.wait_for(lambda t: t.vehicle_time_unix_s is not None and t.time_boot_s is not None,
                            b.connect_timeout_s)
        if tel is None:
            raise StartupError("no SYSTEM_TIME from the autopilot")
        boot_epoch = tel.vehicle_time_unix_s - tel.time_boot_s
        self.boot_epoch_unix_s = boot_epoch
        self.events.write("clock", boot_epoch_unix_s=boot_epoch, sysid=link.target_system)
        why = su.passive_reason(tel)
        if why is not None and not o.rejoin:
            return self._passive(link, why)
        if why is None:
            reading = su.audit_autopilot(link, pers, self.cfg, self.sc, params, self.events)
        else:
            reading = su.audit_autopilot(
                link, pers, dataclasses.replace(self.cfg, failsafe=dataclasses.replace(
                    self.cfg.failsafe, set_autopilot_params=False)), self.sc, params, self.events)
        self.failsafe_text = reading.describe()
        log.info("%s", self.failsafe_text)
        self.events.write("failsafe_audit", action=reading.action.value, text=reading.describe())
        self._read_loss_behaviour(reading)
        if why is not None:
            return self._rejoin(link, bus, why, boot_epoch)
        tel = link.wait_for(lambda t: pers.ready(t)[0], b.autopilot_ready_timeout_s)
        if tel is None:
            raise StartupError(f"the autopilot is not ready after {b.autopilot_ready_timeout_s:g} s: "
                               f"{pers.ready(link.telemetry())[1]}")
        link.healthy.set()
        self._start_thread(self._publisher, "publisher")
        self._set_phase(Phase.READY)
        # every vehicle of the fleet alive on Zenoh
        if not bus.wait_for(lambda b_: set(self.others) <= b_.alive_peers(), o.fleet_timeout_s):
            if self._stop_req.is_set():
                return Outcome.INTERRUPTED
            raise StartupError(f"fleet incomplete after {o.fleet_timeout_s} s: alive {sorted(bus.alive_peers())}, "
                               f"need {sorted(self.others)}")
        self.events.write("fleet_alive", peers=sorted(bus.alive_peers()))
        s = self.cfg.startup
        geo: list = []
        try:
            self.frame = su.latch_frame(link, OriginSettings(window_s=s.origin_window_s, rest_speed_mps=s.rest_speed_mps,
                                                             start_tol_xy_m=s.start_tol_xy_m,
                                                             start_tol_z_m=s.start_tol_z_m),
                                        self.home, timeout_s=self.budgets.autopilot_ready_timeout_s, clock=self.clock,
                                        stop=self._stop_req.is_set, geodetic=self.cfg.geodetic, geo_out=geo)
        except su.FrameRefused as exc:
            raise StartupError(f"not taking off: {exc}") from exc
        if geo:
            self.events.write("geodetic_start", **geo[-1].as_dict())
            log.info("at its start by %s: %.2f m horizontally, %.2f m vertically from home in the fleet's frame",
                     geo[-1].source, geo[-1].distance_xy_m, geo[-1].distance_z_m)
        su.save_frame(self.frame_path, self.frame, boot_epoch)
        self.events.write("frame", **self.frame.as_dict())
        log.info("world frame latched: offset %s m (local position on the ground %s m, %d samples)",
                 np.round(self.frame.offset_ned_m, 3).tolist(), np.round(self.frame.mean_local_ned_m, 3).tolist(),
                 self.frame.samples)
        try:
            self._takeoff(link)
            if self._stop_req.is_set():
                return self._interrupted()
            self._start_stream(link)
        except (StartupError, LinkError) as exc:
            self._abort_startup(link, str(exc))
            raise
        return self._fly(link, bus)

    def _read_loss_behaviour(self, reading) -> None:
        """What the autopilot does if this companion's setpoints stop (from the audited failsafe reading),
        published in every status so that the others model this vehicle by it if it goes silent
        (``companion.core.lost``)."""
        if reading.autopilot == "px4":
            action = px4_loss_action(reading.action_value)
        else:
            action = _LOSS_ACTION.get(reading.action, LossAction.UNKNOWN)
        ret_alt = reading.return_alt_m if action is LossAction.RETURN else None
        if action is LossAction.RETURN and ret_alt is None:
            log.warning("cannot read %s: peers will model a loss as unknown", reading.return_alt_param)
        after = reading.gcs_timeout_s if reading.autopilot == "ardupilot" else reading.setpoint_timeout_s
        after = float(after) if after is not None and math.isfinite(after) and after >= 0 else None
        self.loss = LossBehaviour(action, ret_alt, tuple(float(x) for x in self.home) if ret_alt is not None else None,
                                  after)
        self.events.write("loss_behaviour", action=action.value, return_alt_m=ret_alt, after_s=after)

    def _takeoff(self, link: MavlinkLink) -> None:
        b, pers, s = self.budgets, self.pers, self.cfg.startup
        self._set_phase(Phase.TAKEOFF)
        if pers.mode_before_arm is not None:   # ArduPilot: GUIDED before arming (no take-off from STABILIZE)
            params, mode = pers.mode_before_arm
            try:
                link.set_mode(params, mode)
            except LinkError as exc:
                raise StartupError(f"cannot switch to {mode.name} before arming: {exc}") from exc
        deadline = self.clock() + b.arm_timeout_s
        while True:   # prearm (home) may become valid a little after boot
            try:
                link.arm()
                break
            except CommandRejected as exc:
                if self.clock() > deadline or self._stop_req.is_set():
                    raise StartupError(f"arming refused for {b.arm_timeout_s:g} s: {exc}") from exc
                time.sleep(0.3)
        # a start hover below the autopilot's minimum take-off altitude ([formation].min_takeoff_alt_m):
        # take off to that altitude, then the offboard stream's start hover brings the vehicle down to it
        climb = max(float(self.home[2] - self.hover_target[2]), float(self.sc.min_takeoff_alt_m))
        try:
            link.takeoff(climb)
        except LinkError as exc:
            raise StartupError(f"take-off refused: {exc}") from exc
        # the target in the autopilot's own frame; its estimate of the altitude errs: allow alt_tol_m
        climb_to = np.array([self.hover_target[0], self.hover_target[1], self.home[2] - climb], float)
        target_local_z = float(self.frame.to_local(climb_to)[2])
        self.events.write("takeoff", alt_above_home_m=climb, target_local_z_m=target_local_z)
        ok = link.wait_for(lambda t: t.mode == pers.takeoff_end_mode and t.landed_state == LandedState.IN_AIR
                           and t.pos_ned_m is not None and abs(t.pos_ned_m[2] - target_local_z) < s.alt_tol_m
                           and float(np.linalg.norm(t.vel_ned_mps)) <= s.rest_speed_mps, b.takeoff_timeout_s)
        if ok is None:
            tel = link.telemetry()
            raise StartupError(f"takeoff did not end hovering at {climb:.2f} m above the start within "
                               f"{b.takeoff_timeout_s:g} s (mode {tel.mode.name}, local pos {tel.pos_ned_m}, "
                               f"target local z {target_local_z:.2f} +- {s.alt_tol_m:g} m)")

    def _start_stream(self, link: MavlinkLink) -> None:
        vt = link.vehicle_time_unix_s()
        self._plans = (None, Trajectory.hover(vt, self.hover_target, self.yaw0, HOVER_S, limits=self.limits))
        self.ctrl.reset()
        if self.pers.control_from_first_setpoint:
            link.expect_control_from_setpoints()   # ArduPilot: GUIDED already; the first setpoint takes control
        self.streamer = SetpointStreamer(link, self.cfg.stream.rate_hz, self._setpoint)
        self.streamer.start()
        t_stream = self.clock()
        self.events.write("stream_started", rate_hz=self.cfg.stream.rate_hz)
        self._wait(lambda: self.clock() - t_stream >= self.opts.offboard_after_s, self.opts.offboard_after_s + 1)
        min_rate_hz = min(20.0, 0.5 * self.cfg.stream.rate_hz)
        if self.pers.needs_stream_before_offboard:   # a starved stream gets time to catch up, not a landing
            t_wait = self.clock()
            ok = self._wait(lambda: link.attitude_stream_ok(1.0, min_rate_hz) or link.link_lost
                            or self._stop_req.is_set(), self.opts.offboard_stream_wait_s)
            if self.clock() - t_wait > 0.1:
                self.events.write("offboard_stream_wait", waited_s=self.clock() - t_wait, ok=ok)
        st = self.streamer.stats()
        self.events.write("offboard_requested", stream_s=self.clock() - t_stream, sent=st.sent)
        try:
            link.start_offboard(timeout_s=3.0, min_stream_s=1.0, min_rate_hz=min_rate_hz)
        except LinkError as exc:
            self.streamer.stop()
            raise StartupError(f"offboard refused: {exc}") from exc
        self.ctrl.reset()
        self.events.write("offboard")
        self._set_phase(Phase.HOVER_START)

    # -- flight supervision (main thread) -----------------------------------------------------------------
    def _set_phase(self, phase: Phase) -> None:
        if phase is not self.phase:
            self.phase = phase
            vt = self.link.vehicle_time_unix_s() if self.link is not None else None
            self.events.write("phase", phase=phase.value, t_v=vt)
            log.info("phase %s", phase.value)

    def motion_epoch_v(self) -> float | None:
        """Vehicle time (unix s) at which the scenario's moving boxes are at their corners: the autopilot's
        boot plus ``[world].motion_start_s`` (the simulator moves them on its time, every simulated
        autopilot's ``time_boot``); None without moving boxes or before SYSTEM_TIME."""
        if not any(b.moving for b in self.sc.obstacles) or getattr(self, "boot_epoch_unix_s", None) is None:
            return None
        return self.boot_epoch_unix_s + self.sc.motion_start_s

    def _initial_for_moving_boxes(self, t0_v: float, e_v: float):
        """The leader's initial plan for a formation starting at ``t0_v`` among boxes at their corners at
        ``e_v``: the start-up plan when they start together, else planned again with the boxes where
        they are by then; the planner then re-plans in vehicle time."""
        res = self.leader_initial
        late_s = t0_v - e_v
        if late_s > 0.05:
            self.planner.set_motion_epoch(-late_s)    # flight time 0 = t0_v
            again = self._timer().wrap(self.planner.initial_plan)(0.0, self.hover_target, self.yaw0, self.goal)
            self._log_solve(0.0, again, used=again.status.usable, kind="initial")
            if again.status.usable and again.trajectory is not None:
                res = again
            else:
                log.warning("initial plan with the boxes %.1f s on failed (%s): flying the start-up plan",
                            late_s, again.message)
        self.planner.set_motion_epoch(e_v)
        self.events.write("moving_boxes", t0_v=t0_v, motion_epoch_v=e_v, late_s=late_s)
        return res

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
                                            self.cfg.failsafe.succession or tuple(self.followers),
                                            downwash=formation.downwash_of(self.sc), lost_overrides=self.cfg.lost)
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

            if not self._wait(ready, self.budgets.leader_wait_s, 0.1):
                if self._stop_req.is_set():
                    return self._interrupted()
                log.warning("not every follower is hovering at its start after %.0f s: starting anyway",
                            self.budgets.leader_wait_s)
            e_v = self.motion_epoch_v()
            if e_v is not None:   # moving boxes: start when they are at their corners (the fast loop's flight)
                rate = max(0.05, link.vehicle_clock.rate)
                vt = link.vehicle_time_unix_s()
                self._wait(lambda: link.vehicle_time_unix_s() + o.start_delay_s >= e_v,
                           max(0.0, e_v - vt) / rate + 5.0)
                if self._stop_req.is_set():
                    return self._interrupted()
            vt = link.vehicle_time_unix_s()
            t0 = vt + o.start_delay_s
            res = self.leader_initial if e_v is None else self._initial_for_moving_boxes(t0, e_v)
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
            self._send_plan(vt, self._history.composite())
        self._start_thread(self._planner_loop, "planner")
        self._start_thread(self._plan_keeper, "plan_keeper")   # a long solve never silences the plan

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
            d = safety.decide(safety.SafetyInputs(tel.heartbeat_age_s, control_taken, fence,
                                                  vehicle_rate=link.vehicle_clock.rate), self.cfg.timeouts)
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
                self.detail = f"formation finished ({self.finish_reason})"
                return self._land(Failsafe.NONE, normal=True)
            if not self.is_leader:
                for lead in {self.leader_name, self.acting_leader} - {None, self.cfg.name}:
                    lst = bus.peer_state(lead, self.clock(), self.cfg.timeouts.leader_lost_s)
                    if lst is not None and lst.phase in (Phase.LANDING, Phase.LANDED):
                        self.detail = f"the leader {lead} is {lst.phase.value}"
                        return self._land(Failsafe.NONE, normal=True)
                if self.t_formation0 is None and self.clock() - t_wait0 > self.budgets.follower_wait_s:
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
            log.error("link lost: stopped commanding; the autopilot's own failsafe flies the vehicle: %s",
                      self.failsafe_text or self.cfg.failsafe.autopilot_expectation)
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
        rest = self.cfg.startup.rest_speed_mps     # a real hold wanders at a few tenths of a m/s
        self._wait(lambda: float(np.linalg.norm(link.telemetry().vel_ned_mps)) <= rest, 4.0, 0.1)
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
        self.detail = "stop fault: landing with the fleet"
        out = self._land(Failsafe.NONE, normal=True, in_control=False)
        return Outcome.STOPPED_FAULT if out is Outcome.LANDED else out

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

    def _landing_move(self, vt: float) -> None:
        """Before a normal landing, a vehicle of a vertical column moves sideways to its landing point
        (``Scenario.landing_offsets``, ``companion.core.landing``) in offboard, so that nobody lands onto
        another vehicle; vehicles with a clear footprint descend where they hover."""
        from companion.core.landing import landing_plan, offset_to

        _, pos = self._world_state()[:2]
        if pos is None:
            return
        cur = self._plans[1]
        yaw = cur.sample(vt).yaw_rad if cur is not None else self.yaw0
        point = self._landing_point(vt)
        if point is not None:      # where the formation really hovers (its slot targets on the leader's path)
            off = offset_to(pos, yaw, point)
        else:                      # no leader plan at hand: the nominal slots
            off = self.sc.landing_offsets().get(self.cfg.name, np.zeros(2))
        off = self._clear_of_lost(pos, yaw, off)
        if float(np.linalg.norm(off)) < 0.05:
            return
        plan = landing_plan(vt, np.asarray(pos, float), yaw, off, limits=self.limits)
        self._plans = (cur, plan)
        t_move = float(plan.element_start_times_s[-1]) - vt + 1.0
        self.events.write("landing_move", t_v=vt, offset_m=[float(x) for x in off], move_s=t_move)
        self._wait(lambda: self.link.link_lost or self._stop_req.is_set()
                   or self.link.vehicle_time_unix_s() >= vt + t_move, t_move + 2.0, 0.05)

    def _clear_of_lost(self, pos, yaw: float, off):
        """The landing offset moved, if needed, so that the vehicle lands clear of where a silent peer may
        stand (its lost region's footprint, widened by the largest vehicle radius; e.g. a dead leader that
        landed by its failsafe near the goal). Unchanged when nothing is lost or nothing is clear."""
        from companion.core.landing import clear_of_footprints, landing_point, offset_to

        regions = [b for b in getattr(self, "lost_regions", ()) if b.name.startswith("lost")]   # silent peers
        if not regions:
            return off
        r_other = max(v.radius_m for v in self.sc.vehicles)
        prints = [(np.asarray(b.lo_ned_m[:2]) - r_other, np.asarray(b.hi_ned_m[:2]) + r_other) for b in regions]
        want = landing_point(pos, yaw, off)[:2]
        try:
            got = clear_of_footprints(want, self.sc.vehicle(self.cfg.name).radius_m, prints,
                                      self.sc.landing_clearance_m)
        except ValueError as exc:
            log.warning("landing point: %s; landing where planned", exc)
            return off
        if float(np.linalg.norm(got - want)) > 1e-6:
            self.events.write("landing_clear_of_lost", planned=[float(x) for x in want], point=[float(x) for x in got],
                              regions=[b.name for b in regions])
            log.info("landing %.1f m from the planned point, clear of a lost peer's region",
                     float(np.linalg.norm(got - want)))
        return offset_to(pos, yaw, got)

    def _landing_point(self, vt: float):
        """This vehicle's landing point (``Scenario.landing_points``) on the leader's plan the formation flew:
        the leader's own composite, a follower's last received leader plan; None without one."""
        if getattr(self, "acting_leader", None) not in (None, self.leader_name):
            return None      # a successor leads: its reference is not the leader's plan
        try:
            if self.cfg.name == self.leader_name:
                hist = getattr(self, "_history", None)
                plan = hist.composite() if hist is not None else None
            else:
                rec = self.bus.last_received(self.leader_name, Kind.PLAN)
                plan = rec.msg.trajectory if rec is not None else None
            if plan is None:
                return None
            return self.sc.landing_points(plan, vt).get(self.cfg.name)
        except (ValueError, AttributeError) as exc:     # no landing place, no bus: the nominal offsets
            log.warning("landing point from the leader's plan: %s; landing on the nominal offsets", exc)
            return None

    def _passive(self, link: MavlinkLink, why: str) -> Outcome:
        """Someone else flies the vehicle: never arm, take off or ask for control; publish its real state
        (an obstacle to the others) until it is disarmed on the ground or the link is lost."""
        log.error("passive: %s; this companion will not arm, take off or take control (restart it with "
                  "--rejoin to take control)", why)
        self.failsafe = Failsafe.AUTOPILOT
        self.detail = f"passive: {why}"
        self.events.write("passive", reason=why)
        # no companion heartbeat while passive: on ArduPilot it would feed the GCS failsafe (MAV_GCS_SYSID)
        # and keep a vehicle without setpoints from landing
        link.healthy.clear()
        self._start_thread(self._publisher, "publisher")
        self._set_phase(Phase.STOPPED)
        self._wait(lambda: (not link.telemetry().armed and link.telemetry().landed_state
                            in (LandedState.ON_GROUND, LandedState.UNDEFINED)) or link.link_lost,
                   1e9, 0.2)
        if self._stop_req.is_set():
            self.detail = "interrupted (passive)"
            return Outcome.INTERRUPTED
        return Outcome.PASSIVE

    def _rejoin(self, link: MavlinkLink, bus: ZenohBus, why: str, boot_epoch: float) -> Outcome:
        """``--rejoin``: the operator hands a flying vehicle back to the companion. It hovers where it is
        (in the frame latched on the ground during this boot) and, as a follower, joins the formation."""
        log.warning("rejoin requested by the operator (--rejoin): taking control although %s", why)
        self.events.write("rejoin", reason=why)
        frame = su.load_frame(self.frame_path, boot_epoch)
        if frame is None:
            raise StartupError(f"--rejoin: no world frame latched on the ground during this autopilot boot "
                               f"({self.frame_path}); the vehicle's position in the shared frame is unknown: land it "
                               "and start normally")
        self.frame = frame
        tel = link.telemetry()
        if not tel.armed or tel.pos_ned_m is None:
            raise StartupError("--rejoin: the vehicle is not armed and flying; start normally instead")
        link.healthy.set()
        self._start_thread(self._publisher, "publisher")
        self._set_phase(Phase.HOLD)
        self.hover_target = self.frame.to_world(tel.pos_ned_m)
        if self.pers.mode_before_arm is not None:
            params, mode = self.pers.mode_before_arm
            link.set_mode(params, mode)
        self._start_stream(link)
        if self.is_leader:
            self.detail = "rejoined: the leader lands (its formation cannot be resumed)"
            return self._land(Failsafe.NONE)
        return self._fly(link, bus)

    def _abort_startup(self, link: MavlinkLink, why: str) -> None:
        """A start-up step failed after arming: never leave the vehicle armed or hovering. In the air it
        lands; on the ground it disarms."""
        tel = link.telemetry()
        self.events.write("startup_abort", reason=why, landed_state=tel.landed_state.name, armed=tel.armed,
                          link_lost=link.link_lost)
        if not tel.armed or link.link_lost:
            log.error("start-up failed (%s); the vehicle is %s: nothing to land", why,
                      "out of reach" if link.link_lost else "disarmed")
            return
        if self.streamer is not None:
            self.streamer.stop()
        try:
            airborne = tel.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF) or (
                tel.pos_ned_m is not None and self.frame.to_world(tel.pos_ned_m)[2] < self.home[2] - 0.5)
            if airborne:
                log.error("start-up failed in the air (%s): landing", why)
                self._set_phase(Phase.LANDING)
                link.land()
                if link.wait_for(lambda t: not t.armed, self.opts.landing_timeout_s) is not None:
                    self._set_phase(Phase.LANDED)
            else:
                log.error("start-up failed on the ground (%s): disarming", why)
                link.disarm()
        except LinkError as exc:
            log.error("could not land/disarm after the failed start-up: %s", exc)
