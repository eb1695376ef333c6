"""Where the autopilot's local frame sits in the shared world frame (pure code, no clock, no I/O).

An autopilot's LOCAL_POSITION_NED is relative to *its* local origin (PX4: the EKF origin, which stood
tens of centimetres off a vehicle resting on the ground; ArduPilot: the first GPS fix of the boot, which
may be metres from where the vehicle stands for a second flight). The companion therefore never assumes
that origin is the vehicle's start. Before take-off, with the vehicle on the ground, disarmed or landed,
it averages LOCAL_POSITION_NED over a short window while the vehicle stands at its surveyed start
(``home`` in the config, world NED) and latches

    offset_ned_m = home_world_ned_m - mean(local position)         world = local + offset

which it then adds to every received position and subtracts from every position it sends.

Use::

    latch = OriginLatch(settings, home_world_ned_m)
    for each LOCAL_POSITION_NED sample:  latch.add(t_s, pos_local_ned_m, vel_local_ned_mps)
    offset = latch.result(t_now_s)     # FrameOffset, or raises OriginError (why, in words)

The latch refuses (``OriginError``) when it has too few samples over the window, when the vehicle is
moving (any speed sample above ``rest_speed_mps``, or the positions spread more than ``max_spread_m``),
or when the vehicle stands farther from its expected local position (by default the local origin, i.e.
where the autopilot booted) than the horizontal / vertical start tolerances: then it is not at its
configured start, and a frame latched there would put it where it is not.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


class OriginError(Exception):
    """The frame offset cannot be latched (the message says why and what to do)."""


@dataclass(frozen=True)
class OriginSettings:
    """How the frame offset is latched on the ground.

    Attributes
    ----------
    window_s : float
        Averaging window, s of the sample times (default 1.0).
    min_samples : int
        Fewest position samples inside the window (default 10).
    rest_speed_mps : float
        A speed sample above this means the vehicle is moving, m/s (default 0.3: an estimator on GPS
        shows a few tenths of a m/s on a vehicle at rest).
    max_spread_m : float
        Largest distance of a sample from the window's mean, m (default 0.5).
    start_tol_xy_m, start_tol_z_m : float
        How far (horizontally / vertically) the mean position may lie from ``expected_local_ned_m``, m
        (defaults 1.0 / 3.0: an estimator's vertical error on the ground reached 2.5 m on a loaded machine).
    expected_local_ned_m : tuple of 3 float
        Where the start is expected in the autopilot's local frame (default the origin: the vehicle
        stands where the autopilot booted).
    """

    window_s: float = 1.0
    min_samples: int = 10
    rest_speed_mps: float = 0.3
    max_spread_m: float = 0.5
    start_tol_xy_m: float = 1.0
    start_tol_z_m: float = 3.0
    expected_local_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        for name in ("window_s", "rest_speed_mps", "max_spread_m", "start_tol_xy_m", "start_tol_z_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if self.min_samples < 1:
            raise ValueError("min_samples must be >= 1")


@dataclass(frozen=True)
class FrameOffset:
    """World = local + ``offset_ned_m`` (a translation; both frames are NED).

    Attributes
    ----------
    offset_ned_m : tuple of 3 float
        m.
    mean_local_ned_m : tuple of 3 float
        The averaged local position it was latched from, m.
    samples : int
        Samples averaged.
    """

    offset_ned_m: tuple[float, float, float]
    mean_local_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    samples: int = 0

    @classmethod
    def assumed(cls, home_world_ned_m) -> "FrameOffset":
        """The offset if the local origin were exactly at the home (used only until latched)."""
        h = np.asarray(home_world_ned_m, float).reshape(3)
        return cls(tuple(float(x) for x in h))

    def to_world(self, pos_local_ned_m) -> np.ndarray:
        return np.asarray(pos_local_ned_m, float) + np.asarray(self.offset_ned_m)

    def to_local(self, pos_world_ned_m) -> np.ndarray:
        return np.asarray(pos_world_ned_m, float) - np.asarray(self.offset_ned_m)

    def as_dict(self) -> dict:
        return {"offset_ned_m": list(self.offset_ned_m), "mean_local_ned_m": list(self.mean_local_ned_m),
                "samples": self.samples}

    @classmethod
    def from_dict(cls, d: dict) -> "FrameOffset":
        off = tuple(float(x) for x in d["offset_ned_m"])
        mean = tuple(float(x) for x in d.get("mean_local_ned_m", (0.0, 0.0, 0.0)))
        if len(off) != 3 or not all(math.isfinite(x) for x in off):
            raise ValueError(f"bad frame offset {d!r}")
        return cls(off, mean, int(d.get("samples", 0)))


def latch_offset(times_s, pos_local_ned_m, vel_local_ned_mps, home_world_ned_m, settings: OriginSettings,
                 t_now_s: float) -> FrameOffset:
    """Latch the offset from samples (arrays ``(n,)``, ``(n, 3)``, ``(n, 3)``) of the last ``window_s``.

    Raises
    ------
    OriginError
        Too few samples, moving, or not at the configured start (message with the numbers).
    """
    s = settings
    t = np.asarray(times_s, float).reshape(-1)
    p = np.asarray(pos_local_ned_m, float).reshape(-1, 3)
    v = np.asarray(vel_local_ned_mps, float).reshape(-1, 3)
    if not (len(t) == len(p) == len(v)):
        raise ValueError("times, positions and velocities must have the same length")
    keep = (t > t_now_s - s.window_s - 1e-9) & (t <= t_now_s + 1e-9)
    keep &= np.isfinite(p).all(axis=1) & np.isfinite(v).all(axis=1)
    t, p, v = t[keep], p[keep], v[keep]
    if len(t) < s.min_samples or (t.max() - t.min()) < 0.5 * s.window_s:
        raise OriginError(f"only {len(t)} position samples over {0.0 if len(t) == 0 else t.max() - t.min():.2f} s "
                          f"(need >= {s.min_samples} over >= {0.5 * s.window_s:.2f} s of the {s.window_s:g} s "
                          "window): is LOCAL_POSITION_NED streaming?")
    speed = float(np.linalg.norm(v, axis=1).max())
    if speed > s.rest_speed_mps:
        raise OriginError(f"the vehicle is moving: speed up to {speed:.2f} m/s over the window (at rest means "
                          f"<= {s.rest_speed_mps:g} m/s); fix: let it stand still on its start")
    mean = p.mean(axis=0)
    spread = float(np.linalg.norm(p - mean, axis=1).max())
    if spread > s.max_spread_m:
        raise OriginError(f"the position wandered {spread:.2f} m over the window (limit {s.max_spread_m:g} m): "
                          "the estimate is not settled; wait for the estimator or check the GPS")
    exp = np.asarray(s.expected_local_ned_m, float)
    dxy = float(np.hypot(*(mean[:2] - exp[:2])))
    dz = float(abs(mean[2] - exp[2]))
    if dxy > s.start_tol_xy_m or dz > s.start_tol_z_m:
        raise OriginError(
            f"the vehicle is not at its configured start: it stands {dxy:.2f} m horizontally and {dz:.2f} m "
            f"vertically from where its autopilot's local frame expects the start "
            f"({_fmt(exp)}; tolerances {s.start_tol_xy_m:g} / {s.start_tol_z_m:g} m; local position "
            f"{_fmt(mean)}); fix: put it on its surveyed start (config 'home') and reboot the "
            "autopilot there, or correct 'home'")
    off = np.asarray(home_world_ned_m, float).reshape(3) - mean
    return FrameOffset(tuple(float(x) for x in off), tuple(float(x) for x in mean), int(len(t)))


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(x):.2f}" for x in v) + "]"


class OriginLatch:
    """Collects samples (bounded) and latches with :func:`latch_offset`."""

    def __init__(self, settings: OriginSettings, home_world_ned_m):
        self.settings = settings
        self.home = np.asarray(home_world_ned_m, float).reshape(3)
        self._buf: deque = deque(maxlen=2000)

    def add(self, t_s: float, pos_local_ned_m, vel_local_ned_mps) -> None:
        if self._buf and t_s <= self._buf[-1][0]:
            return   # the same sample again (or out of order): count each position once
        self._buf.append((float(t_s), np.asarray(pos_local_ned_m, float).reshape(3),
                          np.asarray(vel_local_ned_mps, float).reshape(3)))

    @property
    def n(self) -> int:
        return len(self._buf)

    def span_s(self) -> float:
        return 0.0 if len(self._buf) < 2 else self._buf[-1][0] - self._buf[0][0]

    def result(self, t_now_s: float) -> FrameOffset:
        if not self._buf:
            return latch_offset(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), self.home, self.settings, t_now_s)
        t = np.array([b[0] for b in self._buf])
        p = np.array([b[1] for b in self._buf])
        v = np.array([b[2] for b in self._buf])
        return latch_offset(t, p, v, self.home, self.settings, t_now_s)


# --- the start checked against the fleet's geodetic origin --------------------------------------------


@dataclass(frozen=True)
class GeoStartSettings:
    """How the vehicle's GPS position is checked against its configured start (config ``[geodetic]``).

    Attributes
    ----------
    origin_lat_deg, origin_lon_deg, origin_alt_amsl_m : float
        The fleet's geodetic origin: where the world frame's origin (ground, altitude 0) lies.
    start_tol_xy_m, start_tol_z_m : float
        How far (horizontally / vertically) the vehicle's geodetic position, in the world frame, may lie
        from its configured ``home``, m (defaults 2.0 / 5.0: GPS without RTK errs by metres, vertically
        most).
    source : str
        Where the origin was configured (``file: key``), for messages.
    """

    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_amsl_m: float
    start_tol_xy_m: float = 2.0
    start_tol_z_m: float = 5.0
    source: str = "geodetic.origin"


@dataclass(frozen=True)
class GeoStart:
    """The geodetic check's result: the vehicle's position in the world frame and what it came from."""

    pos_world_ned_m: tuple[float, float, float]
    distance_xy_m: float
    distance_z_m: float
    source: str           # "GLOBAL_POSITION_INT", "GPS_GLOBAL_ORIGIN" or "HOME_POSITION"
    samples: int

    def as_dict(self) -> dict:
        return {"pos_world_ned_m": [round(x, 3) for x in self.pos_world_ned_m],
                "distance_xy_m": round(self.distance_xy_m, 3), "distance_z_m": round(self.distance_z_m, 3),
                "source": self.source, "samples": self.samples}


def geodetic_start(settings: GeoStartSettings, home_world_ned_m, *, global_pos_lla=None, gps_origin_lla=None,
                   home_lla_local=None, mean_local_ned_m=None) -> GeoStart:
    """Where the vehicle stands in the fleet's world frame by its geodetic position, checked against
    ``home_world_ned_m``. Pure.

    Sources, the first available wins: ``global_pos_lla`` (GLOBAL_POSITION_INT samples ``(n, 3)`` of lat
    deg, lon deg, alt AMSL m, on the ground: averaged); ``gps_origin_lla`` (GPS_GLOBAL_ORIGIN: the local
    frame's geodetic origin) plus ``mean_local_ned_m`` (the latched mean local position); ``home_lla_local``
    (HOME_POSITION: ``(lat, lon, alt, x, y, z)``, home geodetic and in the local frame) plus
    ``mean_local_ned_m``.

    Raises
    ------
    OriginError
        No geodetic source, or the vehicle is farther from its start than the tolerances.
    """
    from companion.core.frames import GeodeticFrame

    s = settings
    frame = GeodeticFrame(s.origin_lat_deg, s.origin_lon_deg, s.origin_alt_amsl_m)
    mean_local = None if mean_local_ned_m is None else np.asarray(mean_local_ned_m, float).reshape(3)
    pos = None
    g = None if global_pos_lla is None else np.asarray(global_pos_lla, float).reshape(-1, 3)
    if g is not None:
        g = g[np.isfinite(g).all(axis=1)]
    if g is not None and len(g):
        pos, src, n = frame.to_ned(g[:, 0], g[:, 1], g[:, 2]).mean(axis=0), "GLOBAL_POSITION_INT", len(g)
    elif gps_origin_lla is not None and mean_local is not None and np.isfinite(gps_origin_lla).all():
        pos, src, n = frame.to_ned(*gps_origin_lla) + mean_local, "GPS_GLOBAL_ORIGIN", 1
    elif home_lla_local is not None and mean_local is not None and np.isfinite(home_lla_local).all():
        h = np.asarray(home_lla_local, float)
        pos, src, n = frame.to_ned(*h[:3]) + (mean_local - h[3:6]), "HOME_POSITION", 1
    if pos is None:
        raise OriginError(f"no geodetic position from the autopilot (GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN or "
                          f"HOME_POSITION) to check the start against {s.source}; fix: wait for a GPS fix, or "
                          "remove [geodetic] from the config to check the start by the local frame only")
    home = np.asarray(home_world_ned_m, float).reshape(3)
    dxy = float(np.hypot(*(pos[:2] - home[:2])))
    dz = float(abs(pos[2] - home[2]))
    if dxy > s.start_tol_xy_m or dz > s.start_tol_z_m:
        raise OriginError(
            f"the vehicle is not at its configured start by its geodetic position ({src}): in the fleet's "
            f"frame ({s.source} = [{s.origin_lat_deg:.7f}, {s.origin_lon_deg:.7f}, {s.origin_alt_amsl_m:.2f}]) it "
            f"stands at {_fmt(pos)} m, {dxy:.2f} m horizontally and {dz:.2f} m vertically from home {_fmt(home)} "
            f"(NED; tolerances geodetic.start_tol_xy_m = {s.start_tol_xy_m:g} / geodetic.start_tol_z_m = "
            f"{s.start_tol_z_m:g} m); fix: put the vehicle on its surveyed start, or correct 'home' or "
            f"{s.source}")
    return GeoStart(tuple(float(x) for x in pos), dxy, dz, src, n)
