"""Emulated PX4 flight stack for one vehicle (pure code): modes, arming, offboard, failsafe, landing.

Inputs are the vehicle's reported (estimated) state and the setpoints/commands the MAVLink layer decoded;
the output of :meth:`FlightStack.update` is an attitude (or body-rate) command and a normalised thrust
for the inner loop. Time ``t_s`` is always sim time, an argument. Behaviour follows PX4 as described in
docs/SIMULATOR.md (the ArduCopter counterpart is :mod:`sim.arducopter`; the mode/arming skeleton both
share is :class:`sim.stack_base.StackBase`):

- boot disarmed in AUTO.LOITER; home and the prearm bit become valid ``home_delay_s`` after boot;
- OFFBOARD is accepted only while setpoints arrived within COM_OF_LOSS_T; when the stream stops for
  longer than COM_OF_LOSS_T the COM_OBL_RC_ACT failsafe engages (no RC: 0-3 end in RTL, 4 LAND, 5 HOLD,
  6 and 7 disarm);
- landed detection from ground contact; auto-disarm COM_DISARM_LAND after landing and
  COM_DISARM_PRFLT after arming without taking off.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from .autopilot import PositionGains, quat_to_rotmat, thrust_from_velocity, velocity_setpoint
from .stack_base import (  # noqa: F401  (the shared types, also importable from here)
    INT8,
    INT16,
    INT32,
    INT_KINDS,
    POS_CTRL_PERIOD_S,
    REAL32,
    AttitudeSetpoint,
    Command,
    LandedState,
    PositionSetpoint,
    StackBase,
    Verdict,
    level,
    yaw_of,
)


class Mode(enum.Enum):
    """PX4 modes as (main_mode, sub_mode); custom_mode = (sub << 24) | (main << 16)."""

    POSCTL = (3, 0)
    LOITER = (4, 3)
    TAKEOFF = (4, 2)
    LAND = (4, 6)
    RTL = (4, 5)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (sub << 24) | (main << 16)

    @staticmethod
    def from_px4(main: int, sub: int) -> "Mode | None":
        for m in Mode:
            if m.value == (main, sub):
                return m
        if main == 4 and sub == 0:
            return None
        return None


def default_params(sysid: int, hover_frac: float) -> dict[str, tuple[float, str]]:
    """The parameter set (name -> (value, type)). Every one of them changes behaviour."""
    return {
        "MAV_SYS_ID": (float(sysid), INT32),
        "MIS_TAKEOFF_ALT": (2.5, REAL32),
        "MPC_TKO_SPEED": (1.5, REAL32),
        "MPC_LAND_SPEED": (0.7, REAL32),
        "MPC_XY_VEL_MAX": (5.0, REAL32),
        "MPC_Z_VEL_MAX_UP": (3.0, REAL32),
        "MPC_Z_VEL_MAX_DN": (1.5, REAL32),
        "MPC_THR_HOVER": (round(hover_frac, 4), REAL32),
        "MPC_TILTMAX_AIR": (35.0, REAL32),
        "COM_OF_LOSS_T": (1.0, REAL32),
        "COM_OBL_RC_ACT": (0.0, INT32),
        "COM_DISARM_LAND": (2.0, REAL32),
        "COM_DISARM_PRFLT": (10.0, REAL32),
        "RTL_RETURN_ALT": (5.0, REAL32),
        "NAV_ACC_RAD": (0.3, REAL32),
        # braking decelerations of a Hold / Position entry at speed (sim.braking): horizontal, and the
        # upward / downward acceleration that brakes a descent / a climb
        "MPC_ACC_HOR": (3.0, REAL32),
        "MPC_ACC_UP_MAX": (4.0, REAL32),
        "MPC_ACC_DOWN_MAX": (3.0, REAL32),
        "MPC_JERK_AUTO": (4.0, REAL32),       # how fast that deceleration is reached and released
    }


@dataclass
class FlightStack(StackBase):
    sysid: int
    home_ned_m: np.ndarray
    hover_frac: float
    home_delay_s: float = 2.0
    params: dict = field(default_factory=dict)
    gains: PositionGains = field(default_factory=PositionGains)
    ready_delay_s: float | None = None          # prearm ok from here (None: with home)
    origin_offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # EKF origin minus start

    LAND_MODE, RTL_MODE, HOLD_MODE = Mode.LAND, Mode.RTL, Mode.LOITER
    REFUSED = Verdict.TEMPORARILY_REJECTED
    DISARM_DENIED_TEXT = "Disarming denied: not landed"
    LAND_NEEDS_ARMED = True
    TILT_PARAM, TILT_RANGE_DEG = "MPC_TILTMAX_AIR", (5.0, 70.0)

    def __post_init__(self):
        self._init_state(Mode.LOITER)
        # local frame (LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED) origin, world NED, fixed per boot
        self.origin_ned_m = self.home_ned_m + np.asarray(self.origin_offset_ned_m, float)
        self.armed_at_s = None
        self.has_flown_since_arm = False
        self.takeoff_target: np.ndarray | None = None

    def _default_params(self) -> dict[str, tuple[float, str]]:
        return default_params(self.sysid, self.hover_frac)

    # -- state -------------------------------------------------------------------------------
    @property
    def prearm_ok(self) -> bool:
        return self.home_valid and self.ready

    @property
    def local_position_valid(self) -> bool:
        """PX4 streams LOCAL_POSITION_NED from boot."""
        return True

    global_position_valid = local_position_valid

    def attitude_target_echo(self) -> AttitudeSetpoint | None:
        """The setpoint PX4 echoes in ATTITUDE_TARGET (only while OFFBOARD flies attitude)."""
        return self.att_sp if self.mode == Mode.OFFBOARD else None

    def on_heartbeat(self, sysid: int, t_s: float) -> None:
        """PX4 has no GCS-heartbeat failsafe here (offboard loss is judged by the setpoint stream)."""

    def _taking_off(self) -> bool:
        return self.mode == Mode.TAKEOFF

    def _set_mode(self, mode: Mode, pos_ned_m, yaw_rad, t_s: float) -> None:
        self._enter_mode(mode)
        if mode in (Mode.LOITER, Mode.POSCTL):
            self.hold_target = np.array(pos_ned_m, float)
            self.hold_yaw = yaw_rad
            self._start_braking()   # it brakes to the stop point ahead (sim.braking)
        elif mode == Mode.RTL:
            self.rtl_phase = "climb"
        elif mode == Mode.LAND:
            self.hold_target = np.array(pos_ned_m, float)
            self.hold_yaw = yaw_rad

    # -- commands ----------------------------------------------------------------------------
    def _arm_refusal(self, t_s: float) -> Verdict | None:
        if not self.prearm_ok:
            self.events.append("Arming denied: prearm checks (home not set)")
            return Verdict.TEMPORARILY_REJECTED
        if not self.landed:
            return Verdict.TEMPORARILY_REJECTED
        if self.mode in (Mode.LAND, Mode.RTL):
            self.events.append(f"Arming denied: not in {self.mode.name}")
            return Verdict.TEMPORARILY_REJECTED
        if self.mode == Mode.OFFBOARD and not self.offboard_stream_ok(t_s):
            return Verdict.TEMPORARILY_REJECTED
        return None

    def _on_arm(self, t_s: float) -> None:
        self.armed_at_s = t_s
        self.has_flown_since_arm = False

    def _disarm(self) -> None:
        super()._disarm()
        self.armed_at_s = None

    def offboard_stream_ok(self, t_s: float) -> bool:
        return t_s - self.last_setpoint_s <= self.param("COM_OF_LOSS_T")

    def request_mode(self, mode: Mode, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        if mode == self.mode:
            return Verdict.ACCEPTED
        if mode == Mode.OFFBOARD and not self.offboard_stream_ok(t_s):
            self.events.append("Offboard denied: no setpoint stream")
            return Verdict.TEMPORARILY_REJECTED
        if mode in (Mode.TAKEOFF,) and not self.armed:
            return Verdict.TEMPORARILY_REJECTED
        if mode == Mode.TAKEOFF:
            return self.request_takeoff(math.nan, pos_ned_m, yaw_rad, t_s)
        self.failsafe = False
        self._set_mode(mode, pos_ned_m, yaw_rad, t_s)
        return Verdict.ACCEPTED

    def request_takeoff(self, alt_above_home_m: float, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        if not self.armed:
            self.events.append("Takeoff denied: disarmed")
            return Verdict.TEMPORARILY_REJECTED
        min_alt = self.param("MIS_TAKEOFF_ALT")
        if not math.isfinite(alt_above_home_m):
            alt_above_home_m = min_alt
        elif alt_above_home_m < min_alt:
            # as PX4: a takeoff altitude (AMSL) below home + MIS_TAKEOFF_ALT is raised to it
            self.events.append(f"Using minimum takeoff altitude: {min_alt:.1f} m")
            alt_above_home_m = min_alt
        self._set_mode(Mode.TAKEOFF, pos_ned_m, yaw_rad, t_s)
        self.takeoff_target = np.array([pos_ned_m[0], pos_ned_m[1], self.home_ned_m[2] - alt_above_home_m])
        self.hold_yaw = yaw_rad
        return Verdict.ACCEPTED

    def on_attitude_setpoint(self, sp: AttitudeSetpoint) -> bool:
        """Store a setpoint (PX4 takes it in any mode as proof of life); True: accepted."""
        self.att_sp = sp
        self.pos_sp = None
        self.last_setpoint_s = sp.t_s
        return True

    def on_position_setpoint(self, sp: PositionSetpoint) -> bool:
        self.pos_sp = sp
        self.last_setpoint_s = sp.t_s
        return True

    # -- the periodic update -----------------------------------------------------------------
    def update(self, t_s: float, dt_s: float, pos_ned_m, vel_ned_mps, quat_wxyz, on_ground: bool) -> Command:
        """Advance the state machine by one control tick and return the inner-loop command."""
        self._latch_home_and_ready(t_s, pos_ned_m)   # home: the estimated position at that time
        yaw = yaw_of(quat_wxyz)
        self._landed_detector(t_s, on_ground)
        self._auto_disarm(t_s)
        # offboard loss failsafe
        if self.armed and self.mode == Mode.OFFBOARD and not self.offboard_stream_ok(t_s):
            act = int(self.param("COM_OBL_RC_ACT"))
            self.failsafe = True
            if act in (6, 7):
                self.events.append("Failsafe: offboard lost, disarming")
                self._disarm()
            else:
                target = {4: Mode.LAND, 5: Mode.LOITER}.get(act, Mode.RTL)
                self.events.append(f"Failsafe: offboard lost, switching to {target.name}")
                self._set_mode(target, pos_ned_m, yaw, t_s)
        if not self.armed:
            return self._idle(yaw)
        if self.landed and self.mode in (Mode.LOITER, Mode.POSCTL, Mode.LAND, Mode.RTL):
            # on the ground, spinning at idle: PX4 does not take off from hold
            return self._idle(yaw, thrust=0.05)
        if self.mode == Mode.OFFBOARD and self.pos_sp is None:
            return self._offboard(t_s, dt_s, pos_ned_m, vel_ned_mps, yaw)
        # the position controller runs at POS_CTRL_PERIOD_S (50 Hz, like PX4's), the attitude loop every tick
        return self._position_tick(t_s, pos_ned_m, vel_ned_mps, yaw)

    def _pos_ctrl_key(self) -> tuple:
        return (self.mode, self.rtl_phase)

    def _position_command(self, t_s, period_s, pos_ned_m, vel_ned_mps, yaw_rad) -> Command:
        if self.mode == Mode.OFFBOARD:
            return self._offboard(t_s, period_s, pos_ned_m, vel_ned_mps, yaw_rad)
        return self._auto(t_s, period_s, pos_ned_m, vel_ned_mps, yaw_rad)

    def _landed_detector(self, t_s: float, on_ground: bool) -> None:
        if on_ground:
            if not self.landed:
                self.landed = True
                self.landed_since_s = t_s
        elif self.landed:
            self.landed = False
            self.has_flown_since_arm = True

    def _auto_disarm(self, t_s: float) -> None:
        if not self.armed or not self.landed:
            return
        if self.has_flown_since_arm:
            if t_s - self.landed_since_s >= self.param("COM_DISARM_LAND") > 0:
                self.events.append("Landing detected, disarming")
                self._disarm()
        elif self.armed_at_s is not None and t_s - self.armed_at_s >= self.param("COM_DISARM_PRFLT") > 0:
            self.events.append("Disarmed: no takeoff after arming")
            self._disarm()

    def _idle(self, yaw: float, thrust: float = 0.0) -> Command:
        return level(yaw, thrust)

    def _offboard(self, t_s, dt_s, pos, vel, yaw) -> Command:
        if self.pos_sp is not None:
            sp = self.pos_sp
            target = np.where(np.isfinite(sp.pos_ned_m), sp.pos_ned_m, pos)
            vff = np.where(np.isfinite(sp.vel_ned_mps), sp.vel_ned_mps, 0.0)
            if not np.all(np.isfinite(sp.pos_ned_m)):
                vel_sp = vff
            else:
                vel_sp = self._vel_sp(pos, target, vff)
            yaw_sp = sp.yaw_rad if math.isfinite(sp.yaw_rad) else yaw
            R_des, thr = thrust_from_velocity(vel, vel_sp, yaw_sp, self.param("MPC_THR_HOVER"), dt_s,
                                              self.pc_state, self._gains())
            return Command(R_des, np.zeros(3), False, thr)
        sp = self.att_sp
        if sp.thrust is not None:
            self.last_thrust = sp.thrust
        if sp.quat_wxyz is None:
            return Command(np.eye(3), sp.rates_radps, True, self.last_thrust)
        return Command(quat_to_rotmat(sp.quat_wxyz), sp.rates_radps if sp.rates_used else np.zeros(3),
                       False, self.last_thrust)

    def _vel_sp(self, pos, target, vff, vz_dn=None):
        return velocity_setpoint(pos, target, vff, self.param("MPC_XY_VEL_MAX"), self.param("MPC_Z_VEL_MAX_UP"),
                                 self.param("MPC_Z_VEL_MAX_DN") if vz_dn is None else vz_dn, self._gains())

    def _auto(self, t_s, dt_s, pos, vel, yaw) -> Command:
        hover = self.param("MPC_THR_HOVER")
        yaw_sp = self.hold_yaw
        acc_ff = None
        if self.mode == Mode.TAKEOFF:
            target = self.takeoff_target
            vel_sp = self._vel_sp(pos, target, np.zeros(3))
            vel_sp[2] = max(vel_sp[2], -self.param("MPC_TKO_SPEED"))
            if abs(pos[2] - target[2]) < 0.15:
                self.events.append("Takeoff complete, holding")
                self._set_mode(Mode.LOITER, target, yaw_sp, t_s)
                self._start_braking(at_target=True)   # the climb ends at rest at the take-off altitude
        elif self.mode in (Mode.LOITER, Mode.POSCTL):
            vel_sp, acc_ff = self._braking_setpoint(t_s, pos, vel, self.param("MPC_ACC_HOR"),
                                                    self.param("MPC_ACC_UP_MAX"), self.param("MPC_ACC_DOWN_MAX"),
                                                    self.param("MPC_JERK_AUTO"), self._vel_sp)
        elif self.mode == Mode.LAND:
            vel_sp = self._vel_sp(pos, self.hold_target, np.zeros(3))
            vel_sp[2] = self.param("MPC_LAND_SPEED")
        else:  # RTL: climb to the return altitude, fly home, land
            ret_z = min(self.home_ned_m[2] - self.param("RTL_RETURN_ALT"), pos[2])
            home_xy = self.home_ned_m[:2]
            if self.rtl_phase == "climb":
                target = np.array([pos[0], pos[1], ret_z])
                if pos[2] <= ret_z + 0.2:
                    self.rtl_phase = "return"
                    self.rtl_z = ret_z
            elif self.rtl_phase == "return":
                target = np.array([home_xy[0], home_xy[1], self.rtl_z])
                if np.hypot(*(pos[:2] - home_xy)) < self.param("NAV_ACC_RAD"):
                    self.rtl_phase = "land"
            if self.rtl_phase == "land":
                target = np.array([home_xy[0], home_xy[1], pos[2]])
                vel_sp = self._vel_sp(pos, target, np.zeros(3))
                vel_sp[2] = self.param("MPC_LAND_SPEED")
            else:
                vel_sp = self._vel_sp(pos, target, np.zeros(3))
        R_des, thr = thrust_from_velocity(vel, vel_sp, yaw_sp, hover, dt_s, self.pc_state, self._gains(),
                                          acc_ff_ned_mps2=acc_ff)
        return Command(R_des, np.zeros(3), False, thr)
