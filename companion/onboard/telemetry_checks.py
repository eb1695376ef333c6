"""Plausibility checks on what the autopilot sends (pure code: local times are arguments).

Every telemetry field the companion uses passes through here before it is stored, so that a NaN, an
infinity or a physically impossible value can never reach the planner, the setpoint maths or a Zenoh
payload. A rejected message is dropped whole and its reason counted (``rx_range_<reason>`` in the
link's stats); nothing here raises on bad input.

Usage::

    limits = TelemetryLimits()
    reason = check_local_position(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, limits)
    if reason is not None:
        stats[f"rx_range_{reason}"] += 1     # drop the message

    guard = TimeBootGuard(TimeGuardSettings())
    verdict = guard.check(time_boot_s, local_s, is_heartbeat=False)
    # TimeVerdict.OK / REBOOT: use the message; BACKWARDS / JUMP_FORWARD / REBOOT_CANDIDATE: drop it

The limits and the reboot rule are documented in docs/MAVLINK_SECURITY.md.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TelemetryLimits:
    """What a multirotor's telemetry may plausibly say.

    Attributes
    ----------
    pos_max_m : float
        Largest local position component (|x|, |y|, |z| from the EKF origin), m (default 10 km).
    speed_max_mps : float
        Largest velocity norm, m/s (default 100).
    rate_max_radps : float
        Largest body rate component, rad/s (default 35, a 2000 deg/s gyro's range).
    quat_norm_tol : float
        Allowed deviation of the attitude quaternion's norm from 1 (float32 on the wire; default 0.01).
    alt_amsl_min_m, alt_amsl_max_m : float
        Plausible altitudes above mean sea level, m (HOME_POSITION, GLOBAL_POSITION_INT).
    unix_min_s, unix_max_s : float
        Plausible SYSTEM_TIME unix times (2015 .. 2100).
    """

    pos_max_m: float = 10_000.0
    speed_max_mps: float = 100.0
    rate_max_radps: float = 35.0
    quat_norm_tol: float = 0.01
    alt_amsl_min_m: float = -500.0
    alt_amsl_max_m: float = 10_000.0
    unix_min_s: float = 1_420_070_400.0     # 2015-01-01
    unix_max_s: float = 4_102_444_800.0     # 2100-01-01


def _finite(*xs) -> bool:
    try:
        return all(math.isfinite(float(x)) for x in xs)
    except (TypeError, ValueError):
        return False


def check_local_position(x, y, z, vx, vy, vz, lim: TelemetryLimits) -> str | None:
    """LOCAL_POSITION_NED: None when plausible, else the reason (``nonfinite``, ``position``, ``speed``)."""
    if not _finite(x, y, z, vx, vy, vz):
        return "nonfinite"
    if max(abs(x), abs(y), abs(z)) > lim.pos_max_m:
        return "position"
    if math.hypot(vx, vy, vz) > lim.speed_max_mps:
        return "speed"
    return None


def check_attitude(q_wxyz, rates_radps, lim: TelemetryLimits) -> str | None:
    """ATTITUDE_QUATERNION: None when plausible, else ``nonfinite``, ``quaternion`` or ``rates``."""
    if not _finite(*q_wxyz, *rates_radps):
        return "nonfinite"
    if abs(math.hypot(*(float(c) for c in q_wxyz)) - 1.0) > lim.quat_norm_tol:
        return "quaternion"
    if max(abs(float(r)) for r in rates_radps) > lim.rate_max_radps:
        return "rates"
    return None


def check_altitude_amsl(alt_m, lim: TelemetryLimits) -> str | None:
    """An altitude above mean sea level (m): None when plausible, else ``nonfinite`` or ``altitude``."""
    if not _finite(alt_m):
        return "nonfinite"
    if not lim.alt_amsl_min_m <= alt_m <= lim.alt_amsl_max_m:
        return "altitude"
    return None


def check_unix_time(unix_s, lim: TelemetryLimits) -> str | None:
    """SYSTEM_TIME's unix time (s): None when plausible, else ``nonfinite`` or ``unix_time``."""
    if not _finite(unix_s):
        return "nonfinite"
    if not lim.unix_min_s <= unix_s <= lim.unix_max_s:
        return "unix_time"
    return None


def check_param_value(value) -> str | None:
    """PARAM_VALUE: None when finite, else ``nonfinite``."""
    return None if _finite(value) else "nonfinite"


# --------------------------------------------------------------------------------------------------
# time_boot_ms: jumps rejected, reboots recognised
# --------------------------------------------------------------------------------------------------
class TimeVerdict(enum.Enum):
    OK = "ok"
    BACKWARDS = "backwards"                  # older than the last accepted time beyond the reorder slack
    JUMP_FORWARD = "jump_forward"            # further ahead than the local time elapsed allows
    REBOOT_CANDIDATE = "reboot_candidate"    # near zero: could be a reboot, not confirmed yet
    REBOOT = "reboot"                        # reboot confirmed: the caller resets what depends on boot time


@dataclass(frozen=True)
class TimeGuardSettings:
    """Attributes
    ----------
    reorder_slack_s : float
        A message may be this much older than the newest accepted (UDP reordering, several streams).
    max_rate : float
        Fastest plausible vehicle-time rate (simulator speed-up); a forward step larger than
        ``max_rate * local elapsed + jump_slack_s`` is a jump.
    jump_slack_s : float
        Allowance on top of that (bursts after a stall).
    reboot_boot_max_s : float
        A time_boot below this after a larger one may be a reboot.
    reboot_confirm_n : int
        Consecutive, mutually consistent near-zero times (one of them in a HEARTBEAT) that confirm it.
    reboot_confirm_s : float
        ... spread over at least this much local time, with no plausible frame of the old boot among
        them: a burst of forged frames between two genuine ones never confirms a reboot (a fuzzed burst
        of 137 datagrams in 0.9 s from the autopilot's address did, and the genuine telemetry was then
        dropped as jumps until the guard caught up), while a rebooted autopilot, whose old stream has
        stopped, is recognised this much later.
    """

    reorder_slack_s: float = 0.5
    max_rate: float = 20.0
    jump_slack_s: float = 2.0
    reboot_boot_max_s: float = 60.0
    reboot_confirm_n: int = 5
    reboot_confirm_s: float = 0.5


class TimeBootGuard:
    """Accepts time_boot values that advance plausibly with local time; recognises a reboot.

    A reboot is believed only from a pattern a single forged frame cannot make: ``reboot_confirm_n``
    consecutive messages whose time_boot is near zero, advancing consistently with local time, with a
    HEARTBEAT among them. Until then such messages are dropped (``REBOOT_CANDIDATE``).
    """

    def __init__(self, settings: TimeGuardSettings | None = None):
        self.s = settings if settings is not None else TimeGuardSettings()
        self._last: tuple[float, float] | None = None    # (local, time_boot) of the newest accepted
        self._cand: list[tuple[float, float]] = []
        self._cand_hb = False
        self.reboots = 0

    def _plausible_step(self, prev: tuple[float, float], local_s: float, tb_s: float) -> TimeVerdict:
        l0, t0 = prev
        if tb_s < t0 - self.s.reorder_slack_s:
            return TimeVerdict.BACKWARDS
        if tb_s - t0 > self.s.max_rate * max(0.0, local_s - l0) + self.s.jump_slack_s:
            return TimeVerdict.JUMP_FORWARD
        return TimeVerdict.OK

    def check(self, time_boot_s: float, local_s: float, is_heartbeat: bool = False) -> TimeVerdict:
        """Judge one message's time_boot (s) received at local monotonic ``local_s``."""
        if not (_finite(time_boot_s, local_s) and time_boot_s >= 0.0):
            return TimeVerdict.BACKWARDS
        if self._last is None:
            self._last = (local_s, time_boot_s)
            return TimeVerdict.OK
        v = self._plausible_step(self._last, local_s, time_boot_s)
        if v is TimeVerdict.OK:
            self._cand.clear()
            self._cand_hb = False
            if time_boot_s > self._last[1]:
                self._last = (local_s, time_boot_s)
            return v
        if v is TimeVerdict.BACKWARDS and time_boot_s < self.s.reboot_boot_max_s:
            if self._cand and self._plausible_step(self._cand[-1], local_s, time_boot_s) is not TimeVerdict.OK:
                self._cand.clear()
                self._cand_hb = False
            self._cand.append((local_s, max(time_boot_s, self._cand[-1][1] if self._cand else time_boot_s)))
            self._cand_hb = self._cand_hb or is_heartbeat
            if (len(self._cand) >= self.s.reboot_confirm_n and self._cand_hb
                    and self._cand[-1][0] - self._cand[0][0] >= self.s.reboot_confirm_s):
                self._last = self._cand[-1]
                self._cand.clear()
                self._cand_hb = False
                self.reboots += 1
                return TimeVerdict.REBOOT
            return TimeVerdict.REBOOT_CANDIDATE
        return v

    def heartbeat(self) -> None:
        """A HEARTBEAT arrived (it has no time field): counts toward confirming a pending reboot."""
        if self._cand:
            self._cand_hb = True
