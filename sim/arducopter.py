"""Emulated ArduCopter flight stack for one vehicle (pure code): modes, arming, GUIDED, failsafes, landing.

The counterpart of :class:`sim.flightstack.FlightStack` (PX4) with the same interface, used by the
MAVLink layer through :mod:`sim.personality`. Inputs are the reported (estimated) state and decoded
setpoints; :meth:`ArduCopterStack.update` returns an inner-loop :class:`~sim.stack_base.Command`. The
mode/arming skeleton both stacks share is :class:`sim.stack_base.StackBase`. Time ``t_s`` is always sim
time, an argument. The behaviour (docs/SIMULATOR.md, "ArduCopter"):

- boots disarmed in STABILIZE; the EKF origin and home are set ``home_delay_s`` after boot, the
  position estimate (LOCAL_POSITION_NED, pre-arm bit) is ready ``ready_delay_s`` after boot; arming is
  refused before that and in LAND/RTL; home moves to the vehicle's position at every arming;
- NAV_TAKEOFF only in GUIDED, armed and landed, altitude in metres above home; afterwards GUIDED holds;
- SET_ATTITUDE_TARGET is obeyed only in GUIDED / GUIDED_NOGPS; thrust is a climb-rate demand
  (0.5 = hold) unless GUID_OPTIONS bit 3 is set, then it is normalised thrust and the stack applies
  its own angle boost ``1/cos(tilt)``; after GUID_TIMEOUT without a setpoint: level (target quaternion
  reset to identity, as ArduPilot does) and hold altitude, no position hold;
- GCS failsafe: FS_GCS_ENABLE != 0 and no HEARTBEAT from system MAV_GCS_SYSID for FS_GCS_TIMEOUT (once
  one was heard) -> LAND (5, 4), RTL (1, 2, 3, 6) or BRAKE (7); disarm if landed; with FS_OPTIONS bit 4
  (16, ArduCopter's default) nothing happens while the vehicle is in a pilot-controlled mode (STABILIZE,
  LOITER, BRAKE: every mode but GUIDED, GUIDED_NOGPS, LAND and RTL);
- land detector: on the ground for LAND_DETECT_S -> landed; LAND and RTL disarm at once when landed,
  other modes after DISARM_DELAY;
- the hover throttle MOT_THST_HOVER is learnt in flight (MOT_HOVER_LEARN = 2), time constant 10 s.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from .autopilot import PositionControllerState, PositionGains, quat_to_rotmat, thrust_from_velocity, velocity_setpoint
from .physics import G_MPS2
from .stack_base import (
    INT8,
    INT16,
    INT32,
    REAL32,
    AttitudeSetpoint,
    Command,
    PositionSetpoint,
    StackBase,
    Verdict,
    level,
    yaw_of,
)

LAND_DETECT_S = 1.0            # ArduCopter's land detector trigger time
HOVER_LEARN_TAU_S = 10.0       # AP_Motors hover-throttle learning time constant
ANGLE_BOOST_MIN_COS = 0.1
GUID_OPTION_THRUST = 8         # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust, not climb rate


class CopterMode(enum.IntEnum):
    """ArduCopter flight modes; HEARTBEAT custom_mode is the number itself."""

    STABILIZE = 0
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    BRAKE = 17
    GUIDED_NOGPS = 20

    @property
    def custom_mode(self) -> int:
        return int(self.value)


#: modes ArduCopter counts as "autopilot" modes (Mode::is_autopilot); the others are pilot-controlled
AUTOPILOT_MODES = {CopterMode.GUIDED, CopterMode.GUIDED_NOGPS, CopterMode.LAND, CopterMode.RTL}
#: FS_OPTIONS bit 4: continue in pilot-controlled modes on GCS failsafe
FS_CONTINUE_PILOT_CONTROL = 16
ARMABLE = {CopterMode.STABILIZE, CopterMode.GUIDED, CopterMode.LOITER, CopterMode.BRAKE,
           CopterMode.GUIDED_NOGPS}
ANGLE_MODES = {CopterMode.GUIDED, CopterMode.GUIDED_NOGPS}
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


def default_params(sysid: int, hover_param: float) -> dict[str, tuple[float, str]]:
    """ArduCopter parameter names, values and AP_Param types (cm and cm/s where ArduPilot uses them)."""
    return {
        "MAV_SYSID": (float(sysid), INT16),
        "MAV_GCS_SYSID": (255.0, INT16),
        "MOT_THST_HOVER": (round(hover_param, 4), REAL32),
        "MOT_HOVER_LEARN": (2.0, INT8),
        "GUID_TIMEOUT": (3.0, REAL32),
        "GUID_OPTIONS": (0.0, INT32),
        "FS_GCS_ENABLE": (0.0, INT8),
        "FS_GCS_TIMEOUT": (5.0, REAL32),
        "FS_OPTIONS": (16.0, INT32),
        "RTL_ALT": (1500.0, INT16),
        "WPNAV_SPEED": (1000.0, REAL32),
        "WPNAV_SPEED_UP": (250.0, REAL32),
        "WPNAV_SPEED_DN": (150.0, REAL32),
        "LAND_SPEED": (50.0, INT16),
        "LAND_ALT_LOW": (1000.0, INT16),
        "ANGLE_MAX": (3000.0, INT16),
        "DISARM_DELAY": (10.0, INT8),
        "WPNAV_RADIUS": (200.0, REAL32),
        # braking of a LOITER / BRAKE / GUIDED stop entered at speed (sim.braking): horizontal deceleration
        # and jerk, vertical acceleration (cm/s^2, cm/s^3)
        "LOIT_BRK_ACCEL": (250.0, REAL32),
        "LOIT_BRK_JERK": (500.0, REAL32),
        "PILOT_ACCEL_Z": (250.0, INT16),
    }


@dataclass
class ArduCopterStack(StackBase):
    sysid: int
    home_ned_m: np.ndarray
    hover_frac: float                      # MOT_THST_HOVER at boot (the physics may hover elsewhere)
    home_delay_s: float = 20.0             # EKF origin and home
    ready_delay_s: float = 40.0            # EKF uses GPS: position estimate, pre-arm ok
    params: dict = field(default_factory=dict)
    gains: PositionGains = field(default_factory=PositionGains)

    LAND_MODE, RTL_MODE, HOLD_MODE = CopterMode.LAND, CopterMode.RTL, CopterMode.LOITER
    REFUSED = Verdict.FAILED
    DISARM_DENIED_TEXT = "Disarm: not landed"
    TILT_PARAM, TILT_PARAM_PER_DEG, TILT_RANGE_DEG = "ANGLE_MAX", 100.0, (10.0, 80.0)   # ANGLE_MAX in cdeg

    def __post_init__(self):
        self._init_state(CopterMode.STABILIZE)
        self.origin_ned_m = self.home_ned_m.copy()   # replaced by the first fix (home_delay_s)
        self.ground_since_s = 0.0
        self.auto_armed = False           # set by a take-off; a landed vehicle may then lift off by setpoint
        self.guided = "hold"              # GUIDED sub mode: hold, takeoff, pos, vel, angle
        self.rtl_z = 0.0
        self.vz_integ = 0.0
        self.thr_hover = float(self.hover_frac)
        self.gcs_last_s: float | None = None
        self._yaw = 0.0

    def _default_params(self) -> dict[str, tuple[float, str]]:
        return default_params(self.sysid, self.hover_frac)

    def _on_param_set(self, name: str, value: float) -> None:
        if name == "MOT_THST_HOVER":
            self.thr_hover = min(max(value, 0.1), 0.9)

    # -- state -------------------------------------------------------------------------------
    @property
    def prearm_ok(self) -> bool:
        return self.ready

    @property
    def local_position_valid(self) -> bool:
        """LOCAL_POSITION_NED (and GLOBAL_POSITION_INT) only once the EKF uses GPS."""
        return self.ready

    global_position_valid = local_position_valid

    def attitude_target_echo(self):
        return None   # ArduPilot does not stream ATTITUDE_TARGET by default

    def _taking_off(self) -> bool:
        return self.mode == CopterMode.GUIDED and self.guided == "takeoff"

    def _on_home(self, pos_ned_m: np.ndarray) -> None:
        self.origin_ned_m = pos_ned_m   # EKF origin: the first GPS fix of the boot
        self.home_ned_m = self.origin_ned_m.copy()

    def _set_mode(self, mode: CopterMode, pos_ned_m, yaw_rad, t_s: float) -> None:
        self._enter_mode(mode)
        self.hold_target = np.array(pos_ned_m, float)
        self.hold_yaw = yaw_rad
        self.guided = "hold"
        self.att_sp = None
        self.pos_sp = None
        self._start_braking()   # a hold entered at speed brakes to the stop point ahead (sim.braking)
        if mode == CopterMode.GUIDED_NOGPS:
            self.guided = "angle"
            self.last_setpoint_s = t_s
        if mode == CopterMode.RTL:
            self.rtl_phase = "climb"

    # -- commands ----------------------------------------------------------------------------
    def _arm_refusal(self, t_s: float) -> Verdict | None:
        if not self.ready:
            self.events.append("PreArm: Need Position Estimate" if self.home_valid
                               else "PreArm: EKF attitude is bad")
            return Verdict.FAILED
        if self.mode not in ARMABLE:
            self.events.append("Arm: Mode not armable")
            return Verdict.FAILED
        return None

    def _on_arm(self, t_s: float) -> None:
        self.auto_armed = False
        self.landed_since_s = t_s
        self.vz_integ = 0.0
        if self._last_pos is not None and self.home_valid:
            self.home_ned_m = self._last_pos.copy()   # ArduPilot resets home at arming

    _last_pos: np.ndarray | None = None

    def _disarm(self) -> None:
        super()._disarm()
        self.auto_armed = False

    def request_mode(self, mode: CopterMode, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        if mode == self.mode:
            return Verdict.ACCEPTED
        needs_position = mode in (CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL, CopterMode.BRAKE)
        if self.armed and needs_position and not self.ready:   # disarmed: any mode (arming checks later)
            self.events.append(f"Mode change to {mode.name} failed: requires position")
            return Verdict.FAILED
        self.failsafe = False
        self._set_mode(mode, pos_ned_m, yaw_rad, t_s)
        return Verdict.ACCEPTED

    def request_takeoff(self, alt_above_home_m: float, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        if self.mode != CopterMode.GUIDED or not self.armed or not self.landed:
            self.events.append("Takeoff: not in GUIDED, armed and landed")
            return Verdict.FAILED
        if not math.isfinite(alt_above_home_m) or alt_above_home_m <= self.home_ned_m[2] - pos_ned_m[2]:
            self.events.append("Takeoff: altitude must be above the vehicle")
            return Verdict.FAILED
        self.guided = "takeoff"
        self.auto_armed = True
        self.hold_target = np.array([pos_ned_m[0], pos_ned_m[1], self.home_ned_m[2] - alt_above_home_m])
        self.hold_yaw = yaw_rad
        self.pc_state = PositionControllerState.zero()
        return Verdict.ACCEPTED

    def on_attitude_setpoint(self, sp: AttitudeSetpoint) -> bool:
        """Obeyed in GUIDED and GUIDED_NOGPS only; elsewhere ignored (returns False)."""
        if self.mode not in ANGLE_MODES:
            return False
        self.att_sp = sp
        self.pos_sp = None
        self.guided = "angle"
        self.last_setpoint_s = sp.t_s
        return True

    def on_position_setpoint(self, sp: PositionSetpoint) -> bool:
        """Obeyed in GUIDED only (position and/or velocity, local frame already made world NED)."""
        if self.mode != CopterMode.GUIDED:
            return False
        if self.guided == "takeoff":
            return False
        self.pos_sp = sp
        self.att_sp = None
        self.guided = "pos" if np.all(np.isfinite(sp.pos_ned_m)) else "vel"
        self.last_setpoint_s = sp.t_s
        return True

    def on_heartbeat(self, sysid: int, t_s: float) -> None:
        """Heartbeats are matched on the system id only (any component)."""
        if sysid == int(self.param("MAV_GCS_SYSID")):
            self.gcs_last_s = t_s

    # -- the periodic update -----------------------------------------------------------------
    def update(self, t_s: float, dt_s: float, pos_ned_m, vel_ned_mps, quat_wxyz, on_ground: bool) -> Command:
        """Advance the state machine by one control tick and return the inner-loop command."""
        self._last_pos = np.asarray(pos_ned_m, float)
        self._latch_home_and_ready(t_s, pos_ned_m)
        yaw = yaw_of(quat_wxyz)
        _, x, y, _ = quat_wxyz
        cos_tilt = 1.0 - 2.0 * (x * x + y * y)
        self._yaw = yaw
        self._land_detector(t_s, on_ground)
        self._gcs_failsafe(t_s, pos_ned_m, yaw)
        self._auto_disarm(t_s)
        if not self.armed:
            return level(yaw, 0.0)
        if self.landed and not self._wants_liftoff():
            return level(yaw, 0.05)    # spinning at ground idle
        if self.landed:
            self.vz_integ = 0.0
        self._learn_hover(dt_s, vel_ned_mps, cos_tilt)
        if self.mode == CopterMode.STABILIZE:
            return level(yaw, 0.0)     # no pilot: throttle stick at zero
        if self.mode in ANGLE_MODES and self.guided == "angle":
            return self._angle(t_s, dt_s, vel_ned_mps, yaw, cos_tilt)
        return self._position_tick(t_s, pos_ned_m, vel_ned_mps, yaw)

    def _pos_ctrl_key(self) -> tuple:
        return (self.mode, self.rtl_phase, self.guided)

    def _position_command(self, t_s, period_s, pos_ned_m, vel_ned_mps, yaw_rad) -> Command:
        return self._position(t_s, period_s, np.asarray(pos_ned_m), np.asarray(vel_ned_mps))

    def _wants_liftoff(self) -> bool:
        if self.mode == CopterMode.GUIDED and self.guided == "takeoff":
            return True
        if not self.auto_armed or self.mode not in ANGLE_MODES:
            return self.mode == CopterMode.GUIDED and self.guided in ("pos", "vel") and self.auto_armed
        sp = self.att_sp
        if sp is None or sp.thrust is None:
            return False
        if self._thrust_mode():
            return sp.thrust > self.thr_hover
        return sp.thrust > 0.5

    def _thrust_mode(self) -> bool:
        return bool(int(self.param("GUID_OPTIONS")) & GUID_OPTION_THRUST)

    def _land_detector(self, t_s: float, on_ground: bool) -> None:
        if on_ground:
            if not self.landed:
                if self.ground_since_s is None:
                    self.ground_since_s = t_s
                if t_s - self.ground_since_s >= LAND_DETECT_S:
                    self.landed = True
                    self.landed_since_s = t_s
        else:
            self.ground_since_s = None
            if self.landed:
                self.landed = False

    def _auto_disarm(self, t_s: float) -> None:
        if not self.armed or not self.landed:
            return
        if self._landing():
            self.events.append("Landed, disarming")
            self._disarm()
        elif t_s - self.landed_since_s >= self.param("DISARM_DELAY") > 0:
            self.events.append("Auto disarmed")
            self._disarm()

    def _gcs_failsafe(self, t_s: float, pos, yaw) -> None:
        action = int(self.param("FS_GCS_ENABLE"))
        if action == 0 or self.gcs_last_s is None or not self.armed:
            return
        if t_s - self.gcs_last_s <= self.param("FS_GCS_TIMEOUT"):
            self.failsafe = False
            return
        if self.failsafe:
            return
        self.failsafe = True
        if self.landed:
            self.events.append("GCS Failsafe: disarming")
            self._disarm()
            return
        if int(self.param("FS_OPTIONS")) & FS_CONTINUE_PILOT_CONTROL and self.mode not in AUTOPILOT_MODES:
            self.events.append("GCS Failsafe - Continuing Pilot Control")
            return
        target = {4: CopterMode.LAND, 5: CopterMode.LAND, 7: CopterMode.BRAKE}.get(action, CopterMode.RTL)
        self.events.append(f"GCS Failsafe: {target.name}")
        self._set_mode(target, pos, yaw, t_s)

    def _learn_hover(self, dt_s: float, vel, cos_tilt: float) -> None:
        if int(self.param("MOT_HOVER_LEARN")) == 0 or self.landed:
            return
        if abs(vel[2]) > 0.6 or math.hypot(vel[0], vel[1]) > 1.25:
            return
        measured = self.last_thrust * max(cos_tilt, ANGLE_BOOST_MIN_COS)
        if not 0.1 < measured < 0.9:
            return
        self.thr_hover += dt_s / (dt_s + HOVER_LEARN_TAU_S) * (measured - self.thr_hover)
        if int(self.param("MOT_HOVER_LEARN")) == 2:
            self.params["MOT_THST_HOVER"] = (round(self.thr_hover, 4), REAL32)

    # -- controllers -------------------------------------------------------------------------
    def _climb_thrust(self, vz_sp_down: float, vz_down: float, cos_tilt: float, dt_s: float) -> float:
        """Vertical velocity controller with the learnt hover throttle and ArduPilot's angle boost."""
        err = vz_sp_down - vz_down
        self.vz_integ = float(np.clip(self.vz_integ + self.gains.ki_z * err * dt_s, -3.0, 3.0))
        acc_down = self.gains.kv_z * err + self.vz_integ
        throttle = self.thr_hover * (G_MPS2 - acc_down) / G_MPS2
        return _boost(throttle, cos_tilt)

    def _angle(self, t_s, dt_s, vel, yaw, cos_tilt) -> Command:
        sp = self.att_sp
        timed_out = sp is None or t_s - self.last_setpoint_s > self.param("GUID_TIMEOUT")
        if timed_out:
            # ArduPilot resets the target quaternion (level, yaw north) and demands zero climb rate
            thrust = self._climb_thrust(0.0, vel[2], cos_tilt, dt_s)
            self.last_thrust = thrust
            return Command(np.eye(3), _ZERO3, False, thrust)
        if sp.thrust is not None:
            if self._thrust_mode():
                thrust = _boost(sp.thrust, cos_tilt)
                self.vz_integ = 0.0
            else:
                d = sp.thrust - 0.5
                climb_mps = d * 2.0 * (self.param("WPNAV_SPEED_UP") if d > 0 else self.param("WPNAV_SPEED_DN")) / 100
                thrust = self._climb_thrust(-climb_mps, vel[2], cos_tilt, dt_s)
        else:
            thrust = self.last_thrust
        self.last_thrust = thrust
        if sp.quat_wxyz is None:
            return Command(np.eye(3), sp.rates_radps, True, thrust)
        return Command(quat_to_rotmat(sp.quat_wxyz), sp.rates_radps if sp.rates_used else _ZERO3, False, thrust)

    def _vel_sp(self, pos, target, vel_ff=_ZERO3):
        return velocity_setpoint(pos, target, vel_ff, self.param("WPNAV_SPEED") / 100,
                                 self.param("WPNAV_SPEED_UP") / 100, self.param("WPNAV_SPEED_DN") / 100,
                                 self._gains())

    def _hold(self, t_s, pos, vel):
        """A position hold's velocity setpoint and acceleration feed-forward (braking first, sim.braking)."""
        a_z = self.param("PILOT_ACCEL_Z") / 100
        return self._braking_setpoint(t_s, pos, vel, self.param("LOIT_BRK_ACCEL") / 100, a_z, a_z,
                                      self.param("LOIT_BRK_JERK") / 100, self._vel_sp)

    def _position(self, t_s, dt_s, pos, vel) -> Command:
        yaw_sp = self.hold_yaw
        acc_ff = None
        mode = self.mode
        if mode == CopterMode.GUIDED and self.guided == "takeoff":
            vel_sp = self._vel_sp(pos, self.hold_target)
            if abs(pos[2] - self.hold_target[2]) < 0.1:
                self.events.append("Takeoff complete")
                self.guided = "hold"
                self._start_braking(at_target=True)   # the climb ends at rest at the take-off altitude
        elif mode == CopterMode.GUIDED and self.guided in ("pos", "vel") and self.pos_sp is not None:
            sp = self.pos_sp
            if math.isfinite(sp.yaw_rad):
                yaw_sp = sp.yaw_rad
            if self.guided == "pos":
                vff = np.where(np.isfinite(sp.vel_ned_mps), sp.vel_ned_mps, 0.0)
                vel_sp = self._vel_sp(pos, sp.pos_ned_m) + vff
                self.hold_target = np.array(sp.pos_ned_m, float)
            elif t_s - self.last_setpoint_s > self.param("GUID_TIMEOUT"):
                self.events.append("Guided: velocity setpoint timed out, stopping")
                self.guided = "hold"
                self.hold_target = pos.copy()
                self._start_braking()
                vel_sp, acc_ff = self._hold(t_s, pos, vel)
            else:
                vel_sp = np.array(sp.vel_ned_mps, float)
        elif mode == CopterMode.LAND or (mode == CopterMode.RTL and self.rtl_phase == "land"):
            if mode == CopterMode.RTL:
                self.hold_target[:2] = self.home_ned_m[:2]
            target = np.array([self.hold_target[0], self.hold_target[1], pos[2]])
            vel_sp = self._vel_sp(pos, target)
            height = self.home_ned_m[2] - pos[2]
            slow = height < self.param("LAND_ALT_LOW") / 100
            vel_sp[2] = (self.param("LAND_SPEED") if slow else self.param("WPNAV_SPEED_DN")) / 100
        elif mode == CopterMode.RTL:
            ret_z = min(self.home_ned_m[2] - self.param("RTL_ALT") / 100, pos[2])
            home_xy = self.home_ned_m[:2]
            if self.rtl_phase == "climb":
                target = np.array([self.hold_target[0], self.hold_target[1], ret_z])
                if pos[2] <= ret_z + 0.2:
                    self.rtl_phase, self.rtl_z = "return", ret_z
            else:
                target = np.array([home_xy[0], home_xy[1], self.rtl_z])
                if np.hypot(*(pos[:2] - home_xy)) < self.param("WPNAV_RADIUS") / 100:
                    self.rtl_phase = "land"
            vel_sp = self._vel_sp(pos, target)
        else:   # GUIDED hold, LOITER, BRAKE: brake to the stop point ahead of where it was entered, hold it
            vel_sp, acc_ff = self._hold(t_s, pos, vel)
        R_des, thr = thrust_from_velocity(vel, vel_sp, yaw_sp, self.thr_hover, dt_s, self.pc_state, self._gains(),
                                          acc_ff_ned_mps2=acc_ff)
        self.last_thrust = thr
        return Command(R_des, _ZERO3, False, thr)


def _boost(throttle: float, cos_tilt: float) -> float:
    """ArduPilot's angle boost: ``throttle / cos(tilt)``, faded out when (nearly) inverted."""
    inverted_factor = min(max(10.0 * cos_tilt, 0.0), 1.0)
    return float(np.clip(throttle * inverted_factor / min(max(cos_tilt, ANGLE_BOOST_MIN_COS), 1.0), 0.0, 1.0))

