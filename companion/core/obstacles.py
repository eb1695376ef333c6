"""Axis-aligned box obstacles: exact distances (numpy) and smooth distances (CasADi).

All coordinates are NED metres. The thesis replaced boxes by circumscribed spheres; we use the true
distance to the box, smoothed for the optimiser.
"""
from __future__ import annotations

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
    """

    lo_ned_m: tuple[float, float, float]
    hi_ned_m: tuple[float, float, float]
    name: str = ""
    known_to_leader: bool = True

    def __post_init__(self):
        lo, hi = np.asarray(self.lo_ned_m, float), np.asarray(self.hi_ned_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ValueError(f"box {self.name!r}: corners must be 3 finite numbers")
        if np.any(lo > hi):
            raise ValueError(f"box {self.name!r}: lo {lo} must be <= hi {hi} in every axis")

    @staticmethod
    def from_corners(a, b, name: str = "", known_to_leader: bool = True) -> "Box":
        a, b = np.asarray(a, float), np.asarray(b, float)
        return Box(tuple(np.minimum(a, b)), tuple(np.maximum(a, b)), name, known_to_leader)

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.lo_ned_m) + np.asarray(self.hi_ned_m))

    @property
    def half_extent(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.hi_ned_m) - np.asarray(self.lo_ned_m))

    def inflated(self, margin_m: float) -> "Box":
        m = np.full(3, float(margin_m))
        return Box(tuple(np.asarray(self.lo_ned_m) - m), tuple(np.asarray(self.hi_ned_m) + m),
                   self.name, self.known_to_leader)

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
