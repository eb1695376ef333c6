"""Two of the shipped scenarios flown in SITL, held to their ``[expect.sitl]`` bounds.

``leader_avoidance`` (the leader plans round a column it knows) and ``unseen_obstacles`` (the leader flies
straight past boxes only the followers see) are flown by ``companion.ground.sitl.run``: the simulator
and one ``python -m companion`` process per vehicle over real UDP MAVLink and real Zenoh on loopback.
Each flight must land every vehicle with exit code 0, reach the goal in formation, touch nothing
(the simulator's ground truth over the whole run, take-off to landing) and meet the scenario's
``Scenario.expect_for("sitl")``: the formation error bounds derived from repeated SITL runs and the
clearance bound: every surface gap a follower keeps, to every vehicle and every box, at least the
follower ``r_a`` minus the scenario's ``surface_margin_m`` (the tracking margin measured in SITL; README,
"Scenarios"). Each flight takes under a minute of wall time at 1x real time (take-off, about 20 s of
formation flight, landing); both together took 1.5 and 1.8 min at load 8-15.
"""
from __future__ import annotations

import pytest

from companion import scenario
from companion.ground import report, sitl
from companion.ground.fastloop import LoopOutcome


@pytest.mark.fleet
@pytest.mark.network
@pytest.mark.slow
@pytest.mark.parametrize("name", ["leader_avoidance", "unseen_obstacles"])
def test_scenario_flown_in_sitl_meets_its_sitl_bounds(name, tmp_path):
    sc = scenario.load(name)
    expect = sc.expect_for("sitl")
    assert expect.surface_margin_m < sc.follower_settings().r_a_m   # a clearance is really asserted
    run = sitl.run(sc, tmp_path, sitl.SitlSettings())
    m = sitl.sitl_metrics(run, report.compute_metrics(run.record))
    report.write_metrics(m, tmp_path / "metrics.json")
    gap = report.follower_surface_gap_m(sc, m)
    print(name, {k: m[k] for k in ("formation_error_rms_m", "formation_error_max_m", "min_separation_m",
                                   "min_obstacle_clearance_m", "setpoint_rate_min_hz")}, "follower gap", gap)
    assert run.exit_codes == {v.name: 0 for v in sc.vehicles}, run.exit_codes
    assert run.record.outcome is LoopOutcome.REACHED
    assert run.truth["collisions"] == 0 and m["collisions"] == [], m["collisions"]
    assert m["all_reached_goal"], m["reached_goal"]
    assert gap is not None and gap >= sc.follower_settings().r_a_m - expect.surface_margin_m, gap
    assert report.check_expectations(run.record, m, sc.formation_radius_m, expect=expect) == []
