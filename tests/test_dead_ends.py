"""No dead ends: a follower past its slot, or trapped in a pocket of boxes, gets back to its slot.

Both flights are fast-loop reproductions of issue reports: without the recovery of
``companion.core.formation`` (``StepConfig.stuck_s``) the follower hovers until the time limit (measured
before the recovery existed: 2.0 m past its slot for the whole 40 s; 9.8 m from its slot in the pocket
for 50 s); with it the formation arrives.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from companion.core import formation
from companion.core.elements import Trajectory
from companion.core.follower import Slot
from companion.core.obstacles import Box
from companion.core.recovery import recovery_reference
from companion.ground.fastloop import LoopOutcome
from companion.scenario import loads
from fastflight import fly_fast

OVERSHOOT = """
[scenario]
name = "overshoot"
description = "f1 starts 2.5 m ahead of its slot and the leader is already at its goal"
[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.35
[[vehicle]]
name = "f1"
role = "follower"
start = [0.5, 2.0, 0.0]
radius_m = 0.35
slot = [2.0, 2.0, 0.0]
[formation]
start_alt_m = 3.0
start_yaw_deg = 0.0
[goal]
position = [0.3, 0.0, 3.0]
radius_m = 0.5
time_limit_s = 40.0
settle_s = 1.0
"""

POCKET = """
[scenario]
name = "pocket"
description = "f1's slot path runs into a tall U-shaped pocket of boxes the leader does not know, open towards it"
[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.35
[[vehicle]]
name = "f1"
role = "follower"
start = [-2.0, 3.0, 0.0]
radius_m = 0.35
slot = [2.0, 3.0, 0.0]
[[obstacle]]
name = "west"
min = [7.0, 1.0, 0.0]
max = [11.0, 1.5, 20.0]
known_to_leader = false
[[obstacle]]
name = "east"
min = [7.0, 4.5, 0.0]
max = [11.0, 5.0, 20.0]
known_to_leader = false
[[obstacle]]
name = "north"
min = [11.0, 1.0, 0.0]
max = [11.5, 5.0, 20.0]
known_to_leader = false
[formation]
start_alt_m = 3.0
start_yaw_deg = 0.0
[goal]
position = [22.0, 0.0, 3.0]
radius_m = 0.5
time_limit_s = 70.0
settle_s = 1.0
"""


def _flies_home(text: str, name: str):
    f = fly_fast(loads(text, f"{name}.toml"), record_dt_s=0.1)
    sc, rec, m = f.scenario, f.record, f.metrics
    assert rec.outcome is LoopOutcome.REACHED, (rec.outcome, m["final_slot_error_m"])
    assert m["all_reached_goal"] and m["collisions"] == [], m
    if sc.obstacles:
        assert m["min_obstacle_clearance_m"] >= sc.follower_settings().r_a_m - 0.05
    return rec, m


def test_a_follower_past_its_slot_turns_round_and_flies_back():
    rec, m = _flies_home(OVERSHOOT, "overshoot")
    assert rec.duration_s < 25.0   # stuck for stuck_s, a half turn, 2.5 m back, settle


def test_a_follower_trapped_in_a_pocket_flies_out_round_it():
    rec, m = _flies_home(POCKET, "pocket")
    f1 = rec.track("f1").pos_ned_m
    # it left the pocket and went round it (either side: west of it the leader's path and its downwash
    # columns, east of it open air)
    assert f1[:, 0].max() > 12.0 and ((f1[:, 1] < 1.0).any() or (f1[:, 1] > 5.0).any())


def test_recovery_reference_goes_round_boxes_and_never_below_them():
    box = Box((2.0, -1.0, -20.0), (2.5, 1.0, 0.0), "wall")
    ref = recovery_reference(0.0, np.array([0.0, 0.0, -3.0]), 0.0, np.array([5.0, 0.0, -3.0]), [box], 0.9,
                             alt_min_m=0.9)
    ts = np.linspace(0.0, ref.element_start_times_s[-1] + 2.0, 600)
    p = ref.sample_many(ts)[0]
    assert float(np.min(box.distance(p))) > 0.5
    assert p[:, 2].max() <= -0.9 + 1e-6
    np.testing.assert_allclose(p[-1], [5.0, 0.0, -3.0], atol=0.3)


def test_the_step_starts_a_recovery_only_without_progress():
    cfg = formation.StepConfig((0.0, 0.0, -3.0), 0.5, stuck_s=4.0)
    leader = Trajectory.hover(0.0, (0.0, 0.0, -3.0), 0.0, 1e4)
    slot = Slot(2.0, 0.0, 0.0)
    here = Trajectory.hover(0.0, (1.0, 0.0, -3.0), 0.0, 1e4)   # 3 m past its slot target at x = -2
    mem = formation.Memory(last_good_t_s=0.0)
    for t in (0.0, 2.0, 3.9):
        mem = formation._watch_dead_end(t, here.sample(t), mem, cfg, leader, slot, ())
        assert mem.recovery is None
    mem = formation._watch_dead_end(4.0, here.sample(4.0), mem, cfg, leader, slot, ())
    assert mem.recovery is not None
    # flying back ends it once near the slot
    near = Trajectory.hover(0.0, (-1.8, 0.0, -3.0), 0.0, 1e4)
    mem = formation._watch_dead_end(9.0, near.sample(9.0), mem, cfg, leader, slot, ())
    assert mem.recovery is None
    # a follower lagging at speed (a wide turn) is not stuck
    mem = formation.Memory()
    for t in (0.0, 2.0, 4.0, 6.0):
        st = dataclasses.replace(here.sample(t), vel_ned_mps=np.array([1.2, 0.0, 0.0]))
        mem = formation._watch_dead_end(t, st, mem, cfg, leader, slot, ())
        assert mem.recovery is None
    # progress (closer by more than stuck_progress_m) resets the clock
    mem = formation.Memory()
    for t, x in ((0.0, 1.0), (3.0, 0.7), (6.0, 0.4)):
        st = dataclasses.replace(here.sample(t), pos_ned_m=np.array([x, 0.0, -3.0]))
        mem = formation._watch_dead_end(t, st, mem, cfg, leader, slot, ())
        assert mem.recovery is None
