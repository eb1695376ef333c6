"""The issue-14 bench rows: every percentile has its max and count, the 7-vehicle fleet is a valid scenario,
the hard follower instances contain what they claim (no timing is asserted here)."""
from __future__ import annotations

import numpy as np

from companion import scenario as scenario_mod
from companion.core.follower import FollowerSettings, _objects_at
from companion.ground import bench


def test_stats_have_max_and_n_beside_every_percentile():
    out = bench._stats("follower_n10", [1.0, 2.0, float("nan"), 3.0])
    assert out == {"follower_n10_p50_ms": 2.0, "follower_n10_p99_ms": np.percentile([1.0, 2.0, 3.0], 99),
                   "follower_n10_max_ms": 3.0, "follower_n10_n": 3}


def test_seven_vehicle_fleet_is_a_valid_scenario(tmp_path):
    p = tmp_path / "fk7.toml"
    bench._seven_vehicle_scenario(p)
    sc = scenario_mod.load(p)
    assert len(sc.vehicles) == 7 and len(sc.followers) == 6
    base = scenario_mod.load("formation_keeping")
    assert sc.follower_settings() == base.follower_settings()   # the same (cached, compiled) follower NLP


def test_hard_instances_block_the_slot_path():
    s = FollowerSettings(n_elements=3, compiled="off")
    recs = bench.closed_loop(s, 2, 0, 0, seed=1, blocking_box=True, stopped_ahead=True)
    assert len(recs) == 2 and all(r["status"].usable for r in recs)
    # the box across the path and the stopped vehicle are on the slot's way (what the detour must handle)
    leader = bench.leader_with_turn()
    slot = bench.Slot(1.5, 1.0, 0.0)
    box_t, stop_t = 4.5, 8.0
    path = np.array([bench.slot_target(leader, slot, t).pos_ned_m for t in (box_t, stop_t)])
    c = bench.slot_target(leader, slot, box_t).pos_ned_m
    box = bench.Box(tuple(c - [0.3, 0.8, 0.6]), tuple(c + [0.3, 0.8, 0.6]), "across")
    objs = _objects_at(np.array([0.0]), [box], (), (path[1],), s)
    assert np.all(objs.clearance(path[:1])[0] < 0) and objs.clearance(path[1:])[1, 0] < 0
