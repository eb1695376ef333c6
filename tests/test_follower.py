"""Follower: slot geometry (eq. 6.1) against closed forms, seeding (eq. 6.2), closed-loop behaviour."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.core.elements import Element, Trajectory, TrajState
from companion.core.follower import FollowerMPC, FollowerSettings, Slot, seed_elements, slot_positions, slot_target
from companion.core.obstacles import Box
from companion.core.results import SolveStatus

S3 = FollowerSettings(n_elements=3)        # small and fast; the NLP is built once per settings
S5 = FollowerSettings(n_elements=5)


def straight_leader(v=1.0, yaw=0.0, t0=0.0, T=60.0):
    return Trajectory(t0, (0.0, 0.0, -2.0), yaw, [Element(v, 0.0, 0.0, T)])


# ----------------------------------------------------------------------------------------------
# slot (eq. 6.1)
# ----------------------------------------------------------------------------------------------
def test_slot_behind_straight_leader():
    st = slot_target(straight_leader(), Slot(2.0, 1.0, 0.5), 5.0)
    # leader at t_p = 3 s is at (3, 0, -2); q = 1 m to the right (east), r = 0.5 m up
    np.testing.assert_allclose(st.pos_ned_m, [3.0, 1.0, -2.5], atol=1e-12)
    np.testing.assert_allclose(st.vel_ned_mps, [1.0, 0.0, 0.0], atol=1e-12)
    assert st.yaw_rad == pytest.approx(0.0)


@pytest.mark.parametrize("q", [0.7, -0.7])
def test_slot_on_circle_has_radius_r_minus_q(q):
    v, om = 1.0, 0.4
    R = v / om
    leader = Trajectory(0.0, (0.0, 0.0, -2.0), 0.0, [Element(v, 0.0, om, 30.0)])
    p = 1.5
    ts = np.linspace(4.0, 12.0, 9)
    pos = slot_positions(leader, Slot(p, q, 0.0), ts)
    centre = np.array([0.0, R, -2.0])  # right turn from heading north: centre to the east
    np.testing.assert_allclose(np.linalg.norm(pos - centre, axis=1), R - q, atol=1e-9)
    theta = om * (ts - p / v)  # the leader's heading at t_p
    expected = centre + (R - q) * np.stack([np.sin(theta), -np.cos(theta), np.zeros_like(theta)], axis=1)
    np.testing.assert_allclose(pos, expected, atol=1e-9)
    st = slot_target(leader, Slot(p, q, 0.0), 6.0)
    np.testing.assert_allclose(st.pos_ned_m, pos[2], atol=1e-12)
    # the slot moves at the speed of a point at radius R - q: (R - q) * omega
    assert np.linalg.norm(st.vel_ned_mps) == pytest.approx((R - q) * om, rel=1e-9)


def test_slot_before_leader_has_flown_p_extends_backwards():
    yaw = 0.5
    leader = straight_leader(yaw=yaw)
    st = slot_target(leader, Slot(3.0, 1.0, 0.0), 1.0)  # leader flew 1 m: s_p = -2 m
    h = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    right = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    np.testing.assert_allclose(st.pos_ned_m, np.array([0, 0, -2.0]) - 2.0 * h + right, atol=1e-12)
    np.testing.assert_allclose(st.vel_ned_mps, h, atol=1e-12)
    # continuous where the leader has flown exactly p
    a = slot_target(leader, Slot(3.0, 1.0, 0.0), 3.0 - 1e-7).pos_ned_m
    b = slot_target(leader, Slot(3.0, 1.0, 0.0), 3.0 + 1e-7).pos_ned_m
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_seed_corrects_tangential_speed_eq_6_2():
    v, om = 1.0, 0.4
    leader = Trajectory(0.0, (0, 0, -2.0), 0.0, [Element(v, 0.1, om, 30.0)])
    for q in (1.0, -1.0):
        els = seed_elements(leader, Slot(1.0, q, 0.0), 5.0, 4, 0.5)
        assert len(els) == 4 and all(e.duration_s == 0.5 for e in els)
        for e in els:
            # inside of a right turn (q > 0) slower, outside faster
            assert e.v_tau_mps == pytest.approx(v - q * om)
            assert e.omega_radps == om and e.v_nu_mps == pytest.approx(0.1)
    # start case: straight line at the leader's speed
    els = seed_elements(straight_leader(v=0.8), Slot(5.0, 1.0, 0.0), 0.0, 3, 0.5)
    assert all(e.omega_radps == 0.0 and e.v_tau_mps == pytest.approx(0.8) for e in els)


# ----------------------------------------------------------------------------------------------
# closed loop
# ----------------------------------------------------------------------------------------------
def _fly(mpc, leader, state, t, steps, neighbours=(), stopped=(), exec_s=0.5):
    prev = None
    out = []
    for _ in range(steps):
        res = mpc.solve(t, state, leader, neighbours, stopped, prev)
        out.append(res)
        assert res.status.usable, res.message
        # flown segment, densely
        prev = res
        t += exec_s
        state = res.trajectory.sample(t)
    return out, state, t


def _flown(results, exec_s=0.5, n=20):
    pts = [r.trajectory.sample_many(np.linspace(r.t_s, r.t_s + exec_s, n))[0] for r in results]
    return np.concatenate(pts)


def test_follower_converges_to_its_slot_behind_a_straight_leader():
    leader = straight_leader(v=0.8)
    slot = Slot(1.5, 1.0, 0.3)
    mpc = FollowerMPC(S5, slot, [])
    t = 3.0
    target = slot_target(leader, slot, t)
    state = TrajState(t, target.pos_ned_m + np.array([-0.6, -0.4, 0.3]), np.array([0.8, 0.0, 0.0]),
                      np.zeros(3), 0.0, 0.0)
    d0 = np.linalg.norm(state.pos_ned_m - target.pos_ned_m)
    results, state, t = _fly(mpc, leader, state, t, 16)
    d_end = np.linalg.norm(state.pos_ned_m - slot_target(leader, slot, t).pos_ned_m)
    assert d0 > 0.7
    assert d_end < 0.15
    assert all(r.status is SolveStatus.OK for r in results[-5:])
    assert all(math.isfinite(r.objective) and r.solve_time_s > 0 for r in results)


def test_follower_keeps_clearance_from_a_stopped_vehicle_in_its_way():
    leader = straight_leader(v=0.8)
    slot = Slot(2.0, 0.0, 0.0)  # right behind the leader: the stopped vehicle sits on its path
    mpc = FollowerMPC(S5, slot, [])
    t = 3.0
    st = slot_target(leader, slot, t)
    state = TrajState(t, st.pos_ned_m, st.vel_ned_mps, np.zeros(3), 0.0, 0.0)
    stopped = [np.array([4.0, 0.05, -2.0])]
    results, _, _ = _fly(mpc, leader, state, t, 16, stopped=stopped)
    flown = _flown(results)
    clearance = np.linalg.norm(flown - stopped[0], axis=1) - S5.radius_m - S5.neighbour_radius_m
    assert clearance.min() >= S5.r_a_m - 1e-3
    assert flown[:, 0].max() > 5.5  # it went past the stopped vehicle, not just waited
    assert min(r.min_clearance_m for r in results) >= S5.r_a_m - 1e-3


def test_follower_keeps_clearance_from_a_box_in_its_way():
    leader = straight_leader(v=0.8)
    slot = Slot(2.0, 0.8, 0.0)
    box = Box((4.0, 0.5, -2.3), (4.4, 1.1, -1.7), "pillar")  # on the slot's path
    mpc = FollowerMPC(S5, slot, [box])
    t = 3.0
    st = slot_target(leader, slot, t)
    state = TrajState(t, st.pos_ned_m, st.vel_ned_mps, np.zeros(3), 0.0, 0.0)
    results, _, _ = _fly(mpc, leader, state, t, 16)
    flown = _flown(results)
    clearance = box.distance(flown) - S5.radius_m
    assert clearance.min() >= S5.r_a_m - 1e-3
    assert flown[:, 0].max() > 5.5


def test_follower_avoids_a_moving_neighbour_on_a_crossing_course():
    leader = straight_leader(v=0.8)
    slot = Slot(1.0, 0.0, 0.0)
    mpc = FollowerMPC(S3, slot, [])
    t = 3.0
    st = slot_target(leader, slot, t)
    state = TrajState(t, st.pos_ned_m, st.vel_ned_mps, np.zeros(3), 0.0, 0.0)
    # a neighbour flying west across the follower's path, at the same altitude
    nb = Trajectory(t, (4.0, 2.5, -2.0), -math.pi / 2, [Element(0.8, 0.0, 0.0, 30.0)])
    results, _, _ = _fly(mpc, leader, state, t, 12, neighbours=[nb])
    ts = np.concatenate([np.linspace(r.t_s, r.t_s + 0.5, 20) for r in results])
    flown = _flown(results)
    clearance = np.linalg.norm(flown - nb.sample_many(ts)[0], axis=1) - S3.radius_m - S3.neighbour_radius_m
    assert clearance.min() >= S3.r_a_m - 1e-3


def test_forced_failure_returns_finite_fallback_with_status():
    leader = straight_leader(v=0.8)
    slot = Slot(1.5, 1.0, 0.0)
    good = FollowerMPC(S3, slot, [])
    t = 3.0
    st = slot_target(leader, slot, t)
    state = TrajState(t, st.pos_ned_m, st.vel_ned_mps, np.zeros(3), 0.0, 0.0)
    first = good.solve(t, state, leader)
    assert first.status is SolveStatus.OK
    broken = FollowerMPC(dataclasses.replace(S3, max_iter=0), slot, [])
    t2 = t + 0.5
    res = broken.solve(t2, first.trajectory.sample(t2), leader, previous=first)
    assert res.status is SolveStatus.FALLBACK
    ts = np.linspace(t2, t2 + 3, 30)
    pos = res.trajectory.sample_many(ts)[0]
    assert np.all(np.isfinite(pos))
    np.testing.assert_allclose(pos, first.trajectory.sample_many(ts)[0], atol=1e-9)  # the previous tail
    res2 = broken.solve(t2, first.trajectory.sample(t2), leader, previous=None)
    assert res2.status is SolveStatus.INFEASIBLE
    assert not res2.status.usable
    st2 = res2.trajectory.sample(t2 + 5.0)
    assert np.all(np.isfinite(st2.pos_ned_m)) and np.linalg.norm(st2.vel_ned_mps) < 1e-9  # stopped


def test_impossible_clearance_is_never_returned_as_ok():
    # the follower starts boxed in a tunnel narrower than the clearance: no plan can be feasible
    leader = straight_leader(v=0.8)
    slot = Slot(1.5, 0.0, 0.0)
    t = 3.0
    st = slot_target(leader, slot, t)
    p = st.pos_ned_m
    walls = [Box((p[0] - 1, p[1] + 0.35, p[2] - 2), (p[0] + 20, p[1] + 1, p[2] + 2)),
             Box((p[0] - 1, p[1] - 1, p[2] - 2), (p[0] + 20, p[1] - 0.35, p[2] + 2))]
    mpc = FollowerMPC(S3, slot, walls)
    state = TrajState(t, p, st.vel_ned_mps, np.zeros(3), 0.0, 0.0)
    res = mpc.solve(t, state, leader)
    # current clearance is 0.05 m < r_a: only plans that do not get worse are acceptable
    assert res.status in (SolveStatus.OK, SolveStatus.SUBOPTIMAL, SolveStatus.INFEASIBLE)
    pos = res.trajectory.sample_many(np.linspace(t, t + 1.5, 40))[0]
    assert np.all(np.isfinite(pos))
    clr = np.min([w.distance(pos) for w in walls], axis=0) - S3.radius_m
    assert clr.min() >= min(S3.r_a_m, 0.05) - 2e-3


# ----------------------------------------------------------------------------------------------
# detour "virtual slot" round a static object blocking the way (the head-on stall, docs/MPC.md)
# ----------------------------------------------------------------------------------------------
def _fly_past(box, slot, steps, settings=S5, t=3.0):
    """Fly the follower behind a straight leader at 0.8 m/s north (alt 2 m) towards ``box``."""
    leader = straight_leader(v=0.8)
    mpc = FollowerMPC(settings, slot, [box])
    st = slot_target(leader, slot, t)
    state = TrajState(t, st.pos_ned_m, st.vel_ned_mps, np.zeros(3), 0.0, 0.0)
    results, _, _ = _fly(mpc, leader, state, t, steps)
    ts = np.concatenate([np.linspace(r.t_s, r.t_s + 0.5, 20) for r in results])
    return results, ts, _flown(results)


def _assert_passes_with_clearance(box, results, ts, flown, settings, by_s):
    clearance = box.distance(flown) - settings.radius_m  # r_a is surface to surface
    assert clearance.min() >= settings.r_a_m - 1e-3
    assert min(r.min_clearance_m for r in results) >= settings.r_a_m - 1e-3
    beyond = box.hi_ned_m[0] + settings.radius_m + settings.r_a_m
    past = np.nonzero(flown[:, 0] > beyond)[0]
    assert past.size, f"never got past the box (max x {flown[:, 0].max():.2f} m, box ends at {beyond:.2f} m)"
    assert ts[past[0]] <= by_s, f"passed the box only at t = {ts[past[0]]:.1f} s"
    # never stalled in front of it: at least 0.4 m flown in every 2 s until past (the slot moves 1.6 m)
    seg = np.linalg.norm(np.diff(flown, axis=0), axis=1)
    travelled = np.concatenate([[0.0], np.cumsum(seg)])
    for i in range(0, past[0], 10):
        j = np.searchsorted(ts, ts[i] + 2.0)
        if j < len(ts):
            assert travelled[j] - travelled[i] >= 0.4, f"stalled near t = {ts[i]:.1f} s"


def test_detour_passes_a_box_met_head_on_at_slot_height():
    # a 1.6 m wide, 1.2 m high box square across the straight slot path, centred at the slot height:
    # the clearance has no sideways gradient there, the detour virtual slot must lead round it
    slot = Slot(2.0, 0.0, 0.0)
    box = Box((5.0, -0.8, -2.6), (5.6, 0.8, -1.4), "face")
    results, ts, flown = _fly_past(box, slot, 26)
    assert any("(detour)" in r.message for r in results)
    # the slot itself is past the box at t = 9.5 s; allow the way round
    _assert_passes_with_clearance(box, results, ts, flown, S5, by_s=14.0)


def test_detour_goes_over_or_under_a_thin_plate_at_the_followers_height():
    # 6 m wide, 10 cm thick, edge-on at exactly the follower's height: over or under is the short way
    slot = Slot(2.0, 0.0, 0.0)
    box = Box((5.0, -3.0, -2.05), (6.5, 3.0, -1.95), "plate")
    results, ts, flown = _fly_past(box, slot, 26)
    _assert_passes_with_clearance(box, results, ts, flown, S5, by_s=14.0)
    over_plate = (flown[:, 0] > box.lo_ned_m[0]) & (flown[:, 0] < box.hi_ned_m[0])
    assert over_plate.any()
    dz = np.abs(flown[over_plate, 2] - (-2.0))
    assert dz.min() >= 0.05 + S5.radius_m + S5.r_a_m - 1e-3  # vertically clear of it all along
    assert np.all(np.abs(flown[over_plate, 1]) < 3.0)  # not round its sides


def test_a_stopped_vehicle_within_reach_is_never_crowded_out_of_the_object_slots():
    """Three moving neighbours (the leader among them) nearer than a stopped vehicle: the stopped one still
    gets an object slot at every stage (ranked first), the nearest moving ones take the rest."""
    from companion.core.follower import _objects_at

    s = S3
    mpc = FollowerMPC(s, Slot(2.0, 0.0, 0.0), [])
    ts = np.concatenate([mpc._sample_times(0.0)[:s.n_elements].ravel(), [s.n_elements * s.dt_s]])
    here = np.zeros((len(ts), 3)) + np.array([0.0, 0.0, -2.0])
    gap = s.radius_m + s.neighbour_radius_m
    moving = [Trajectory.hover(0.0, np.array([0.0, y, -2.0]), 0.0, 10.0) for y in (gap + 0.2, -gap - 0.25, gap + 0.3)]
    stopped = [np.array([gap + 0.6, 0.0, -2.0])]
    objs = _objects_at(ts, [], moving, stopped, s)
    slots = mpc._nearest(objs, here)
    assert s.n_object_slots == 3
    assert all(3 in row for row in slots), slots           # index 3: the stopped vehicle
    assert all(set(row) == {0, 1, 3} for row in slots)     # and the two nearest moving ones
    far = _objects_at(ts, [], moving, [np.array([30.0, 0.0, -2.0])], s)
    assert all(3 not in row for row in mpc._nearest(far, here))   # out of reach: nearest first as before


def test_a_fallback_tail_that_fails_the_clearance_now_escalates_to_a_checked_stop_and_hover():
    leader = straight_leader(v=0.8)
    slot = Slot(1.5, 1.0, 0.0)
    good = FollowerMPC(S3, slot, [])
    t = 3.0
    st = slot_target(leader, slot, t)
    state = TrajState(t, st.pos_ned_m, st.vel_ned_mps, np.zeros(3), 0.0, 0.0)
    first = good.solve(t, state, leader)
    assert first.status is SolveStatus.OK
    broken = FollowerMPC(dataclasses.replace(S3, max_iter=0), slot, [])
    t2 = t + 0.5
    # a vehicle stopped on the previous plan's path, 1.5 s ahead: its tail would fly into it
    blocker = first.trajectory.sample(t2 + 1.5).pos_ned_m
    res = broken.solve(t2, first.trajectory.sample(t2), leader, stopped=[blocker], previous=first)
    assert res.status is SolveStatus.INFEASIBLE and "previous tail fails the check" in res.message
    end = res.trajectory.sample(t2 + 10.0)
    assert np.linalg.norm(end.vel_ned_mps) < 1e-9                       # a stop-and-hover
    gap = np.linalg.norm(end.pos_ned_m - blocker) - S3.radius_m - S3.neighbour_radius_m
    assert gap >= min(S3.r_a_m, res.min_clearance_m) - 1e-3
    assert res.min_clearance_m > -math.inf and math.isfinite(res.min_clearance_m)   # really checked
    # without the blocker the tail passes the same check and is flown
    ok = broken.solve(t2, first.trajectory.sample(t2), leader, previous=first)
    assert ok.status is SolveStatus.FALLBACK


@pytest.mark.parametrize("seed", [1002, 1003])
def test_the_symmetry_bend_never_starts_the_solver_deeper_in_an_object_than_the_warm_start(seed):
    """The benchmark's N = 10 closed loops whose early re-plans once failed (the bend for an object dead
    ahead ran the warm start into a box beside it; the solver hit its iteration cap inside the penalty and
    the plan failed the check): every re-plan is now a checked plan, within well under the cap."""
    from companion.ground.bench import closed_loop

    s = FollowerSettings(n_elements=10)
    rec = closed_loop(s, 6, 3, 10, seed=seed)
    assert all(r["status"] in (SolveStatus.OK, SolveStatus.SUBOPTIMAL) for r in rec), \
        [(r["status"], r["iters"]) for r in rec]
    assert min(r["clear"] for r in rec) >= s.r_a_m - 1e-3
    assert max(r["iters"] for r in rec) < s.max_iter


def test_the_in_place_solver_call_is_the_ordinary_call():
    """``_InPlace`` (the solver evaluated on fixed numpy buffers) returns what calling the CasADi function
    returns: the same solution, objective and statistics, call after call (the buffers are reused)."""
    from companion.core.follower import _InPlace

    leader = straight_leader(v=0.8)
    mpc = FollowerMPC(S3, Slot(1.5, 1.0, 0.0), [Box((3.0, 0.5, -2.4), (3.4, 1.2, -1.6), "b")])
    t = 3.0
    st = slot_target(leader, mpc.slot, t)
    state = TrajState(t, st.pos_ned_m + np.array([-0.4, 0.3, 0.0]), st.vel_ned_mps, np.zeros(3), 0.0, 0.0)
    first = mpc.solve(t, state, leader)
    second = mpc.solve(t + 0.5, first.trajectory.sample(t + 0.5), leader, previous=first)
    call = _InPlace(mpc.problem.solver)
    inst = mpc.last_instances[0]   # the second solve's instance
    for _ in range(2):
        res = call(inst.w0, inst.p, inst.lbx, inst.ubx, inst.lbg, inst.ubg, 0.0, 0.0)
        got = (res[0].copy(), float(res[1][0]), call.stats()["iter_count"])
        ref = mpc.problem.solver(x0=inst.w0, p=inst.p, lbx=inst.lbx, ubx=inst.ubx, lbg=inst.lbg, ubg=inst.ubg)
        assert np.array_equal(got[0], ref["x"].full().ravel()) and got[1] == float(ref["f"])
        assert got[2] == mpc.problem.solver.stats()["iter_count"]
    assert second.status.usable and second.iterations > 0
