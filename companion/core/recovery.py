"""Recovery of a follower stuck away from its slot: a reference path back to it.

A follower flies forwards only (``v_tau >= 0``), so a follower past its slot, or caught in a pocket
between boxes, can settle in a hover its short-horizon MPC never leaves. The formation step
(``companion.core.formation``) watches the slot error; when it stays above ``StepConfig.stuck_err_m``
without shrinking by ``stuck_progress_m`` for ``stuck_s``, the follower gets a *recovery reference*
from :func:`recovery_reference` and its MPC flies that reference (slot ``[0, 0, 0]``, the successor's
MPC) until it is back within ``recover_done_m`` of its slot target.

The reference: the visibility-graph path (``companion.core.visgraph.shortest_path``) from the follower
to its slot target round the boxes inflated by ``clearance_m``, flown as turn-in-place then straight
legs at ``speed_mps`` (turning round is how a forward-only vehicle gets back behind itself), ending in a
hover at the target. Without a graph path the straight line is used (the MPC still keeps clear).
Pure code: no clock, no I/O.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from companion.core.elements import Element, Trajectory, TransitionLimits
from companion.core.obstacles import Box
from companion.core.visgraph import PathStatus, shortest_path

_LIMITS = TransitionLimits()
TURN_RATE_RADPS = 1.0
HOVER_S = 1.0e4


def waypoints_to(start_ned_m, target_ned_m, boxes: Sequence[Box], clearance_m: float,
                 alt_min_m: float | None = None) -> np.ndarray:
    """Waypoints (k, 3) from ``start`` to ``target`` round ``boxes`` inflated by ``clearance_m`` (the
    straight line when the graph finds no path)."""
    start, target = np.asarray(start_ned_m, float), np.asarray(target_ned_m, float)
    inflated = [b.inflated(clearance_m) for b in boxes if not b.moving]
    try:
        gp = shortest_path(start, target, inflated, alt_min_m=alt_min_m)
    except ValueError:
        gp = None
    if gp is not None and gp.status is PathStatus.FOUND and len(gp.path_ned_m) >= 2:
        return np.asarray(gp.path_ned_m, float)
    return np.array([start, target])


def path_trajectory(t0_s: float, yaw_rad: float, pts: np.ndarray, speed_mps: float = 1.0,
                    limits: TransitionLimits = _LIMITS) -> Trajectory:
    """Turn in place towards each next waypoint, fly the leg (climbing or descending along it), stop;
    then hover at the last point. Legs end within the speed ramps' distance of their waypoints."""
    els = []
    psi = float(yaw_rad)
    for a, b in zip(pts[:-1], pts[1:]):
        d = b - a
        lxy = float(np.hypot(d[0], d[1]))
        length = float(np.linalg.norm(d))
        if length < 0.05:
            continue
        if lxy > 0.05:
            heading = math.atan2(d[1], d[0])
            turn = (heading - psi + math.pi) % (2 * math.pi) - math.pi
            if abs(turn) > 1e-3:
                t_turn = abs(turn) / TURN_RATE_RADPS
                els.append(Element(0.0, 0.0, math.copysign(TURN_RATE_RADPS, turn), t_turn))
            psi = heading
        t_leg = length / speed_mps
        els.append(Element(speed_mps * lxy / length, -speed_mps * d[2] / length, 0.0, t_leg))
        els.append(Element(0.0, 0.0, 0.0, 0.5))   # stop at the waypoint
    els.append(Element(0.0, 0.0, 0.0, HOVER_S))
    return Trajectory(t0_s, tuple(np.asarray(pts[0], float)), float(yaw_rad), tuple(els), 0.0, 0.0, limits)


def recovery_reference(t0_s: float, pos_ned_m, yaw_rad: float, target_ned_m, boxes: Sequence[Box],
                       clearance_m: float, speed_mps: float = 1.0, alt_min_m: float | None = None,
                       limits: TransitionLimits = _LIMITS) -> Trajectory:
    """The reference a stuck follower flies back to its slot target (see the module docstring)."""
    pts = waypoints_to(pos_ned_m, target_ned_m, boxes, clearance_m, alt_min_m)
    return path_trajectory(t0_s, yaw_rad, pts, speed_mps, limits)
