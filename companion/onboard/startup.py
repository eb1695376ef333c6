"""The companion's start-up steps that talk to the autopilot, one function each (used by the service).

- :func:`passive_reason`: pure. Why a companion must not take over the vehicle it found (already armed,
  in the air, or in a mode the autopilot chose: return, land, hold while armed), or None.
- :func:`audit_autopilot`: read the failsafe and thrust parameters, check them against the fleet config
  (``companion.onboard.preflight``), set them when ``failsafe.set_autopilot_params`` allows it, and raise
  :class:`PreflightRefused` (exit 2) naming the parameter, its value and the fix otherwise.
- :func:`latch_frame`: average LOCAL_POSITION_NED on the ground (``companion.onboard.frame_origin``) and
  return the offset into the world frame, or raise :class:`FrameRefused` (exit 3: not ready to fly).
- :func:`save_frame` / :func:`load_frame`: the latched offset on disk, tagged with the autopilot's boot,
  so that a companion restarted during the same boot (``--rejoin``) uses the same frame.

All waiting is bounded by arguments; the clock and sleep are injected.
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Callable

from companion.onboard.config import VehicleConfig
from companion.onboard.frame_origin import (FrameOffset, GeoStartSettings, OriginError, OriginLatch,
                                            OriginSettings, geodetic_start)
from companion.onboard.mavlink_link import (FlightMode, LandedState, MavlinkLink, ParamError, Personality,
                                            VehicleTelemetry)
from companion.onboard import preflight
from companion.scenario import Scenario

log = logging.getLogger(__name__)


class PreflightRefused(Exception):
    """The autopilot's settings disagree with the fleet config (exit 2: fix the configuration)."""


class FrameRefused(Exception):
    """The vehicle is not at its configured start, or not at rest: no take-off (exit 3)."""


def passive_reason(tel: VehicleTelemetry) -> str | None:
    """Why the companion must stay passive on a vehicle it just found, or None (free to start).

    Armed, in the air (landed state IN_AIR / TAKEOFF / LANDING), or in RTL / LAND (a failsafe's or a
    pilot's choice) unless disarmed on the ground, all mean someone else is flying it. HOLD on the
    ground disarmed is PX4's boot mode.
    """
    if tel.armed:
        return f"the vehicle is already armed (mode {tel.mode.name}, landed state {tel.landed_state.name})"
    if tel.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING):
        return f"the vehicle is in the air (landed state {tel.landed_state.name}, mode {tel.mode.name})"
    if tel.mode in (FlightMode.RTL, FlightMode.LAND) and tel.landed_state is not LandedState.ON_GROUND:
        # disarmed and known to be on the ground it is safe (a new flight after a landing); otherwise
        # the autopilot may still be flying its failsafe with a stale armed flag
        return f"the autopilot is in {tel.mode.name} (its own or a pilot's choice)"
    return None


def formation_top_up_m(sc: Scenario) -> float:
    """Highest altitude (up, m) the formation is planned to fly at: the start hover of every vehicle and
    the goal."""
    alts = [-float(sc.hover_start_ned_m(v.name)[2]) for v in sc.vehicles]
    alts.append(-float(sc.goal.pos_ned_m[2]))
    return max(alts)


def audit_autopilot(link: MavlinkLink, pers: Personality, cfg: VehicleConfig, sc: Scenario,
                    params: dict[str, float], events=None) -> preflight.FailsafeReading:
    """Check (and with ``failsafe.set_autopilot_params`` set) the failsafe and thrust parameters.

    ``params`` holds what was read already (missing names absent). Returns the final reading.
    """
    fs = cfg.failsafe
    limits = preflight.AuditLimits(tuple(fs.offboard_loss_actions), fs.setpoint_loss_max_s, fs.gcs_loss_max_s)
    home_up = float(cfg.home_cfg[2])
    tops = [-float(o.lo_ned_m[2]) for o in sc.obstacles]     # a box's top, altitude up
    need = preflight.required_return_alt_m(tops, formation_top_up_m(sc), home_up, fs.return_clearance_m)
    src = cfg.mavlink.source_system
    reading = preflight.read_failsafe(pers.name, params)
    problems = preflight.audit(reading, limits, need, src)
    thrust = pers.thrust_settings(params) if all(n in params for n in pers.thrust_params) else None
    missing_thrust = [n for n in pers.thrust_params if n not in params]
    if (problems or thrust) and fs.set_autopilot_params and not missing_thrust:
        todo = {**preflight.fixes(reading, limits, need, src), **(thrust or {})}
        for name, value in todo.items():
            try:
                link.set_param(name, value)
            except ParamError as exc:
                raise PreflightRefused(f"could not set {name} = {value:g} ({exc}); fix: set it on the autopilot "
                                       "by hand") from exc
            log.warning("autopilot parameter %s set to %g (failsafe.set_autopilot_params = true; was %s)", name,
                        value, params.get(name))
            if events is not None:
                events.write("param_set", name=name, value=value, was=params.get(name))
        try:
            params = {**params, **link.read_params(list(todo))}
        except ParamError as exc:
            params = {**params, **exc.got}
        reading = preflight.read_failsafe(pers.name, params)
        problems = preflight.audit(reading, limits, need, src)
        thrust = pers.thrust_settings(params)
    if missing_thrust:
        raise PreflightRefused(f"{', '.join(missing_thrust)} could not be read: the thrust semantics cannot be "
                               "checked; fix: check the firmware and the link")
    if thrust:
        name, value = next(iter(thrust.items()))
        raise PreflightRefused(
            f"{name} = {params.get(name, math.nan):g}: SET_ATTITUDE_TARGET thrust would be a climb-rate demand, "
            f"not thrust; fix: set {name} = {value:g} (bit 3) on the autopilot, or failsafe.set_autopilot_params = "
            "true to let the companion set it")
    if problems:
        raise PreflightRefused("the autopilot's failsafe is not what the fleet config requires: "
                               + "; ".join(p.message for p in problems)
                               + " (or failsafe.set_autopilot_params = true to let the companion set them)")
    return reading


def latch_frame(link: MavlinkLink, settings: OriginSettings, home_world_ned_m, timeout_s: float,
                clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                stop=None, geodetic: GeoStartSettings | None = None, geo_out: list | None = None) -> FrameOffset:
    """Average LOCAL_POSITION_NED over ``settings.window_s`` on the ground, disarmed or landed.

    With ``geodetic`` (config ``[geodetic]``) the vehicle's geodetic position over the same window
    (GLOBAL_POSITION_INT, else GPS_GLOBAL_ORIGIN or HOME_POSITION with the local mean) must also put it
    on its start in the fleet's frame (``frame_origin.geodetic_start``); the result is appended to
    ``geo_out``. Retries for up to ``timeout_s`` while the vehicle moves, the estimate wanders or stands
    off the start (an estimator may take tens of seconds to settle); raises FrameRefused with the last
    reason.
    """
    latch = OriginLatch(settings, home_world_ned_m)
    geo_rows: list[tuple[float, tuple]] = []        # (time_boot_s, lat, lon, alt) of GLOBAL_POSITION_INT
    deadline = clock() + max(timeout_s, settings.window_s * 1.5)
    last = "no samples"
    next_try = clock() + settings.window_s
    while True:
        tel = link.telemetry()
        if tel.armed or tel.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING):
            raise FrameRefused(f"the frame is latched on the ground, disarmed: the vehicle is "
                               f"{'armed' if tel.armed else tel.landed_state.name}")
        if tel.pos_ned_m is not None and tel.vel_ned_mps is not None and tel.pos_time_boot_s is not None:
            latch.add(tel.pos_time_boot_s, tel.pos_ned_m, tel.vel_ned_mps)
        geo = link.geodetic() if geodetic is not None else None
        if geo is not None and geo.global_lla is not None and geo.global_time_boot_s is not None and (
                not geo_rows or geo.global_time_boot_s > geo_rows[-1][0]):
            geo_rows.append((geo.global_time_boot_s, geo.global_lla))
            del geo_rows[:-500]
        now = clock()
        if now >= next_try and tel.pos_time_boot_s is not None:
            try:
                frame = latch.result(tel.pos_time_boot_s)
                if geodetic is not None:
                    t_now = tel.pos_time_boot_s
                    recent = [lla for t, lla in geo_rows if t_now - settings.window_s - 0.5 < t <= t_now + 0.5]
                    g = geodetic_start(geodetic, home_world_ned_m, global_pos_lla=recent or None,
                                       gps_origin_lla=geo.gps_origin_lla, home_lla_local=geo.home_lla_local,
                                       mean_local_ned_m=frame.mean_local_ned_m)
                    if geo_out is not None:
                        geo_out.append(g)
                return frame
            except OriginError as exc:
                last = str(exc)     # an estimate that is still settling may wander: retry until timeout
                next_try = now + 0.25
        if now > deadline or (stop is not None and stop()):
            raise FrameRefused(f"cannot latch the world frame within {timeout_s:g} s: {last}")
        sleep(0.01)


def save_frame(path: Path, frame: FrameOffset, boot_epoch_unix_s: float | None) -> None:
    path.write_text(json.dumps({**frame.as_dict(), "boot_epoch_unix_s": boot_epoch_unix_s}))


def load_frame(path: Path, boot_epoch_unix_s: float | None, tol_s: float = 2.0) -> FrameOffset | None:
    """The frame saved for this autopilot boot (boot epochs within ``tol_s``), else None."""
    try:
        d = json.loads(Path(path).read_text())
        saved = d.get("boot_epoch_unix_s")
        if boot_epoch_unix_s is None or saved is None or abs(float(saved) - boot_epoch_unix_s) > tol_s:
            return None
        return FrameOffset.from_dict(d)
    except (OSError, ValueError, KeyError, TypeError):
        return None
