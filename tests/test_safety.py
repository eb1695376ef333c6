"""companion.onboard.safety: one test per failsafe rule, plus the priority of ``decide``."""
from __future__ import annotations

import math

import pytest

from companion.onboard import safety as S
from companion.onboard.config import FailsafeConfig, Geofence, LeaderLostAction, TimeoutsConfig
from companion.onboard.messages import Failsafe, Phase
from companion.core.results import SolveStatus

TO = TimeoutsConfig(link_loss_s=3.0, peer_stale_s=1.0, leader_lost_s=1.5, plan_stale_s=2.0, max_solve_s=0.4)
FS = FailsafeConfig(leader_lost_land_after_s=10.0, mpc_tail_max_s=2.0, mpc_hover_s=5.0)


@pytest.mark.parametrize("age, expected", [(0.0, S.LinkAction.CONTINUE), (2.99, S.LinkAction.CONTINUE),
                                           (3.01, S.LinkAction.STOP_COMMANDING),
                                           (None, S.LinkAction.STOP_COMMANDING),
                                           (math.nan, S.LinkAction.STOP_COMMANDING),
                                           (math.inf, S.LinkAction.STOP_COMMANDING)],
                         ids=["fresh", "just-in", "lost", "never", "nan", "inf"])
def test_link_loss_stops_commanding(age, expected):
    assert S.link_action(age, TO) is expected


@pytest.mark.parametrize("age, alive, expected", [
    (0.2, True, S.LeaderAction.FOLLOW),
    (1.4, True, S.LeaderAction.FOLLOW),
    (1.6, True, S.LeaderAction.HOLD),           # stale plan: hover in place
    (0.2, False, S.LeaderAction.HOLD),          # liveliness gone: lost at once
    (1.5 + 9.9, True, S.LeaderAction.HOLD),
    (1.5 + 10.1, True, S.LeaderAction.LAND),    # held too long without the leader
    (None, True, S.LeaderAction.LAND),          # never heard: nothing to hold for
], ids=["fresh", "nearly-stale", "stale-hold", "dead-hold", "hold-until", "hold-then-land", "never"])
def test_leader_lost_hold_then_land(age, alive, expected):
    assert S.leader_action(age, alive, TO, FS) is expected


def test_leader_lost_configured_land_lands_at_once():
    fs = FailsafeConfig(on_leader_lost=LeaderLostAction.LAND)
    assert S.leader_action(1.6, True, TO, fs) is S.LeaderAction.LAND
    assert S.leader_action(0.1, True, TO, fs) is S.LeaderAction.FOLLOW


@pytest.mark.parametrize("status, solve_s, failed", [
    (SolveStatus.OK, 0.05, False), (SolveStatus.SUBOPTIMAL, 0.1, False),
    (SolveStatus.FALLBACK, 0.05, True), (SolveStatus.INFEASIBLE, 0.05, True), (SolveStatus.NO_PATH, 0.0, True),
    (SolveStatus.OK, 0.5, True), (SolveStatus.OK, math.nan, True)],
    ids=["ok", "suboptimal", "fallback", "infeasible", "no-path", "too-slow", "nan-time"])
def test_what_counts_as_a_failed_solve(status, solve_s, failed):
    assert S.solve_failed(status, solve_s, TO) is failed


@pytest.mark.parametrize("failed, since, expected", [
    (False, 100.0, S.MpcAction.PLAN),
    (True, 0.5, S.MpcAction.TAIL), (True, 2.0, S.MpcAction.TAIL),
    (True, 2.1, S.MpcAction.HOVER), (True, 7.0, S.MpcAction.HOVER),
    (True, 7.1, S.MpcAction.LAND), (True, None, S.MpcAction.LAND)],
    ids=["good", "tail", "tail-end", "hover", "hover-end", "land", "never-good"])
def test_mpc_failure_tail_then_hover_then_land(failed, since, expected):
    assert S.mpc_action(failed, since, FS) is expected


@pytest.mark.parametrize("state_age, plan_age, alive, phase, expected", [
    (0.1, 0.3, True, Phase.FORMATION, S.PeerUse.PREDICTED),
    (1.2, 0.3, True, Phase.FORMATION, S.PeerUse.STOPPED_OBSTACLE),   # state stale
    (0.1, 2.5, True, Phase.FORMATION, S.PeerUse.STOPPED_OBSTACLE),   # no fresh plan: not planning
    (0.1, 0.3, False, Phase.FORMATION, S.PeerUse.STOPPED_OBSTACLE),  # liveliness lost
    (0.1, 0.3, True, Phase.STOPPED, S.PeerUse.STOPPED_OBSTACLE),     # it says it stopped
    (0.1, None, True, Phase.HOVER_START, S.PeerUse.STOPPED_OBSTACLE),
    (None, None, True, None, S.PeerUse.UNKNOWN),
], ids=["fresh", "stale-state", "stale-plan", "dead", "stopped", "no-plan-yet", "never-heard"])
def test_stale_or_lost_peer_is_a_stopped_obstacle(state_age, plan_age, alive, phase, expected):
    assert S.classify_peer(state_age, plan_age, alive, phase, TO) is expected


def test_geofence_breach_holds_then_lands():
    fence = Geofence((-10.0, -10.0, -8.0), (10.0, 10.0, 0.0))
    assert S.fence_action(None, (100.0, 0.0, 0.0), 50.0, 5.0) is S.FenceAction.INSIDE
    assert S.fence_action(fence, (1.0, 2.0, -3.0), 0.0, 5.0) is S.FenceAction.INSIDE
    assert S.fence_action(fence, (11.0, 2.0, -3.0), 0.0, 5.0) is S.FenceAction.HOLD
    assert S.fence_action(fence, (1.0, 2.0, -9.0), 6.0, 5.0) is S.FenceAction.LAND


def test_decide_priority_and_reported_failsafe():
    d = S.decide(S.SafetyInputs(None, control_taken=True, leader=S.LeaderAction.LAND), TO)
    assert (d.action, d.failsafe) == (S.Action.STOP_COMMANDING, Failsafe.LINK_LOST)
    d = S.decide(S.SafetyInputs(0.1, control_taken=True, fence=S.FenceAction.LAND), TO)
    assert (d.action, d.failsafe) == (S.Action.STOP_COMMANDING, Failsafe.AUTOPILOT)
    d = S.decide(S.SafetyInputs(0.1, fence=S.FenceAction.HOLD, leader=S.LeaderAction.LAND), TO)
    assert d.action is S.Action.HOLD
    d = S.decide(S.SafetyInputs(0.1, leader=S.LeaderAction.HOLD, mpc=S.MpcAction.LAND), TO)
    assert (d.action, d.failsafe) == (S.Action.HOVER, Failsafe.LEADER_LOST)
    assert S.decide(S.SafetyInputs(0.1, mpc=S.MpcAction.LAND), TO).failsafe is Failsafe.MPC_LAND
    assert S.decide(S.SafetyInputs(0.1, mpc=S.MpcAction.HOVER), TO).action is S.Action.HOVER
    d = S.decide(S.SafetyInputs(0.1, mpc=S.MpcAction.TAIL), TO)
    assert (d.action, d.failsafe) == (S.Action.FLY, Failsafe.MPC_TAIL)
    d = S.decide(S.SafetyInputs(0.1), TO)
    assert (d.action, d.failsafe) == (S.Action.FLY, Failsafe.NONE)


def test_leader_fallback_keeps_flying_its_checked_plan_while_enough_of_it_remains():
    leader_solve_failed, to, fs = S.leader_solve_failed, TO, FS
    long_enough = fs.mpc_tail_max_s + 5.0
    assert not leader_solve_failed(SolveStatus.FALLBACK, 0.05, long_enough, to, fs)
    assert leader_solve_failed(SolveStatus.FALLBACK, 0.05, fs.mpc_tail_max_s * 0.5, to, fs)
    # the fallback is the plan already flown: the time its check took does not make it worse
    assert not leader_solve_failed(SolveStatus.FALLBACK, to.max_solve_s + 1.0, long_enough, to, fs)
    assert leader_solve_failed(SolveStatus.FALLBACK, to.max_solve_s + 1.0, fs.mpc_tail_max_s * 0.5, to, fs)
    assert leader_solve_failed(SolveStatus.OK, to.max_solve_s + 0.1, long_enough, to, fs)   # late: not adopted
    assert leader_solve_failed(SolveStatus.INFEASIBLE, 0.05, long_enough, to, fs)
    assert not leader_solve_failed(SolveStatus.OK, 0.05, long_enough, to, fs)


def test_link_loss_counts_on_the_autopilots_clock_up_to_its_maximum():
    import dataclasses
    to = dataclasses.replace(TO, link_loss_s=3.0, link_loss_max_s=6.0)
    act = S.link_action
    assert act(2.9, to) is S.LinkAction.CONTINUE and act(3.1, to) is S.LinkAction.STOP_COMMANDING
    # a simulator at 0.68x real time: its 1 Hz heartbeat comes every 1.5 s; 3 s of its time = 4.4 s here
    assert act(4.3, to, 0.68) is S.LinkAction.CONTINUE and act(4.5, to, 0.68) is S.LinkAction.STOP_COMMANDING
    assert act(5.9, to, 0.1) is S.LinkAction.CONTINUE and act(6.1, to, 0.1) is S.LinkAction.STOP_COMMANDING
    assert act(3.1, to, 5.0) is S.LinkAction.STOP_COMMANDING            # a fast simulator never shortens it
    assert act(3.1, to, float("nan")) is S.LinkAction.STOP_COMMANDING   # an unknown rate counts as 1
    assert act(None, to, 0.5) is S.LinkAction.STOP_COMMANDING
    d = S.decide(S.SafetyInputs(5.0, vehicle_rate=0.5), to)
    assert d.action is S.Action.FLY
    d = S.decide(S.SafetyInputs(6.5, vehicle_rate=0.5), to)
    assert d.action is S.Action.STOP_COMMANDING and "> 6 s" in d.reason

