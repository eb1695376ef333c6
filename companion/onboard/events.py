"""The companion's event log: one JSON object per line (``<vehicle>.jsonl`` in the run folder).

Plans, solves, decisions, phases and stream statistics are written here as they happen, each line
flushed at once, so a monitor can follow the file and a run can be replayed from it. Trajectories are
stored as base64 of their versioned compact bytes (``Trajectory.to_bytes``); ``traj_from_b64`` reads
them back. This module is the public reading side of the log for ground tools.
"""
from __future__ import annotations

import base64
import enum
import json
import math
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from companion.core.elements import Trajectory


class EventLog:
    """Thread-safe JSONL writer (one object per line, flushed at once so a monitor can follow it)."""

    def __init__(self, path: Path, clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", encoding="utf-8")
        self._lock = threading.Lock()
        self._clock = clock

    def write(self, ev: str, **fields) -> None:
        doc = {"ev": ev, "t_mono": round(self._clock(), 4), "t_wall": round(time.time(), 4)}
        doc.update(fields)
        line = json.dumps(doc, default=_json_default, allow_nan=False) + "\n"
        with self._lock:
            if not self._f.closed:
                self._f.write(line)
                self._f.flush()

    def close(self) -> None:
        with self._lock:
            self._f.close()


def _json_default(x):
    if isinstance(x, np.ndarray):
        return [_finite_or_none(float(v)) for v in x.ravel()]
    if isinstance(x, (np.floating, np.integer)):
        return _finite_or_none(float(x))
    if isinstance(x, enum.Enum):
        return x.value
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _finite_or_none(v: float):
    return v if math.isfinite(v) else None


def _clean(v):
    """JSON-safe float (None for inf/nan)."""
    return None if v is None or not math.isfinite(float(v)) else float(v)


def traj_b64(tr: Trajectory) -> str:
    return base64.b64encode(tr.to_bytes()).decode("ascii")


def traj_from_b64(s: str) -> Trajectory:
    return Trajectory.from_bytes(base64.b64decode(s))


def restamp(tr: Trajectory, t0_s: float) -> Trajectory:
    """The same trajectory starting at ``t0_s`` instead of ``tr.t0_s``."""
    return Trajectory(t0_s, tr.pos0_ned_m, tr.yaw0_rad, tr.elements, tr.v0_tau_mps, tr.v0_nu_mps, tr.limits)
