"""The leader's flown history: the elements it executed since its first plan, plus its current plan.

Followers place their slots on this composite trajectory (thesis eq. 6.1 looks back along the path the
leader actually flew), so it must splice plans exactly at the instant the leader switched.

Usage::

    h = History(initial_plan)
    restarted = h.follow(t_s, new_plan)    # splice, or start afresh when new_plan does not continue it
    slot_target(h.composite(), slot, t_s)

The composite is integrated from the first plan's start through the executed elements, so a plan can be
spliced only if it starts where the composite is at the switch (position and velocity, within
:data:`CONTINUITY_TOL_M` / :data:`CONTINUITY_TOL_MPS`). A plan from the measured state (a leader that
was reset to its measurement, and any plan made from that state: a slow solve's plan, a stop-and-hover)
does not; :meth:`History.follow` then starts the history afresh from it, as after a reset.
"""
from __future__ import annotations

import numpy as np

from companion.core.elements import Element, Trajectory

#: How far a new plan may start from the composite and still be spliced onto it, m and m/s (numerical
#: agreement: a plan made from the current plan's prediction starts on it to about 1e-9).
CONTINUITY_TOL_M = 1e-3
CONTINUITY_TOL_MPS = 1e-3


class History:
    """The leader's executed elements since its first plan, plus its current plan, as one Trajectory."""

    def __init__(self, first: Trajectory):
        self.first = first
        self.done: list[Element] = []
        self.plan = first
        self._cache: Trajectory | None = first

    def adopt(self, t_s: float, plan: Trajectory) -> None:
        """The leader switched to ``plan`` at ``t_s``: keep the old plan's elements up to ``t_s``."""
        self.done.extend(elements_until(self.plan, t_s))
        self.plan = plan
        self._cache = None

    def continues(self, t_s: float, plan: Trajectory) -> bool:
        """Does ``plan`` start, at ``t_s``, where the composite is (position and velocity)?"""
        a, b = self.composite().sample(t_s), plan.sample(t_s)
        return (float(np.linalg.norm(np.asarray(a.pos_ned_m) - np.asarray(b.pos_ned_m))) <= CONTINUITY_TOL_M
                and float(np.linalg.norm(np.asarray(a.vel_ned_mps) - np.asarray(b.vel_ned_mps)))
                <= CONTINUITY_TOL_MPS)

    def follow(self, t_s: float, plan: Trajectory, restart: bool = False) -> bool:
        """The leader switched to ``plan`` at ``t_s``: splice it (:meth:`adopt`) if it continues the
        composite, else (or with ``restart``) start the history afresh from ``plan``. Returns True when
        the history restarted."""
        if not restart and self.continues(t_s, plan):
            self.adopt(t_s, plan)
            return False
        self.first = plan
        self.done = []
        self.plan = plan
        self._cache = plan
        return True

    def composite(self) -> Trajectory:
        if self._cache is None:
            f = self.first
            self._cache = Trajectory(f.t0_s, f.pos0_ned_m, f.yaw0_rad, tuple(self.done) + self.plan.elements,
                                     f.v0_tau_mps, f.v0_nu_mps, f.limits)
        return self._cache


def elements_until(plan: Trajectory, t_s: float) -> list[Element]:
    """``plan``'s elements from its start to ``t_s`` (the last one cut at ``t_s``; extended past the end)."""
    out, t = [], plan.t0_s
    for e in plan.elements:
        if t + e.duration_s >= t_s - 1e-12:
            if t_s - t > 1e-9:
                out.append(Element(e.v_tau_mps, e.v_nu_mps, e.omega_radps, t_s - t))
            return out
        out.append(e)
        t += e.duration_s
    if t_s - t > 1e-9 and plan.elements:
        last = plan.elements[-1]
        out.append(Element(last.v_tau_mps, last.v_nu_mps, last.omega_radps, t_s - t))
    return out
