"""Landing as a formation manoeuvre: no vehicle lands onto another (companion.core.landing, fast loop)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from companion.core.landing import landing_offsets, landing_plan, landing_point, landing_trajectory
from companion.ground.fastloop import LoopOutcome
from companion.scenario import loads
from fastflight import fly_fast


def test_offsets_move_only_stacked_vehicles_and_separate_every_footprint():
    layout = {"leader": (0, 0, 0), "f1": (0.0, 0.0, 1.5), "f2": (2.0, 2.0, 0.0), "f3": (2.0, 2.0, 3.0),
              "f4": (2.0, -2.0, 0.0)}
    radii = dict.fromkeys(layout, 0.35)
    off = landing_offsets(layout, radii, 0.5)
    assert np.allclose(off["leader"], 0) and np.allclose(off["f2"], 0) and np.allclose(off["f4"], 0)
    assert np.linalg.norm(off["f1"]) > 0 and np.linalg.norm(off["f3"]) > 0
    spots = {n: np.array([-layout[n][0], layout[n][1]]) + off[n] for n in layout}
    for a, b in itertools.combinations(layout, 2):
        assert np.linalg.norm(spots[a] - spots[b]) >= 0.35 + 0.35 + 0.5 - 1e-9, (a, b)
    # deterministic: every companion computes the same offsets
    assert all(np.array_equal(off[n], landing_offsets(layout, radii, 0.5)[n]) for n in layout)
    with pytest.raises(ValueError):
        landing_offsets(layout, radii, 0.0)


def test_landing_plan_ends_at_the_landing_point_and_the_descent_at_the_ground():
    pos, yaw, off = np.array([3.0, 1.0, -4.0]), 0.7, np.array([0.4, 1.2])
    target = landing_point(pos, yaw, off)
    assert np.linalg.norm(target[:2] - pos[:2]) == pytest.approx(np.linalg.norm(off))
    p = landing_plan(10.0, pos, yaw, off)
    np.testing.assert_allclose(p.sample(p.element_start_times_s[-1] + 5.0).pos_ned_m, target, atol=0.01)
    full = landing_trajectory(10.0, pos, yaw, off, 0.0)
    end = full.sample(full.element_start_times_s[-1] + 5.0).pos_ned_m
    np.testing.assert_allclose(end, [target[0], target[1], 0.0], atol=0.01)
    ts = np.linspace(10.0, full.element_start_times_s[-1] + 5.0, 400)
    assert full.sample_many(ts)[0][:, 2].max() <= 0.0 + 0.01   # never below the ground


COLUMN = """
[scenario]
name = "column"
description = "vertical columns: f1 1.5 m straight above the leader, f3 1.5 m above f2"
[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.35
[[vehicle]]
name = "f1"
role = "follower"
start = [0.0, -1.5, 0.0]
radius_m = 0.35
slot = [0.0, 0.0, 1.5]
[[vehicle]]
name = "f2"
role = "follower"
start = [-2.5, 0.0, 0.0]
radius_m = 0.35
slot = [2.5, 0.0, 0.0]
[[vehicle]]
name = "f3"
role = "follower"
start = [-2.5, 1.5, 0.0]
radius_m = 0.35
slot = [2.5, 0.0, 1.5]
[formation]
start_alt_m = 2.5
downwash_depth_m = 0.0   # a stacked formation (refused with the default downwash column)
start_yaw_deg = 0.0
[goal]
position = [8.0, 0.0, 2.5]
radius_m = 0.5
time_limit_s = 40.0
settle_s = 1.0
[planner.follower]
n_elements = 5
radius_m = 0.35
r_a_m = 0.25
r_s_m = 0.9
v_tau_max_mps = 2.0
"""


def test_a_vertical_column_lands_without_stacking():
    f = fly_fast(loads(COLUMN, "column.toml"), record_dt_s=0.1, land=True)
    sc, rec, m = f.scenario, f.record, f.metrics
    assert rec.outcome is LoopOutcome.REACHED and rec.landing_t_s is not None
    assert m["collisions"] == [], m["collisions"]   # no contact while landing, no ground contact before
    # the landing starts where the loop judged the formation arrived (the metric's sample is up to one
    # step later than the loop's check)
    assert m["reached_goal"]["leader"] and max(m["final_slot_error_m"].values()) <= 1.0 + 0.1, m
    assert m["min_separation_m"] >= 0.0
    ends = {v.name: rec.track(v.name).pos_ned_m[-1] for v in sc.vehicles}
    for n, p in ends.items():   # everybody rests on the ground
        assert abs(p[2] - sc.ground_z_ned_m) < 0.02, (n, p)
    for a, b in itertools.combinations(ends, 2):   # clear of each other by the landing clearance
        d = float(np.hypot(*(ends[a][:2] - ends[b][:2])))
        assert d >= 0.7 + sc.landing_clearance_m - 0.3, (a, b, d)


def test_landing_points_separate_where_the_formation_really_hovers_not_the_nominal_slots():
    """A leader that descended to the goal: the follower 4 m behind it (along the path) hovers straight above
    it, not 4 m behind. The nominal slots let it descend onto the leader; the landing points move it aside."""
    from companion.core.elements import Element, Trajectory
    from companion.core.follower import Slot, slot_target
    from companion.core.landing import landing_offsets, landing_points, offset_to

    plan = Trajectory(0.0, np.array([0.0, 0.0, -7.0]), 0.0,
                      [Element(1.0, 0.0, 0.0, 12.0), Element(0.0, -1.0, 0.0, 4.0), Element(0.0, 0.0, 0.0, 1e4)])
    t = 30.0
    layout = {"leader": (0.0, 0.0, 0.0), "f1": (2.0, -2.0, 0.0), "f3": (4.0, 0.0, 1.2)}
    radii = {n: 0.35 for n in layout}
    lead = plan.sample(t).pos_ned_m
    f3 = slot_target(plan, Slot(4.0, 0.0, 1.2), t).pos_ned_m
    assert np.hypot(*(f3 - lead)[:2]) < 0.6          # above the leader, not 4 m behind
    assert np.allclose(landing_offsets(layout, radii)["f3"], 0.0)   # the nominal rule: straight down
    pts = landing_points(plan, t, layout, radii, clearance_m=0.5)
    for a in layout:
        for b in layout:
            if a < b:
                assert np.linalg.norm(pts[a] - pts[b]) >= 0.35 + 0.35 + 0.5 - 1e-6, (a, b, pts)
    assert np.allclose(pts["leader"], lead[:2])      # the lowest keeps its footprint
    # the offset a vehicle flies from where it really is (tracking error included) ends at its point
    here, yaw = f3 + np.array([0.3, -0.2, 0.0]), 0.7
    assert np.allclose(landing_point(here, yaw, offset_to(here, yaw, pts["f3"]))[:2], pts["f3"])


def test_a_landing_point_inside_a_lost_peers_footprint_moves_just_clear_of_it():
    """A dead leader that landed by its failsafe somewhere in its region (footprint 4 x 2 m round the
    goal): the vehicle landing at the goal moves to the nearest ring point that keeps its radius plus the
    clearance from the footprint, away from its centre; a clear point stays where it is."""
    from companion.core.landing import clear_of_footprints

    fp = [((8.0, 1.0), (12.0, 3.0))]
    goal = np.array([9.0, 2.0])
    got = clear_of_footprints(goal, 0.25, fp, 0.5)
    gap = np.linalg.norm(np.maximum(np.maximum(np.array(fp[0][0]) - got, got - np.array(fp[0][1])), 0.0))
    assert gap >= 0.75 - 1e-9
    assert np.linalg.norm(got - goal) <= 2.0 + 1e-9             # the nearest ring that is clear (4 x 0.5 m)
    assert np.array_equal(clear_of_footprints([20.0, 2.0], 0.25, fp, 0.5), [20.0, 2.0])
    assert np.array_equal(clear_of_footprints(goal, 0.25, [], 0.5), goal)
    with pytest.raises(ValueError, match="no landing place"):
        clear_of_footprints(goal, 0.25, [((-100.0, -100.0), (100.0, 100.0))], 0.5)
