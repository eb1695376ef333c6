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


def _fly(path: Path, out: Path):
    sc = scenario.load(path)
    run = sitl.run(sc, out, sitl.SitlSettings())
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
    sc, run, m = _fly(DATA / "sitl_trio.toml", tmp_path)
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


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "known limitation: with the simulator's default offboard-loss action (return at 5 m) the dead leader's "
    "region (climb box round its last position, landing column at its home) contains both followers of this "
    "2 m formation, whose MPC then finds no plan that does not get closer and lands f2 by the failure ladder; "
    "f1 does take over within the bound. Needs a measured a_dev / keep time and a hold or land loss action"))
def test_leader_companion_killed_the_first_follower_leads_the_formation_to_the_goal(tmp_path):
    """Leader loss with succession end to end: the leader's companion is killed (SIGKILL) mid-flight; its
    autopilot flies its offboard-loss failsafe (the simulator's default: return at 5 m); f1, first in the
    configured order, takes over the leader's last plan and leads f2 to the goal; nobody touches anybody."""
    sc = scenario.load(DATA / "sitl_trio.toml")
    kill_s = 4.0
    settings = sitl.SitlSettings(
        vehicle_config_append='[failsafe]\non_leader_lost = "succeed"\nsuccession = ["f1", "f2"]',
        kill_at_flight_s=(("leader", kill_s),))
    run = sitl.run(sc, tmp_path, settings)
    assert run.exit_codes["f1"] == 0 and run.exit_codes["f2"] == 0, run.exit_codes
    succ = [e for e in run.events["f1"] if e["ev"] == "succession"]
    assert succ and succ[0]["acting_leader"] == "f1", [e["ev"] for e in run.events["f1"]][-30:]
    t0 = next(e["t0_v"] for e in run.events["f1"] if e["ev"] == "formation_start")
    took_s = succ[0]["t_v"] - t0 - kill_s
    assert took_s <= 1.5 + 2 * sc.follower_period_s + 1.0, took_s   # leader_lost_s + two periods (+ kill latency)
    f2_succ = [e for e in run.events["f2"] if e["ev"] == "succession"]
    assert f2_succ and f2_succ[0]["acting_leader"] == "f1"
    assert run.truth["collisions"] == 0, run.truth["contacts"]
    # f1 ended where the leader would have: in the goal zone (plus its tracking tolerance)
    names = [v["name"] for v in run.truth["vehicles"]]
    track = run.truth["track"][-1]
    i = names.index("f1")
    f1_end = track[1 + 3 * i: 4 + 3 * i]
    goal = sc.goal.pos_ned_m
    assert math.dist(f1_end[:2], goal[:2]) <= sc.goal.radius_m + sc.goal.follower_tolerance_m, f1_end
