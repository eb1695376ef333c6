"""A follower that finds itself inside a lost peer's region (or its downwash column) leaves it.

Regions grow, so a follower flying its slot beside a peer that goes silent can be inside the region the
moment it appears (the reliability rows ``mavlink_blackout_5s`` / ``multi_host_autopilot_link_cut``:
f3 beside a blacked-out f1). The check then asks no plan to go deeper than now, or than braking at once
would take it into what it is already inside of (its speed towards it cannot be undone faster), and the
MPC's fallback tries a way out before braking to a hover there.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.core import formation as F
from companion.core.elements import Element, Trajectory, TrajState
from companion.core.follower import FollowerMPC, FollowerSettings, Slot, _objects_at, slot_target
from companion.core.history import History
from companion.core.lost import LossAction, LossBehaviour, LostLimits, PeerMode
from companion.core.results import SolveStatus

# the leader_avoidance scenario's follower settings (f3 1 m above and 2 m beside f1 in its slot)
S = FollowerSettings(n_elements=5, radius_m=0.35, neighbour_radius_m=0.35, r_a_m=0.25, r_s_m=0.9,
                     r_fd_max_m=2.5, v_tau_max_mps=2.0)
V = 1.4
LEADER = Trajectory(0.0, (0.0, 0.0, -2.5), 0.0, [Element(V, 0.0, 0.0, 60.0)])
F1_PLAN = Trajectory(0.0, (-2.0, -2.0, -2.5), 0.0, [Element(V, 0.0, 0.0, 60.0)])   # f1's slot, 2 m west
T_SEEN = 6.0
CFG = F.StepConfig((100.0, 0.0, -2.5), 0.5, lost=LostLimits(v_xy_max_mps=3.0))
SLOT = Slot(3.5, 0.0, 1.0)


def _f1(t_s: float) -> F.PeerView:
    """f1 silent since T_SEEN (its MAVLink link blacked out: its companion still alive, its state stale)."""
    seen = F1_PLAN.sample(T_SEEN)
    return F.PeerView("f1", seen.pos_ned_m, t_s - T_SEEN, F1_PLAN, 0.01, mode=PeerMode.OFFBOARD,
                      loss=LossBehaviour(LossAction.LAND), vel_ned_mps=seen.vel_ned_mps)


def _state(t_s: float, yaw: float) -> TrajState:
    """f3 in its slot, heading ``yaw`` (negative: drifting west, into f1's region)."""
    tgt = slot_target(LEADER, SLOT, t_s)
    return TrajState(t_s, tgt.pos_ned_m, np.array([V * math.cos(yaw), V * math.sin(yaw), 0.0]), np.zeros(3), yaw, 0.0)


def _clearance_to(boxes, pos) -> float:
    return float(_objects_at(np.array([0.0]), (), (), (), S, regions=boxes).clearance(np.asarray(pos)[None, :]).min())


@pytest.fixture(scope="module")
def mpc():
    return FollowerMPC(S, SLOT, [])


@pytest.mark.parametrize("yaw", [-0.26, -0.8])
def test_a_follower_inside_a_growing_lost_region_flies_out_of_it_and_never_lands(mpc, yaw):
    t = T_SEEN + 1.1   # f1 first seen stale: its whole region appears at once, over f3's margin
    st = _state(t, yaw)
    boxes = F.peer_obstacles([_f1(t)], t, CFG).boxes
    r0 = _clearance_to(boxes, st.pos_ned_m)
    assert r0 < S.r_a_m   # the situation of the flights: f3 already inside (region or column)
    cur = Trajectory(t, st.pos_ned_m, yaw, [Element(V, 0.0, 0.0, 5.0)])
    mem = F.Memory(last_good_t_s=t)
    lead = F.PeerView("leader", None, 0.0, LEADER, 0.0, is_leader=True)
    seen = []
    for _ in range(10):
        st = cur.sample(t)
        out = F.follower_step(t, st, cur, mem, CFG, dataclasses.replace(lead, pos_ned_m=LEADER.sample(t).pos_ned_m),
                              [_f1(t)], lambda lp, obs, prev: mpc.solve(t, st, lp, obs.plans, obs.stopped_ned_m, prev,
                                                                        regions=obs.boxes))
        assert out.action in (F.Action.REPLAN, F.Action.TAIL), out.reason   # never hover or land inside it
        assert out.plan is not None and out.result.status.usable, out.result.message
        seen.append(_clearance_to(out.obstacles.boxes, st.pos_ned_m))
        mem = out.memory
        h = History(cur)
        h.adopt(t, out.plan)
        cur = h.composite()
        t += 0.5
    # at worst it loses what braking at once would (its speed towards the region), then it is out
    stop = mpc._stop_plan(T_SEEN + 1.1, _state(T_SEEN + 1.1, yaw))
    braked = min(_clearance_to(boxes, p) for p in stop.sample_many(np.linspace(stop.t0_s, stop.t0_s + 2.5, 51))[0])
    assert min(seen) >= min(r0, braked) - 0.05
    assert seen[-1] >= S.r_a_m and max(seen[:6]) >= S.r_a_m   # out within 3 s


def test_a_plan_going_deeper_into_the_region_is_refused_and_braking_is_the_floor(mpc):
    t = T_SEEN + 1.6
    st = _state(t, -0.26)
    boxes = F.peer_obstacles([_f1(t)], t, CFG).boxes

    def objs_fn(ts):
        return _objects_at(np.asarray(ts, float), (), (), (), S, regions=boxes)

    mpc._traj_memo = {}
    req = mpc.required_clearance(t, st, objs_fn)
    r_now = _clearance_to(boxes, st.pos_ned_m)
    stop = mpc._stop_plan(t, st)
    ok, r_stop, _ = mpc.check(stop, objs_fn, t, req)
    assert ok and r_stop < r_now            # braking goes a little deeper (it drifts west) and is the floor
    assert np.all(req <= min(S.r_a_m, r_now) + 1e-12) and np.all(req >= r_stop - 1e-9)
    # holding its heading west-north-west takes it deeper than braking would: refused
    deeper = Trajectory(t, st.pos_ned_m, st.yaw_rad, [Element(V, 0.0, 0.0, 0.5)] * 5, V, 0.0, S.limits)
    ok, r_deep, why = mpc.check(deeper, objs_fn, t, req)
    assert not ok and r_deep < r_stop - 0.01 and "required" in why
    # turning west into it: refused too
    into = Trajectory(t, st.pos_ned_m, st.yaw_rad, [Element(V, 0.0, -1.0, 0.5)] * 5, V, 0.0, S.limits)
    assert not mpc.check(into, objs_fn, t, req)[0]
    # turning east, out of it: accepted
    out = Trajectory(t, st.pos_ned_m, st.yaw_rad, [Element(V, 0.0, 1.0, 0.5)] + [Element(V, 0.0, 0.0, 0.5)] * 4,
                     V, 0.0, S.limits)
    assert mpc.check(out, objs_fn, t, req)[0]


def test_clear_of_everything_the_requirement_is_r_a_and_braking_earns_no_allowance(mpc):
    t = T_SEEN + 1.6
    far = TrajState(t, np.array([20.0, 20.0, -3.5]), np.array([V, 0.0, 0.0]), np.zeros(3), 0.0, 0.0)
    boxes = F.peer_obstacles([_f1(t)], t, CFG).boxes

    def objs_fn(ts):
        return _objects_at(np.asarray(ts, float), (), (), (), S, regions=boxes)

    mpc._traj_memo = {}
    assert np.allclose(mpc.required_clearance(t, far, objs_fn), S.r_a_m)


def _failed_solve_inside_region():
    """A solve that fails (no iterations allowed) from inside f1's lost region: (t, state, obstacles, result)."""
    broken = FollowerMPC(dataclasses.replace(S, max_iter=0), SLOT, [])
    t = T_SEEN + 1.6
    st = _state(t, -0.8)
    obs = F.peer_obstacles([_f1(t)], t, CFG)
    return t, st, obs, broken.solve(t, st, LEADER, obs.plans, obs.stopped_ned_m, None, regions=obs.boxes)


def test_when_the_mpc_fails_inside_a_region_its_fallback_is_a_checked_way_out(mpc):
    t, st, obs, res = _failed_solve_inside_region()
    assert res.status is SolveStatus.FALLBACK and "escape" in res.message
    end = res.trajectory.sample(res.trajectory.t_end_s).pos_ned_m
    assert _clearance_to(obs.boxes, end) > _clearance_to(obs.boxes, st.pos_ned_m) + 0.5   # it leaves
    assert np.all(np.isfinite(res.trajectory.sample_many(np.linspace(t, t + 2.5, 11))[0]))
    # the formation step flies it as the failed solve's checked fallback (reported as a way out)
    out = F._after_solve(t, st, res.trajectory, F.Memory(last_good_t_s=t), res, True, CFG, None, "mpc")
    assert out.action is F.Action.TAIL and out.plan is res.trajectory and "way out" in out.reason


def test_while_solves_go_on_failing_inside_a_region_the_ladder_flies_the_way_out_instead_of_hovering(mpc):
    t, st, obs, res = _failed_solve_inside_region()
    late = F.Memory(last_good_t_s=t - CFG.tail_max_s - 1.0)           # the hover stage of the ladder
    out = F._after_solve(t, st, res.trajectory, late, res, True, CFG, None, "mpc")
    assert out.action is F.Action.HOVER and out.plan is res.trajectory and "way out" in out.reason
    # ... and instead of landing into the region (where the lost vehicle may be landing) for escape_max_s
    escaping = F.Memory(last_good_t_s=t - CFG.tail_max_s - CFG.hover_s - 1.0)
    out = F._after_solve(t, st, res.trajectory, escaping, res, True, CFG, None, "mpc")
    assert out.action is F.Action.HOVER and out.plan is res.trajectory and "not landing in it" in out.reason
    # ... then the ladder lands (it stays bounded)
    done = F.Memory(last_good_t_s=t - CFG.tail_max_s - CFG.hover_s - CFG.escape_max_s - 1.0)
    assert F._after_solve(t, st, res.trajectory, done, res, True, CFG, None, "mpc").action is F.Action.LAND
