"""The emulated inner loop and flight stack, without sockets: attitude tracking, modes, failsafes."""
import math

import numpy as np
import pytest

from sim.autopilot import AttitudeGains
from sim.flightstack import AttitudeSetpoint, FlightStack, LandedState, Mode, Verdict
from sim.physics import QuadParams
from stackloop import StackLoop

P = QuadParams()
DT = 0.004


def quat_roll(roll):
    return np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])


class Loop(StackLoop):
    """Flight stack + inner loop + plant for one vehicle, stepped in sim time."""

    def __init__(self, start=(0.0, 0.0, 0.0)):
        super().__init__(FlightStack(1, np.array(start, float), P.hover_thrust_fraction, home_delay_s=0.5), P,
                         AttitudeGains(), start, DT)

    @property
    def roll(self):
        q = self.plant.X[0, 6:10]
        return math.atan2(2 * (q[0] * q[1] + q[2] * q[3]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))

    def stream(self, quat, thrust):
        self.fs.on_attitude_setpoint(AttitudeSetpoint(self.t, quat, np.zeros(3), False, thrust))


def airborne_offboard(loop: Loop):
    loop.run_for(0.6)
    assert loop.fs.request_arm(True, False, loop.t) == Verdict.ACCEPTED
    assert loop.fs.request_takeoff(3.0, loop.pos, 0.0, loop.t) == Verdict.ACCEPTED
    loop.run_for(6.0)
    assert loop.fs.mode == Mode.LOITER and -loop.pos[2] == pytest.approx(3.0, abs=0.2)
    level = quat_roll(0.0)
    loop.stream(level, P.hover_thrust_fraction)
    assert loop.fs.request_mode(Mode.OFFBOARD, loop.pos, 0.0, loop.t) == Verdict.ACCEPTED


def test_roll_step_is_tracked_like_px4():
    """5 degree roll step: 90 % within 0.5 s, small overshoot (PX4 SITL: 0.39-0.47 s, 4-10 %)."""
    loop = Loop((0.0, 0.0, 0.0))
    airborne_offboard(loop)
    target = math.radians(5.0)
    t0, t90, peak = loop.t, None, 0.0

    def each(lp):
        nonlocal t90, peak
        lp.stream(quat_roll(target), P.hover_thrust_fraction / math.cos(target))
        if t90 is None and lp.roll >= 0.9 * target:
            t90 = lp.t - t0
        peak = max(peak, lp.roll)

    loop.run_for(1.5, each)
    assert t90 is not None and 0.15 < t90 < 0.5
    assert peak < 1.15 * target
    assert loop.roll == pytest.approx(target, abs=math.radians(0.2))


def test_commanded_thrust_sets_vertical_acceleration():
    loop = Loop()
    airborne_offboard(loop)
    vz0 = loop.plant.X[0, 5]
    loop.run_for(1.0, lambda lp: lp.stream(quat_roll(0.0), 0.6))
    # thrust 0.6 with hover 0.5: upward acceleration 0.2 g (within the attitude transient)
    assert -(loop.plant.X[0, 5] - vz0) == pytest.approx(0.2 * 9.81, rel=0.05)


def test_offboard_needs_a_stream_and_failsafe_follows_com_obl_rc_act():
    loop = Loop()
    loop.run_for(0.6)
    loop.fs.request_arm(True, False, loop.t)
    loop.fs.request_takeoff(3.0, loop.pos, 0.0, loop.t)
    loop.run_for(5.0)
    assert loop.fs.request_mode(Mode.OFFBOARD, loop.pos, 0.0, loop.t) == Verdict.TEMPORARILY_REJECTED
    loop.fs.set_param("COM_OBL_RC_ACT", 5)   # hold
    loop.fs.set_param("COM_OF_LOSS_T", 0.5)
    loop.stream(quat_roll(0.0), P.hover_thrust_fraction)
    assert loop.fs.request_mode(Mode.OFFBOARD, loop.pos, 0.0, loop.t) == Verdict.ACCEPTED
    t_last = loop.t
    while loop.fs.mode == Mode.OFFBOARD and loop.t < t_last + 3:
        loop.step()
    assert loop.fs.mode == Mode.LOITER and loop.fs.failsafe
    assert loop.t - t_last == pytest.approx(0.5, abs=2 * DT)


@pytest.mark.parametrize("act, expected", [(0, Mode.RTL), (3, Mode.RTL), (4, Mode.LAND), (5, Mode.LOITER)])
def test_failsafe_action_mapping(act, expected):
    loop = Loop()
    airborne_offboard(loop)
    loop.fs.set_param("COM_OBL_RC_ACT", act)
    loop.run_for(1.2)
    assert loop.fs.mode == expected


def test_land_then_auto_disarm_after_com_disarm_land():
    loop = Loop()
    airborne_offboard(loop)
    loop.fs.request_mode(Mode.LAND, loop.pos, 0.0, loop.t)
    while not loop.fs.landed and loop.t < 30:
        loop.step()
    assert loop.fs.landed and loop.fs.armed
    assert loop.fs.landed_state() == LandedState.ON_GROUND
    assert loop.plant.max_touchdown_speed_mps[0] < 1.0
    t_land = loop.t
    while loop.fs.armed and loop.t < t_land + 5:
        loop.step()
    assert not loop.fs.armed and loop.t - t_land == pytest.approx(2.0, abs=0.05)


def test_prearm_and_preflight_auto_disarm():
    loop = Loop()
    assert loop.fs.request_arm(True, False, loop.t) == Verdict.TEMPORARILY_REJECTED  # home not yet valid
    loop.run_for(0.6)
    assert loop.fs.request_arm(True, False, loop.t) == Verdict.ACCEPTED
    loop.run_for(10.1)
    assert not loop.fs.armed  # COM_DISARM_PRFLT = 10 s without takeoff


def test_rtl_returns_home_and_lands():
    loop = Loop((0.0, 0.0, 0.0))
    airborne_offboard(loop)
    loop.run_for(2.0, lambda lp: lp.stream(np.array([math.cos(-0.05), 0.0, math.sin(-0.05), 0.0]), 0.51))
    assert np.hypot(*loop.pos[:2]) > 0.5
    loop.fs.request_mode(Mode.RTL, loop.pos, 0.0, loop.t)
    loop.run_for(40.0)
    assert np.hypot(*loop.pos[:2]) < 0.4 and loop.fs.landed and not loop.fs.armed
