"""The companion's MAVLink link to its autopilot (docs/MAVLINK.md section B, coping with section C).

:class:`MavlinkLink` owns one UDP socket and two threads:

- a receive thread that parses every datagram on its own (pymavlink robust parsing; a frame never spans
  datagrams over UDP, so a corrupt datagram cannot poison the next), counts what it drops, keeps the
  latest telemetry of the target vehicle and collects COMMAND_ACK / PARAM_VALUE replies;
- a heartbeat thread that sends the companion HEARTBEAT at 1 Hz, only while :attr:`healthy` is set.

What a received frame must pass before anything in it is believed, in this order: it comes from the
*pinned* autopilot endpoint (``autopilot_endpoint``, or the first sender whose HEARTBEAT passed every
check; never re-targeted), its MAVLink 2 signature verifies (when ``signing`` is set; see ``mavsign``),
it is from the vehicle's sysid and compid 1, and its fields are plausible (``telemetry_checks``: finite,
in range, time_boot_ms without jumps, a reboot recognised as such). Each failure is dropped and counted
in :attr:`MavlinkLink.stats` (:meth:`MavlinkLink.drop_counts`). See docs/MAVLINK_SECURITY.md.

Commands wait for the *final* COMMAND_ACK (PX4 acks DO_SET_MODE twice: ACCEPTED from the receiver, then
the commander's verdict) and mode changes are confirmed with the heartbeat's custom_mode.
:meth:`MavlinkLink.start_offboard` refuses unless the attitude stream has run long enough, and the link
remembers that we are in control so that a mode taken away by someone else (pilot, failsafe, another
GCS) is detected: :attr:`MavlinkLink.offboard_lost_to_other`.

:class:`SetpointStreamer` calls a user callback on deadlines and sends what it returns; it stops for good
the moment the link is lost or control was taken away (never fight the pilot).

All MAVLink time fields come from one monotonic clock (``time_boot_ms`` since the link was created).
Only this module (and the service) read clocks and open sockets; the maths is in ``setpoint.py``.
"""
from __future__ import annotations

import enum
import logging
import math
import socket
import struct
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import numpy as np
# ardupilotmega is a superset of common: it also decodes ArduPilot's EKF_STATUS_REPORT (193)
from pymavlink.dialects.v20 import ardupilotmega as mav

from companion.onboard import telemetry_checks as tc
from companion.onboard.endpoint import parse_url
from companion.onboard.vehicle_clock import VehicleClock, vehicle_timeout_s

log = logging.getLogger(__name__)

AUTOPILOT_COMPID = 1
TYPE_MASK_ATTITUDE_THRUST = 0b0000_0111     # ignore the three body rates: attitude + thrust
TYPE_MASK_ATTITUDE_RATES_THRUST = 0
_HEARTBEAT_PERIOD_S = 1.0
# messages whose content is the autopilot's current state: one reordered behind a newer frame of the same
# message is not believed (its heartbeat still proves the link alive)
_STATE_MSGS = frozenset({"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "EXTENDED_SYS_STATE",
                         "SYSTEM_TIME", "HOME_POSITION", "GLOBAL_POSITION_INT"})
#: the tlog is flushed to the OS at least this often, s (a SIGKILL loses at most this much of it)
TLOG_FLUSH_S = 0.5


# --------------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------------
class LinkError(Exception):
    """Base of every error this module raises."""


class ConnectTimeout(LinkError):
    """No heartbeat from the autopilot (compid 1) within the timeout."""


class CommandTimeout(LinkError):
    """No COMMAND_ACK (after the retries)."""


class CommandRejected(LinkError):
    """The autopilot answered with something other than ACCEPTED."""

    def __init__(self, command: int, result: "MavResult", text: str = ""):
        super().__init__(f"command {command} answered {result.name}{': ' + text if text else ''}")
        self.command = command
        self.result = result


class ModeNotConfirmed(LinkError):
    """The command was accepted but the heartbeat did not show the expected state in time."""


class OffboardNotReady(LinkError):
    """start_offboard refused: the attitude setpoint stream is not running long or fast enough."""


class ParamError(LinkError):
    """Some parameters could not be read (unknown or no answer)."""

    def __init__(self, missing: Iterable[str], got: Mapping[str, float]):
        self.missing = sorted(missing)
        self.got = dict(got)
        super().__init__(f"parameters not read: {', '.join(self.missing)}")


class SetpointInvalid(LinkError, ValueError):
    """send_attitude_target refused a setpoint (non-finite, not unit, thrust out of 0..1)."""


class LinkLost(LinkError):
    """The link is lost (no heartbeat for link_loss_s)."""


# --------------------------------------------------------------------------------------------------
# Decoded enums
# --------------------------------------------------------------------------------------------------
class MavResult(enum.IntEnum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    UNKNOWN = 255

    @classmethod
    def of(cls, v: int) -> "MavResult":
        try:
            return cls(v)
        except ValueError:
            return cls.UNKNOWN


class Autopilot(enum.Enum):
    """MAV_AUTOPILOT of the vehicle (only PX4 is tested)."""

    PX4 = mav.MAV_AUTOPILOT_PX4
    ARDUPILOT = mav.MAV_AUTOPILOT_ARDUPILOTMEGA
    OTHER = -1
    UNKNOWN = -2


class Px4MainMode(enum.IntEnum):
    """PX4 custom main mode (custom_mode bits 16..23)."""

    UNKNOWN = 0
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7
    RATTITUDE = 8


class FlightMode(enum.Enum):
    """What the vehicle is doing, independent of the autopilot's encoding."""

    MANUAL = "MANUAL"
    ALTCTL = "ALTCTL"
    POSCTL = "POSCTL"
    OFFBOARD = "OFFBOARD"
    HOLD = "HOLD"          # PX4 AUTO.LOITER, ArduPilot LOITER/BRAKE
    TAKEOFF = "TAKEOFF"
    LAND = "LAND"
    RTL = "RTL"
    MISSION = "MISSION"
    GUIDED = "GUIDED"      # ArduPilot GUIDED / GUIDED_NOGPS (its "offboard")
    OTHER = "OTHER"
    UNKNOWN = "UNKNOWN"


_PX4_AUTO_SUB = {2: FlightMode.TAKEOFF, 3: FlightMode.HOLD, 4: FlightMode.MISSION, 5: FlightMode.RTL,
                 6: FlightMode.LAND}
_PX4_MAIN = {Px4MainMode.MANUAL: FlightMode.MANUAL, Px4MainMode.ALTCTL: FlightMode.ALTCTL,
             Px4MainMode.POSCTL: FlightMode.POSCTL, Px4MainMode.OFFBOARD: FlightMode.OFFBOARD}
# ArduCopter custom_mode numbers (docs/MAVLINK.md A.10); the personality is not flown in the tests
_ARDUCOPTER = {0: FlightMode.MANUAL, 2: FlightMode.ALTCTL, 4: FlightMode.GUIDED, 5: FlightMode.HOLD,
               6: FlightMode.RTL, 9: FlightMode.LAND, 16: FlightMode.POSCTL, 17: FlightMode.HOLD,
               20: FlightMode.GUIDED}


def decode_px4_mode(custom_mode: int) -> tuple[Px4MainMode, int, FlightMode]:
    """PX4 ``custom_mode = (sub << 24) | (main << 16)`` -> (main, sub, FlightMode)."""
    main_raw = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    try:
        main = Px4MainMode(main_raw)
    except ValueError:
        return Px4MainMode.UNKNOWN, sub, FlightMode.UNKNOWN
    if main == Px4MainMode.AUTO:
        return main, sub, _PX4_AUTO_SUB.get(sub, FlightMode.OTHER)
    return main, sub, _PX4_MAIN.get(main, FlightMode.OTHER)


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE (EXTENDED_SYS_STATE)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Personality:
    """What differs between autopilots, as data and small methods the link and the service consult
    (never an if-chain through the service). This base class is PX4; ``ArduPilotPersonality`` is
    ArduCopter; ``personality_for`` picks one by name. docs/AUTOPILOTS.md lists what each relies on.
    """

    name = "px4"
    autopilot = Autopilot.PX4
    #: DO_SET_MODE params (p1, p2, p3) for the mode that accepts SET_ATTITUDE_TARGET
    offboard_mode_params = (float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 6.0, 0.0)
    hold_mode_params = (float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 3.0)
    #: PX4 refuses OFFBOARD without a running stream (and drops it after COM_OF_LOSS_T)
    needs_stream_before_offboard = True
    control_mode = FlightMode.OFFBOARD
    #: (DO_SET_MODE params, mode) to be in before arming; None: arm in whatever mode (PX4: AUTO.LOITER)
    mode_before_arm: tuple[tuple[float, float, float], FlightMode] | None = None
    #: the mode a finished take-off ends in (the companion waits for it)
    takeoff_end_mode = FlightMode.HOLD
    #: NAV_TAKEOFF param 7: "amsl" (home altitude + climb) or "above_home"
    takeoff_altitude_ref = "amsl"
    #: the setpoint layer divides the thrust by cos(tilt) (False: the autopilot applies its angle boost)
    thrust_tilt_compensation = True
    #: control is ours from the first setpoint (the vehicle is already in its control mode)
    control_from_first_setpoint = False
    #: unknown parameter names get PARAM_ERROR (False: no answer at all; each read times out alone)
    answers_unknown_params = True
    #: parameter names
    hover_thrust_param = "MPC_THR_HOVER"
    failsafe_params: tuple[str, ...] = ("COM_OBL_RC_ACT", "COM_OF_LOSS_T", "RTL_RETURN_ALT")
    thrust_params: tuple[str, ...] = ()
    #: extra telemetry the readiness check needs (message id -> Hz)
    extra_rates_hz: Mapping[int, float] = {mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0}

    def decode_mode(self, custom_mode: int) -> tuple[Px4MainMode, int, FlightMode]:
        return decode_px4_mode(custom_mode)

    def decode_param(self, raw: float, param_type: int) -> float:
        # PX4 encodes integers bytewise: the float's bytes are the integer's bytes
        if param_type in (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_INT8):
            return float(struct.unpack("<i", struct.pack("<f", raw))[0])
        if param_type in (mav.MAV_PARAM_TYPE_UINT32, mav.MAV_PARAM_TYPE_UINT16, mav.MAV_PARAM_TYPE_UINT8):
            return float(struct.unpack("<I", struct.pack("<f", raw))[0])
        return float(raw)

    def encode_param(self, value: float, param_type: int) -> float:
        """The PARAM_SET float for ``value`` (PX4: integers bytewise)."""
        if param_type in (mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_INT8):
            return struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
        if param_type in (mav.MAV_PARAM_TYPE_UINT32, mav.MAV_PARAM_TYPE_UINT16, mav.MAV_PARAM_TYPE_UINT8):
            return struct.unpack("<f", struct.pack("<I", int(round(value))))[0]
        return float(value)

    def takeoff_param7(self, alt_above_home_m: float, home_amsl_m: float | None) -> float:
        """NAV_TAKEOFF param 7 for a climb of ``alt_above_home_m``."""
        if self.takeoff_altitude_ref == "above_home":
            return float(alt_above_home_m)
        if home_amsl_m is None:
            raise LinkError("home altitude unknown: cannot convert the takeoff altitude to AMSL")
        return float(home_amsl_m) + float(alt_above_home_m)

    def ready(self, tel: "VehicleTelemetry") -> tuple[bool, str]:
        """Ready to arm: a local position, and the pre-arm bit when SYS_STATUS reports it."""
        if tel.pos_ned_m is None:
            return False, "no LOCAL_POSITION_NED yet"
        if tel.prearm_ok is False:
            return False, "pre-arm checks failing (SYS_STATUS)"
        return True, "ready"

    def thrust_settings(self, params: Mapping[str, float]) -> dict[str, float] | None:
        """Parameters that would make SET_ATTITUDE_TARGET thrust mean normalised thrust, when it does
        not yet (None: nothing to change; PX4's always is)."""
        return None


class ArduPilotPersonality(Personality):
    """ArduCopter: GUIDED before arming, take-off altitude above home, the vehicle stays GUIDED after
    take-off and SET_ATTITUDE_TARGET is obeyed there at once (control is ours from the first setpoint);
    integers are C-cast floats; unknown parameter names are never answered; thrust is a climb-rate demand
    unless GUID_OPTIONS bit 3 (8) is set, and then ArduPilot applies its own angle boost.
    """

    name = "ardupilot"
    autopilot = Autopilot.ARDUPILOT
    offboard_mode_params = (float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 0.0)    # GUIDED
    hold_mode_params = (float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 17.0, 0.0)       # BRAKE: no RC needed
    needs_stream_before_offboard = False
    control_mode = FlightMode.GUIDED
    mode_before_arm = ((float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 4.0, 0.0), FlightMode.GUIDED)
    takeoff_end_mode = FlightMode.GUIDED
    takeoff_altitude_ref = "above_home"
    thrust_tilt_compensation = False
    control_from_first_setpoint = True
    answers_unknown_params = False
    hover_thrust_param = "MOT_THST_HOVER"
    failsafe_params = ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "MAV_GCS_SYSID", "GUID_TIMEOUT", "RTL_ALT", "FS_OPTIONS")
    thrust_params = ("GUID_OPTIONS",)
    extra_rates_hz = {mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0, mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0}
    #: GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust, not a climb rate
    GUID_OPTIONS_THRUST_BIT = 8
    #: EKF_STATUS_REPORT flags that must all be set (attitude, velocities, relative and absolute position)
    EKF_NEEDED = (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_VELOCITY_VERT | mav.EKF_POS_HORIZ_REL
                  | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_ABS)
    EKF_BAD = mav.EKF_CONST_POS_MODE | mav.EKF_UNINITIALIZED

    def decode_mode(self, custom_mode: int) -> tuple[Px4MainMode, int, FlightMode]:
        return Px4MainMode.UNKNOWN, 0, _ARDUCOPTER.get(custom_mode, FlightMode.OTHER)

    def decode_param(self, raw: float, param_type: int) -> float:
        return float(raw)

    def encode_param(self, value: float, param_type: int) -> float:
        return float(value)

    def ready(self, tel: "VehicleTelemetry") -> tuple[bool, str]:
        ok, why = super().ready(tel)
        if not ok:
            return ok, why
        if tel.prearm_ok is None:
            return False, "no SYS_STATUS pre-arm bit yet"
        if tel.ekf_flags is None:
            return False, "no EKF_STATUS_REPORT yet"
        missing = self.EKF_NEEDED & ~tel.ekf_flags
        if missing or tel.ekf_flags & self.EKF_BAD:
            return False, f"EKF not ready (flags 0x{tel.ekf_flags:x}, missing 0x{missing:x})"
        return True, "ready"

    def thrust_settings(self, params: Mapping[str, float]) -> dict[str, float] | None:
        cur = int(params.get("GUID_OPTIONS", 0))
        if cur & self.GUID_OPTIONS_THRUST_BIT:
            return None
        return {"GUID_OPTIONS": float(cur | self.GUID_OPTIONS_THRUST_BIT)}


def personality_for(name: str) -> Personality:
    """``"px4"`` or ``"ardupilot"`` -> a personality (ValueError otherwise)."""
    table = {"px4": Personality, "ardupilot": ArduPilotPersonality}
    try:
        return table[name]()
    except KeyError:
        raise ValueError(f"unknown autopilot {name!r}: use one of {', '.join(table)}") from None


# --------------------------------------------------------------------------------------------------
# Telemetry snapshot
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VehicleTelemetry:
    """The latest state of the vehicle, as one consistent snapshot.

    Attributes
    ----------
    time_boot_s : float or None
        Latest autopilot ``time_boot_ms`` seen, s.
    vehicle_time_unix_s : float or None
        Vehicle time: boot epoch (SYSTEM_TIME ``time_unix_usec - time_boot_ms``) + ``time_boot_s``; None
        until a SYSTEM_TIME arrived. This is the shared clock between vehicles (docs/ARCHITECTURE.md).
    pos_ned_m, vel_ned_mps : np.ndarray (3,) or None
        LOCAL_POSITION_NED (origin at the vehicle's home), m and m/s.
    pos_time_boot_s : float or None
        ``time_boot_ms`` of that position, s.
    quat_wxyz : np.ndarray (4,) or None
        ATTITUDE_QUATERNION, body FRD -> NED.
    body_rates_radps : np.ndarray (3,) or None
        Roll, pitch, yaw rates, rad/s.
    armed : bool
    mode : FlightMode
    px4_main_mode : Px4MainMode
    px4_sub_mode : int
    custom_mode, base_mode, system_status : int
        Raw heartbeat fields.
    landed_state : LandedState
    heartbeat_age_s, pos_age_s : float
        Local monotonic seconds since the last heartbeat / position (inf if never).
    autopilot : Autopilot
    prearm_ok : bool or None
        SYS_STATUS pre-arm bit (None: no SYS_STATUS reports it).
    ekf_flags : int or None
        Latest EKF_STATUS_REPORT flags (ArduPilot; None: never received).
    """

    time_boot_s: float | None
    vehicle_time_unix_s: float | None
    pos_ned_m: np.ndarray | None
    vel_ned_mps: np.ndarray | None
    pos_time_boot_s: float | None
    quat_wxyz: np.ndarray | None
    body_rates_radps: np.ndarray | None
    armed: bool
    mode: FlightMode
    px4_main_mode: Px4MainMode
    px4_sub_mode: int
    custom_mode: int
    base_mode: int
    system_status: int
    landed_state: LandedState
    heartbeat_age_s: float
    pos_age_s: float
    autopilot: Autopilot
    prearm_ok: bool | None = None
    ekf_flags: int | None = None


@dataclass(frozen=True)
class SigningSettings:
    """MAVLink 2 signing of the link (see docs/MAVLINK_SECURITY.md).

    Attributes
    ----------
    key : bytes
        The vehicle's 32-byte secret key (``mavsign.read_key``).
    require : bool
        Drop every unsigned frame (default). False accepts unsigned frames from the pinned endpoint
        while provisioning, but never believes a mode or arming change from one.
    link_id : int
        Our outgoing link id, 0..255.
    max_skew_s : float
        Allowed distance of a frame's timestamp from our wall clock, s.
    reorder_window_s : float
        How far behind a stream's newest timestamp a frame not seen before is accepted, s.
    """

    key: bytes
    require: bool = True
    link_id: int = 0
    max_skew_s: float = 60.0
    reorder_window_s: float = 0.5


@dataclass(frozen=True)
class GeodeticTelemetry:
    """The latest geodetic messages; each None until received.

    Attributes
    ----------
    global_lla : (lat_deg, lon_deg, alt_amsl_m) or None
        GLOBAL_POSITION_INT (the vehicle's estimated position; 0, 0 = no fix is ignored).
    global_time_boot_s : float or None
        Its ``time_boot_ms``, s.
    gps_origin_lla : (lat_deg, lon_deg, alt_amsl_m) or None
        GPS_GLOBAL_ORIGIN: the local frame's geodetic origin.
    home_lla_local : (lat_deg, lon_deg, alt_amsl_m, x_m, y_m, z_m) or None
        HOME_POSITION: home geodetic and in the local frame.
    """

    global_lla: tuple | None
    global_time_boot_s: float | None
    gps_origin_lla: tuple | None
    home_lla_local: tuple | None


class _State:
    """Mutable latest values, written by the receive thread under the link's lock."""

    def __init__(self):
        self.time_boot_s = None
        self.boot_epoch_unix_s = None
        self.pos = None
        self.vel = None
        self.pos_tb = None
        self.pos_rx = -math.inf
        self.quat = None
        self.rates = None
        self.base_mode = 0
        self.custom_mode = 0
        self.system_status = 0
        self.hb_rx = -math.inf
        self.heartbeats = 0
        self.landed = LandedState.UNDEFINED
        self.home_amsl_m = None
        self.home_from_gpi_amsl_m = None
        self.global_lla = None          # GLOBAL_POSITION_INT (lat deg, lon deg, alt AMSL m), its time_boot s
        self.global_tb = None
        self.gps_origin_lla = None      # GPS_GLOBAL_ORIGIN
        self.home_lla_local = None      # HOME_POSITION (lat, lon, alt AMSL, x, y, z local)
        self.autopilot = Autopilot.UNKNOWN
        self.prearm_ok = None
        self.ekf_flags = None


@dataclass(frozen=True)
class _Ack:
    seq: int
    rx_s: float
    command: int
    result: MavResult
    text: str


# --------------------------------------------------------------------------------------------------
# The link
# --------------------------------------------------------------------------------------------------
class MavlinkLink:
    """One companion <-> autopilot MAVLink 2 link over UDP.

    Parameters
    ----------
    url : str
        ``udpin:127.0.0.1:14540`` (PX4 SITL sends its API link there) or ``udpout:HOST:PORT``.
    source_system, source_component : int
        Our own ids (compid 191 = MAV_COMP_ID_ONBOARD_COMPUTER); never the autopilot's.
    target_system : int or None
        Vehicle sysid; None: the first heartbeat from a compid-1 sender decides.
    link_loss_s : float
        Heartbeat silence that counts as link loss (docs/MAVLINK.md B.2: 3-5 s), in the autopilot's time:
        while its clock runs slower than real time (a loaded simulator) the local wait stretches with it,
        up to ``link_loss_max_s`` (``vehicle_clock.vehicle_timeout_s``).
    link_loss_max_s : float or None
        Longest local heartbeat silence before link loss, s (None: ``link_loss_s``, no stretch).
    clock : callable
        Monotonic clock in seconds (injected for tests); also the source of ``time_boot_ms``.
    tlog_path : path or None
        Record every frame received from the vehicle and every frame sent to it as a standard telemetry
        log (8-byte big-endian microsecond unix timestamp, then the raw frame; readable by pymavlink's
        ``mavutil.mavlink_connection(path)`` and ``mavlogdump.py``). Buffered, and handed to the OS at
        least every ``tlog_flush_s`` (also while the link is quiet; no fsync), so a process killed with
        SIGKILL loses at most that much of the record.
    signing : SigningSettings or None
        MAVLink 2 signing: sign every frame we send, verify every frame we receive (signature first,
        then the per-stream replay timestamp); None: unsigned link.
    autopilot_endpoint : (host, port) or None
        UDP address the autopilot sends from. None: the first sender that passes the checks (right
        sysid, compid 1, a HEARTBEAT with an autopilot type, signed when signing is on) is pinned.
        Either way frames from any other address are dropped (``rx_foreign_endpoint``) and our
        setpoints never follow another sender.
    limits : TelemetryLimits
        Plausibility limits of received telemetry (``telemetry_checks``).
    wall_clock : callable
        Unix time in seconds (signing timestamps only; injectable for tests).
    tlog_flush_s : float
        Longest time a recorded frame stays in the tlog's buffer, s (default ``TLOG_FLUSH_S``).
    """

    def __init__(self, url: str, source_system: int, source_component: int = 191,
                 target_system: int | None = None, link_loss_s: float = 3.0,
                 clock: Callable[[], float] = time.monotonic, personality: Personality | None = None,
                 tlog_path=None, baud: int | None = None, signing: SigningSettings | None = None,
                 autopilot_endpoint: tuple[str, int] | None = None,
                 limits: tc.TelemetryLimits | None = None, wall_clock: Callable[[], float] = time.time,
                 tlog_flush_s: float = TLOG_FLUSH_S, link_loss_max_s: float | None = None):
        if not 1 <= source_system <= 255 or not 1 <= source_component <= 255:
            raise ValueError("source_system/source_component must be 1..255")
        if source_component == AUTOPILOT_COMPID:
            raise ValueError("source_component 1 is the autopilot's: a companion uses e.g. 191")
        if not link_loss_s > 0:
            raise ValueError("link_loss_s must be > 0")
        self.url = url
        self._kind, host, port = parse_url(url, baud)
        self.source_system, self.source_component = source_system, source_component
        self.target_system = target_system
        self.link_loss_s = float(link_loss_s)
        self.link_loss_max_s = self.link_loss_s if link_loss_max_s is None else max(self.link_loss_s,
                                                                                     float(link_loss_max_s))
        self.clock = clock
        self.personality = personality
        self._t0 = clock()
        self.stats: Counter = Counter()
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._s = _State()
        self._acks: deque[_Ack] = deque(maxlen=64)
        self._ack_seq = 0
        self._params: dict[str, tuple[float, int, float]] = {}   # name -> (raw, type, rx time)
        self._param_errors: dict[str, float] = {}
        self._sp_times: deque[float] = deque(maxlen=400)
        self._sp_run_start = None
        self._in_control = False
        self._control_taken = False
        self._claim_on_setpoint = False
        self._mismatch_logged = False
        self.vehicle_clock = VehicleClock()
        self.limits = limits if limits is not None else tc.TelemetryLimits()
        self.wall_clock = wall_clock
        self._time_guard = tc.TimeBootGuard()
        self._epoch_pending: list[float] = []
        self.signing = signing
        self._verifier = None
        if signing is not None:
            from mavsign import Verifier

            self._verifier = Verifier(signing.key, signing.max_skew_s, signing.reorder_window_s)
        self._newest_ts_by_type: dict[str, int] = {}   # signing timestamp of the newest frame of each type
        # the autopilot's address: frames from anywhere else are dropped, setpoints go nowhere else
        self._pinned = None
        if autopilot_endpoint is not None:
            self._pinned = (socket.gethostbyname(autopilot_endpoint[0]), int(autopilot_endpoint[1]))
        self.healthy = threading.Event()
        self._stop = threading.Event()
        self._tlog_lock = threading.Lock()
        self._tlog = open(tlog_path, "ab") if tlog_path is not None else None
        if not tlog_flush_s > 0:
            raise ValueError("tlog_flush_s must be > 0")
        self.tlog_flush_s = float(tlog_flush_s)
        self._tlog_flushed_s = time.time()
        self.sock = None
        self.ser = None
        self.tcp = None
        if self._kind == "tcp":
            # a TCP connection is a byte stream like a serial line: frames may span reads (see _rx_loop)
            try:
                self.tcp = socket.create_connection((host, port), timeout=5.0)
            except OSError as exc:
                raise ConnectTimeout(f"cannot connect to {url}: {exc}") from exc
            self.tcp.settimeout(0.1)
            self._peer = (host, port)
        elif self._kind == "serial":
            import serial  # pyserial; only needed for serial links

            # a serial line is a byte stream: frames may span reads (see _rx_loop)
            self.ser = serial.Serial(host, port, timeout=0.1)
            self._peer = host
        elif self._kind == "udpin":
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind((host, port))
            self._peer = None
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
            self._peer = (socket.gethostbyname(host), port)
        if self.sock is not None:
            self.sock.settimeout(0.1)
        if self._kind == "udpin" and self._pinned is not None:
            self._peer = self._pinned
        self._tx = mav.MAVLink(self, srcSystem=source_system, srcComponent=source_component)
        if signing is not None:
            from mavsign import enable_signing

            enable_signing(self._tx, signing.key, signing.link_id, wall_clock())
        self._rx = mav.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._rx.robust_parsing = True
        self._rx_thread = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._hb_thread = threading.Thread(target=self._hb_loop, name="mavlink-heartbeat", daemon=True)
        self._rx_thread.start()
        self._hb_thread.start()

    # -- plumbing ----------------------------------------------------------------------------------
    def time_boot_ms(self) -> int:
        """Milliseconds since this link was created, from the one monotonic clock (wraps at 2^32)."""
        return int((self.clock() - self._t0) * 1000.0) & 0xFFFFFFFF

    def _record(self, frame: bytes) -> None:
        if self._tlog is None:
            return
        now = time.time()
        stamp = struct.pack(">Q", int(now * 1e6))  # tlog convention: wall-clock unix microseconds
        with self._tlog_lock:
            if not self._tlog.closed:
                self._tlog.write(stamp + bytes(frame))
                if now - self._tlog_flushed_s >= self.tlog_flush_s:
                    self._flush_tlog_locked(now)

    def _flush_tlog_locked(self, now: float) -> None:
        """Hand the buffered tlog frames to the OS (no fsync: a killed process loses nothing handed over)."""
        try:
            self._tlog.flush()
        except OSError as exc:  # a full disk must not end the thread that records
            self.stats["tlog_errors"] += 1
            log.debug("tlog flush failed: %s", exc)
        self._tlog_flushed_s = now

    def _tlog_tick(self) -> None:
        """Flush the tlog if frames have waited ``tlog_flush_s`` (called when the link is quiet, too)."""
        if self._tlog is None:
            return
        now = time.time()
        if now - self._tlog_flushed_s < self.tlog_flush_s:
            return
        with self._tlog_lock:
            if not self._tlog.closed:
                self._flush_tlog_locked(now)

    def write(self, buf: bytes) -> None:  # file-like sink for pymavlink's encoder
        peer = self._peer
        if peer is None:
            self.stats["tx_no_peer"] += 1
            return
        try:
            if self.ser is not None:
                self.ser.write(buf)
            elif self.tcp is not None:
                self.tcp.sendall(buf)
            else:
                self.sock.sendto(buf, peer)
            self.stats["tx_datagrams"] += 1
            self._record(buf)
        except OSError as exc:
            self.stats["tx_errors"] += 1
            log.debug("send failed: %s", exc)

    def _send(self, msg) -> None:
        with self._send_lock:  # the encoder's sequence counter is shared by every sending thread
            if self.signing is not None:
                from mavsign import stamp

                stamp(self._tx, self.wall_clock())
            self._tx.send(msg)

    def send_setup_signing(self, key: bytes) -> None:
        """SETUP_SIGNING (256) to the vehicle: provision ``key`` (all zero: turn its signing off).

        Send it only over a link you trust (the key travels in clear): a cable, or a link already
        signed with the old key.
        """
        from mavsign import setup_signing_fields

        target = self._require_target()
        secret, ts = setup_signing_fields(key, self.wall_clock())
        self._send(self._tx.setup_signing_encode(target, AUTOPILOT_COMPID, secret, ts))
        self.stats["tx_setup_signing"] += 1

    @property
    def pinned_endpoint(self):
        """The autopilot's pinned address (None before the first accepted HEARTBEAT)."""
        return self._pinned

    def close(self) -> None:
        """Stop the threads and close the socket (idempotent)."""
        self._stop.set()
        self.healthy.clear()
        for t in (self._rx_thread, self._hb_thread):
            if t.is_alive() and t is not threading.current_thread():
                t.join(2.0)
        try:
            if self.sock is not None:
                self.sock.close()
            if self.ser is not None:
                self.ser.close()
            if self.tcp is not None:
                self.tcp.close()
        except OSError:
            pass
        with self._tlog_lock:
            if self._tlog is not None and not self._tlog.closed:
                self._tlog.close()

    def __enter__(self) -> "MavlinkLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- receive thread ----------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            if self.ser is not None or self.tcp is not None:
                self._tlog_tick()
                try:
                    if self.tcp is not None:
                        try:
                            data = self.tcp.recv(4096)
                        except socket.timeout:
                            continue
                        if not data:   # the server closed: the heartbeat timeout declares link loss
                            time.sleep(0.1)
                            continue
                    else:
                        data = self.ser.read(4096)
                except Exception as exc:  # device unplugged: the heartbeat timeout declares link loss
                    if self._stop.is_set():
                        return
                    self.stats["rx_socket_errors"] += 1
                    log.debug("serial read: %s", exc)
                    time.sleep(0.1)
                    continue
                if data:
                    try:
                        self._on_datagram(data, self._peer, stream=True)
                    except Exception:
                        self.stats["rx_handler_errors"] += 1
                        log.exception("error handling serial data")
                continue
            self._tlog_tick()
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError as exc:
                if self._stop.is_set():
                    return
                self.stats["rx_socket_errors"] += 1   # e.g. ICMP port unreachable after a send
                log.debug("recv: %s", exc)
                time.sleep(0.01)
                continue
            try:
                self._on_datagram(data, addr)
            except Exception:  # never let one bad datagram or a handler bug end the thread
                self.stats["rx_handler_errors"] += 1
                log.exception("error handling a datagram")

    def _on_datagram(self, data: bytes, addr, stream: bool = False) -> None:
        rx = self._rx
        if not stream:  # a UDP datagram holds whole frames: parse each on its own
            rx.buf, rx.buf_index = bytearray(), 0
            rx.expected_length = mav.HEADER_LEN_V1 + 2
            rx.have_prefix_error = False
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some corrupt input even in robust mode
            self.stats["rx_malformed"] += 1
            return
        if not stream and len(rx.buf) - rx.buf_index > 0:
            self.stats["rx_malformed"] += 1   # a truncated frame left behind
        now = self.clock()
        udp = self._kind in ("udpin", "udpout")   # serial and TCP: one connection, its own endpoint
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                self.stats["rx_malformed"] += 1
                continue
            if mtype.startswith("UNKNOWN"):
                self.stats["rx_unknown_msgid"] += 1
                continue
            # 1. the pinned endpoint only (a UDP source address; a serial line or TCP connection is its own endpoint)
            if udp and self._pinned is not None and tuple(addr) != self._pinned:
                self._count_drop("rx_foreign_endpoint", f"from {addr[0]}:{addr[1]}, not the pinned autopilot")
                continue
            # 2. the signature, before anything in the frame is believed
            authenticated = reordered = False
            if self._verifier is not None:
                verdict = self._verifier.verify(msg.get_msgbuf(), self.wall_clock())
                authenticated = verdict.value in ("ok", "reordered")
                if authenticated:
                    # stale: older than a frame of the same message already believed (a HEARTBEAT overtaken
                    # by telemetry is still the newest heartbeat, and its mode is believed)
                    ts = int.from_bytes(msg.get_msgbuf()[-12:-6], "little")
                    reordered = ts <= self._newest_ts_by_type.get(mtype, -1)
                    if not reordered:
                        self._newest_ts_by_type[mtype] = ts
                if not authenticated and (self.signing.require or verdict.value != "unsigned"):
                    self._count_drop(f"rx_sig_{verdict.value}", f"{mtype} from {addr}: signature {verdict.value}")
                    continue
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            if comp != AUTOPILOT_COMPID or (self.target_system is not None and src != self.target_system):
                self.stats["rx_other_source"] += 1
                continue
            if self._pinned is None or self.target_system is None:
                if not self._pin_candidate(msg, mtype, authenticated):
                    continue
                self.target_system = src
                if udp:
                    self._pinned = tuple(addr)
                    if self._kind == "udpin":
                        self._peer = self._pinned  # answer the vehicle's address, and only that one
                    log.info("vehicle sysid %d pinned at %s:%d", src, *addr)
                else:   # a serial line or TCP connection: its one peer, found (never compared: see 1.)
                    self._pinned = tuple(addr) if isinstance(addr, (tuple, list)) else addr
                    log.info("vehicle sysid %d found on %s", src, addr)
            self.stats["rx_messages"] += 1
            self._record(msg.get_msgbuf())
            if not self._plausible(msg, mtype, now):
                continue
            if reordered:
                self.stats["rx_reordered"] += 1
            self._handle(msg, mtype, now, authenticated or self._verifier is None, stale=reordered)

    def _pin_candidate(self, msg, mtype: str, authenticated: bool) -> bool:
        """Whether a frame from a not yet pinned sender may pin it: a HEARTBEAT of an autopilot."""
        if mtype != "HEARTBEAT":
            self.stats["rx_before_heartbeat"] += 1
            return False
        if (msg.autopilot == mav.MAV_AUTOPILOT_INVALID
                or msg.type in (mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER)):
            self.stats["rx_not_an_autopilot"] += 1
            return False
        if self._verifier is not None and not authenticated:
            self.stats["rx_unauthenticated_pin"] += 1
            return False
        return True

    def _count_drop(self, counter: str, what: str) -> None:
        """Count a dropped frame; log the first few of each kind and then every 100th."""
        self.stats[counter] += 1
        n = self.stats[counter]
        if n <= 3 or n % 100 == 0:
            log.warning("dropped %s (%s: %d so far)", what, counter, n)

    def drop_counts(self) -> dict[str, int]:
        """Every receive-side drop counter (foreign endpoint, signature, range, time, malformed), by name."""
        keep = ("rx_foreign_endpoint", "rx_sig_", "rx_range_", "rx_malformed", "rx_unknown_msgid", "rx_other_source",
                "rx_unauthenticated", "rx_not_an_autopilot", "rx_before_heartbeat", "rx_handler_errors")
        # a copy first: the receive thread adds counters while the publisher reads them (iterating the live
        # dict raised "dictionary changed size during iteration" and ended a leader's publisher thread)
        return {k: int(v) for k, v in dict(self.stats).items() if k.startswith(keep) and v}

    def _drop(self, reason: str) -> bool:
        self.stats["rx_range_dropped"] += 1
        self._count_drop(f"rx_range_{reason}", f"implausible telemetry ({reason})")
        return False

    def _plausible(self, msg, mtype: str, now: float) -> bool:
        """Range and time checks (``telemetry_checks``); False (counted) drops the message."""
        lim = self.limits
        reason = None
        if mtype == "LOCAL_POSITION_NED":
            reason = tc.check_local_position(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, lim)
        elif mtype == "ATTITUDE_QUATERNION":
            reason = tc.check_attitude((msg.q1, msg.q2, msg.q3, msg.q4),
                                       (msg.rollspeed, msg.pitchspeed, msg.yawspeed), lim)
        elif mtype == "HOME_POSITION":
            reason = tc.check_altitude_amsl(msg.altitude / 1000.0, lim)
        elif mtype == "GLOBAL_POSITION_INT":
            reason = tc.check_altitude_amsl((msg.alt - msg.relative_alt) / 1000.0, lim)
        elif mtype == "GPS_GLOBAL_ORIGIN":
            reason = tc.check_altitude_amsl(msg.altitude / 1000.0, lim)
        elif mtype == "SYSTEM_TIME" and msg.time_unix_usec > 0:
            reason = tc.check_unix_time(msg.time_unix_usec * 1e-6, lim)
        elif mtype == "PARAM_VALUE":
            reason = tc.check_param_value(msg.param_value)
        if reason is not None:
            return self._drop(reason)
        if mtype == "HEARTBEAT":
            self._time_guard.heartbeat()
            return True
        tb = getattr(msg, "time_boot_ms", None)
        if tb is None:
            return True
        v = self._time_guard.check(tb / 1000.0, now)
        if v is tc.TimeVerdict.OK:
            return True
        if v is tc.TimeVerdict.REBOOT:
            self.stats["rx_reboots"] += 1
            log.warning("the autopilot rebooted (time_boot back to %.1f s): vehicle time unknown until its "
                        "next SYSTEM_TIME", tb / 1000.0)
            with self._lock:
                self._s.boot_epoch_unix_s = None
                self._s.time_boot_s = None
                self.vehicle_clock = VehicleClock(self.vehicle_clock.s)
                self._epoch_pending.clear()
            return True
        return self._drop(f"time_{v.value}")

    def _epoch_ok(self, epoch_s: float) -> bool:
        """A new boot epoch (SYSTEM_TIME unix - boot) is believed at once the first time; a later step of
        more than 1 s only after 3 consecutive SYSTEM_TIMEs agree on it (a GPS time fix, not one frame)."""
        cur = self._s.boot_epoch_unix_s
        if cur is None or abs(epoch_s - cur) <= 1.0:
            self._epoch_pending.clear()
            return True
        p = self._epoch_pending
        if p and abs(p[-1] - epoch_s) > 1.0:
            p.clear()
        p.append(epoch_s)
        if len(p) >= 3:
            p.clear()
            log.warning("the autopilot's clock stepped by %.1f s (SYSTEM_TIME)", epoch_s - cur)
            return True
        self._drop("epoch_step")
        return False

    def _handle(self, msg, mtype: str, now: float, authenticated: bool = True, stale: bool = False) -> None:
        s = self._s
        with self._cond:
            if stale:   # reordered behind newer frames: proof of life and replies, never older state
                if mtype in _STATE_MSGS:
                    if (mtype == "HEARTBEAT" and msg.type not in (mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER)
                            and authenticated):
                        s.hb_rx = now
                        self._cond.notify_all()
                    return
            tb = None if stale else getattr(msg, "time_boot_ms", None)
            if tb is not None and mtype != "SYSTEM_TIME":
                s.time_boot_s = tb / 1000.0
                self.vehicle_clock.add(now, s.time_boot_s)
            if mtype == "HEARTBEAT":
                if msg.type in (mav.MAV_TYPE_GCS, mav.MAV_TYPE_ONBOARD_CONTROLLER):
                    return
                if not authenticated:   # signing on but not required: never believe a mode from it
                    self.stats["rx_unauthenticated_heartbeat"] += 1
                    return
                s.base_mode, s.custom_mode, s.system_status = msg.base_mode, msg.custom_mode, msg.system_status
                s.hb_rx = now
                s.heartbeats += 1
                if s.autopilot == Autopilot.UNKNOWN or self.personality is None:
                    try:
                        s.autopilot = Autopilot(msg.autopilot)
                    except ValueError:
                        s.autopilot = Autopilot.OTHER
                    if self.personality is None:
                        self.personality = (ArduPilotPersonality() if s.autopilot == Autopilot.ARDUPILOT
                                            else Personality())
                    elif s.autopilot != self.personality.autopilot and not self._mismatch_logged:
                        self._mismatch_logged = True
                        log.error("the heartbeat says autopilot %s but the link expects %s",
                                  s.autopilot.name, self.personality.autopilot.name)
                self._check_control_locked()
                self._cond.notify_all()
            elif mtype == "LOCAL_POSITION_NED":
                s.pos = np.array([msg.x, msg.y, msg.z], float)
                s.vel = np.array([msg.vx, msg.vy, msg.vz], float)
                s.pos_tb, s.pos_rx = msg.time_boot_ms / 1000.0, now
            elif mtype == "ATTITUDE_QUATERNION":
                s.quat = np.array([msg.q1, msg.q2, msg.q3, msg.q4], float)
                s.rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], float)
            elif mtype == "EXTENDED_SYS_STATE":
                try:
                    s.landed = LandedState(msg.landed_state)
                except ValueError:
                    s.landed = LandedState.UNDEFINED
                self._check_control_locked()
            elif mtype == "SYSTEM_TIME":
                if msg.time_unix_usec > 0 and self._epoch_ok(msg.time_unix_usec * 1e-6 - msg.time_boot_ms * 1e-3):
                    s.boot_epoch_unix_s = msg.time_unix_usec * 1e-6 - msg.time_boot_ms * 1e-3
                    self.vehicle_clock.set_boot_epoch(msg.time_unix_usec * 1e-6, msg.time_boot_ms * 1e-3)
                s.time_boot_s = msg.time_boot_ms / 1000.0
            elif mtype == "HOME_POSITION":
                s.home_amsl_m = msg.altitude / 1000.0
                s.home_lla_local = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude / 1000.0,
                                    float(msg.x), float(msg.y), float(msg.z))
                self._cond.notify_all()
            elif mtype == "GLOBAL_POSITION_INT":
                s.home_from_gpi_amsl_m = (msg.alt - msg.relative_alt) / 1000.0
                if msg.lat != 0 or msg.lon != 0:       # 0, 0: no fix yet
                    s.global_lla = (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt / 1000.0)
                    s.global_tb = msg.time_boot_ms / 1000.0
            elif mtype == "GPS_GLOBAL_ORIGIN":
                s.gps_origin_lla = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude / 1000.0)
            elif mtype == "COMMAND_ACK":
                ts = getattr(msg, "target_system", 0)
                tc = getattr(msg, "target_component", 0)
                if ts in (0, self.source_system) and tc in (0, self.source_component):
                    self._ack_seq += 1
                    self._acks.append(_Ack(self._ack_seq, now, msg.command, MavResult.of(msg.result), ""))
                    self._cond.notify_all()
                else:
                    self.stats["rx_ack_for_other"] += 1
            elif mtype == "PARAM_VALUE":
                self._params[msg.param_id] = (msg.param_value, msg.param_type, now)
                self._cond.notify_all()
            elif mtype == "PARAM_ERROR":
                pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
                self._param_errors[pid.split("\0", 1)[0]] = now
                self._cond.notify_all()
            elif mtype == "SYS_STATUS":
                bit = mav.MAV_SYS_STATUS_PREARM_CHECK
                if msg.onboard_control_sensors_present & bit:
                    s.prearm_ok = bool(msg.onboard_control_sensors_health & bit)
            elif mtype == "EKF_STATUS_REPORT":
                s.ekf_flags = int(msg.flags)
            elif mtype == "STATUSTEXT":
                log.info("vehicle %s: %s", self.target_system, msg.text)

    # -- heartbeat thread --------------------------------------------------------------------------
    def _hb_loop(self) -> None:
        next_s = self.clock()
        while not self._stop.is_set():
            if self.healthy.is_set() and self._peer is not None:
                self._send(self._tx.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                     0, 0, mav.MAV_STATE_ACTIVE))
                self.stats["tx_heartbeats"] += 1
            next_s += _HEARTBEAT_PERIOD_S
            now = self.clock()
            if next_s < now:
                next_s = now + _HEARTBEAT_PERIOD_S
            self._stop.wait(max(0.0, next_s - now))

    # -- state -------------------------------------------------------------------------------------
    def telemetry(self) -> VehicleTelemetry:
        """A consistent snapshot of the latest telemetry (ages measured now)."""
        now = self.clock()
        s = self._s
        pers = self.personality or Personality()
        with self._lock:
            main, sub, mode = pers.decode_mode(s.custom_mode) if s.heartbeats else (
                Px4MainMode.UNKNOWN, 0, FlightMode.UNKNOWN)
            vt = (s.boot_epoch_unix_s + s.time_boot_s
                  if s.boot_epoch_unix_s is not None and s.time_boot_s is not None else None)
            return VehicleTelemetry(
                s.time_boot_s, vt, None if s.pos is None else s.pos.copy(),
                None if s.vel is None else s.vel.copy(), s.pos_tb,
                None if s.quat is None else s.quat.copy(), None if s.rates is None else s.rates.copy(),
                bool(s.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED), mode, main, sub, s.custom_mode,
                s.base_mode, s.system_status, s.landed, now - s.hb_rx, now - s.pos_rx, s.autopilot,
                s.prearm_ok, s.ekf_flags)

    def geodetic(self) -> GeodeticTelemetry:
        """The latest geodetic messages (GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN, HOME_POSITION)."""
        s = self._s
        with self._lock:
            return GeodeticTelemetry(s.global_lla, s.global_tb, s.gps_origin_lla, s.home_lla_local)

    def vehicle_time_unix_s(self, local_s: float | None = None) -> float | None:
        """Vehicle time now (or at local monotonic ``local_s``), unix s, extrapolated between messages
        at the fitted rate (a sim may run faster than real time); None before SYSTEM_TIME."""
        with self._lock:
            return self.vehicle_clock.unix_s(self.clock() if local_s is None else local_s)

    @property
    def autopilot(self) -> Autopilot:
        return self._s.autopilot

    @property
    def link_lost(self) -> bool:
        """True when no vehicle heartbeat arrived for ``link_loss_s`` of vehicle time (or never)."""
        return self.clock() - self._s.hb_rx > vehicle_timeout_s(self.link_loss_s, self.link_loss_max_s,
                                                                 self.vehicle_clock.rate)

    @property
    def in_control(self) -> bool:
        """We engaged OFFBOARD (or GUIDED) and nobody has taken it away since."""
        return self._in_control and not self._control_taken

    @property
    def offboard_lost_to_other(self) -> bool:
        """Control was taken away: the mode left OFFBOARD or the vehicle disarmed while we were in control.

        Latched until the next successful :meth:`start_offboard`. PX4 shows OFFBOARD again after a
        disarm (the intended mode is restored), so the armed flag counts as much as the mode.
        """
        return self._control_taken

    def reset_control(self) -> None:
        """Forget that control was taken (after the service handled it), so a new stream may start."""
        with self._lock:
            self._in_control = False
            self._control_taken = False

    def _check_control_locked(self) -> None:
        if not self._in_control or self._control_taken:
            return
        s = self._s
        pers = self.personality or Personality()
        mode = pers.decode_mode(s.custom_mode)[2]
        armed = bool(s.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        if mode != pers.control_mode or not armed:
            self._control_taken = True
            log.warning("control taken away: mode %s, armed %s, landed %s: stop commanding",
                        mode.name, armed, s.landed.name)

    def wait_for(self, predicate: Callable[[VehicleTelemetry], bool], timeout_s: float) -> VehicleTelemetry | None:
        """Wait (at most ``timeout_s``) until ``predicate(telemetry())`` holds; re-checked on heartbeats."""
        deadline = self.clock() + timeout_s
        while True:
            tel = self.telemetry()
            if predicate(tel):
                return tel
            remaining = deadline - self.clock()
            if remaining <= 0:
                return None
            with self._cond:
                self._cond.wait(min(remaining, 0.1))

    # -- connect, intervals, params ----------------------------------------------------------------
    def connect(self, timeout_s: float = 10.0) -> VehicleTelemetry:
        """Wait for a heartbeat from the autopilot (compid 1); returns the first snapshot."""
        tel = self.wait_for(lambda t: t.heartbeat_age_s < self.link_loss_s, timeout_s)
        if tel is None:
            hint = ""
            drops = {k: v for k, v in self.drop_counts().items() if k.startswith("rx_sig_")}
            if drops:
                hint = (f" ({', '.join(f'{k} {v}' for k, v in sorted(drops.items()))}: does the autopilot sign "
                        "with this vehicle's key? see python -m mavsign provision)")
            raise ConnectTimeout(f"no autopilot heartbeat on {self.url} within {timeout_s} s{hint}")
        log.info("connected to sysid %s: %s, mode %s", self.target_system, tel.autopilot.name, tel.mode.name)
        return tel

    def _require_target(self) -> int:
        if self.target_system is None:
            raise LinkLost("no vehicle yet: call connect() first")
        return self.target_system

    def command_long(self, command: int, params: Iterable[float] = (), timeout_s: float = 3.0,
                     retries: int = 3, settle_s: float | None = None) -> MavResult:
        """Send COMMAND_LONG and return the FINAL ack's result.

        Retransmits (confirmation 0, 1, ...) every ``timeout_s / (retries + 1)`` until an ack arrives.
        After the first ack it keeps listening for ``settle_s`` (default 0.4 s for DO_SET_MODE, whose
        ACCEPTED from PX4's receiver may be followed by the commander's real verdict, else 0) and
        returns the last; IN_PROGRESS waits on until the end of ``timeout_s``. Raises CommandTimeout.
        """
        target = self._require_target()
        p = [float(x) for x in params]
        if len(p) > 7:
            raise ValueError("at most 7 params")
        p += [0.0] * (7 - len(p))
        if settle_s is None:
            settle_s = 0.4 if command == mav.MAV_CMD_DO_SET_MODE else 0.0
        with self._cmd_lock:
            with self._lock:
                seen = self._ack_seq
            start = self.clock()
            deadline = start + timeout_s
            resend_period = timeout_s / (retries + 1)
            attempt = 0
            last: _Ack | None = None
            next_send = start
            while True:
                now = self.clock()
                if last is None and attempt <= retries and now >= next_send:
                    self._send(self._tx.command_long_encode(target, AUTOPILOT_COMPID, command, min(attempt, 255),
                                                            *p))
                    self.stats[f"tx_cmd_{command}"] += 1
                    attempt += 1
                    next_send = now + resend_period
                with self._cond:
                    for a in self._acks:
                        if a.seq > seen and a.command == command:
                            last, seen = a, a.seq
                if last is not None and last.result != MavResult.IN_PROGRESS and (
                        now - last.rx_s >= settle_s or now >= deadline):
                    return last.result
                if now >= deadline:
                    if last is not None:
                        return last.result
                    raise CommandTimeout(f"no COMMAND_ACK for command {command} in {timeout_s} s "
                                         f"({attempt} sends)")
                with self._cond:
                    self._cond.wait(min(0.05, max(0.0, deadline - now)))

    def request_intervals(self, rates_hz: Mapping[int, float], timeout_s: float = 2.0,
                          strict: bool = True) -> dict[int, MavResult]:
        """SET_MESSAGE_INTERVAL per message id (Hz; 0 stops, negative restores the default).

        Returns the result per id; with ``strict`` a non-ACCEPTED result raises CommandRejected.
        """
        out = {}
        for mid, hz in rates_hz.items():
            if not math.isfinite(hz):
                raise ValueError(f"rate for message {mid}: {hz} is not finite")
            # MAVLink: interval -1 disables the stream, 0 restores the default
            interval_us = -1.0 if hz == 0 else (0.0 if hz < 0 else 1e6 / hz)
            res = self.command_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, (mid, interval_us), timeout_s)
            out[mid] = res
            if strict and res != MavResult.ACCEPTED:
                raise CommandRejected(mav.MAV_CMD_SET_MESSAGE_INTERVAL, res, f"message {mid} at {hz} Hz")
        return out

    def read_params(self, names: Iterable[str], timeout_s: float = 1.0, retries: int = 3) -> dict[str, float]:
        """Read parameters by name (PARAM_REQUEST_READ with retries); INT32 decoded bytewise (PX4).

        Raises ParamError naming the ones that are unknown (PARAM_ERROR) or never answered.
        """
        target = self._require_target()
        names = list(names)
        pers = self.personality or Personality()
        got: dict[str, float] = {}
        unknown: set[str] = set()
        with self._lock:
            for n in names:
                self._params.pop(n, None)
                self._param_errors.pop(n, None)
        for _attempt in range(retries + 1):
            todo = [n for n in names if n not in got and n not in unknown]
            if not todo:
                break
            for n in todo:
                self._send(self._tx.param_request_read_encode(target, AUTOPILOT_COMPID, n.encode(), -1))
            deadline = self.clock() + timeout_s
            with self._cond:
                while True:
                    for n in todo:
                        if n in self._params and n not in got:
                            raw, ptype, _ = self._params[n]
                            got[n] = pers.decode_param(raw, ptype)
                        elif n in self._param_errors:
                            unknown.add(n)
                    if all(n in got or n in unknown for n in todo):
                        break
                    remaining = deadline - self.clock()
                    if remaining <= 0:
                        break
                    self._cond.wait(min(remaining, 0.1))
        missing = [n for n in names if n not in got]
        if missing:
            raise ParamError(missing, got)
        return got

    def param_type(self, name: str) -> int | None:
        """MAV_PARAM_TYPE of the last PARAM_VALUE for ``name`` (None if never read)."""
        with self._lock:
            v = self._params.get(name)
        return None if v is None else v[1]

    def set_param(self, name: str, value: float, timeout_s: float = 1.0, retries: int = 3) -> float:
        """PARAM_SET ``name`` (type from its last read, else REAL32) and wait for the echo carrying
        ``value``; returns the value read back. Raises ParamError when it never shows."""
        target = self._require_target()
        pers = self.personality or Personality()
        ptype = self.param_type(name) or mav.MAV_PARAM_TYPE_REAL32
        raw = pers.encode_param(value, ptype)
        for _attempt in range(retries + 1):
            with self._lock:
                self._params.pop(name, None)
            self._send(self._tx.param_set_encode(target, AUTOPILOT_COMPID, name.encode(), raw, ptype))
            deadline = self.clock() + timeout_s
            with self._cond:
                while self.clock() < deadline:
                    got = self._params.get(name)
                    if got is not None:
                        back = pers.decode_param(got[0], got[1])
                        if math.isclose(back, value, rel_tol=1e-5, abs_tol=1e-6):
                            log.info("parameter %s set to %g", name, back)
                            return back
                        break   # echoed something else: send again
                    self._cond.wait(0.05)
        raise ParamError([name], {})

    # -- flight commands ---------------------------------------------------------------------------
    def _command_ok(self, command: int, params, timeout_s: float = 3.0) -> None:
        res = self.command_long(command, params, timeout_s)
        if res != MavResult.ACCEPTED:
            raise CommandRejected(command, res)

    def _command_seen(self, command: int, params, timeout_s: float, predicate, what: str) -> VehicleTelemetry:
        """A mode command whose effect the heartbeat shows: sent as ``_command_ok``, then confirmed by the
        heartbeat. Over a lossy link every ACK can be lost while the command took effect (20 % loss each
        way: each send is answered with probability 0.64, all four of ``command_long`` lost 1.7 % of the
        time); when no ACK came but the heartbeat shows ``what`` within ``timeout_s``, the command is done
        (counted as ``cmd_<command>_ack_lost_effect_seen`` and logged). A refusal (an ACK that is not
        ACCEPTED) still raises, as does a timeout with the effect unseen."""
        try:
            self._command_ok(command, params, timeout_s)
        except CommandTimeout as exc:
            tel = self.wait_for(predicate, timeout_s)
            if tel is None:
                raise
            self.stats[f"cmd_{command}_ack_lost_effect_seen"] += 1
            log.warning("%s; the heartbeat shows %s: taken as done", exc, what)
            return tel
        return self._confirm(predicate, timeout_s, what)

    def _confirm(self, predicate, timeout_s: float, what: str) -> VehicleTelemetry:
        tel = self.wait_for(predicate, timeout_s)
        if tel is None:
            t = self.telemetry()
            raise ModeNotConfirmed(f"{what} not shown by the heartbeat within {timeout_s} s "
                                   f"(mode {t.mode.name}, armed {t.armed})")
        return tel

    def arm(self, timeout_s: float = 3.0) -> None:
        """Arm (400, p1 = 1) and wait for the heartbeat to show it."""
        self._command_ok(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s)
        self._confirm(lambda t: t.armed, timeout_s, "armed")

    def disarm(self, force: bool = False, timeout_s: float = 3.0) -> None:
        """Disarm (force uses PX4's magic 21196) and wait for the heartbeat to show it."""
        self._in_control = False
        self._claim_on_setpoint = False
        self._command_ok(mav.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0 if force else 0.0), timeout_s)
        self._confirm(lambda t: not t.armed, timeout_s, "disarmed")

    def home_amsl_m(self, timeout_s: float = 2.0) -> float | None:
        """Home altitude above mean sea level, m (HOME_POSITION, else GLOBAL_POSITION_INT alt - relative)."""
        if self._s.home_amsl_m is None:
            try:
                self.command_long(mav.MAV_CMD_REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_HOME_POSITION,), timeout_s)
            except CommandTimeout:
                pass
            self.wait_for(lambda t: self._s.home_amsl_m is not None, 0.5)
        return self._s.home_amsl_m if self._s.home_amsl_m is not None else self._s.home_from_gpi_amsl_m

    def takeoff(self, alt_above_home_m: float | None = None, timeout_s: float = 3.0) -> None:
        """NAV_TAKEOFF; param 7 as the personality wants it: PX4 AMSL (home + ``alt_above_home_m``) or NaN
        (MIS_TAKEOFF_ALT); ArduPilot metres above home."""
        pers = self.personality or Personality()
        alt = math.nan
        if alt_above_home_m is not None:
            home = self.home_amsl_m() if pers.takeoff_altitude_ref == "amsl" else None
            alt = pers.takeoff_param7(alt_above_home_m, home)
        nan = math.nan
        self._command_ok(mav.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, nan, nan, nan, alt), timeout_s)

    def attitude_stream_ok(self, min_duration_s: float = 1.0, min_rate_hz: float = 20.0) -> bool:
        """The SET_ATTITUDE_TARGET stream has run without a gap for ``min_duration_s`` at ``min_rate_hz``."""
        now = self.clock()
        with self._lock:
            times = list(self._sp_times)
            run_start = self._sp_run_start
        if not times or run_start is None or now - times[-1] > 2.0 / min_rate_hz:
            return False
        if times[-1] - run_start < min_duration_s:
            return False
        recent = [t for t in times if t >= now - min_duration_s]
        return len(recent) >= min_rate_hz * min_duration_s * 0.95

    def start_offboard(self, timeout_s: float = 3.0, min_stream_s: float = 1.0, min_rate_hz: float = 20.0) -> None:
        """Enter OFFBOARD (PX4: DO_SET_MODE p1 = 1, p2 = 6) and return once ACCEPTED and shown.

        Refuses (OffboardNotReady, nothing sent) unless the vehicle is armed and the attitude stream has
        been running for ``min_stream_s`` at ``min_rate_hz``. Raises CommandRejected (e.g. PX4's
        TEMPORARILY_REJECTED) or ModeNotConfirmed (heartbeat not OFFBOARD + armed in ``timeout_s``).
        """
        pers = self.personality or Personality()
        if self.link_lost:
            raise LinkLost("no heartbeat: not starting offboard")
        if not self.telemetry().armed:
            # docs/MAVLINK.md B.4: stream, arm, then ask; our control check needs the armed flag anyway
            raise OffboardNotReady("the vehicle is not armed")
        if pers.needs_stream_before_offboard and not self.attitude_stream_ok(min_stream_s, min_rate_hz):
            raise OffboardNotReady(f"the attitude setpoint stream must run >= {min_stream_s} s at >= "
                                   f"{min_rate_hz} Hz before asking for offboard")
        self._command_ok(mav.MAV_CMD_DO_SET_MODE, pers.offboard_mode_params, timeout_s)
        self._confirm(lambda t: t.mode == pers.control_mode and t.armed, timeout_s, pers.control_mode.name)
        with self._lock:
            self._in_control = True
            self._control_taken = False
        log.info("in control (%s)", pers.control_mode.name)

    def set_mode(self, params: tuple[float, float, float], expected: FlightMode, timeout_s: float = 3.0) -> None:
        """DO_SET_MODE with ``params`` and confirm ``expected`` in the heartbeat."""
        self._command_ok(mav.MAV_CMD_DO_SET_MODE, params, timeout_s)
        self._confirm(lambda t: t.mode == expected, timeout_s, expected.name)

    def expect_control_from_setpoints(self) -> None:
        """ArduPilot-style: the vehicle already is in its control mode, so the first setpoint sent from
        now on makes us in control (and from then on a mode change means control was taken)."""
        with self._lock:
            self._claim_on_setpoint = True

    def hold(self, timeout_s: float = 3.0) -> None:
        """Leave control deliberately through HOLD (PX4 AUTO.LOITER) and confirm it."""
        pers = self.personality or Personality()
        self._in_control = False
        self._claim_on_setpoint = False
        self._command_seen(mav.MAV_CMD_DO_SET_MODE, pers.hold_mode_params, timeout_s,
                           lambda t: t.mode == FlightMode.HOLD, "HOLD")

    def land(self, timeout_s: float = 3.0) -> None:
        """Leave control deliberately through LAND (NAV_LAND) and confirm the mode."""
        self._in_control = False
        self._claim_on_setpoint = False
        nan = math.nan
        self._command_seen(mav.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, nan, nan, nan, nan), timeout_s,
                           lambda t: t.mode == FlightMode.LAND, "LAND")

    # -- setpoints ---------------------------------------------------------------------------------
    def send_attitude_target(self, quat_wxyz, thrust: float, body_rates=None) -> None:
        """SET_ATTITUDE_TARGET: attitude + thrust (type_mask 7), or + body rates when given (mask 0).

        Validates first and raises SetpointInvalid (sending nothing) for non-finite values, a
        quaternion whose norm is not 1 (within 1e-3) or thrust outside 0..1. The quaternion is sent
        normalised. Raises LinkLost when there is no vehicle.
        """
        q = np.asarray(quat_wxyz, float).reshape(-1)
        if q.shape != (4,) or not np.isfinite(q).all() or abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
            self.stats["tx_setpoints_refused"] += 1
            raise SetpointInvalid(f"quaternion {quat_wxyz!r} is not a finite unit quaternion")
        thrust = float(thrust)
        if not (math.isfinite(thrust) and 0.0 <= thrust <= 1.0):
            self.stats["tx_setpoints_refused"] += 1
            raise SetpointInvalid(f"thrust {thrust!r} is not in 0..1")
        mask = TYPE_MASK_ATTITUDE_THRUST
        rates = (0.0, 0.0, 0.0)
        if body_rates is not None:
            r = np.asarray(body_rates, float).reshape(-1)
            if r.shape != (3,) or not np.isfinite(r).all():
                self.stats["tx_setpoints_refused"] += 1
                raise SetpointInvalid(f"body rates {body_rates!r} are not 3 finite values")
            rates = tuple(float(x) for x in r)
            mask = TYPE_MASK_ATTITUDE_RATES_THRUST
        target = self._require_target()
        q = q / np.linalg.norm(q)
        self._send(self._tx.set_attitude_target_encode(self.time_boot_ms(), target, AUTOPILOT_COMPID, mask,
                                                       [float(x) for x in q], *rates, thrust))
        now = self.clock()
        with self._lock:
            if self._claim_on_setpoint:
                self._claim_on_setpoint = False
                self._in_control = True
                self._control_taken = False
                log.info("in control from the first setpoint (%s)", (self.personality or Personality()).name)
            if not self._sp_times or now - self._sp_times[-1] > 0.2:
                self._sp_run_start = now   # a gap longer than 0.2 s starts a new run
            self._sp_times.append(now)
        self.stats["tx_setpoints"] += 1


# --------------------------------------------------------------------------------------------------
# The setpoint streamer
# --------------------------------------------------------------------------------------------------
class StopReason(enum.Enum):
    RUNNING = "running"
    STOPPED = "stopped"                 # stop() was called
    LINK_LOST = "link_lost"
    CONTROL_TAKEN = "control_taken"     # the mode was taken away: never fight the pilot


@dataclass(frozen=True)
class StreamerStats:
    """Timing of the streamer.

    Attributes
    ----------
    ticks, sent, skipped, errors, overruns : int
        Deadlines served, setpoints sent, callback returned None, callback/send errors, deadlines
        missed by more than a period.
    rate_hz : float
        Achieved send rate over the run, Hz.
    jitter_p50_ms, jitter_p99_ms, jitter_max_ms : float
        Lateness of the wake-ups against their deadlines, ms (last few thousand ticks).
    stop_reason : StopReason
    rate_min_1s_hz : float
        Fewest setpoints sent in any 1 s window (trailing window at each send, from the first full second
        of sending on); NaN before one second of sending. The number the >= 50 Hz requirement is about.
    max_gap_ms : float
        Longest interval between two consecutive sends (what COM_OF_LOSS_T is compared with).
    """

    ticks: int
    sent: int
    skipped: int
    errors: int
    overruns: int
    rate_hz: float
    jitter_p50_ms: float
    jitter_p99_ms: float
    jitter_max_ms: float
    stop_reason: StopReason
    rate_min_1s_hz: float = math.nan
    max_gap_ms: float = math.nan


class SetpointStreamer:
    """Calls ``callback(t_monotonic_s)`` at ``rate_hz`` on deadlines and sends what it returns.

    The callback returns an object with ``quat_wxyz`` and ``thrust`` (e.g. ``setpoint.AttitudeThrust``)
    or None (send nothing this tick). Body rates are sent only with ``send_body_rates``. The streamer
    stops for good (see :attr:`stop_reason`) the moment the link is lost or control was taken away.
    """

    def __init__(self, link: MavlinkLink, rate_hz: float, callback: Callable[[float], object],
                 send_body_rates: bool = False, on_stop: Callable[[StopReason], None] | None = None):
        if not 2.0 < rate_hz <= 500.0:
            raise ValueError("rate_hz must be in (2, 500]")
        self.link = link
        self.period_s = 1.0 / rate_hz
        self.callback = callback
        self.send_body_rates = send_body_rates
        self.on_stop = on_stop
        self._stop = threading.Event()
        self._reason = StopReason.RUNNING
        self._jitter: deque[float] = deque(maxlen=5000)
        self._ticks = self._sent = self._skipped = self._errors = self._overruns = 0
        self._t_first = self._t_last = None
        self._window: deque[float] = deque()   # send times of the trailing second
        self._rate_min_1s = math.inf
        self._max_gap_s = 0.0
        self._thread = threading.Thread(target=self._run, name="setpoint-streamer", daemon=True)

    def start(self) -> "SetpointStreamer":
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def running(self) -> bool:
        return self._thread.is_alive() and self._reason == StopReason.RUNNING

    @property
    def stop_reason(self) -> StopReason:
        return self._reason

    def _halt(self, reason: StopReason) -> None:
        self._reason = reason
        log.warning("setpoint streamer stopped: %s", reason.value)
        if self.on_stop is not None:
            try:
                self.on_stop(reason)
            except Exception:
                log.exception("on_stop callback failed")

    def _run(self) -> None:
        link, clock, period = self.link, self.link.clock, self.period_s
        next_s = clock()
        while not self._stop.is_set():
            if link.link_lost:
                self._halt(StopReason.LINK_LOST)
                return
            if link.offboard_lost_to_other:
                self._halt(StopReason.CONTROL_TAKEN)
                return
            now = clock()
            self._jitter.append(max(0.0, now - next_s))
            self._ticks += 1
            try:
                sp = self.callback(now)
                # re-check right before sending: the callback may have taken a while
                if sp is not None and not (link.link_lost or link.offboard_lost_to_other):
                    link.send_attitude_target(sp.quat_wxyz, sp.thrust,
                                              getattr(sp, "body_rates_radps", None) if self.send_body_rates else None)
                    self._sent += 1
                    t_sent = clock()
                    if self._t_last is not None and self._t_first is not None:
                        self._max_gap_s = max(self._max_gap_s, t_sent - self._t_last)
                    self._t_last = t_sent
                    if self._t_first is None:
                        self._t_first = self._t_last
                    self._note_window(t_sent)
                elif sp is None:
                    self._skipped += 1
            except Exception as exc:  # a bad setpoint or callback bug: count it, keep the deadline
                self._errors += 1
                if self._errors <= 5 or self._errors % 100 == 0:
                    log.warning("setpoint streamer tick failed (%d so far): %s", self._errors, exc)
            next_s += period
            now = clock()
            if now > next_s + period:
                self._overruns += 1
                if now > next_s + 5 * period:
                    next_s = now   # far behind: drop the backlog rather than burst
            self._stop.wait(max(0.0, next_s - clock()))
        self._reason = StopReason.STOPPED

    def _note_window(self, t_sent: float) -> None:
        w = self._window
        w.append(t_sent)
        while w[0] <= t_sent - 1.0:
            w.popleft()
        if t_sent - self._t_first >= 1.0:
            self._rate_min_1s = min(self._rate_min_1s, float(len(w)))

    def stats(self) -> StreamerStats:
        j = np.array(self._jitter, float) * 1000.0
        p50, p99, jmax = (float(np.percentile(j, 50)), float(np.percentile(j, 99)), float(j.max())) if len(j) else (
            math.nan, math.nan, math.nan)
        rate = 0.0
        if self._t_first is not None and self._t_last is not None and self._t_last > self._t_first:
            rate = (self._sent - 1) / (self._t_last - self._t_first)
        return StreamerStats(self._ticks, self._sent, self._skipped, self._errors, self._overruns, rate,
                             p50, p99, jmax, self._reason,
                             self._rate_min_1s if math.isfinite(self._rate_min_1s) else math.nan,
                             self._max_gap_s * 1000.0 if self._sent > 1 else math.nan)
