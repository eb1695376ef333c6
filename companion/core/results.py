"""Result objects shared by every solver in the planning core.

Every solve returns a result with a status that the caller checks; a failed solve carries a safe
fallback, never NaN.
"""
from __future__ import annotations

import enum


class SolveStatus(enum.Enum):
    """Outcome of one planner/MPC solve."""

    OK = "ok"                      # converged, all constraints met (checked independently)
    SUBOPTIMAL = "suboptimal"      # iteration/time limit, but the plan is feasible and finite: usable
    FALLBACK = "fallback"          # solve failed; the result holds the tail of the previous plan
    INFEASIBLE = "infeasible"      # no feasible plan and no fallback (caller must hover / land)
    NO_PATH = "no_path"            # leader: the visibility graph has no path to the goal

    @property
    def usable(self) -> bool:
        """True when the result's trajectory may be flown."""
        return self in (SolveStatus.OK, SolveStatus.SUBOPTIMAL, SolveStatus.FALLBACK)
