"""What the emulated flight stacks share: the command/setpoint types and the mode and arming skeleton.

:class:`sim.flightstack.FlightStack` (PX4) and :class:`sim.arducopter.ArduCopterStack` (ArduCopter) derive
from :class:`StackBase`. The base holds what both autopilots do the same way: parameters by name with
their AP_Param/PX4 type, the arming/disarming sequence (each subclass says when it refuses to arm, with
which verdict, and what else arming sets), the LAND/RTL/HOLD requests of the MAVLink layer, the
MAV_LANDED_STATE report, the bookkeeping of a mode change and the position controller that runs at
:data:`POS_CTRL_PERIOD_S` while the attitude loop runs every tick. Everything that differs between the
two autopilots (which modes exist, when a mode is refused, the failsafes, the controllers) stays in the
subclasses. Pure code: time ``t_s`` is sim time, an argument.

A subclass sets the class attributes ``LAND_MODE``, ``RTL_MODE``, ``HOLD_MODE``, ``REFUSED``,
``DISARM_DENIED_TEXT``, ``LAND_NEEDS_ARMED``, ``TILT_PARAM``, ``TILT_PARAM_PER_DEG``,
``TILT_RANGE_DEG`` and implements ``_default_params``, ``_arm_refusal``, ``_taking_off``,
``_pos_ctrl_key`` and ``_position_command``.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from .autopilot import PositionControllerState, PositionGains
from .braking import BrakingPath

#: The position controller's period (50 Hz, as PX4's and ArduCopter's), s; the attitude loop runs every tick.
POS_CTRL_PERIOD_S = 0.02
#: A hold's braking feed-forward is the braking reference's acceleration this far ahead (about the lag of
#: the attitude loop), s.
BRAKE_PREVIEW_S = 0.25
#: A braking hold is at rest along a braking direction once the reference is at rest and the vehicle's
#: speed along it is at most this, m/s; from then on it holds that point.
BRAKE_REST_MPS = 0.05
REAL32, INT32 = "REAL32", "INT32"
INT8, INT16 = "INT8", "INT16"
INT_KINDS = (INT8, INT16, INT32)
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Verdict(enum.Enum):
    """Outcome of a command, mapped to MAV_RESULT by the MAVLink layer."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


@dataclass
class AttitudeSetpoint:
    """Decoded SET_ATTITUDE_TARGET: NED->body quaternion, body rates, which fields count."""

    t_s: float
    quat_wxyz: np.ndarray | None      # None: attitude ignored (type_mask bit 7)
    rates_radps: np.ndarray           # zero where ignored
    rates_used: bool
    thrust: float | None              # None: thrust ignored (bit 6): keep the previous one


@dataclass
class PositionSetpoint:
    """Decoded SET_POSITION_TARGET_LOCAL_NED: NaN fields are unused."""

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    yaw_rad: float


@dataclass
class Command:
    """What the inner loop gets for one tick."""

    R_des: np.ndarray
    rates_des: np.ndarray
    use_rates: bool
    thrust: float


def yaw_of(quat_wxyz) -> float:
    """Yaw (rad) of a NED->body quaternion ``(w, x, y, z)``."""
    w, x, y, z = quat_wxyz
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def level(yaw_rad: float, thrust: float) -> Command:
    """A level attitude at ``yaw_rad`` with normalised ``thrust`` (idle on the ground, disarmed, no pilot)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Command(R, _ZERO3, False, thrust)


class StackBase:
    """The mode/arming skeleton both emulated flight stacks share (see the module docstring).

    The subclasses are dataclasses with the fields ``sysid``, ``home_ned_m``, ``hover_frac``,
    ``home_delay_s``, ``ready_delay_s``, ``params`` and ``gains``; their ``__post_init__`` calls
    :meth:`_init_state` first.
    """

    #: the modes the MAVLink layer's land / RTL / hold (loiter) commands select
    LAND_MODE: ClassVar[enum.Enum]
    RTL_MODE: ClassVar[enum.Enum]
    HOLD_MODE: ClassVar[enum.Enum]
    #: the verdict of a refused arming or disarming request
    REFUSED: ClassVar[Verdict]
    #: the STATUSTEXT of a refused disarm (in the air, not forced)
    DISARM_DENIED_TEXT: ClassVar[str]
    #: whether LAND and RTL are refused (TEMPORARILY_REJECTED) while disarmed
    LAND_NEEDS_ARMED: ClassVar[bool] = False
    #: the parameter limiting the tilt, its units per degree and the range it is clipped to, deg
    TILT_PARAM: ClassVar[str]
    TILT_PARAM_PER_DEG: ClassVar[float] = 1.0
    TILT_RANGE_DEG: ClassVar[tuple[float, float]]

    sysid: int
    home_ned_m: np.ndarray
    hover_frac: float
    home_delay_s: float
    ready_delay_s: float | None
    params: dict
    gains: PositionGains

    def _init_state(self, mode: enum.Enum) -> None:
        """The state both stacks boot with (disarmed, landed, in ``mode``, no setpoint yet)."""
        if not self.params:
            self.params = self._default_params()
        self.home_ned_m = np.array(self.home_ned_m, float)
        self.mode = mode
        self.armed = False
        self.landed = True
        self.landed_since_s = 0.0
        self.home_valid = False
        self.ready = False
        self.att_sp: AttitudeSetpoint | None = None
        self.pos_sp: PositionSetpoint | None = None
        self.last_setpoint_s = -math.inf
        self.last_thrust = 0.0
        self.hold_target: np.ndarray | None = None
        self.hold_yaw = 0.0
        self.brake: BrakingPath | None = None   # the braking reference of a hold entered at speed
        self._brake_pending = False
        self._brake_at_target = False
        self._brake_shift = np.zeros(3)
        self._brake_settled = [False, False]
        self.rtl_phase = "climb"
        self.pc_state = PositionControllerState.zero()
        self.failsafe = False
        self.events: list[str] = []   # STATUSTEXT-worthy events for the MAVLink layer to send
        self.mode_changes = 0
        self._pos_cmd: Command | None = None
        self._pos_next_s = 0.0
        self._pos_key = None

    # -- what a subclass provides ------------------------------------------------------------
    def _default_params(self) -> dict[str, tuple[float, str]]:
        raise NotImplementedError

    def _arm_refusal(self, t_s: float) -> Verdict | None:
        """Why an unforced arming request is refused now (the verdict, after adding its event), or None."""
        raise NotImplementedError

    def _on_arm(self, t_s: float) -> None:
        """What arming sets besides ``armed``, ``failsafe`` and the position controller's state."""

    def _taking_off(self) -> bool:
        raise NotImplementedError

    def _pos_ctrl_key(self) -> tuple:
        """What, when it changes, re-runs the position controller at once (mode, phase, ...)."""
        raise NotImplementedError

    def _position_command(self, t_s: float, period_s: float, pos_ned_m, vel_ned_mps, yaw_rad: float) -> Command:
        raise NotImplementedError

    def _on_param_set(self, name: str, value: float) -> None:
        """Called after a parameter changed."""

    # -- parameters --------------------------------------------------------------------------
    def param(self, name: str) -> float:
        return self.params[name][0]

    def set_param(self, name: str, value: float) -> bool:
        """Set an existing parameter (integer kinds rounded); False for an unknown name or a non-finite value."""
        if name not in self.params or not math.isfinite(value):
            return False
        kind = self.params[name][1]
        if kind in INT_KINDS:
            value = float(round(value))
        self.params[name] = (float(value), kind)
        self._on_param_set(name, float(value))
        return True

    # -- state -------------------------------------------------------------------------------
    def _landing(self) -> bool:
        """In LAND, or in the landing phase of RTL."""
        return self.mode == self.LAND_MODE or (self.mode == self.RTL_MODE and self.rtl_phase == "land")

    def landed_state(self) -> LandedState:
        if self.landed:
            return LandedState.ON_GROUND
        if self._taking_off():
            return LandedState.TAKEOFF
        if self._landing():
            return LandedState.LANDING
        return LandedState.IN_AIR

    def _enter_mode(self, mode: enum.Enum) -> None:
        """The bookkeeping of every mode change: count it, switch, restart the position controller with
        its integrator kept."""
        if mode != self.mode:
            self.mode_changes += 1
        self.mode = mode
        self.pc_state = PositionControllerState(self.pc_state.integ_ned_mps2.copy())

    def _latch_home_and_ready(self, t_s: float, pos_ned_m) -> None:
        """Home (the estimated position then) ``home_delay_s`` after boot, pre-arm ready at
        ``ready_delay_s`` (``None``: with home)."""
        if not self.home_valid and t_s >= self.home_delay_s:
            self.home_valid = True
            self._on_home(np.array(pos_ned_m, float))
        if not self.ready and t_s >= (self.home_delay_s if self.ready_delay_s is None else self.ready_delay_s):
            self.ready = True

    def _on_home(self, pos_ned_m: np.ndarray) -> None:
        self.home_ned_m = pos_ned_m

    # -- commands ----------------------------------------------------------------------------
    def request_mode(self, mode, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        raise NotImplementedError

    def request_arm(self, arm: bool, force: bool, t_s: float) -> Verdict:
        if arm:
            if self.armed:
                return Verdict.ACCEPTED
            if not force:
                refused = self._arm_refusal(t_s)
                if refused is not None:
                    return refused
            self.armed = True
            self.failsafe = False
            self.pc_state = PositionControllerState.zero()
            self._on_arm(t_s)
            return Verdict.ACCEPTED
        if not self.armed:
            return Verdict.ACCEPTED
        if not self.landed and not force:
            self.events.append(self.DISARM_DENIED_TEXT)
            return self.REFUSED
        self._disarm()
        return Verdict.ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.last_thrust = 0.0

    def _mode_needing_armed(self, mode, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        if self.LAND_NEEDS_ARMED and not self.armed:
            return Verdict.TEMPORARILY_REJECTED
        return self.request_mode(mode, pos_ned_m, yaw_rad, t_s)

    def request_land(self, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        return self._mode_needing_armed(self.LAND_MODE, pos_ned_m, yaw_rad, t_s)

    def request_rtl(self, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        return self._mode_needing_armed(self.RTL_MODE, pos_ned_m, yaw_rad, t_s)

    def request_hold(self, pos_ned_m, yaw_rad, t_s: float) -> Verdict:
        return self.request_mode(self.HOLD_MODE, pos_ned_m, yaw_rad, t_s)

    # -- controllers -------------------------------------------------------------------------
    def _gains(self) -> PositionGains:
        lo, hi = self.TILT_RANGE_DEG
        tilt = math.radians(min(max(self.param(self.TILT_PARAM) / self.TILT_PARAM_PER_DEG, lo), hi))
        if tilt != self.gains.tilt_max_rad:
            self.gains = replace(self.gains, tilt_max_rad=tilt)
        return self.gains

    def _start_braking(self, at_target: bool = False) -> None:
        """A hold mode was entered at ``hold_target``: its first position tick starts the braking reference
        from there with the velocity then (:meth:`_braking_setpoint`). ``at_target``: hold ``hold_target``
        itself, no braking (the end of a take-off, a trajectory that already ends at rest there)."""
        self.brake = None
        self._brake_pending = True
        self._brake_at_target = at_target

    def _braking_setpoint(self, t_s: float, pos_ned_m, vel_ned_mps, acc_xy_mps2: float, acc_up_mps2: float,
                          acc_down_mps2: float, jerk_mps3: float, vel_sp_fn):
        """The velocity setpoint and acceleration feed-forward of a hold: along the braking reference
        (:mod:`sim.braking`) to the stop point ahead, then holding it.

        On the first tick after :meth:`_start_braking` the reference starts at ``hold_target`` with
        ``vel_ned_mps``, and ``hold_target`` becomes its stop point. The acceleration feed-forward is the
        reference's :data:`BRAKE_PREVIEW_S` ahead (the attitude loop's lag). Until the vehicle has come to
        rest along a braking direction (horizontal and vertical apart) it is never commanded back along
        it, and once the reference is at rest a vehicle past the stop point stops where it is (the stop
        point moves up to it): a vehicle that brakes later than the reference (its tracking lag, or a hold
        entered while accelerating) does not fly back. At rest (its speed along the direction at most
        :data:`BRAKE_REST_MPS`) the hold is a plain position hold of that point.
        ``vel_sp_fn(pos, target, vel_ff)``: the stack's position-to-velocity law.
        """
        pos = np.asarray(pos_ned_m, float)
        if self._brake_pending or self.brake is None:
            start = self.hold_target if self.hold_target is not None else pos
            v0 = np.zeros(3) if self._brake_at_target else vel_ned_mps
            self.brake = BrakingPath.start(start, v0, t_s, acc_xy_mps2, acc_up_mps2, acc_down_mps2, jerk_mps3)
            self._brake_shift = np.zeros(3)
            self._brake_settled = [False, False]
            self._brake_pending = False
        ref_p, ref_v, _ = self.brake.sample(t_s)
        ref_a = self.brake.sample(t_s + BRAKE_PREVIEW_S)[2]
        vel = np.asarray(vel_ned_mps, float)
        ref_at_rest = t_s >= self.brake.t_stop_s
        dirs = self.brake.directions()
        for k, e in enumerate(dirs):
            if self._brake_settled[k] or not ref_at_rest:
                continue
            ahead = float((pos - ref_p - self._brake_shift) @ e)
            if ahead > 0.0:                       # past the stop point: it stops where it is
                self._brake_shift = self._brake_shift + ahead * e
            if float(vel @ e) <= BRAKE_REST_MPS:
                self._brake_settled[k] = True     # at rest along e: from now on a plain hold there
        self.hold_target = self.brake.stop_ned_m + self._brake_shift
        vel_sp = np.array(vel_sp_fn(pos, ref_p + self._brake_shift, ref_v), float)
        for k, e in enumerate(dirs):
            if self._brake_settled[k]:
                continue
            back = float(vel_sp @ e)
            if back < 0.0:
                vel_sp = vel_sp - back * e        # until at rest, never commanded back along e
                ff = float(ref_a @ e)
                if ff < 0.0:
                    ref_a = ref_a - ff * e        # nor braked harder than its speed asks for
        return vel_sp, ref_a

    def _position_tick(self, t_s: float, pos_ned_m, vel_ned_mps, yaw_rad: float) -> Command:
        """The position controller's command: recomputed every :data:`POS_CTRL_PERIOD_S` or at once when
        :meth:`_pos_ctrl_key` changed, else the last one."""
        if self._pos_cmd is None or t_s >= self._pos_next_s - 1e-9 or self._pos_ctrl_key() != self._pos_key:
            self._pos_cmd = self._position_command(t_s, POS_CTRL_PERIOD_S, pos_ned_m, vel_ned_mps, yaw_rad)
            self._pos_next_s = t_s + POS_CTRL_PERIOD_S
            self._pos_key = self._pos_ctrl_key()
        return self._pos_cmd
