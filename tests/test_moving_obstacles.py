"""Moving boxes: their motion, the followers' and the leader's view of them, the metrics and a flight."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion.core.follower import FollowerSettings, _objects_at
from companion.core.obstacles import Box, predicted_boxes, windowed_boxes
from companion.ground.fastloop import FlightRecord, LoopOutcome, VehicleTrack
from companion.ground.report import compute_metrics, plot_flight
from companion.scenario import load, loads
from fastflight import SAMPLING_SLACK_M, fly_fast


def _box(**kw):
    return Box((10.0, -1.0, -6.0), (11.0, 1.0, 0.0), "b", True, **kw)


def test_a_moving_box_moves_at_constant_velocity_or_back_and_forth():
    b = _box(velocity_ned_mps=(0.0, 0.5, 0.0))
    np.testing.assert_allclose(b.centers_at([0.0, 4.0])[1] - b.center, [0.0, 2.0, 0.0])
    s = _box(velocity_ned_mps=(0.0, 0.5, 0.0), travel_m=2.0)   # 4 s out, 4 s back
    np.testing.assert_allclose(s.offset_at(np.array([2.0, 4.0, 6.0, 8.0]))[:, 1], [1.0, 2.0, 1.0, 0.0], atol=1e-12)
    assert not _box().moving and _box().swept(0.0, 10.0) is not None
    with pytest.raises(ValueError):
        _box(velocity_ned_mps=(0.0, 0.5, 0.0), travel_m=-1.0)


def test_the_leader_sees_where_a_moving_box_will_be_and_the_followers_where_it_is_then():
    b = _box(velocity_ned_mps=(0.0, 0.5, 0.0))
    (sw,) = predicted_boxes([b], 2.0, horizon_s=4.0)
    assert sw.lo_ned_m[1] == pytest.approx(-1.0 + 1.0) and sw.hi_ned_m[1] == pytest.approx(1.0 + 3.0)
    ts = np.array([0.0, 1.0, 2.0])
    objs = _objects_at(ts, [b], [], [], FollowerSettings())
    assert objs.moving[0]   # moving margin, like a neighbour
    np.testing.assert_allclose(objs.centres[0][:, 1], [0.0, 0.5, 1.0])


SHUTTLE = """
[scenario]
name = "shuttle_box"
description = "a box shuttles 14 m back and forth across the leg at 1 m/s"
scale = "1:1"
[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.35
[[vehicle]]
name = "f1"
role = "follower"
start = [-2.0, -1.5, 0.0]
radius_m = 0.35
slot = [2.0, -1.5, 0.0]
[[vehicle]]
name = "f2"
role = "follower"
start = [-2.0, 1.5, 0.0]
radius_m = 0.35
slot = [2.0, 1.5, 0.0]
[[obstacle]]
name = "shuttle"
min = [10.0, -8.0, 0.0]
max = [11.0, -7.0, 8.0]
velocity_mps = [0.0, 1.0, 0.0]
travel_m = 14.0
[formation]
start_alt_m = 3.0
start_yaw_deg = 0.0
[goal]
position = [22.0, 0.0, 3.0]
radius_m = 0.5
time_limit_s = 90.0
"""


def test_the_leader_sees_a_shuttling_box_where_it_will_be_as_it_passes():
    b = Box((10.0, -8.0, -8.0), (11.0, -7.0, 0.0), "s", True, velocity_ned_mps=(0.0, 1.0, 0.0), travel_m=14.0)
    (whole,) = predicted_boxes([b], 0.0)   # 8 s of a 1 m/s shuttle: 8 m of its 14 m range
    ts = np.linspace(0.0, 8.0, 81)
    ref = np.c_[2.0 * ts, np.zeros_like(ts), np.full_like(ts, -3.0)]   # passes x = 10.5 at t = 5.25 s
    (seen,) = windowed_boxes([b], 0.0, ts, ref, reach_m=3.0, margin_s=1.0)
    assert seen.hi_ned_m[1] - seen.lo_ned_m[1] < 0.7 * (whole.hi_ned_m[1] - whole.lo_ned_m[1])
    for t in (4.5, 5.25, 6.0):   # where it is while the reference passes is inside what the leader sees
        c = b.centers_at([t])[0]
        assert seen.lo_ned_m[1] <= c[1] <= seen.hi_ned_m[1]
    late = b.retimed(100.0)      # the same motion with its epoch in another time base
    np.testing.assert_allclose(late.centers_at([105.25]), b.centers_at([5.25]))


def test_the_leader_check_judges_a_moving_box_where_it_is_at_each_time():
    from companion.core.elements import Trajectory
    from companion.core.leader import LeaderPlanner, LeaderSettings

    st = LeaderSettings()
    b = Box((10.0, 3.0, -8.0), (11.0, 4.0, 0.0), "m", True, velocity_ned_mps=(0.0, -1.0, 0.0))
    hover = Trajectory.hover(0.0, np.array([10.5, 0.0, -3.0]), 0.0, 20.0)   # the box reaches it at ~2 s
    ok, clear, why = LeaderPlanner(st, [b]).check(hover, hover.pos0_ned_m)
    assert not ok and clear < 0.0, why
    ok, _, why = LeaderPlanner(st, [b.retimed(-10.0)]).check(hover, hover.pos0_ned_m)   # it passed long ago
    assert ok, why


@pytest.mark.slow
def test_a_box_shuttling_across_the_leg_does_not_block_the_leader():
    """The leader passes where the box is not at that time; with the whole 8 s sweep (the box over 8 m
    of its 14 m range) it was blocked and the flight ended at its time limit."""
    f = fly_fast(loads(SHUTTLE, "shuttle_box.toml"), record_dt_s=0.1)
    m = f.metrics
    assert f.outcome is LoopOutcome.REACHED and m["all_reached_goal"], f.outcome
    assert m["collisions"] == [], m["collisions"]
    assert m["min_obstacle_clearance_m"] >= f.scenario.follower_settings().r_a_m - SAMPLING_SLACK_M
    assert m["duration_s"] < 60.0


def test_contacts_with_a_moving_box_are_judged_where_it_is():
    sc = load("moving_box")
    box = sc.obstacles[0]
    t = np.arange(0.0, 10.0, 0.1)
    here = box.centers_at([6.0])[0] - np.array([0.0, 0.0, 1.0])   # where the box is at 6 s, inside it
    tracks = [VehicleTrack(v.name, t, np.tile(here if v.name == "f1" else
                                                  [-20.0 - 3 * i, 0.0, -3.0], (len(t), 1)),
                           np.zeros((len(t), 3)), np.zeros(len(t))) for i, v in enumerate(sc.vehicles)]
    rec = FlightRecord(sc, "fast", LoopOutcome.TIME_LIMIT, tuple(tracks), (), (), None, None, {}, 10.0, 1.0)
    hits = [c for c in compute_metrics(rec)["collisions"] if c["kind"] == "obstacle"]
    assert [c["a"] for c in hits] == ["f1"]
    assert 3.0 < hits[0]["t_s"] < 6.0   # only once the box got there (a static box would hit at t = 0)


@pytest.mark.slow
def test_moving_box_scenario_fast_loop(tmp_path: Path):
    f = fly_fast("moving_box", record_dt_s=0.1)
    assert any(b.moving for b in f.scenario.obstacles)
    m, r_a = f.metrics, f.scenario.follower_settings().r_a_m
    assert f.outcome is LoopOutcome.REACHED and m["all_reached_goal"]
    assert m["collisions"] == [], m["collisions"]
    assert m["min_obstacle_clearance_m"] >= r_a - SAMPLING_SLACK_M
    assert m["min_separation_m"] >= r_a - SAMPLING_SLACK_M
    plot_flight(f.record, tmp_path / "flight.png")
    assert (tmp_path / "flight.png").stat().st_size > 10_000


def test_the_simulator_ground_truth_judges_a_moving_box_where_it_is():
    from sim.world import BoxObstacle, GroundTruth, VehicleSpec, World

    box = BoxObstacle("b", (10.0, -1.0, -6.0), (11.0, 1.0, 0.0), (0.0, 0.5, 0.0))
    gt = GroundTruth(World((VehicleSpec("v", (0.0, 0.0, 0.0), 0.3),), (box,)))
    pos = np.array([[10.5, 3.0, -3.0]])   # 2 m east of the box at t = 0: reached at ~3.4 s
    for k in range(100):
        gt.update(k * 0.1, pos, np.array([True]))
    (c,) = gt.contacts
    assert c.kind == "obstacle" and 3.0 < c.t_start_s < 4.0


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
def test_moving_box_scenario_in_sitl_touches_nothing(tmp_path: Path):
    """The simulator moves the box on its time (the autopilots' time_boot); the companions know where it is
    from the same file (``[world].motion_start_s``) and their autopilots' boot epoch; the leader starts the
    formation when it is at its corners. The simulator's ground truth judges every contact (60-90 s)."""
    from companion.ground import report, sitl

    sc = load("moving_box")
    run_ = sitl.run(sc, tmp_path, sitl.SitlSettings())
    m = sitl.sitl_metrics(run_, report.compute_metrics(run_.record))
    lead = run_.events[sc.leader.name]
    (mv,) = [e for e in lead if e["ev"] == "moving_boxes"]
    assert abs(mv["late_s"]) < 1.0, mv   # the formation started with the box at its corners
    assert run_.exit_codes == {v.name: 0 for v in sc.vehicles}, run_.exit_codes
    assert run_.truth["collisions"] == 0 and m["collisions"] == [], m["collisions"]
    assert run_.record.outcome is LoopOutcome.REACHED and m["all_reached_goal"], m["reached_goal"]
    box = run_.record.scenario.obstacles[0]
    assert box.moving and box.t0_s == pytest.approx(0.0, abs=1.0)   # the record's flight-time axis


def test_only_the_project_simulator_flies_moving_boxes(tmp_path: Path, capsys):
    from companion.ground.fly import EXIT_USAGE, main

    assert main(["moving_box", "--loop", "px4-sitl", "--out", str(tmp_path / "run"), "--quiet"]) == EXIT_USAGE
    err = " ".join(capsys.readouterr().err.split())
    assert "moving boxes" in err and "fix: use --loop sitl or --loop fast" in err, err


def test_the_companions_place_the_boxes_in_vehicle_time_and_a_late_leader_plans_again():
    """Without SITL: the service's epoch of the moving boxes is its autopilot's boot epoch plus
    ``[world].motion_start_s``; a leader starting the formation after it plans its initial plan again
    with the box where it is by then."""
    from companion.core.leader import LeaderPlanner
    from companion.onboard.planner_loop import PlannerLoop
    from companion.onboard.supervisor import Supervisor

    class _Events:
        def __init__(self):
            self.rows = []

        def write(self, ev, **kw):
            self.rows.append((ev, kw))

    class _Service(Supervisor, PlannerLoop):
        pass

    sc = load("moving_box")
    s = _Service.__new__(_Service)
    s.sc, s.events, s.boot_epoch_unix_s = sc, _Events(), 1.8e9
    s.hover_target, s.yaw0 = sc.hover_start_ned_m("leader"), sc.start_yaw_rad
    s.goal = np.asarray(sc.goal.pos_ned_m, float)
    s._log_solve = lambda *a, **k: None
    e_v = s.motion_epoch_v()
    assert e_v == 1.8e9 + sc.motion_start_s
    (box,) = [b for b in s._in_vehicle_time(sc.follower_boxes()) if b.moving]
    np.testing.assert_allclose(box.centers_at([e_v + 4.0]), sc.obstacles[0].centers_at([4.0]), atol=1e-6)
    s.planner = LeaderPlanner(sc.leader_settings(), sc.obstacles)
    s.leader_initial = s.planner.initial_plan(0.0, s.hover_target, s.yaw0, s.goal)
    assert s._initial_for_moving_boxes(e_v, e_v) is s.leader_initial          # on time: the start-up plan
    again = s._initial_for_moving_boxes(e_v + 20.0, e_v)                       # 20 s late: the box is 10 m east
    assert again is not s.leader_initial and again.status.usable
    assert s.planner.boxes[0].t0_s == e_v                                      # re-plans in vehicle time
    assert [kw["late_s"] for ev, kw in s.events.rows if ev == "moving_boxes"] == [0.0, 20.0]


@pytest.mark.parametrize("kw", [dict(lo_ned_m=(0.0, 0.0, math.nan)), dict(hi_ned_m=(1.0, -1.0, 1.0)),
                                dict(lo_ned_m=(0.0, 0.0)), dict(velocity_ned_mps=(0.0, math.inf, 0.0)),
                                dict(velocity_ned_mps=(0.0, 0.0)), dict(travel_m=0.0), dict(travel_m=math.nan),
                                dict(t0_s=math.inf), dict(lo_ned_m=[0.0, 0.0, 2.0]), dict(hi_ned_m=np.array([1.0, 1.0, -1.0]))])
def test_a_bad_box_is_refused_however_its_corners_are_given(kw):
    """Corners and velocity as plain tuples take a scalar check, anything else the general one: both refuse
    the same boxes (and accept the same ones)."""
    good = dict(lo_ned_m=(0.0, 0.0, 0.0), hi_ned_m=(1.0, 1.0, 1.0), name="b")
    Box(**good)
    Box(**dict(good, lo_ned_m=(0, 0, 0), velocity_ned_mps=(0.5, 0, 0), travel_m=2.0))
    Box(**dict(good, lo_ned_m=np.zeros(3), hi_ned_m=[1.0, 1.0, 1.0]))
    with pytest.raises(ValueError):
        Box(**dict(good, **kw))
