"""Landing as a formation manoeuvre: every vehicle touches down clear of the others.

A formation lands where it hovers at the goal. Vehicles whose footprints overlap (a vertical column:
a follower straight above the leader or another follower) would land onto each other if they all
descended straight down. :func:`landing_offsets` moves such vehicles sideways first: a deterministic
rule of the scenario's slots alone, so every companion computes the same offsets without talking.

How to use it
-------------
1. ``offsets = landing_offsets(layout, radii, clearance_m)`` once (``layout``: each vehicle's place in
   the formation frame, ``(p, q, r)`` of its slot, the leader ``(0, 0, 0)``).
2. At landing, a vehicle hovering at ``pos`` with yaw ``yaw`` calls :func:`landing_plan` with its offset:
   a plan that turns towards its landing point, flies there at its altitude and stops (a plain hover
   when its offset is zero); once the plan has ended it descends (the autopilot's LAND).

With the leader's plan at hand (the formation flew it), :func:`landing_points` applies the same rule to
where the formation really hovers (its slot targets on that plan, closer together than the nominal slots
when the leader climbed or turned before the goal) and gives every vehicle its landing point;
``offset_to(pos, yaw, point)`` is then the offset for :func:`landing_plan` (it also takes out the
vehicle's tracking error: it lands at its point, not beside it).

Rule
----
Vehicles are placed lowest first (ties: the order given). A vehicle keeps its footprint when it is at
least ``r_i + r_j + clearance_m`` horizontally from every footprint placed before it; otherwise it is
moved to the nearest free point on rings of ``clearance_m`` steps around its slot, trying first the
side away from the formation's centre, then the others (12 directions per ring). Vehicles placed later
are higher, so a vehicle moving sideways at its altitude passes over the lower ones' descent.
Pure code: no clock, no I/O.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from companion.core.elements import Element, Trajectory, TransitionLimits

_DIRECTIONS = 12
_MAX_RINGS = 40
_LIMITS = TransitionLimits()


def landing_offsets(layout: Mapping[str, Sequence[float]], radii: Mapping[str, float],
                    clearance_m: float = 0.5) -> dict[str, np.ndarray]:
    """Horizontal landing offset of every vehicle in the formation frame ``(forward_m, right_m)``.

    Parameters
    ----------
    layout : mapping name -> (p, q, r)
        Slot of each vehicle (p behind, q right, r up; the leader ``(0, 0, 0)``), in landing priority
        order for vehicles at the same height.
    radii : mapping name -> float
        Vehicle radii, m.
    clearance_m : float
        Horizontal surface gap kept between landed vehicles, m (> 0; also the ring step).

    Returns
    -------
    dict name -> array (2,)
        Zero for vehicles that land straight down.
    """
    if not clearance_m > 0:
        raise ValueError(f"landing clearance must be > 0, got {clearance_m}")
    names = list(layout)
    fp = {n: np.array([-float(layout[n][0]), float(layout[n][1])]) for n in names}   # forward, right
    centre = np.mean([fp[n] for n in names], axis=0) if names else np.zeros(2)
    order = sorted(names, key=lambda n: (float(layout[n][2]), names.index(n)))
    placed: dict[str, np.ndarray] = {}

    def free(n, xy):
        return all(np.linalg.norm(xy - placed[m]) >= radii[n] + radii[m] + clearance_m - 1e-9 for m in placed)

    out = {}
    for n in order:
        home = fp[n]
        spot = home
        if not free(n, home):
            away = home - centre
            a0 = math.atan2(away[1], away[0]) if np.linalg.norm(away) > 1e-6 else math.pi / 2   # right
            spot = None
            for k in range(1, _MAX_RINGS + 1):
                ring = k * clearance_m
                for j in sorted(range(_DIRECTIONS), key=lambda j: min(j, _DIRECTIONS - j)):
                    a = a0 + 2 * math.pi * j / _DIRECTIONS
                    cand = home + ring * np.array([math.cos(a), math.sin(a)])
                    if free(n, cand):
                        spot = cand
                        break
                if spot is not None:
                    break
            if spot is None:
                raise ValueError(f"no landing place for {n!r} within {_MAX_RINGS * clearance_m} m")
        placed[n] = spot
        out[n] = spot - home
    return out


def landing_points(leader_plan: Trajectory, t_s: float, layout: Mapping[str, Sequence[float]],
                   radii: Mapping[str, float], clearance_m: float = 0.5) -> dict[str, np.ndarray]:
    """Where every vehicle lands (NED north, east), from where the formation really hovers at ``t_s``.

    The slots are along the leader's path (``companion.core.follower.slot_target``: ``p`` metres of arc
    length behind), so a formation whose leader climbed or turned before the goal hovers closer together
    than its nominal ``(p, q, r)``: a follower 4 m behind a leader that descended to the goal hovers above
    and about 1 m behind it, not 4 m. Landing offsets computed from the nominal slots would then let it
    descend next to the leader. Here the layout is each vehicle's slot target on ``leader_plan`` at
    ``t_s`` (the leader's own position for the leader), in the leader's heading frame, and
    :func:`landing_offsets` separates the footprints of that layout. Every companion holds the same
    leader plan (the one the leader publishes) and the formation hovers (the targets do not change with
    ``t_s``), so all compute the same points without talking.

    Parameters
    ----------
    leader_plan : Trajectory
        The leader's plan with the path it flew (its published composite).
    t_s : float
        When the formation lands, s (on ``leader_plan``'s time axis).
    layout : mapping name -> (p, q, r)
        Every vehicle's slot, the leader ``(0, 0, 0)`` (order: the landing priority at equal heights).
    radii : mapping name -> float
    clearance_m : float
        Horizontal surface gap kept between landed vehicles, m.

    Returns
    -------
    dict name -> array (2,)
        Landing point (north, east), m; a vehicle flies there at its altitude, then descends.
    """
    from companion.core.follower import Slot, slot_target

    lead = leader_plan.sample(t_s)
    c, s_ = math.cos(lead.yaw_rad), math.sin(lead.yaw_rad)
    actual, target = {}, {}
    for n, (p, q, r) in layout.items():
        if abs(p) < 1e-9 and abs(q) < 1e-9 and abs(r) < 1e-9:
            pos = np.asarray(lead.pos_ned_m, float)
        else:
            pos = np.asarray(slot_target(leader_plan, Slot(float(p), float(q), float(r)), t_s).pos_ned_m, float)
        d = pos - np.asarray(lead.pos_ned_m, float)
        fwd, right = d[0] * c + d[1] * s_, -d[0] * s_ + d[1] * c
        actual[n] = (-fwd, right, -d[2])
        target[n] = pos[:2]
    offsets = landing_offsets(actual, radii, clearance_m)
    out = {}
    for n, off in offsets.items():
        out[n] = target[n] + np.array([off[0] * c - off[1] * s_, off[0] * s_ + off[1] * c])
    return out


def clear_of_footprints(point_ne_m, radius_m: float, footprints: Sequence[tuple[Sequence[float], Sequence[float]]],
                        clearance_m: float = 0.5) -> np.ndarray:
    """The landing point nearest ``point_ne_m`` that keeps ``radius_m + clearance_m`` from every footprint.

    ``footprints``: horizontal rectangles ``(lo_ne, hi_ne)`` where other vehicles may stand (a lost peer
    that landed somewhere in its region, ``companion.core.lost``), already widened by their radius. The
    point itself when it is clear; otherwise the first clear point on rings of ``clearance_m`` steps round
    it, trying first the direction away from the footprints' centre (12 directions per ring). Raises
    ``ValueError`` when nothing within ``_MAX_RINGS`` rings is clear.
    """
    p0 = np.asarray(point_ne_m, float)[:2]
    rects = [(np.asarray(lo, float)[:2], np.asarray(hi, float)[:2]) for lo, hi in footprints]
    need = float(radius_m) + float(clearance_m)

    def free(xy):
        return all(float(np.linalg.norm(np.maximum(np.maximum(lo - xy, xy - hi), 0.0))) >= need - 1e-9
                   for lo, hi in rects)

    if free(p0):
        return p0
    if not clearance_m > 0:
        raise ValueError(f"landing clearance must be > 0, got {clearance_m}")
    centre = np.mean([0.5 * (lo + hi) for lo, hi in rects], axis=0)
    away = p0 - centre
    a0 = math.atan2(away[1], away[0]) if np.linalg.norm(away) > 1e-6 else 0.0
    for k in range(1, _MAX_RINGS + 1):
        for j in sorted(range(_DIRECTIONS), key=lambda j: min(j, _DIRECTIONS - j)):
            a = a0 + 2 * math.pi * j / _DIRECTIONS
            cand = p0 + k * clearance_m * np.array([math.cos(a), math.sin(a)])
            if free(cand):
                return cand
    raise ValueError(f"no landing place clear of the footprints within {_MAX_RINGS * clearance_m} m")


def offset_to(pos_ned_m, yaw_rad: float, point_ne_m) -> np.ndarray:
    """The ``(forward_m, right_m)`` offset in the heading ``yaw_rad`` from ``pos_ned_m`` to the horizontal
    point ``point_ne_m`` (the inverse of :func:`landing_point`)."""
    d = np.asarray(point_ne_m, float)[:2] - np.asarray(pos_ned_m, float)[:2]
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c])


def landing_point(pos_ned_m, yaw_rad: float, offset_fr_m) -> np.ndarray:
    """Where a vehicle at ``pos_ned_m`` heading ``yaw_rad`` lands with its formation-frame ``offset``
    (NED, at its current altitude: it descends from there)."""
    f, r = float(offset_fr_m[0]), float(offset_fr_m[1])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    p = np.asarray(pos_ned_m, float).copy()
    p[0] += f * c - r * s
    p[1] += f * s + r * c
    return p


def landing_plan(t0_s: float, pos_ned_m, yaw_rad: float, offset_fr_m, speed_mps: float = 0.5,
                 limits: TransitionLimits = _LIMITS, hover_s: float = 1.0e4) -> Trajectory:
    """The sideways move before the descent: turn towards the landing point, fly there at the current
    altitude at ``speed_mps``, stop and hover (a plain hover for a zero offset). Its end position is the
    landing point within 1 cm; the move's duration is ``plan.element_start_times_s[-1] - t0_s``."""
    target = landing_point(pos_ned_m, yaw_rad, offset_fr_m)
    d = np.asarray(target - np.asarray(pos_ned_m, float))
    dist = float(np.hypot(d[0], d[1]))
    if dist < 0.05:
        return Trajectory.hover(t0_s, pos_ned_m, yaw_rad, hover_s, limits=limits)
    heading = math.atan2(d[1], d[0])
    turn = (heading - yaw_rad + math.pi) % (2 * math.pi) - math.pi
    t_turn = max(abs(turn) / 1.0, 0.1)   # at most 1 rad/s
    turn_el = Element(0.0, 0.0, turn / t_turn, t_turn)

    def plan(t_move):
        return Trajectory(t0_s, pos_ned_m, yaw_rad, (turn_el, Element(speed_mps, 0.0, 0.0, t_move),
                                                    Element(0.0, 0.0, 0.0, hover_s)), 0.0, 0.0, limits)

    def along(t_move):   # distance covered along the heading once stopped
        p = plan(t_move).sample(t0_s + t_turn + t_move + 30.0).pos_ned_m
        return float(np.dot(p[:2] - np.asarray(pos_ned_m, float)[:2], [math.cos(heading), math.sin(heading)]))

    lo, hi = 0.0, dist / speed_mps + 10.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if along(mid) < dist:
            lo = mid
        else:
            hi = mid
    return plan(0.5 * (lo + hi))


def landing_trajectory(t0_s: float, pos_ned_m, yaw_rad: float, offset_fr_m, ground_z_ned_m: float,
                       speed_mps: float = 0.5, descent_mps: float = 0.7, pause_s: float = 1.0,
                       limits: TransitionLimits = _LIMITS, rest_s: float = 1.0e4) -> Trajectory:
    """The whole landing as one plan (the fast loop's model of the autopilot's LAND): the sideways move
    of :func:`landing_plan`, a pause of ``pause_s``, a descent at ``descent_mps`` that stops with the
    vehicle's centre at the ground (within 1 cm), then rest. The descent starts at
    ``landing_descent_start_s(plan)``."""
    move = landing_plan(t0_s, pos_ned_m, yaw_rad, offset_fr_m, speed_mps, limits, hover_s=rest_s)
    moving = move.elements[:-1]   # without its final hover
    els0 = (*moving, Element(0.0, 0.0, 0.0, pause_s))
    z0 = float(np.asarray(pos_ned_m, float)[2])
    drop = float(ground_z_ned_m) - z0   # > 0: down
    if drop <= 0.01:
        return move

    def plan(t_down):
        return Trajectory(t0_s, pos_ned_m, yaw_rad, (*els0, Element(0.0, -descent_mps, 0.0, t_down),
                                                    Element(0.0, 0.0, 0.0, rest_s)), 0.0, 0.0, limits)

    t_start = t0_s + sum(e.duration_s for e in els0)
    lo, hi = 0.0, drop / descent_mps + 10.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if plan(mid).sample(t_start + mid + 30.0).pos_ned_m[2] - z0 < drop:
            lo = mid
        else:
            hi = mid
    return plan(0.5 * (lo + hi))


def landing_descent_start_s(plan: Trajectory) -> float:
    """When the descent of a :func:`landing_trajectory` starts (its end for a plain hover), s."""
    starts = plan.element_start_times_s
    return float(starts[-2]) if len(starts) >= 2 else float(plan.t0_s)
