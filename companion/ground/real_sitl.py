"""Real autopilot software as the SITL loop's vehicles: PX4 with its SIH physics, ArduCopter SITL.

``./scripts/fly SCENARIO --loop px4-sitl --px4 DIR`` / ``--loop ardupilot-sitl --ardupilot DIR`` fly a
scenario on builds the user has (this repository holds none of their source, binaries or build steps):

- ``DIR`` for PX4 is its SIH SITL build directory (``.../build/px4_sitl_sih``: ``bin/px4`` and ``etc/``);
  for ArduPilot the source tree with a built SITL copter (``build/sitl/bin/arducopter`` and
  ``Tools/autotest/default_params/copter.parm``). Environment fallbacks: ``FORMATION_PX4_DIR``,
  ``FORMATION_ARDUPILOT_DIR``.
- One instance per scenario vehicle; vehicle ``i`` is instance ``i`` with system id ``i + 1``. Its home is
  the vehicle's scenario start, placed on the globe around a fixed geodetic origin (``GeoOrigin``).
- The instances bind fixed ports on every interface, so ``fly`` runs the whole loop inside a private
  network namespace when it can (``unshare -rn``; only its loopback exists there).
- Before the companions start, the autopilots are configured as a careful operator would
  (``autopilot_setup.operator_params``).
- Ground truth: PX4 SIH's own state output (HIL_STATE_QUATERNION on its SIH link, UDP 19410 + i) and
  ArduPilot's SIM_STATE (requested on its second serial port, TCP 5762 + 10 i); :class:`TruthRecorder`
  turns them into the same ``truth.json`` the built-in simulator writes (track, contacts, separations,
  clearances), on the same time axis.

``launcher_for(loop, build_dir)`` returns the launcher or raises ``LoopUnavailable`` with the reason.
"""
from __future__ import annotations

import logging
import math
import os
import shutil
import socket
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.scenario import Scenario

log = logging.getLogger(__name__)

EARTH_RADIUS_M = 6378137.0
LOOPS = {"px4-sitl": "px4", "ardupilot-sitl": "ardupilot"}
ENV_DIRS = {"px4": "FORMATION_PX4_DIR", "ardupilot": "FORMATION_ARDUPILOT_DIR"}


class LoopUnavailable(RuntimeError):
    """The requested real-autopilot loop cannot run here (the message says why and what to do)."""


@dataclass(frozen=True)
class GeoOrigin:
    """Where the world frame's origin (on the ground) sits on the globe (flat earth around it)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def to_geo(self, pos_ned_m) -> tuple[float, float, float]:
        n, e, d = (float(x) for x in pos_ned_m)
        lat = self.lat_deg + math.degrees(n / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return lat, lon, self.alt_amsl_m - d

    def to_ned(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        n = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        e = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return np.array([n, e, self.alt_amsl_m - alt_amsl_m])


class AutopilotLauncher:
    """Starts one autopilot instance per vehicle and says where to reach it."""

    autopilot = ""
    loop = ""
    #: parameters set on every instance besides ``autopilot_setup.operator_params`` (real-autopilot only)
    extra_params: dict = {}

    def __init__(self, build_dir: str | Path | None, origin: GeoOrigin = GeoOrigin()):
        env = ENV_DIRS[self.autopilot]
        if build_dir is None and os.environ.get(env):
            build_dir = os.environ[env]
        if build_dir is None:
            raise LoopUnavailable(f"--loop {self.loop} needs a build: pass --{self.autopilot} DIR or set {env}")
        self.dir = Path(build_dir).expanduser().resolve()
        self.origin = origin
        missing = [p for p in self.required() if not (self.dir / p).exists()]
        if missing:
            raise LoopUnavailable(f"{self.dir} is not a usable {self.autopilot} SITL build: missing "
                                  f"{', '.join(missing)}")

    def required(self) -> tuple[str, ...]:
        raise NotImplementedError

    def port_base(self, n: int) -> int:
        """UDP port where vehicle 0 sends its MAVLink (vehicle i: + i)."""
        raise NotImplementedError

    def start(self, i: int, start_ned_m, workdir: Path) -> subprocess.Popen:
        raise NotImplementedError

    def truth_source(self, i: int) -> tuple[str, int]:
        """(``"udp"`` or ``"tcp"``, port) of the instance's ground-truth output."""
        raise NotImplementedError


def _popen(cmd, workdir: Path, env=None) -> subprocess.Popen:
    workdir.mkdir(parents=True, exist_ok=True)
    with open(workdir / "autopilot.log", "wb") as f:
        return subprocess.Popen(cmd, cwd=workdir, env=env, stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


class Px4SihLauncher(AutopilotLauncher):
    """PX4 SITL with SIH physics (airframe 10040 ``sihsim_quadx``). Instance i sends its onboard MAVLink to
    UDP 14540 + i (fixed by PX4's start-up script) and its SIH state to UDP 19410 + i."""

    autopilot = "px4"
    loop = "px4-sitl"

    def required(self):
        return ("bin/px4", "etc")

    def port_base(self, n: int) -> int:
        if n > 10:
            raise LoopUnavailable("PX4 SITL gives distinct MAVLink ports to 10 instances at most")
        return 14540

    def start(self, i, start_ned_m, workdir):
        lat, lon, alt = self.origin.to_geo(start_ned_m)
        # SIH takes its home as integer 1e-7 degrees (SIH_LOC_LAT0/LON0); its ground altitude is its own
        env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx",
                   PX4_HOME_LAT=str(int(round(lat * 1e7))), PX4_HOME_LON=str(int(round(lon * 1e7))))
        return _popen([str(self.dir / "bin" / "px4"), "-i", str(i), "-d", str(self.dir / "etc")], workdir, env)

    def truth_source(self, i):
        return "udp", 19410 + i


class ArduCopterLauncher(AutopilotLauncher):
    """ArduCopter SITL (``--model quad``): its first serial port sends MAVLink 2 to UDP port_base + i, the
    second serves TCP 5762 + 10 i (ground truth)."""

    autopilot = "ardupilot"
    loop = "ardupilot-sitl"
    BINARY = "build/sitl/bin/arducopter"
    DEFAULTS = "Tools/autotest/default_params/copter.parm"

    def __init__(self, build_dir, origin: GeoOrigin = GeoOrigin(), port_base: int = 14600):
        super().__init__(build_dir, origin)
        self._port_base = port_base

    def required(self):
        return (self.BINARY, self.DEFAULTS)

    def port_base(self, n: int) -> int:
        return self._port_base

    def start(self, i, start_ned_m, workdir):
        lat, lon, alt = self.origin.to_geo(start_ned_m)
        cmd = [str(self.dir / self.BINARY), "--model", "quad", "-I", str(i), "--sysid", str(i + 1),
               "--defaults", str(self.dir / self.DEFAULTS), "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},0",
               "--serial0", f"udpclient:127.0.0.1:{self._port_base + i}"]
        return _popen(cmd, workdir)

    def truth_source(self, i):
        return "tcp", 5762 + 10 * i


def launcher_for(loop: str, build_dir: str | Path | None) -> AutopilotLauncher:
    if loop == "px4-sitl":
        return Px4SihLauncher(build_dir)
    if loop == "ardupilot-sitl":
        return ArduCopterLauncher(build_dir)
    raise LoopUnavailable(f"unknown loop {loop!r}")


def in_private_netns() -> bool:
    return os.environ.get("FORMATION_NETNS") == "1"


def netns_prefix() -> list[str] | None:
    """The command prefix that runs a command in a private network namespace with its loopback up, or
    None when the machine does not allow it."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    try:
        ok = subprocess.run(["unshare", "-rn", "true"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    return ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$@"', "sh"] if ok else None


# ----------------------------------------------------------------------------------------------------
# ground truth


class TruthRecorder:
    """Receives each instance's true state and keeps (vehicle-time, world position) samples per vehicle.

    Neither PX4 SIH's HIL_STATE_QUATERNION (``time_usec`` is 0) nor ArduPilot's SIM_STATE carries a usable
    time: the recorder stamps each sample on arrival with host time plus the instance's SYSTEM_TIME
    offset when that arrives on the same connection (PX4 SITL's vehicle time is the host's clock). The
    ground altitude is each vehicle's first sample (it boots on its start), so the simulators' own
    altitude references do not matter.
    """

    def __init__(self, sc: Scenario, launcher: AutopilotLauncher):
        self.sc, self.launcher = sc, launcher
        self.samples: dict[str, list[tuple[float, str, np.ndarray]]] = {v.name: [] for v in sc.vehicles}
        #: per vehicle: its clock (unix) minus the host's, once SYSTEM_TIME arrived on the truth link
        self.offsets: dict[str, float] = {}
        self._ground: dict[str, float] = {}
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, args=(i, v.name), daemon=True, name=f"truth-{v.name}")
                         for i, v in enumerate(sc.vehicles)]

    def start(self) -> "TruthRecorder":
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(3.0)

    def _run(self, i: int, name: str) -> None:
        from pymavlink import mavutil

        kind, port = self.launcher.truth_source(i)
        origin = self.launcher.origin
        m = None
        while m is None and not self._stop.is_set():
            try:
                m = (mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=253) if kind == "udp"
                     else mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=253, retries=1))
            except OSError:
                time.sleep(1.0)
        if m is None:
            return
        offset = None    # vehicle unix time - host time
        start = next(v for v in self.sc.vehicles if v.name == name).start_ned_m

        def world(lat, lon, alt):
            g = self._ground.setdefault(name, alt + float(start[2]))   # first sample: on its start
            return origin.to_ned(lat, lon, origin.alt_amsl_m + alt - g)
        requested = 0.0
        try:
            while not self._stop.is_set():
                if kind == "tcp" and time.monotonic() - requested > 5.0:
                    requested = time.monotonic()
                    for mid, hz in ((108, 10.0), (2, 2.0)):   # SIM_STATE, SYSTEM_TIME
                        m.mav.command_long_send(i + 1, 1, 511, 0, mid, 1e6 / hz, 0, 0, 0, 0, 0)
                msg = m.recv_match(type=["HIL_STATE_QUATERNION", "SIM_STATE", "SYSTEM_TIME"], blocking=True,
                                   timeout=0.5)
                if msg is None:
                    continue
                t = msg.get_type()
                if t == "SYSTEM_TIME" and msg.time_unix_usec > 0:
                    offset = msg.time_unix_usec * 1e-6 - time.time()
                    self.offsets[name] = offset
                elif t == "HIL_STATE_QUATERNION":
                    pos = world(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
                    self.samples[name].append((time.time() + (offset or 0.0), "unix", pos))
                elif t == "SIM_STATE" and offset is not None:
                    lat = msg.lat_int * 1e-7 if getattr(msg, "lat_int", 0) else msg.lat
                    lon = msg.lon_int * 1e-7 if getattr(msg, "lon_int", 0) else msg.lon
                    pos = world(lat, lon, msg.alt)
                    self.samples[name].append((time.time() + offset, "unix", pos))
        finally:
            m.close()

    def vehicle_time(self, name: str, host_unix_s: float) -> float:
        """A host time as vehicle ``name``'s clock (the axis its samples are stamped on)."""
        return host_unix_s + self.offsets.get(name, 0.0)

    def landed(self, name: str, settle_s: float = 3.0, alt_tol_m: float = 0.3, move_tol_m: float = 0.1) -> bool:
        """Whether vehicle ``name`` has stood on the ground for the last ``settle_s`` by its ground truth:
        every sample within ``alt_tol_m`` of its start altitude and within ``move_tol_m`` of the others."""
        rows = self.samples[name]
        if not rows:
            return False
        start_d = float(next(v for v in self.sc.vehicles if v.name == name).start_ned_m[2])
        t_last = rows[-1][0]
        if self.vehicle_time(name, time.time()) - t_last > 1.0:
            return False                       # the truth stopped coming: unknown
        recent = [p for t, _, p in reversed(rows[-2000:]) if t >= t_last - settle_s]
        if len(recent) < 3 or rows[0][0] > t_last - settle_s:
            return False
        pos = np.array(recent)
        return bool(np.all(pos[:, 2] > start_d - alt_tol_m)
                    and np.linalg.norm(pos - pos.mean(axis=0), axis=1).max() <= move_tol_m)

    def wait_all_landed(self, timeout_s: float, poll_s: float = 0.5, stop=None) -> bool:
        """Wait up to ``timeout_s`` (wall) until every vehicle is :meth:`landed`; True if they are."""
        deadline = time.monotonic() + timeout_s
        while True:
            if all(self.landed(v.name) for v in self.sc.vehicles):
                return True
            if time.monotonic() > deadline or (stop is not None and stop()):
                return False
            time.sleep(poll_s)

    def truth(self, boot_epochs: dict[str, float], epoch0: float, period_s: float = 0.1) -> dict:
        """``truth.json`` content on the loop's time axis (vehicle unix time - ``epoch0``)."""
        series = {}
        for v in self.sc.vehicles:
            rows = self.samples[v.name]
            if not rows:
                continue
            be = boot_epochs.get(v.name)
            ts = np.array([t + (be if base == "boot" else 0.0) - epoch0 for t, base, _ in rows
                           if base == "unix" or be is not None])
            ps = np.array([p for t, base, p in rows if base == "unix" or be is not None])
            if len(ts):
                order = np.argsort(ts)
                series[v.name] = (ts[order], ps[order])
        return truth_from_series(self.sc, series, period_s)


def truth_from_series(sc: Scenario, series: dict[str, tuple[np.ndarray, np.ndarray]], period_s: float = 0.1) -> dict:
    """Contacts, minimum separations and obstacle clearances (the simulator's definitions) and a track on
    a common grid, from per-vehicle sample times and true world positions."""
    names = [v.name for v in sc.vehicles]
    radii = {v.name: v.radius_m for v in sc.vehicles}
    if not series or any(n not in series for n in names):
        missing = [n for n in names if n not in series]
        raise ValueError(f"no ground truth received for {', '.join(missing)}")
    t0 = max(s[0][0] for s in series.values())
    t1 = min(s[0][-1] for s in series.values())
    grid = np.arange(t0, t1, period_s) if t1 > t0 else np.array([t0])
    pos = np.stack([np.column_stack([np.interp(grid, series[n][0], series[n][1][:, k]) for k in range(3)])
                    for n in names], axis=1)                 # (T, N, 3)
    contacts, pairs, clear = [], {}, {}
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            d = np.linalg.norm(pos[:, a] - pos[:, b], axis=1)
            pairs[f"{names[a]}-{names[b]}"] = round(float(d.min()), 4)
            touching = d < radii[names[a]] + radii[names[b]]
            if touching.any():
                k = np.flatnonzero(touching)
                contacts.append({"kind": "vehicle", "a": names[a], "b": names[b], "t_start_s": float(grid[k[0]]),
                                 "t_end_s": float(grid[k[-1]]), "min_distance_m": float(d[k].min())})
        for box in sc.obstacles:
            d = box.distance(pos[:, a])
            clear[f"{names[a]}-{box.name}"] = round(float(d.min() - radii[names[a]]), 4)
            hit = d < radii[names[a]]
            if hit.any():
                k = np.flatnonzero(hit)
                contacts.append({"kind": "obstacle", "a": names[a], "b": box.name, "t_start_s": float(grid[k[0]]),
                                 "t_end_s": float(grid[k[-1]]), "min_distance_m": float(d[k].min())})
    track = [[round(float(t), 3)] + [round(float(x), 3) for x in pos[j].ravel()] for j, t in enumerate(grid)]
    return {
        "source": "autopilot SITL ground truth",
        "vehicles": [{"name": n, "radius_m": radii[n]} for n in names],
        "collisions": len(contacts), "contacts": contacts,
        "min_separation_m": min(pairs.values()) if pairs else None, "min_separation_by_pair_m": pairs,
        "min_obstacle_clearance_m": min(clear.values()) if clear else None,
        "min_obstacle_clearance_by_pair_m": clear,
        "track_columns": ["t_s"] + [f"{n}_{a}" for n in names for a in ("n", "e", "d")], "track": track,
        "run": {"real_time_factor": 1.0}, "vehicles_detail": [],
    }


@dataclass(frozen=True)
class KillResponse:
    """What the autopilot's failsafe did with a vehicle after its companion was killed (ground truth).

    Times are s after the kill; positions world NED, m. ``detect_s``: the failsafe's landing began (first
    moment after which the vehicle descends faster than ``descent_mps`` for ``sustain_s``); ``stop_s``:
    its horizontal speed first fell below ``stop_speed_mps``; ``land_s``: it first stood within
    ``alt_tol_m`` of its start altitude; ``flown_on_m``: horizontal distance from the kill point to the
    landing point (``path_m``: the horizontal path length in between). None: did not happen in the track.
    """

    vehicle: str
    t_kill_s: float
    kill_pos_ned_m: tuple[float, float, float]
    kill_speed_mps: float
    detect_s: float | None
    stop_s: float | None
    land_s: float | None
    landing_pos_ned_m: tuple[float, float, float] | None
    flown_on_m: float | None
    path_m: float | None

    def as_dict(self) -> dict:
        return {k: (round(v, 3) if isinstance(v, float) else
                    [round(float(x), 3) for x in v] if isinstance(v, tuple) else v)
                for k, v in self.__dict__.items()}


def kill_response(truth: dict, vehicle: str, t_kill_s: float, start_d_m: float = 0.0, descent_mps: float = 0.2,
                  sustain_s: float = 0.5, stop_speed_mps: float = 0.2, alt_tol_m: float = 0.3) -> KillResponse:
    """Analyse ``truth.json`` content (its ``track``) after vehicle ``vehicle``'s companion was killed at
    ``t_kill_s`` (the track's time axis). Pure: no clock, no I/O."""
    cols = truth["track_columns"]
    k = cols.index(f"{vehicle}_n")
    tr = np.asarray(truth["track"], float)
    t, pos = tr[:, 0], tr[:, k:k + 3]
    if len(t) < 3 or t_kill_s < t[0] or t_kill_s > t[-1]:
        raise ValueError(f"the ground truth ({t[0] if len(t) else 0:.1f}-{t[-1] if len(t) else 0:.1f} s) does not "
                         f"cover the kill at {t_kill_s:.1f} s")
    vel = np.gradient(pos, t, axis=0)
    p_kill = np.array([np.interp(t_kill_s, t, pos[:, j]) for j in range(3)])
    after = t >= t_kill_s
    ta, pa, va = t[after], pos[after], vel[after]
    kill_speed = float(np.hypot(*va[0, :2]))
    dt = float(np.median(np.diff(t)))
    n_sus = max(1, int(round(sustain_s / dt)))
    down = va[:, 2] > descent_mps
    detect = None
    for j in range(len(ta) - n_sus + 1):
        if down[j:j + n_sus].all():
            detect = float(ta[j] - t_kill_s)
            break
    slow = np.flatnonzero(np.hypot(va[:, 0], va[:, 1]) < stop_speed_mps)
    stop = float(ta[slow[0]] - t_kill_s) if len(slow) else None
    on_ground = np.flatnonzero(pa[:, 2] > start_d_m - alt_tol_m)
    land = landing = flown = path = None
    if len(on_ground):
        j = int(on_ground[0])
        land = float(ta[j] - t_kill_s)
        landing = tuple(float(x) for x in pa[-1])          # where it stands at the end of the track
        flown = float(np.hypot(*(pa[-1, :2] - p_kill[:2])))
        path = float(np.sum(np.hypot(*np.diff(pa[:, :2], axis=0).T)))
    return KillResponse(vehicle, float(t_kill_s), tuple(float(x) for x in p_kill), kill_speed, detect, stop, land,
                        landing, flown, path)


def free_port_check(ports) -> list[int]:
    """Which of ``ports`` (UDP, loopback) are taken."""
    busy = []
    for p in ports:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", p))
            except OSError:
                busy.append(p)
    return busy
