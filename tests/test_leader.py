"""Leader planner: Thales conversion, optimisation, receding horizon and its fallbacks."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core import leader as leader_mod
from companion.core.elements import Element, TrajState, Trajectory
from companion.core.frames import cfg_to_ned
from companion.core.leader import (LeaderPlanner, LeaderSettings, split_elements, thales_elements,
                              thales_turn)
from companion.core.obstacles import Box
from companion.core.results import SolveStatus

ST = LeaderSettings()
GOAL = cfg_to_ned([8.0, 0.0, 1.0])
START = cfg_to_ned([0.0, 0.0, 1.0])
WALL = Box.from_corners(cfg_to_ned([3, -1, 0]), cfg_to_ned([5, 1, 2.0]), "wall")


def _waypoint_times(els, path_len):
    """Times at which the Thales elements reach each waypoint: the end of each segment's pieces."""
    return np.cumsum([e.duration_s for e in els])


# ---------------------------------------------------------------------------------------------
# Thales construction
# ---------------------------------------------------------------------------------------------
def test_thales_straight_ahead_is_a_line():
    side, R, dpsi, straight = thales_turn([0, 0], 0.0, [5, 0], 1.0)
    assert side == 0 and dpsi == 0.0 and straight == pytest.approx(5.0)


@pytest.mark.parametrize("q,side", [((4.0, 3.0), 1), ((4.0, -3.0), -1), ((-3.0, 0.5), 1), ((0.0, -5.0), -1)],
                         ids=["ahead-right", "ahead-left", "behind", "hard-left"])
def test_thales_tangent_reaches_the_point(q, side):
    # Independent check: fly the arc then the straight with the closed-form Trajectory.
    r_t, v = 1.0, 1.0
    s, R, dpsi, straight = thales_turn([0, 0], 0.0, q, r_t)
    assert s == side and R == r_t
    els = (Element(v, 0.0, s * v / R, R * abs(dpsi) / v), Element(v, 0.0, 0.0, straight / v))
    tr = Trajectory(0.0, [0, 0, -1], 0.0, els)
    end = tr.sample(tr.t_end_s)
    np.testing.assert_allclose(end.pos_ned_m[:2], q, atol=1e-9)
    # the straight piece points at q: the heading equals the direction of the last piece
    t_arc = els[0].duration_s
    at_T = tr.sample(t_arc)
    direction = np.arctan2(q[1] - at_T.pos_ned_m[1], q[0] - at_T.pos_ned_m[0])
    assert math.remainder(at_T.yaw_rad - direction, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    # tangent: the centre-to-T radius is perpendicular to T->q
    centre = np.array([0.0, s * r_t])
    assert np.dot(at_T.pos_ned_m[:2] - centre, np.asarray(q) - at_T.pos_ned_m[:2]) == pytest.approx(0, abs=1e-9)


def test_thales_point_inside_turn_circle_uses_a_tighter_arc_through_it():
    s, R, dpsi, straight = thales_turn([0, 0], 0.0, [0.5, 0.5], 1.0)
    assert straight == 0.0 and R < 1.0 and s == 1
    tr = Trajectory(0.0, [0, 0, -1], 0.0, (Element(0.3, 0.0, 0.3 / R, R * abs(dpsi) / 0.3),))
    np.testing.assert_allclose(tr.sample(tr.t_end_s).pos_ned_m[:2], [0.5, 0.5], atol=1e-9)


def test_split_elements_keeps_totals():
    els = (Element(1.0, 0.2, 0.5, 3.7), Element(1.0, 0.0, 0.0, 0.4))
    out = split_elements(els, 1.0)
    assert len(out) == 5
    assert all(e.duration_s <= 1.0 + 1e-12 for e in out)
    assert sum(e.duration_s for e in out) == pytest.approx(4.1)


def test_thales_trajectory_passes_through_waypoints_with_the_right_heading():
    # Planar path, constant speed: no speed ramps, so exact (1e-6 m) in the closed-form model.
    st = LeaderSettings(r_t_m=0.8, v_cruise_mps=1.0, t_max_s=0.7)
    path = cfg_to_ned([[0, 0, 2], [4, 0, 2], [6, 3, 2], [2, 5, 2], [-1, 1, 2]])
    els = thales_elements(path, 0.0, st)
    assert all(e.duration_s <= st.t_max_s + 1e-12 for e in els)
    assert all(abs(e.omega_radps) <= st.omega_max_radps + 1e-12 for e in els)
    tr = Trajectory(0.0, path[0], 0.0, els, limits=st.limits)
    ts = np.linspace(0, tr.t_end_s, 20001)
    pos = tr.sample_many(ts)[0]
    for k, q in enumerate(path[1:], start=1):
        d = np.linalg.norm(pos - q, axis=1)
        i = int(np.argmin(d))
        assert d[i] < 2e-3, f"waypoint {k} missed by {d[i]:.4f} m"  # grid of 20001 samples
    # exact at the end and with the heading of the last straight segment
    end = tr.sample(tr.t_end_s)
    np.testing.assert_allclose(end.pos_ned_m, path[-1], atol=1e-6)
    seg = path[-1] - path[-2]
    # the last straight points from the tangent point to the goal: compare with the final velocity
    vel = end.vel_ned_mps[:2] / np.linalg.norm(end.vel_ned_mps[:2])
    st_T = tr.sample(tr.t_end_s - els[-1].duration_s)
    want = (path[-1][:2] - st_T.pos_ned_m[:2]) / np.linalg.norm(path[-1][:2] - st_T.pos_ned_m[:2])
    np.testing.assert_allclose(vel, want, atol=1e-6)
    assert np.dot(vel, seg[:2]) > 0


def test_thales_from_a_hover_reaches_cruise_first_so_the_ramp_shifts_nothing():
    # from rest the first speed ramp used to make the whole path lag by v^2 / (2 a) (~0.36 m at 1 m/s)
    st = LeaderSettings(r_t_m=0.8, v_cruise_mps=1.0)
    path = cfg_to_ned([[0, 0, 2], [6, 0, 2], [9, 4, 2], [14, 4, 2]])
    lag = Trajectory(0.0, path[0], 0.0, thales_elements(path, 0.0, st, 0.0), 0.0, 0.0, st.limits)
    assert np.linalg.norm(lag.sample(lag.t_end_s).pos_ned_m - path[-1]) > 0.2
    els = thales_elements(path, 0.0, st, 0.0, v0_tau_mps=0.0)
    assert els[0].omega_radps == 0.0 and els[0].v_tau_mps == st.v_cruise_mps
    tr = Trajectory(0.0, path[0], 0.0, els, 0.0, 0.0, st.limits)
    np.testing.assert_allclose(tr.sample(tr.t_end_s).pos_ned_m, path[-1], atol=1e-6)
    pos = tr.sample_many(np.linspace(0, tr.t_end_s, 20001))[0]
    for q in path[1:]:
        assert np.min(np.linalg.norm(pos - q, axis=1)) < 2e-3


def test_thales_climb_is_spread_over_the_segment():
    # The vertical speed accounts for the vertical ramp, so the altitudes are met (1 mm, sampling grid).
    st = LeaderSettings()
    path = cfg_to_ned([[0, 0, 1], [4, 0, 2], [8, 2, 1.5]])
    els = thales_elements(path, 0.0, st)
    assert all(abs(e.v_nu_mps) <= st.v_nu_max_mps + 1e-12 for e in els)
    tr = Trajectory(0.0, path[0], 0.0, els, limits=st.limits)
    pos = tr.sample_many(np.linspace(0, tr.t_end_s, 20001))[0]
    for q in path[1:]:
        assert np.min(np.linalg.norm(pos - q, axis=1)) < 1e-3
    # the climb-to-descent ramp after the top waypoint overshoots by about v^2 / (2 a) (~2 cm)
    assert np.all(-pos[:, 2] <= 2.0 + 0.03)


# ---------------------------------------------------------------------------------------------
# Planner
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def wall_plan():
    planner = LeaderPlanner(ST, [WALL])
    return planner, planner.initial_plan(0.0, START, 0.0, GOAL)


def _dense_clearance(traj, boxes):
    ts = np.linspace(traj.t0_s, traj.t_end_s, 4000)
    pos = traj.sample_many(ts)[0]
    return min(float(np.min(b.distance(pos))) for b in boxes), pos


def test_initial_plan_keeps_clearance_and_reaches_goal(wall_plan):
    planner, res = wall_plan
    assert res.status is SolveStatus.OK, res.message
    assert res.path_ned_m.shape[1] == 3 and len(res.path_ned_m) >= 3
    assert res.initial_trajectory is not None
    clear, pos = _dense_clearance(res.trajectory, [WALL])
    assert clear >= ST.r_a_m - 1e-6
    assert res.min_clearance_m == pytest.approx(clear, abs=0.02)
    end = res.trajectory.sample(res.trajectory.t_end_s).pos_ned_m
    assert np.linalg.norm(end - GOAL) <= ST.r_goal_max_m + 1e-6
    assert np.all(-pos[:, 2] >= ST.alt_min_m - 0.03)
    # the optimisation shortened the flight compared with the Thales trajectory
    assert res.trajectory.duration_s < res.initial_trajectory.duration_s


def test_unknown_obstacles_are_not_planned_around():
    hidden = Box(WALL.lo_ned_m, WALL.hi_ned_m, "hidden", known_to_leader=False)
    planner = LeaderPlanner(ST, [hidden])
    assert planner.boxes == ()
    res = planner.initial_plan(0.0, START, 0.0, GOAL)
    assert res.status.usable
    assert len(res.path_ned_m) == 2  # straight through


def test_enclosed_goal_is_no_path():
    t = 0.2
    room = [Box((6, -2, -3), (10, 2, -3 + t)), Box((6, -2, 1 - t), (10, 2, 1)),
            Box((6, -2, -3), (6 + t, 2, 1)), Box((10 - t, -2, -3), (10, 2, 1)),
            Box((6, -2, -3), (10, -2 + t, 1)), Box((6, 2 - t, -3), (10, 2, 1))]
    planner = LeaderPlanner(LeaderSettings(r_f_m=0.3, alt_min_m=-5.0), room)
    res = planner.initial_plan(0.0, START, 0.0, np.array([8.0, 0.0, -1.0]))
    assert res.status is SolveStatus.NO_PATH and not res.status.usable
    assert res.trajectory is None and res.message


def _perturbed(traj, t, dp=(0.05, -0.04, 0.03), dyaw=0.03):
    s = traj.sample(t)
    return TrajState(t, s.pos_ned_m + np.asarray(dp), s.vel_ned_mps, s.acc_ned_mps2, s.yaw_rad + dyaw,
                     s.yaw_rate_radps)


def test_replan_from_perturbed_state_is_usable(wall_plan):
    planner, res = wall_plan
    prev = res.trajectory
    statuses = []
    for k in range(6):
        t = 0.6 * (k + 1)
        state = _perturbed(prev, t)
        rr = planner.replan(t, state, prev, GOAL)
        statuses.append(rr.status)
        assert rr.status.usable, rr.message
        tr = rr.trajectory
        assert tr.t0_s == pytest.approx(t)
        if rr.status is not SolveStatus.FALLBACK:
            np.testing.assert_allclose(tr.pos0_ned_m, state.pos_ned_m)
        clear, _ = _dense_clearance(tr, [WALL])
        assert clear >= ST.r_a_m - 1e-3
        end = tr.sample(tr.t_end_s).pos_ned_m
        assert np.linalg.norm(end - GOAL) <= ST.r_goal_max_m + 2e-3
        prev = tr
    assert statuses.count(SolveStatus.FALLBACK) <= 1


@pytest.mark.parametrize("solver", ["sqp", "ipopt", "slsqp"])
def test_every_solver_rejoins_the_kept_remainder_exactly(wall_plan, solver):
    # the default SQP, IPOPT and the benchmark's SLSQP baseline solve the same problem: from a perturbed
    # state the near part is re-optimised, meets the kept remainder exactly, and the plan's end stays put
    planner, res = wall_plan
    prev = res.trajectory
    end0 = prev.sample(prev.t_end_s).pos_ned_m
    for k in range(3):
        t = 0.6 * (k + 1)
        rr = planner.replan(t, _perturbed(prev, t), prev, GOAL, solver=solver)
        assert rr.status in (SolveStatus.OK, SolveStatus.SUBOPTIMAL), rr.message
        assert math.isfinite(rr.objective) and rr.iterations > 0
        tr = rr.trajectory
        assert np.linalg.norm(tr.sample(tr.t_end_s).pos_ned_m - end0) <= ST.end_drift_tol_m * (k + 1)
        clear, _ = _dense_clearance(tr, [WALL])
        assert clear >= ST.r_a_m - 1e-3
        prev = tr


def test_forced_solver_failure_gives_finite_fallback(wall_plan, monkeypatch):
    planner, res = wall_plan

    def broken(self, w0, p, *a, **k):
        return np.full_like(w0, np.nan), False, 3, float("nan"), "forced failure"

    monkeypatch.setattr(leader_mod._LeaderNlp, "solve", broken)
    t = 1.0
    rr = planner.replan(t, _perturbed(res.trajectory, t), res.trajectory, GOAL)
    assert rr.status is SolveStatus.FALLBACK and rr.status.usable
    pos = rr.trajectory.sample_many(np.linspace(t, rr.trajectory.t_end_s, 500))[0]
    assert np.all(np.isfinite(pos))
    # the fallback is the previous plan's tail: it flies exactly the same path
    np.testing.assert_allclose(pos, res.trajectory.sample_many(np.linspace(t, res.trajectory.t_end_s, 500))[0],
                               atol=1e-9)


def test_solver_exception_gives_fallback(wall_plan, monkeypatch):
    planner, res = wall_plan

    def boom(self, *a, **k):
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(leader_mod._LeaderNlp, "solve", boom)
    rr = planner.replan(1.0, res.trajectory.sample(1.0), res.trajectory, GOAL)
    assert rr.status is SolveStatus.FALLBACK and "crashed" in rr.message


def test_arriving_holds_at_the_goal(wall_plan):
    planner, res = wall_plan
    t = res.trajectory.t_end_s - 0.1
    rr = planner.replan(t, res.trajectory.sample(t), res.trajectory, GOAL)
    assert rr.status.usable
    end = rr.trajectory.sample(rr.trajectory.t_end_s)
    assert np.linalg.norm(end.vel_ned_mps) < 1e-6


def test_settings_are_validated():
    with pytest.raises(ValueError, match="r_s_m"):
        LeaderSettings(r_a_m=1.0, r_s_m=0.5)
    with pytest.raises(ValueError, match="solver"):
        LeaderSettings(solver="cfsqp")
    with pytest.raises(ValueError, match="solver_initial"):
        LeaderSettings(solver_initial="cfsqp")
    assert LeaderSettings().solver == "sqp"   # the re-plans' default (docs/MPC.md §5)


def test_a_fallback_tail_that_fails_its_own_check_becomes_a_checked_stop_and_hover(wall_plan, monkeypatch):
    planner, res = wall_plan

    def broken(self, w0, p, *a, **k):
        return np.full_like(w0, np.nan), False, 3, float("nan"), "forced failure"

    monkeypatch.setattr(leader_mod._LeaderNlp, "solve", broken)
    # a previous plan straight through the wall (as if the wall had just been learnt): its tail fails
    through = Trajectory(0.0, START, math.atan2(*(GOAL - START)[1::-1]), [Element(1.0, 0.0, 0.0, 1.0)] * int(
        np.linalg.norm(GOAL - START)))
    t = 1.0
    rr = planner.replan(t, through.sample(t), through, GOAL)
    assert rr.status is SolveStatus.INFEASIBLE and not rr.status.usable
    assert "previous tail fails the check (clearance" in rr.message, rr.message
    stop = rr.trajectory.sample(t + 60.0)
    assert np.linalg.norm(stop.vel_ned_mps) < 1e-9 and np.all(np.isfinite(stop.pos_ned_m))


def test_solve_time_is_the_whole_planner_call_and_arriving_is_no_solve(wall_plan, monkeypatch):
    import time as _time

    planner, res = wall_plan
    assert res.solve_time_s > 0
    inner = LeaderPlanner._replan

    def slow(self, *a, **k):
        _time.sleep(0.05)   # e.g. a slow check or conversion outside the NLP
        return inner(self, *a, **k)

    monkeypatch.setattr(LeaderPlanner, "_replan", slow)
    t = 1.0
    rr = planner.replan(t, _perturbed(res.trajectory, t), res.trajectory, GOAL)
    assert rr.solve_time_s >= 0.05 and rr.solved
    t_end = res.trajectory.t_end_s - 0.2
    arriving = planner.replan(t_end, res.trajectory.sample(t_end), res.trajectory, GOAL)
    assert not arriving.solved and arriving.iterations == 0


# ---------------------------------------------------------------------------------------------
# Receding horizon over a long flight
# ---------------------------------------------------------------------------------------------
def test_replans_keep_the_plan_end_where_the_initial_plan_put_it():
    # A 20 m flight past a box, re-planned every 0.5 s from the state on the plan (as the fast loop does):
    # the kept remainder is rigid, so an inexact join would move the end (mm per re-plan, until the goal
    # check rejects re-plans). Every re-plan must be used and the end must stay put.
    st = LeaderSettings(max_solve_time_s=100.0)
    box = Box.from_corners(cfg_to_ned([6, -1.5, 0]), cfg_to_ned([8, 0.5, 3]), "box")
    start, goal = cfg_to_ned([0, 0, 1.5]), cfg_to_ned([20, 1, 1.5])
    planner = LeaderPlanner(st, [box])
    res = planner.initial_plan(0.0, start, 0.0, goal)
    assert res.status.usable, res.message
    plan = res.trajectory
    end0 = plan.sample(plan.t_end_s).pos_ned_m
    t, statuses, drift = 0.0, [], []
    while t + 0.5 < plan.t_end_s - 1.5:
        t += 0.5
        rr = planner.replan(t, plan.sample(t), plan, goal)
        statuses.append(rr.status)
        assert rr.status is not SolveStatus.FALLBACK, (t, rr.message)
        plan = rr.trajectory
        drift.append(float(np.linalg.norm(plan.sample(plan.t_end_s).pos_ned_m - end0)))
    assert len(statuses) >= 20
    assert max(drift) < 5e-3, max(drift)   # before: 0.15 m; per re-plan <= end_drift_tol_m (1 mm)
    clear, _ = _dense_clearance(plan, [box])
    assert clear >= st.r_a_m - 1e-3


def test_arriving_plan_is_not_a_fallback(wall_plan):
    # the last second: rest of the plan and a brake, which may overshoot the plan's end: still usable, OK
    planner, res = wall_plan
    t = res.trajectory.t_end_s - 0.6
    rr = planner.replan(t, res.trajectory.sample(t), res.trajectory, GOAL)
    assert rr.status is SolveStatus.OK, rr.message


def test_capped_solve_that_fails_the_check_falls_back_on_the_rejoined_warm_start(wall_plan, monkeypatch):
    # a solve stopped at its iteration cap on a bad iterate (here: a hard turn into the wall) must not cost
    # the re-plan: the previous near part, flown from the perturbed state and polished onto the join, is used
    planner, res = wall_plan

    def capped(self, w0, p, *a, **k):
        w = np.array(w0, float)
        w[2 * self.n:3 * self.n] = 0.9          # every near element turning hard right
        return w, False, 25, float("nan"), "Maximum_Iterations_Exceeded"

    monkeypatch.setattr(leader_mod._LeaderNlp, "solve", capped)
    t = 0.6
    state = _perturbed(res.trajectory, t)
    rr = planner.replan(t, state, res.trajectory, GOAL)
    assert rr.status is SolveStatus.SUBOPTIMAL, rr.message
    assert "re-joined" in rr.message
    np.testing.assert_allclose(rr.trajectory.pos0_ned_m, state.pos_ned_m)
    end = rr.trajectory.sample(rr.trajectory.t_end_s).pos_ned_m
    prev_end = res.trajectory.sample(res.trajectory.t_end_s).pos_ned_m
    assert np.linalg.norm(end - prev_end) < 1e-3
    clear, _ = _dense_clearance(rr.trajectory, [WALL])
    assert clear >= ST.r_a_m - 1e-3


def test_a_constraint_that_does_not_evaluate_counts_as_violated_never_as_met():
    """If the constraints do not evaluate (NaN, as CasADi reported for the objective in a held-out forest),
    the violation measure says "violated" (inf): such an iterate is solved again or rejected, never feasible."""
    nlp = LeaderPlanner(ST, [WALL])._nlp(4)
    w = nlp.pack([Element(1.0, 0.0, 0.0, 1.0)] * 4)
    p = nlp.params(START, 0.0, 0.0, 0.0, GOAL, 0.0, -10.0, 0.0, [WALL])
    assert all(math.isfinite(v) for v in nlp.violation(w, p))
    g = np.asarray(nlp.f_g(w, p)).ravel()
    g[0] = np.nan

    class _NaNg:
        def __call__(self, *_):
            return g
    nlp.f_g = _NaNg()
    assert nlp.violation(w, p)[0] == math.inf
