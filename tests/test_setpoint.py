"""Setpoint maths: thesis closed forms as the feed-forward, limits, finiteness, hover thrust estimation."""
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


def track(ctrl, ref, q=(1, 0, 0, 0)):
    """Step with the measurement equal to the reference: only the feed-forward acts."""
    return ctrl.step(ref.t_s, 0.02, ref, ref.pos_ned_m, ref.vel_ned_mps, np.array(q, float))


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
    lim = SetpointLimits(tilt_max_rad=math.radians(20), thrust_min=0.1, thrust_max=0.8, acc_xy_max_mps2=20.0)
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
