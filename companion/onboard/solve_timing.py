"""Wall-clock and CPU time of planner calls, measured around them in the I/O layer.

A planner's own ``solve_time_s`` is wall time: on a shared or overloaded computer it includes the time the
planner thread waited for a core. ``SolveTimer`` measures both the wall time (``time.perf_counter``) and
the CPU time of the calling thread (``time.thread_time``) of the calls made through it, so a flight log
tells CPU starvation (wall much larger than CPU) from work (the two alike). The CPU clock is read inside
the wall-clock interval, so the CPU time never exceeds the wall time (up to the clocks' resolution).

Usage::

    timer = SolveTimer()
    res = timer.wrap(lambda: planner.replan(...))()   # or pass timer.wrap(fn) to whoever calls fn
    spent = timer.take()    # SolveTime of the last call made since the last take(), or None
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class SolveTime:
    """Wall-clock and thread CPU time of one planner call, s."""

    wall_s: float
    cpu_s: float


class SolveTimer:
    """Times the calls made through ``wrap`` (one thread at a time: the planner thread)."""

    def __init__(self) -> None:
        self._last: SolveTime | None = None

    def wrap(self, fn: Callable[..., T]) -> Callable[..., T]:
        """``fn`` timed: each call records its ``SolveTime`` (also when it raises)."""

        def timed(*args, **kwargs):
            w0 = time.perf_counter()
            c0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                c1 = time.thread_time()
                w1 = time.perf_counter()
                self._last = SolveTime(w1 - w0, c1 - c0)

        return timed

    def take(self) -> SolveTime | None:
        """The time of the last call since the previous ``take`` (None when nothing was called), cleared."""
        out, self._last = self._last, None
        return out
