"""Held-out scenarios (``companion/ground/scenario_gen.py``) flown in SITL, judged by ``heldout_sitl.judge``.

The quick tests check the judging on synthetic rows and the generator's command line (``./scripts/gen-scenario``
writes a file ``./scripts/fly`` loads). The flights are opt-in (``HELD_OUT_SITL_SEEDS=K``: seeds 0..K-1, or a
list like ``HELD_OUT_SITL_SEEDS=0,1,2,3,7``): each is the simulator and one ``python -m companion`` per vehicle
over real UDP MAVLink and real Zenoh at 1x real time (45-90 s of wall time each, 3-7 vehicles), so they stay
out of the default suite. Every flight must touch nothing (ground truth over the whole run, take-off and
landing included), bring every vehicle to the goal, land every vehicle with every companion exiting 0, keep
the vehicles' surface gap at least ``r_a`` less ``Criteria.separation_margin_m`` and the formation error
within the fast-loop held-out bounds. A failed flight is flown once more (a starved shared machine);
``HELD_OUT_SITL_SPEEDUP=0.5`` runs the simulator at half real time on a loaded machine.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from companion.ground import heldout_sitl
from companion.ground.heldout_sitl import Criteria, judge, split_contacts
from companion.ground.scenario_gen import generate
from companion.scenario import load


def _row(**over):
    row = {"collisions": 0, "contacts": [], "takeoff_landing_contacts": 0, "all_reached_goal": True,
           "outcome": "reached", "reached_goal": {"leader": True, "f1": True},
           "final_alt_m": {"leader": 0.02, "f1": 0.03}, "companion_exit_codes": {"leader": 0, "f1": 0},
           "min_separation_m": 1.2, "r_a_m": 0.2, "formation_error_rms_m": 0.4, "formation_error_max_m": 1.5}
    row.update(over)
    return row


def test_judge_passes_a_clean_flight_and_names_every_failure():
    crit = Criteria()
    assert judge(_row(), crit) == []
    c = {"kind": "vehicle", "a": "f1", "b": "f2", "t_s": 31.0, "duration_s": 0.2}
    cases = {
        "contacts": _row(collisions=1, contacts=[c]),
        "take-off or landing": _row(collisions=1, contacts=[c], takeoff_landing_contacts=1),
        "at the goal": _row(all_reached_goal=False, outcome="time_limit"),
        "landed": _row(final_alt_m={"leader": 0.02, "f1": 2.9}),
        "exit codes": _row(companion_exit_codes={"leader": 0, "f1": 1}),
        "separation": _row(min_separation_m=0.1),
        "formation error": _row(formation_error_max_m=4.2),
    }
    for what, row in cases.items():
        bad = judge(row, crit)
        assert bad and any(what in b for b in bad), (what, bad)
    assert judge(_row(min_separation_m=0.2 - crit.separation_margin_m), crit) == []


def test_contacts_split_into_formation_flight_and_take_off_or_landing():
    cs = [{"t_s": -3.0}, {"t_s": 5.0}, {"t_s": 40.5}]
    flight, edges = split_contacts(cs, duration_s=40.0)
    assert flight == [{"t_s": 5.0}] and edges == [{"t_s": -3.0}, {"t_s": 40.5}]


def test_gen_scenario_writes_a_file_fly_loads(tmp_path):
    out = tmp_path / "gen7.toml"
    r = subprocess.run([sys.executable, "-m", "companion.ground.scenario_gen", "--seed", "7", "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert out.read_text() == generate(7)
    sc = load(str(out))
    assert sc.name == "gen7" and 3 <= len(sc.vehicles) <= 7
    bad = subprocess.run([sys.executable, "-m", "companion.ground.scenario_gen", "--seed", "1", "--out",
                          str(tmp_path / "no" / "such" / "x.toml")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "does not exist" in bad.stderr


def _seeds() -> tuple[int, ...]:
    v = os.environ.get("HELD_OUT_SITL_SEEDS", "")
    return heldout_sitl._seeds(v if "," in v or "-" in v else f"0-{int(v) - 1}")


@pytest.mark.network
@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("HELD_OUT_SITL_SEEDS"),
                    reason="opt-in: HELD_OUT_SITL_SEEDS=K flies seeds 0..K-1 in SITL (or a list: 0,1,2,3,7; "
                           "45-90 s of wall time per seed)")
def test_generated_scenarios_fly_in_sitl(tmp_path):
    crit = Criteria()
    speedup = float(os.environ.get("HELD_OUT_SITL_SPEEDUP", "1"))
    rows = []
    for seed in _seeds():
        row = heldout_sitl.fly_seed_with_rerun(seed, tmp_path, crit, speedup)
        rows.append(row)
        heldout_sitl.print_table([row])
    failed = {r["seed"]: r["problems"] for r in rows if not r["passed"]}
    assert not failed, failed


def test_a_flight_is_starved_when_its_simulator_ran_slower_than_asked():
    from companion.ground.heldout_sitl import starved

    crit = Criteria()
    assert not starved({"sim_real_time_factor": 0.99}, crit)
    assert starved({"sim_real_time_factor": 0.6}, crit)
    assert not starved({"sim_real_time_factor": 0.49, "speedup": 0.5}, crit)     # half real time, as asked
    assert starved({"sim_real_time_factor": 0.36, "speedup": 0.5}, crit)
    assert not starved({"sim_real_time_factor": None}, crit)


def test_sessions_merge_with_the_last_row_of_each_seed():
    from companion.ground.heldout_sitl import merge

    a = {"commit": "abc", "measured_utc": "1", "runs": [dict(_row(), seed=1, kind="gap", passed=False),
                                                       dict(_row(), seed=2, kind="wall", passed=True)]}
    b = {"commit": "abc", "measured_utc": "2", "runs": [dict(_row(), seed=1, kind="gap", passed=True)]}
    d = merge([a, b])
    assert d["commit"] == "abc" and [r["seed"] for r in d["runs"]] == [1, 2]
    assert d["summary"]["passed"] == 2 and d["runs"][0]["measured_utc"] == "2"
    c = {"commit": "def", "measured_utc": "3", "runs": [dict(_row(), seed=3, kind="turn", passed=True)]}
    e = merge([merge([a, {**b, "commit": "xyz"}]), c])     # a merged document merges again
    assert e["commit"] == ["abc", "def", "xyz"] and e["measured_utc"] == ["1", "2", "3"]
    assert {r["seed"]: r["commit"] for r in e["runs"]} == {1: "xyz", 2: "abc", 3: "def"}
    assert e["summary"]["passed"] == 3
