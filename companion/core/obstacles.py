"""Axis-aligned box obstacles: exact distances (numpy) and smooth distances (CasADi).

All coordinates are NED metres. The thesis replaced boxes by circumscribed spheres; we use the true
distance to the box, smoothed for the optimiser.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in NED metres.

    Attributes
    ----------
    lo_ned_m, hi_ned_m : tuple of 3 floats
        Opposite corners with ``lo <= hi`` component-wise.
    name : str
        For logs and plots.
    known_to_leader : bool
        False for obstacles only the followers' short-horizon sensing sees (thesis figs. 7.7-7.9).
    velocity_ned_mps : tuple of 3 floats
        Constant velocity of a moving box, NED m/s (zeros: static).
    travel_m : float or None
        With a velocity: the box goes back and forth over this distance from its start along it.
    t0_s : float
        The time at which the box is at its corners (the motion's epoch), s, in the time base of the
        code that asks where it is: 0 (the flight's start) in the scenario and the fast loop; the
        deployed service re-bases it to vehicle time (``retimed``).
    """

    lo_ned_m: tuple[float, float, float]
    hi_ned_m: tuple[float, float, float]
    name: str = ""
    known_to_leader: bool = True
    velocity_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    travel_m: float | None = None
    t0_s: float = 0.0

    def __post_init__(self):
        if self._plain_valid():
            return
        lo, hi = np.asarray(self.lo_ned_m, float), np.asarray(self.hi_ned_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ValueError(f"box {self.name!r}: corners must be 3 finite numbers")
        if np.any(lo > hi):
            raise ValueError(f"box {self.name!r}: lo {lo} must be <= hi {hi} in every axis")
        v = np.asarray(self.velocity_ned_mps, float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"box {self.name!r}: velocity must be 3 finite numbers")
        if self.travel_m is not None and not (self.travel_m > 0 and math.isfinite(self.travel_m)):
            raise ValueError(f"box {self.name!r}: travel_m must be > 0")
        if not math.isfinite(self.t0_s):
            raise ValueError(f"box {self.name!r}: t0_s must be finite")

    @staticmethod
    def from_corners(a, b, name: str = "", known_to_leader: bool = True, velocity_ned_mps=(0.0, 0.0, 0.0),
                     travel_m: float | None = None) -> "Box":
        a, b = np.asarray(a, float), np.asarray(b, float)
        return Box(tuple(np.minimum(a, b)), tuple(np.maximum(a, b)), name, known_to_leader,
                   tuple(float(x) for x in velocity_ned_mps), travel_m)

    def _plain_valid(self) -> bool:
        """The checks of ``__post_init__`` in scalar arithmetic, for corners and velocity given as tuples of 3
        plain numbers (the common case: boxes made per formation step); False: let the general checks
        decide (and raise)."""
        fields = (self.lo_ned_m, self.hi_ned_m, self.velocity_ned_mps)
        if not all(type(f) is tuple and len(f) == 3 and all(type(v) in (float, int) for v in f) for f in fields):
            return False
        if not all(math.isfinite(v) for f in fields for v in f):
            return False
        if any(a > b for a, b in zip(self.lo_ned_m, self.hi_ned_m)):
            return False
        return (self.travel_m is None or (self.travel_m > 0 and math.isfinite(self.travel_m))) and \
            math.isfinite(self.t0_s)

    # -- motion: the corners above are the position at t = t0_s (0: the flight's start) -----------------
    @property
    def moving(self) -> bool:
        return bool(np.any(np.asarray(self.velocity_ned_mps) != 0.0))

    def retimed(self, t0_s: float) -> "Box":
        """The same box and motion with its epoch at ``t0_s`` (e.g. the flight's start in vehicle time)."""
        return dataclasses.replace(self, t0_s=float(t0_s))

    def offset_at(self, t_s) -> np.ndarray:
        """Displacement from the position at ``t0_s`` at time(s) ``t_s``, shape (3,) or (n, 3), NED metres.

        Constant velocity; with ``travel_m`` the box goes back and forth along its velocity between its
        start position and ``travel_m`` metres from it (it bounces at both ends, same speed)."""
        t = np.asarray(t_s, float) - self.t0_s
        v = np.asarray(self.velocity_ned_mps, float)
        if self.travel_m is None or not self.moving:
            return t[..., None] * v
        speed = float(np.linalg.norm(v))
        s = np.mod(speed * t, 2.0 * self.travel_m)
        d = np.where(s <= self.travel_m, s, 2.0 * self.travel_m - s)
        return d[..., None] * (v / speed)

    def centers_at(self, ts) -> np.ndarray:
        """Centres at times ``ts`` (n,), shape (n, 3)."""
        return self.center + self.offset_at(np.asarray(ts, float).reshape(-1))

    def at(self, t_s: float) -> "Box":
        """The box where it is at ``t_s``, as a static box."""
        o = self.offset_at(float(t_s))
        return Box(tuple(np.asarray(self.lo_ned_m) + o), tuple(np.asarray(self.hi_ned_m) + o), self.name,
                   self.known_to_leader)

    def swept(self, t0_s: float, t1_s: float, dt_s: float = 0.25) -> "Box":
        """A static box covering every position of this box over ``[t0_s, t1_s]`` (itself if static)."""
        if not self.moving:
            return self
        ts = np.append(np.arange(t0_s, t1_s, dt_s), t1_s)
        o = self.offset_at(ts)
        return Box(tuple(np.asarray(self.lo_ned_m) + o.min(axis=0)), tuple(np.asarray(self.hi_ned_m) + o.max(axis=0)),
                   self.name, self.known_to_leader)

    def distance_at(self, p_ned_m, ts) -> np.ndarray:
        """Signed distance of points ``p`` (n, 3) at times ``ts`` (n,) to the moving box, (n,)."""
        p = np.asarray(p_ned_m, float).reshape(-1, 3)
        d = np.abs(p - self.centers_at(ts)) - self.half_extent
        return np.linalg.norm(np.maximum(d, 0.0), axis=-1) + np.minimum(np.max(d, axis=-1), 0.0)

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.lo_ned_m) + np.asarray(self.hi_ned_m))

    @property
    def half_extent(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.hi_ned_m) - np.asarray(self.lo_ned_m))

    def inflated(self, margin_m: float) -> "Box":
        m = np.full(3, float(margin_m))
        return dataclasses.replace(self, lo_ned_m=tuple(np.asarray(self.lo_ned_m) - m),
                                   hi_ned_m=tuple(np.asarray(self.hi_ned_m) + m))

    def vertices(self) -> np.ndarray:
        """The 8 corners, shape (8, 3)."""
        lo, hi = self.lo_ned_m, self.hi_ned_m
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def distance(self, p_ned_m) -> np.ndarray:
        """Signed Euclidean distance from point(s) ``p`` (shape (3,) or (n, 3)) to the box surface.

        Positive outside, negative inside (minus the depth to the nearest face).
        """
        p = np.asarray(p_ned_m, float)
        d = np.abs(p - self.center) - self.half_extent
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=-1)
        inside = np.minimum(np.max(d, axis=-1), 0.0)
        return outside + inside

    def contains(self, p_ned_m) -> np.ndarray:
        return self.distance(p_ned_m) <= 0.0


MOVING_HORIZON_S = 8.0     # a static planner (the leader's) avoids where moving boxes go this far ahead


def predicted_boxes(boxes, t_s: float, horizon_s: float = MOVING_HORIZON_S) -> tuple[Box, ...]:
    """The boxes as a planner without time in its obstacle model sees them at ``t_s``: static boxes as
    they are, each moving box as the static box covering its predicted positions over
    ``[t_s, t_s + horizon_s]`` (``Box.swept``). Same order and count as ``boxes``."""
    return tuple(b.swept(t_s, t_s + horizon_s) if b.moving else b for b in boxes)


MOVING_MARGIN_S = 2.0      # a planner's timing may shift this much: the windows of ``windowed_boxes`` grow by it


def windowed_boxes(boxes, t_s: float, ref_t_s, ref_pos_ned_m, reach_m: float,
                   horizon_s: float = MOVING_HORIZON_S, margin_s: float = MOVING_MARGIN_S) -> tuple[Box, ...]:
    """The boxes as a planner without time in its obstacle model sees them at ``t_s``, given where it
    expects to be when: its reference path ``ref_pos_ned_m`` (n, 3) at times ``ref_t_s`` (n,) (the plan
    being flown, or the straight line to the goal).

    A moving box matters only while the reference comes within ``reach_m`` of where the box *is at that
    time*; it becomes the static box covering its positions over that window (grown by ``margin_s`` on
    both sides, within ``[t_s, t_s + horizon_s]``), or over ``margin_s`` around the reference's closest
    approach when it never comes that near. So a box shuttling back and forth across the leg is seen
    where it will be when the planner passes, not over its whole shuttle range (``predicted_boxes``).
    Static boxes are returned as they are; same order and count as ``boxes``.
    """
    ts = np.asarray(ref_t_s, float).reshape(-1)
    pos = np.asarray(ref_pos_ned_m, float).reshape(-1, 3)
    t_end = t_s + horizon_s
    keep = (ts >= t_s - 1e-9) & (ts <= t_end + 1e-9)
    ts, pos = ts[keep], pos[keep]
    out = []
    for b in boxes:
        if not b.moving:
            out.append(b)
            continue
        if len(ts) == 0:
            out.append(b.swept(t_s, t_end))
            continue
        d = b.distance_at(pos, ts)
        near = ts[d <= reach_m]
        if len(near) == 0:
            near = ts[[int(np.argmin(d))]]
        lo, hi = max(t_s, float(near.min()) - margin_s), min(t_end, float(near.max()) + margin_s)
        out.append(b.swept(lo, max(lo, hi)))
    return tuple(out)


GROUND_DEPTH_M = 100.0     # thickness of the ground box under the ground's surface
GROUND_MARGIN_M = 1000.0   # the ground box reaches this far beyond the points it must cover


def ground_box(ground_z_ned_m: float, points_ned_m, margin_m: float = GROUND_MARGIN_M) -> Box:
    """The ground as a box obstacle: its top face at ``ground_z_ned_m`` (NED z of the ground), reaching
    ``margin_m`` beyond the horizontal extent of ``points_ned_m`` (n, 3) and ``GROUND_DEPTH_M`` down.

    Planners that keep clear of boxes (the follower MPC) then keep clear of the ground like of any
    other obstacle: the clearance to it is the altitude above the ground minus the vehicle's radius.
    """
    p = np.asarray(points_ned_m, float).reshape(-1, 3)
    lo_xy, hi_xy = p[:, :2].min(axis=0) - margin_m, p[:, :2].max(axis=0) + margin_m
    z = float(ground_z_ned_m)
    return Box((float(lo_xy[0]), float(lo_xy[1]), z), (float(hi_xy[0]), float(hi_xy[1]), z + GROUND_DEPTH_M),
               "ground", True)


def box_distance_smooth_casadi(p, box: Box, eps_m: float = 0.02):
    """Smooth approximation of the outside distance to ``box`` for CasADi expressions.

    ``sqrt(sum(softplus(d_i)^2) + eps^2) - eps`` with ``d = |p - c| - h`` and a smooth |.|; it
    over-estimates nothing by more than about ``eps`` outside and stays positive, monotone and
    differentiable inside (where the optimiser must never be). Per docs/MPC.md, eps of 1-3 cm works with
    interior-point solvers; 1 mm makes them cycle.
    """
    import casadi as ca

    c = ca.DM(box.center.tolist())
    h = ca.DM(box.half_extent.tolist())
    diff = p - c
    absd = ca.sqrt(diff * diff + eps_m * eps_m) - eps_m
    d = absd - h
    # smooth max(d, 0): 0.5 (d + sqrt(d^2 + eps^2))
    pos = 0.5 * (d + ca.sqrt(d * d + eps_m * eps_m))
    return ca.sqrt(ca.sumsqr(pos) + eps_m * eps_m) - eps_m
