"""Real autopilot software as the SITL loop (``./scripts/fly --loop px4-sitl|ardupilot-sitl``): the pure
parts always, the flights only when a build is present (``FORMATION_PX4_DIR`` = a PX4 ``build/px4_sitl_sih``
directory, ``FORMATION_ARDUPILOT_DIR`` = an ArduPilot tree with ``build/sitl/bin/arducopter``)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion import scenario
from companion.ground.real_sitl import (ArduCopterLauncher, GeoOrigin, LoopUnavailable, Px4SihLauncher,
                                        kill_response, launcher_for, truth_from_series)
from tests.conftest import ROOT

DATA = Path(__file__).parent / "data"


def test_geodetic_round_trip_and_missing_builds_say_why(tmp_path, monkeypatch):
    o = GeoOrigin()
    for p in ([0.0, 0.0, 0.0], [30.0, -4.0, -2.5], [-120.0, 75.0, -10.0]):
        assert np.allclose(o.to_ned(*o.to_geo(p)), p, atol=1e-6)
    monkeypatch.delenv("FORMATION_PX4_DIR", raising=False)
    with pytest.raises(LoopUnavailable, match="--px4 DIR or set FORMATION_PX4_DIR"):
        launcher_for("px4-sitl", None)
    with pytest.raises(LoopUnavailable, match="missing bin/px4"):
        Px4SihLauncher(tmp_path)
    with pytest.raises(LoopUnavailable, match="build/sitl/bin/arducopter"):
        ArduCopterLauncher(tmp_path)


def test_fly_refuses_a_missing_build_with_exit_2(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-m", "companion.ground.fly", str(DATA / "sitl_solo.toml"), "--loop",
                          "ardupilot-sitl", "--ardupilot", str(tmp_path), "--quiet", "--out", str(tmp_path / "o")],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    text = " ".join((res.stdout + res.stderr).split())     # rich wraps long lines
    assert res.returncode == 2 and "not a usable ardupilot SITL build" in text, text


@pytest.mark.parametrize("args, words", [
    (["--loop", "fast", "--estimator-error", "on"], "options of the built-in simulator"),
    (["--loop", "sitl", "--kill-companion", "nobody:3"], "expected VEHICLE:FLIGHT_S"),
    (["--loop", "fast", "--kill-companion", "leader:3"], "needs a SITL loop"),
])
def test_fly_refuses_misused_simulator_and_kill_options_with_exit_2(tmp_path, args, words):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-m", "companion.ground.fly", str(DATA / "sitl_solo.toml"), *args, "--quiet",
                          "--out", str(tmp_path / "o")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    text = " ".join((res.stdout + res.stderr).split())
    assert res.returncode == 2 and words in text, text


def test_fly_passes_the_estimator_options_to_the_simulator():
    from companion.ground.fly import sim_realism_args

    assert sim_realism_args("on", "off") == ("--estimator-error", "on", "--origin-offset", "off")
    assert sim_realism_args(None, None) == ()


def test_truth_from_series_finds_contacts_and_clearances():
    sc = scenario.resolve("leader_avoidance")
    sc = scenario.load(sc)
    t = np.linspace(0.0, 10.0, 101)
    series = {}
    for k, v in enumerate(sc.vehicles):
        p = np.tile(np.asarray(v.start_ned_m, float), (len(t), 1))
        series[v.name] = (t + 0.01 * k, p)
    first, second = sc.vehicles[0].name, sc.vehicles[1].name
    series[second][1][50:] = series[first][1][50:] + [0.3, 0.0, 0.0]   # touches the first from t = 5 s
    tr = truth_from_series(sc, series)
    assert tr["collisions"] >= 1
    c = next(c for c in tr["contacts"] if c["kind"] == "vehicle")
    assert {c["a"], c["b"]} == {first, second} and c["t_start_s"] == pytest.approx(5.0, abs=0.11)
    assert tr["track_columns"][0] == "t_s" and len(tr["track"][0]) == 1 + 3 * len(sc.vehicles)
    assert tr["min_obstacle_clearance_by_pair_m"]


def test_kill_response_reads_detection_drift_and_landing_from_the_truth():
    # flies north at 1.5 m/s, killed at 10 s; flies on for 1.5 s, brakes over 1 s, then descends at 0.7 m/s
    t = np.arange(0.0, 30.0, 0.1)
    n = np.where(t < 11.5, 1.5 * t, 17.25 + 1.5 * np.minimum(t - 11.5, 1.0) - 0.75 * np.minimum(t - 11.5, 1.0) ** 2)
    d = np.where(t < 12.5, -2.5, np.minimum(0.0, -2.5 + 0.7 * (t - 12.5)))
    truth = {"track_columns": ["t_s", "leader_n", "leader_e", "leader_d"],
             "track": [[float(a), float(b), 0.0, float(c)] for a, b, c in zip(t, n, d)]}
    r = kill_response(truth, "leader", 10.0)
    assert r.kill_speed_mps == pytest.approx(1.5, abs=0.05)
    assert r.detect_s == pytest.approx(2.5, abs=0.15)          # the descent began 2.5 s after the kill
    assert r.stop_s == pytest.approx(2.5, abs=0.15)
    assert r.land_s == pytest.approx(2.5 + (2.5 - 0.3) / 0.7, abs=0.2)   # within 0.3 m of the ground
    assert r.flown_on_m == pytest.approx(18.0 - 15.0, abs=0.05) and r.landing_pos_ned_m[2] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="does not cover the kill"):
        kill_response(truth, "leader", 40.0)
    # still in the air at the end of the track: no landing
    truth["track"] = [row[:3] + [-2.5] for row in truth["track"]]
    assert kill_response(truth, "leader", 10.0).land_s is None


def _fly_real(loop: str, flag: str, build: str, out: Path, *extra: str) -> tuple[int, dict]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-m", "companion.ground.fly", str(DATA / "sitl_solo.toml"), "--loop", loop,
                          flag, build, "--quiet", "--out", str(out), *extra], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=600)
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    assert "Traceback" not in res.stderr, res.stderr[-3000:]    # judged and summarised, never a crash
    assert res.returncode in (0, 1), (res.returncode, res.stderr[-3000:])
    return res.returncode, m | {"_stdout": res.stdout[-3000:]}


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("FORMATION_PX4_DIR"), reason="no PX4 SIH build: set FORMATION_PX4_DIR")
def test_px4_sih_flies_a_leader_to_its_goal_and_lands(tmp_path):
    rc, m = _fly_real("px4-sitl", "--px4", os.environ["FORMATION_PX4_DIR"], tmp_path / "run")
    assert m.get("companion_exit_codes") == {"leader": 0}, m
    assert m["collisions"] == []
    # ground truth (SIH), not the vehicle's estimate: within the estimator's error of the goal
    assert m["leader_goal_distance_m"] < 2.5, m


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("FORMATION_ARDUPILOT_DIR"),
                    reason="no ArduCopter SITL build: set FORMATION_ARDUPILOT_DIR")
@pytest.mark.fleet
def test_arducopter_sitl_flies_a_leader_to_its_goal_and_lands(tmp_path):
    rc, m = _fly_real("ardupilot-sitl", "--ardupilot", os.environ["FORMATION_ARDUPILOT_DIR"], tmp_path / "run")
    assert m.get("companion_exit_codes") == {"leader": 0}, m
    assert m["collisions"] == []
    assert m["leader_goal_distance_m"] < 2.5, m


#: the killed-companion flights: the leader cruises at 1.2 m/s when its companion is SIGKILLed
KILL_AT_FLIGHT_S = 8.0
#: what an operator may expect from the SITL loop's failsafes (PX4: COM_OF_LOSS_T 1 s -> Land; ArduCopter:
#: FS_GCS_TIMEOUT 2 s -> Land, which a failsafe enters with a 4 s pause before descending, GUID_TIMEOUT
#: 1 s): the descent begins within 8 s, the vehicle lands within 40 s, at most 6 m from where it was when
#: its companion died (measured: PX4 SIH 2.6 s / 14.3 s / 1.8 m, ArduCopter 5.7-6.1 s / 10.1-10.4 s / 2.9-3.3 m)
KILL_DETECT_MAX_S, KILL_LAND_MAX_S, KILL_FLOWN_ON_MAX_M = 8.0, 40.0, 6.0


def _assert_failsafe_landed(m: dict) -> dict:
    assert m.get("companion_exit_codes") == {"leader": -9}, m        # SIGKILL, no clean-up
    assert m["collisions"] == [] or all(c.get("kind") == "ground" for c in m["collisions"]), m
    (k,) = m["killed_companions"]
    assert "error" not in k, k
    assert k["kill_pos_ned_m"][2] < -1.0, k                            # it was in the air when killed
    assert k["detect_s"] is not None and k["detect_s"] <= KILL_DETECT_MAX_S, k
    assert k["land_s"] is not None and k["land_s"] <= KILL_LAND_MAX_S, k
    assert k["flown_on_m"] <= KILL_FLOWN_ON_MAX_M, k
    assert abs(k["landing_pos_ned_m"][2]) < 0.3, k                     # on the ground (truth)
    return k


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("FORMATION_ARDUPILOT_DIR"),
                    reason="no ArduCopter SITL build: set FORMATION_ARDUPILOT_DIR")
@pytest.mark.fleet
def test_arducopter_lands_a_vehicle_whose_companion_was_killed(tmp_path):
    rc, m = _fly_real("ardupilot-sitl", "--ardupilot", os.environ["FORMATION_ARDUPILOT_DIR"], tmp_path / "run",
                      "--kill-companion", f"leader:{KILL_AT_FLIGHT_S:g}")
    k = _assert_failsafe_landed(m)
    print("ArduCopter SITL, killed companion:", json.dumps(k))


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("FORMATION_PX4_DIR"), reason="no PX4 SIH build: set FORMATION_PX4_DIR")
def test_px4_sih_lands_a_vehicle_whose_companion_was_killed(tmp_path):
    rc, m = _fly_real("px4-sitl", "--px4", os.environ["FORMATION_PX4_DIR"], tmp_path / "run",
                      "--kill-companion", f"leader:{KILL_AT_FLIGHT_S:g}")
    k = _assert_failsafe_landed(m)
    print("PX4 SIH, killed companion:", json.dumps(k))
