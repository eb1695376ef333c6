"""World files for the simulator and the ground truth it keeps.

A world file is a scenario file (docs/ARCHITECTURE.md): the simulator reads ``[[vehicle]]`` (``name``,
``start``, ``radius_m``, optional ``yaw_deg``), ``[[obstacle]]`` (``name``, ``min``, ``max``) and ``[world]``
(``ground_alt_m``, which must be 0, and the optional ``origin = [lat_deg, lon_deg, alt_amsl_m]``), checks the
goal's position against the boxes, and ignores the planning tables. It refuses every file the companion's
scenario loader refuses for its world content (docs/SIMULATOR.md, "World files"). Positions in files are ``[x_north_m, y_east_m, alt_up_m]``; internally NED.

The ground truth is the independent judge of every flight: contacts are computed from the true
positions and the configured vehicle sizes, never from what a companion reports. Moving boxes
(``velocity_mps``, optional ``travel_m``: back and forth over that distance) are judged where they are at
each physics tick; their corners are their position at simulator time ``[world].motion_start_s`` (default 0;
the simulator's time is every simulated autopilot's ``time_boot``, so the companions, which read the same
file, know it too).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: vehicle keys the simulator reads, and the companion-only keys it accepts without reading
_VEHICLE_KEYS = {"name", "start", "radius_m", "yaw_deg"}
_VEHICLE_COMPANION_KEYS = {"role", "slot", "config"}
_OBSTACLE_KEYS = {"name", "min", "max", "known_to_leader", "velocity_mps", "travel_m"}
#: top-level tables of a scenario file (the simulator reads vehicle, obstacle, world and goal.position)
_TOP_LEVEL = {"scenario", "world", "vehicle", "obstacle", "formation", "goal", "planner", "fault", "expect"}
_WORLD_KEYS = {"ground_alt_m", "origin", "motion_start_s"}   # origin: the simulator's geodetic reference
#                                                                (lat, lon, alt AMSL)


class WorldError(ValueError):
    """A world file or world argument is invalid; the message names the file, the key and the fix."""


def cfg_to_ned(p) -> np.ndarray:
    """``[x_north, y_east, alt_up]`` -> NED (the sim's own copy; it must not import the companion)."""
    p = np.asarray(p, float)
    return p * np.array([1.0, 1.0, -1.0])


@dataclass(frozen=True)
class VehicleSpec:
    name: str
    start_ned_m: tuple[float, float, float]
    radius_m: float = 0.3
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class BoxObstacle:
    """A box; ``lo``/``hi`` are its corners at sim time ``t0_s``. A moving box has a constant velocity (NED
    m/s) and, with ``travel_m``, goes back and forth over that distance from its start along it."""

    name: str
    lo_ned_m: tuple[float, float, float]
    hi_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    travel_m: float | None = None
    t0_s: float = 0.0

    @property
    def moving(self) -> bool:
        return any(v != 0.0 for v in self.velocity_ned_mps)

    def offset_at(self, t_s: float) -> np.ndarray:
        """Displacement from the position at ``t0_s`` at time ``t_s``, NED metres."""
        v = np.asarray(self.velocity_ned_mps, float)
        if not self.moving:
            return np.zeros(3)
        t = t_s - self.t0_s
        if self.travel_m is None:
            return v * t
        speed = float(np.linalg.norm(v))
        s = float(np.mod(speed * t, 2.0 * self.travel_m))
        d = s if s <= self.travel_m else 2.0 * self.travel_m - s
        return d * v / speed

    def distance(self, p_ned: np.ndarray, t_s: float = 0.0) -> np.ndarray:
        """Signed distance from points ``(n,3)`` to the box at time ``t_s`` (negative inside)."""
        lo, hi = np.asarray(self.lo_ned_m), np.asarray(self.hi_ned_m)
        c, h = 0.5 * (lo + hi) + self.offset_at(t_s), 0.5 * (hi - lo)
        d = np.abs(p_ned - c) - h
        return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(np.max(d, axis=-1), 0.0)


@dataclass(frozen=True)
class World:
    vehicles: tuple[VehicleSpec, ...]
    obstacles: tuple[BoxObstacle, ...] = ()
    origin_lat_deg: float = 47.397742
    origin_lon_deg: float = 8.545594
    origin_alt_m: float = 488.0
    source: str = "<default>"

    @staticmethod
    def default(n: int, spacing_m: float = 3.0, radius_m: float = 0.3) -> "World":
        """``n`` vehicles in a row along east, ``spacing_m`` apart, on the ground (like PX4 multi-SITL)."""
        if n < 1:
            raise WorldError("--vehicles: must be at least 1")
        return World(tuple(VehicleSpec(f"uav{i + 1}", (0.0, spacing_m * i, 0.0), radius_m) for i in range(n)))

    def ned_to_geodetic(self, p_ned) -> tuple[float, float, float]:
        """Flat-earth conversion around the world origin: (lat_deg, lon_deg, alt_amsl_m)."""
        r_earth = 6378137.0
        lat = self.origin_lat_deg + math.degrees(p_ned[0] / r_earth)
        lon = self.origin_lon_deg + math.degrees(p_ned[1] / (r_earth * math.cos(math.radians(self.origin_lat_deg))))
        return lat, lon, self.origin_alt_m - p_ned[2]


def _vec3(value, where: str, fix: str) -> tuple[float, float, float]:
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise WorldError(f"{where}: expected 3 finite numbers, got {value!r}; fix: {fix}")
    return tuple(float(v) for v in value)


def _number(value, where: str, fix: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise WorldError(f"{where}: expected a finite number, got {value!r}; fix: {fix}")
    return float(value)


def load_world(path: str | Path) -> World:
    """Parse and validate a world/scenario file. Raises :class:`WorldError` naming file, key and fix."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise WorldError(f"{path}: file not found; fix: give the path of a TOML world file "
                         f"(see config/scenarios/)") from None
    except OSError as exc:
        raise WorldError(f"{path}: cannot read ({exc}); fix: check the path and permissions") from None
    return loads_world(text, str(path))


def loads_world(text: str, where: str = "<world>") -> World:
    """Validate world/scenario TOML ``text`` (``where`` names it in messages); see :func:`load_world`.

    Everything a world file says about the world (top-level tables, vehicles, obstacles, the ground,
    the goal's position) is checked as the companion's scenario loader checks it, so that a file one
    of them refuses the other refuses too (tests/test_world_parity.py). Companion-only content
    (roles, slots, planner settings) is the companion's to judge; the simulator only ignores it.
    """
    path = where
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(f"{path}: not valid TOML ({exc}); fix the syntax at that line") from None
    unknown_tables = set(data) - _TOP_LEVEL
    if unknown_tables:
        raise WorldError(f"{path}: {min(unknown_tables)}: unknown table; fix: remove it or use one of "
                         f"{', '.join(sorted(_TOP_LEVEL))}")
    world_tab = data.get("world", {})
    if not isinstance(world_tab, dict):
        raise WorldError(f"{path}: world: expected a table; fix: write [world] with keys")
    unknown = set(world_tab) - _WORLD_KEYS
    if unknown:
        raise WorldError(f"{path}: world.{min(unknown)}: unknown key; fix: use only {sorted(_WORLD_KEYS)}")
    ground_alt = _number(world_tab.get("ground_alt_m", 0.0), f"{path}: world.ground_alt_m", "ground_alt_m = 0")
    motion_start = _number(world_tab.get("motion_start_s", 0.0), f"{path}: world.motion_start_s", "motion_start_s = 0")
    if motion_start < 0:
        raise WorldError(f"{path}: world.motion_start_s: must be >= 0, got {motion_start}; fix: use a value >= 0")
    if ground_alt != 0.0:
        raise WorldError(f"{path}: world.ground_alt_m: {ground_alt} is not supported by the simulator, whose "
                         f"ground is at altitude 0; fix: set it to 0 and shift every altitude by {-ground_alt}")
    vehicles_raw = data.get("vehicle", [])
    if not isinstance(vehicles_raw, list) or not all(isinstance(v, dict) for v in vehicles_raw):
        raise WorldError(f"{path}: vehicle: expected an array of tables; fix: write each vehicle as [[vehicle]]")
    if not vehicles_raw:
        raise WorldError(f"{path}: [[vehicle]]: at least one vehicle table is required; fix: add "
                         f"[[vehicle]] name = \"uav1\" start = [0, 0, 0]")
    vehicles, names = [], set()
    for i, v in enumerate(vehicles_raw):
        where = f"{path}: vehicle[{i}]"
        unknown = set(v) - _VEHICLE_KEYS - _VEHICLE_COMPANION_KEYS
        if unknown:
            raise WorldError(f"{where}: unknown key(s) {sorted(unknown)}; fix: use only "
                             f"{sorted(_VEHICLE_KEYS | _VEHICLE_COMPANION_KEYS)}")
        name = v.get("name", f"uav{i + 1}")
        if not isinstance(name, str) or not name or name in names:
            raise WorldError(f"{where}.name: {name!r} must be a unique non-empty string; fix: rename it")
        names.add(name)
        if "start" not in v:
            raise WorldError(f"{where}.start: missing; fix: start = [x_north_m, y_east_m, alt_up_m]")
        start = _vec3(v["start"], f"{where}.start", "start = [x_north_m, y_east_m, alt_up_m]")
        if start[2] != ground_alt:
            raise WorldError(f"{where}.start: altitude {start[2]} is not on the ground ({ground_alt} m); vehicles "
                             f"start on the ground; fix: set the third number to {ground_alt}")
        radius = v.get("radius_m", 0.3)
        if not isinstance(radius, (int, float)) or isinstance(radius, bool) or not 0 < radius < 10:
            raise WorldError(f"{where}.radius_m: {radius!r} must be a number in (0, 10) metres; fix: give the "
                             f"vehicle's physical radius")
        yaw = v.get("yaw_deg", 0.0)
        if not isinstance(yaw, (int, float)) or isinstance(yaw, bool) or not math.isfinite(yaw):
            raise WorldError(f"{where}.yaw_deg: {yaw!r} must be a finite number of degrees; fix: yaw_deg = 0")
        vehicles.append(VehicleSpec(name, tuple(cfg_to_ned(start)), float(radius), math.radians(yaw)))
    for a in range(len(vehicles)):
        for b in range(a + 1, len(vehicles)):
            d = float(np.linalg.norm(np.subtract(vehicles[a].start_ned_m, vehicles[b].start_ned_m)))
            if d < vehicles[a].radius_m + vehicles[b].radius_m:
                raise WorldError(f"{path}: vehicle[{b}].start: {vehicles[b].name!r} overlaps {vehicles[a].name!r} "
                                 f"at the start ({d:.2f} m apart); fix: move the start positions apart")
    obstacles_raw = data.get("obstacle", [])
    if not isinstance(obstacles_raw, list) or not all(isinstance(o, dict) for o in obstacles_raw):
        raise WorldError(f"{path}: obstacle: expected an array of tables; fix: write each box as [[obstacle]]")
    obstacles = []
    for i, o in enumerate(obstacles_raw):
        where = f"{path}: obstacle[{i}]"
        unknown = set(o) - _OBSTACLE_KEYS
        if unknown:
            raise WorldError(f"{where}: unknown key(s) {sorted(unknown)}; fix: use only {sorted(_OBSTACLE_KEYS)}")
        name = o.get("name", f"box{i}")
        if not isinstance(name, str):
            raise WorldError(f"{where}.name: expected a string, got {name!r}; fix: name = \"...\"")
        if not isinstance(o.get("known_to_leader", True), bool):
            raise WorldError(f"{where}.known_to_leader: expected true/false, got {o['known_to_leader']!r}; "
                             f"fix: write true or false")
        for key in ("min", "max"):
            if key not in o:
                raise WorldError(f"{where}.{key}: missing; fix: {key} = [x_north_m, y_east_m, alt_up_m]")
        lo = _vec3(o["min"], f"{where}.min", "min = [x, y, alt]")
        hi = _vec3(o["max"], f"{where}.max", "max = [x, y, alt]")
        if any(a >= b for a, b in zip(lo, hi)):
            raise WorldError(f"{where}.max: max {list(hi)} must exceed min {list(lo)} in every axis; fix: swap or "
                             f"correct the corners")
        vel = (0.0, 0.0, 0.0)
        if "velocity_mps" in o:
            vel = _vec3(o["velocity_mps"], f"{where}.velocity_mps", "velocity_mps = [v_north, v_east, v_up]")
        travel = None
        if "travel_m" in o:
            travel = _number(o["travel_m"], f"{where}.travel_m", "travel_m = <metres>")
            if not travel > 0:
                raise WorldError(f"{where}.travel_m: must be > 0, got {travel}; fix: use a value > 0")
            if not any(vel):
                raise WorldError(f"{where}.travel_m: a box without a velocity does not travel; fix: add "
                                 f"velocity_mps = [v_north, v_east, v_up] or remove travel_m")
        a, b = cfg_to_ned(lo), cfg_to_ned(hi)
        box = BoxObstacle(name, tuple(np.minimum(a, b)), tuple(np.maximum(a, b)),
                          tuple(float(x) for x in cfg_to_ned(vel)), travel, motion_start)
        for k, v in enumerate(vehicles):
            if float(box.distance(np.asarray(v.start_ned_m)[None, :], box.t0_s)[0]) <= v.radius_m:   # at its corners
                raise WorldError(f"{path}: vehicle[{k}].start: vehicle {v.name!r} starts inside obstacle "
                                 f"{name!r}; fix: move the start or the obstacle")
        obstacles.append(box)
    goal = data.get("goal")
    if isinstance(goal, dict) and "position" in goal:
        g = cfg_to_ned(_vec3(goal["position"], f"{path}: goal.position", "position = [x, y, alt]"))
        for box in obstacles:
            if float(box.distance(g[None, :], box.t0_s)[0]) <= 0.0:
                raise WorldError(f"{path}: goal.position: inside obstacle {box.name!r}; fix: move the goal out "
                                 f"of the box")
    origin = world_tab.get("origin", [47.397742, 8.545594, 488.0])
    origin = _vec3(origin, f"{path}: world.origin", "origin = [lat_deg, lon_deg, alt_amsl_m]")
    return World(tuple(vehicles), tuple(obstacles), origin[0], origin[1], origin[2], str(path))


@dataclass
class Contact:
    kind: str            # "vehicle" or "obstacle"
    a: str
    b: str
    t_start_s: float
    t_end_s: float
    min_distance_m: float  # centre distance (vehicle) or centre-to-box distance (obstacle)


@dataclass
class GroundTruth:
    """Contacts and minimum separations from true positions, updated every physics tick."""

    world: World
    track_period_s: float = 0.1
    contacts: list[Contact] = field(default_factory=list)

    def __post_init__(self):
        n = len(self.world.vehicles)
        self.names = [v.name for v in self.world.vehicles]
        self.radii = np.array([v.radius_m for v in self.world.vehicles])
        self.min_sep = np.full((n, n), np.inf)
        self.min_obs = np.full((n, max(len(self.world.obstacles), 1)), np.inf)
        self._open: dict[tuple, Contact] = {}
        self.track: list[list[float]] = []
        self._next_track_s = 0.0
        self.t_s = 0.0
        iu = np.triu_indices(n, 1)
        self._iu = iu
        self._pair_limit = (self.radii[:, None] + self.radii[None, :])[iu]

    def update(self, t_s: float, pos_ned: np.ndarray, airborne: np.ndarray) -> None:
        """Record separations and contacts at time ``t_s``; vehicles resting on the ground at their
        start are still judged (a take-off into another vehicle counts)."""
        self.t_s = t_s
        n = pos_ned.shape[0]
        if n > 1:
            diff = pos_ned[:, None, :] - pos_ned[None, :, :]
            dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
            np.minimum(self.min_sep, dist, out=self.min_sep)
            d = dist[self._iu]
            touching = d < self._pair_limit
            for k in np.flatnonzero(touching):
                i, j = self._iu[0][k], self._iu[1][k]
                self._touch(("vehicle", i, j), t_s, float(d[k]))
            self._release("vehicle", {(self._iu[0][k], self._iu[1][k]) for k in np.flatnonzero(touching)}, t_s)
        hits = set()
        for j, box in enumerate(self.world.obstacles):
            d = box.distance(pos_ned, t_s)   # a moving box where it is now
            np.minimum(self.min_obs[:, j], d, out=self.min_obs[:, j])
            for i in np.flatnonzero(d < self.radii):
                hits.add((i, j))
                self._touch(("obstacle", i, j), t_s, float(d[i]))
        self._release("obstacle", hits, t_s)
        if t_s >= self._next_track_s:
            self._next_track_s = t_s + self.track_period_s
            self.track.append([round(t_s, 3)] + [round(float(v), 3) for v in pos_ned.ravel()])

    def _touch(self, key, t_s, d):
        c = self._open.get(key)
        if c is None:
            kind, i, j = key
            b = self.names[j] if kind == "vehicle" else self.world.obstacles[j].name
            c = Contact(kind, self.names[i], b, t_s, t_s, d)
            self._open[key] = c
            self.contacts.append(c)
        c.t_end_s = t_s
        c.min_distance_m = min(c.min_distance_m, d)

    def _release(self, kind, active, t_s):
        for key in [k for k in self._open if k[0] == kind and (k[1], k[2]) not in active]:
            del self._open[key]

    def summary(self) -> dict:
        n = len(self.names)
        pairs = {}
        for i in range(n):
            for j in range(i + 1, n):
                pairs[f"{self.names[i]}-{self.names[j]}"] = round(float(self.min_sep[i, j]), 4)
        clear = {}
        for i in range(n):
            for j, box in enumerate(self.world.obstacles):
                clear[f"{self.names[i]}-{box.name}"] = round(float(self.min_obs[i, j] - self.radii[i]), 4)
        return {
            "sim_time_s": round(self.t_s, 3),
            "vehicles": [{"name": v.name, "radius_m": v.radius_m} for v in self.world.vehicles],
            "collisions": len(self.contacts),
            "vehicle_contacts": sum(c.kind == "vehicle" for c in self.contacts),
            "obstacle_contacts": sum(c.kind == "obstacle" for c in self.contacts),
            "contacts": [c.__dict__ for c in self.contacts],
            "min_separation_m": min(pairs.values()) if pairs else None,
            "min_separation_by_pair_m": pairs,
            "min_obstacle_clearance_m": min(clear.values()) if clear else None,
            "min_obstacle_clearance_by_pair_m": clear,
            "track_columns": ["t_s"] + [f"{nm}_{a}" for nm in self.names for a in ("n", "e", "d")],
            "track": self.track,
        }
