"""Scenario files: the loader's validation, and the six shipped scenarios flown in the fast loop.

The flights are slow (seconds to a minute each); they assert the outcomes each scenario promises in its
``[expect]`` table plus the behaviour the thesis figure shows (fig. 7.10: clearance from the stopped
vehicle; figs. 7.7-7.9: the followers, not the leader, avoid the unseen obstacles).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion import scenario as sm
from companion.core.frames import cfg_to_ned
from companion.scenario import FaultKind, Role, ScenarioError, load, loads
from fastflight import assert_followers_keep_clearance, fly_fast

GOOD = """
[scenario]
name = "tiny"
description = "two vehicles"
scale = "1:1"

[[vehicle]]
name = "lead"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.3

[[vehicle]]
name = "f1"
role = "follower"
start = [-2.0, 1.0, 0.0]
radius_m = 0.3
slot = [2.0, 1.0, 0.5]

[[obstacle]]
name = "box"
min = [4.0, -1.0, 0.0]
max = [5.0, 1.0, 3.0]
known_to_leader = false

[formation]
start_alt_m = 2.0

[goal]
position = [10.0, 0.0, 2.0]
radius_m = 0.5

[planner]
leader_period_s = 1.0
[planner.follower]
n_elements = 3

[[fault]]
vehicle = "f1"
kind = "stop"
at_s = 3.0
"""


def _bad(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


def test_good_file_is_converted_to_ned_and_frozen():
    sc = loads(GOOD, "tiny.toml", check_settings=False)
    assert sc.name == "tiny" and sc.leader.name == "lead" and [f.name for f in sc.followers] == ["f1"]
    f1 = sc.vehicle("f1")
    assert f1.role is Role.FOLLOWER and f1.sysid == 2
    assert (f1.slot.p_m, f1.slot.q_m, f1.slot.r_m) == (2.0, 1.0, 0.5)
    np.testing.assert_allclose(f1.start_ned_m, [-2.0, 1.0, 0.0])
    box = sc.obstacles[0]
    # altitude 0..3 m up is NED z -3..0
    np.testing.assert_allclose(box.lo_ned_m, [4.0, -1.0, -3.0])
    np.testing.assert_allclose(box.hi_ned_m, [5.0, 1.0, 0.0])
    assert box.known_to_leader is False
    np.testing.assert_allclose(sc.goal.pos_ned_m, cfg_to_ned([10.0, 0.0, 2.0]))
    # defaults
    assert sc.goal.follower_tolerance_m == 1.0 and sc.follower_period_s == 0.5 and sc.leader_period_s == 1.0
    # no start_yaw_deg: heading from the leader's start to the goal (north)
    assert sc.start_yaw_rad == pytest.approx(0.0)
    # followers hover r above the formation altitude, so they start in their slot
    np.testing.assert_allclose(sc.hover_start_ned_m("f1"), [-2.0, 1.0, -2.5])
    np.testing.assert_allclose(sc.hover_start_ned_m("lead"), [0.0, 0.0, -2.0])
    assert sc.faults[0].kind is FaultKind.STOP and sc.faults[0].at_s == 3.0
    assert dict(sc.follower_overrides) == {"n_elements": 3}
    assert sc.formation_radius_m == pytest.approx(math.hypot(1.0, 0.5) + 0.3)
    with pytest.raises(AttributeError):
        sc.name = "x"  # frozen


@pytest.mark.parametrize("old,new,expect", [
    ("slot = [2.0, 1.0, 0.5]", "slot = [2.0, 1.0]", "vehicle[1].slot: expected 3 numbers [p, q, r], got 2"),
    ("radius_m = 0.3\n\n[[vehicle]]", "radius_m = -0.3\n\n[[vehicle]]", "vehicle[0].radius_m: must be > 0"),
    ('role = "leader"', 'role = "boss"', "vehicle[0].role: unknown role 'boss'"),
    ('role = "leader"', 'role = "follower"\nslot = [1.0, 0.0, 0.0]', "expected exactly one leader, got 0"),
    ("start_alt_m = 2.0", "start_altitude_m = 2.0", "formation.start_altitude_m: unknown key"),
    ("known_to_leader = false", "known_to_leadr = false", "obstacle[0].known_to_leadr: unknown key"),
    ("known_to_leader = false", 'known_to_leader = "no"', "obstacle[0].known_to_leader: expected true/false"),
    ("max = [5.0, 1.0, 3.0]", "max = [3.0, 1.0, 3.0]", "obstacle[0].max: max [3.0, 1.0, 3.0] must exceed min"),
    ('vehicle = "f1"', 'vehicle = "f9"', "fault[0].vehicle: no vehicle named 'f9'"),
    ('kind = "stop"', 'kind = "explode"', "fault[0].kind: unknown fault kind 'explode'; fix: use one of: stop"),
    ("at_s = 3.0", "at_s = -1.0", "fault[0].at_s: must be >= 0"),
    ("start = [-2.0, 1.0, 0.0]", "start = [-2.0, 1.0, 1.0]", "vehicle[1].start: vehicles start on the ground"),
    ("start = [-2.0, 1.0, 0.0]", "start = [0.2, 0.0, 0.0]", "vehicle[1].start: 'f1' overlaps 'lead'"),
    ("radius_m = 0.5\n", "", "goal.radius_m: missing"),
    ("[formation]\nstart_alt_m = 2.0\n", "", "formation: missing table"),
    ("[planner]", "[plannr]", "plannr: unknown table"),
    ('name = "lead"', 'name = "f1"', "vehicle[1].name: duplicate name 'f1'"),
    ("position = [10.0, 0.0, 2.0]", "position = [4.5, 0.0, 2.0]", "goal.position: inside obstacle 'box'"),
    ("leader_period_s = 1.0", "leader_period_s = 0", "planner.leader_period_s: must be > 0"),
    ("[planner.follower]", "[planner.follower.x]", "planner.follower.x: nested tables are not settings"),
], ids=lambda v: v if len(v) < 30 else None)
def test_bad_files_name_file_key_and_fix(old, new, expect):
    with pytest.raises(ScenarioError) as ei:
        loads(_bad(old, new), "config/scenarios/x.toml", check_settings=False)
    msg = str(ei.value)
    assert msg.startswith("config/scenarios/x.toml: ")
    assert expect in msg
    assert "fix:" in msg



EXPECT = """
[expect]
formation_error_rms_max_m = 0.4
formation_error_max_max_m = 1.2
[expect.sitl]
formation_error_max_max_m = 1.5
surface_margin_m = 0.1
"""


def test_expect_sitl_overrides_only_the_keys_it_names():
    sc = loads(GOOD + EXPECT, "tiny.toml", check_settings=False)
    fast, sitl = sc.expect_for("fast"), sc.expect_for("sitl")
    assert fast == sc.expect
    assert (fast.formation_error_rms_max_m, fast.formation_error_max_max_m) == (0.4, 1.2)
    assert math.isinf(fast.surface_margin_m)                       # not checked in the fast loop
    assert (sitl.formation_error_rms_max_m, sitl.formation_error_max_max_m) == (0.4, 1.5)
    assert sitl.surface_margin_m == 0.1 and sitl.all_reach_goal and sitl.no_collision
    plain = loads(GOOD + "[expect]\nformation_error_rms_max_m = 0.4\n", "tiny.toml", check_settings=False)
    assert plain.expect_for("sitl") == plain.expect_for("fast") == plain.expect
    with pytest.raises(ValueError):
        sc.expect_for("hitl")


@pytest.mark.parametrize("old,new,expect", [
    ("[expect.sitl]", "[expect.hitl]", "expect.hitl: unknown key"),
    ("surface_margin_m = 0.1", "surface_margin_m = -0.1", "expect.sitl.surface_margin_m: must be >= 0"),
    ("surface_margin_m = 0.1", "surface_margn_m = 0.1", "expect.sitl.surface_margn_m: unknown key"),
    ("surface_margin_m = 0.1", "surface_margin_m = true", "expect.sitl.surface_margin_m: expected a finite"),
    ("formation_error_max_max_m = 1.5", "formation_error_max_max_m = 0", "expect.sitl.formation_error_max_max_m: "
     "must be > 0"),
    ("[expect.sitl]\nformation_error_max_max_m = 1.5\nsurface_margin_m = 0.1\n", "sitl = 1\n",
     "expect.sitl: expected a table"),
])
def test_bad_expect_tables_name_file_key_and_fix(old, new, expect):
    text = GOOD + EXPECT
    assert old in text, old
    with pytest.raises(ScenarioError) as ei:
        loads(text.replace(old, new, 1), "config/scenarios/x.toml", check_settings=False)
    msg = str(ei.value)
    assert msg.startswith("config/scenarios/x.toml: ") and expect in msg and "fix:" in msg, msg

@pytest.mark.parametrize("slot, expect", [
    ("[0.0, 0.0, 0.0]", "follower 'f1': slot [0.0, 0.0, 0.0] is 0.00 m from the leader 'lead', less than the two "
                        "radii plus r_a (0.80 m); fix: move the slot at least 0.80 m from [0, 0, 0]"),
    ("[0.5, 0.2, 0.0]", "is 0.54 m from the leader 'lead'"),
])
def test_a_slot_on_the_leader_is_refused_naming_file_vehicle_and_fix(slot, expect):
    with pytest.raises(ScenarioError) as ei:
        loads(_bad("slot = [2.0, 1.0, 0.5]", f"slot = {slot}"), "config/scenarios/x.toml")
    msg = str(ei.value)
    assert msg.startswith("config/scenarios/x.toml: vehicle[1].slot: ") and expect in msg, msg


def test_a_slot_in_another_vehicles_downwash_column_is_refused_and_the_column_is_configurable():
    under = '\n[[vehicle]]\nname = "f2"\nrole = "follower"\nstart = [-2.0, 3.0, 0.0]\nradius_m = 0.3\n' \
            "slot = [2.0, 1.3, -1.5]\n"   # 1.5 m under f1's slot [2.0, 1.0, 0.5] ... 2.0 m under it
    text = _bad("[[obstacle]]", under + "\n[[obstacle]]")
    with pytest.raises(ScenarioError) as ei:
        loads(text, "config/scenarios/x.toml")
    msg = str(ei.value)
    assert msg.startswith("config/scenarios/x.toml: vehicle[2].slot: follower 'f2': slot [2.0, 1.3, -1.5] is "
                          "2.00 m below 'f1'") and "inside its downwash column" in msg and "fix: move the slot" in msg, msg
    # deeper than the column, or with the column off, it is accepted
    ok = loads(text.replace("[formation]", "[formation]\ndownwash_depth_m = 1.5"), check_settings=False)
    assert ok.downwash_depth_m == 1.5 and len(ok.followers) == 2
    with pytest.raises(ScenarioError, match=r"formation.downwash_depth_m: .*fix:"):
        loads(GOOD.replace("[formation]", "[formation]\ndownwash_depth_m = -1.0"), "x.toml")
    with pytest.raises(ScenarioError, match=r"formation.downwash_radius_m: .*fix:"):
        loads(GOOD.replace("[formation]", "[formation]\ndownwash_radius_m = \"wide\""), "x.toml")


def test_two_followers_on_the_same_slot_are_refused():
    second = '\n[[vehicle]]\nname = "f2"\nrole = "follower"\nstart = [-2.0, 3.0, 0.0]\nradius_m = 0.3\n' \
             "slot = [2.0, 1.5, 0.5]\n"
    text = _bad("[[obstacle]]", second + "\n[[obstacle]]")
    with pytest.raises(ScenarioError) as ei:
        loads(text, "config/scenarios/x.toml")
    msg = str(ei.value)
    assert "vehicle[2].slot: follower 'f2': slot [2.0, 1.5, 0.5] is 0.50 m from the slot of 'f1'" in msg, msg
    assert "fix: move one of the two slots at least 0.80 m apart" in msg
    ok = loads(_bad("[[obstacle]]", second.replace("[2.0, 1.5, 0.5]", "[2.0, 2.0, 0.5]") + "\n[[obstacle]]"))
    assert len(ok.followers) == 2


def test_invalid_toml_and_missing_file():
    with pytest.raises(ScenarioError, match="not valid TOML"):
        loads("[scenario\nname=1", "x.toml")
    with pytest.raises(ScenarioError, match="unknown scenario name.*leader_avoidance"):
        load("no_such_scenario")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load("nowhere/x.toml")


def test_unknown_planner_setting_is_an_error_naming_the_valid_ones():
    pytest.importorskip("companion.core.follower")
    with pytest.raises(ScenarioError) as ei:
        loads(_bad("n_elements = 3", "n_elemnts = 3"), "x.toml")
    assert "planner.follower.n_elemnts: unknown setting" in str(ei.value)
    assert "n_elements" in str(ei.value)
    with pytest.raises(ScenarioError, match="planner.follower: invalid settings"):
        loads(_bad("n_elements = 3", "n_elements = 0"), "x.toml")


def test_path_relative_to_base_dir(tmp_path):
    (tmp_path / "mine.toml").write_text(GOOD)
    sc = load("mine.toml", base_dir=tmp_path, check_settings=False)
    assert sc.name == "tiny" and sc.path == tmp_path / "mine.toml"


SHIPPED = ["formation_keeping", "leader_avoidance", "unseen_obstacles", "unseen_obstacles_keep_formation",
           "follower_failure", "big_obstacle"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenarios_load_and_describe_their_scale(name):
    sc = load(name)
    assert sc.name == name and sc.scale and sc.description
    assert "radius" in sc.scale  # the safety radii are stated
    sc.leader_settings(), sc.follower_settings()
    assert all(v.start_ned_m[2] == 0.0 for v in sc.vehicles)  # on the ground
    assert set(sm.available()) >= set(SHIPPED)


def test_shipped_scenarios_match_the_thesis_experiments():
    assert load("formation_keeping").follower_settings().n_elements == 10
    assert load("unseen_obstacles").follower_settings().n_elements == 3
    assert load("big_obstacle").follower_settings().n_elements == 5
    assert len(load("big_obstacle").followers) >= 5
    assert len(load("leader_avoidance").followers) == 3
    for n in ("unseen_obstacles", "unseen_obstacles_keep_formation"):
        sc = load(n)
        assert any(not b.known_to_leader for b in sc.obstacles)
    fk = load("unseen_obstacles_keep_formation").follower_settings()
    av = load("unseen_obstacles").follower_settings()
    assert fk.w_obstacle < av.w_obstacle  # fig. 7.9: formation keeping preferred
    ff = load("follower_failure")
    assert [(f.vehicle, f.kind) for f in ff.faults] == [("f2", FaultKind.STOP)]


# ----------------------------------------------------------------------------------------------------
# flights (slow)


def _assert_expectations(f):
    from companion.ground import report
    from companion.ground.fastloop import LoopOutcome

    sc, rec, m = f.scenario, f.record, f.metrics
    assert rec.outcome is LoopOutcome.REACHED, (rec.outcome, m["reached_goal"], m["final_slot_error_m"])
    problems = report.check_expectations(rec, m, unseen_margin_m=sc.formation_radius_m)
    assert problems == [], problems
    assert m["collisions"] == [] and m["all_reached_goal"]
    assert m["follower_downwash_s"] == 0.0, m["downwash_s"]   # nobody flew in another's downwash column
    # every follower kept the clearance it plans with (surface to surface, small tolerance for sampling)
    assert_followers_keep_clearance(f)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["formation_keeping", "leader_avoidance", "big_obstacle"])
def test_flight_reaches_goal_in_formation(name):
    _assert_expectations(fly_fast(name))


@pytest.mark.slow
def test_follower_failure_others_keep_clear_of_the_stopped_vehicle():
    f = fly_fast("follower_failure")
    _assert_expectations(f)
    sc, rec = f.scenario, f.record
    t_stop = rec.stop_times_s["f2"]
    f2 = rec.track("f2")
    k = int(np.searchsorted(f2.t_s, t_stop))
    stopped_at = f2.pos_ned_m[k]
    assert np.allclose(f2.pos_ned_m[k:], stopped_at)  # it really stays put
    fs = sc.follower_settings()
    for other in ("f1", "f3"):
        tr = rec.track(other)
        after = tr.t_s >= t_stop
        gap = np.linalg.norm(tr.pos_ned_m[after] - stopped_at, axis=1) - 2 * 0.35
        assert gap.min() >= fs.r_a_m - 0.05, (other, gap.min())
    # f1 flew in f2's line: it had to leave it to get past, round f2's downwash column (not under it)
    f1 = rec.track("f1")
    near = np.abs(f1.pos_ned_m[:, 0] - stopped_at[0]) < 0.5
    off_line = np.linalg.norm(f1.pos_ned_m[near][:, 1:] - stopped_at[1:], axis=1)
    assert off_line.min() > 0.95


_UNDER_A_HOVER = """[scenario]
name = "under_a_hover"
description = "f2 flies 1.5 m above f1's line and stops; f1's straight path passes under it"

[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.35

[[vehicle]]
name = "f1"
role = "follower"
start = [-4.0, 0.0, 0.0]
radius_m = 0.35
slot = [4.0, 0.0, 0.0]

[[vehicle]]
name = "f2"
role = "follower"
start = [-2.0, 0.0, 0.0]
radius_m = 0.35
slot = [2.0, 0.0, 1.5]

[formation]
start_alt_m = 2.0
start_yaw_deg = 0.0
{dw}

[goal]
position = [12.0, 0.0, 2.0]
radius_m = 0.5
time_limit_s = 50.0

[planner.follower]
n_elements = 5
dt_s = 0.5
radius_m = 0.35
neighbour_radius_m = 0.35
r_a_m = 0.25
r_s_m = 0.9
v_tau_max_mps = 2.0
r_fd_max_m = 3.0

[[fault]]
vehicle = "f2"
kind = "stop"
at_s = 4.0
"""


@pytest.mark.slow
def test_a_follower_whose_path_passes_under_a_hovering_vehicle_keeps_out_of_its_downwash(tmp_path):
    """f2 flies 1.5 m above f1's line and stops there: f1's straight path to its slot passes under it.
    Without the downwash column f1 flies through f2's downwash; with the default column it goes round
    (or over) and spends no time in it, touching nobody."""
    from companion.ground import fastloop, report

    def fly(dw):
        path = tmp_path / f"under{len(dw)}.toml"
        path.write_text(_UNDER_A_HOVER.format(dw=dw))
        sc = load(path)
        rec = fastloop.run(sc)
        return sc, rec, report.compute_metrics(rec)

    sc, rec, m = fly("downwash_depth_m = 0.0")
    names = [v.name for v in sc.vehicles]
    n = min(len(rec.track(nm).t_s) for nm in names)
    dw = report.downwash_time_s(rec.track(names[0]).t_s[:n], {nm: rec.track(nm).pos_ned_m[:n] for nm in names},
                                {v.name: v.radius_m for v in sc.vehicles}, 3.0, 0.0)
    assert dw["f1"] >= 0.3, dw                                  # the test's premise: straight under it
    sc, rec, m = fly("")
    assert sc.downwash_depth_m == 3.0                           # the documented default
    assert m["downwash_s"]["f1"] == 0.0 and m["follower_downwash_s"] == 0.0, m["downwash_s"]
    assert m["collisions"] == [] and m["all_reached_goal"], m["final_slot_error_m"]
    assert m["min_separation_m"] >= sc.follower_settings().r_a_m - 0.05


@pytest.mark.slow
@pytest.mark.parametrize("name", ["unseen_obstacles", "unseen_obstacles_keep_formation"])
def test_unseen_obstacles_followers_not_leader_avoid(name):
    from companion.ground.fastloop import LoopOutcome
    from companion.ground.report import check_expectations, formation_errors

    f = fly_fast(name)
    sc, rec, m = f.scenario, f.record, f.metrics
    # safety holds whatever the followers' route: no contact, every follower kept r_a from every box
    assert m["collisions"] == [] and m["follower_downwash_s"] == 0.0, m["downwash_s"]
    assert_followers_keep_clearance(f, measured=True)
    # the leader's path passes inside the formation radius of an obstacle it did not know ...
    assert m["leader_min_distance_to_unseen_m"] < sc.formation_radius_m
    # ... and it did not avoid it: its flown path is the straight line of its plan
    lt = rec.track(sc.leader.name)
    assert np.max(np.abs(lt.pos_ned_m[:, 1])) < 0.3
    # the followers did: someone left its slot by more than the clearance
    assert max(e.max() for e in formation_errors(rec).values()) > 0.6
    # a follower meeting an unseen box head-on must go round it, not hover in front of it
    assert rec.outcome is LoopOutcome.REACHED and m["all_reached_goal"], m["final_slot_error_m"]
    assert check_expectations(rec, m, unseen_margin_m=sc.formation_radius_m) == []


# ----------------------------------------------------------------------------------------------------
# defaults derived from the formation

WIDE = """
[scenario]
name = "wide_gap"
description = "a 6 m wide formation in front of a 2 m gap in a 5 m high wall; planner defaults"
scale = "1:1; vehicle radius 0.35 m; planner defaults (no [planner] table)"
[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.35
[[vehicle]]
name = "f1"
role = "follower"
start = [-2.0, -3.0, 0.0]
radius_m = 0.35
slot = [2.0, -3.0, 0.0]
[[vehicle]]
name = "f2"
role = "follower"
start = [-2.0, 3.0, 0.0]
radius_m = 0.35
slot = [2.0, 3.0, 0.0]
[[obstacle]]
name = "wall_left"
min = [8.0, -12.0, 0.0]
max = [9.0, -1.0, 5.0]
[[obstacle]]
name = "wall_right"
min = [8.0, 1.0, 0.0]
max = [9.0, 12.0, 5.0]
[formation]
start_alt_m = 3.0
start_yaw_deg = 0.0
[goal]
position = [20.0, 0.0, 3.0]
radius_m = 0.5
time_limit_s = 90.0
"""


def test_leader_clearance_is_derived_from_the_slots_and_radii():
    from companion.core.follower import FollowerSettings

    sc = loads(WIDE, "wide.toml")
    ls = sc.leader_settings()
    c = FollowerSettings().r_s_m
    # across: |q| 3 m + vehicle 0.35 m + the followers' safety radius; vertically only the vehicle + r_s
    assert ls.r_f_m == pytest.approx(3.0 + 0.35 + c)
    assert ls.r_f_up_m == pytest.approx(0.35 + c) and ls.r_f_down_m == pytest.approx(0.35 + c)
    assert ls.hold_formation_clearance
    # a follower 1.2 m up raises only the clearance above the leader
    sc2 = loads(WIDE.replace("slot = [2.0, 3.0, 0.0]", "slot = [2.0, 3.0, 1.2]"), "wide.toml")
    assert sc2.leader_settings().r_f_up_m == pytest.approx(1.2 + 0.35 + c)
    assert sc2.leader_settings().r_f_down_m == pytest.approx(0.35 + c)
    # a file that sets r_f_m keeps its own (isotropic) value
    sc3 = loads(WIDE + "[planner.leader]\nr_f_m = 2.0\n", "wide.toml")
    assert sc3.leader_settings().r_f_m == 2.0 and sc3.leader_settings().r_f_up_m == 2.0


def test_follower_top_speed_has_a_margin_over_the_leader_cruise():
    from companion.core.follower import FollowerSettings

    sc = loads(WIDE + "[planner.leader]\nv_cruise_mps = 1.1\nv_tau_max_mps = 2.0\n", "wide.toml")
    fs = sc.follower_settings()
    assert fs.v_tau_max_mps == pytest.approx(sm.FOLLOWER_SPEED_MARGIN * 1.1)
    assert fs.neighbour_speed_max_mps >= fs.v_tau_max_mps
    # never above the vehicle's limit, never below the follower default
    assert sc.follower_defaults(v_xy_max_mps=2.0)["v_tau_max_mps"] == 2.0
    slow = loads(WIDE + "[planner.leader]\nv_cruise_mps = 0.5\n", "wide.toml")
    assert slow.follower_settings().v_tau_max_mps == FollowerSettings().v_tau_max_mps
    assert loads(WIDE, "wide.toml").follower_settings().v_tau_max_mps == pytest.approx(sm.FOLLOWER_SPEED_MARGIN * 1.0)
    # the file's own value wins
    sc2 = loads(WIDE + "[planner.leader]\nv_cruise_mps = 1.6\nv_tau_max_mps = 2.0\n"
                "[planner.follower]\nv_tau_max_mps = 1.7\n", "wide.toml")
    assert sc2.follower_settings().v_tau_max_mps == 1.7


def test_wide_formation_does_not_plan_through_a_narrow_gap():
    from companion.core.leader import LeaderPlanner

    sc = loads(WIDE, "wide.toml")
    ls = sc.leader_settings()
    planner = LeaderPlanner(ls, sc.obstacles)
    res = planner.initial_plan(0.0, sc.hover_start_ned_m("leader"), sc.start_yaw_rad, sc.goal.pos_ned_m)
    assert res.status.usable, res.message
    tr = res.trajectory
    pos = tr.sample_many(np.linspace(tr.t0_s, tr.t_end_s, 2000))[0]
    at_wall = (pos[:, 0] > 8.0 - 0.5) & (pos[:, 0] < 9.0 + 0.5)
    alt = -pos[at_wall, 2]
    # over the wall (shorter than round its 12 m ends) with the formation's own height as margin ...
    assert alt.min() >= 5.0 + ls.r_f_down_m - 0.05
    # ... and without needless height (an isotropic 4.15 m clearance would climb to 9 m)
    assert alt.max() <= 5.0 + ls.r_f_down_m + ls.graph_margin_m + 0.5


@pytest.mark.slow
def test_wide_formation_flies_over_the_narrow_gap_with_defaults():
    from companion.ground.fastloop import LoopOutcome

    f = fly_fast(loads(WIDE, "wide.toml"))
    sc, rec, m = f.scenario, f.record, f.metrics
    assert rec.outcome is LoopOutcome.REACHED, m["final_slot_error_m"]
    assert m["collisions"] == [] and m["all_reached_goal"]
    assert_followers_keep_clearance(f, measured=True)   # nobody squeezed past a wall
    for v in sc.followers:
        tr = rec.track(v.name)
        at_wall = (tr.pos_ned_m[:, 0] > 7.5) & (tr.pos_ned_m[:, 0] < 9.5)
        assert (-tr.pos_ned_m[at_wall, 2]).min() > 5.0 + v.radius_m, v.name

def test_start_hovers_and_goal_slots_clear_the_ground_and_the_takeoff_altitude_is_configurable():
    low = GOOD.replace("start_alt_m = 2.0", "start_alt_m = 0.4")
    with pytest.raises(ScenarioError, match="formation.start_alt_m: .* above the ground at the start"):
        loads(low, "s.toml")
    sc = loads(GOOD, "s.toml")
    assert sc.min_takeoff_alt_m == 2.5   # PX4's MIS_TAKEOFF_ALT default
    for v in sc.vehicles:   # a start hover below the minimum: take off to it, descend in offboard
        hover = -sc.hover_start_ned_m(v.name)[2] - sc.ground_alt_m
        assert sc.takeoff_alt_m(v.name) == pytest.approx(max(hover, 2.5))
    sc = loads(GOOD.replace("start_alt_m = 2.0", "start_alt_m = 2.0\nmin_takeoff_alt_m = 1.0"), "s.toml")
    assert sc.takeoff_alt_m(sc.leader.name) == pytest.approx(2.0)
    with pytest.raises(ScenarioError, match="formation.min_takeoff_alt_m"):
        loads(GOOD.replace("start_alt_m = 2.0", "start_alt_m = 2.0\nmin_takeoff_alt_m = -1.0"), "s.toml")
    with pytest.raises(ScenarioError, match="goal.position: 'f1' would hover .* at the goal"):
        loads(GOOD.replace("slot = [2.0, 1.0, 0.5]", "slot = [2.0, 1.0, -1.8]").replace(
            "start_alt_m = 2.0", "start_alt_m = 3.0"), "s.toml")
    # the ground is an obstacle for the followers' MPC: a box whose top face is the ground
    g = sc.follower_boxes()[-1]
    assert g.name == "ground" and g.lo_ned_m[2] == pytest.approx(sc.ground_z_ned_m)
    assert g.distance(np.array([0.0, 0.0, -3.0])) == pytest.approx(3.0 + sc.ground_z_ned_m)
