"""Autopilot personalities: what makes a simulated vehicle look like PX4 or like ArduCopter on the wire.

A :class:`Personality` is a strategy object. It builds the vehicle's flight stack
(:class:`sim.flightstack.FlightStack` or :class:`sim.arducopter.ArduCopterStack`, which share one
interface) and answers every wire-level question the MAVLink layer (:mod:`sim.mavlink_vehicle`) has:
heartbeat identity, mode numbers, take-off altitude reference, parameter encoding, what happens to unknown
parameters, how many acks DO_SET_MODE gets, which setpoints are well formed, which messages exist.

Usage::

    pers = personality("ardupilot")           # or "px4"
    stack = pers.make_stack(sysid, start_ned_m, hover_param=0.39, home_delay_s=20, ready_delay_s=40)

The behaviour of each is documented in docs/SIMULATOR.md.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mav

from .arducopter import ArduCopterStack, CopterMode
from .flightstack import INT8, INT16, INT32, FlightStack, Mode, Verdict

PX4_CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
ARDUPILOT_CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                          | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                          | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                          | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                          | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                          | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)


@dataclass(frozen=True)
class Personality:
    """Wire behaviour shared by both; subclasses override what differs."""

    name: str = "base"
    mav_autopilot: int = mav.MAV_AUTOPILOT_GENERIC
    dialect: object = mav
    capabilities: int = 0
    hover_param: str = ""
    default_home_delay_s: float = 2.0
    default_ready_delay_s: float | None = None    # None: ready together with home
    default_physics_hover: float | None = None    # None: keep QuadParams' (0.5)
    default_hover_param: float | None = None      # reported hover throttle; None: the physics' true one
    answers_unknown_params: bool = True           # PARAM_ERROR for unknown names / indices
    two_mode_acks: bool = False                   # DO_SET_MODE: ACCEPTED at once, then the verdict
    refused_mode_verdict: Verdict = Verdict.DENIED   # DO_SET_MODE with a mode this autopilot lacks
    quat_norm_tol: float = 0.1                    # SET_ATTITUDE_TARGET quaternion |q| tolerance
    partial_rate_mask_ok: bool = True             # body-rate ignore bits may be mixed
    thrust_ignore_ok: bool = True                 # type_mask bit 6 (thrust ignored) allowed
    on_request_msgs: frozenset = frozenset()      # message ids sent only when asked for
    not_streamed: frozenset = frozenset()         # default-rate messages this autopilot does not stream
    version: tuple[int, int, int] = (1, 0, 0)

    def make_stack(self, sysid, start_ned_m, hover_param, home_delay_s, ready_delay_s, origin_offset_ned_m):
        raise NotImplementedError

    def decode_mode(self, p1: float, p2: float, p3: float):
        """DO_SET_MODE params -> the stack's mode, or None when not a mode of this autopilot."""
        raise NotImplementedError

    def takeoff_alt_above_home_m(self, p7: float, home_amsl_m: float) -> float:
        raise NotImplementedError

    def param_type(self, kind: str) -> int:
        return {INT8: mav.MAV_PARAM_TYPE_INT8, INT16: mav.MAV_PARAM_TYPE_INT16,
                INT32: mav.MAV_PARAM_TYPE_INT32}.get(kind, mav.MAV_PARAM_TYPE_REAL32)

    def encode_param(self, value: float, kind: str) -> float:
        return float(value)

    def decode_param(self, raw: float, param_type: int, kind: str) -> float:
        return float(raw)

    def base_mode(self, stack) -> int:
        return mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if stack.armed else 0)

    def system_status(self, stack) -> int:
        if stack.armed:
            return mav.MAV_STATE_CRITICAL if stack.failsafe else mav.MAV_STATE_ACTIVE
        return mav.MAV_STATE_STANDBY

    def version_word(self) -> int:
        major, minor, patch = self.version
        return (major << 24) | (minor << 16) | (patch << 8) | 0xFF


@dataclass(frozen=True)
class Px4Personality(Personality):
    """PX4 (main/sub modes, INT32 bytewise, two DO_SET_MODE acks, take-off altitude AMSL)."""

    name: str = "px4"
    mav_autopilot: int = mav.MAV_AUTOPILOT_PX4
    capabilities: int = PX4_CAPABILITIES
    hover_param: str = "MPC_THR_HOVER"
    two_mode_acks: bool = True
    version: tuple[int, int, int] = (1, 15, 0)

    def make_stack(self, sysid, start_ned_m, hover_param, home_delay_s, ready_delay_s, origin_offset_ned_m):
        return FlightStack(sysid, start_ned_m, hover_param, home_delay_s=home_delay_s,
                           ready_delay_s=ready_delay_s, origin_offset_ned_m=tuple(origin_offset_ned_m))

    def decode_mode(self, p1, p2, p3):
        if not (math.isfinite(p1) and math.isfinite(p2)) or not int(p1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        sub = int(p3) if math.isfinite(p3) else 0
        main = int(p2)
        if main == 4 and sub == 0:
            sub = 3  # AUTO with no sub mode: PX4 holds
        return Mode.from_px4(main, sub)

    def takeoff_alt_above_home_m(self, p7, home_amsl_m):
        return p7 - home_amsl_m if math.isfinite(p7) else math.nan   # PX4: AMSL; NaN -> MIS_TAKEOFF_ALT

    def param_type(self, kind):
        return mav.MAV_PARAM_TYPE_INT32 if kind == INT32 else mav.MAV_PARAM_TYPE_REAL32

    def encode_param(self, value, kind):
        """PX4 bytewise encoding: an INT32 travels as the float whose bytes are the integer's bytes."""
        if kind == INT32:
            return struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return float(value)

    def decode_param(self, raw, param_type, kind):
        if param_type in (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_UINT32) or (
                kind == INT32 and param_type != mav.MAV_PARAM_TYPE_REAL32):
            return float(struct.unpack("<i", struct.pack("<f", raw))[0])
        return float(raw)


@dataclass(frozen=True)
class ArduPilotPersonality(Personality):
    """ArduCopter (mode numbers, C-cast parameters, silence for unknown names, one ack, relative take-off)."""

    name: str = "ardupilot"
    mav_autopilot: int = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    dialect: object = apm
    capabilities: int = ARDUPILOT_CAPABILITIES
    hover_param: str = "MOT_THST_HOVER"
    default_home_delay_s: float = 20.0
    default_ready_delay_s: float | None = 40.0
    default_physics_hover: float | None = 0.37     # MOT_THST_HOVER says 0.39 at boot and learns this
    default_hover_param: float | None = 0.39
    answers_unknown_params: bool = False
    refused_mode_verdict: Verdict = Verdict.FAILED
    quat_norm_tol: float = 1e-3
    partial_rate_mask_ok: bool = False
    thrust_ignore_ok: bool = False
    on_request_msgs: frozenset = frozenset({apm.MAVLINK_MSG_ID_EKF_STATUS_REPORT})
    not_streamed: frozenset = frozenset({mav.MAVLINK_MSG_ID_ATTITUDE_TARGET})
    version: tuple[int, int, int] = (4, 6, 0)

    def make_stack(self, sysid, start_ned_m, hover_param, home_delay_s, ready_delay_s, origin_offset_ned_m):
        # ArduPilot's local origin is by definition the first GPS fix: no configurable offset
        return ArduCopterStack(sysid, start_ned_m, hover_param, home_delay_s=home_delay_s,
                               ready_delay_s=ready_delay_s)

    def decode_mode(self, p1, p2, p3):
        if not (math.isfinite(p1) and math.isfinite(p2)) or not int(p1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        try:
            return CopterMode(int(p2))
        except ValueError:
            return None

    def takeoff_alt_above_home_m(self, p7, home_amsl_m):
        return p7     # metres above home; an AMSL number is taken as a (big) climb, as ArduPilot does

    def decode_param(self, raw, param_type, kind):
        return float(raw)   # C cast: the float carries the integer's value

    def base_mode(self, stack):
        # as ArduCopter: custom mode, stabilize and manual input always, guided in GUIDED modes
        flags = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
                 | mav.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if stack.mode in (CopterMode.GUIDED, CopterMode.GUIDED_NOGPS, CopterMode.RTL, CopterMode.LAND):
            flags |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if stack.armed:
            flags |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        return flags


PERSONALITIES = {"px4": Px4Personality(), "ardupilot": ArduPilotPersonality()}


def personality(name: str) -> Personality:
    """The personality called ``name`` (``px4`` or ``ardupilot``)."""
    try:
        return PERSONALITIES[name]
    except KeyError:
        raise ValueError(f"--autopilot {name!r}: unknown; use one of {', '.join(PERSONALITIES)}") from None
