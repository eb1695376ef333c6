"""The leader's flown history: the elements it executed since its first plan, plus its current plan.

Followers place their slots on this composite trajectory (thesis eq. 6.1 looks back along the path the
leader actually flew), so it must splice plans exactly at the instant the leader switched.
"""
from __future__ import annotations

from companion.core.elements import Element, Trajectory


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
