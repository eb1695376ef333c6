"""End-to-end SITL flights: the simulator plus one ``python -m companion`` process per vehicle over real
UDP MAVLink and real Zenoh on loopback (``companion.ground.sitl.run`` starts and always stops them all).

Bounds (documented here and in tests/data/sitl_trio.toml): 0 ground-truth contacts over the whole run,
formation error RMS <= 0.3 m and max <= 1.0 m over the cruise, every 1-second setpoint window >= 50 sends, no gap >= 250 ms
while streaming, OFFBOARD requested only after >= 1 s of stream and never rejected.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from companion.ground import report
from companion import scenario
from companion.ground import sitl
from companion.ground.fastloop import LoopOutcome

DATA = Path(__file__).parent / "data"


def _fly(path: Path, out: Path, progress=None):
    sc = scenario.load(path)
    run = sitl.run(sc, out, sitl.SitlSettings(), progress=progress)
    m = sitl.sitl_metrics(run, report.compute_metrics(run.record))
    report.write_metrics(m, out / "metrics.json")
    return sc, run, m


def _stream_before_offboard(run):
    for name, ev in run.events.items():
        started = next(e for e in ev if e["ev"] == "stream_started")
        asked = next(e for e in ev if e["ev"] == "offboard_requested")
        engaged = next(e for e in ev if e["ev"] == "offboard")
        assert started["t_mono"] + 1.0 <= asked["t_mono"] <= engaged["t_mono"], name
        assert asked["sent"] >= 45, (name, asked)
    for d in run.truth["vehicles_detail"]:
        st = d["stats"]
        assert st.get("cmd_176_temporarily_rejected", 0) == 0, (d["name"], st)
        assert st.get("cmd_176_accepted", 0) >= 1, (d["name"], st)
        assert not d["armed"], d     # landed and disarmed


@pytest.mark.network
@pytest.mark.slow
def test_leader_and_two_followers_fly_the_formation_end_to_end(tmp_path, record_property):
    """Also: the default fleet is the secure one (mutual TLS, access control), and the monitor command
    printed for the run, with its read-only certificate, sees every vehicle in flight."""
    import json
    import os
    import shlex
    import subprocess
    import sys

    monitor: list[subprocess.Popen] = []

    def progress(p):
        if p.flight_t_s is not None and p.flight_t_s > 3.0 and not monitor:
            args = shlex.split(p.monitor_cmd)[1:] + ["--once", "--json", "--wait-s", "8"]
            monitor.append(subprocess.Popen([sys.executable, "-m", "companion.ground.monitor", *args],
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                            env=dict(os.environ, PYTHONPATH=str(DATA.parent.parent))))

    try:
        sc, run, m = _fly(DATA / "sitl_trio.toml", tmp_path, progress)
        out, err = monitor[0].communicate(timeout=60)
    finally:
        for p in monitor:
            if p.poll() is None:
                p.kill()
                p.wait(5)
    assert monitor[0].returncode == 0, err
    snap = json.loads(out)
    assert {v["name"] for v in snap["vehicles"]} == {"leader", "f1", "f2"}
    assert all(v["alive"] for v in snap["vehicles"]), snap["vehicles"]
    drops = {v["name"]: v["drops"] for v in snap["vehicles"] if v["drops"] is not None}  # from statuses (1-2 Hz)
    print("drops seen by the monitor:", drops)
    assert drops and all(sum(d.values()) == 0 for d in drops.values()), drops
    assert set(next(iter(drops.values()))) >= {"zenoh_malformed", "zenoh_replayed", "zenoh_future"}
    fleet = (tmp_path / "fleet" / "fleet.toml").read_text()
    assert "access_control = true" in fleet and "tls_ca" in fleet
    assert 'listen = ["tls/127.0.0.1:' in (tmp_path / "fleet" / "leader.toml").read_text()
    assert "--tls-cert" in (tmp_path / "monitor.txt").read_text()
    record_property("metrics", {k: m[k] for k in ("formation_error_rms_m", "formation_error_max_m",
                                                  "min_separation_m", "setpoint_rate_min_hz",
                                                  "setpoint_jitter_p99_ms_max", "solve_ms_by_role")})
    print({k: m[k] for k in ("formation_error_rms_m", "formation_error_max_m", "min_separation_m",
                             "setpoint_rate_min_hz", "setpoint_jitter_p99_ms_max", "solve_ms_by_role")})
    assert run.exit_codes == {"leader": 0, "f1": 0, "f2": 0}, run.exit_codes
    assert run.record.outcome is LoopOutcome.REACHED
    assert m["collisions"] == [] and run.truth["collisions"] == 0
    assert m["min_separation_m"] > 0.25 and m["min_obstacle_clearance_m"] > 0.6
    assert m["all_reached_goal"], m["reached_goal"]
    assert m["formation_error_rms_m"] <= 0.3 and m["formation_error_max_m"] <= 1.0
    # every trailing 1 s window of sends holds >= 50 setpoints (the companions stream at 60 Hz on deadlines
    # so that a loaded machine stays above the requirement), and no gap comes near COM_OF_LOSS_T (1 s)
    assert m["setpoint_rate_min_hz"] >= 50.0
    assert max(p["max_gap_ms"] for p in m["setpoint_by_vehicle"].values()) < 250.0
    assert all(math.isfinite(p["jitter_p99_ms"]) for p in m["setpoint_by_vehicle"].values())
    _stream_before_offboard(run)
    assert report.check_expectations(run.record, m, sc.formation_radius_m) == []


@pytest.mark.network
@pytest.mark.slow
def test_follower_failure_the_stopped_vehicle_is_passed_without_contact(tmp_path):
    sc, run, m = _fly(scenario.resolve("follower_failure"), tmp_path)
    print({k: m[k] for k in ("formation_error_rms_m", "formation_error_max_m", "min_separation_m",
                             "min_separation_pair", "setpoint_rate_min_hz", "stopped", "reached_goal")})
    assert run.exit_codes == {"leader": 0, "f1": 0, "f2": 0, "f3": 0}, run.exit_codes
    assert set(m["stopped"]) == {"f2"} and m["stopped"]["f2"] == pytest.approx(6.0, abs=0.6)
    f2 = next(e for e in run.events["f2"] if e["ev"] == "silent")   # stopped publishing, at rest
    assert f2["pos"] is not None
    assert m["collisions"] == [] and run.truth["collisions"] == 0
    assert m["min_separation_m"] > 0.1
    assert m["all_reached_goal"], m["reached_goal"]
    assert run.record.outcome is LoopOutcome.REACHED
    _stream_before_offboard(run)
