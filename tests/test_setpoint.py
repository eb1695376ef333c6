"""Setpoint maths: thesis closed forms as the feed-forward, limits, finiteness, hover thrust estimation."""
import dataclasses
import math

import numpy as np
import pytest

from companion.core.elements import Element, Trajectory, TrajState
from companion.core.frames import euler_from_quat, quat_from_euler, quat_to_rotmat
from companion.onboard.setpoint import (G_MPS2, HoverEstimatorSettings, HoverThrustEstimator, SetpointController,
                                SetpointGains, SetpointLimits, attitude_from_acc)

HOVER = 0.5


def ref_state(pos=(0, 0, -2), vel=(0, 0, 0), acc=(0, 0, 0), yaw=0.0, yaw_rate=0.0, t=0.0):
    return TrajState(t, np.array(pos, float), np.array(vel, float), np.array(acc, float), yaw, yaw_rate)


def track(ctrl, ref, q=None):
    """Step with the measurement equal to the reference (level, at the reference yaw unless ``q`` is
    given): only the feed-forward acts."""
    q = quat_from_euler(0.0, 0.0, ref.yaw_rad) if q is None else np.array(q, float)
    return ctrl.step(ref.t_s, 0.02, ref, ref.pos_ned_m, ref.vel_ned_mps, q)


def test_hover_is_level_at_hover_thrust_with_reference_yaw():
    ctrl = SetpointController(SetpointGains(), HOVER, SetpointLimits())
    out = track(ctrl, ref_state(yaw=1.0))
    roll, pitch, yaw = euler_from_quat(out.quat_wxyz)
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert yaw == pytest.approx(1.0)
    assert out.thrust == pytest.approx(HOVER)
    assert out.tilt_rad == pytest.approx(0.0, abs=1e-12) and not out.saturated
    assert np.linalg.norm(out.quat_wxyz) == pytest.approx(1.0)


@pytest.mark.parametrize("a_tau", [0.5, 1.5, 3.0], ids=lambda a: f"a_tau={a}")
@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5], ids=lambda y: f"yaw={y}")
def test_thesis_pitch_and_thrust_for_tangential_acceleration(a_tau, yaw):
    """pitch = atan(a_tau/g) (nose down in FRD: negative), thrust = m g / cos -> hover / cos."""
    ctrl = SetpointController(hover_thrust_frac=HOVER)
    acc = a_tau * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    out = track(ctrl, ref_state(acc=acc, yaw=yaw))
    roll, pitch, psi = euler_from_quat(out.quat_wxyz)
    theta = math.atan(a_tau / G_MPS2)
    assert pitch == pytest.approx(-theta, abs=1e-9)
    assert roll == pytest.approx(0.0, abs=1e-9)
    assert psi == pytest.approx(math.atan2(math.sin(yaw), math.cos(yaw)), abs=1e-9)
    assert out.thrust == pytest.approx(HOVER / math.cos(theta), rel=1e-9)
    assert out.tilt_rad == pytest.approx(theta, abs=1e-9)


@pytest.mark.parametrize("v_tau,radius", [(1.0, 3.0), (2.0, 4.0), (3.0, 5.0)], ids=lambda x: str(x))
def test_thesis_roll_for_a_steady_turn_from_an_element(v_tau, radius):
    """A right turn at v_tau on radius r: roll = atan(v_tau^2/(r g)), thrust = hover / cos(roll)."""
    omega = v_tau / radius
    traj = Trajectory(0.0, np.array([0.0, 0.0, -3.0]), 0.3, (Element(v_tau, 0.0, omega, 10.0),))
    ref = traj.sample(4.0)
    ctrl = SetpointController(hover_thrust_frac=HOVER)
    out = track(ctrl, ref)
    roll, pitch, yaw = euler_from_quat(out.quat_wxyz)
    phi = math.atan(v_tau ** 2 / (radius * G_MPS2))
    assert roll == pytest.approx(phi, abs=1e-6)
    assert pitch == pytest.approx(0.0, abs=1e-6)
    assert yaw == pytest.approx(float(np.angle(np.exp(1j * ref.yaw_rad))), abs=1e-9)
    assert out.thrust == pytest.approx(HOVER / math.cos(phi), rel=1e-6)
    # the yaw-rate feed-forward in the body frame of a banked vehicle: [0, sin(phi), cos(phi)] * omega
    q_banked = quat_from_euler(phi, 0.0, ref.yaw_rad)
    out2 = track(SetpointController(hover_thrust_frac=HOVER), ref, q_banked)
    assert out2.body_rates_radps == pytest.approx([0.0, math.sin(phi) * omega, math.cos(phi) * omega], abs=1e-9)


def test_climb_acceleration_changes_thrust_only():
    ctrl = SetpointController(hover_thrust_frac=HOVER)
    out = track(ctrl, ref_state(acc=(0, 0, -2.0)))
    assert out.thrust == pytest.approx(HOVER * (G_MPS2 + 2.0) / G_MPS2)
    assert out.tilt_rad == pytest.approx(0.0, abs=1e-12)


def test_body_z_axis_is_along_the_required_specific_force():
    rng = np.random.default_rng(3)
    for _ in range(50):
        acc = rng.uniform(-3, 3, 3)
        R, thrust, tilt, sat = attitude_from_acc(acc, rng.uniform(-3, 3), HOVER)
        f = acc - np.array([0, 0, G_MPS2])
        if not sat:
            assert R[:, 2] == pytest.approx(-f / np.linalg.norm(f), abs=1e-12)
            assert thrust == pytest.approx(HOVER * np.linalg.norm(f) / G_MPS2)
        assert R.T @ R == pytest.approx(np.eye(3), abs=1e-12) and np.linalg.det(R) == pytest.approx(1.0)


def test_position_and_velocity_errors_push_back():
    ctrl = SetpointController(SetpointGains(), HOVER)
    ref = ref_state(pos=(0, 0, -2))
    # vehicle 0.5 m south of and 0.2 m below the reference: pitch nose down (to go north), more thrust
    out = ctrl.step(0.0, 0.02, ref, np.array([-0.5, 0, -1.8]), np.zeros(3), np.array([1.0, 0, 0, 0]))
    roll, pitch, _ = euler_from_quat(out.quat_wxyz)
    assert pitch < 0 and abs(roll) < 1e-12 and out.thrust > HOVER
    # moving east too fast: roll left (negative)
    out = ctrl.step(0.0, 0.02, ref, np.array([0, 0, -2.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0, 0]))
    roll, _, _ = euler_from_quat(out.quat_wxyz)
    assert roll < 0


def test_tilt_limit_keeps_vertical_and_thrust_is_clipped():
    lim = SetpointLimits(tilt_max_rad=math.radians(20), thrust_min=0.1, thrust_max=0.8, acc_xy_max_mps2=20.0,
                         v_xy_max_mps=math.inf, v_up_max_mps=math.inf, v_down_max_mps=math.inf)
    ctrl = SetpointController(SetpointGains(ff_tau_s=0.0), hover_thrust_frac=HOVER, limits=lim)
    out = track(ctrl, ref_state(acc=(8.0, 0, 0)))
    assert out.saturated and out.tilt_rad == pytest.approx(math.radians(20))
    R = quat_to_rotmat(out.quat_wxyz)
    # vertical component of the thrust still balances gravity
    assert out.thrust * R[2, 2] == pytest.approx(HOVER, rel=1e-9)
    out = track(ctrl, ref_state(acc=(0, 0, -15.0)))          # hard climb: thrust clipped at max
    assert out.saturated and out.thrust == pytest.approx(0.8)
    out = track(ctrl, ref_state(acc=(0, 0, 20.0)))           # "fall faster than g": clipped, still up
    assert out.saturated and 0.1 <= out.thrust < HOVER and out.tilt_rad == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("what", ["ref_pos", "ref_acc", "yaw", "meas_pos", "meas_vel", "dt", "inf"])
def test_non_finite_input_gives_level_hover_and_saturated(what):
    ctrl = SetpointController(hover_thrust_frac=HOVER)
    track(ctrl, ref_state(yaw=0.4))
    ref = ref_state(yaw=0.4)
    pos, vel, dt = np.zeros(3), np.zeros(3), 0.02
    nan = math.nan
    if what == "ref_pos":
        ref = ref_state(pos=(nan, 0, 0), yaw=0.4)
    elif what == "ref_acc":
        ref = ref_state(acc=(0, nan, 0), yaw=0.4)
    elif what == "yaw":
        ref = ref_state(yaw=nan)
    elif what == "meas_pos":
        pos = np.array([0, 0, nan])
    elif what == "meas_vel":
        vel = np.array([nan, 0, 0])
    elif what == "dt":
        dt = nan
    else:
        pos = np.array([math.inf, 0, 0])
    out = ctrl.step(1.0, dt, ref, pos, vel, np.array([1.0, 0, 0, 0]))
    assert out.saturated
    assert np.isfinite(out.quat_wxyz).all() and math.isfinite(out.thrust) and np.isfinite(out.body_rates).all()
    roll, pitch, yaw = euler_from_quat(out.quat_wxyz)
    assert (roll, pitch) == pytest.approx((0, 0), abs=1e-12) and yaw == pytest.approx(0.4)
    assert out.thrust == pytest.approx(HOVER)
    assert ctrl.nonfinite_inputs == 1


def test_integral_absorbs_a_hover_thrust_error_in_a_vertical_simulation():
    """True hover 0.49, controller told 0.5: the z integral removes the steady altitude error."""
    true_hover, dt = 0.49, 0.02
    ctrl = SetpointController(hover_thrust_frac=0.5)
    ref = ref_state(pos=(0, 0, -2))
    z, vz = -2.0, 0.0
    for k in range(int(30 / dt)):
        out = ctrl.step(k * dt, dt, ref, np.array([0, 0, z]), np.array([0, 0, vz]), np.array([1.0, 0, 0, 0]))
        az = G_MPS2 - G_MPS2 * out.thrust / true_hover
        vz += az * dt
        z += vz * dt
    assert abs(z + 2.0) < 0.01
    # the vehicle needs less thrust than told: the integral asks for g (1 - 0.49/0.5) downwards
    assert ctrl.integ_z_mps2 == pytest.approx(G_MPS2 * (1 - true_hover / 0.5), rel=1e-3)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        SetpointLimits(thrust_min=0.9, thrust_max=0.5)
    with pytest.raises(ValueError):
        SetpointGains(kp_xy_ps2=-1)
    with pytest.raises(ValueError):
        SetpointController(hover_thrust_frac=1.2)


# -- hover thrust estimator --------------------------------------------------------------------------
def synthetic_flight(true_hover, seconds, rng, dt=0.02, noise_v=0.02, tilt=0.1, t0=0.0):
    """Vertical dynamics under a varying commanded thrust, with noisy velocity measurements."""
    q = quat_from_euler(tilt, 0.0, 0.0)
    cos_tilt = math.cos(tilt)
    v = 0.0
    for k in range(int(seconds / dt)):
        t = t0 + k * dt
        thrust = true_hover / cos_tilt * (1.0 + 0.08 * math.sin(0.7 * t)) + 0.5 * v * true_hover / G_MPS2
        yield t, thrust, q, v + rng.normal(0, noise_v)
        v += (G_MPS2 - G_MPS2 * thrust * cos_tilt / true_hover) * dt


def test_hover_estimator_converges_slowly_to_the_true_value():
    rng = np.random.default_rng(0)
    est = HoverThrustEstimator(HoverEstimatorSettings(initial=0.5))
    history = []
    for t, thr, q, vz in synthetic_flight(0.489, 40.0, rng):
        history.append((t, est.update(t, thr, q, vz, in_air=True)))
    h = dict(history)
    assert abs(history[-1][1] - 0.489) < 0.002
    # slow: after 1 s it has moved less than half of the way
    early = [e for t, e in history if t <= 1.0][-1]
    assert abs(early - 0.5) < 0.5 * 0.011
    assert est.accepted_windows > 50
    assert all(0.4 <= e <= 0.6 for e in h.values())


def test_hover_estimator_ignores_ground_bad_input_and_stays_bounded():
    s = HoverEstimatorSettings(initial=0.5, max_dev=0.05)
    est = HoverThrustEstimator(s)
    q = np.array([1.0, 0, 0, 0])
    # on the ground, thrust at idle and zero velocity would read as a tiny hover thrust: ignored
    for k in range(500):
        est.update(k * 0.02, 0.05, q, 0.0, in_air=False)
    assert est.hover_thrust == 0.5
    for k in range(100):
        est.update(k * 0.02, math.nan, q, 0.0, in_air=True)
        est.update(k * 0.02, 0.5, [math.nan] * 4, 0.0, in_air=True)
    assert est.hover_thrust == 0.5
    # a vehicle that would need 0.3 (far outside the plausible band): clipped at initial - max_dev
    rng = np.random.default_rng(1)
    for t, thr, qq, vz in synthetic_flight(0.3, 60.0, rng, tilt=0.0):
        est.update(t, thr, qq, vz, in_air=True)
    assert est.hover_thrust == pytest.approx(0.45)


def test_feed_forward_step_is_smoothed_and_then_reached():
    """A plan's speed ramp steps the reference acceleration: the tilt setpoint must rise smoothly."""
    ctrl = SetpointController(SetpointGains(ff_tau_s=0.15), hover_thrust_frac=HOVER)
    track(ctrl, ref_state(acc=(0.0, 0, 0)))
    a = 2.0
    full = math.atan(a / 9.81)
    first = track(ctrl, ref_state(acc=(a, 0, 0)))
    assert 0.0 < first.tilt_rad < 0.2 * full
    for _ in range(2, 60):                       # 1.2 s = 8 time constants
        out = track(ctrl, ref_state(acc=(a, 0, 0)))
    assert out.tilt_rad == pytest.approx(full, rel=1e-3)
    ctrl.reset()                                 # re-taking control starts from the reference itself
    again = track(ctrl, ref_state(acc=(a, 0, 0)))
    assert again.tilt_rad == pytest.approx(full, rel=1e-3)


# -- hard limits: the plan asks for more than [limits] allows ------------------------------------------
LIM = SetpointLimits(v_xy_max_mps=1.5, v_up_max_mps=1.0, v_down_max_mps=0.7,
                     yaw_rate_max_radps=math.radians(60.0))


def fly_point_mass(ctrl, traj, seconds, dt=0.02, pos0=None):
    """Closed loop with a vehicle that flies the commanded acceleration exactly; returns the velocities,
    the commanded velocities, the commanded yaws and the outputs."""
    s0 = traj.sample(traj.t0_s)
    p = np.array(s0.pos_ned_m if pos0 is None else pos0, float)
    v = np.zeros(3)
    vels, cmds, yaws, outs = [], [], [], []
    for k in range(int(seconds / dt)):
        t = traj.t0_s + k * dt
        out = ctrl.step(t, dt, traj.sample(t), p, v, quat_from_euler(0.0, 0.0, ctrl._last_yaw_rad))
        v = v + out.acc_cmd_ned_mps2 * dt
        p = p + v * dt
        vels.append(v.copy())
        cmds.append(out.vel_cmd_ned_mps)
        yaws.append(out.yaw_cmd_rad)
        outs.append(out)
    return np.array(vels), np.array(cmds), np.array(yaws), outs


def test_a_plan_faster_than_the_horizontal_limit_is_clipped():
    """The plan cruises at 3 m/s (2x the limit): neither the reference nor the chasing feedback make the
    vehicle fly faster than 1.5 m/s, and the clip is reported."""
    traj = Trajectory(0.0, np.array([0.0, 0.0, -3.0]), 0.0, (Element(3.0, 0.0, 0.0, 20.0),), v0_tau_mps=0.0)
    ctrl = SetpointController(SetpointGains(), HOVER, LIM)
    vels, cmds, _, outs = fly_point_mass(ctrl, traj, 15.0)
    speed = np.hypot(vels[:, 0], vels[:, 1])
    assert np.hypot(cmds[:, 0], cmds[:, 1]).max() <= 1.5 + 1e-9
    assert speed.max() <= 1.5 + 1e-6
    assert speed[-1] == pytest.approx(1.5, abs=0.01)          # it does fly at the limit, not below
    assert any("v_xy" in o.bound and o.saturated for o in outs)
    # the same plan without the limit flies at 3 m/s: the limit, not the gains, made the difference
    free = SetpointController(SetpointGains(), HOVER, SetpointLimits(v_xy_max_mps=math.inf))
    assert np.hypot(*fly_point_mass(free, traj, 15.0)[0][-1, :2]) == pytest.approx(3.0, abs=0.05)


def test_position_feedback_alone_cannot_exceed_the_limit():
    """Hovering reference 20 m away (a re-plan jump, a big tracking error): the feedback asks for the
    limit at most, and a vehicle already too fast is braked."""
    ref = ref_state(pos=(20.0, 0.0, -3.0))
    ctrl = SetpointController(SetpointGains(), HOVER, LIM)
    out = ctrl.step(0.0, 0.02, ref, np.array([0.0, 0.0, -3.0]), np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert out.vel_cmd_ned_mps[:2] == pytest.approx([1.5, 0.0]) and "v_xy" in out.bound
    out = ctrl.step(0.02, 0.02, ref, np.array([0.0, 0.0, -3.0]), np.array([3.0, 0.0, 0.0]),
                    np.array([1.0, 0, 0, 0]))
    assert out.acc_cmd_ned_mps2[0] < 0                        # 3 m/s towards the target: slow down
    pitch = euler_from_quat(out.quat_wxyz)[1]
    assert pitch > 0                                         # nose up (FRD): braking


@pytest.mark.parametrize("v_nu,limit,what", [(2.5, 1.0, "v_up"), (-2.0, 0.7, "v_down")],
                         ids=["climb", "descent"])
def test_a_plan_climbing_or_descending_faster_than_the_limit_is_clipped(v_nu, limit, what):
    traj = Trajectory(0.0, np.array([0.0, 0.0, -10.0]), 0.0, (Element(0.5, v_nu, 0.0, 20.0),),
                      v0_tau_mps=0.0, v0_nu_mps=0.0)
    ctrl = SetpointController(SetpointGains(), HOVER, LIM)
    vels, cmds, _, outs = fly_point_mass(ctrl, traj, 6.0)
    vz_up = -vels[:, 2]
    sign = 1.0 if v_nu > 0 else -1.0
    assert (sign * -cmds[:, 2]).max() <= limit + 1e-9
    assert (sign * vz_up).max() <= limit + 1e-6
    assert sign * vz_up[-1] == pytest.approx(limit, abs=0.02)
    assert any(what in o.bound for o in outs)
    # the z integrator does not wind up while the vertical limit binds
    assert abs(ctrl.integ_z_mps2) < 0.05


def test_a_plan_turning_faster_than_the_yaw_rate_limit_is_clipped():
    """A plan turning at 2 rad/s (limit 60 deg/s = 1.05 rad/s): the feed-forward yaw rate is clipped and
    the commanded yaw never moves faster than the limit."""
    traj = Trajectory(0.0, np.array([0.0, 0.0, -3.0]), 0.0, (Element(1.0, 0.0, 2.0, 10.0),))
    ctrl = SetpointController(SetpointGains(), HOVER, LIM)
    dt = 0.02
    _, _, yaws, outs = fly_point_mass(ctrl, traj, 3.0, dt)
    rates = np.diff(np.unwrap(yaws)) / dt
    assert np.abs(rates).max() <= math.radians(60.0) + 1e-9
    assert rates[-1] == pytest.approx(math.radians(60.0), rel=1e-6)
    assert all(abs(o.body_rates_radps[2]) <= math.radians(60.0) + 1e-9 for o in outs)
    assert all("yaw_rate" in o.bound for o in outs[1:])


def test_a_yaw_step_is_slewed_at_the_limit_starting_from_the_measured_yaw():
    ctrl = SetpointController(SetpointGains(), HOVER, LIM)
    ref = ref_state(yaw=1.5)
    level = np.array([1.0, 0, 0, 0])                         # the vehicle points north
    out = ctrl.step(0.0, 0.1, ref, ref.pos_ned_m, np.zeros(3), level)
    assert out.yaw_cmd_rad == pytest.approx(math.radians(6.0))   # 60 deg/s for 0.1 s
    assert "yaw_rate" in out.bound
    assert euler_from_quat(out.quat_wxyz)[2] == pytest.approx(math.radians(6.0))
    for k in range(30):
        out = ctrl.step(0.1 * (k + 1), 0.1, ref, ref.pos_ned_m, np.zeros(3), level)
    assert out.yaw_cmd_rad == pytest.approx(1.5) and "yaw_rate" not in out.bound


def test_within_the_limits_the_velocity_loop_is_the_plain_pd():
    """Nothing binds: the output equals kp e_p + kv e_v + feed-forward (the loop form changes nothing)."""
    g = SetpointGains(ff_tau_s=0.0, ki_z_ps3=0.0)
    ctrl = SetpointController(g, HOVER, LIM)
    ref = ref_state(pos=(1.0, 0.5, -2.0), vel=(0.8, 0.3, -0.2), acc=(0.2, -0.1, 0.1))
    p, v = np.array([0.9, 0.6, -2.1]), np.array([0.7, 0.2, -0.1])
    out = ctrl.step(0.0, 0.02, ref, p, v, np.array([1.0, 0, 0, 0]))
    kp = np.array([g.kp_xy_ps2, g.kp_xy_ps2, g.kp_z_ps2])
    kv = np.array([g.kv_xy_ps, g.kv_xy_ps, g.kv_z_ps])
    expect = ref.acc_ned_mps2 + kp * (ref.pos_ned_m - p) + kv * (ref.vel_ned_mps - v)
    assert out.acc_cmd_ned_mps2 == pytest.approx(expect, abs=1e-12)
    assert out.bound == frozenset() and not out.saturated


def test_limits_must_be_positive():
    for name in ("v_xy_max_mps", "v_up_max_mps", "v_down_max_mps", "yaw_rate_max_radps"):
        for bad in (0.0, -1.0, math.nan):
            with pytest.raises(ValueError, match=name):
                SetpointLimits(**{name: bad})


def test_a_fast_turn_is_flown_no_faster_than_the_limit():
    """3 m/s on a 6 m radius (limit 1.5 m/s): the turn is kept, the speed is the limit."""
    traj = Trajectory(0.0, np.array([0.0, 0.0, -3.0]), 0.0, (Element(3.0, 0.0, 0.5, 30.0),), v0_tau_mps=0.0)
    lim = dataclasses.replace(LIM, yaw_rate_max_radps=math.radians(90.0))
    ctrl = SetpointController(SetpointGains(), HOVER, lim)
    vels, cmds, _, _ = fly_point_mass(ctrl, traj, 20.0)
    speed = np.hypot(vels[:, 0], vels[:, 1])
    assert speed.max() <= 1.5 + 1e-3
    assert speed[len(speed) // 2:].min() > 1.3                  # it keeps flying, close to the limit


def test_commanded_velocity_is_within_the_limits_for_any_input():
    rng = np.random.default_rng(11)
    ctrl = SetpointController(SetpointGains(), HOVER, LIM)
    for k in range(300):
        ref = ref_state(pos=rng.uniform(-30, 30, 3), vel=rng.uniform(-6, 6, 3), acc=rng.uniform(-6, 6, 3),
                        yaw=rng.uniform(-4, 4), yaw_rate=rng.uniform(-5, 5))
        q = quat_from_euler(rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-4, 4))
        out = ctrl.step(0.02 * k, 0.02, ref, rng.uniform(-30, 30, 3), rng.uniform(-4, 4, 3), q)
        vc = out.vel_cmd_ned_mps
        assert math.hypot(vc[0], vc[1]) <= 1.5 + 1e-9 and -1.0 - 1e-9 <= vc[2] <= 0.7 + 1e-9
        yaw_rate_ned = (quat_to_rotmat(q) @ out.body_rates_radps)[2]
        assert abs(yaw_rate_ned) <= LIM.yaw_rate_max_radps + 1e-9
        assert np.isfinite(out.quat_wxyz).all() and LIM.thrust_min <= out.thrust <= LIM.thrust_max


def test_tilt_compensation_is_applied_once_chosen_by_the_autopilot():
    """PX4 wants the whole thrust (h / cos tilt in a level turn); ArduPilot boosts by 1/cos itself."""
    import math as _m

    from companion.onboard.mavlink_link import ArduPilotPersonality, Personality
    from companion.onboard.setpoint import attitude_from_acc

    acc = np.array([3.0, 0.0, 0.0])          # level acceleration: tilt atan(3/9.81)
    _, t_px4, tilt, _ = attitude_from_acc(acc, 0.0, 0.5, tilt_compensation=Personality.thrust_tilt_compensation)
    _, t_ap, tilt2, _ = attitude_from_acc(acc, 0.0, 0.5,
                                          tilt_compensation=ArduPilotPersonality.thrust_tilt_compensation)
    assert tilt == pytest.approx(tilt2) and tilt == pytest.approx(_m.atan(3.0 / 9.81))
    assert t_px4 == pytest.approx(0.5 / _m.cos(tilt))
    assert t_ap == pytest.approx(0.5)               # the autopilot's angle boost restores 0.5 / cos(tilt)
    assert t_ap / _m.cos(tilt) == pytest.approx(t_px4)
    # level hover: identical
    assert attitude_from_acc(np.zeros(3), 0.0, 0.4, tilt_compensation=False)[1] == pytest.approx(0.4)


def test_fast_rotation_helpers_match_the_frames_module():
    """The stream's scalar rotation helpers give what companion.core.frames gives (w >= 0)."""
    from companion.core.frames import quat_to_rotmat, rotmat_to_quat
    from companion.onboard.setpoint import _cross, _last_row_of_rotmat, _rotmat_to_quat

    rng = np.random.default_rng(3)
    for _ in range(2000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_rotmat(q)
        np.testing.assert_allclose(_rotmat_to_quat(R), rotmat_to_quat(R), atol=1e-12)
        np.testing.assert_allclose(_last_row_of_rotmat(q), R[2], atol=1e-12)
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(_cross(a, b), np.cross(a, b), atol=1e-12)
