"""Lost vehicles modelled by what their autopilot will do (companion.core.lost)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.core import formation as F
from companion.core.lost import (
    LossAction,
    LossBehaviour,
    LostLimits,
    PeerMode,
    hold_braking_distance_m,
    hold_region,
    hold_stop_ned_m,
    lost_region,
    px4_loss_action,
)

LIM = LostLimits(v_xy_max_mps=2.0, v_up_max_mps=1.0, v_down_max_mps=0.5, a_max_mps2=2.0, ground_z_ned_m=0.0,
                 keep_s=1.4)
P = np.array([10.0, 5.0, -3.0])


def _contains(boxes, q) -> bool:
    return any(np.all(np.asarray(b.lo_ned_m) - 1e-9 <= q) and np.all(q <= np.asarray(b.hi_ned_m) + 1e-9) for b in boxes)


@pytest.mark.parametrize("act, expected", [(0, LossAction.RETURN), (3, LossAction.RETURN), (4, LossAction.LAND),
                                           (5, LossAction.HOLD), (7, LossAction.LAND), (12, LossAction.UNKNOWN),
                                           (None, LossAction.UNKNOWN)])
def test_px4_offboard_loss_action_without_rc(act, expected):
    assert px4_loss_action(act) is expected


def test_region_grows_with_time_since_last_seen_bounded_by_the_speed_limits():
    small = lost_region(P, None, 0.5, PeerMode.OFFBOARD, LossBehaviour(LossAction.HOLD), LIM)[0]
    brake = 2.0 ** 2 / (2 * 2.0)   # it may be at full speed when its failsafe brakes
    assert np.allclose(small.lo_ned_m, P - [1.0 + brake, 1.0 + brake, 0.5])
    assert np.allclose(small.hi_ned_m, P + [1.0 + brake, 1.0 + brake, 0.25])
    later = lost_region(P, None, 1.0, PeerMode.OFFBOARD, LossBehaviour(LossAction.HOLD), LIM)[0]
    assert np.all(np.asarray(later.lo_ned_m) < small.lo_ned_m)


def test_hold_stops_growing_once_the_failsafe_engages():
    a = lost_region(P, None, 3.0, PeerMode.OFFBOARD, LossBehaviour(LossAction.HOLD), LIM)
    b = lost_region(P, None, 30.0, PeerMode.OFFBOARD, LossBehaviour(LossAction.HOLD), LIM)
    assert a == b and len(a) == 1
    brake = 2.0 ** 2 / (2 * 2.0)
    assert np.isclose(a[0].hi_ned_m[0], P[0] + 2.0 * 1.4 + brake)


@pytest.mark.parametrize("after_s, keep", [(None, 1.4), (1.0, 1.4), (2.0, 2.4), (0.0, 0.4)])
def test_the_free_flight_lasts_the_peers_published_autopilot_timeout_plus_the_margin(after_s, keep):
    """A peer whose autopilot acts 2 s after silence (ArduPilot FS_GCS_TIMEOUT = 2) flies on for 2.4 s, one
    with PX4 COM_OF_LOSS_T = 1 s for 1.4 s; one that did not publish it for ``keep_s``."""
    behaviour = LossBehaviour(LossAction.HOLD, after_s=after_s)
    assert behaviour.keep_s(LIM) == pytest.approx(keep)
    a = lost_region(P, None, 30.0, PeerMode.OFFBOARD, behaviour, LIM)[0]
    brake = 2.0 ** 2 / (2 * 2.0)
    assert np.isclose(a.hi_ned_m[0], P[0] + 2.0 * keep + brake)


def test_unknown_action_never_stops_growing():
    a = lost_region(P, None, 3.0, PeerMode.OFFBOARD, LossBehaviour(), LIM)[0]
    b = lost_region(P, None, 30.0, PeerMode.OFFBOARD, LossBehaviour(), LIM)[0]
    assert b.hi_ned_m[0] - b.lo_ned_m[0] > a.hi_ned_m[0] - a.lo_ned_m[0]
    assert np.isclose(b.hi_ned_m[0], P[0] + 60.0)


def test_land_goes_straight_down_to_the_ground():
    (box,) = lost_region(P, None, 5.0, PeerMode.OFFBOARD, LossBehaviour(LossAction.LAND), LIM)
    assert box.hi_ned_m[2] == 0.0                    # down to the ground
    assert _contains([box], np.array([P[0], P[1], -0.1]))
    assert not _contains([box], P + [6.0, 0.0, 0.0])


def test_once_a_landing_peer_must_be_down_only_the_ground_under_it_is_blocked():
    """P is 3 m up; with the failsafe at keep_s = 1.4 s and up to 1 m/s climbing before it (4.4 m high),
    a land delay of 4 s and 0.15 m/s it is down by 1.4 + 4 + 4.4 / 0.15 = 34.7 s: from then on its region
    is the ground slab (the air above is free again); a region that spans that instant stays the column."""
    b = LossBehaviour(LossAction.LAND)
    t_down = 1.4 + LIM.land_delay_s + (3.0 + 1.0 * 1.4) / LIM.land_speed_min_mps
    (col,) = lost_region(P, None, t_down - 0.1, PeerMode.OFFBOARD, b, LIM)
    assert col.name == "lost: land" and _contains([col], P)
    (span,) = lost_region(P, None, t_down + 2.5, PeerMode.OFFBOARD, b, LIM, from_age_s=t_down - 1.0)
    assert span == lost_region(P, None, t_down + 2.5, PeerMode.OFFBOARD, b, LIM, from_age_s=0.0)[0]
    assert _contains([span], P)
    (down,) = lost_region(P, None, t_down + 2.5, PeerMode.OFFBOARD, b, LIM, from_age_s=t_down + 0.1)
    assert down.name == "lost: landed" and not _contains([down], P)
    assert down.lo_ned_m[2] == pytest.approx(-LIM.landed_height_m) and down.hi_ned_m[2] == 0.0
    assert down.lo_ned_m[:2] == col.lo_ned_m[:2] and down.hi_ned_m[:2] == col.hi_ned_m[:2]   # same footprint
    assert _contains([down], np.array([P[0], P[1], -0.1]))
    # a peer of unknown action never lands in the model
    (unk,) = lost_region(P, None, 100.0, PeerMode.OFFBOARD, LossBehaviour(), LIM, from_age_s=99.0)
    assert _contains([unk], P)


def test_return_climbs_flies_home_at_its_altitude_and_lands_there():
    home = (0.0, 0.0, 0.0)
    boxes = lost_region(P, None, 5.0, PeerMode.OFFBOARD, LossBehaviour(LossAction.RETURN, 5.0, home), LIM)
    assert _contains(boxes, np.array([P[0], P[1], -5.0]))        # the climb
    for w in np.linspace(0, 1, 11):                             # the straight line home at 5 m
        assert _contains(boxes, np.array([P[0] * (1 - w), P[1] * (1 - w), -5.0]))
    assert _contains(boxes, np.array([0.0, 0.0, -0.2]))         # the landing at home
    assert not _contains(boxes, np.array([P[0] * 0.5, P[1] * 0.5, -2.0]))   # not below the return altitude
    # without a published return altitude the return cannot be modelled: it grows as unknown
    unknown = lost_region(P, None, 30.0, PeerMode.OFFBOARD, LossBehaviour(LossAction.RETURN), LIM)
    assert len(unknown) == 1 and unknown[0].hi_ned_m[0] - unknown[0].lo_ned_m[0] > 100


def test_a_peer_already_holding_stays_a_point_where_it_went_silent():
    (box,) = lost_region(P, np.zeros(3), 20.0, PeerMode.HOLD, LossBehaviour(LossAction.RETURN, 5.0, (0, 0, 0)), LIM)
    assert np.allclose(box.lo_ned_m, P) and np.allclose(box.hi_ned_m, P)


def test_a_peer_holding_at_speed_stops_ahead_and_never_behind_where_it_was_heard():
    """The autopilot brakes to the stop point ahead (it does not fly back to where it switched)."""
    v = np.array([1.6, 1.2, 0.0])                      # 2 m/s
    (box,) = lost_region(P, v, 20.0, PeerMode.HOLD, LossBehaviour(LossAction.HOLD), LIM)
    stop = hold_stop_ned_m(P, v, LIM)
    d = hold_braking_distance_m(2.0, LIM.hold_acc_xy_mps2, LIM.hold_jerk_mps3) + LIM.hold_lag_s * 2.0
    assert d == pytest.approx(4.0 / 5.0 + 2.0 * 2.5 / 8.0 + 0.2)
    np.testing.assert_allclose(stop, P + [0.8 * d, 0.6 * d, 0.0])
    np.testing.assert_allclose(box.lo_ned_m, P)       # nothing behind it
    np.testing.assert_allclose(box.hi_ned_m, stop)
    assert box == hold_region(P, v, LIM, "lost: hold")
    # a climb brakes upwards; at rest it is a point
    (up,) = lost_region(P, np.array([0.0, 0.0, -1.0]), 5.0, PeerMode.HOLD, LossBehaviour(LossAction.HOLD), LIM)
    assert up.hi_ned_m[2] == pytest.approx(P[2]) and up.lo_ned_m[2] < P[2] - 0.3
    np.testing.assert_allclose(hold_stop_ned_m(P, None, LIM), P)
    assert hold_braking_distance_m(0.5, 2.5, 4.0) == pytest.approx(0.5 * (0.5 / 4.0) ** 0.5)   # below a^2/j


@pytest.mark.parametrize("speed", [0.5, 1.3, 2.4, 4.0])
def test_the_predicted_stop_covers_the_simulators_px4_and_arducopter_hold(speed):
    """The default braking model stops no shorter than either autopilot personality of the simulator,
    with their measured tracking lag (sim/braking.py: up to 0.07 s * v beyond its stop point)."""
    from sim.arducopter import default_params as ap_params
    from sim.braking import stop_point_ned_m
    from sim.flightstack import default_params as px4_params

    v = np.array([speed, 0.0, 0.0])
    mine = hold_stop_ned_m(np.zeros(3), v, LostLimits())[0]
    px4 = {k: val for k, (val, _) in px4_params(1, 0.5).items()}
    ap = {k: val for k, (val, _) in ap_params(1, 0.39).items()}
    sims = [stop_point_ned_m(np.zeros(3), v, px4["MPC_ACC_HOR"], px4["MPC_ACC_UP_MAX"], px4["MPC_ACC_DOWN_MAX"],
                             px4["MPC_JERK_AUTO"])[0],
            stop_point_ned_m(np.zeros(3), v, ap["LOIT_BRK_ACCEL"] / 100, ap["PILOT_ACCEL_Z"] / 100,
                             ap["PILOT_ACCEL_Z"] / 100, ap["LOIT_BRK_JERK"] / 100)[0]]
    for s in sims:
        assert s + 0.07 * speed <= mine <= s + 0.7 * speed   # covers it, not wildly further


def test_a_peer_heard_holding_while_moving_is_its_braking_box_at_rest_a_point():
    cfg = F.StepConfig((0, 0, 0), 0.5, lost=LIM)
    v = np.array([2.0, 0.0, 0.0])
    braking = F.PeerView("f2", P, 0.05, None, 1.0, planning=False, vel_ned_mps=v, mode=PeerMode.HOLD)
    obs = F.peer_obstacles([braking], 10.0, cfg)
    assert obs.uses["f2"] is F.PeerUse.STOPPED_OBSTACLE and not obs.stopped_ned_m
    assert obs.regions == (hold_region(P, v, LIM),)
    assert obs.columns                                  # its downwash column covers the box
    still = F.PeerView("f2", P, 0.05, None, 1.0, planning=False, vel_ned_mps=np.zeros(3), mode=PeerMode.HOLD)
    obs = F.peer_obstacles([still], 10.0, cfg)
    assert not obs.regions and np.allclose(obs.stopped_ned_m, [P])
    other = F.PeerView("f2", P, 0.05, None, 1.0, planning=False, vel_ned_mps=v, mode=PeerMode.LAND)
    assert np.allclose(F.peer_obstacles([other], 10.0, cfg).stopped_ned_m, [P])   # landing: as before


def test_a_silent_peer_becomes_its_region_in_the_formation_step():
    cfg = F.StepConfig((0, 0, 0), 0.5, lost=LIM)
    peer = F.PeerView("f2", P, 4.0, None, 4.0, alive=False, mode=PeerMode.OFFBOARD,
                      loss=LossBehaviour(LossAction.LAND))
    obs = F.peer_obstacles([peer], 10.0, cfg)
    assert obs.uses["f2"] is F.PeerUse.STOPPED_OBSTACLE and not obs.stopped_ned_m
    # the region where it can be until the end of the step's look-ahead
    assert obs.regions == lost_region(P, None, 4.0 + LIM.lookahead_s, PeerMode.OFFBOARD,
                                      LossBehaviour(LossAction.LAND), LIM)
    fresh = F.peer_obstacles([F.PeerView("f2", P, 0.2, None, 0.2, alive=False, mode=PeerMode.OFFBOARD)], 0, cfg)
    young = lost_region(P, None, 0.2 + LIM.lookahead_s, PeerMode.OFFBOARD, LossBehaviour(), LIM)
    assert fresh.regions == young   # just lost, unknown action: grows from where it was


def test_a_peer_that_must_have_landed_leaves_the_air_above_it_free_in_the_formation_step():
    """Once a silent peer that lands must be down (lost_region's LANDED_REGION), the step keeps only the
    ground slab: no downwash column above or below it (it stands disarmed), so a successor can reach a goal
    above where it landed."""
    cfg = F.StepConfig((0, 0, 0), 0.5, lost=LIM, downwash=F.Downwash(depth_m=3.0))
    flying = F.peer_obstacles([F.PeerView("leader", P, 4.0, None, 4.0, alive=False, mode=PeerMode.OFFBOARD,
                                          loss=LossBehaviour(LossAction.LAND))], 10.0, cfg)
    assert flying.regions[0].name == "lost: land" and flying.columns          # still descending: columns
    late = F.peer_obstacles([F.PeerView("leader", P, 60.0, None, 60.0, alive=False, mode=PeerMode.OFFBOARD,
                                        loss=LossBehaviour(LossAction.LAND))], 70.0, cfg)
    assert [b.name for b in late.regions] == ["lost: landed"] and late.columns == ()
    assert not _contains(late.regions + late.columns, np.array([P[0], P[1], -2.5]))   # the air above it


def test_while_it_keeps_its_last_setpoint_a_peer_flies_on_along_its_last_plan():
    from companion.core.elements import Element, Trajectory

    plan = Trajectory(0.0, P, 0.0, [Element(1.0, 0.0, 0.0, 20.0)])   # 1 m/s north
    t_seen = 2.0
    seen = plan.sample(t_seen).pos_ned_m
    (box,) = lost_region(seen, plan.sample(t_seen).vel_ned_mps, 5.0, PeerMode.OFFBOARD,
                         LossBehaviour(LossAction.HOLD), LIM, plan=plan, t_seen_s=t_seen)
    dev = 0.5 * LIM.a_dev_mps2 * LIM.keep_s ** 2 + LIM.state_error_m   # exactly on its plan when last seen
    dv = LIM.a_dev_mps2 * LIM.keep_s
    brake_fwd = min(LIM.v_xy_max_mps, 1.0 + dv) ** 2 / (2 * LIM.a_max_mps2)   # braking along its motion
    brake_back = dv ** 2 / (2 * LIM.a_max_mps2)                              # and from the deviation only
    ahead = min(1.0 * LIM.keep_s + dev, LIM.v_xy_max_mps * LIM.keep_s)   # never beyond its speed limit
    assert np.isclose(box.hi_ned_m[0], seen[0] + ahead + brake_fwd)
    assert np.isclose(box.lo_ned_m[0], seen[0] - dev - brake_back)
    assert np.isclose(box.hi_ned_m[1], seen[1] + dev + brake_back)
    assert box.hi_ned_m[1] - box.lo_ned_m[1] < 2 * (LIM.v_xy_max_mps * LIM.keep_s)   # tighter than the speed box
    # off its plan when last seen (0.2 m east, 0.3 m/s faster): it keeps the setpoint it was flying, from
    # where it was at the speed it had
    (off,) = lost_region(seen + [0.0, 0.2, 0.0], plan.sample(t_seen).vel_ned_mps + [0.3, 0.0, 0.0], 5.0,
                         PeerMode.OFFBOARD, LossBehaviour(LossAction.HOLD), LIM, plan=plan, t_seen_s=t_seen)
    # with the acceleration its setpoint layer last commanded: the plan's plus the feedback pulling it back
    from companion.core.lost import last_command_mps2
    a = last_command_mps2(plan.sample(t_seen), seen + [0.0, 0.2, 0.0], plan.sample(t_seen).vel_ned_mps + [0.3, 0, 0], LIM)
    assert np.allclose(a, [-LIM.kv_xy_ps * 0.3, -LIM.kp_xy_ps2 * 0.2, 0.0])
    k = LIM.keep_s
    v_end = 1.3 + a[0] * k
    fwd = min(LIM.v_xy_max_mps, max(v_end, 0.0) + dv) ** 2 / (2 * LIM.a_max_mps2)
    x_far = max(1.3 * t + 0.5 * a[0] * t * t for t in np.linspace(0, k, 15))
    assert np.isclose(off.hi_ned_m[0], seen[0] + x_far + dev + fwd, atol=0.02)
    # pulled back west: its start is the furthest east, plus braking from the deviation only
    assert np.isclose(off.hi_ned_m[1], seen[1] + 0.2 + dev + dv ** 2 / (2 * LIM.a_max_mps2), atol=0.02)
    # hovering when last seen at the start of a plan that accelerates: it stays (its setpoint was a hover)
    from companion.core.history import History
    h = History(Trajectory.hover(0.0, P, 0.0, 3.0))
    h.adopt(3.0, Trajectory(3.0, P, 0.0, [Element(2.0, 0.0, 0.0, 10.0)], v0_tau_mps=0.0))
    go = h.composite()
    (stay,) = lost_region(P, np.zeros(3), 5.0, PeerMode.OFFBOARD, LossBehaviour(LossAction.HOLD), LIM, plan=go,
                          t_seen_s=2.9)
    assert stay.hi_ned_m[0] - P[0] <= dev + dv ** 2 / (2 * LIM.a_max_mps2) + 1e-9   # not along the plan
    # a plan it was not flying (its last position far from it) is not trusted: the speed-limit box
    (far,) = lost_region(seen + [0.0, 3.0, 0.0], None, 5.0, PeerMode.OFFBOARD, LossBehaviour(LossAction.HOLD), LIM,
                         plan=plan, t_seen_s=t_seen)
    assert np.isclose(far.hi_ned_m[1] - far.lo_ned_m[1], 2 * (LIM.v_xy_max_mps * LIM.keep_s + 2.0 ** 2 / 4.0))


def test_a_peer_that_publishes_plans_it_cannot_fly_is_modelled_by_the_plan_it_flew_when_last_seen():
    # a MAVLink blackout: its companion is alive and goes on publishing plans (from its stale position),
    # which its autopilot never receives; the autopilot keeps the setpoint of the plan it was flying
    from companion.core.elements import Element, Trajectory

    flown = Trajectory(0.0, P, 0.0, [Element(1.0, 0.0, 0.0, 20.0)])             # north at 1 m/s
    t_seen, t_now = 2.0, 4.0
    seen = flown.sample(t_seen)
    later = Trajectory(3.5, seen.pos_ned_m + [0.0, 3.0, 0.0], 1.57, [Element(2.0, 0.0, 0.0, 20.0)])   # east
    cfg = F.StepConfig((0, 0, 0), 0.5, lost=LIM)
    peer = F.PeerView("f1", seen.pos_ned_m, t_now - t_seen, later, 0.05, mode=PeerMode.OFFBOARD,
                      loss=LossBehaviour(LossAction.LAND), vel_ned_mps=seen.vel_ned_mps, state_plan=flown)
    obs = F.peer_obstacles([peer], t_now, cfg)
    expect = lost_region(seen.pos_ned_m, seen.vel_ned_mps, t_now - t_seen + LIM.lookahead_s, PeerMode.OFFBOARD,
                         LossBehaviour(LossAction.LAND), LIM, plan=flown, t_seen_s=t_seen)
    assert obs.regions == expect
    # the newer plan, if it were trusted, would not be: it starts 3 m off where the peer was (speed-limit box)
    wrong = F.peer_obstacles([dataclasses.replace(peer, state_plan=None)], t_now, cfg).regions
    width = lambda b: b.hi_ned_m[1] - b.lo_ned_m[1]   # noqa: E731
    assert width(wrong[0]) > width(expect[0]) + 3.0


def test_the_plan_is_sampled_at_the_last_states_own_time_stamp_not_at_its_age_on_another_clock():
    # the simulator at 0.5x real time: 2 s of arrival age are 1 s of vehicle time; sampled at t - 2 s
    # the plan would be 1 m behind where the peer was (beyond plan_tracking_m: the speed-limit box)
    from companion.core.elements import Element, Trajectory

    flown = Trajectory(0.0, P, 0.0, [Element(1.0, 0.0, 0.0, 20.0)])
    t_stamp, t_now, age_wall = 3.0, 4.0, 2.0
    assert 1.0 > LIM.plan_tracking_m
    seen = flown.sample(t_stamp)
    cfg = F.StepConfig((0, 0, 0), 0.5, lost=LIM)
    peer = F.PeerView("f1", seen.pos_ned_m, age_wall, flown, 0.05, mode=PeerMode.OFFBOARD,
                      loss=LossBehaviour(LossAction.LAND), vel_ned_mps=seen.vel_ned_mps, state_t_s=t_stamp)
    expect = lost_region(seen.pos_ned_m, seen.vel_ned_mps, age_wall + LIM.lookahead_s, PeerMode.OFFBOARD,
                         LossBehaviour(LossAction.LAND), LIM, plan=flown, t_seen_s=t_stamp)
    assert F.peer_obstacles([peer], t_now, cfg).regions == expect
    by_age = F.peer_obstacles([dataclasses.replace(peer, state_t_s=None)], t_now, cfg).regions
    width = lambda b: b.hi_ned_m[1] - b.lo_ned_m[1]   # noqa: E731
    assert width(by_age[0]) > width(expect[0]) + 3.0
