"""Held-out scenarios (``companion/ground/scenario_gen.py``) flown in the fast loop with the planners' defaults.

Every flight (landing included: the fast loop flies the landing the companions fly) must end with 0
collisions (vehicles, boxes, the ground), every vehicle at the goal, the smallest surface separation
between vehicles at least the followers' ``r_a`` (less 5 cm for the
sampling of the record) and the formation error within ``RMS_BOUND_M`` / ``MAX_BOUND_M`` (README,
"Held-out scenarios"). The quick test flies two seeds; the 20-seed run (``HELD_OUT_SEEDS=20``, slow:
~15-25 min on 2 shared cores, so it is opt-in to keep the suite under 15 minutes) prints every seed's
result and the success rate.
"""
from __future__ import annotations

import os

import pytest

from companion.scenario import loads
from fastflight import fly_fast
from companion.ground.scenario_gen import SLOTS, formation_clearance_m, generate, kind_of

RMS_BOUND_M = 1.5    # pooled formation error, cruise phase
MAX_BOUND_M = 4.0
SEP_SLACK_M = 0.05


def fly(seed: int) -> tuple[list[str], dict]:
    """Problems (empty: success) and the metrics of the generated scenario ``seed``."""
    f = fly_fast(loads(generate(seed), f"gen{seed}.toml"), record_dt_s=0.1, land=True)
    sc, rec, m = f.scenario, f.record, f.metrics
    r_a = sc.follower_settings().r_a_m
    bad = []
    if m["collisions"]:
        bad.append(f"collisions {m['collisions']}")
    if not m["all_reached_goal"]:
        bad.append(f"not all at the goal ({rec.outcome.value}): {m['reached_goal']} {m['final_slot_error_m']}")
    if m["min_separation_m"] is not None and m["min_separation_m"] < r_a - SEP_SLACK_M:
        bad.append(f"separation {m['min_separation_m']:.2f} m < r_a {r_a}")
    if m["formation_error_rms_m"] > RMS_BOUND_M or m["formation_error_max_m"] > MAX_BOUND_M:
        bad.append(f"formation error {m['formation_error_rms_m']:.2f} RMS / {m['formation_error_max_m']:.2f} max")
    return bad, m


def test_generated_files_are_deterministic_and_load():
    for seed in range(24):
        assert generate(seed) == generate(seed)
        sc = loads(generate(seed), f"gen{seed}.toml")
        assert 3 <= len(sc.vehicles) <= 7
    assert {kind_of(s) for s in range(4)} == {"forest", "gap", "wall", "turn"}


def test_generated_boxes_leave_the_formation_room_at_its_start_and_goal():
    """No box inside the leader's formation clearance (as its graph grows boxes: square corners) round the
    leader's start or the goal: else the formation has no room there and the leader finds no path."""
    import numpy as np

    for seed in range(24):
        sc = loads(generate(seed), f"gen{seed}.toml")
        slots = [(v.slot.p_m, v.slot.q_m, v.slot.r_m) for v in sc.followers]
        room = formation_clearance_m(slots)
        assert room <= sc.leader_settings().r_f_m + sc.leader_settings().graph_margin_m + 0.1 + 1e-9
        for p in (np.asarray(sc.leader.start_ned_m), np.asarray(sc.goal.pos_ned_m)):
            for b in sc.obstacles:
                gap = np.max(np.maximum(np.asarray(b.lo_ned_m)[:2] - p[:2], p[:2] - np.asarray(b.hi_ned_m)[:2]))
                assert gap >= room - 0.01, (seed, b.name, gap, room)
    assert formation_clearance_m(SLOTS) > 5.0


@pytest.mark.parametrize("seed", [1, 2])
def test_generated_scenario_quick(seed):
    bad, m = fly(seed)
    assert not bad, (kind_of(seed), bad)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("HELD_OUT_SEEDS"), reason="opt-in: HELD_OUT_SEEDS=20 (about 20 min)")
def test_generated_scenarios_success_rate():
    results = {}
    for seed in range(int(os.environ.get("HELD_OUT_SEEDS", "20"))):
        bad, m = fly(seed)
        results[seed] = bad
        print(f"seed {seed:2d} {kind_of(seed):6s} {'ok' if not bad else 'FAIL ' + '; '.join(bad)} "
              f"rms {m['formation_error_rms_m']:.2f} max {m['formation_error_max_m']:.2f} "
              f"sep {m['min_separation_m']} t {m['duration_s']:.1f} s")
    ok = sum(not b for b in results.values())
    print(f"success {ok}/{len(results)}")
    assert ok == len(results), {s: b for s, b in results.items() if b}
