"""report.py on a synthetic FlightRecord whose metrics are known in closed form."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion.core.elements import Element, Trajectory
from companion.ground.fastloop import (FastLoopSettings, FlightRecord, LoopOutcome, SolveRecord, VehicleTrack,
                                slot_target_from_track)
from companion.ground.report import check_expectations, compute_metrics, write_report
from companion.core.results import SolveStatus
from companion.scenario import Slot, loads

SCENARIO = """
[scenario]
name = "synthetic"
[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.3
[[vehicle]]
name = "f1"
role = "follower"
start = [-2.0, 1.0, 0.0]
radius_m = 0.3
slot = [2.0, 1.0, 0.0]
[[vehicle]]
name = "f2"
role = "follower"
start = [-2.0, -1.0, 0.0]
radius_m = 0.3
slot = [2.0, -1.0, 0.0]
[[obstacle]]
name = "post"
min = [4.0, {ylo}, 0.0]
max = [5.0, {yhi}, 4.0]
[formation]
start_alt_m = 2.0
[goal]
position = [10.0, 0.0, 2.0]
radius_m = 0.5
[expect]
formation_error_rms_max_m = 0.25
"""


def _record(ylo=-3.0, yhi=-2.0, stop_f2_at=None) -> FlightRecord:
    sc = loads(SCENARIO.format(ylo=ylo, yhi=yhi), "synthetic.toml", check_settings=False)
    t = np.arange(0.0, 10.0 + 1e-9, 0.05)
    z = np.zeros_like(t)
    alt = np.full_like(t, -2.0)  # NED down
    # leader: north at 1 m/s, 2 m up; f1 0.3 m east of its slot target; f2 exactly in its slot
    lead = np.stack([t, z, alt], 1)
    f1 = np.stack([t - 2.0, z + 1.3, alt], 1)
    f2 = np.stack([t - 2.0, z - 1.0, alt], 1)
    if stop_f2_at is not None:
        k = int(np.searchsorted(t, stop_f2_at))
        f2[k:] = f2[k]
    vel = np.tile([1.0, 0.0, 0.0], (len(t), 1))
    tracks = tuple(VehicleTrack(n, t, p, vel, np.zeros_like(t)) for n, p in
                   (("leader", lead), ("f1", f1), ("f2", f2)))
    solves = tuple(SolveRecord("f1", 0.1 * i, SolveStatus.OK, (i + 1) * 1e-3, 5, 1.0) for i in range(100))
    init = Trajectory(0.0, (0.0, 0.0, -2.0), 0.0, (Element(1.0, 0.0, 0.0, 10.0),))
    return FlightRecord(sc, "fast", LoopOutcome.REACHED, tracks, (), solves, init, None,
                        {} if stop_f2_at is None else {"f2": stop_f2_at}, 10.0, 0.5, FastLoopSettings())


def test_slot_target_from_track_straight_line_and_before_start():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    pos = np.stack([t, 0 * t, 0 * t - 2.0], 1)
    yaw = np.zeros(4)
    # 1 m of arc flown, p = 2: one metre behind the start, extended along the start heading
    tgt = slot_target_from_track(t, pos, yaw, Slot(2.0, 1.0, 0.5), 1.0)
    np.testing.assert_allclose(tgt, [-1.0, 1.0, -2.5])
    tgt = slot_target_from_track(t, pos, yaw, Slot(0.5, -1.0, 0.0), 3.0)
    np.testing.assert_allclose(tgt, [2.5, -1.0, -2.0])


def test_slot_target_heading_east_puts_positive_q_south():
    # heading east (yaw = +pi/2): the right-hand side is south (-x)
    t = np.array([0.0, 1.0])
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    tgt = slot_target_from_track(t, pos, np.full(2, math.pi / 2), Slot(0.0, 2.0, 0.0), 1.0)
    np.testing.assert_allclose(tgt, [-2.0, 1.0, 0.0], atol=1e-12)


def test_metrics_match_synthetic_flight(tmp_path):
    rec = _record()
    m = write_report(rec, tmp_path)
    assert (tmp_path / "flight.png").stat().st_size > 20_000
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(m))
    for key in ("scenario", "loop", "collisions", "min_separation_m", "min_obstacle_clearance_m",
                "all_reached_goal", "formation_error_rms_m", "formation_error_max_m", "duration_s",
                "real_time_factor", "solve_ms_p50", "solve_ms_p99"):
        assert key in on_disk, key
    assert m["scenario"] == "synthetic" and m["loop"] == "fast"
    assert m["collisions"] == []
    # closest pair: leader-f2, centres sqrt(2^2 + 1^2) apart, radii 0.3 + 0.3 (f1-f2: 2.3 m, f1: 0.3 m further)
    assert m["min_separation_m"] == pytest.approx(math.sqrt(5.0) - 0.6)
    assert sorted(m["min_separation_pair"]) == ["f2", "leader"]
    # f2 at y = -1 passes the post (y in [-3, -2]) at 1.0 m from its centre: a 0.7 m surface gap (radius 0.3)
    assert m["min_obstacle_centre_distance_m"] == pytest.approx(1.0)
    assert m["min_obstacle_clearance_m"] == pytest.approx(0.7)   # the same quantity as truth.json's key
    assert m["min_leader_obstacle_centre_distance_m"] == pytest.approx(2.0)
    # f1 0.3 m off, f2 on its slot: pooled RMS 0.3 / sqrt(2), max 0.3
    assert m["formation_error_rms_m"] == pytest.approx(0.3 / math.sqrt(2), rel=1e-6)
    assert m["formation_error_max_m"] == pytest.approx(0.3, rel=1e-6)
    assert m["cruise_end_s"] == pytest.approx(9.5)
    assert m["all_reached_goal"] is True
    assert m["duration_s"] == 10.0 and m["real_time_factor"] == pytest.approx(20.0)
    assert m["solve_ms_p50"] == pytest.approx(50.5)
    assert m["solve_ms_p99"] == pytest.approx(np.percentile(np.arange(1, 101), 99))
    assert check_expectations(rec, m, unseen_margin_m=1.0) == []


def test_box_contact_is_a_collision_and_negative_clearance(tmp_path):
    rec = _record(ylo=-1.2, yhi=-0.5)  # f2 (y = -1) flies through the post
    m = compute_metrics(rec)
    kinds = {(c["kind"], c["a"], c["b"]) for c in m["collisions"]}
    assert ("obstacle", "f2", "post") in kinds
    assert m["obstacle_centre_distance_by_vehicle_m"]["f2"] == pytest.approx(-0.2)
    # leader at y = 0 is 0.5 m from the post: closer than nothing, but not a contact (radius 0.3)
    assert ("obstacle", "leader", "post") not in kinds
    assert any("collision" in s for s in check_expectations(rec, m, 1.0))


def test_surface_margin_bounds_the_followers_gaps_to_vehicles_and_boxes():
    import dataclasses

    from companion.ground.report import follower_surface_gap_m

    rec = _record()
    m = compute_metrics(rec)
    # the smallest follower gap is leader-f2 (sqrt(5) - 0.6 = 1.64 m); f2 keeps 0.7 m from the post
    assert follower_surface_gap_m(rec.scenario, m) == pytest.approx(0.7)
    r_a = rec.scenario.follower_settings().r_a_m
    e = rec.scenario.expect
    assert check_expectations(rec, m, 1.0, expect=dataclasses.replace(e, surface_margin_m=0.0)) == []
    near = _record(ylo=-3.0, yhi=-1.2)     # f2 at y = -1 passes 0.2 m from the post: a surface gap of -0.1 m
    mn = compute_metrics(near)
    gap = follower_surface_gap_m(near.scenario, mn)
    assert gap == pytest.approx(-0.1)
    msgs = check_expectations(near, mn, 1.0, expect=dataclasses.replace(e, surface_margin_m=0.1))
    assert any("surface gap was -0.10 m < r_a" in s for s in msgs), msgs
    # no margin given (the default): not checked
    assert not any("surface gap" in s for s in check_expectations(near, mn, 1.0))
    ok = dataclasses.replace(e, surface_margin_m=r_a + 0.2, no_collision=False)
    assert check_expectations(near, mn, 1.0, expect=ok) == []

def test_stopped_follower_excluded_from_goal_and_formation():
    rec = _record(stop_f2_at=3.0)
    m = compute_metrics(rec)
    assert m["stopped"] == {"f2": 3.0}
    assert "f2" not in m["reached_goal"] and m["all_reached_goal"] is True
    # f2's errors only count before its stop (0 there), f1 contributes 0.3 for the whole cruise
    e = m["formation_error_rms_by_follower_m"]
    assert e["f2"] == pytest.approx(0.0, abs=1e-9) and e["f1"] == pytest.approx(0.3)
    # the stopped f2 only falls behind: the closest approach is still before its stop
    assert m["min_separation_m"] == pytest.approx(math.sqrt(5.0) - 0.6)


def test_replan_percentiles_leave_out_the_initial_plan_and_non_solves():
    import dataclasses

    rec = _record()
    extra = (SolveRecord("leader", 0.0, SolveStatus.OK, 5.0, 40, 1.0, "", "initial"),
             SolveRecord("leader", 9.0, SolveStatus.OK, 0.0, 0, 1.0, "arriving", "non_solve"))
    m = compute_metrics(dataclasses.replace(rec, solves=extra + rec.solves))
    assert m["solve_ms_p50"] == pytest.approx(50.5) and m["n_solves"] == 100   # as without them
    assert m["initial_plan_ms"] == pytest.approx(5000.0) and m["n_non_solves"] == 1


# ---------------------------------------------------------------------------------------------------
# slot targets from the flown path: hover jitter and drift at the goal


def _sitl_like_yaw(vel, yaw0=0.0):
    """The heading the SITL record rebuilds from the velocity (flips when the leader drifts back)."""
    yaw, last = np.empty(len(vel)), yaw0
    for j, v in enumerate(vel):
        if math.hypot(v[0], v[1]) > 0.2:
            last = math.atan2(v[1], v[0])
        yaw[j] = last
    return yaw


def _hover_and_drift_record():
    # leader: 10 m north at 1 m/s, hovers 10 s with 3 cm jitter, then drifts 0.45 m back at 0.3 m/s and
    # hovers again; both followers sit exactly in their slots (2 m behind the arrival point, 1 m aside)
    sc = loads(SCENARIO.format(ylo=-3.0, yhi=-2.0), "synthetic.toml", check_settings=False)
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 26.0 + 1e-9, 0.05)
    x = np.minimum(t, 10.0)
    x = np.where(t > 20.0, 10.0 - 0.3 * np.minimum(t - 20.0, 1.5), x)
    lead = np.stack([x, np.zeros_like(t), np.full_like(t, -2.0)], 1)
    hover = t > 10.0
    lead[hover] += rng.normal(0.0, 0.03, (int(hover.sum()), 3))
    vel = np.gradient(lead, t, axis=0)
    f1 = np.stack([x.clip(max=10.0) * 0 + np.minimum(t, 10.0) - 2.0, np.full_like(t, 1.0), np.full_like(t, -2.0)], 1)
    f2 = f1 * np.array([1.0, -1.0, 1.0])
    tracks = (VehicleTrack("leader", t, lead, vel, _sitl_like_yaw(vel)),
              VehicleTrack("f1", t, f1, np.gradient(f1, t, axis=0), np.zeros_like(t)),
              VehicleTrack("f2", t, f2, np.gradient(f2, t, axis=0), np.zeros_like(t)))
    return FlightRecord(sc, "sitl", LoopOutcome.REACHED, tracks, (), (), None, None, {}, 26.0, 26.0,
                        FastLoopSettings())


def test_hover_and_drift_back_at_the_goal_do_not_fail_a_correct_flight():
    from companion.ground.report import leader_flown_path

    rec = _hover_and_drift_record()
    m = compute_metrics(rec)
    # the old velocity heading mirrored the side slots (error 2|q| = 2 m); the path keeps them put
    assert m["final_slot_error_m"]["f1"] < 0.1 and m["final_slot_error_m"]["f2"] < 0.1, m["final_slot_error_m"]
    assert m["all_reached_goal"] is True
    path = leader_flown_path(rec)
    # hover jitter adds no arc length: the targets do not creep towards the hovering leader
    at = path.slot_targets(Slot(2.0, 1.0, 0.0), [10.5, 19.9, 26.0])
    np.testing.assert_allclose(at, np.tile([8.0, 1.0, -2.0], (3, 1)), atol=0.1)
    assert np.ptp(at[:, 0]) < 0.06
    assert path.s_m[-1] < 10.0 + 0.15


def test_a_leader_drifting_back_while_it_descends_at_the_goal_does_not_mirror_the_side_slots():
    """A held-out forest in SITL: the leader descended to the goal and drifted 0.26 m back on the way down;
    the path's heading turned round there and the side slots were mirrored (final error exactly 2|q|)."""
    from companion.ground.report import flown_path

    t = np.arange(0.0, 20.0 + 1e-9, 0.05)
    north = np.minimum(t, 10.0) - 0.3 * np.clip((t - 10.0) / 3.0, 0.0, 1.0)   # at the goal it drifts back ...
    down = -7.5 + 4.5 * np.clip((t - 6.0) / 7.0, 0.0, 1.0)    # ... on the way down from 7.5 m to 3 m
    lead = np.stack([north, np.zeros_like(t), down], 1)
    path = flown_path(t, lead, 0.0)
    psi = path.heading_at(path.s_m)
    assert np.max(np.abs(psi)) < 0.3, psi                       # it flew north: never turned round
    for t_end in (13.0, 20.0):
        side = path.slot_targets(Slot(2.0, 2.0, 0.0), [t_end])[0]
        assert side[1] == pytest.approx(2.0, abs=0.3), side      # the right-hand slot stays on the right
    assert np.max(path.pos_ned_m[:, 0]) <= 10.0 + 1e-6 and np.all(np.diff(path.pos_ned_m[:, 0]) >= -1e-9)
    assert path.pos_ned_m[-1][2] > -5.0                         # it kept (most of) the descent


def test_flown_path_targets_agree_with_the_planned_slot_target():
    # the leader's finish check evaluates eq. 6.1 on its plan; the metric on the flown path: on a flight
    # that follows the plan (a right turn, a climb) they agree to a few centimetres (the path heading is
    # a 0.3 m chord of the path averaged over 0.4 s: exact on an arc, 5 cm at q = 2 m where a turn meets a
    # line; the tracking errors the metric measures are 0.1-1 m)
    from companion.core.follower import Slot as MpcSlot, slot_target
    from companion.ground.report import flown_path

    plan = Trajectory(0.0, (0.0, 0.0, -2.0), 0.0, (Element(1.0, 0.0, 0.0, 4.0), Element(1.0, 0.2, 0.4, 4.0),
                                                   Element(1.0, 0.0, 0.0, 4.0)), 1.0, 0.0)
    t = np.arange(0.0, 12.0 + 1e-9, 0.05)
    path = flown_path(t, plan.sample_many(t)[0], 0.0)
    for slot in (Slot(2.0, 1.5, 0.5), Slot(3.0, -2.0, 0.0)):
        ts = np.arange(1.0, 12.0, 0.5)
        ours = path.slot_targets(slot, ts)
        planned = np.array([slot_target(plan, MpcSlot(slot.p_m, slot.q_m, slot.r_m), tt).pos_ned_m for tt in ts])
        assert np.max(np.linalg.norm(ours - planned, axis=1)) < 0.06
