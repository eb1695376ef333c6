"""Planner settings checked against the vehicle's hard ``[limits]`` at load time.

The setpoint layer (``companion/onboard/setpoint.py``) clips every plan to the vehicle's ``[limits]``
(horizontal speed, climb and descent rates, yaw rate). A planner allowed to plan faster than those limits
would plan motions the vehicle is then not allowed to fly, so the followers' predictions of it and its
own clearance checks would be wrong. ``load_vehicle_config`` therefore refuses such a combination before
anything connects, with one message naming where the planner setting comes from (the scenario's
``[planner.<role>]``, an ``[mpc.<role>]`` override, or the built-in default), the limit it exceeds and
the fix.

The checks (``role`` is ``leader`` or ``follower``; the effective setting is the built-in default <
scenario ``[planner.<role>]`` < config ``[mpc.<role>]``):

====================  ===========================================================
planner setting       must not exceed
====================  ===========================================================
``v_tau_max_mps``     ``limits.v_xy_max_mps`` (the leader's ``v_cruise_mps`` is <= it)
``v_nu_max_mps``      ``limits.v_up_max_mps`` and ``limits.v_down_max_mps`` (plans climb and descend)
``omega_max_radps``   ``limits.yaw_rate_max_degps`` (plans fly with the heading along the path)
====================  ===========================================================

Use: :func:`planner_limit_violations` (pure: settings values and limits in, violations out) and
:func:`check_planner_within_limits` (used by the config loader: raises ``ConfigError``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from companion.scenario import Role

# (planner setting, limit attribute of LimitsConfig, limit key as written in files, file unit, factor from
# the LimitsConfig value to the file unit, planner unit)
_CHECKS = (
    ("v_tau_max_mps", "v_xy_max_mps", "limits.v_xy_max_mps", "m/s", 1.0, "m/s"),
    ("v_nu_max_mps", "v_up_max_mps", "limits.v_up_max_mps", "m/s", 1.0, "m/s"),
    ("v_nu_max_mps", "v_down_max_mps", "limits.v_down_max_mps", "m/s", 1.0, "m/s"),
    ("omega_max_radps", "yaw_rate_max_radps", "limits.yaw_rate_max_degps", "deg/s", 180.0 / math.pi, "rad/s"),
)


@dataclass(frozen=True)
class Violation:
    """A planner setting above a hard limit.

    Attributes
    ----------
    setting : str
        Planner field name (``v_tau_max_mps`` ...).
    value : float
        Its effective value, in the planner's unit.
    limit_key : str
        The limit's key as written in the config files (``limits.v_xy_max_mps`` ...).
    limit : float
        The limit in the planner's unit.
    limit_shown : str
        The limit as written in the files, with its unit (``"1.5 m/s"``, ``"60 deg/s"``).
    allowed : float
        The largest value the setting may take (the limit, rounded down to 3 decimals).
    unit : str
        The planner's unit.
    """

    setting: str
    value: float
    limit_key: str
    limit: float
    limit_shown: str
    allowed: float
    unit: str


def _settings_class(role: Role):
    if role is Role.LEADER:
        from companion.core.leader import LeaderSettings
        return LeaderSettings
    from companion.core.follower import FollowerSettings
    return FollowerSettings


def effective_settings(role: Role, scenario_overrides: Mapping[str, Any],
                       config_overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The planner's speed settings for ``role``: default < scenario ``[planner.<role>]`` < ``[mpc.<role>]``."""
    defaults = {f.name: f.default for f in dataclasses.fields(_settings_class(role))}
    names = {c[0] for c in _CHECKS}
    merged = {**scenario_overrides, **config_overrides}
    return {n: float(merged.get(n, defaults[n])) for n in names}


def planner_limit_violations(settings: Mapping[str, float], limits) -> list[Violation]:
    """Every planner setting of ``settings`` (name -> value) above its limit in ``limits``. Pure.

    Parameters
    ----------
    settings : Mapping
        ``v_tau_max_mps``, ``v_nu_max_mps``, ``omega_max_radps`` (missing names are not checked).
    limits : LimitsConfig
    """
    out = []
    for setting, attr, key, file_unit, factor, unit in _CHECKS:
        if setting not in settings:
            continue
        value, lim = float(settings[setting]), float(getattr(limits, attr))
        if value > lim * (1.0 + 1e-9):
            out.append(Violation(setting, value, key, lim, f"{lim * factor:g} {file_unit}",
                                 math.floor(lim * 1000.0) / 1000.0, unit))
    return out


def check_planner_within_limits(layers, scenario_file: str, scenario_overrides: Mapping[str, Any],
                                role: Role, limits, config_overrides: Mapping[str, Any]) -> None:
    """Raise ``ConfigError`` for the first planner setting above a limit (used by ``load_vehicle_config``).

    Parameters
    ----------
    layers
        The config loader's merged layers: ``layers.get(dotted_key)`` returns the winning value with its
        ``file`` and ``key`` as written there, or None; ``layers.vehicle_file`` is the vehicle file.
    scenario_file : str
        The scenario's path as shown in messages.
    scenario_overrides, config_overrides : Mapping
        The scenario's ``[planner.<role>]`` and the config's ``[mpc.<role>]`` tables.
    role : Role
    limits : LimitsConfig
    """
    from companion.onboard.config import ConfigError

    r = role.value
    bad = planner_limit_violations(effective_settings(role, scenario_overrides, config_overrides), limits)
    if not bad:
        return
    v = bad[0]
    cfg_val = layers.get(f"mpc.{r}.{v.setting}")
    if cfg_val is not None:
        where, key, origin = cfg_val.file, cfg_val.key, ""
    elif v.setting in scenario_overrides:
        where, key, origin = scenario_file, f"planner.{r}.{v.setting}", ""
    else:
        where, key, origin = layers.vehicle_file, f"mpc.{r}.{v.setting}", " (the built-in default)"
    lim_val = layers.get(v.limit_key)
    if lim_val is not None:
        lim_where = f"{lim_val.key} = {v.limit_shown} in {lim_val.file}"
        prefix = lim_val.key[: len(lim_val.key) - len(v.limit_key)]      # "", "all." or "types.<t>."
        fix_file = lim_val.file
    else:
        lim_where = f"{v.limit_key} = {v.limit_shown} (the built-in default)"
        prefix, fix_file = "", layers.vehicle_file
    # the override goes next to the limit (same layer), so that every vehicle with that limit gets it
    if cfg_val is not None:
        fix = f"set {cfg_val.key} <= {v.allowed:g} in {cfg_val.file}"
    else:
        fix = f"add [{prefix}mpc.{r}] {v.setting} = {v.allowed:g} to {fix_file}"
    if v.setting in scenario_overrides and cfg_val is None:
        fix += f" (or lower planner.{r}.{v.setting} in {scenario_file})"
    fix += f", or raise {v.limit_key} if the airframe allows it"
    shown = (f"{v.value:g} {v.unit} ({math.degrees(v.value):.1f} deg/s)" if v.unit == "rad/s"
             else f"{v.value:g} {v.unit}")
    raise ConfigError(f"{where}: {key}: the {r} planner may plan {shown}{origin}, above the "
                      f"hard limit {lim_where} (the setpoint layer would clip every such plan); fix: {fix}")
