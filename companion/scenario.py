"""Scenario files: load, validate and freeze a ``config/scenarios/*.toml`` file.

The file format is the shared one of ``docs/ARCHITECTURE.md`` (the simulator reads ``[[vehicle]]`` and
``[[obstacle]]`` of the same file). This module owns the exact contents of the companion-side tables:

``[scenario]``
    ``name`` (str, required), ``description`` (str), ``scale`` (str: how the thesis figure was scaled and
    which safety radii were chosen).
``[world]``
    ``ground_alt_m`` (float, default 0): the ground's altitude, config frame. ``motion_start_s`` (>= 0,
    default 0): in SITL, moving boxes are at their corners this long after the autopilots' boot (the
    simulator's time, every simulated autopilot's ``time_boot``); the leader then starts the formation
    at that instant (or as soon after it as every follower hovers at its start), so the flight is the
    fast loop's, whose formation starts at flight time 0 with the boxes at their corners.
``[[vehicle]]`` (>= 1, exactly one leader)
    ``name`` (unique str), ``role`` (``"leader"`` | ``"follower"``), ``start = [x_north_m, y_east_m, alt_up_m]``
    (on the ground), ``radius_m`` (> 0, physical size), followers only: ``slot = [p_m, q_m, r_m]``
    (p metres of arc behind the leader along its path, q > 0 to the leader's right, r > 0 above it;
    thesis eq. 6.1).
``[[obstacle]]``
    ``name`` (str), ``min``/``max`` (config-frame box corners), ``known_to_leader`` (bool, default true;
    false: only the followers' short-horizon planning sees it, thesis figs. 7.7-7.9).
    Moving boxes: ``velocity_mps = [v_north, v_east, v_up]`` (default: static), the corners being its
    position at flight time 0; ``travel_m`` (> 0, optional): it goes back and forth along its velocity
    over this distance from its start (bounces at both ends), else it moves on for ever
    (``companion.core.obstacles.Box.offset_at``).
``[formation]``
    ``start_alt_m`` (> 0): altitude (above the ground) at which the formation hovers at the start positions
    before the flight starts (take-off is the SITL loop's job; the fast loop starts there). Every start
    hover (followers ``+ r`` of their slot), and every slot at the goal's altitude, must clear the ground
    by the vehicle's radius plus the follower clearance ``r_a_m``.
    ``start_yaw_deg`` (float, default: heading from the leader's start towards the goal): common yaw.
    ``min_takeoff_alt_m`` (>= 0, default 2.5, PX4's ``MIS_TAKEOFF_ALT`` default): the lowest altitude the
    autopilot's take-off climbs to. A vehicle whose start hover is lower takes off to this altitude and
    then descends to its start hover in offboard (``Scenario.takeoff_alt_m``), so every start hover is
    reachable on every autopilot.
    ``landing_clearance_m`` (> 0, default 0.5): horizontal surface gap between landed vehicles; a vehicle
    whose footprint overlaps a lower one's (a vertical column) moves sideways this far clear before it
    descends (``Scenario.landing_offsets``, ``companion.core.landing``).
    ``downwash_depth_m`` (>= 0, default 3.0; 0: off) and ``downwash_radius_m`` (>= 0, default 0.0): the
    downwash exclusion, a vertical column below every vehicle's centre this deep and this much wider than
    the two vehicles' radii, which no follower's plan enters (``companion.core.formation.Downwash``; the
    metrics report the time a vehicle spent in another's column, ``downwash_s``). No slot may sit in
    another vehicle's column (on a straight path).
``[goal]``
    ``position = [x, y, alt]`` (config frame), ``radius_m`` (> 0): the leader has arrived when it is within
    this distance of the goal (the goal zone; the leader planner's ``r_goal_max_m``, how far from the goal
    its plan may end, should be smaller). ``follower_tolerance_m`` (> 0, default 1.0): a follower has
    arrived when it is within this distance of its slot target on the leader's flown path.
    ``time_limit_s`` (> 0, default 120): give up after this much simulated flight time. ``settle_s``
    (>= 0, default 2): everybody must stay arrived this long before the flight counts as finished. The
    leader's finish check, the fast loop and the metrics all decide "arrived" with
    ``companion.core.arrival.arrival`` on these keys.
``[planner]``
    ``leader_period_s`` (> 0, default 0.5): leader re-plan period; ``follower_period_s`` (> 0, default
    0.5): follower MPC period. ``[planner.leader]`` and ``[planner.follower]``: fields of
    ``companion.core.leader.LeaderSettings`` / ``companion.core.follower.FollowerSettings`` (same names; lists become
    tuples); unknown field names are errors. Settings left out take the values derived from the
    formation (``Scenario.leader_defaults``: the leader's formation clearance from the slots and radii;
    ``Scenario.follower_defaults``: the followers' top speed 1.5x the leader's cruise), else the
    dataclass defaults.
``[[fault]]``
    ``vehicle`` (a vehicle's name), ``kind`` (``"stop"``: the vehicle stops in place, hovers there and stops
    publishing its plan, thesis 7.3), ``at_s`` (>= 0, flight time).
``[expect]`` (optional; what the scenario tests and ``fly`` check against, see ``Expectations``): the
    bounds of the fast loop. ``[expect.sitl]`` (optional, same keys): the keys that differ in SITL (real
    tracking, take-off and landing, ground truth); keys it does not name are ``[expect]``'s.
    ``Scenario.expect_for(loop)`` gives a loop's bounds.

Every validation error raises ``ScenarioError`` with a message naming the file, the key and the fix.
Unknown keys are errors, so typos never pass silently.
"""
from __future__ import annotations

import dataclasses
import enum
import logging
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from companion.core.frames import cfg_to_ned
from companion.core.obstacles import Box

log = logging.getLogger(__name__)

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "config" / "scenarios"

FOLLOWER_SPEED_MARGIN = 2.5     # follower top speed >= this x the leader's cruise (Scenario.follower_defaults)
DEFAULT_V_XY_MAX_MPS = 3.0      # the vehicle's horizontal speed limit when no deployment config says otherwise


class ScenarioError(ValueError):
    """A scenario file is missing, unreadable or invalid; the message names file, key and fix."""


class Role(enum.Enum):
    LEADER = "leader"
    FOLLOWER = "follower"


class FaultKind(enum.Enum):
    """Faults the loops can inject."""

    STOP = "stop"  # hover in place from at_s on and stop publishing plans (thesis 7.3)


@dataclass(frozen=True)
class Slot:
    """Formation slot of a follower (thesis eq. 6.1), metres.

    ``p_m`` behind the leader along its path (arc length), ``q_m`` to its right (> 0 right), ``r_m`` above
    it (> 0 up).
    """

    p_m: float
    q_m: float
    r_m: float


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of the scenario.

    Attributes
    ----------
    name : str
        Unique; the MAVLink system id is ``index + 1`` in file order.
    role : Role
    start_ned_m : tuple of 3 floats
        Start position on the ground, NED metres.
    radius_m : float
        Physical size (ground-truth contacts, eq. 6.3).
    slot : Slot or None
        Followers only.
    sysid : int
    """

    name: str
    role: Role
    start_ned_m: tuple[float, float, float]
    radius_m: float
    slot: Slot | None
    sysid: int


@dataclass(frozen=True)
class Goal:
    """Where the formation flies, NED metres, and when it counts as arrived."""

    pos_ned_m: tuple[float, float, float]
    radius_m: float
    follower_tolerance_m: float = 1.0
    time_limit_s: float = 120.0
    settle_s: float = 2.0


@dataclass(frozen=True)
class Fault:
    """A fault injected at flight time ``at_s`` into vehicle ``vehicle``."""

    vehicle: str
    kind: FaultKind
    at_s: float


@dataclass(frozen=True)
class Expectations:
    """Outcome bounds a scenario promises (asserted by ``tests/test_scenario.py``, shown by ``fly``).

    Attributes
    ----------
    formation_error_rms_max_m, formation_error_max_max_m : float
        Upper bounds of the metrics ``formation_error_rms_m`` / ``formation_error_max_m``.
    all_reach_goal : bool
        The flight must end with ``all_reached_goal``.
    no_collision : bool
        No vehicle-vehicle or vehicle-box contact.
    leader_enters_unseen : bool
        The leader's flown path comes within the followers' critical radius of an obstacle it does not
        know (so the followers, not the leader, must avoid it; figs. 7.7-7.9).
    surface_margin_m : float
        Tracking margin of the clearances: every surface gap a follower keeps (to every other vehicle,
        ``min_separation_m``, and to every box) must be at least the follower ``r_a_m`` minus this
        (default: not checked). The planners keep r_a in their plans; a flown vehicle tracks its plan
        only to within a margin (README, "Scenarios").
    """

    formation_error_rms_max_m: float = math.inf
    formation_error_max_max_m: float = math.inf
    all_reach_goal: bool = True
    no_collision: bool = True
    leader_enters_unseen: bool = False
    surface_margin_m: float = math.inf


#: The loops a scenario can be flown in; ``[expect.<loop>]`` overrides ``[expect]`` for that loop.
LOOPS = ("fast", "sitl")


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Everything in NED metres, seconds, radians."""

    name: str
    description: str
    scale: str
    path: Path | None
    vehicles: tuple[VehicleSpec, ...]
    obstacles: tuple[Box, ...]
    goal: Goal
    start_alt_m: float
    start_yaw_rad: float
    ground_alt_m: float
    leader_period_s: float
    follower_period_s: float
    leader_overrides: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    follower_overrides: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    faults: tuple[Fault, ...] = ()
    expect: Expectations = Expectations()
    min_takeoff_alt_m: float = 2.5
    landing_clearance_m: float = 0.5
    downwash_depth_m: float = 3.0
    downwash_radius_m: float = 0.0
    motion_start_s: float = 0.0
    expect_by_loop: Mapping[str, Expectations] = field(default_factory=lambda: MappingProxyType({}))

    def expect_for(self, loop: str) -> Expectations:
        """The bounds of a flight in ``loop`` (``"fast"`` or ``"sitl"``): ``[expect]`` with the keys of
        ``[expect.<loop>]`` replaced."""
        if loop not in LOOPS:
            raise ValueError(f"unknown loop {loop!r}; use one of {LOOPS}")
        return self.expect_by_loop.get(loop, self.expect)

    @property
    def leader(self) -> VehicleSpec:
        return next(v for v in self.vehicles if v.role is Role.LEADER)

    @property
    def followers(self) -> tuple[VehicleSpec, ...]:
        return tuple(v for v in self.vehicles if v.role is Role.FOLLOWER)

    @property
    def formation_radius_m(self) -> float:
        """Thesis r_f = r_max + r_uav: the largest follower offset across the leader's heading
        (``hypot(q, r)``) plus the largest vehicle radius, m."""
        r_max = max((math.hypot(v.slot.q_m, v.slot.r_m) for v in self.followers), default=0.0)
        return r_max + max(v.radius_m for v in self.vehicles)

    def vehicle(self, name: str) -> VehicleSpec:
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(name)

    def hover_start_ned_m(self, name: str) -> np.ndarray:
        """Start position of ``name`` lifted to the formation's start altitude, NED metres.

        Followers hover ``r`` of their slot above the formation's altitude, so they start in their slot.
        """
        v = self.vehicle(name)
        p = np.array(v.start_ned_m, float)
        p[2] = -(self.ground_alt_m + self.start_alt_m + (v.slot.r_m if v.slot is not None else 0.0))
        return p

    def takeoff_alt_m(self, name: str) -> float:
        """Altitude above the ground the take-off of ``name`` climbs to, m: its start hover's, raised to
        ``[formation].min_takeoff_alt_m`` (the vehicle then descends to its start hover in offboard)."""
        hover_alt = -float(self.hover_start_ned_m(name)[2]) - self.ground_alt_m
        return max(hover_alt, self.min_takeoff_alt_m)

    def landing_offsets(self) -> dict[str, np.ndarray]:
        """Each vehicle's sideways move before it descends, ``(forward_m, right_m)`` in its own heading
        (``companion.core.landing.landing_offsets`` of the slots, the leader at ``[0, 0, 0]``, keeping
        ``[formation].landing_clearance_m`` between landed vehicles): zero for a vehicle whose footprint is
        clear, so only stacked vehicles (a vertical column) move."""
        from companion.core.landing import landing_offsets

        layout = {v.name: ((v.slot.p_m, v.slot.q_m, v.slot.r_m) if v.slot is not None else (0.0, 0.0, 0.0))
                  for v in self.vehicles}
        return landing_offsets(layout, {v.name: v.radius_m for v in self.vehicles}, self.landing_clearance_m)

    def landing_points(self, leader_plan, t_s: float) -> dict[str, np.ndarray]:
        """Every vehicle's landing point (north, east) from where the formation hovers on ``leader_plan``
        at ``t_s`` (``companion.core.landing.landing_points``: the slot targets on the leader's path,
        separated by ``[formation].landing_clearance_m``)."""
        from companion.core.landing import landing_points

        layout = {v.name: ((v.slot.p_m, v.slot.q_m, v.slot.r_m) if v.slot is not None else (0.0, 0.0, 0.0))
                  for v in self.vehicles}
        return landing_points(leader_plan, t_s, layout, {v.name: v.radius_m for v in self.vehicles},
                              self.landing_clearance_m)

    @property
    def ground_z_ned_m(self) -> float:
        """NED z of the ground (``-ground_alt_m``)."""
        return -self.ground_alt_m

    def follower_boxes(self) -> tuple[Box, ...]:
        """The boxes a follower's MPC keeps clear of: the scenario's obstacles plus the ground
        (``companion.core.obstacles.ground_box`` under the whole scenario area)."""
        from companion.core.obstacles import ground_box

        pts = [v.start_ned_m for v in self.vehicles] + [self.goal.pos_ned_m]
        for b in self.obstacles:
            pts += [b.lo_ned_m, b.hi_ned_m]
        return (*self.obstacles, ground_box(self.ground_z_ned_m, np.asarray(pts, float)))

    def leader_defaults(self) -> dict[str, float]:
        """Leader settings derived from the formation (used where ``[planner.leader]`` leaves them out).

        The formation clearance the leader keeps from known boxes (held by its optimiser, see
        ``companion.core.leader.LeaderSettings``), with ``c`` the followers' safety radius ``r_s_m``
        (surface to surface: where their obstacle penalty starts, so a follower in its slot is not pushed
        out of it) and ``R`` the largest vehicle radius:

        - ``r_f_m = max |q| + R + c`` across the heading,
        - ``r_f_above_m = max(0, max r) + R + c`` and ``r_f_below_m = max(0, max -r) + R + c``:
          the vertical extents are kept apart, so a flat formation flies over a box with only its own
          height as margin, and the leader goes round or over, whichever is shorter.

        When the file sets ``r_f_m`` itself, nothing is derived (the clearance is then isotropic
        unless ``r_f_above_m`` / ``r_f_below_m`` are set too).
        """
        from companion.core.follower import FollowerSettings

        if "r_f_m" in self.leader_overrides:
            return {}
        c = float(self.follower_overrides.get("r_s_m", FollowerSettings.r_s_m))
        R = max(v.radius_m for v in self.vehicles)
        slots = [v.slot for v in self.followers]
        q = max((abs(s.q_m) for s in slots), default=0.0)
        up = max((s.r_m for s in slots), default=0.0)
        down = max((-s.r_m for s in slots), default=0.0)
        derived = {"r_f_m": q + R + c, "r_f_above_m": max(0.0, up) + R + c,
                   "r_f_below_m": max(0.0, down) + R + c}
        return {k: v for k, v in derived.items() if k not in self.leader_overrides}

    def follower_defaults(self, v_xy_max_mps: float = DEFAULT_V_XY_MAX_MPS) -> dict[str, float]:
        """Follower settings derived from the leader (used where ``[planner.follower]`` leaves them out).

        A follower that detours or falls behind must catch up: its top speed ``v_tau_max_mps`` is at
        least ``FOLLOWER_SPEED_MARGIN`` (2.5) times the leader's cruise speed, never below the
        ``FollowerSettings`` default and never above the vehicle's horizontal speed limit
        ``v_xy_max_mps`` (the deployment config's ``[limits] v_xy_max_mps``, 3.0 m/s by default).
        ``neighbour_speed_max_mps`` (the followers' margin against moving vehicles) follows it.
        """
        from companion.core.follower import FollowerSettings
        from companion.core.leader import LeaderSettings

        cruise = float(self.leader_overrides.get("v_cruise_mps", LeaderSettings.v_cruise_mps))
        v = min(max(FollowerSettings.v_tau_max_mps, FOLLOWER_SPEED_MARGIN * cruise), float(v_xy_max_mps))
        derived = {"v_tau_max_mps": v}
        fv = float(self.follower_overrides.get("v_tau_max_mps", v))
        derived["neighbour_speed_max_mps"] = max(FollowerSettings.neighbour_speed_max_mps, fv)
        return {k: x for k, x in derived.items() if k not in self.follower_overrides}

    def leader_settings(self):
        """``companion.core.leader.LeaderSettings``: defaults < ``leader_defaults()`` < ``[planner.leader]``."""
        from companion.core.leader import LeaderSettings

        return _build_settings(LeaderSettings, {**self.leader_defaults(), **self.leader_overrides}, self.path,
                               "planner.leader")

    def follower_settings(self):
        """``companion.core.follower.FollowerSettings``: defaults < ``follower_defaults()`` <
        ``[planner.follower]``."""
        from companion.core.follower import FollowerSettings

        return _build_settings(FollowerSettings, {**self.follower_defaults(), **self.follower_overrides},
                               self.path, "planner.follower")

    def with_overrides(self, **changes) -> "Scenario":
        """A copy with top-level fields replaced (e.g. coarser periods for tests)."""
        return dataclasses.replace(self, **changes)


# ----------------------------------------------------------------------------------------------------
# loading


def resolve(name_or_path: str | Path, base_dir: Path | None = None) -> Path:
    """Turn a scenario name (``leader_avoidance``) or a path into an existing file path.

    Raises
    ------
    ScenarioError
        When neither ``config/scenarios/<name>.toml`` nor the path exists.
    """
    s = str(name_or_path)
    cand = Path(s)
    if not cand.is_absolute() and base_dir is not None:
        cand = base_dir / cand
    if cand.suffix == ".toml" or cand.exists() or "/" in s:
        if cand.is_file():
            return cand
        raise ScenarioError(f"{s}: no such scenario file; fix: give an existing path or one of: "
                            f"{', '.join(available())}")
    named = SCENARIO_DIR / f"{s}.toml"
    if named.is_file():
        return named
    raise ScenarioError(f"{s}: unknown scenario name; fix: use one of: {', '.join(available())} "
                        f"or a path to a .toml file")


def available() -> list[str]:
    """Names of the scenarios shipped in ``config/scenarios``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load(name_or_path: str | Path, base_dir: Path | None = None, check_settings: bool = True) -> Scenario:
    """Load and validate a scenario by name or path.

    Parameters
    ----------
    name_or_path : str or Path
        ``"leader_avoidance"`` or ``"path/to/file.toml"``.
    base_dir : Path, optional
        Directory relative paths are taken from (default: the process' working directory).
    check_settings : bool
        Also build ``LeaderSettings``/``FollowerSettings`` from ``[planner.*]`` to validate field names and
        values (needs ``companion.core.leader``/``companion.core.follower``; skipped with a log line if missing).

    Raises
    ------
    ScenarioError
    """
    path = resolve(name_or_path, base_dir)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read ({exc}); fix: check the path and permissions") from exc
    return loads(text, path, check_settings=check_settings)


def loads(text: str, path: Path | str | None = None, check_settings: bool = True) -> Scenario:
    """Validate scenario TOML ``text``; ``path`` is only used in messages. See ``load``."""
    where = str(path) if path is not None else "<scenario>"
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML ({exc}); fix: correct the syntax") from exc
    v = _Validator(where)
    sc = v.scenario(doc, Path(path) if path is not None else None)
    if check_settings:
        for cls_path, key, overrides in (("companion.core.leader:LeaderSettings", "planner.leader",
                                          sc.leader_overrides),
                                         ("companion.core.follower:FollowerSettings", "planner.follower",
                                          sc.follower_overrides)):
            mod, _, cls_name = cls_path.partition(":")
            try:
                cls = getattr(__import__(mod, fromlist=[cls_name]), cls_name)
            except (ImportError, AttributeError):
                log.info("%s: %s not importable; [%s] not checked", where, cls_path, key)
                continue
            _build_settings(cls, overrides, where, key)
    return sc


def _build_settings(cls, overrides: Mapping[str, Any], where, key: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    for k in overrides:
        if k not in names:
            raise ScenarioError(f"{where}: {key}.{k}: unknown setting; fix: use one of "
                                f"{', '.join(sorted(names))}")
    kwargs = {}
    for k, val in overrides.items():
        default = names[k].default  # dataclasses.MISSING for required fields: no type coercion then
        if isinstance(default, bool) and not isinstance(val, bool):
            raise ScenarioError(f"{where}: {key}.{k}: expected true/false, got {val!r}; fix: write true "
                                f"or false")
        if isinstance(default, float) and isinstance(val, int) and not isinstance(val, bool):
            val = float(val)
        kwargs[k] = val
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{where}: {key}: invalid settings ({exc}); fix: correct the value") from exc


_Missing = object()


class _Validator:
    """Walks the parsed TOML, checks each key and converts to the frozen dataclasses."""

    def __init__(self, where: str):
        self.where = where

    # -- primitives ------------------------------------------------------------------------------------
    def fail(self, key: str, problem: str, fix: str):
        raise ScenarioError(f"{self.where}: {key}: {problem}; fix: {fix}")

    def table(self, doc: Mapping, key: str, allowed: set[str], required: bool = True) -> dict:
        t = doc.get(key, _Missing)
        if t is _Missing:
            if required:
                self.fail(key, "missing table", f"add a [{key}] table")
            return {}
        if not isinstance(t, dict):
            self.fail(key, f"expected a table, got {type(t).__name__}", f"write [{key}] with keys")
        self.no_unknown(t, key, allowed)
        return t

    def no_unknown(self, t: Mapping, key: str, allowed: set[str]):
        for k in t:
            if k not in allowed:
                self.fail(f"{key}.{k}", "unknown key",
                          f"remove it or use one of: {', '.join(sorted(allowed))}")

    def string(self, t, key: str, name: str, default=_Missing) -> str:
        val = t.get(name, default)
        if val is _Missing:
            self.fail(f"{key}.{name}", "missing", f"add {name} = \"...\"")
        if not isinstance(val, str):
            self.fail(f"{key}.{name}", f"expected a string, got {val!r}", f"write {name} = \"...\"")
        return val

    def number(self, t, key: str, name: str, default=_Missing, lo: float | None = None,
               lo_open: bool = False) -> float:
        val = t.get(name, default)
        if val is _Missing:
            self.fail(f"{key}.{name}", "missing", f"add {name} = <number>")
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            self.fail(f"{key}.{name}", f"expected a finite number, got {val!r}", f"write {name} = <number>")
        if lo is not None and (val <= lo if lo_open else val < lo):
            self.fail(f"{key}.{name}", f"must be {'>' if lo_open else '>='} {lo}, got {val}",
                      f"use a value {'>' if lo_open else '>='} {lo}")
        return float(val)

    def boolean(self, t, key: str, name: str, default: bool) -> bool:
        val = t.get(name, default)
        if not isinstance(val, bool):
            self.fail(f"{key}.{name}", f"expected true/false, got {val!r}", f"write {name} = true or false")
        return val

    def vec3(self, t, key: str, name: str, what: str) -> tuple[float, float, float]:
        val = t.get(name, _Missing)
        if val is _Missing:
            self.fail(f"{key}.{name}", "missing", f"add {name} = {what}")
        if not isinstance(val, list) or len(val) != 3:
            n = len(val) if isinstance(val, list) else type(val).__name__
            self.fail(f"{key}.{name}", f"expected 3 numbers {what}, got {n}", f"write {name} = {what}")
        for x in val:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                self.fail(f"{key}.{name}", f"expected 3 finite numbers {what}, got {val!r}",
                          f"write {name} = {what}")
        return (float(val[0]), float(val[1]), float(val[2]))

    def array_of_tables(self, doc, name: str) -> list[dict]:
        val = doc.get(name, [])
        if not isinstance(val, list) or not all(isinstance(x, dict) for x in val):
            self.fail(name, "expected an array of tables", f"write each entry as [[{name}]]")
        return val

    # -- tables ----------------------------------------------------------------------------------------
    def scenario(self, doc: Mapping, path: Path | None) -> Scenario:
        top = {"scenario", "world", "vehicle", "obstacle", "formation", "goal", "planner", "fault", "expect"}
        for k in doc:
            if k not in top:
                self.fail(k, "unknown table", f"remove it or use one of: {', '.join(sorted(top))}")

        meta = self.table(doc, "scenario", {"name", "description", "scale"})
        name = self.string(meta, "scenario", "name")
        if not name.strip():
            self.fail("scenario.name", "empty", "give the scenario a name")
        description = self.string(meta, "scenario", "description", "")
        scale = self.string(meta, "scenario", "scale", "")

        world = self.table(doc, "world", {"ground_alt_m", "motion_start_s"}, required=False)
        ground_alt = self.number(world, "world", "ground_alt_m", 0.0)
        motion_start = self.number(world, "world", "motion_start_s", 0.0, lo=0.0)

        vehicles = self.vehicles(doc, ground_alt)
        obstacles = self.obstacles(doc)
        goal_pos, goal = self.goal(doc)
        self._goal_alt_above_ground = goal_pos[2] - ground_alt

        form = self.table(doc, "formation", {"start_alt_m", "start_yaw_deg", "min_takeoff_alt_m",
                                             "landing_clearance_m", "downwash_depth_m", "downwash_radius_m"})
        start_alt = self.number(form, "formation", "start_alt_m", lo=0.0, lo_open=True)
        min_takeoff = self.number(form, "formation", "min_takeoff_alt_m", 2.5, lo=0.0)
        landing_clearance = self.number(form, "formation", "landing_clearance_m", 0.5, lo=0.0, lo_open=True)
        dw_depth = self.number(form, "formation", "downwash_depth_m", 3.0, lo=0.0)
        dw_radius = self.number(form, "formation", "downwash_radius_m", 0.0, lo=0.0)
        leader = next(v for v in vehicles if v.role is Role.LEADER)
        if "start_yaw_deg" in form:
            yaw = math.radians(self.number(form, "formation", "start_yaw_deg"))
        else:
            d = np.asarray(goal.pos_ned_m) - np.asarray(leader.start_ned_m)
            yaw = math.atan2(d[1], d[0]) if np.hypot(d[0], d[1]) > 1e-9 else 0.0

        pl = self.table(doc, "planner", {"leader_period_s", "follower_period_s", "leader", "follower"},
                        required=False)
        leader_period = self.number(pl, "planner", "leader_period_s", 0.5, lo=0.0, lo_open=True)
        follower_period = self.number(pl, "planner", "follower_period_s", 0.5, lo=0.0, lo_open=True)
        lo = self.settings_table(pl, "planner.leader")
        fo = self.settings_table(pl, "planner.follower")

        faults = self.faults(doc, vehicles)
        expect, expect_by_loop = self.expectations(doc)
        self.slots_apart(vehicles, fo)
        self.slots_out_of_downwash(vehicles, dw_depth, dw_radius)
        self.start_hovers_clear(vehicles, fo, start_alt)

        for b in obstacles:
            for v in vehicles:
                if b.distance(np.asarray(v.start_ned_m)) <= v.radius_m:
                    self.fail(f"vehicle[{v.sysid - 1}].start", f"vehicle {v.name!r} starts inside obstacle "
                              f"{b.name!r}", "move the start or the obstacle")
            if b.distance(np.asarray(goal.pos_ned_m)) <= 0.0:
                self.fail("goal.position", f"inside obstacle {b.name!r}", "move the goal out of the box")
        return Scenario(name=name, description=description, scale=scale, path=path,
                        vehicles=tuple(vehicles), obstacles=tuple(obstacles), goal=goal,
                        start_alt_m=start_alt, start_yaw_rad=yaw, ground_alt_m=ground_alt,
                        leader_period_s=leader_period, follower_period_s=follower_period,
                        leader_overrides=lo, follower_overrides=fo, faults=tuple(faults), expect=expect,
                        expect_by_loop=MappingProxyType(expect_by_loop),
                        min_takeoff_alt_m=min_takeoff, landing_clearance_m=landing_clearance,
                        downwash_depth_m=dw_depth, downwash_radius_m=dw_radius,
                        motion_start_s=motion_start)

    def vehicles(self, doc, ground_alt: float) -> list[VehicleSpec]:
        raw = self.array_of_tables(doc, "vehicle")
        if not raw:
            self.fail("vehicle", "no vehicle", "add [[vehicle]] tables (one leader, followers)")
        out: list[VehicleSpec] = []
        names: set[str] = set()
        for i, t in enumerate(raw):
            key = f"vehicle[{i}]"
            self.no_unknown(t, key, {"name", "role", "start", "radius_m", "slot"})
            name = self.string(t, key, "name")
            if not name or name in names:
                self.fail(f"{key}.name", f"{'empty' if not name else 'duplicate'} name {name!r}",
                          "give every vehicle a unique name")
            names.add(name)
            role_s = self.string(t, key, "role")
            try:
                role = Role(role_s)
            except ValueError:
                self.fail(f"{key}.role", f"unknown role {role_s!r}", 'use "leader" or "follower"')
            start = self.vec3(t, key, "start", "[x_north_m, y_east_m, alt_up_m]")
            if abs(start[2] - ground_alt) > 1e-6:
                self.fail(f"{key}.start", f"vehicles start on the ground (alt {ground_alt} m), got alt "
                          f"{start[2]}", f"set the third number to {ground_alt}; the take-off altitude is "
                          "[formation].start_alt_m")
            radius = self.number(t, key, "radius_m", lo=0.0, lo_open=True)
            slot = None
            if role is Role.FOLLOWER:
                if "slot" not in t:
                    self.fail(f"{key}.slot", "missing for a follower", "add slot = [p_m, q_m, r_m]")
                slot = Slot(*self.vec3(t, key, "slot", "[p, q, r]"))
            elif "slot" in t:
                self.fail(f"{key}.slot", "the leader has no slot", "remove slot from the leader")
            out.append(VehicleSpec(name, role, tuple(cfg_to_ned(start).tolist()), radius, slot, i + 1))
        n_leaders = sum(v.role is Role.LEADER for v in out)
        if n_leaders != 1:
            self.fail("vehicle", f"expected exactly one leader, got {n_leaders}",
                      'give exactly one vehicle role = "leader"')
        for a in range(len(out)):
            for b in range(a + 1, len(out)):
                d = np.linalg.norm(np.subtract(out[a].start_ned_m, out[b].start_ned_m))
                if d < out[a].radius_m + out[b].radius_m:
                    self.fail(f"vehicle[{b}].start", f"{out[b].name!r} overlaps {out[a].name!r} at the start "
                              f"({d:.2f} m apart)", "move the start positions apart")
        return out

    def slots_apart(self, vehicles: list[VehicleSpec], follower_overrides: Mapping[str, Any]) -> None:
        """Every follower's slot clear of the leader and of every other slot by the two vehicles' radii plus
        the follower clearance ``r_a_m`` (slot offsets compared as on a straight path: a slot ``[p, q, r]``
        sits ``|(p, q, r)|`` from the leader)."""
        from companion.core.follower import FollowerSettings

        r_a = follower_overrides.get("r_a_m", FollowerSettings.r_a_m)
        if not isinstance(r_a, (int, float)) or isinstance(r_a, bool):
            return   # reported by the settings check
        leader = next(v for v in vehicles if v.role is Role.LEADER)
        fol = [v for v in vehicles if v.role is Role.FOLLOWER]
        for i, v in enumerate(fol):
            off = np.array([v.slot.p_m, v.slot.q_m, v.slot.r_m])
            need = v.radius_m + leader.radius_m + float(r_a)
            d = float(np.linalg.norm(off))
            if d < need:
                self.fail(f"vehicle[{v.sysid - 1}].slot", f"follower {v.name!r}: slot {off.tolist()} is {d:.2f} m "
                          f"from the leader {leader.name!r}, less than the two radii plus r_a ({need:.2f} m)",
                          f"move the slot at least {need:.2f} m from [0, 0, 0] (p behind, q right, r up)")
            for w in fol[:i]:
                d = float(np.linalg.norm(off - np.array([w.slot.p_m, w.slot.q_m, w.slot.r_m])))
                need = v.radius_m + w.radius_m + float(r_a)
                if d < need:
                    self.fail(f"vehicle[{v.sysid - 1}].slot", f"follower {v.name!r}: slot {off.tolist()} is "
                              f"{d:.2f} m from the slot of {w.name!r}, less than the two radii plus r_a ({need:.2f} m)",
                              f"move one of the two slots at least {need:.2f} m apart")

    def slots_out_of_downwash(self, vehicles: list[VehicleSpec], depth_m: float, radius_m: float) -> None:
        """No slot (the leader's at ``[0, 0, 0]``) inside another's downwash column on a straight path:
        horizontally closer than the two radii plus ``radius_m`` and lower by up to ``depth_m``."""
        spots = [(v, np.zeros(3) if v.role is Role.LEADER else np.array([v.slot.p_m, v.slot.q_m, v.slot.r_m]))
                 for v in vehicles if v.role is Role.LEADER or v.slot is not None]
        for v, a in spots:
            for w, b in spots:
                if w is v or v.role is Role.LEADER:
                    continue
                below = b[2] - a[2]   # r is up: v below w by this much
                h = float(np.hypot(*(a[:2] - b[:2])))
                need = v.radius_m + w.radius_m + radius_m
                if 0.0 < below <= depth_m and h < need:
                    self.fail(f"vehicle[{v.sysid - 1}].slot", f"follower {v.name!r}: slot {a.tolist()} is "
                              f"{below:.2f} m below {w.name!r} and {h:.2f} m from its vertical, inside its downwash "
                              f"column ({need:.2f} m wide, {depth_m:.2f} m deep)",
                              f"move the slot at least {need:.2f} m sideways from {w.name!r} or more than "
                              f"{depth_m:.2f} m below it (or change [formation].downwash_depth_m / downwash_radius_m)")

    def start_hovers_clear(self, vehicles: list[VehicleSpec], follower_overrides: Mapping[str, Any],
                           start_alt: float) -> None:
        """Every start hover (``start_alt_m``, followers ``+ r``) at least the vehicle's radius plus the
        follower clearance ``r_a_m`` above the ground: the ground is an obstacle for every vehicle."""
        from companion.core.follower import FollowerSettings

        r_a = follower_overrides.get("r_a_m", FollowerSettings.r_a_m)
        if not isinstance(r_a, (int, float)) or isinstance(r_a, bool):
            return   # reported by the settings check
        goal_alt = self._goal_alt_above_ground
        for v in vehicles:
            r = v.slot.r_m if v.slot is not None else 0.0
            need = v.radius_m + float(r_a)
            if goal_alt + r < need:
                self.fail("goal.position", f"{v.name!r} would hover {goal_alt + r:.2f} m above the ground at the "
                          f"goal (its slot's r = {r} m), less than its radius plus r_a ({need:.2f} m)",
                          f"raise the goal's altitude by at least {need - goal_alt - r:.2f} m"
                          + (" or the slot's r" if v.slot is not None else ""))
            alt = start_alt + r
            if alt < need:
                key = f"vehicle[{v.sysid - 1}].slot" if v.slot is not None else "formation.start_alt_m"
                self.fail(key, f"{v.name!r} would hover {alt:.2f} m above the ground at the start, less than "
                          f"its radius plus r_a ({need:.2f} m)",
                          f"raise [formation].start_alt_m to at least {start_alt + need - alt:.2f} m"
                          + (" or the slot's r" if v.slot is not None else ""))

    def obstacles(self, doc) -> list[Box]:
        out = []
        for i, t in enumerate(self.array_of_tables(doc, "obstacle")):
            key = f"obstacle[{i}]"
            self.no_unknown(t, key, {"name", "min", "max", "known_to_leader", "velocity_mps", "travel_m"})
            name = self.string(t, key, "name", f"obstacle{i}")
            lo = self.vec3(t, key, "min", "[x_north_m, y_east_m, alt_up_m]")
            hi = self.vec3(t, key, "max", "[x_north_m, y_east_m, alt_up_m]")
            if any(a >= b for a, b in zip(lo, hi)):
                self.fail(f"{key}.max", f"max {list(hi)} must exceed min {list(lo)} in every axis",
                          "swap or correct the corners")
            known = self.boolean(t, key, "known_to_leader", True)
            vel = (0.0, 0.0, 0.0)
            if "velocity_mps" in t:
                vel = self.vec3(t, key, "velocity_mps", "[v_north_mps, v_east_mps, v_up_mps]")
            travel = None
            if "travel_m" in t:
                travel = self.number(t, key, "travel_m", lo=0.0, lo_open=True)
                if not any(vel):
                    self.fail(f"{key}.travel_m", "a box without a velocity does not travel",
                              "add velocity_mps = [v_north, v_east, v_up] or remove travel_m")
            out.append(Box.from_corners(cfg_to_ned(lo), cfg_to_ned(hi), name, known, cfg_to_ned(vel), travel))
        return out

    def goal(self, doc):
        t = self.table(doc, "goal", {"position", "radius_m", "follower_tolerance_m", "time_limit_s",
                                     "settle_s"})
        pos = self.vec3(t, "goal", "position", "[x_north_m, y_east_m, alt_up_m]")
        g = Goal(pos_ned_m=tuple(cfg_to_ned(pos).tolist()),
                 radius_m=self.number(t, "goal", "radius_m", lo=0.0, lo_open=True),
                 follower_tolerance_m=self.number(t, "goal", "follower_tolerance_m", 1.0, lo=0.0,
                                                  lo_open=True),
                 time_limit_s=self.number(t, "goal", "time_limit_s", 120.0, lo=0.0, lo_open=True),
                 settle_s=self.number(t, "goal", "settle_s", 2.0, lo=0.0))
        return pos, g

    def settings_table(self, pl, key: str) -> Mapping[str, Any]:
        sub = key.split(".")[1]
        t = pl.get(sub, {})
        if not isinstance(t, dict):
            self.fail(key, f"expected a table, got {t!r}", f"write [{key}] with setting = value lines")
        out = {}
        for k, val in t.items():
            if isinstance(val, dict):
                self.fail(f"{key}.{k}", "nested tables are not settings", "use plain values")
            if isinstance(val, list):
                val = tuple(val)
            out[k] = val
        return MappingProxyType(out)

    def faults(self, doc, vehicles: list[VehicleSpec]) -> list[Fault]:
        names = [v.name for v in vehicles]
        out = []
        for i, t in enumerate(self.array_of_tables(doc, "fault")):
            key = f"fault[{i}]"
            self.no_unknown(t, key, {"vehicle", "kind", "at_s"})
            veh = self.string(t, key, "vehicle")
            if veh not in names:
                self.fail(f"{key}.vehicle", f"no vehicle named {veh!r}", f"use one of: {', '.join(names)}")
            kind_s = self.string(t, key, "kind")
            try:
                kind = FaultKind(kind_s)
            except ValueError:
                self.fail(f"{key}.kind", f"unknown fault kind {kind_s!r}",
                          f"use one of: {', '.join(k.value for k in FaultKind)}")
            out.append(Fault(veh, kind, self.number(t, key, "at_s", lo=0.0)))
        return out

    def expectations(self, doc) -> tuple[Expectations, dict[str, Expectations]]:
        """``[expect]`` and, per loop with an ``[expect.<loop>]`` sub-table, ``[expect]`` overridden by it."""
        fields_ = {f.name: f for f in dataclasses.fields(Expectations)}
        t = self.table(doc, "expect", set(fields_) | set(LOOPS), required=False)

        def read(tab, key, base: dict) -> dict:
            kw = dict(base)
            for k, f in fields_.items():
                if k not in tab:
                    continue
                if isinstance(f.default, bool):
                    kw[k] = self.boolean(tab, key, k, f.default)
                elif k == "surface_margin_m":
                    kw[k] = self.number(tab, key, k, lo=0.0)
                else:
                    kw[k] = self.number(tab, key, k, lo=0.0, lo_open=True)
            return kw

        base = read(t, "expect", {})
        by_loop = {}
        for loop in LOOPS:
            if loop in t:
                key = f"expect.{loop}"
                sub = t[loop]
                if not isinstance(sub, dict):
                    self.fail(key, f"expected a table, got {type(sub).__name__}",
                              f"write [{key}] with the keys that differ in the {loop} loop")
                self.no_unknown(sub, key, set(fields_))
                by_loop[loop] = Expectations(**read(sub, key, base))
        return Expectations(**base), by_loop
