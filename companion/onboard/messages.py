"""Payloads shared between vehicles over Zenoh: versioned, compact, strictly validated codecs (pure).

Key space and cadence are in ``docs/ARCHITECTURE.md`` ("Zenoh key space"); this module owns the bytes.

Wire format (all little-endian)
-------------------------------
Every payload starts with the envelope ``b"FM"``, a format version (u8, currently 2), a kind (u8:
1 state, 2 plan, 3 status), the publication sequence number ``pub_seq`` (u32), then the sender's name
(u8 length + UTF-8, 1-32 characters of ``[A-Za-z0-9_-]``, so it is also a valid Zenoh key chunk), then
the kind's body:

``StateMsg`` (77 bytes + the name)
    ``t_s`` f64, ``pos_ned_m`` 3 f64, ``vel_ned_mps`` 3 f64, ``yaw_rad`` f64, then u8 codes for ``role``,
    ``mode``, ``armed`` (0/1) and ``phase``.
``PlanMsg``
    ``t_s`` f64, ``seq`` u32, trajectory length u32, then ``Trajectory.to_bytes()`` (its own magic and
    version; ``t0_s`` inside is absolute vehicle time).
``StatusMsg``
    UTF-8 JSON object (at most 4 kB) with exactly the fields of ``StatusMsg`` (enums by value); it is sent
    at 1-2 Hz, so readability beats size there.

``pub_seq`` counts the sender's publications of one kind from 1 (the bus stamps it when it puts the
message; 0 means "not stamped"); together with each body's vehicle time ``t_s`` it lets receivers drop
replayed and far-future messages (``companion/onboard/zenoh_security.py``). Version 1 had no
``pub_seq`` and no status ``drops``.

Enum codes in the struct bodies are positions in the ``_CODES`` tuples below: append new members at the
end, never reorder. Any change that old decoders cannot read bumps ``VERSION``; decoders reject every
other version, unknown kinds, unknown enum codes, non-finite numbers, bad lengths, trailing bytes and
unknown JSON fields with ``MessageError`` (and never raise anything else). Numbers must also be plausible
(``POS_MAX_M``, ``SPEED_MAX_MPS``, ``YAW_RATE_MAX_RADPS``, ``ACC_MAX_MPS2``, ``ELEMENT_MAX_S``, ``TIME_MAX_S``):
a finite 1e300 m/s plan element is as malformed as a NaN.
"""
from __future__ import annotations

import enum
import json
import math
import numbers
import re
import struct
from dataclasses import dataclass, field, fields

from companion.core.elements import Trajectory
from companion.core.lost import LossAction
from companion.core.results import SolveStatus
from companion.scenario import Role

MAGIC = b"FM"
VERSION = 2
NAME_MAX_CHARS = 32
STATUS_JSON_MAX_BYTES = 4096
PLAN_MAX_ELEMENTS = 4096  # a whole leader plan is ~100 elements; the cap bounds decode time per sample
_TRAJ_MAX_BYTES = 3 + 1 + 4 + 10 * 8 + PLAN_MAX_ELEMENTS * 4 * 8  # Trajectory.to_bytes() layout
_NAME_RE = re.compile(r"[A-Za-z0-9_\-]{1,%d}" % NAME_MAX_CHARS)
# Plausibility bounds (a value beyond them makes the payload malformed, like a non-finite one): no vehicle
# of this fleet is 100 km from the world origin, flies 100 m/s, yaws 35 rad/s (the telemetry checks' rate
# limit) or plans accelerations of 100 m/s^2; times are unix seconds (or any clock below 1e11 s).
POS_MAX_M = 1.0e5
SPEED_MAX_MPS = 100.0
YAW_RATE_MAX_RADPS = 35.0
ACC_MAX_MPS2 = 100.0
ELEMENT_MAX_S = 1.0e6
TIME_MAX_S = 1.0e11
LOSS_AFTER_MAX_S = 3600.0    # an autopilot failsafe delay beyond an hour is not a setting but an error


class MessageError(ValueError):
    """A payload could not be encoded or decoded (wrong magic/version/kind, bad value or length)."""


class MsgKind(enum.IntEnum):
    STATE = 1
    PLAN = 2
    STATUS = 3


class FlightMode(enum.Enum):
    """The autopilot's flight mode as the companion sees it (from HEARTBEAT custom_mode)."""

    UNKNOWN = "unknown"
    MANUAL = "manual"
    POSITION = "position"
    HOLD = "hold"
    TAKEOFF = "takeoff"
    OFFBOARD = "offboard"
    LAND = "land"
    RTL = "rtl"
    OTHER = "other"


class Phase(enum.Enum):
    """Where the companion service is in its flight sequence."""

    INIT = "init"                # loading, connecting to the autopilot
    READY = "ready"              # link up, on the ground, waiting to start
    TAKEOFF = "takeoff"          # arming, climbing to the formation's start altitude
    HOVER_START = "hover_start"  # hovering at the start position, waiting for the formation
    FORMATION = "formation"      # flying its plan (leader) / its MPC (follower)
    HOLD = "hold"                # hovering in place (failsafe or arrival)
    LANDING = "landing"
    LANDED = "landed"
    STOPPED = "stopped"          # stopped commanding (link loss, fault); the autopilot's failsafe rules


class Failsafe(enum.Enum):
    """The failsafe currently driving the vehicle (``NONE`` in normal flight)."""

    NONE = "none"
    LEADER_LOST = "leader_lost"    # follower: leader state/plan stale or dead
    LINK_LOST = "link_lost"        # companion <-> autopilot link lost: commanding stopped
    MPC_TAIL = "mpc_tail"          # solves failing: flying the tail of the last good plan
    MPC_HOVER = "mpc_hover"        # ... then hovering
    MPC_LAND = "mpc_land"          # ... then landing
    AUTOPILOT = "autopilot"        # the autopilot left offboard on its own (its failsafe or the pilot)
    THREAD_FAILED = "thread_failed"  # a worker thread of the companion died: landing, reason in detail
    GEOFENCE = "geofence"          # outside the geofence: holding, then landing


# Code tables of the struct bodies: append only (see the module docstring).
_ROLE_CODES: tuple[Role, ...] = (Role.LEADER, Role.FOLLOWER)
_MODE_CODES: tuple[FlightMode, ...] = tuple(FlightMode)
_PHASE_CODES: tuple[Phase, ...] = tuple(Phase)

_ENVELOPE = struct.Struct("<2sBBIB")        # magic, version, kind, pub_seq, name length
_STATE_BODY = struct.Struct("<8dBBBB")      # t, pos[3], vel[3], yaw, role, mode, armed, phase
_PLAN_BODY = struct.Struct("<dII")          # t, seq, trajectory length
_U32_MAX = 2**32 - 1


# ----------------------------------------------------------------------------------------------------
# validation helpers (raise MessageError)


def check_name(name: object) -> str:
    """Return ``name`` if it is a valid vehicle name (1-32 of ``[A-Za-z0-9_-]``), else raise."""
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise MessageError(f"vehicle name {name!r} must be 1-{NAME_MAX_CHARS} characters of A-Z a-z 0-9 _ -")
    return name


def _finite(what: str, x: object) -> float:
    if isinstance(x, bool) or not isinstance(x, numbers.Real):
        raise MessageError(f"{what} must be a finite number, got {x!r}")
    try:
        val = float(x)
    except (OverflowError, ValueError):  # e.g. a 400-digit JSON integer
        raise MessageError(f"{what} must be a finite number, got {x!r}") from None
    if not math.isfinite(val):
        raise MessageError(f"{what} must be a finite number, got {x!r}")
    return val


def _vec3(what: str, v: object) -> tuple[float, float, float]:
    if isinstance(v, (str, bytes)):
        raise MessageError(f"{what} must be 3 numbers, got {v!r}")
    try:
        items = tuple(v)  # type: ignore[arg-type]
    except TypeError:
        raise MessageError(f"{what} must be 3 numbers, got {v!r}") from None
    if len(items) != 3:
        raise MessageError(f"{what} must be 3 numbers, got {len(items)}")
    return (_finite(what, items[0]), _finite(what, items[1]), _finite(what, items[2]))


def _within(what: str, x: float, limit: float) -> float:
    if not abs(x) <= limit:
        raise MessageError(f"{what} = {x!r} is beyond the plausible {limit:g}")
    return x


def _vec_within(what: str, v: tuple[float, float, float], limit: float, norm: bool = False):
    if norm:
        _within(f"|{what}|", math.sqrt(sum(c * c for c in v)), limit)
    else:
        for c in v:
            _within(what, c, limit)
    return v


def _plausible_trajectory(traj: Trajectory) -> None:
    _within("trajectory t0_s", traj.t0_s, TIME_MAX_S)
    _vec_within("trajectory pos0_ned_m", tuple(float(c) for c in traj.pos0_ned_m), POS_MAX_M)
    for what, x, lim in (("v0_tau_mps", traj.v0_tau_mps, SPEED_MAX_MPS), ("v0_nu_mps", traj.v0_nu_mps, SPEED_MAX_MPS),
                         ("a_max_mps2", traj.limits.a_max_mps2, ACC_MAX_MPS2),
                         ("a_vert_max_mps2", traj.limits.a_vert_max_mps2, ACC_MAX_MPS2)):
        if x is not None:
            _within(f"trajectory {what}", float(x), lim)
    for i, e in enumerate(traj.elements):
        _within(f"element {i} v_tau_mps", float(e.v_tau_mps), SPEED_MAX_MPS)
        _within(f"element {i} v_nu_mps", float(e.v_nu_mps), SPEED_MAX_MPS)
        _within(f"element {i} omega_radps", float(e.omega_radps), YAW_RATE_MAX_RADPS)
        _within(f"element {i} duration_s", float(e.duration_s), ELEMENT_MAX_S)


def _enum(what: str, cls: type[enum.Enum], x: object):
    if isinstance(x, cls):
        return x
    raise MessageError(f"{what} must be a {cls.__name__}, got {x!r}")


def _set(obj, **vals):
    # frozen dataclasses: normalise fields once in __post_init__
    for k, v in vals.items():
        object.__setattr__(obj, k, v)


def _envelope(kind: MsgKind, name: str, pub_seq: int) -> bytes:
    raw = name.encode("ascii")
    return _ENVELOPE.pack(MAGIC, VERSION, int(kind), _check_seq("pub_seq", pub_seq), len(raw)) + raw


def _check_seq(what: str, x: object) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or not 0 <= x <= _U32_MAX:
        raise MessageError(f"{what} must be an integer in 0..{_U32_MAX}, got {x!r}")
    return x


def _open_envelope(b: object, expect: MsgKind | None = None) -> tuple[MsgKind, str, memoryview]:
    kind, name, _, body = _open_envelope_seq(b, expect)
    return kind, name, body


def _open_envelope_seq(b: object, expect: MsgKind | None = None) -> tuple[MsgKind, str, int, memoryview]:
    if not isinstance(b, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload must be bytes, got {type(b).__name__}")
    mv = memoryview(b).cast("B") if isinstance(b, memoryview) else memoryview(bytes(b))
    if len(mv) < _ENVELOPE.size:
        raise MessageError(f"payload too short ({len(mv)} bytes)")
    if bytes(mv[:2]) == MAGIC and mv[2] != VERSION:  # before the size check: v1 envelopes are shorter
        raise MessageError(f"message version {mv[2]} unsupported (this build reads version {VERSION})")
    magic, ver, kind_code, pub_seq, n = _ENVELOPE.unpack_from(mv, 0)
    if magic != MAGIC:
        raise MessageError(f"not a formation message (magic {bytes(magic)!r})")
    if ver != VERSION:
        raise MessageError(f"message version {ver} unsupported (this build reads version {VERSION})")
    try:
        kind = MsgKind(kind_code)
    except ValueError:
        raise MessageError(f"unknown message kind {kind_code}") from None
    if expect is not None and kind is not expect:
        raise MessageError(f"expected a {expect.name.lower()} message, got {kind.name.lower()}")
    end = _ENVELOPE.size + n
    if len(mv) < end:
        raise MessageError("payload ends inside the vehicle name")
    try:
        name = bytes(mv[_ENVELOPE.size:end]).decode("ascii")
    except UnicodeDecodeError:
        raise MessageError("vehicle name is not ASCII") from None
    return kind, check_name(name), pub_seq, mv[end:]


def _code(what: str, table: tuple, code: int):
    if code >= len(table):
        raise MessageError(f"unknown {what} code {code}")
    return table[code]


# ----------------------------------------------------------------------------------------------------
# messages


@dataclass(frozen=True)
class StateMsg:
    """A vehicle's latest state, published at >= 10 Hz on ``formation/<fleet>/<vehicle>/state``.

    Attributes
    ----------
    vehicle : str
        Sender's name (1-32 of ``[A-Za-z0-9_-]``).
    t_s : float
        Vehicle time of the measurement, unix seconds (shared clock, see ARCHITECTURE "Frames and time").
    pos_ned_m : tuple of 3 floats
        Position in the shared world NED frame (home offset already added), m.
    vel_ned_mps : tuple of 3 floats
        Velocity, world NED, m/s.
    yaw_rad : float
        Yaw, rad (0 north, +pi/2 east).
    role : Role
    mode : FlightMode
        The autopilot's mode.
    armed : bool
    phase : Phase
        The companion service's phase.
    v : int
        Format version (always ``VERSION`` for messages built here).
    pub_seq : int
        Publication sequence number (envelope; stamped by the bus, 0 = not stamped).
    """

    vehicle: str
    t_s: float
    pos_ned_m: tuple[float, float, float]
    vel_ned_mps: tuple[float, float, float]
    yaw_rad: float
    role: Role
    mode: FlightMode
    armed: bool
    phase: Phase
    v: int = VERSION
    pub_seq: int = field(default=0, compare=False)

    def __post_init__(self):
        check_name(self.vehicle)
        _check_seq("pub_seq", self.pub_seq)
        if not isinstance(self.armed, bool):
            raise MessageError(f"armed must be a bool, got {self.armed!r}")
        _enum("role", Role, self.role)
        _enum("mode", FlightMode, self.mode)
        _enum("phase", Phase, self.phase)
        if self.v != VERSION:
            raise MessageError(f"version {self.v} cannot be built (this build writes {VERSION})")
        _set(self, t_s=_within("t_s", _finite("t_s", self.t_s), TIME_MAX_S),
             pos_ned_m=_vec_within("pos_ned_m", _vec3("pos_ned_m", self.pos_ned_m), POS_MAX_M),
             vel_ned_mps=_vec_within("vel_ned_mps", _vec3("vel_ned_mps", self.vel_ned_mps), SPEED_MAX_MPS, norm=True),
             yaw_rad=_finite("yaw_rad", self.yaw_rad))

    def encode(self, pub_seq: int | None = None) -> bytes:
        """The payload; ``pub_seq`` (default ``self.pub_seq``) goes into the envelope."""
        return _envelope(MsgKind.STATE, self.vehicle, self.pub_seq if pub_seq is None else pub_seq) + _STATE_BODY.pack(
            self.t_s, *self.pos_ned_m, *self.vel_ned_mps, self.yaw_rad, _ROLE_CODES.index(self.role),
            _MODE_CODES.index(self.mode), int(self.armed), _PHASE_CODES.index(self.phase))

    @staticmethod
    def decode(b: bytes) -> "StateMsg":
        """Decode ``encode()``'s bytes; raises ``MessageError`` on anything malformed."""
        _, name, pub_seq, body = _open_envelope_seq(b, MsgKind.STATE)
        if len(body) != _STATE_BODY.size:
            raise MessageError(f"state body must be {_STATE_BODY.size} bytes, got {len(body)}")
        t, x, y, z, vx, vy, vz, yaw, role, mode, armed, phase = _STATE_BODY.unpack_from(body, 0)
        if armed > 1:
            raise MessageError(f"armed flag {armed} is not 0/1")
        return StateMsg(name, t, (x, y, z), (vx, vy, vz), yaw, _code("role", _ROLE_CODES, role),
                        _code("mode", _MODE_CODES, mode), bool(armed), _code("phase", _PHASE_CODES, phase),
                        pub_seq=pub_seq)


@dataclass(frozen=True)
class PlanMsg:
    """A vehicle's current plan, published after every re-plan on ``formation/<fleet>/<vehicle>/plan``.

    Attributes
    ----------
    vehicle : str
    t_s : float
        Vehicle time at which the plan was made, unix seconds.
    seq : int
        Plan number (0 .. 2**32-1), increasing per sender with every new plan (a plan may be re-sent
        with the same number; ``pub_seq`` orders publications).
    trajectory_bytes : bytes
        ``Trajectory.to_bytes()``; ``t0_s`` inside is absolute vehicle time. Validated on construction.
    trajectory : Trajectory
        The decoded trajectory (derived, not compared).
    """

    vehicle: str
    t_s: float
    seq: int
    trajectory_bytes: bytes
    v: int = VERSION
    trajectory: Trajectory = field(init=False, repr=False, compare=False)
    pub_seq: int = field(default=0, compare=False)

    def __post_init__(self):
        check_name(self.vehicle)
        _check_seq("pub_seq", self.pub_seq)
        if isinstance(self.seq, bool) or not isinstance(self.seq, int) or not 0 <= self.seq <= _U32_MAX:
            raise MessageError(f"seq must be an integer in 0..{_U32_MAX}, got {self.seq!r}")
        if self.v != VERSION:
            raise MessageError(f"version {self.v} cannot be built (this build writes {VERSION})")
        if not isinstance(self.trajectory_bytes, (bytes, bytearray, memoryview)):
            raise MessageError("trajectory_bytes must be bytes")
        raw = bytes(self.trajectory_bytes)
        if len(raw) > _TRAJ_MAX_BYTES:
            raise MessageError(f"plan trajectory of {len(raw)} bytes exceeds {PLAN_MAX_ELEMENTS} elements")
        try:
            traj = Trajectory.from_bytes(raw)
        except Exception as exc:  # noqa: BLE001 - any failure of foreign bytes is a malformed message
            raise MessageError(f"bad trajectory: {exc}") from None
        if not traj.elements:
            raise MessageError("plan trajectory has no elements")
        _plausible_trajectory(traj)
        _set(self, t_s=_within("t_s", _finite("t_s", self.t_s), TIME_MAX_S), trajectory_bytes=raw, trajectory=traj)

    @staticmethod
    def from_trajectory(vehicle: str, t_s: float, seq: int, trajectory: Trajectory) -> "PlanMsg":
        """Build from a ``Trajectory`` (serialises it)."""
        return PlanMsg(vehicle, t_s, seq, trajectory.to_bytes())

    def encode(self, pub_seq: int | None = None) -> bytes:
        """The payload; ``pub_seq`` (default ``self.pub_seq``) goes into the envelope."""
        return (_envelope(MsgKind.PLAN, self.vehicle, self.pub_seq if pub_seq is None else pub_seq)
                + _PLAN_BODY.pack(self.t_s, self.seq, len(self.trajectory_bytes)) + self.trajectory_bytes)

    @staticmethod
    def decode(b: bytes) -> "PlanMsg":
        """Decode ``encode()``'s bytes; raises ``MessageError`` on anything malformed."""
        _, name, pub_seq, body = _open_envelope_seq(b, MsgKind.PLAN)
        if len(body) < _PLAN_BODY.size:
            raise MessageError("plan body too short")
        t, seq, n = _PLAN_BODY.unpack_from(body, 0)
        if n > _TRAJ_MAX_BYTES:
            raise MessageError(f"plan trajectory of {n} bytes exceeds {PLAN_MAX_ELEMENTS} elements")
        if len(body) != _PLAN_BODY.size + n:
            raise MessageError(f"plan trajectory length {n} does not match the payload")
        return PlanMsg(name, t, seq, bytes(body[_PLAN_BODY.size:]), pub_seq=pub_seq)


@dataclass(frozen=True)
class StatusMsg:
    """Health of a vehicle's companion, published at 1-2 Hz on ``formation/<fleet>/<vehicle>/status``.

    Attributes
    ----------
    vehicle : str
    t_s : float
        Vehicle time, unix seconds.
    phase : Phase
    failsafe : Failsafe
        The failsafe in force (``NONE`` normally).
    solve_ms : float or None
        Wall time of the last planner/MPC solve, ms (>= 0); None before the first.
    solve_status : SolveStatus or None
        Status of the last solve; None before the first.
    link_age_s : float or None
        Time since the last autopilot message, s (>= 0); None if never heard.
    setpoint_rate_hz : float
        Measured setpoint stream rate over the last second, Hz (>= 0).
    overruns : int
        Streamer deadline overruns since start (>= 0).
    detail : str
        Free text for humans (<= 200 characters), e.g. why a failsafe started.
    drops : tuple of (str, int)
        Input this vehicle dropped since start, by reason (sorted; e.g. ``("zenoh_replayed", 3)``): at
        most 32 reasons of ``[a-z0-9_]``, counts >= 0. A mapping is accepted and sorted.
    pub_seq : int
        Publication sequence number (envelope; stamped by the bus).
    loss_action : LossAction
        What the vehicle's autopilot does if this companion's setpoints stop (its offboard-loss failsafe,
        read from the autopilot): peers model the vehicle by it when it goes silent.
    return_alt_m : float or None
        With ``RETURN``: its return altitude above its home, m (>= 0).
    home_ned_m : tuple of 3 floats or None
        With ``RETURN``: its home, world NED m.
    loss_after_s : float or None
        How long after this companion's setpoints (ArduPilot: heartbeats) stop the autopilot's failsafe
        engages, s (PX4 ``COM_OF_LOSS_T``, ArduPilot ``FS_GCS_TIMEOUT``; read from the autopilot); None:
        unknown (peers then assume ``LostLimits.keep_s``).
    """

    vehicle: str
    t_s: float
    phase: Phase
    failsafe: Failsafe = Failsafe.NONE
    solve_ms: float | None = None
    solve_status: SolveStatus | None = None
    link_age_s: float | None = None
    setpoint_rate_hz: float = 0.0
    overruns: int = 0
    detail: str = ""
    loss_action: LossAction = LossAction.UNKNOWN
    return_alt_m: float | None = None
    home_ned_m: tuple[float, float, float] | None = None
    v: int = VERSION
    drops: tuple[tuple[str, int], ...] = ()
    loss_after_s: float | None = None
    pub_seq: int = field(default=0, compare=False)

    def __post_init__(self):
        check_name(self.vehicle)
        _check_seq("pub_seq", self.pub_seq)
        _set(self, drops=_drops(self.drops))
        _enum("phase", Phase, self.phase)
        _enum("failsafe", Failsafe, self.failsafe)
        if self.solve_status is not None:
            _enum("solve_status", SolveStatus, self.solve_status)
        if self.v != VERSION:
            raise MessageError(f"version {self.v} cannot be built (this build writes {VERSION})")
        if isinstance(self.overruns, bool) or not isinstance(self.overruns, int) or self.overruns < 0:
            raise MessageError(f"overruns must be an integer >= 0, got {self.overruns!r}")
        if not isinstance(self.detail, str) or len(self.detail) > 200:
            raise MessageError("detail must be a string of at most 200 characters")
        _enum("loss_action", LossAction, self.loss_action)
        if self.return_alt_m is not None and not _finite("return_alt_m", self.return_alt_m) >= 0:
            raise MessageError(f"return_alt_m must be >= 0, got {self.return_alt_m!r}")
        if self.return_alt_m is not None:
            _within("return_alt_m", float(self.return_alt_m), POS_MAX_M)
        if self.home_ned_m is not None:
            _set(self, home_ned_m=_vec_within("home_ned_m", _vec3("home_ned_m", self.home_ned_m), POS_MAX_M))
        if self.return_alt_m is not None:
            _set(self, return_alt_m=float(self.return_alt_m))
        if self.loss_after_s is not None:
            x = _within("loss_after_s", _finite("loss_after_s", self.loss_after_s), LOSS_AFTER_MAX_S)
            if x < 0:
                raise MessageError(f"loss_after_s must be >= 0, got {x}")
            _set(self, loss_after_s=float(x))
        vals = {"t_s": _within("t_s", _finite("t_s", self.t_s), TIME_MAX_S),
                "setpoint_rate_hz": _finite("setpoint_rate_hz", self.setpoint_rate_hz)}
        for k in ("solve_ms", "link_age_s"):
            x = getattr(self, k)
            vals[k] = None if x is None else _finite(k, x)
        for k in ("solve_ms", "link_age_s", "setpoint_rate_hz"):
            if vals[k] is not None and vals[k] < 0:
                raise MessageError(f"{k} must be >= 0, got {vals[k]}")
        _set(self, **vals)

    @property
    def drops_dict(self) -> dict[str, int]:
        return dict(self.drops)

    def encode(self, pub_seq: int | None = None) -> bytes:
        """The payload; ``pub_seq`` (default ``self.pub_seq``) goes into the envelope."""
        doc = {}
        for f in fields(self):
            if f.name in ("vehicle", "v", "pub_seq"):
                continue
            x = getattr(self, f.name)
            doc[f.name] = x.value if isinstance(x, enum.Enum) else dict(x) if f.name == "drops" else x
        body = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
        if len(body) > STATUS_JSON_MAX_BYTES:
            raise MessageError(f"status JSON {len(body)} bytes exceeds {STATUS_JSON_MAX_BYTES}")
        return _envelope(MsgKind.STATUS, self.vehicle, self.pub_seq if pub_seq is None else pub_seq) + body

    @staticmethod
    def decode(b: bytes) -> "StatusMsg":
        """Decode ``encode()``'s bytes; raises ``MessageError`` on anything malformed."""
        _, name, pub_seq, body = _open_envelope_seq(b, MsgKind.STATUS)
        if len(body) > STATUS_JSON_MAX_BYTES:
            raise MessageError("status JSON too long")
        try:
            doc = json.loads(bytes(body).decode("utf-8"), parse_constant=_reject_constant)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise MessageError(f"status body is not JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise MessageError("status body must be a JSON object")
        allowed = {f.name for f in fields(StatusMsg)} - {"vehicle", "v", "pub_seq"}
        unknown = set(doc) - allowed
        if unknown:
            raise MessageError(f"unknown status fields {sorted(unknown)}")
        kw = dict(doc)
        for k, cls in (("phase", Phase), ("failsafe", Failsafe), ("solve_status", SolveStatus),
                       ("loss_action", LossAction)):
            if k in kw and kw[k] is not None:
                try:
                    kw[k] = cls(kw[k])
                except (ValueError, TypeError):
                    raise MessageError(f"unknown {k} {kw[k]!r}") from None
        if "phase" not in kw or "t_s" not in kw:
            raise MessageError("status needs t_s and phase")
        try:
            return StatusMsg(name, **kw, pub_seq=pub_seq)
        except TypeError as exc:  # e.g. a JSON value of the wrong type that the checks let through
            raise MessageError(f"bad status fields ({exc})") from None


_DROP_REASON_RE = re.compile(r"[a-z0-9_]{1,40}")
DROPS_MAX_REASONS = 32


def _drops(d: object) -> tuple[tuple[str, int], ...]:
    items = d.items() if isinstance(d, dict) else d
    try:
        pairs = [tuple(p) for p in items]  # type: ignore[union-attr]
    except TypeError:
        raise MessageError(f"drops must map reasons to counts, got {d!r}") from None
    if len(pairs) > DROPS_MAX_REASONS:
        raise MessageError(f"drops has {len(pairs)} reasons (at most {DROPS_MAX_REASONS})")
    out = {}
    for p in pairs:
        if len(p) != 2:
            raise MessageError(f"drops must map reasons to counts, got {p!r}")
        k, n = p
        if not isinstance(k, str) or not _DROP_REASON_RE.fullmatch(k):
            raise MessageError(f"drop reason {k!r} must be 1-40 characters of a-z 0-9 _")
        if isinstance(n, bool) or not isinstance(n, int) or n < 0 or n > 2**63:
            raise MessageError(f"drop count of {k} must be an integer >= 0, got {n!r}")
        out[k] = n
    return tuple(sorted(out.items()))


def _reject_constant(c: str):
    raise MessageError(f"non-finite number {c} in status JSON")


Message = StateMsg | PlanMsg | StatusMsg
_DECODERS = {MsgKind.STATE: StateMsg.decode, MsgKind.PLAN: PlanMsg.decode, MsgKind.STATUS: StatusMsg.decode}


def decode(b: bytes) -> Message:
    """Decode any of the three messages by its envelope kind; raises ``MessageError``."""
    kind, _, _ = _open_envelope(b)
    return _DECODERS[kind](b)


def peek_kind(b: bytes) -> tuple[MsgKind, str]:
    """Kind and sender name from the envelope only (cheap); raises ``MessageError``."""
    kind, name, _ = _open_envelope(b)
    return kind, name
