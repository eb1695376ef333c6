"""``./scripts/plot RUN_DIR``: figures from a run folder's records.

Inputs (what the service and the simulator write into a run folder)
------------------------------------------------------------------
``<vehicle>.tlog``
    Standard pymavlink telemetry log: for each frame an 8-byte big-endian unix timestamp in microseconds,
    then the raw MAVLink (v1 or v2) frame. Used: ``ATTITUDE`` (measured Euler angles, body rates),
    ``ATTITUDE_TARGET`` (the autopilot's attitude/rate/thrust setpoint; ``type_mask`` ignore bits make the
    ignored fields NaN), ``LOCAL_POSITION_NED`` (local frame, relative to the vehicle's home).
``truth.json``
    The simulator's ``GroundTruth.summary()``: ``track_columns = ["t_s", "<name>_n", "<name>_e",
    "<name>_d", ...]`` and ``track`` rows (true world NED positions, sim time).
``scenario.toml`` (optional; or ``--scenario``)
    Needed for the thesis-style trajectory figure (leader, followers, obstacles, goal).

Outputs (``--out``, default ``RUN_DIR/plots``)
--------------------------------------------
``trajectory.png``
    The thesis-style figure of ``companion.ground.report.plot_flight`` from the true tracks (truth.json).
``<vehicle>_controls.png``
    Thesis figs. 7.3-7.5 for one vehicle: normalised thrust, Euler angles roll/pitch/yaw (measured solid,
    setpoint dashed), body rates (same) over vehicle time since boot (``time_boot_ms``), s.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_BAD_RUN = 2

_TS = struct.Struct(">Q")
# ATTITUDE_TARGET.type_mask bits (MAVLink ATTITUDE_TARGET_TYPEMASK)
_IGNORE_ROLL_RATE, _IGNORE_PITCH_RATE, _IGNORE_YAW_RATE = 1, 2, 4
_IGNORE_THRUST, _IGNORE_ATTITUDE = 64, 128


class PlotError(ValueError):
    """A run folder or one of its files is missing or unreadable; the message names the file."""


# ----------------------------------------------------------------------------------------------------
# reading


def iter_tlog(path: Path) -> Iterator[tuple[float, object]]:
    """``(unix_time_s, message)`` for every decodable frame of a tlog, in file order.

    Frames are parsed with pymavlink's MAVLink 2 ``common`` parser (it reads v1 frames too); a frame
    that fails its CRC or is unknown is skipped (counted in the log at debug level).
    """
    from pymavlink.dialects.v20 import common as mav

    data = Path(path).read_bytes()
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    i, bad = 0, 0
    n = len(data)
    while i + _TS.size + 2 <= n:
        (t_us,) = _TS.unpack_from(data, i)
        j = i + _TS.size
        magic, plen = data[j], data[j + 1]
        if magic == 0xFD:
            flen = 12 + plen + (13 if j + 2 < n and data[j + 2] & 0x01 else 0)
        elif magic == 0xFE:
            flen = 8 + plen
        else:  # lost sync: a tlog has no resync marker, give up on the rest
            log.warning("%s: no MAVLink frame at byte %d; %d bytes left unread", path, j, n - j)
            break
        frame = data[j:j + flen]
        i = j + flen
        try:
            msgs = parser.parse_buffer(frame) or []
        except Exception:  # noqa: BLE001 - pymavlink raises bare MAVError on bad frames
            bad += 1
            continue
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                bad += 1
                continue
            yield t_us * 1e-6, m
    if bad:
        log.debug("%s: %d bad frames skipped", path, bad)


@dataclass(frozen=True)
class ControlSeries:
    """One vehicle's attitude and setpoint time series from its tlog (SI units, radians).

    ``*_t_s`` are vehicle time since boot (``time_boot_ms``), s. Empty arrays if a message is absent.
    """

    vehicle: str
    att_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    euler_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))      # roll, pitch, yaw
    rates_radps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))    # p, q, r (body FRD)
    tgt_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tgt_euler_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tgt_rates_radps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tgt_thrust: np.ndarray = field(default_factory=lambda: np.zeros(0))          # normalised 0..1
    pos_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pos_local_ned_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def empty(self) -> bool:
        return len(self.att_t_s) == 0 and len(self.tgt_t_s) == 0


def read_controls(path: Path, vehicle: str | None = None) -> ControlSeries:
    """Collect ATTITUDE, ATTITUDE_TARGET and LOCAL_POSITION_NED of a tlog (see ``ControlSeries``).

    Raises ``PlotError`` when the file cannot be read.
    """
    from companion.core.frames import euler_from_quat

    path = Path(path)
    att, tgt, pos = [], [], []
    try:
        for _, m in iter_tlog(path):
            k = m.get_type()
            if k == "ATTITUDE":
                att.append((m.time_boot_ms * 1e-3, m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed))
            elif k == "ATTITUDE_TARGET":
                mask = int(m.type_mask)
                e = (math.nan,) * 3 if mask & _IGNORE_ATTITUDE else euler_from_quat(m.q)
                rates = [math.nan if mask & bit else v for bit, v in
                         ((_IGNORE_ROLL_RATE, m.body_roll_rate), (_IGNORE_PITCH_RATE, m.body_pitch_rate),
                          (_IGNORE_YAW_RATE, m.body_yaw_rate))]
                thrust = math.nan if mask & _IGNORE_THRUST else m.thrust
                tgt.append((m.time_boot_ms * 1e-3, *e, *rates, thrust))
            elif k == "LOCAL_POSITION_NED":
                pos.append((m.time_boot_ms * 1e-3, m.x, m.y, m.z))
    except OSError as exc:
        raise PlotError(f"{path}: cannot read ({exc})") from exc
    a = np.asarray(att, float).reshape(-1, 7)
    t = np.asarray(tgt, float).reshape(-1, 8)
    p = np.asarray(pos, float).reshape(-1, 4)
    return ControlSeries(vehicle or path.stem, a[:, 0], a[:, 1:4], a[:, 4:7], t[:, 0], t[:, 1:4], t[:, 4:7],
                         t[:, 7], p[:, 0], p[:, 1:4])


@dataclass(frozen=True)
class TruthTracks:
    """True positions from ``truth.json``: ``t_s`` (n,), ``pos_ned_m[name]`` (n, 3) world NED."""

    t_s: np.ndarray
    pos_ned_m: dict[str, np.ndarray]


def read_truth(path: Path) -> TruthTracks:
    """Parse ``GroundTruth.summary()``'s ``track_columns`` / ``track``; raises ``PlotError``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        cols = list(doc["track_columns"])
        rows = np.asarray(doc["track"], float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PlotError(f"{path}: not a ground-truth summary with track_columns/track ({exc})") from exc
    if not cols or cols[0] != "t_s" or rows.ndim != 2 or rows.shape[1] != len(cols) or len(rows) == 0:
        raise PlotError(f"{path}: track must be non-empty rows of {len(cols)} numbers (t_s first)")
    pos = {}
    for j, c in enumerate(cols[1:], start=1):
        name, _, axis = c.rpartition("_")
        if axis not in ("n", "e", "d") or not name:
            raise PlotError(f"{path}: track column {c!r} is not <vehicle>_n|e|d")
        pos.setdefault(name, np.zeros((len(rows), 3)))[:, "ned".index(axis)] = rows[:, j]
    return TruthTracks(rows[:, 0], pos)


# ----------------------------------------------------------------------------------------------------
# figures


def _unwrap(x: np.ndarray) -> np.ndarray:
    """``np.unwrap`` over the finite samples only (a NaN would poison every later sample)."""
    out = np.array(x, float)
    ok = np.isfinite(out)
    out[ok] = np.unwrap(out[ok])
    return out


def plot_controls(cs: ControlSeries, path: Path | None = None):
    """Thrust, Euler angles and body rates of one vehicle (thesis figs. 7.3-7.5) in one figure.

    Yaw is unwrapped (continuous through +-180 deg). Returns the matplotlib ``Figure`` (axes in order
    thrust, angles [deg], rates [deg/s]; each line's
    label says what it is: ``"thrust setpoint"``, ``"roll"``, ``"roll setpoint"``, ``"p"`` ...). Saved
    to ``path`` if given. The caller closes it (``matplotlib.pyplot.close(fig)``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_a, ax_r) = plt.subplots(3, 1, figsize=(10, 9), dpi=110, sharex=True)
    ax_t.plot(cs.tgt_t_s, cs.tgt_thrust, color="k", lw=1.2, label="thrust setpoint")
    ax_t.set_ylabel("thrust [0..1]")
    colours = ("tab:red", "tab:green", "tab:blue")
    for i, nm in enumerate(("roll", "pitch", "yaw")):
        fix = _unwrap if i == 2 else np.asarray  # yaw is continuous through +-180 deg
        ax_a.plot(cs.att_t_s, np.degrees(fix(cs.euler_rad[:, i])), color=colours[i], lw=1.2, label=nm)
        ax_a.plot(cs.tgt_t_s, np.degrees(fix(cs.tgt_euler_rad[:, i])), color=colours[i], lw=1.0, ls="--",
                  label=f"{nm} setpoint")
    ax_a.set_ylabel("Euler angles [deg]")
    for i, nm in enumerate(("p", "q", "r")):
        ax_r.plot(cs.att_t_s, np.degrees(cs.rates_radps[:, i]), color=colours[i], lw=1.2, label=nm)
        if np.any(np.isfinite(cs.tgt_rates_radps[:, i])):
            ax_r.plot(cs.tgt_t_s, np.degrees(cs.tgt_rates_radps[:, i]), color=colours[i], lw=1.0, ls="--",
                      label=f"{nm} setpoint")
    ax_r.set_ylabel("body rates [deg/s]")
    ax_r.set_xlabel("vehicle time since boot [s]")
    for ax in (ax_t, ax_a, ax_r):
        ax.grid(True, lw=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=3)
    fig.suptitle(f"{cs.vehicle}: thrust, attitude and body rates")
    fig.tight_layout()
    if path is not None:
        fig.savefig(path)
    return fig


def flight_record(truth: TruthTracks, scenario, controls: dict[str, ControlSeries] | None = None):
    """A ``companion.ground.fastloop.FlightRecord`` of the true tracks (loop ``"sitl"``), for ``report``.

    Velocities are finite differences of the positions; yaw is the tlog's ATTITUDE yaw interpolated at
    the track times when the vehicle's tlog is given (its ``time_boot_ms`` is sim time in the SITL), else 0.
    Vehicles of the scenario missing from the track raise ``PlotError``.
    """
    from companion.ground.fastloop import FlightRecord, LoopOutcome, VehicleTrack

    controls = controls or {}
    tracks = []
    t = truth.t_s
    for v in scenario.vehicles:
        if v.name not in truth.pos_ned_m:
            raise PlotError(f"truth.json has no track of scenario vehicle {v.name!r} "
                            f"(it has {sorted(truth.pos_ned_m)})")
        p = truth.pos_ned_m[v.name]
        vel = np.gradient(p, t, axis=0) if len(t) > 1 else np.zeros_like(p)
        cs = controls.get(v.name)
        if cs is not None and len(cs.att_t_s) > 1:
            yaw = np.interp(t, cs.att_t_s, np.unwrap(cs.euler_rad[:, 2]))
        else:
            yaw = np.zeros(len(t))
        tracks.append(VehicleTrack(v.name, t, p, vel, yaw))
    dur = float(t[-1] - t[0]) if len(t) else 0.0
    return FlightRecord(scenario, "sitl", LoopOutcome.TIME_LIMIT, tuple(tracks), (), (), None, None, {}, dur, 0.0)


@dataclass(frozen=True)
class PlotResult:
    """What ``plot_run`` wrote, and what it skipped and why."""

    files: tuple[Path, ...]
    skipped: tuple[str, ...]


def find_scenario(run_dir: Path, scenario: str | Path | None = None, base_dir: Path | None = None):
    """``scenario`` if given (name or path), else ``RUN_DIR/scenario.toml`` if present, else None."""
    from companion import scenario as scenario_mod

    try:
        if scenario is not None:
            return scenario_mod.load(scenario, base_dir=base_dir, check_settings=False)
        cand = Path(run_dir) / "scenario.toml"
        if cand.is_file():
            return scenario_mod.load(cand, check_settings=False)
    except scenario_mod.ScenarioError as exc:
        raise PlotError(str(exc)) from exc
    return None


def plot_run(run_dir: Path, out_dir: Path | None = None, vehicles: Sequence[str] | None = None,
             scenario=None) -> PlotResult:
    """Write ``trajectory.png`` and ``<vehicle>_controls.png`` (all tlogs, or ``vehicles``) to ``out_dir``
    (default ``run_dir/plots``). ``scenario``: a loaded ``Scenario`` or None (then ``find_scenario``).

    Raises ``PlotError`` if ``run_dir`` is not a folder, a named vehicle has no tlog, or nothing could be
    drawn at all.
    """
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise PlotError(f"{run_dir}: no such run folder")
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "plots"
    out_dir.mkdir(parents=True, exist_ok=True)
    # tlogs at the top of the run folder or anywhere below it (./scripts/fly puts them in logs/<vehicle>/)
    tlogs = {p.stem: p for p in sorted(run_dir.rglob("*.tlog"))}
    names = list(vehicles) if vehicles else list(tlogs)
    missing = [n for n in names if n not in tlogs]
    if missing:
        raise PlotError(f"{run_dir}: no tlog for {missing} (have {sorted(tlogs)})")
    files, skipped = [], []
    controls: dict[str, ControlSeries] = {}
    for n in names:
        cs = read_controls(tlogs[n], n)
        controls[n] = cs
        if cs.empty:
            skipped.append(f"{n}: {tlogs[n].name} has no ATTITUDE/ATTITUDE_TARGET")
            continue
        path = out_dir / f"{n}_controls.png"
        plt.close(plot_controls(cs, path))
        files.append(path)
    truth_path = run_dir / "truth.json"
    if scenario is None:
        scenario = find_scenario(run_dir)
    if not truth_path.is_file():
        skipped.append("trajectory: no truth.json in the run folder")
    elif scenario is None:
        skipped.append("trajectory: no scenario (give --scenario or put scenario.toml in the run folder)")
    else:
        truth = read_truth(truth_path)
        for n, p in tlogs.items():  # yaw for every vehicle with a log, not only the plotted ones
            if n not in controls:
                controls[n] = read_controls(p, n)
        from companion.ground.report import plot_flight

        rec = flight_record(truth, scenario, controls)
        path = out_dir / "trajectory.png"
        plot_flight(rec, path, title=f"{scenario.name}: {run_dir.name} (ground truth, {rec.duration_s:.1f} s)")
        files.append(path)
    if not files:
        raise PlotError(f"{run_dir}: nothing to plot ({'; '.join(skipped) or 'no tlogs, no truth.json'})")
    return PlotResult(tuple(files), tuple(skipped))


# ----------------------------------------------------------------------------------------------------
# CLI


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="plot", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="run folder (tlogs, truth.json, optional scenario.toml)")
    ap.add_argument("--vehicle", action="append", help="plot this vehicle's controls (repeat; default all)")
    ap.add_argument("--out", help="output folder (default RUN_DIR/plots)")
    ap.add_argument("--scenario", help="scenario name or file for the trajectory figure")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    base = Path(os.environ.get("FLY_CWD", os.getcwd()))  # scripts/plot cds to the repository root

    def here(p):
        return None if p is None else (Path(p) if Path(p).is_absolute() else base / p)

    try:
        run_dir = here(args.run_dir)
        sc = find_scenario(run_dir, args.scenario, base_dir=base)
        res = plot_run(run_dir, here(args.out), args.vehicle, sc)
    except PlotError as exc:
        print(f"plot: {exc}", file=sys.stderr)
        return EXIT_BAD_RUN
    for f in res.files:
        print(f"wrote {f}")
    for s in res.skipped:
        print(f"skipped {s}", file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
