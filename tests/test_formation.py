"""The formation step (companion.core.formation): the rules both the service and the fast loop fly."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from companion.core import formation as F
from companion.core.elements import Element, Trajectory
from companion.core.results import SolveStatus

CFG = F.StepConfig((20.0, 0.0, -2.5), 0.5, tail_max_s=2.0, hover_s=5.0, max_solve_s=0.4)


@dataclass(frozen=True)
class Res:
    status: SolveStatus
    trajectory: Trajectory | None
    solve_time_s: float = 0.05


def _cruise(t0=0.0, x0=0.0, v=1.0, dur=30.0) -> Trajectory:
    return Trajectory(t0, np.array([x0, 0.0, -2.5]), 0.0, [Element(v, 0.0, 0.0, dur)])


def _peer(name, plan=None, state_age=0.1, plan_age=0.1, alive=True, planning=True, pos=(5.0, 0.0, -2.5)):
    return F.PeerView(name, None if pos is None else np.array(pos, float), state_age, plan, plan_age,
                      alive=alive, planning=planning)


def test_leader_brakes_once_its_stopping_point_is_in_the_goal_zone_and_then_stops_planning():
    cur = _cruise()
    calls = []

    def solve():
        calls.append(1)
        return Res(SolveStatus.OK, cur.shifted_tail(1.0))

    mem = F.Memory(last_good_t_s=0.0)
    far = F.leader_step(1.0, cur.sample(1.0), cur, mem, CFG, solve)
    assert far.action is F.Action.REPLAN and far.plan is not None and len(calls) == 1
    t = 19.6   # 1 m/s: the stopping point is past 19.5 m, inside the 0.5 m goal zone
    near = F.leader_step(t, cur.sample(t), cur, far.memory, CFG, solve)
    assert near.action is F.Action.BRAKE_AT_GOAL and len(calls) == 1
    stop = near.plan.sample(t + 30.0)
    assert np.linalg.norm(stop.pos_ned_m - np.array(CFG.goal_ned_m)) <= CFG.goal_radius_m
    assert np.linalg.norm(stop.vel_ned_mps) < 1e-6
    after = F.leader_step(t + 0.5, near.plan.sample(t + 0.5), near.plan, near.memory, CFG, solve)
    assert after.action is F.Action.AT_GOAL and after.plan is None and len(calls) == 1


def test_leader_waits_for_its_initial_plan_to_start():
    cur = _cruise(t0=5.0)
    out = F.leader_step(4.0, cur.sample(4.0), cur, F.Memory(last_good_t_s=5.0), CFG, lambda: pytest.fail("solved"))
    assert out.action is F.Action.WAIT and out.plan is None


def test_failure_ladder_tail_then_hover_then_land_and_a_good_solve_ends_it():
    cur = _cruise()
    leader = _peer("leader", plan=cur, pos=None)
    fb = cur.shifted_tail(0.5)
    mem = F.Memory(last_good_t_s=0.0)
    seen = []
    for t in (0.5, 1.5, 2.5, 4.0, 7.5):
        out = F.follower_step(t, cur.sample(t), cur, mem, CFG, leader, [],
                              lambda lp, obs, prev: Res(SolveStatus.FALLBACK, fb))
        assert out.failed
        seen.append(out.action)
        mem = out.memory
        if out.action is F.Action.TAIL:
            assert out.plan is fb          # the solver's checked fallback is flown
        if out.action is F.Action.HOVER and seen.count(F.Action.HOVER) == 1:
            assert out.plan is not None and np.allclose(out.plan.sample(t + 60).vel_ned_mps, 0.0)
    assert seen == [F.Action.TAIL, F.Action.TAIL, F.Action.HOVER, F.Action.HOVER, F.Action.LAND]
    good = F.follower_step(8.0, cur.sample(8.0), cur, mem, CFG, leader, [],
                           lambda lp, obs, prev: Res(SolveStatus.OK, fb))
    assert good.action is F.Action.REPLAN and not good.failed and good.memory.last_good_t_s == 8.0


def test_a_slow_solve_counts_as_failed():
    cur = _cruise()
    out = F.follower_step(1.0, cur.sample(1.0), cur, F.Memory(last_good_t_s=0.0), CFG, _peer("leader", cur), [],
                          lambda lp, obs, prev: Res(SolveStatus.OK, cur, solve_time_s=0.5))
    assert out.failed and out.action is F.Action.TAIL


@dataclass(frozen=True)
class LeaderRes:
    status: SolveStatus
    trajectory: Trajectory | None
    solve_time_s: float = 0.05
    message: str = "Solve_Succeeded"
    min_clearance_m: float = 3.0


def _late_leader_run(check_ok: bool):
    """Leader steps every 0.5 s for 11 s whose solves all come back usable but later than max_solve_s."""
    times = np.arange(1.0, 12.0, 0.5)
    cur = _cruise(dur=40.0)
    mem, outs, checked = F.Memory(last_good_t_s=0.0), [], []

    def check_tail(tail):
        checked.append(tail.t0_s)
        return (True, 2.5, "ok") if check_ok else (False, 0.1, "clearance 0.1 m < r_a 0.6 m")

    for t in times:
        out = F.leader_step(t, cur.sample(t), cur, mem, CFG,
                            lambda: LeaderRes(SolveStatus.SUBOPTIMAL, cur.shifted_tail(t), solve_time_s=0.9),
                            check_tail=check_tail)
        mem = out.memory
        outs.append(out)
        if out.action in F.LANDING_ACTIONS:
            break
    return outs, checked


def test_a_late_leader_solve_flies_the_checked_current_plan_and_never_lands_the_fleet():
    outs, checked = _late_leader_run(check_ok=True)
    assert len(outs) == 22 and len(checked) == 22          # 11 s of late solves, each tail checked again
    assert all(o.action is F.Action.REPLAN and not o.failed and o.plan is None for o in outs)   # keeps its plan
    assert all(o.result.status is SolveStatus.FALLBACK and "late (900 ms > max_solve_s 400 ms" in o.result.message
               for o in outs)
    assert all(o.result.solve_time_s == 0.9 for o in outs)   # the true solve time is kept for the logs
    assert outs[-1].memory.last_good_t_s == pytest.approx(11.5)


def test_a_late_leader_solve_whose_current_tail_fails_the_check_goes_down_the_ladder():
    outs, _ = _late_leader_run(check_ok=False)
    acts = [o.action for o in outs]
    assert acts[0] is F.Action.TAIL and F.Action.HOVER in acts and acts[-1] is F.Action.LAND
    assert "current tail fails the check" in outs[0].result.message


def test_without_a_tail_check_a_late_leader_solve_is_a_failure():
    cur = _cruise()
    out = F.leader_step(1.0, cur.sample(1.0), cur, F.Memory(last_good_t_s=0.0), CFG,
                        lambda: LeaderRes(SolveStatus.OK, cur.shifted_tail(1.0), solve_time_s=0.9))
    assert out.failed and out.action is F.Action.TAIL


def test_a_timely_leader_solve_is_adopted_and_its_tail_not_checked_again():
    cur = _cruise()
    new = cur.shifted_tail(1.0)
    out = F.leader_step(1.0, cur.sample(1.0), cur, F.Memory(last_good_t_s=0.0), CFG,
                        lambda: LeaderRes(SolveStatus.OK, new, solve_time_s=0.1),
                        check_tail=lambda tail: pytest.fail("checked a timely solve"))
    assert out.plan is new and not out.failed


def test_no_tail_left_and_no_fallback_brakes_to_a_hover():
    short = _cruise(dur=1.2)
    out = F.follower_step(1.0, short.sample(1.0), short, F.Memory(last_good_t_s=0.5), CFG, _peer("leader", short),
                          [], lambda lp, obs, prev: Res(SolveStatus.INFEASIBLE, None))
    assert out.action is F.Action.TAIL and out.plan is not None and out.memory.hovering


def test_leader_lost_hovers_then_lands_without_solving():
    cur = _cruise()

    def solve(*a):
        raise AssertionError("no solve without a leader")

    hold = F.follower_step(3.0, cur.sample(3.0), cur, F.Memory(), CFG, _peer("leader", cur, plan_age=2.0), [], solve)
    assert hold.action is F.Action.LEADER_LOST_HOLD and hold.plan is not None
    again = F.follower_step(3.5, cur.sample(3.5), hold.plan, hold.memory, CFG, _peer("leader", cur, plan_age=2.5),
                            [], solve)
    assert again.action is F.Action.LEADER_LOST_HOLD and again.plan is None   # keeps its hover
    land = F.follower_step(20.0, cur.sample(4.0), hold.plan, hold.memory, CFG,
                           _peer("leader", cur, plan_age=CFG.leader_lost_s + CFG.leader_lost_land_after_s + 0.1),
                           [], solve)
    assert land.action is F.Action.LEADER_LOST_LAND and land.action in F.LANDING_ACTIONS
    dead = F.leader_lost(_peer("leader", cur, alive=False), CFG)
    assert dead is F.Action.LEADER_LOST_HOLD
    at_once = F.StepConfig((0, 0, 0), 0.5, leader_lost_land_at_once=True)
    assert F.leader_lost(_peer("leader", cur, plan_age=1.6), at_once) is F.Action.LEADER_LOST_LAND


@pytest.mark.parametrize("kw, use", [
    (dict(), F.PeerUse.PREDICTED),
    (dict(state_age=1.2), F.PeerUse.STOPPED_OBSTACLE),
    (dict(plan_age=2.5), F.PeerUse.STOPPED_OBSTACLE),
    (dict(alive=False), F.PeerUse.STOPPED_OBSTACLE),
    (dict(planning=False), F.PeerUse.STOPPED_OBSTACLE),
    (dict(state_age=None, plan_age=None, pos=None), F.PeerUse.UNKNOWN),
])
def test_which_peers_are_predicted_stopped_or_unknown(kw, use):
    cur = _cruise()
    p = _peer("f2", plan=cur, **kw)
    obs = F.peer_obstacles([p], 1.0, CFG)
    assert obs.uses == {"f2": use}
    assert len(obs.plans) == (use is F.PeerUse.PREDICTED)
    silent = kw.get("alive") is False or (kw.get("state_age") or 0.0) > CFG.peer_stale_s
    if use is F.PeerUse.STOPPED_OBSTACLE and not silent:
        assert np.allclose(obs.stopped_ned_m[0], [5.0, 0.0, -2.5])   # its latest state, never its plan
    if use is F.PeerUse.STOPPED_OBSTACLE and silent:   # modelled by what its autopilot will do
        assert not obs.stopped_ned_m and obs.regions
        assert all(np.all(np.asarray(b.lo_ned_m) <= [5.0, 0.0, -2.5]) and np.all([5.0, 0.0, -2.5] <= np.asarray(
            b.hi_ned_m)) for b in obs.regions[:1])


def test_peer_heard_only_by_its_plan_stands_where_the_plan_put_it_when_published():
    cur = _cruise()
    p = _peer("f2", plan=cur, state_age=None, plan_age=3.0, pos=None)
    obs = F.peer_obstacles([p], 5.0, CFG)
    assert np.allclose(obs.stopped_ned_m[0], cur.sample(2.0).pos_ned_m)


def test_step_config_is_validated():
    with pytest.raises(ValueError, match="tail_max_s"):
        F.StepConfig((0, 0, 0), 0.5, tail_max_s=-1.0)
    assert F.StepConfig((0, 0, 0), 0.5).max_solve_s == math.inf


def test_the_leader_is_an_obstacle_to_every_follower():
    lead_plan, f2_plan = _cruise(x0=3.0), _cruise(x0=-3.0)
    leader = F.PeerView("leader", None, 0.1, lead_plan, 0.1, is_leader=True)
    got = {}

    def solve(lp, obs, prev):
        got["obs"] = obs
        return Res(SolveStatus.OK, lp)

    out = F.follower_step(1.0, f2_plan.sample(1.0), f2_plan, F.Memory(last_good_t_s=0.0), CFG, leader,
                          [_peer("f2", plan=f2_plan)], solve)
    assert out.obstacles.uses == {"f2": F.PeerUse.PREDICTED, "leader": F.PeerUse.PREDICTED}
    assert any(p is lead_plan for p in got["obs"].plans)


def test_an_unsafe_tail_is_reported_as_a_checked_stop_and_hover():
    from companion.onboard import safety

    cur = _cruise()
    hov = Trajectory.stop_from_state(cur.sample(1.0), 10.0)

    @dataclass(frozen=True)
    class Msg(Res):
        message: str = "x; the previous tail fails the check (clearance 0.01 m < required 0.25 m): stop and hover"

    out = F.follower_step(1.0, cur.sample(1.0), cur, F.Memory(last_good_t_s=0.5), CFG, _peer("leader", cur), [],
                          lambda lp, obs, prev: Msg(SolveStatus.INFEASIBLE, hov))
    assert out.action is F.Action.TAIL and out.plan is hov and out.memory.hovering
    assert "checked stop-and-hover" in out.reason and "previous tail fails the clearance" in out.reason
    d = safety.decision_from_step(out.action, out.reason)     # what the status message says
    assert d.failsafe.value == "mpc_tail" and "stop-and-hover" in d.reason


def test_succession_the_first_follower_alive_leads_on_the_lost_leaders_plan_and_the_others_follow_it():
    succ = F.StepConfig((20.0, 0.0, -2.5), 0.5, succession=("f1", "f2"))
    lead_plan = _cruise()
    lost_leader = F.PeerView("leader", np.array([3.0, 0.0, -2.5]), 2.0, lead_plan, 2.0, alive=False,
                             is_leader=True)
    mine = _cruise(t0=1.0, x0=-2.0)   # an MPC plan: starts after the formation start
    got = {}

    def solve(lp, obs, prev):
        got["follow"] = lp
        return Res(SolveStatus.OK, mine)

    def solve_lead(ref, obs, prev):
        got["lead"] = ref
        return Res(SolveStatus.OK, mine)

    f2 = _peer("f2", plan=mine)
    out = F.follower_step(3.0, mine.sample(3.0), mine, F.Memory(last_good_t_s=2.5), succ, lost_leader, [f2], solve,
                          me="f1", solve_lead=solve_lead)
    assert out.action is F.Action.SUCCEED and out.acting_leader == "f1"
    assert out.lead_plan is lead_plan and got["lead"] is lead_plan and "follow" not in got
    assert out.obstacles.uses["leader"] is F.PeerUse.STOPPED_OBSTACLE and out.obstacles.regions   # still avoided
    # f2 waits (holds) until f1 publishes the lead plan, then re-slots on it
    f1_mpc = _peer("f1", plan=mine)
    wait = F.follower_step(3.0, mine.sample(3.0), mine, F.Memory(), succ, lost_leader, [f1_mpc], solve, me="f2",
                           solve_lead=solve_lead)
    assert wait.action is F.Action.LEADER_LOST_HOLD
    f1_leads = _peer("f1", plan=out.lead_plan)
    follow = F.follower_step(3.5, mine.sample(3.5), mine, F.Memory(), succ, lost_leader, [f1_leads], solve, me="f2",
                             solve_lead=solve_lead)
    assert follow.action is F.Action.REPLAN and follow.acting_leader == "f1" and got["follow"] is lead_plan
    # f1 dead too: f2 leads
    dead_f1 = _peer("f1", plan=mine, alive=False)
    f2_leads = F.follower_step(3.5, mine.sample(3.5), mine, F.Memory(), succ, lost_leader, [dead_f1], solve, me="f2",
                               solve_lead=solve_lead)
    assert f2_leads.action is F.Action.SUCCEED and f2_leads.acting_leader == "f2"
    # at the goal the successor applies the leader's goal braking to the reference
    t = 19.6
    end = F.follower_step(t, lead_plan.sample(t), mine, out.memory, succ, lost_leader, [f2], solve, me="f1",
                          solve_lead=solve_lead)
    assert np.linalg.norm(end.lead_plan.sample(t + 30).vel_ned_mps) < 1e-9
    assert np.linalg.norm(end.lead_plan.sample(t + 30).pos_ned_m - np.array(succ.goal_ned_m)) <= 0.5


def test_every_other_vehicle_brings_its_downwash_columns_which_move_with_its_plan():
    from companion.core.follower import FollowerSettings, _objects_at

    cfg = F.StepConfig((30, 0, -5), 0.5, lost=F.LostLimits(ground_z_ned_m=0.0))
    plan = _cruise()   # 1 m/s north
    moving = F.PeerView("f2", None, 0.1, plan, 0.1)
    stopped = F.PeerView("f3", np.array([5.0, 2.0, -5.0]), 0.1, None, None, planning=False)
    obs = F.peer_obstacles([moving, stopped], 2.0, cfg)
    assert len(obs.plans) == 1 and len(obs.stopped_ned_m) == 1 and not obs.regions
    below, above, still = sorted(obs.columns, key=lambda b: (b.moving is False, -b.hi_ned_m[2]))
    z = plan.sample(2.0).pos_ned_m[2]
    dw = cfg.downwash
    assert below.moving and below.lo_ned_m[2] == pytest.approx(z + dw.top_m)   # starts top_m under it ...
    assert below.hi_ned_m[2] == pytest.approx(min(z + dw.depth_m, 0.0))        # ... to depth_m or the ground
    assert above.hi_ned_m[2] == pytest.approx(z - dw.top_m) and above.lo_ned_m[2] == pytest.approx(z - dw.depth_m)
    # it moves with the plan: 3 s later it is 3 m further north
    assert np.allclose(below.centers_at([5.0])[0] - below.center, plan.sample(5.0).pos_ned_m - plan.sample(2.0).pos_ned_m)
    # a stopped vehicle's columns: one box from depth_m over to depth_m under its centre
    assert not still.moving and still.lo_ned_m == (5.0, 2.0, -8.0) and still.hi_ned_m == (5.0, 2.0, -2.0)
    assert obs.boxes == obs.regions + obs.columns
    # the MPC sees a point under the hovering vehicle as inside (clearance < 0), one 1.5 m beside it as clear
    s = FollowerSettings(radius_m=0.35, neighbour_radius_m=0.35)
    objs = _objects_at(np.array([2.0]), (), (), (), s, regions=(still,))
    assert objs.clearance(np.array([[5.0, 2.0, -3.0]]))[0, 0] < 0
    assert objs.clearance(np.array([[5.0, 3.5, -3.0]]))[0, 0] == pytest.approx(1.5 - 0.7)
    off = F.peer_obstacles([moving], 2.0, F.StepConfig((30, 0, -5), 0.5, downwash=F.Downwash(depth_m=0.0)))
    assert off.columns == ()


def test_a_successor_whose_lost_leader_was_hovering_short_of_the_goal_leads_on_to_the_goal():
    """The lost leader's last plan was a stop-and-hover 14 m short of the goal (its solves were failing
    when it died): the successor does not stop there (above where the dead leader lands) but leads on to
    the goal round the static boxes, its reference still starting at the formation start."""
    from companion.core.history import History
    from companion.core.obstacles import Box

    succ = F.StepConfig((20.0, 0.0, -2.5), 0.5, succession=("f1",))
    h = History(_cruise())
    h.adopt(4.0, Trajectory.stop_from_state(_cruise().sample(4.0), F.HOVER_S))
    hovering = h.composite()          # stops near x = 4.25 m
    lost = F.PeerView("leader", hovering.sample(6.0).pos_ned_m, 2.0, hovering, 2.0, alive=False, is_leader=True)
    wall = Box((10.0, -1.0, -6.0), (11.0, 1.0, 0.0), "wall")   # across the straight line to the goal
    got = {}

    def solve_lead(ref, obs, prev):
        got["ref"] = ref
        return Res(SolveStatus.OK, ref)

    mine = _cruise(t0=1.0, x0=-2.0)
    out = F.follower_step(8.0, mine.sample(8.0), mine, F.Memory(last_good_t_s=7.5), succ, lost, [],
                          lambda *a: Res(SolveStatus.OK, mine), me="f1", solve_lead=solve_lead, boxes=(wall,))
    ref = out.lead_plan
    assert out.action is F.Action.SUCCEED and ref is got["ref"]
    assert ref.t0_s == hovering.t0_s                              # the others' slots see the path behind
    ts = np.arange(8.0, 80.0, 0.1)
    pos = ref.sample_many(ts)[0]
    assert np.min(wall.distance(pos)) >= succ.recover_clearance_m - 1e-6   # round the wall
    assert np.linalg.norm(pos[-1] - np.array(succ.goal_ned_m)) <= 0.5     # and on to the goal
    # from then on the reference is kept (not extended again) and braked at the goal
    t_end = float(ts[np.argmax(np.linalg.norm(pos - np.array(succ.goal_ned_m), axis=1) <= 0.5)])
    end = F.follower_step(t_end, ref.sample(t_end), mine, out.memory, succ, lost, [], lambda *a: Res(SolveStatus.OK, mine),
                          me="f1", solve_lead=solve_lead, boxes=(wall,))
    assert np.linalg.norm(end.lead_plan.sample(t_end + 30).pos_ned_m - np.array(succ.goal_ned_m)) <= 0.5


def test_the_mpc_sees_a_moving_vehicles_columns_where_its_plan_puts_them_at_every_sample_time():
    """``_objects_at`` samples a peer's plan once for the peer and its columns: the columns' centres are the
    ones ``centers_at`` gives, sample for sample (the same numbers, not just close ones)."""
    from companion.core.follower import FollowerSettings, _objects_at

    cfg = F.StepConfig((30, 0, -5), 0.5, lost=F.LostLimits(ground_z_ned_m=0.0))
    plan = Trajectory(0.0, (0.0, 0.0, -5.0), 0.0, [Element(1.0, 0.0, 0.3, 3.0), Element(1.5, 0.2, 0.0, 3.0)])
    obs = F.peer_obstacles([F.PeerView("f2", None, 0.1, plan, 0.1)], 2.0, cfg)
    assert len(obs.columns) == 2 and all(b.moving for b in obs.columns)
    ts = np.linspace(2.0, 6.0, 41)
    objs = _objects_at(ts, (), obs.plans, (), FollowerSettings(), regions=obs.boxes)
    assert np.array_equal(objs.centres[0], plan.sample_many(ts)[0])
    for k, b in enumerate(obs.boxes, 1):
        assert np.array_equal(objs.centres[k], b.centers_at(ts))
        assert np.array_equal(b.centers_from(plan.sample_many(ts)[0]), b.centers_at(ts))


def test_a_successor_stuck_beside_its_reference_flies_the_way_back_to_it():
    """The successor went round a lost leader's region that covered the goal and hovers 3 m beside its
    reference (it cannot fly sideways; its MPC settles there). After ``stuck_s`` without progress it flies
    the visibility-graph recovery reference to the reference's position, as a stuck follower does."""
    succ = F.StepConfig((20.0, 0.0, -2.5), 0.5, succession=("f1",))
    at_goal = Trajectory.stop_from_state(_cruise(x0=19.0).sample(0.0), F.HOVER_S)   # the reference: a hover
    lost = F.PeerView("leader", np.array([19.0, 0.0, -2.5]), 30.0, at_goal, 30.0, alive=False, is_leader=True)
    beside = Trajectory(0.0, np.array([19.0, 3.0, -2.5]), 0.0, [Element(0.0, 0.0, 0.0, 100.0)])
    refs = []

    def solve_lead(ref, obs, prev):
        refs.append(ref)
        return Res(SolveStatus.OK, beside)

    mem = F.Memory(last_good_t_s=39.5)
    for k in range(12):
        t = 40.0 + 0.5 * k
        out = F.follower_step(t, beside.sample(t), beside, mem, succ, lost, [], lambda *a: Res(SolveStatus.OK, beside),
                              me="f1", solve_lead=solve_lead)
        mem = out.memory
        assert out.action is F.Action.SUCCEED and out.acting_leader == "f1"
    ts = [40.0 + 0.5 * k for k in range(12)]
    gap = [float(np.linalg.norm(r.sample(t).pos_ned_m - beside.sample(t).pos_ned_m)) for r, t in zip(refs, ts)]
    assert all(g > 2.5 for g in gap[:8])             # tracking its reference (3 m away) while not yet stuck
    assert mem.recovery is not None and refs[-1] is mem.recovery and gap[-1] < 0.5   # then the way back
    end = mem.recovery.sample(mem.recovery.t_end_s).pos_ned_m
    assert np.linalg.norm(end - mem.reference.sample(mem.recovery.t_end_s).pos_ned_m) < 0.05   # to the reference


@pytest.mark.parametrize("t_step", [19.3, 19.45, 19.6, 19.7])
def test_the_goal_brake_stops_at_the_goal_wherever_the_step_found_the_stopping_point(t_step):
    # 1 m/s straight at the goal (20 m): a step every 0.5 s sees the stopping point enter the 0.5 m zone
    # anywhere up to 0.5 m short; braking at once stopped there, the goal brake flies on to the goal
    cur = _cruise()
    st = cur.sample(t_step)
    now = Trajectory.stop_from_state(st, 10.0, cur.limits).sample(t_step + 30.0).pos_ned_m
    out = F.leader_step(t_step, st, cur, F.Memory(last_good_t_s=0.0), CFG, lambda: pytest.fail("solved"))
    assert out.action is F.Action.BRAKE_AT_GOAL
    stop = out.plan.sample(t_step + 30.0)
    assert np.linalg.norm(stop.vel_ned_mps) < 1e-6
    assert np.linalg.norm(stop.pos_ned_m - np.array(CFG.goal_ned_m)) < 0.03      # at the goal, not short
    assert np.linalg.norm(now - np.array(CFG.goal_ned_m)) > 0.04                 # braking at once: short
    # it flies the plan being flown until it brakes: the same positions up to the brake
    for t in np.arange(t_step, 19.74, 0.01):      # (braking from 19.75 s stops at 20 m)
        assert np.allclose(out.plan.sample(t).pos_ned_m, cur.sample(t).pos_ned_m, atol=1e-9)


def test_the_goal_brake_off_the_plan_brakes_at_once():
    cur = _cruise()
    st = cur.sample(19.6)
    off = F.TrajState(st.t_s, st.pos_ned_m + np.array([0.0, 0.3, 0.0]), st.vel_ned_mps, st.acc_ned_mps2,
                      st.yaw_rad, st.yaw_rate_radps)
    b = F.goal_brake(19.6, off, cur, CFG.goal_ned_m)
    now = Trajectory.stop_from_state(off, 10.0, cur.limits)
    assert np.allclose(b.sample(19.6 + 30.0).pos_ned_m, now.sample(19.6 + 30.0).pos_ned_m)


@pytest.mark.parametrize("phase_s", [0.0, 0.1, 0.2, 0.3, 0.4])
@pytest.mark.parametrize("v_mps", [1.0, 1.5, 2.0])
def test_a_leader_stepping_every_half_second_stops_at_the_goal_whatever_the_step_phase(phase_s, v_mps):
    # at 2 m/s the stopping point moves 1 m per step, as far as the 0.5 m zone is wide: a step that
    # waited for the stopping point to be inside could find it past the goal; the goal brake does not wait
    cur = _cruise(v=v_mps, dur=40.0)
    mem = F.Memory(last_good_t_s=0.0)
    t = 1.0 + phase_s
    while True:
        out = F.leader_step(t, cur.sample(t), cur, mem, CFG, lambda: Res(SolveStatus.OK, cur.shifted_tail(t)))
        if out.action is F.Action.BRAKE_AT_GOAL:
            break
        assert out.action is F.Action.REPLAN and t < 30.0
        mem = out.memory
        t += 0.5
    stop = out.plan.sample(t + 30.0)
    assert np.linalg.norm(stop.vel_ned_mps) < 1e-6
    assert np.linalg.norm(stop.pos_ned_m - np.array(CFG.goal_ned_m)) < 0.05
