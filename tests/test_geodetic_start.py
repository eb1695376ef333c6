"""The start checked against the fleet's geodetic origin (config ``[geodetic]``): the flat-earth frame
(``companion.core.frames.GeodeticFrame``), the pure check (``frame_origin.geodetic_start``), its config
messages, and the companion refusing / accepting a take-off against the simulator's PX4 and ArduCopter
personalities over real UDP MAVLink."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion import scenario
from companion.core.frames import GeodeticFrame
from companion.ground import report, sitl
from companion.onboard.config import ConfigError, load_vehicle_config
from companion.onboard.frame_origin import GeoStartSettings, OriginError, geodetic_start
from tests.test_config import F1, FLEET

DATA = Path(__file__).parent / "data"
#: the simulator's geodetic reference when the world file gives none (sim/world.py)
SIM_ORIGIN = (47.397742, 8.545594, 488.0)


def test_the_flat_earth_frame_has_the_ellipsoids_degree_lengths_and_round_trips():
    # lengths of one degree on WGS-84 (geodesy tables): latitude 110 574 m at the equator, 111 132 m at
    # 45 deg; longitude 78 847 m at 45 deg
    assert GeodeticFrame(0.0, 0.0, 0.0).to_ned(1e-3, 0.0, 0.0)[0] * 1e3 == pytest.approx(110574, abs=2)
    f45 = GeodeticFrame(45.0, 10.0, 100.0)
    assert f45.to_ned(45.001, 10.0, 100.0)[0] * 1e3 == pytest.approx(111132, abs=2)
    assert f45.to_ned(45.0, 10.001, 100.0)[1] * 1e3 == pytest.approx(78847, abs=2)
    assert f45.to_ned(45.0, 10.0, 103.5)[2] == pytest.approx(-3.5)
    f = GeodeticFrame(*SIM_ORIGIN)
    p = np.array([[300.0, -200.0, -5.0], [-450.0, 120.0, 2.0]])
    assert np.allclose(f.to_ned(*f.to_geodetic(p)), p, atol=1e-6)
    assert GeodeticFrame(0.0, 179.9999, 0.0).to_ned(0.0, -179.9999, 0.0)[1] == pytest.approx(22.26, abs=0.01)
    with pytest.raises(ValueError):
        GeodeticFrame(91.0, 0.0, 0.0)


def test_geodetic_start_accepts_the_start_refuses_elsewhere_and_falls_back_on_origin_and_home():
    s = GeoStartSettings(*SIM_ORIGIN, start_tol_xy_m=2.0, start_tol_z_m=5.0, source="x/fleet.toml: all.geodetic.origin")
    f = GeodeticFrame(*SIM_ORIGIN)
    home = np.array([-2.0, 2.0, 0.0])
    gps = [list(f.to_geodetic(home + [0.3 * k, -0.2, -0.5])) for k in range(5)]   # a GPS wandering round it
    g = geodetic_start(s, home, global_pos_lla=gps)
    assert g.source == "GLOBAL_POSITION_INT" and g.samples == 5 and g.distance_xy_m < 1.0
    # 10 m east of its start: refused, naming the check, the numbers, the keys and the fix
    with pytest.raises(OriginError) as e:
        geodetic_start(s, home, global_pos_lla=[list(f.to_geodetic(home + [0.0, 10.0, 0.0]))])
    msg = str(e.value)
    for words in ("not at its configured start", "10.00 m horizontally", "x/fleet.toml: all.geodetic.origin",
                  "geodetic.start_tol_xy_m = 2", "fix:"):
        assert words in msg, msg
    # no GLOBAL_POSITION_INT: the local frame's geodetic origin plus the latched local position
    origin = f.to_geodetic(home - [0.4, 0.1, 0.7])          # the EKF origin, off the start
    g = geodetic_start(s, home, gps_origin_lla=origin, mean_local_ned_m=[0.4, 0.1, 0.7])
    assert g.source == "GPS_GLOBAL_ORIGIN" and g.distance_xy_m < 1e-6 and g.distance_z_m < 1e-6
    # only HOME_POSITION: home geodetic and local
    h = (*f.to_geodetic(home + [0, 0, -0.2]), 0.0, 0.0, -0.2)
    g = geodetic_start(s, home, home_lla_local=h, mean_local_ned_m=[0.5, 0.0, -0.2])    # 0.5 m off home locally
    assert g.source == "HOME_POSITION" and g.distance_xy_m == pytest.approx(0.5, abs=1e-6)
    with pytest.raises(OriginError, match=r"\(HOME_POSITION\).*5.00 m horizontally"):
        geodetic_start(s, home, home_lla_local=h, mean_local_ned_m=[5.0, 0.0, -0.2])
    with pytest.raises(OriginError, match="no geodetic position"):
        geodetic_start(s, home)


@pytest.mark.parametrize("fleet_extra, vehicle_extra, key, words", [
    ("[all.geodetic]\nstart_tol_xy_m = 3.0\n", "", "all.geodetic.start_tol_xy_m", "without a fleet origin"),
    ("[all.geodetic]\norigin = [95.0, 8.5, 400.0]\n", "", "all.geodetic.origin", "not a position on earth"),
    ("[all.geodetic]\norigin = [47.0, 8.5]\n", "", "all.geodetic.origin", "expected 3 finite numbers"),
    ("[all.geodetic]\norigin = [47.0, 8.5, 400.0]\nstart_tol_z_m = 0\n", "", "all.geodetic.start_tol_z_m",
     "must be above 0"),
    ("[all.geodetic]\norigin = [47.0, 8.5, 400.0]\n", "", "home", "from the fleet's geodetic origin"),
])
def test_bad_geodetic_config_names_the_file_key_and_fix(fleet, fleet_extra, vehicle_extra, key, words):
    v = F1
    if key == "home":
        v = F1.replace("home = [-2.0, -2.0, 0.0]", "home = [1500.0, -2.0, 0.0]")
    path = fleet(FLEET + fleet_extra, v + vehicle_extra)
    with pytest.raises(ConfigError) as e:
        load_vehicle_config(path, check_scenario=False)
    msg = str(e.value)
    assert key in msg and words in msg and "fix:" in msg, msg


def test_a_geodetic_origin_loads_with_default_tolerances(fleet):
    v = F1.replace('role = "follower"', 'role = "follower"\nslot = [2.0, -2.0, 0.0]')
    path = fleet(FLEET + "[all.geodetic]\norigin = [47.397742, 8.545594, 488.0]\n", v)
    g = load_vehicle_config(path, check_scenario=False).geodetic
    assert (g.origin_lat_deg, g.start_tol_xy_m, g.start_tol_z_m) == (47.397742, 2.0, 5.0)
    assert g.source.endswith("fleet.toml: all.geodetic.origin")
    assert load_vehicle_config(fleet(FLEET, v), check_scenario=False).geodetic is None


@pytest.fixture
def fleet(tmp_path, monkeypatch):
    """Writes a fleet file and one vehicle file in tmp_path/x (messages then say x/f1.toml)."""
    monkeypatch.chdir(tmp_path)
    d = tmp_path / "x"
    d.mkdir()

    def write(fleet_text=FLEET, vehicle_text=F1):
        (d / "fleet.toml").write_text(fleet_text)
        (d / "f1.toml").write_text(vehicle_text)
        return d / "f1.toml"

    return write


def _geodetic_table(lat, lon, alt) -> str:
    return f"[geodetic]\norigin = [{lat!r}, {lon!r}, {alt!r}]\n"


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_companion_off_its_geodetic_start_refuses_to_take_off(tmp_path, autopilot):
    sc = scenario.load(DATA / "sitl_solo.toml")
    lat, lon, alt = SIM_ORIGIN
    # the fleet's origin 7.5 m west of the world's; the latch retries for the ready wait (the GPS may
    # settle), 20 s here
    wrong = _geodetic_table(lat, lon + 1e-4, alt) + "[startup]\nautopilot_ready_timeout_s = 20.0\n"
    speed = 4.0 if autopilot == "ardupilot" else 1.0       # ArduCopter's 40 s readiness at 4x
    with pytest.raises(sitl.SitlError, match="formation never started"):
        sitl.run(sc, tmp_path, sitl.SitlSettings(autopilot=autopilot, vehicle_config_append=wrong, speedup=speed,
                                                 sim_args=("--origin-offset", "on")))
    text = (tmp_path / "logs" / "leader.out").read_text()
    assert "not ready to fly" in text, text[-3000:]          # the exit-3 path (companion/__main__.py)
    assert "not at its configured start by its geodetic position (GLOBAL_POSITION_INT)" in text, text[-3000:]
    assert "7.5" in text and "m horizontally" in text
    assert "geodetic.origin" in text and "fix:" in text
    evs = _events(tmp_path)
    assert evs and not any(e["ev"] in ("frame", "takeoff") or e.get("phase") == "takeoff" for e in evs)


def _events(out: Path) -> list[dict]:
    import json
    p = out / "logs" / "leader" / "leader.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.exists() else []


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_companion_at_its_geodetic_start_flies_with_an_origin_offset_and_estimator_error(tmp_path, autopilot):
    sc = scenario.load(DATA / "sitl_solo.toml")
    # ArduCopter: real time (its GCS failsafe counts sim seconds against the companion's wall-clock
    # heartbeats) with a 10 s readiness instead of 40 s
    speed, extra = (1.0, ("--ready-delay", "10")) if autopilot == "ardupilot" else (2.0, ())
    run = sitl.run(sc, tmp_path, sitl.SitlSettings(
        autopilot=autopilot, vehicle_config_append=_geodetic_table(*SIM_ORIGIN), speedup=speed,
        sim_args=("--origin-offset", "on", "--estimator-error", "on", "--seed", "5", *extra)))
    m = sitl.sitl_metrics(run, report.compute_metrics(run.record))
    assert run.exit_codes == {"leader": 0}, run.exit_codes
    # the leader judges its goal on its own estimate; by the ground truth it may end outside the goal radius
    # by the estimator's error (about 0.4 m RMS), so only "no contact" is asserted on the truth here
    assert m["collisions"] == [], m["collisions"]
    g = next(e for e in run.events["leader"] if e["ev"] == "geodetic_start")
    assert g["source"] == "GLOBAL_POSITION_INT" and g["distance_xy_m"] < 1.0 and g["distance_z_m"] < 1.5, g
    fr = next(e for e in run.events["leader"] if e["ev"] == "frame")
    if autopilot == "px4":   # the local origin was off the start and the latch took it out
        assert math.dist(fr["mean_local_ned_m"], (0.0, 0.0, 0.0)) > 0.05, fr


@pytest.mark.network
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_link_reads_the_simulators_geodetic_messages_and_each_source_finds_the_start(procs, autopilot):
    """Every source of the geodetic check, from the simulator's messages over real UDP: GLOBAL_POSITION_INT,
    GPS_GLOBAL_ORIGIN (asked for) with the local position, HOME_POSITION with the local position; on PX4
    with the local origin off the start."""
    import time

    from pymavlink.dialects.v20 import common as mav

    from companion.onboard.mavlink_link import MavlinkLink
    from tests.simharness import start_sim

    extra = ["--origin-offset", "on", "--seed", "4"] + (["--autopilot", "ardupilot", "--ready-delay", "1.0"]
                                                         if autopilot == "ardupilot" else [])
    proc, ports, truth = start_sim(procs, 1, *extra, speedup=1.0)
    link = MavlinkLink(f"udpin:127.0.0.1:{ports[0]}", source_system=200, source_component=191)
    try:
        link.connect(15.0)
        link.request_intervals({mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0, mav.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
                                mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0}, strict=False)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            g, tel = link.geodetic(), link.telemetry()
            if all(x is not None for x in (g.global_lla, g.gps_origin_lla, g.home_lla_local, tel.pos_ned_m)):
                break
            time.sleep(0.1)
    finally:
        link.close()
    assert all(x is not None for x in (g.global_lla, g.gps_origin_lla, g.home_lla_local, tel.pos_ned_m)), (g, tel)
    s = GeoStartSettings(*SIM_ORIGIN, start_tol_xy_m=0.2, start_tol_z_m=0.3)
    home = np.zeros(3)                       # the simulator's vehicle 0 starts at the world origin
    local = tel.pos_ned_m
    for kw in ({"global_pos_lla": [g.global_lla]}, {"gps_origin_lla": g.gps_origin_lla},
               {"home_lla_local": g.home_lla_local}):
        r = geodetic_start(s, home, mean_local_ned_m=local, **kw)
        assert r.distance_xy_m < 0.2 and r.distance_z_m < 0.3, (kw, r)
    if autopilot == "px4":                   # the local origin is off the start, the geodetic origin says so
        assert np.linalg.norm(local) > 0.05
        assert np.allclose(GeodeticFrame(*SIM_ORIGIN).to_ned(*g.gps_origin_lla), -local, atol=0.05)
