"""A hold entered at speed brakes to the stop point ahead and does not fly back (sim.braking), for the PX4
(Hold) and ArduCopter (LOITER, BRAKE, GUIDED stop) flight stacks, stepped in sim time with the real
plant and the inner loop the simulator flies by default; plus the braking reference itself."""
import math

import numpy as np
import pytest

from sim.arducopter import ArduCopterStack, CopterMode
from sim.autopilot import ATTITUDE_PRESETS, ATTITUDE_RESPONSE_DEFAULT
from sim.braking import BrakingPath, braking_distance_m, stop_point_ned_m
from sim.flightstack import FlightStack, Mode, PositionSetpoint, Verdict
from sim.physics import G_MPS2, QuadParams
from stackloop import StackLoop

DT = 0.004
GAINS = ATTITUDE_PRESETS[ATTITUDE_RESPONSE_DEFAULT]
#: how far a hold may come back along its braking direction (settling of the velocity loop), m
FLY_BACK_TOL_M = 0.05


class Loop(StackLoop):
    """One flight stack + the default inner loop + plant, stepped in sim time."""

    def __init__(self, px4: bool):
        if px4:
            params = QuadParams()
            fs = FlightStack(1, np.zeros(3), params.hover_thrust_fraction, home_delay_s=0.5)
        else:
            params = QuadParams(max_thrust_n=QuadParams().mass_kg * G_MPS2 / 0.37)
            fs = ArduCopterStack(1, np.zeros(3), 0.39, home_delay_s=0.2, ready_delay_s=0.4)
        super().__init__(fs, params, GAINS, dt=DT)


def cruising(px4: bool, vel_ned_mps) -> Loop:
    """Airborne at 3 m, flying a velocity setpoint ``vel_ned_mps`` for 4 s (OFFBOARD / GUIDED)."""
    lp = Loop(px4)
    fs = lp.fs
    lp.run_for(0.6)
    if not px4:
        assert fs.request_mode(CopterMode.GUIDED, lp.pos, 0.0, lp.t) == Verdict.ACCEPTED
    assert fs.request_arm(True, False, lp.t) == Verdict.ACCEPTED
    assert fs.request_takeoff(3.0, lp.pos, 0.0, lp.t) == Verdict.ACCEPTED
    lp.run_for(6.0)
    v = np.asarray(vel_ned_mps, float)

    def stream(loop):
        loop.fs.on_position_setpoint(PositionSetpoint(loop.t, np.full(3, np.nan), v, 0.0))

    stream(lp)
    if px4:
        assert fs.request_mode(Mode.OFFBOARD, lp.pos, 0.0, lp.t) == Verdict.ACCEPTED
    lp.run_for(4.0, stream)
    assert np.linalg.norm(lp.vel - v) < 0.1, (lp.vel, v, lp.pos)
    return lp


def _accs(fs):
    if isinstance(fs, FlightStack):
        return (fs.param("MPC_ACC_HOR"), fs.param("MPC_ACC_UP_MAX"), fs.param("MPC_ACC_DOWN_MAX"),
                fs.param("MPC_JERK_AUTO"))
    a_z = fs.param("PILOT_ACCEL_Z") / 100
    return fs.param("LOIT_BRK_ACCEL") / 100, a_z, a_z, fs.param("LOIT_BRK_JERK") / 100


def brake(lp: Loop, mode, seconds=6.0):
    """Enter ``mode`` now; the distances along the entry velocity over ``seconds`` and the predicted stop."""
    p0, v0 = lp.pos, lp.vel
    predicted = stop_point_ned_m(p0, v0, *_accs(lp.fs))
    assert lp.fs.request_mode(mode, p0, 0.0, lp.t) == Verdict.ACCEPTED
    u = v0 / np.linalg.norm(v0)
    along = []
    lp.run_for(seconds, lambda loop: along.append(float((loop.pos - p0) @ u)))
    return np.array(along), float((predicted - p0) @ u), predicted


def fly_back_m(along: np.ndarray) -> float:
    return float(np.max(np.maximum.accumulate(along) - along))


@pytest.mark.parametrize("speed", [1.3, 2.4])
def test_px4_hold_at_speed_brakes_ahead_to_its_stop_point_and_does_not_fly_back(speed):
    """f2's stop fault switched it to Hold at 1.3-2.4 m/s: it used to overshoot and fly back up to 1.7 m."""
    lp = cruising(True, [speed * 0.8, speed * 0.6, 0.0])
    z0 = lp.pos[2]
    along, predicted_m, predicted = brake(lp, Mode.LOITER)
    assert predicted_m > speed * speed / (2.0 * lp.fs.param("MPC_ACC_HOR"))   # jerk-limited: further
    assert fly_back_m(along) <= FLY_BACK_TOL_M
    assert along[-1] >= predicted_m - 0.05                 # it got (at least) to the stop point ahead
    assert along.max() <= predicted_m + 0.15 * speed       # and not much further (the velocity loop's lag)
    assert np.linalg.norm(lp.vel) < 0.1                    # at rest
    assert lp.pos[2] == pytest.approx(z0, abs=0.1)


def test_px4_hold_entered_at_rest_holds_its_point():
    lp = cruising(True, [0.0, 0.0, 0.0])
    p0 = lp.pos
    assert lp.fs.request_hold(p0, 0.0, lp.t) == Verdict.ACCEPTED
    worst = []
    lp.run_for(5.0, lambda loop: worst.append(np.linalg.norm(loop.pos - p0)))
    assert max(worst) < 0.05


def test_px4_hold_braking_follows_mpc_acc_hor():
    """A softer MPC_ACC_HOR stops further ahead, where the formula says."""
    lp = cruising(True, [2.0, 0.0, 0.0])
    lp.fs.set_param("MPC_ACC_HOR", 1.5)
    along, predicted_m, _ = brake(lp, Mode.LOITER)
    assert predicted_m > braking_distance_m(2.0, 3.0, 4.0) + 0.25
    assert fly_back_m(along) <= FLY_BACK_TOL_M
    assert predicted_m - 0.05 <= along[-1] and along.max() <= predicted_m + 0.3


def test_px4_hold_brakes_a_climb_without_dropping_back():
    lp = cruising(True, [0.0, 0.0, -1.5])
    along, predicted_m, _ = brake(lp, Mode.LOITER)
    assert fly_back_m(along) <= FLY_BACK_TOL_M
    assert along[-1] >= predicted_m - 0.05 and along.max() <= predicted_m + 0.25


@pytest.mark.parametrize("mode", [CopterMode.LOITER, CopterMode.BRAKE])
def test_arducopter_loiter_and_brake_at_speed_stop_ahead_without_flying_back(mode):
    lp = cruising(False, [2.0, 0.0, 0.0])
    along, predicted_m, _ = brake(lp, mode)
    assert fly_back_m(along) <= FLY_BACK_TOL_M
    assert along[-1] >= predicted_m - 0.05 and along.max() <= predicted_m + 0.3
    assert np.linalg.norm(lp.vel) < 0.1


def test_braking_path_ends_at_rest_at_the_stop_point_with_monotone_progress():
    p0, v0 = np.array([1.0, 2.0, -3.0]), np.array([2.4, -1.2, 0.5])   # horizontal 2.68 >= a^2/j
    path = BrakingPath.start(p0, v0, 10.0, 3.0, 4.0, 3.0, 4.0)
    ts = np.linspace(10.0, 14.0, 401)
    pts = np.array([path.sample(t)[0] for t in ts])
    h = math.hypot(v0[0], v0[1])
    u = np.array([v0[0] / h, v0[1] / h, 0.0])
    d = (pts - p0) @ u
    assert np.all(np.diff(d) >= -1e-12) and np.all(np.diff(pts[:, 2]) >= -1e-12)
    np.testing.assert_allclose(path.sample(ts[0])[1], v0, atol=1e-12)       # starts at the entry velocity
    np.testing.assert_allclose(path.sample(ts[-1])[1], 0.0, atol=1e-12)     # ends at rest
    np.testing.assert_allclose(pts[-1], stop_point_ned_m(p0, v0, 3.0, 4.0, 3.0, 4.0), atol=1e-9)
    assert d[-1] == pytest.approx(h * h / 6.0 + h * 3.0 / 8.0)               # v^2/(2a) + v a/(2j)
    assert pts[-1][2] - p0[2] == pytest.approx(0.5 * math.sqrt(0.5 / 4.0))   # below a^2/j: v sqrt(v/j)
    # velocity is the derivative of position, acceleration within the limit
    v_num = np.gradient(pts, ts, axis=0)
    v_ref = np.array([path.sample(t)[1] for t in ts])
    np.testing.assert_allclose(v_num[1:-1], v_ref[1:-1], atol=0.02)
    assert max(np.hypot(*path.sample(t)[2][:2]) for t in ts) <= 3.0 + 1e-12


def test_braking_path_at_rest_is_its_entry_point():
    p0 = np.array([4.0, -1.0, -2.0])
    path = BrakingPath.start(p0, np.zeros(3), 0.0, 3.0, 4.0, 3.0, 4.0)
    for t in (0.0, 0.5, 5.0):
        pos, vel, acc = path.sample(t)
        np.testing.assert_array_equal(pos, p0)
        assert not vel.any() and not acc.any()
    np.testing.assert_array_equal(BrakingPath.start(p0, np.full(3, np.nan), 0.0, 3.0, 4.0, 3.0).stop_ned_m, p0)


@pytest.mark.parametrize("px4", [True, False])
def test_a_take_off_ends_holding_its_altitude_not_braking_past_it(px4):
    """The climb already ends at rest at the take-off altitude: the hold after it keeps that altitude."""
    lp = Loop(px4)
    lp.run_for(0.6)
    if not px4:
        assert lp.fs.request_mode(CopterMode.GUIDED, lp.pos, 0.0, lp.t) == Verdict.ACCEPTED
    assert lp.fs.request_arm(True, False, lp.t) == Verdict.ACCEPTED
    assert lp.fs.request_takeoff(3.0, lp.pos, 0.0, lp.t) == Verdict.ACCEPTED
    lp.run_for(8.0)
    assert -lp.pos[2] == pytest.approx(3.0, abs=0.05) and abs(lp.vel[2]) < 0.05


@pytest.mark.parametrize("px4", [True, False])
def test_a_hold_entered_while_accelerating_does_not_fly_back(px4):
    """Entered 0.5 s into a 2.5 m/s velocity step (still accelerating hard, tilted forward): the vehicle
    overruns the reference but stops where it can and holds there, without coming back (in SITL a
    follower's stop fault switched it to hold like this and it flew back 0.27 m towards the one behind)."""
    lp = cruising(px4, [0.0, 0.0, 0.0])
    v = np.array([2.5, 0.0, 0.0])

    def stream(loop):
        loop.fs.on_position_setpoint(PositionSetpoint(loop.t, np.full(3, np.nan), v, 0.0))

    lp.run_for(0.5, stream)
    assert 0.5 < lp.vel[0] < 2.0
    along, predicted_m, _ = brake(lp, Mode.LOITER if px4 else CopterMode.LOITER)
    assert fly_back_m(along) <= 0.1    # the velocity loop's lag from full braking (was 0.23-0.26 m)
    assert along[-1] >= predicted_m - 0.05
    assert np.linalg.norm(lp.vel) < 0.1
