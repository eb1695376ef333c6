"""The fast loop's own mechanics: the leader history splice, settings checks, and one small flight."""
from __future__ import annotations


import math

import numpy as np
import pytest

from companion.core.elements import Element, Trajectory
from companion.core.follower import Slot, slot_target
from companion.core.history import History
from companion.core.history import elements_until as _elements_until
from companion.ground.fastloop import FastLoopSettings, LoopOutcome, run
from companion.scenario import loads
from fastflight import fly_fast


def _replan_from(plan: Trajectory, t_s: float, elements) -> Trajectory:
    """A new plan that starts exactly where/how ``plan`` is at ``t_s`` (what the planners return)."""
    tail = plan.shifted_tail(t_s)
    return Trajectory(tail.t0_s, tail.pos0_ned_m, tail.yaw0_rad, tuple(elements), tail.v0_tau_mps,
                      tail.v0_nu_mps, plan.limits)


def test_history_composite_reproduces_every_plan_in_force():
    # accelerate from rest, then a right turn; re-plans at 1.3 s (mid speed ramp) and 4.1 s
    a = Trajectory(0.0, (0.0, 0.0, -2.0), 0.0, (Element(1.5, 0.2, 0.0, 3.0), Element(1.5, 0.0, 0.3, 4.0)),
                   0.0, 0.0)
    b = _replan_from(a, 1.3, [Element(1.5, 0.2, 0.0, 1.0), Element(1.2, 0.0, -0.2, 5.0)])
    c = _replan_from(b, 4.1, [Element(0.8, -0.1, 0.1, 3.0)])
    h = History(a)
    h.adopt(1.3, b)
    h.adopt(4.1, c)
    comp = h.composite()
    for plan, ts in ((a, np.linspace(0.0, 1.3, 14)), (b, np.linspace(1.3, 4.1, 15)),
                     (c, np.linspace(4.1, 7.0, 15))):
        np.testing.assert_allclose(comp.sample_many(ts)[0], plan.sample_many(ts)[0], atol=1e-9)
        np.testing.assert_allclose(comp.sample_many(ts)[3], plan.sample_many(ts)[3], atol=1e-9)
    # arc length is continuous across the splices: the slot target p metres back is well defined
    assert comp.arc_length_at(7.0) == pytest.approx(
        a.arc_length_at(1.3) + b.arc_length_at(4.1) + c.arc_length_at(7.0), rel=1e-9)


def test_a_plan_from_the_measured_state_restarts_the_history_instead_of_shifting_the_slots():
    # the leader flies north at 1.5 m/s; at 2.0 s it is measured 0.7 m ahead of its plan and its next plan
    # starts there (a reset, then a slow solve flown as the failed solve's fallback: not a REPLAN action)
    a = Trajectory(0.0, (0.0, 0.0, -2.5), 0.0, (Element(1.5, 0.0, 0.0, 20.0),), 1.5, 0.0)
    st = a.sample(2.0)
    ahead = Trajectory(2.0, st.pos_ned_m + np.array([0.7, 0.0, 0.0]), 0.0, (Element(1.5, 0.0, 0.0, 10.0),), 1.5, 0.0)
    spliced = History(a)
    spliced.adopt(2.0, ahead)          # what the service did: the composite integrates the controls ...
    miss = spliced.composite().sample(8.0).pos_ned_m - ahead.sample(8.0).pos_ned_m
    assert np.linalg.norm(miss) == pytest.approx(0.7, abs=1e-6)   # ... and runs 0.7 m behind the leader
    h = History(a)
    assert not h.continues(2.0, ahead)
    assert h.follow(2.0, ahead) is True                           # restarted from the measured plan
    np.testing.assert_allclose(h.composite().sample(8.0).pos_ned_m, ahead.sample(8.0).pos_ned_m, atol=1e-9)
    # the followers' slots sit on the path the leader really flies (4 m behind it, 1.2 m up)
    tgt = slot_target(h.composite(), Slot(4.0, 0.0, 1.2), 8.0).pos_ned_m
    np.testing.assert_allclose(tgt, ahead.sample(8.0).pos_ned_m + np.array([-4.0, 0.0, -1.2]), atol=1e-6)
    # a plan made from the current plan's prediction continues it and is spliced, history kept
    b = _replan_from(ahead, 4.0, [Element(1.5, 0.0, 0.2, 3.0)])
    assert h.continues(4.0, b) and h.follow(4.0, b) is False
    assert h.composite().t0_s == 2.0
    np.testing.assert_allclose(h.composite().sample(3.0).pos_ned_m, ahead.sample(3.0).pos_ned_m, atol=1e-9)
    assert h.follow(5.0, b.shifted_tail(5.0), restart=True) is True   # a reset re-plan restarts it always


def test_elements_until_cuts_and_extends():
    p = Trajectory(2.0, (0, 0, 0), 0.0, (Element(1.0, 0.0, 0.0, 1.0), Element(1.0, 0.0, 0.5, 1.0)))
    els = _elements_until(p, 3.25)
    assert [e.duration_s for e in els] == [1.0, pytest.approx(0.25)]
    assert els[1].omega_radps == 0.5
    ext = _elements_until(p, 5.0)  # past the end: the last controls continue (the extrapolation)
    assert sum(e.duration_s for e in ext) == pytest.approx(3.0) and ext[-1].omega_radps == 0.5


def test_settings_are_validated():
    with pytest.raises(ValueError):
        FastLoopSettings(leader_period_s=0.0)
    with pytest.raises(ValueError):
        FastLoopSettings(tracking_noise_m=-1.0)


PAIR = """
[scenario]
name = "pair"
description = "leader and one follower, straight 8 m; the follower stops at 4 s"
scale = "1:1; vehicle radius 0.35 m"
[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.35
[[vehicle]]
name = "f1"
role = "follower"
start = [-2.0, 1.5, 0.0]
radius_m = 0.35
slot = [2.0, 1.5, 0.5]
[formation]
start_alt_m = 2.0
start_yaw_deg = 0.0
[goal]
position = [8.0, 0.0, 2.0]
radius_m = 0.5
time_limit_s = 30.0
settle_s = 1.0
[planner.leader]
r_f_m = 2.0
r_a_m = 0.6
r_s_m = 1.2
v_cruise_mps = 1.2
[planner.follower]
n_elements = 3
radius_m = 0.35
r_a_m = 0.25
r_s_m = 0.9
v_tau_max_mps = 2.0
"""


@pytest.mark.slow
def test_small_flight_hovers_at_start_reaches_goal_and_applies_the_stop_fault():
    sc = loads(PAIR + '[[fault]]\nvehicle = "f1"\nkind = "stop"\nat_s = 4.0\n', "pair.toml")
    progress = []
    rec = run(sc, FastLoopSettings(record_dt_s=0.1), progress=progress.append)
    assert rec.outcome is LoopOutcome.REACHED
    lt, ft = rec.track("leader"), rec.track("f1")
    # starts hovering at the formation altitude (followers r higher), heading north
    np.testing.assert_allclose(lt.pos_ned_m[0], [0.0, 0.0, -2.0], atol=1e-9)
    np.testing.assert_allclose(ft.pos_ned_m[0], [-2.0, 1.5, -2.5], atol=1e-9)
    # the leader ends in the goal zone, at rest
    assert np.linalg.norm(lt.pos_ned_m[-1] - np.array(sc.goal.pos_ned_m)) <= sc.goal.radius_m
    assert np.linalg.norm(lt.vel_ned_mps[-1]) < 1e-6
    # the follower froze at 4 s and published nothing afterwards
    assert rec.stop_times_s == {"f1": pytest.approx(4.0)}
    k = int(np.searchsorted(ft.t_s, 4.0 - 1e-9))
    assert np.allclose(ft.pos_ned_m[k:], ft.pos_ned_m[k])
    assert all(s.t_s < 4.0 for s in rec.solves if s.vehicle == "f1")
    assert all(p.t_s < 4.0 for p in rec.plans if p.vehicle == "f1")
    # progress is reported in simulated time; how fast the loop runs against the wall clock is measured
    # (metrics.json's real_time_factor), never asserted: it depends on the machine's load
    assert progress[-1].t_s == pytest.approx(rec.duration_s, abs=0.5)
    assert rec.wall_time_s > 0 and math.isfinite(rec.real_time_factor)
    # record spacing
    assert np.allclose(np.diff(lt.t_s), 0.1)


def _trio_with_leader_stop(at_s: float = 4.0):
    from pathlib import Path

    path = Path(__file__).parent / "data" / "sitl_trio.toml"
    text = path.read_text() + f'\n[[fault]]\nvehicle = "leader"\nkind = "stop"\nat_s = {at_s}\n'
    return loads(text, path)


def test_leader_loss_with_succession_the_first_follower_leads_the_formation_to_the_goal():
    f = fly_fast(_trio_with_leader_stop(4.0), succession=("f1", "f2"), time_limit_s=60.0)
    sc, rec, m = f.scenario, f.record, f.metrics
    assert rec.outcome is LoopOutcome.REACHED
    goal = np.asarray(sc.goal.pos_ned_m)
    f1 = rec.track("f1")
    assert np.linalg.norm(f1.pos_ned_m[-1] - goal) <= sc.goal.radius_m        # f1 took the leader's place
    # it took over within a bounded time: moving towards the leader's place from the first step after the loss
    lead_plans = [p for p in rec.plans if p.vehicle == "f1" and p.t_s > 4.0]
    assert lead_plans and lead_plans[0].t_s <= 4.0 + 2 * sc.follower_period_s
    assert m["collisions"] == [], m["collisions"]
    assert m["min_separation_m"] >= sc.follower_settings().r_a_m - 0.05, m["min_separation_m"]
    leader_stop = rec.track("leader").pos_ned_m[-1]
    for name in ("f1", "f2"):   # the stopped leader was passed at a safe distance
        gap = np.linalg.norm(rec.track(name).pos_ned_m - leader_stop, axis=1).min() - 0.7
        assert gap >= sc.follower_settings().r_a_m - 0.05, (name, gap)


def test_leader_loss_without_succession_the_followers_hold_then_land():
    sc = _trio_with_leader_stop(4.0)
    rec = run(sc, FastLoopSettings(time_limit_s=25.0))
    assert rec.outcome is LoopOutcome.TIME_LIMIT
    for name in ("f1", "f2"):
        tr = rec.track(name)
        after = tr.t_s > 4.0 + 10.0 + 1.5 + 3.0   # lost + leader_lost_land_after_s + braking: at rest
        assert np.all(np.linalg.norm(tr.vel_ned_mps[after], axis=1) < 1e-6)


LOW = """
[scenario]
name = "low_slot"
description = "a follower 1.8 m below the leader while the leader descends to a goal 2.5 m up"
[[vehicle]]
name = "leader"
role = "leader"
start = [0.0, 0.0, 0.0]
radius_m = 0.35
[[vehicle]]
name = "f1"
role = "follower"
start = [-2.0, 0.0, 0.0]
radius_m = 0.35
slot = [2.0, 0.0, -1.8]
[formation]
start_alt_m = 3.0
start_yaw_deg = 0.0
[goal]
position = [12.0, 0.0, 2.5]
radius_m = 0.5
follower_tolerance_m = 1.0
time_limit_s = 20.0
settle_s = 1.0
[planner.leader]
r_f_m = 1.0
r_a_m = 0.6
r_s_m = 1.2
v_cruise_mps = 1.2
[planner.follower]
n_elements = 5
radius_m = 0.35
r_a_m = 0.25
r_s_m = 0.9
v_tau_max_mps = 2.0
"""


def test_the_ground_is_an_obstacle_for_followers_and_the_metrics_check_it():
    import dataclasses

    sc = loads(LOW, "low_slot.toml")
    # a goal 1.5 m up puts f1's slot 0.3 m underground there (the loader refuses such a file; the leader's
    # own path may still dip that low on the way): f1 keeps clear of the ground instead of following it
    sc = sc.with_overrides(goal=dataclasses.replace(sc.goal, pos_ned_m=(12.0, 0.0, -1.5)))
    f = fly_fast(sc, record_dt_s=0.1)
    rec, m = f.record, f.metrics
    f1 = rec.track("f1")
    assert -f1.pos_ned_m[:, 2].max() - 0.35 >= 0.25 - 0.05, -f1.pos_ned_m[:, 2].max()
    assert m["min_ground_clearance_m"] >= 0.2, m["min_ground_clearance_m"]
    assert not [c for c in m["collisions"] if c["kind"] == "ground"], m["collisions"]
    assert m["ground_clearance_by_vehicle_m"]["f1"] == pytest.approx(m["min_ground_clearance_m"])


def test_ground_contact_is_a_collision_in_the_metrics():
    from companion.ground.fastloop import FlightRecord, VehicleTrack
    from companion.ground.report import compute_metrics

    sc = loads(LOW, "low_slot.toml")
    t = np.arange(0.0, 2.0, 0.1)
    tracks = []
    for name, alt in (("leader", 3.0), ("f1", -0.13)):
        pos = np.tile([0.0, 0.0, -alt], (len(t), 1))
        tracks.append(VehicleTrack(name, t, pos, np.zeros_like(pos), np.zeros(len(t))))
    rec = FlightRecord(sc, "fast", LoopOutcome.TIME_LIMIT, tuple(tracks), (), (), None, None, {}, 2.0, 1.0)
    m = compute_metrics(rec)
    assert m["min_ground_clearance_m"] == pytest.approx(-0.13 - 0.35)
    assert [c["a"] for c in m["collisions"] if c["kind"] == "ground"] == ["f1"]


def test_metrics_give_each_vehicles_in_flight_solve_wall_and_cpu_time():
    """Every re-plan is timed around the planner call (wall and the planner thread's CPU time): the metrics
    give both per vehicle, over the same re-plans, and the CPU time never exceeds the wall time."""
    sc = loads(PAIR, "pair.toml")
    f = fly_fast(sc, record_dt_s=0.1, time_limit_s=6.0)
    rec, m = f.record, f.metrics
    replans = [s for s in rec.solves if s.kind == "replan"]
    for name in ("leader", "f1"):
        mine = [s for s in replans if s.vehicle == name]
        assert mine, name
        assert all(0.0 < s.cpu_time_s <= s.wall_time_s + 5e-4 for s in mine), \
            [(s.cpu_time_s, s.wall_time_s) for s in mine]
        # the planner's own solve time is inside the timed call
        assert all(s.solve_time_s <= s.wall_time_s + 5e-4 for s in mine)
        wall, cpu = m["solve_wall_ms_by_vehicle"][name], m["solve_cpu_ms_by_vehicle"][name]
        assert wall["n"] == cpu["n"] == len(mine)
        for k in ("p50", "p99", "max"):
            assert 0.0 < cpu[k] <= wall[k] + 0.5, (name, k, cpu, wall)
        assert wall["max"] == pytest.approx(max(s.wall_time_s for s in mine) * 1e3)
    initial = [s for s in rec.solves if s.kind == "initial"]
    assert initial and 0.0 < initial[0].cpu_time_s <= initial[0].wall_time_s + 5e-4


def test_the_solve_timer_tells_waiting_from_work():
    """A call that waits (here: sleeps, as a planner thread starved of CPU does) shows wall >> CPU; a call
    that computes shows CPU close to its wall time only when it had a core, so only CPU > 0 is asserted."""
    import time

    from companion.onboard.solve_timing import SolveTimer

    timer = SolveTimer()
    assert timer.take() is None
    assert timer.wrap(lambda x: x + 1)(1) == 2
    spent = timer.take()
    assert spent is not None and 0.0 <= spent.cpu_s <= spent.wall_s and timer.take() is None
    timer.wrap(time.sleep)(0.05)
    waited = timer.take()
    assert waited.wall_s >= 0.05 and waited.cpu_s < 0.02
    timer.wrap(lambda: sum(i * i for i in range(200000)))()
    worked = timer.take()
    assert 0.0 < worked.cpu_s <= worked.wall_s

    def boom():
        raise RuntimeError("solver crashed")

    with pytest.raises(RuntimeError):
        timer.wrap(boom)()
    assert timer.take() is not None   # timed also when the planner raises
