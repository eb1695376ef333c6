"""Control elements and trajectories against closed forms (circle geometry, kinematics)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.elements import Element, TrajState, Trajectory, TransitionLimits, G_MPS2


def _traj(elements, **kw):
    return Trajectory(kw.pop("t0_s", 0.0), kw.pop("pos0", (0.0, 0.0, -2.0)), kw.pop("yaw0", 0.0), elements, **kw)


def test_straight_line_matches_constant_velocity():
    yaw = 0.7
    tr = _traj([Element(1.5, 0.0, 0.0, 4.0)], yaw0=yaw, t0_s=10.0)
    ts = np.linspace(10.0, 14.0, 33)
    pos, vel, acc, yawv, yr = tr.sample_many(ts)
    d = (ts - 10.0)[:, None] * 1.5 * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    np.testing.assert_allclose(pos, np.array([0, 0, -2.0]) + d, atol=1e-12)
    np.testing.assert_allclose(vel, np.tile([1.5 * math.cos(yaw), 1.5 * math.sin(yaw), 0.0], (33, 1)), atol=1e-12)
    np.testing.assert_allclose(acc, 0.0, atol=1e-12)
    np.testing.assert_allclose(yawv, yaw)
    np.testing.assert_allclose(yr, 0.0)
    assert tr.duration_s == 4.0 and tr.t_end_s == 14.0


def test_climb_is_up_and_ned_z_decreases():
    tr = _traj([Element(0.0, 0.8, 0.0, 2.5)])
    st = tr.sample(2.5)
    assert st.pos_ned_m[2] == pytest.approx(-2.0 - 2.0, abs=1e-12)
    assert st.vel_ned_mps[2] == pytest.approx(-0.8)
    assert st.v_nu_mps == pytest.approx(0.8)
    assert tr.arc_length_at(2.5) == pytest.approx(2.0)


@pytest.mark.parametrize("omega", [0.5, -0.5, 2.0])
def test_full_circle_returns_to_start_with_radius_v_over_omega(omega):
    v = 1.2
    T = 2 * math.pi / abs(omega)
    tr = _traj([Element(v, 0.0, omega, T)], yaw0=0.3)
    ts = np.linspace(0.0, T, 101)
    pos, vel, acc, yaw, _ = tr.sample_many(ts)
    np.testing.assert_allclose(pos[-1], pos[0], atol=1e-9)
    # centre: to the right of the heading for omega > 0 (NED, positive yaw rate turns right)
    r = v / omega
    right = np.array([-math.sin(0.3), math.cos(0.3), 0.0])
    centre = pos[0] + r * right
    np.testing.assert_allclose(np.linalg.norm(pos - centre, axis=1), abs(r), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(acc, axis=1), v * v / abs(r), atol=1e-9)  # v^2 / r
    # the acceleration points at the centre
    np.testing.assert_allclose((acc / np.linalg.norm(acc, axis=1)[:, None]),
                               (centre - pos) / abs(r), atol=1e-9)
    np.testing.assert_allclose(yaw[-1] - yaw[0], omega * T, atol=1e-12)
    assert tr.arc_length_at(T) == pytest.approx(2 * math.pi * abs(r), rel=1e-12)


def test_quarter_arc_end_point():
    v, om = 1.0, 0.25
    T = (math.pi / 2) / om
    tr = _traj([Element(v, 0.0, om, T)], pos0=(0, 0, 0))
    # start heading north, turn right by 90 deg: end at (R, R) heading east
    R = v / om
    np.testing.assert_allclose(tr.sample(T).pos_ned_m, [R, R, 0.0], atol=1e-12)
    np.testing.assert_allclose(tr.sample(T).vel_ned_mps, [0.0, v, 0.0], atol=1e-12)


def test_omega_to_zero_is_continuous():
    base = _traj([Element(1.0, 0.3, 0.0, 3.0)], v0_tau_mps=0.2, v0_nu_mps=0.0)
    ts = np.linspace(0, 3, 31)
    p0 = base.sample_many(ts)[0]
    for om in (1e-3, 1e-6, 1e-9, -1e-9):
        p = _traj([Element(1.0, 0.3, om, 3.0)], v0_tau_mps=0.2, v0_nu_mps=0.0).sample_many(ts)[0]
        # lateral displacement of an arc ~ v t^2 om / 2: linear in om, no jump at om = 0
        assert np.max(np.abs(p - p0)) <= 3.0 * abs(om) * 9 + 1e-12
    # both sides of the series threshold agree (|omega t| crosses 0.2 inside the element)
    tr = _traj([Element(1.0, 0.0, 0.1, 4.0)], v0_tau_mps=0.0)
    t = np.linspace(1.9, 2.1, 401)
    p = tr.sample_many(t)[0]
    assert np.max(np.abs(np.diff(p, 2, axis=0))) < 1e-6


def test_transition_ramp_respects_limits_and_closed_form():
    lim = TransitionLimits(a_max_mps2=5.0, tilt_max_rad=math.radians(15), a_vert_max_mps2=1.0)
    a_tau = G_MPS2 * math.tan(math.radians(15))  # tilt is the binding limit here
    assert lim.a_tau_max_mps2 == pytest.approx(a_tau)
    tr = _traj([Element(2.0, 0.5, 0.0, 3.0)], v0_tau_mps=0.0, v0_nu_mps=0.0, limits=lim)
    tr_ramp = max(2.0 / a_tau, 0.5 / 1.0)
    ts = np.linspace(0, 3, 3001)
    pos, vel, acc, _, _ = tr.sample_many(ts)
    horiz = np.linalg.norm(acc[:, :2], axis=1)
    assert horiz.max() <= a_tau + 1e-9 and np.abs(acc[:, 2]).max() <= 1.0 + 1e-9
    # both components reach their targets together at the end of the ramp
    st = tr.sample(tr_ramp)
    assert st.v_tau_mps == pytest.approx(2.0) and st.v_nu_mps == pytest.approx(0.5)
    # position: distance of a linear ramp then cruise
    x_end = 0.5 * 2.0 * tr_ramp + 2.0 * (3.0 - tr_ramp)
    assert tr.sample(3.0).pos_ned_m[0] == pytest.approx(x_end, abs=1e-12)
    # velocity is the derivative of position (finite differences, independent check)
    np.testing.assert_allclose(np.gradient(pos, ts, axis=0)[5:-5], vel[5:-5], atol=2e-3)


def test_short_element_cuts_the_ramp_and_next_starts_from_reached_speed():
    lim = TransitionLimits(a_max_mps2=1.0, tilt_max_rad=math.radians(30), a_vert_max_mps2=1.0)
    tr = _traj([Element(2.0, 0.0, 0.0, 0.5), Element(2.0, 0.0, 0.0, 2.0)], v0_tau_mps=0.0, limits=lim)
    assert tr.sample(0.5).v_tau_mps == pytest.approx(0.5)
    assert tr.sample(2.0).v_tau_mps == pytest.approx(2.0)
    assert tr.sample(1.0).acc_ned_mps2[0] == pytest.approx(1.0)


def test_ramp_inside_a_turn_has_velocity_derivative_acceleration():
    tr = _traj([Element(1.0, 0.0, 0.0, 1.0), Element(2.0, -0.3, -0.8, 3.0)])
    ts = np.linspace(0, 4, 4001)
    pos, vel, acc, _, _ = tr.sample_many(ts)
    np.testing.assert_allclose(np.gradient(pos, ts, axis=0)[5:-5], vel[5:-5], atol=1e-3)
    inner = (ts > 0.01) & (ts < 3.99) & (np.abs(ts - 1.0) > 0.01) & (np.abs(ts - 1.5) > 0.01)
    np.testing.assert_allclose(np.gradient(vel, ts, axis=0)[inner], acc[inner], atol=2e-3)


def test_arc_length_and_time_inverse():
    tr = _traj([Element(1.0, 0.0, 0.0, 1.0), Element(2.0, 0.5, 0.6, 2.0), Element(0.3, -0.4, -1.0, 2.0)],
               v0_tau_mps=0.0, v0_nu_mps=0.2)
    ts = np.linspace(0, 5, 201)
    s = tr.arc_length_at(ts)
    assert np.all(np.diff(s) >= 0)
    # independent reference: numerical integral of |velocity|
    pos, vel, *_ = tr.sample_many(np.linspace(0, 5, 200001))
    ref = np.trapezoid(np.linalg.norm(vel, axis=1), dx=5 / 200000)
    assert s[-1] == pytest.approx(ref, rel=1e-6)
    for t in ts[1:]:
        assert tr.time_at_arc_length(tr.arc_length_at(t)) == pytest.approx(t, abs=1e-9)
    assert tr.time_at_arc_length(-1.0) == 0.0
    # beyond the end: extrapolated at the final speed
    sp = math.hypot(0.3, 0.4)
    assert tr.time_at_arc_length(s[-1] + sp) == pytest.approx(6.0, abs=1e-9)


def test_out_of_range_sampling():
    tr = _traj([Element(1.0, 0.0, 0.5, 2.0)], t0_s=5.0)
    st = tr.sample(3.0)
    np.testing.assert_allclose(st.pos_ned_m, tr.pos0_ned_m)
    assert st.yaw_rate_radps == 0.0 and np.all(st.acc_ned_mps2 == 0)
    # after the end: continues on the same circle
    full = _traj([Element(1.0, 0.0, 0.5, 4.0)], t0_s=5.0)
    np.testing.assert_allclose(tr.sample(9.0).pos_ned_m, full.sample(9.0).pos_ned_m, atol=1e-12)


def test_serialisation_round_trip_exact():
    lim = TransitionLimits(1.7, 0.31, 1.1)
    tr = Trajectory(123.456, (1.0 / 3, -2.5, -7.125), 0.1234567890123,
                    [Element(1.1, 0.2, 0.3, 0.5), Element(0.7, -0.1, -0.9, 0.25)], 0.05, -0.2, lim)
    b = tr.to_bytes()
    back = Trajectory.from_bytes(b)
    assert back == tr
    assert back.to_bytes() == b
    ts = np.linspace(120, 125, 17)
    for a, c in zip(tr.sample_many(ts), back.sample_many(ts)):
        np.testing.assert_array_equal(a, c)
    with pytest.raises(ValueError):
        Trajectory.from_bytes(b[:-1])
    with pytest.raises(ValueError):
        Trajectory.from_bytes(b"XYZ" + b[3:])
    with pytest.raises(ValueError):
        Trajectory.from_bytes(b[:3] + bytes([99]) + b[4:])


def test_shifted_tail_flies_the_same_path():
    tr = _traj([Element(1.0, 0.0, 0.0, 1.0), Element(2.0, 0.5, 0.6, 2.0), Element(0.3, -0.4, -1.0, 2.0)],
               v0_tau_mps=0.0)
    for t in (0.1, 1.2, 3.0, 4.99):
        tail = tr.shifted_tail(t)
        assert tail.t0_s == t and tail.t_end_s == pytest.approx(tr.t_end_s)
        ts = np.linspace(t, 6.0, 50)
        for a, c in zip(tr.sample_many(ts)[:4], tail.sample_many(ts)[:4]):
            np.testing.assert_allclose(a, c, atol=1e-9)
    past = tr.shifted_tail(7.0, extend_s=2.0)
    assert past.duration_s == 2.0
    np.testing.assert_allclose(past.sample(8.0).pos_ned_m, tr.sample(8.0).pos_ned_m, atol=1e-9)


def test_hover_brakes_within_limits_and_stops():
    lim = TransitionLimits(2.0, math.radians(30), 1.0)
    st = TrajState(1.0, np.array([1.0, 2.0, -3.0]), np.array([0.0, 1.0, -0.5]), np.zeros(3), math.pi / 2, 0.0)
    h = Trajectory.stop_from_state(st, duration_s=3.0, limits=lim)
    end = h.sample(4.0)
    np.testing.assert_allclose(end.vel_ned_mps, 0.0, atol=1e-12)
    # braking distance v^2/(2a) with a common ramp time max(1/2, 0.5/1) = 0.5 s: 0.25 m east, 0.125 m up
    np.testing.assert_allclose(end.pos_ned_m, [1.0, 2.25, -3.125], atol=1e-12)
    np.testing.assert_allclose(h.sample(10.0).pos_ned_m, end.pos_ned_m, atol=1e-12)


def test_invalid_elements_rejected():
    with pytest.raises(ValueError):
        Element(1.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        Element(float("nan"), 0.0, 0.0, 1.0)


def test_sample_fast_is_sample_in_scalar_arithmetic():
    """The 60 Hz stream's scalar sampler gives the same states as ``sample`` (before, inside, after)."""
    tr = Trajectory(1.0, (0.0, 0.0, -2.0), 0.3, [Element(1.0, 0.1, 0.2, 0.5), Element(0.2, -0.3, -0.5, 0.5),
                                                 Element(1.3, 0.0, 0.0, 1.0)], 0.8, 0.1)
    for t in np.linspace(0.0, 5.0, 501):
        a, b = tr.sample(t), tr.sample_fast(t)
        for f in ("pos_ned_m", "vel_ned_mps", "acc_ned_mps2", "yaw_rad", "yaw_rate_radps", "t_s"):
            np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=0, atol=1e-12)


def test_vectorised_kernels_agree_with_the_scalar_ones_on_small_large_and_mixed_arguments():
    """``_e1_e2`` takes the power series below ``|x| = 0.2`` and the closed form above, on any mix of both
    (all small, all large, mixed, zero, any shape)."""
    from companion.core.elements import _e1_e2, _e1_e2_scalar

    rng = np.random.default_rng(3)
    cases = [np.zeros(5), rng.uniform(-0.19, 0.19, 7), rng.uniform(0.3, 6.0, 6) * rng.choice([-1, 1], 6),
             np.array([0.0, 0.05, -0.15, 0.2, 0.25, -3.0, 1e-9]), rng.uniform(-1, 1, (3, 4)), np.float64(0.1)]
    for x in cases:
        e1, e2 = _e1_e2(x)
        assert np.shape(e1) == np.shape(x) and np.shape(e2) == np.shape(x)
        for xi, a, b in zip(np.ravel(x), np.ravel(e1), np.ravel(e2)):
            s1, s2 = _e1_e2_scalar(float(xi))
            assert abs(a - s1) <= 3e-15 and abs(b - s2) <= 3e-15


def _e1_e2_term_by_term(x):
    """The series and closed forms summed the straightforward way (complex terms one by one): reference."""
    x = np.asarray(x, dtype=float)
    small = np.abs(x) < 0.2
    term = np.ones(x.shape, complex)
    e1 = np.zeros(x.shape, complex)
    e2 = np.zeros(x.shape, complex)
    for n in range(12):
        e1 = e1 + term / (n + 1)
        e2 = e2 + term / (n + 2)
        term = term * 1j * np.where(small, x, 0.0) / (n + 1)
    xl = np.where(small, 1.0, x)
    ex = np.exp(1j * xl)
    return (np.where(small, e1, (ex - 1.0) / (1j * xl)),
            np.where(small, e2, ex / (1j * xl) + (ex - 1.0) / (xl * xl)))


def test_vectorised_series_and_closed_forms_equal_the_term_by_term_sums():
    """``_e1_e2`` (polynomials in x^2 by one matrix product, closed forms in real arithmetic) equals the
    complex term-by-term sums to 1e-12 over the whole range the planners use (|x| <= 1.5 and beyond)."""
    from companion.core.elements import _e1_e2

    rng = np.random.default_rng(11)
    for x in (rng.uniform(-0.2, 0.2, 2000), rng.uniform(-1.5, 1.5, 2000), rng.uniform(-20.0, 20.0, (40, 50)),
              np.array([0.0, -0.0, 1e-300, 0.19999999, 0.2, -0.2, 0.20000001])):
        a1, a2 = _e1_e2(x)
        b1, b2 = _e1_e2_term_by_term(x)
        np.testing.assert_allclose(a1, b1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a2, b2, rtol=0, atol=1e-12)


def test_positions_many_is_the_position_output_of_sample_many():
    rng = np.random.default_rng(4)
    for _ in range(20):
        els = [Element(rng.uniform(0, 3), rng.uniform(-1, 1), rng.uniform(-1, 1) * rng.integers(0, 2), rng.uniform(0.1, 2))
               for _ in range(int(rng.integers(0, 6)))]
        tr = _traj(els, t0_s=1.0, v0_tau_mps=rng.uniform(0, 2), v0_nu_mps=0.0)
        ts = np.sort(rng.uniform(0.0, tr.t_end_s + 2.0, 37))   # before the start, during, after the end
        assert np.array_equal(tr.positions_many(ts), tr.sample_many(ts)[0])
        assert np.array_equal(tr.positions_many(2.0), tr.sample_many([2.0])[0])


def test_times_at_arc_length_is_time_at_arc_length_of_every_value():
    """The vectorised inverse arc length gives exactly the scalar one's times: before the start, on cruise
    and ramp pieces, past the end, and ``inf`` for a trajectory that ends stopped short of the distance."""
    rng = np.random.default_rng(21)
    for _ in range(300):
        els = [Element(rng.uniform(0, 2) * (rng.random() > 0.1), rng.uniform(-1, 1) * (rng.random() > 0.5),
                       rng.uniform(-1, 1) * (rng.random() > 0.5), rng.uniform(0.1, 2))
               for _ in range(int(rng.integers(0, 6)))]
        tr = _traj(els, t0_s=1.0, v0_tau_mps=rng.uniform(0, 2) * (rng.random() > 0.3),
                   v0_nu_mps=rng.uniform(-1, 1) * (rng.random() > 0.5))
        total = float(tr.arc_length_at(tr.t_end_s + 1.0))
        s = np.concatenate([rng.uniform(-1.0, 1.5 * total + 1.0, 40), [0.0, -0.0, total]])
        expect = np.array([tr.time_at_arc_length(v) for v in s])
        assert np.array_equal(tr.times_at_arc_length(s), expect)
    stopped = _traj([Element(0.0, 0.0, 0.0, 1.0)], t0_s=0.0, v0_tau_mps=0.0, v0_nu_mps=0.0)
    assert np.array_equal(stopped.times_at_arc_length([0.5, 0.0]), [math.inf, 0.0])
