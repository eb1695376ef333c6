"""Pre-flight audit of the autopilot's own failsafe (pure code: parameters in, verdicts out).

When the companion goes silent (process killed, link cut, streamer stopped) the autopilot alone decides
what the vehicle does. Before it takes control the companion reads the parameters that decide it and
refuses (the service exits 2) unless they give an action the fleet config allows
(``failsafe.offboard_loss_actions``, default land or hold) within bounded times:

PX4
    ``COM_OBL_RC_ACT`` (offboard loss action; without RC 0-3 end in Return, 4 Land, 5 Hold, 6 Terminate,
    7 Disarm), ``COM_OF_LOSS_T`` (s of setpoint silence before it acts), ``RTL_RETURN_ALT`` (m above home).
ArduPilot (ArduCopter)
    ``FS_GCS_ENABLE`` (0 off, 1/2/3/4/6 a kind of return, 5 Land, 7 Brake = hold), ``FS_GCS_TIMEOUT`` (s
    of heartbeat silence), ``MAV_GCS_SYSID`` (whose heartbeats count: must be the companion's system id),
    ``GUID_TIMEOUT`` (s the last setpoint is flown before it levels), ``RTL_ALT`` (cm above home),
    ``FS_OPTIONS`` (bit 4, 16, the ArduCopter default: the GCS failsafe does nothing while the vehicle is in
    a pilot-controlled mode such as BRAKE or LOITER; refused, because the companion leaves control through
    BRAKE and a companion killed then would leave the vehicle hovering there for good).

A return is accepted only when the return altitude clears every obstacle top and the formation's
altitude band by ``return_clearance_m`` (``required_return_alt_m``). ``fixes`` gives the parameter values
that would make a config pass (used with ``failsafe.set_autopilot_params = true``).

Use::

    reading = read_failsafe("px4", params)                 # what the autopilot will do
    problems = audit(reading, allowed, limits, required_return_alt_m, source_system)
    if problems: refuse with "; ".join(p.message for p in problems)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

from companion.onboard.config import OffboardLossAction

PX4_OBL_ACTION = {0: OffboardLossAction.RETURN, 1: OffboardLossAction.RETURN, 2: OffboardLossAction.RETURN,
                  3: OffboardLossAction.RETURN, 4: OffboardLossAction.LAND, 5: OffboardLossAction.HOLD,
                  6: OffboardLossAction.OTHER, 7: OffboardLossAction.OTHER}
PX4_OBL_VALUE = {OffboardLossAction.RETURN: 3, OffboardLossAction.LAND: 4, OffboardLossAction.HOLD: 5}
ARDU_GCS_ACTION = {0: OffboardLossAction.NONE, 1: OffboardLossAction.RETURN, 2: OffboardLossAction.RETURN,
                   3: OffboardLossAction.RETURN, 4: OffboardLossAction.RETURN, 5: OffboardLossAction.LAND,
                   6: OffboardLossAction.RETURN, 7: OffboardLossAction.HOLD}
ARDU_GCS_VALUE = {OffboardLossAction.RETURN: 1, OffboardLossAction.LAND: 5, OffboardLossAction.HOLD: 7}
#: ArduCopter FS_OPTIONS bit 4: "continue if in pilot controlled modes on GCS failsafe"
ARDU_FS_CONTINUE_PILOT_CONTROL = 16


@dataclass(frozen=True)
class FailsafeReading:
    """What the autopilot will do when the companion goes silent, as read from its parameters.

    Attributes
    ----------
    autopilot : str
        ``"px4"`` | ``"ardupilot"``.
    action : OffboardLossAction
    action_param : str
        The parameter that sets it, and ``action_value`` its value.
    action_value : float
    setpoint_timeout_param : str
        PX4 COM_OF_LOSS_T / ArduPilot GUID_TIMEOUT, and ``setpoint_timeout_s`` its value (NaN unknown).
    setpoint_timeout_s : float
    gcs_timeout_s : float or None
        ArduPilot FS_GCS_TIMEOUT, s (None on PX4).
    gcs_sysid : int or None
        ArduPilot MAV_GCS_SYSID (None on PX4).
    return_alt_param : str
    return_alt_m : float or None
        Return altitude above home, m (None: not read).
    missing : tuple of str
        Parameters that could not be read.
    fs_options : int or None
        ArduPilot FS_OPTIONS bitmask (None on PX4 or unread).
    """

    autopilot: str
    action: OffboardLossAction
    action_param: str
    action_value: float
    setpoint_timeout_param: str
    setpoint_timeout_s: float
    gcs_timeout_s: float | None
    gcs_sysid: int | None
    return_alt_param: str
    return_alt_m: float | None
    missing: tuple[str, ...] = ()
    fs_options: int | None = None

    def describe(self) -> str:
        """One log line stating the real action (never a guess)."""
        ret = "" if self.action is not OffboardLossAction.RETURN or self.return_alt_m is None else \
            f" at {self.return_alt_m:.1f} m above home ({self.return_alt_param})"
        gcs = "" if self.gcs_timeout_s is None else \
            f", heartbeat loss after FS_GCS_TIMEOUT {self.gcs_timeout_s:g} s (MAV_GCS_SYSID {self.gcs_sysid})"
        return (f"{self.autopilot} failsafe when the companion goes silent: {self.action.value}{ret} "
                f"({self.action_param} = {self.action_value:g}) after {self.setpoint_timeout_param} "
                f"{self.setpoint_timeout_s:g} s of no setpoints{gcs}")


def read_failsafe(autopilot: str, params: Mapping[str, float]) -> FailsafeReading:
    """Interpret the failsafe parameters of ``autopilot`` (missing ones listed in ``missing``)."""
    def get(n):
        v = params.get(n)
        return None if v is None or not math.isfinite(float(v)) else float(v)

    if autopilot == "px4":
        names = ("COM_OBL_RC_ACT", "COM_OF_LOSS_T", "RTL_RETURN_ALT")
        act = get("COM_OBL_RC_ACT")
        action = PX4_OBL_ACTION.get(int(act), OffboardLossAction.OTHER) if act is not None else OffboardLossAction.OTHER
        to = get("COM_OF_LOSS_T")
        return FailsafeReading("px4", action, "COM_OBL_RC_ACT", math.nan if act is None else act, "COM_OF_LOSS_T",
                               math.nan if to is None else to, None, None, "RTL_RETURN_ALT", get("RTL_RETURN_ALT"),
                               tuple(n for n in names if get(n) is None))
    if autopilot == "ardupilot":
        names = ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "MAV_GCS_SYSID", "GUID_TIMEOUT", "RTL_ALT", "FS_OPTIONS")
        act = get("FS_GCS_ENABLE")
        action = ARDU_GCS_ACTION.get(int(act), OffboardLossAction.OTHER) if act is not None else OffboardLossAction.OTHER
        to = get("GUID_TIMEOUT")
        rtl = get("RTL_ALT")
        sysid = get("MAV_GCS_SYSID")
        opts = get("FS_OPTIONS")
        return FailsafeReading("ardupilot", action, "FS_GCS_ENABLE", math.nan if act is None else act, "GUID_TIMEOUT",
                               math.nan if to is None else to, get("FS_GCS_TIMEOUT"),
                               None if sysid is None else int(sysid), "RTL_ALT", None if rtl is None else rtl / 100.0,
                               tuple(n for n in names if get(n) is None), None if opts is None else int(opts))
    raise ValueError(f"unknown autopilot {autopilot!r}")


@dataclass(frozen=True)
class AuditLimits:
    """Bounds from the fleet config (``[failsafe]``)."""

    allowed: tuple[OffboardLossAction, ...] = (OffboardLossAction.LAND, OffboardLossAction.HOLD)
    setpoint_loss_max_s: float = 3.0
    gcs_loss_max_s: float = 5.0


@dataclass(frozen=True)
class Problem:
    """One refused setting: the parameter, its value, why, and the fix."""

    param: str
    value: float | None
    problem: str
    fix: str

    @property
    def message(self) -> str:
        val = "unreadable" if self.value is None or (isinstance(self.value, float) and math.isnan(self.value)) \
            else f"{self.value:g}"
        return f"{self.param} = {val}: {self.problem}; fix: {self.fix}"


def audit(r: FailsafeReading, limits: AuditLimits, required_return_alt_m: float,
          source_system: int) -> list[Problem]:
    """Every way the autopilot's failsafe disagrees with the fleet config (empty: acceptable)."""
    out: list[Problem] = []
    allowed = limits.allowed
    names = " or ".join(a.value for a in allowed)
    values = (PX4_OBL_VALUE if r.autopilot == "px4" else ARDU_GCS_VALUE)
    want = " or ".join(f"{values[a]} ({a.value})" for a in allowed)
    for n in r.missing:
        if n == r.return_alt_param and r.action is not OffboardLossAction.RETURN:
            continue
        out.append(Problem(n, None, "could not be read: the failsafe cannot be checked",
                           "check the autopilot firmware (this parameter name is required) and the link"))
    if r.action_param not in r.missing and r.action not in allowed:
        out.append(Problem(r.action_param, r.action_value,
                           f"means {r.action.value} when the companion goes silent; the fleet allows {names}",
                           f"set {r.action_param} = {want}, or allow it in failsafe.offboard_loss_actions"))
    if r.action is OffboardLossAction.RETURN and r.action in allowed and r.return_alt_m is not None \
            and r.return_alt_m < required_return_alt_m:
        out.append(Problem(r.return_alt_param, r.return_alt_m * (100.0 if r.autopilot == "ardupilot" else 1.0),
                           f"returns at {r.return_alt_m:.1f} m above home, below the {required_return_alt_m:.1f} m "
                           "that clear every obstacle and the formation's altitude band",
                           f"set {r.return_alt_param} >= {required_return_alt_m * (100 if r.autopilot == 'ardupilot' else 1):.0f}"
                           f"{' (cm)' if r.autopilot == 'ardupilot' else ' (m)'} or use land/hold"))
    if r.setpoint_timeout_param not in r.missing and not (0.0 < r.setpoint_timeout_s <= limits.setpoint_loss_max_s):
        out.append(Problem(r.setpoint_timeout_param, r.setpoint_timeout_s,
                           f"the vehicle would fly its last setpoint for {r.setpoint_timeout_s:g} s (limit "
                           f"failsafe.setpoint_loss_max_s = {limits.setpoint_loss_max_s:g} s)",
                           f"set {r.setpoint_timeout_param} within (0, {limits.setpoint_loss_max_s:g}]"))
    if r.autopilot == "ardupilot":
        if r.gcs_timeout_s is not None and not (0.0 < r.gcs_timeout_s <= limits.gcs_loss_max_s):
            out.append(Problem("FS_GCS_TIMEOUT", r.gcs_timeout_s,
                               f"heartbeat loss acts after {r.gcs_timeout_s:g} s (limit failsafe.gcs_loss_max_s = "
                               f"{limits.gcs_loss_max_s:g} s)", f"set FS_GCS_TIMEOUT within (0, {limits.gcs_loss_max_s:g}]"))
        if r.gcs_sysid is not None and r.gcs_sysid != source_system:
            out.append(Problem("MAV_GCS_SYSID", float(r.gcs_sysid),
                               f"the GCS failsafe watches system {r.gcs_sysid}'s heartbeats, not the companion's "
                               f"({source_system}): killing the companion would trigger nothing",
                               f"set MAV_GCS_SYSID = {source_system} (mavlink.source_system)"))
        if r.fs_options is not None and r.fs_options & ARDU_FS_CONTINUE_PILOT_CONTROL:
            out.append(Problem("FS_OPTIONS", float(r.fs_options),
                               "bit 4 (16) set: the GCS failsafe does nothing while the vehicle is in a pilot-"
                               "controlled mode (BRAKE, LOITER), and the companion leaves control through BRAKE",
                               f"set FS_OPTIONS = {r.fs_options & ~ARDU_FS_CONTINUE_PILOT_CONTROL} (bit 4 clear)"))
    return out


def fixes(r: FailsafeReading, limits: AuditLimits, required_return_alt_m: float,
          source_system: int) -> dict[str, float]:
    """Parameter values that make :func:`audit` pass: the first allowed action, bounded timeouts."""
    first = limits.allowed[0]
    out: dict[str, float] = {}
    if r.action not in limits.allowed:
        out[r.action_param] = float((PX4_OBL_VALUE if r.autopilot == "px4" else ARDU_GCS_VALUE)[first])
    action = r.action if r.action in limits.allowed else first
    if action is OffboardLossAction.RETURN and (r.return_alt_m is None or r.return_alt_m < required_return_alt_m):
        alt = math.ceil(required_return_alt_m)
        out[r.return_alt_param] = float(alt * 100 if r.autopilot == "ardupilot" else alt)
    if not (0.0 < r.setpoint_timeout_s <= limits.setpoint_loss_max_s):
        out[r.setpoint_timeout_param] = float(min(1.0, limits.setpoint_loss_max_s))
    if r.autopilot == "ardupilot":
        if r.gcs_timeout_s is None or not (0.0 < r.gcs_timeout_s <= limits.gcs_loss_max_s):
            out["FS_GCS_TIMEOUT"] = float(min(2.0, limits.gcs_loss_max_s))
        if r.gcs_sysid != source_system:
            out["MAV_GCS_SYSID"] = float(source_system)
        if r.fs_options is not None and r.fs_options & ARDU_FS_CONTINUE_PILOT_CONTROL:
            out["FS_OPTIONS"] = float(r.fs_options & ~ARDU_FS_CONTINUE_PILOT_CONTROL)
    return out


def required_return_alt_m(obstacle_tops_up_m, formation_top_up_m: float, home_up_m: float,
                          clearance_m: float) -> float:
    """Return altitude above the vehicle's home that clears every obstacle top and the formation's
    highest altitude (world altitudes up, m) by ``clearance_m``."""
    top = max([float(formation_top_up_m), *[float(x) for x in obstacle_tops_up_m]])
    return top + float(clearance_m) - float(home_up_m)
