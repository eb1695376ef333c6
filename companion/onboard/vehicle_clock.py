"""Vehicle time from the autopilot's time fields (pure code: local times are arguments).

The shared clock between vehicles is vehicle time in unix seconds (docs/ARCHITECTURE.md, "Frames and time
between vehicles"): the autopilot's boot epoch (SYSTEM_TIME ``time_unix_usec - time_boot_ms``) plus its
``time_boot_ms``. Telemetry only says what the vehicle time *was* when a message left; the streamer
needs it *now*, between messages, and a simulator may run faster or slower than real time. So this
fits ``time_boot = rate * local + offset`` over a sliding window of (local receive time, time_boot)
pairs. Network delay makes the receive times late, never early, so the fit uses the lower envelope:
per window bucket the pair with the smallest ``local - time_boot/rate`` lag.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class VehicleClockSettings:
    """Attributes
    ----------
    window_s : float
        Local seconds of samples the rate fit uses.
    bucket_s : float
        One sample per bucket survives (the least delayed one).
    min_span_s : float
        Below this span of samples the rate is assumed 1 (real time).
    rate_bounds : tuple of float
        Plausible vehicle-time rates (sim speedups); outside them the fit is ignored.
    """

    window_s: float = 10.0
    bucket_s: float = 0.25
    min_span_s: float = 2.0
    rate_bounds: tuple[float, float] = (0.05, 20.0)


class VehicleClock:
    """Maps a local monotonic time to the vehicle's ``time_boot`` and unix time."""

    def __init__(self, settings: VehicleClockSettings = VehicleClockSettings()):
        self.s = settings
        self._buckets: deque[tuple[int, float, float]] = deque()   # (bucket index, local, boot)
        self._boot_epoch_unix_s: float | None = None
        self.rate = 1.0
        self._ref: tuple[float, float] | None = None     # (local, boot) anchor of the fit
        self.resets = 0

    def set_boot_epoch(self, time_unix_s: float, time_boot_s: float) -> None:
        """From SYSTEM_TIME: the unix time at which ``time_boot`` was 0."""
        if math.isfinite(time_unix_s) and math.isfinite(time_boot_s) and time_unix_s > 0:
            self._boot_epoch_unix_s = time_unix_s - time_boot_s

    def add(self, local_s: float, time_boot_s: float) -> None:
        """One message: received at local monotonic ``local_s`` carrying ``time_boot_s``."""
        if not (math.isfinite(local_s) and math.isfinite(time_boot_s)):
            return
        if self._buckets and time_boot_s + 1.0 < self._buckets[-1][2]:
            self._buckets.clear()     # the autopilot rebooted (or time_boot_ms wrapped)
            self.resets += 1
        b = int(local_s // self.s.bucket_s)
        changed = True
        if self._buckets and self._buckets[-1][0] == b:
            _, l0, t0 = self._buckets[-1]
            # keep the least delayed: the largest time_boot for its local time
            if time_boot_s - self.rate * local_s > t0 - self.rate * l0:
                self._buckets[-1] = (b, local_s, time_boot_s)
            else:
                changed = False
        else:
            self._buckets.append((b, local_s, time_boot_s))
        while self._buckets and self._buckets[0][1] < local_s - self.s.window_s:
            self._buckets.popleft()
            changed = True
        if changed or self._ref is None:   # the fit is a function of the buckets alone: refit only on a change
            self._fit()

    def _fit(self) -> None:
        pts = list(self._buckets)
        if not pts:
            self._ref = None
            return
        span = pts[-1][1] - pts[0][1]
        rate = 1.0
        if span >= self.s.min_span_s and len(pts) >= 3:
            n = len(pts)
            ml = sum(p[1] for p in pts) / n
            mt = sum(p[2] for p in pts) / n
            sll = sum((p[1] - ml) ** 2 for p in pts)
            slt = sum((p[1] - ml) * (p[2] - mt) for p in pts)
            if sll > 0:
                r = slt / sll
                if self.s.rate_bounds[0] <= r <= self.s.rate_bounds[1]:
                    rate = r
        self.rate = rate
        # anchor on the least delayed recent sample (the lower envelope); recent, so that a small rate
        # error does not grow over the whole window
        recent = [(p[1], p[2]) for p in pts if p[1] >= pts[-1][1] - self.s.min_span_s]
        self._ref = max(recent, key=lambda lp: lp[1] - rate * lp[0])

    def time_boot_s(self, local_s: float) -> float | None:
        """Estimated vehicle ``time_boot`` at local monotonic ``local_s``; None before any sample."""
        if self._ref is None:
            return None
        l0, t0 = self._ref
        return t0 + self.rate * (local_s - l0)

    def unix_s(self, local_s: float) -> float | None:
        """Estimated vehicle time in unix seconds at ``local_s``; None before SYSTEM_TIME."""
        tb = self.time_boot_s(local_s)
        if tb is None or self._boot_epoch_unix_s is None:
            return None
        return self._boot_epoch_unix_s + tb


def vehicle_timeout_s(timeout_s: float, max_s: float, rate: float) -> float:
    """Local seconds to wait for something the autopilot sends on its own clock (its 1 Hz heartbeat):
    ``timeout_s`` of vehicle time when that clock runs slower than real time (a loaded simulator,
    ``rate`` < 1), at most ``max_s``; never less than ``timeout_s`` (a fast simulator, ``rate`` > 1,
    does not shorten it)."""
    r = rate if math.isfinite(rate) and rate > 0.0 else 1.0
    return max(float(timeout_s), min(float(max_s), float(timeout_s) / min(1.0, r)))
