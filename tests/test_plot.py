"""./scripts/plot: tlog and truth.json readers and the figures, against a small run folder written here
(tlogs by pymavlink's MAVLink writer with known signals, a truth.json in GroundTruth.summary's format)."""
from __future__ import annotations

import json
import math
import shutil
import struct
import subprocess

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from companion import scenario as scenario_mod  # noqa: E402
from companion.core.frames import quat_from_euler  # noqa: E402
from companion.ground.plot import (PlotError, flight_record, iter_tlog, main, plot_controls, plot_run,  # noqa: E402
                            read_controls, read_truth)
from tests.conftest import ROOT  # noqa: E402

SCENARIO = "formation_keeping"
T_END = 8.0


class _TlogWriter:
    """pymavlink's MAVLink object writing into a file, each frame preceded by the tlog timestamp."""

    def __init__(self, f, sysid: int):
        self.f = f
        self.mav = mav.MAVLink(f, srcSystem=sysid, srcComponent=1)
        self.t_unix_s = 1.7e9

    def send(self, t_s: float, msg):
        self.f.write(struct.pack(">Q", int((self.t_unix_s + t_s) * 1e6)))
        self.mav.send(msg)


def _signals(t):
    roll, pitch, yaw = 0.1 * np.sin(t), -0.05 + 0.02 * t, 0.5 * t  # yaw passes +180 deg at 6.3 s
    return roll, pitch, yaw, 0.1 * np.cos(t), 0.02, 0.5


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _write_tlog(path, sysid: int, offset_n: float):
    with open(path, "wb") as f:
        w = _TlogWriter(f, sysid)
        for k in range(int(T_END * 20) + 1):  # 20 Hz
            t = k / 20.0
            tb = int(round(t * 1000))
            roll, pitch, yaw, p, q, r = _signals(t)
            yaw = _wrap(yaw)  # as an autopilot sends it
            w.send(t, w.mav.attitude_encode(tb, roll, pitch, yaw, p, q, r))
            qs = quat_from_euler(roll + 0.01, pitch, yaw)
            w.send(t, w.mav.attitude_target_encode(tb, 0, qs.tolist(), p, q, r, 0.5 + 0.1 * math.sin(t)))
            w.send(t, w.mav.local_position_ned_encode(tb, offset_n + t, 0.0, -2.5, 1.0, 0.0, 0.0))
            if k % 10 == 0:
                w.send(t, w.mav.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0))


@pytest.fixture
def run_dir(tmp_path):
    sc = scenario_mod.load(SCENARIO, check_settings=False)
    d = tmp_path / "run"
    d.mkdir()
    for i, v in enumerate(sc.vehicles):
        _write_tlog(d / f"{v.name}.tlog", v.sysid, float(i))
    ts = np.round(np.arange(0.0, T_END + 1e-9, 0.1), 3)
    cols, rows = ["t_s"], []
    for v in sc.vehicles:
        cols += [f"{v.name}_n", f"{v.name}_e", f"{v.name}_d"]
    for t in ts:
        row = [float(t)]
        for v in sc.vehicles:
            n0, e0, _ = v.start_ned_m
            row += [n0 + 1.5 * t, e0 + 0.2 * t, -min(2.5, t)]
        rows.append(row)
    (d / "truth.json").write_text(json.dumps({"sim_time_s": T_END, "track_columns": cols, "track": rows}))
    shutil.copy(sc.path, d / "scenario.toml")
    return d


def test_tlog_reader_sees_every_frame_with_its_timestamp(run_dir):
    msgs = list(iter_tlog(run_dir / "leader.tlog"))
    n = int(T_END * 20) + 1
    kinds = [m.get_type() for _, m in msgs]
    assert kinds.count("ATTITUDE") == n and kinds.count("ATTITUDE_TARGET") == n
    assert kinds.count("LOCAL_POSITION_NED") == n and kinds.count("HEARTBEAT") == 17
    assert msgs[0][0] == pytest.approx(1.7e9) and msgs[-1][0] == pytest.approx(1.7e9 + T_END)


def test_controls_series_decode_angles_rates_thrust_and_the_ignore_mask(run_dir, tmp_path):
    cs = read_controls(run_dir / "f1.tlog")
    t = np.arange(int(T_END * 20) + 1) / 20.0
    roll, pitch, yaw, p, q, r = _signals(t)
    assert cs.vehicle == "f1" and np.allclose(cs.att_t_s, t)
    assert np.allclose(cs.euler_rad, np.c_[roll, pitch, _wrap(yaw)], atol=1e-6)
    assert np.allclose(cs.tgt_euler_rad[:, 0], roll + 0.01, atol=1e-5)  # quaternion -> Euler
    assert np.allclose(cs.tgt_thrust, 0.5 + 0.1 * np.sin(t), atol=1e-6)
    assert np.allclose(cs.pos_local_ned_m[:, 0], 1.0 + t, atol=1e-5)  # f1 is vehicle index 1
    # type_mask: rates and thrust ignored -> NaN, not zeros
    with open(tmp_path / "m.tlog", "wb") as f:
        w = _TlogWriter(f, 1)
        w.send(0.0, w.mav.attitude_target_encode(0, 7 | 64, [1, 0, 0, 0], 0, 0, 0, 0))
    m = read_controls(tmp_path / "m.tlog")
    assert np.all(np.isnan(m.tgt_rates_radps)) and np.isnan(m.tgt_thrust[0]) and np.allclose(m.tgt_euler_rad, 0)


def test_control_figure_lines_carry_the_run_data(run_dir):
    cs = read_controls(run_dir / "leader.tlog")
    fig = plot_controls(cs)
    try:
        ax_t, ax_a, ax_r = fig.axes
        lines = {ln.get_label(): ln for ax in fig.axes for ln in ax.get_lines()}
        x, y = lines["thrust setpoint"].get_data()
        assert x[0] == 0.0 and x[-1] == pytest.approx(T_END)
        assert min(y) == pytest.approx(0.4, abs=2e-3) and max(y) == pytest.approx(0.6, abs=2e-3)
        _, yaw_deg = lines["yaw"].get_data()  # 0.5 rad/s for 8 s wraps past 180 deg: drawn unwrapped
        assert np.all(np.diff(yaw_deg) > 0)
        assert yaw_deg[-1] == pytest.approx(math.degrees(0.5 * T_END), abs=1e-3)
        _, roll_sp = lines["roll setpoint"].get_data()
        assert max(roll_sp) == pytest.approx(math.degrees(0.11), abs=0.05)
        _, p_deg = lines["p"].get_data()
        assert max(p_deg) == pytest.approx(math.degrees(0.1), abs=1e-3)
        assert lines["p"] in ax_r.get_lines() and lines["roll"] in ax_a.get_lines()
        lo, hi = ax_a.get_ylim()  # the axis range covers the data
        assert lo <= math.degrees(-0.1) and hi >= math.degrees(0.5 * T_END)
    finally:
        plt.close(fig)


def test_truth_tracks_become_the_flight_record_of_the_report(run_dir):
    sc = scenario_mod.load(SCENARIO, check_settings=False)
    truth = read_truth(run_dir / "truth.json")
    assert set(truth.pos_ned_m) == {v.name for v in sc.vehicles} and truth.t_s[-1] == pytest.approx(T_END)
    rec = flight_record(truth, sc, {"leader": read_controls(run_dir / "leader.tlog")})
    lt = rec.track("leader")
    assert np.allclose(lt.pos_ned_m[-1], [1.5 * T_END, 0.2 * T_END, -2.5])
    assert np.allclose(lt.vel_ned_mps[5:, 0], 1.5) and lt.yaw_rad[-1] == pytest.approx(0.5 * T_END, abs=1e-6)
    assert np.all(rec.track("f1").yaw_rad == 0.0)  # no tlog given for f1
    assert rec.duration_s == pytest.approx(T_END)
    with pytest.raises(PlotError, match="track_columns"):
        (run_dir / "bad.json").write_text("{}")
        read_truth(run_dir / "bad.json")


def test_plot_run_writes_the_trajectory_and_every_vehicles_controls(run_dir, tmp_path):
    res = plot_run(run_dir, tmp_path / "out")
    names = sorted(p.name for p in res.files)
    assert names == sorted(["trajectory.png"] + [f"{n}_controls.png" for n in ("leader", "f1", "f2", "f3")])
    for p in res.files:
        assert p.stat().st_size > 10_000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert res.skipped == ()
    # one vehicle, no scenario: controls only, the trajectory is skipped with the reason
    (run_dir / "scenario.toml").unlink()
    res = plot_run(run_dir, tmp_path / "out2", ["f2"])
    assert [p.name for p in res.files] == ["f2_controls.png"] and "scenario" in res.skipped[0]
    with pytest.raises(PlotError, match="no tlog"):
        plot_run(run_dir, tmp_path / "out3", ["nobody"])


def test_cli_and_script(run_dir, tmp_path, capsys):
    assert main([str(run_dir), "--vehicle", "leader", "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "leader_controls.png").is_file() and (tmp_path / "cli" / "trajectory.png").is_file()
    assert main([str(tmp_path / "nothing")]) == 2 and "no such run folder" in capsys.readouterr().err
    # the bash wrapper, relative paths from the caller's directory
    out = subprocess.run([str(ROOT / "scripts" / "plot"), "run", "--vehicle", "f3", "--out", "sh"],
                         cwd=run_dir.parent, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert (run_dir.parent / "sh" / "f3_controls.png").is_file()
