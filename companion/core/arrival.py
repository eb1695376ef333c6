"""Has the formation arrived? The one definition the leader's finish check and the flight metrics share.

Slot targets are thesis eq. 6.1 on the leader's *flown path* (:func:`flown_path`, from its recorded
positions): ``p`` metres of arc behind the leader's progress along it, ``q`` right of the path's heading
there, ``r`` up. Hover jitter adds no arc length and a drift back at the goal neither moves the targets
nor turns their heading, which is taken from the path, never from the velocity.

:func:`arrival` decides, at one time, whether the leader is within the goal radius of the goal
(``[goal] radius_m``) and each follower within ``[goal] follower_tolerance_m`` of its slot target. The
leader's companion calls it on its own state history and its followers' latest states
(``companion/onboard/planner_loop.py``, ``_check_finish``; it finishes only after ``settle_s`` of
``all_arrived``); ``companion/ground/report.py`` calls it on the ground-truth tracks at the end of the
flight (``all_reached_goal``). Pure: times and histories are arguments.

Use::

    a = arrival(t_s, leader_t_s, leader_pos_ned_m, start_yaw_rad, goal_ned_m, 0.6,
                {"f1": (f1_pos_ned_m, slot_f1)}, 1.0)
    a.all_arrived, a.leader_goal_distance_m, a.slot_error_m["f1"]
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Protocol

import numpy as np


class SlotLike(Protocol):
    """A follower's slot (thesis eq. 6.1): ``p_m`` behind, ``q_m`` right, ``r_m`` up."""

    p_m: float
    q_m: float
    r_m: float


@dataclass(frozen=True)
class FlownPath:
    """The leader's flown path as a polyline parametrised by arc length (see :func:`flown_path`).

    Attributes
    ----------
    t_s : ndarray, shape (k,)
        Times at which the kept points were reached, s (increasing).
    s_m : ndarray, shape (k,)
        Arc length at the kept points, m (increasing).
    pos_ned_m : ndarray, shape (k, 3)
        The kept points, NED m.
    start_yaw_rad : float
        Heading the path is extended with before its start, rad.
    """

    t_s: np.ndarray
    s_m: np.ndarray
    pos_ned_m: np.ndarray
    start_yaw_rad: float

    def arc_length_at(self, t_s) -> np.ndarray:
        """Progress along the path at time(s) ``t_s``, m (constant while the leader makes no progress)."""
        return np.interp(t_s, self.t_s, self.s_m)

    def point_at(self, s_m) -> np.ndarray:
        """Point(s) at arc length ``s_m`` (n,) -> (n, 3); before 0 the path goes straight back along the
        start heading, after its end it stays at the last point."""
        s_m = np.atleast_1d(np.asarray(s_m, float))
        out = np.stack([np.interp(np.clip(s_m, 0.0, self.s_m[-1]), self.s_m, self.pos_ned_m[:, i])
                        for i in range(3)], axis=1)
        back = s_m < 0.0
        if np.any(back):
            h = np.array([math.cos(self.start_yaw_rad), math.sin(self.start_yaw_rad), 0.0])
            out[back] = self.pos_ned_m[0] + s_m[back, None] * h
        return out

    def heading_at(self, s_m, half_window_m: float = 0.15) -> np.ndarray:
        """Horizontal heading of the path at arc length(s) ``s_m``, rad.

        The direction of the chord between the points ``half_window_m`` before and after (the tangent at
        the chord's middle on an arc; averages position noise); where the horizontal chord is shorter than
        ``half_window_m`` (a vertical piece, or the path's end) the window widens backwards; before the
        path's start and on a path without horizontal progress, the start heading.
        """
        s_m = np.atleast_1d(np.asarray(s_m, float))
        out = np.full(len(s_m), float(self.start_yaw_rad))
        for i, s in enumerate(s_m):
            if s < 0.0:
                continue
            lo, hi = s - half_window_m, min(s + half_window_m, float(self.s_m[-1]))
            while True:
                a, b = self.point_at([max(lo, 0.0), hi])
                d = b[:2] - a[:2]
                if math.hypot(*d) >= half_window_m or lo <= 0.0:
                    break
                lo -= half_window_m
            if math.hypot(*d) > 1e-6:
                out[i] = math.atan2(d[1], d[0])
        return out

    def slot_targets(self, slot: SlotLike, t_s) -> np.ndarray:
        """Thesis eq. 6.1 on the flown path: ``p`` metres of arc behind the leader's progress at ``t_s``,
        ``q`` to the right of the path's heading there, ``r`` up; shape (n, 3)."""
        s_back = self.arc_length_at(np.atleast_1d(np.asarray(t_s, float))) - slot.p_m
        base = self.point_at(s_back)
        psi = self.heading_at(s_back)
        return base + np.stack([-slot.q_m * np.sin(psi), slot.q_m * np.cos(psi), np.full(len(psi), -slot.r_m)],
                               axis=1)


def flown_path(t_s, pos_ned_m, start_yaw_rad: float, min_step_m: float = 0.05,
               smooth_s: float = 0.4) -> FlownPath:
    """The leader's flown path from its recorded track, robust to hover jitter and drift at the goal.

    The positions are first averaged over a centred window of ``smooth_s`` (narrower at the track's
    ends; position noise; on a 1 m turn at 1 m/s the window moves the path by about a centimetre). A point is then kept when it lies at
    least ``min_step_m`` ahead of the last kept point along the direction of travel (the start heading
    for the first step). Hover jitter therefore adds (almost) no arc length, and a leader drifting back
    (overshoot at the goal, wind) neither moves the path back nor turns its heading round, also while it
    descends there (a point behind the last one horizontally keeps only its height): the slot targets stay
    where the formation's path put them. No heading is taken from the velocity.
    """
    t = np.asarray(t_s, float)
    raw = np.asarray(pos_ned_m, float)
    if smooth_s > 0 and len(t) > 2:
        c = np.vstack([np.zeros((1, 3)), np.cumsum(raw, axis=0)])
        hw = np.minimum.reduce([np.full(len(t), smooth_s / 2), t - t[0], t[-1] - t])  # symmetric at the ends
        lo = np.searchsorted(t, t - hw - 1e-9, side="left")
        hi = np.searchsorted(t, t + hw + 1e-9, side="right")
        pos = (c[hi] - c[lo]) / (hi - lo)[:, None]
    else:
        pos = raw
    kept_t, kept = [float(t[0])], [pos[0]]
    direction = np.array([math.cos(start_yaw_rad), math.sin(start_yaw_rad), 0.0])
    h_direction = direction[:2].copy()       # the last horizontal direction of travel
    for k in range(1, len(t)):
        p = pos[k]
        if float((p[:2] - kept[-1][:2]) @ h_direction) < 0.0:
            # horizontally backwards (a leader drifting back while it descends or climbs at the goal): the
            # path keeps the height change but does not go back, so its heading is not turned round
            p = np.array([kept[-1][0], kept[-1][1], p[2]])
        d = p - kept[-1]
        dist = float(np.linalg.norm(d))
        if dist < min_step_m or float(d @ direction) < min_step_m * 0.5:
            continue
        direction = d / dist
        h = float(np.hypot(d[0], d[1]))
        if h >= 0.5 * min_step_m:
            h_direction = d[:2] / h
        kept_t.append(float(t[k]))
        kept.append(p)
    kept = np.asarray(kept)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(kept, axis=0), axis=1))])
    return FlownPath(np.asarray(kept_t), s, kept, float(start_yaw_rad))


@dataclass(frozen=True)
class Arrival:
    """Where the formation stands against its goal at one time (see :func:`arrival`).

    Attributes
    ----------
    leader_goal_distance_m : float
        The leader's (last recorded) position to the goal, m.
    leader_arrived : bool
        ``leader_goal_distance_m <= goal_radius_m``.
    slot_error_m : mapping of str to float
        Each follower's distance to its slot target on the flown path, m.
    follower_arrived : mapping of str to bool
        ``slot_error_m <= follower_tolerance_m`` per follower.
    """

    leader_goal_distance_m: float
    leader_arrived: bool
    slot_error_m: Mapping[str, float]
    follower_arrived: Mapping[str, bool]

    @property
    def all_arrived(self) -> bool:
        """The leader and every follower given arrived."""
        return self.leader_arrived and all(self.follower_arrived.values())


def arrival(t_s: float, leader_t_s, leader_pos_ned_m, start_yaw_rad: float, goal_ned_m, goal_radius_m: float,
            followers: Mapping[str, tuple[np.ndarray, SlotLike]], follower_tolerance_m: float) -> Arrival:
    """Whether the leader and the given followers have arrived at time ``t_s``.

    Parameters
    ----------
    t_s : float
        The time the followers' slot targets are taken at, s (the leader's progress along its path then).
    leader_t_s, leader_pos_ned_m : array_like, shapes (n,), (n, 3)
        The leader's recorded positions up to ``t_s`` (increasing times); the last one is its position.
    start_yaw_rad : float
        The formation's start heading (the flown path is extended straight back along it).
    goal_ned_m : array_like, shape (3,)
        The leader's goal.
    goal_radius_m : float
        ``[goal] radius_m``.
    followers : mapping of str to (position NED m, slot)
        The followers to check (stopped or lost ones left out by the caller).
    follower_tolerance_m : float
        ``[goal] follower_tolerance_m``.
    """
    lt = np.asarray(leader_t_s, float)
    lp = np.asarray(leader_pos_ned_m, float).reshape(-1, 3)
    if len(lt) == 0:
        raise ValueError("arrival needs at least one leader position")
    d_goal = float(np.linalg.norm(lp[-1] - np.asarray(goal_ned_m, float)))
    err: dict[str, float] = {}
    if followers:
        path = flown_path(lt, lp, start_yaw_rad)
        for name, (pos, slot) in followers.items():
            tgt = path.slot_targets(slot, float(t_s))[0]
            err[name] = float(np.linalg.norm(np.asarray(pos, float) - tgt))
    return Arrival(d_goal, d_goal <= goal_radius_m, err, {n: e <= follower_tolerance_m for n, e in err.items()})
