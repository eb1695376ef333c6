"""The plant against analytic cases and an independent high-accuracy integrator."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sim.maneuver import accelerate_then_turn, ideal_end_state
from sim.physics import (Disturbances, Plant, QuadParams, derivatives, quat_to_rotmat_batch, rk4_step)

P = QuadParams()
I = np.array(P.inertia_kg_m2)


def fly(segs, dt, X=None):
    X = Plant.at_rest([[0.0, 0.0, 0.0]]) if X is None else X
    for s in segs:
        for _ in range(round((s.t1_s - s.t0_s) / dt)):
            X = rk4_step(X, dt, np.array([s.thrust_n]), np.array([s.moment_nm]), np.zeros((1, 3)), P.mass_kg, I)
    return X


def test_hover_thrust_fraction_is_weight_over_max_thrust():
    assert P.hover_thrust_fraction == pytest.approx(P.mass_kg * 9.81 / P.max_thrust_n)
    assert QuadParams(max_thrust_n=100.0).hover_thrust_fraction == pytest.approx(4.34 * 9.81 / 100.0)
    with pytest.raises(ValueError):
        QuadParams(max_thrust_n=10.0)  # cannot lift the vehicle


def test_hover_is_an_equilibrium():
    plant = Plant(P, Plant.at_rest([[1.0, 2.0, -5.0]], [0.7]))
    for _ in range(2500):  # 10 s
        plant.step(0.004, np.array([P.hover_thrust_fraction]), np.zeros((1, 3)))
    np.testing.assert_allclose(plant.X[0, 0:3], [1.0, 2.0, -5.0], atol=1e-9)
    np.testing.assert_allclose(plant.X[0, 3:6], 0.0, atol=1e-9)


def test_free_fall_matches_closed_form_and_stops_at_the_ground():
    plant = Plant(P, Plant.at_rest([[0.0, 0.0, -20.0]]))
    for _ in range(250):  # 1 s of free fall
        plant.step(0.004, np.zeros(1), np.zeros((1, 3)))
    assert plant.X[0, 2] == pytest.approx(-20.0 + 0.5 * 9.81 * 1.0**2, abs=1e-9)
    assert plant.X[0, 5] == pytest.approx(9.81, abs=1e-9)
    for _ in range(1000):
        plant.step(0.004, np.zeros(1), np.zeros((1, 3)))
    assert plant.X[0, 2] == 0.0 and plant.on_ground[0]          # rests, cannot fall through
    assert np.all(plant.X[0, 3:6] == 0.0)
    assert plant.max_touchdown_speed_mps[0] == pytest.approx(math.sqrt(2 * 9.81 * 20.0), rel=0.02)


def test_vehicle_on_ground_lifts_off_only_with_enough_thrust():
    plant = Plant(P, Plant.at_rest([[0.0, 0.0, 0.0]]))
    for _ in range(100):
        plant.step(0.004, np.array([0.9 * P.hover_thrust_fraction]), np.array([[0.5, 0.0, 0.0]]))
    assert plant.X[0, 2] == 0.0 and plant.on_ground[0]
    np.testing.assert_allclose(plant.X[0, 6:10], [1, 0, 0, 0], atol=1e-12)  # stays level on the ground
    for _ in range(250):
        plant.step(0.004, np.array([1.2 * P.hover_thrust_fraction]), np.zeros((1, 3)))
    # 1 s at 1.2 x hover: climbs 0.5 * 0.2 g t^2
    assert -plant.X[0, 2] == pytest.approx(0.5 * 0.2 * 9.81, rel=0.02)
    assert not plant.on_ground[0]


def test_thrust_is_limited_to_max_thrust():
    plant = Plant(P, Plant.at_rest([[0.0, 0.0, -50.0]]))
    plant.step(0.004, np.array([5.0]), np.zeros((1, 3)))
    assert plant.thrust_act_n[0] == pytest.approx(P.max_thrust_n)


def test_motor_lag_is_first_order():
    p = QuadParams(motor_tau_s=0.05)
    plant = Plant(p, Plant.at_rest([[0.0, 0.0, -50.0]]))
    for _ in range(int(0.05 / 0.001)):
        plant.step(0.001, np.array([0.5]), np.zeros((1, 3)))
    assert plant.thrust_act_n[0] == pytest.approx(0.5 * p.max_thrust_n * (1 - math.exp(-1)), rel=1e-3)


def test_wind_is_seeded_and_off_by_default():
    assert not Disturbances().enabled
    a = Disturbances((1.0, 0.0, 0.0), 0.5, seed=3).wind(2, 0.01)
    b = Disturbances((1.0, 0.0, 0.0), 0.5, seed=3).wind(2, 0.01)
    np.testing.assert_array_equal(a, b)
    plant = Plant(QuadParams(drag_nspm=0.3), Plant.at_rest([[0.0, 0.0, -10.0]]), Disturbances((2.0, 0.0, 0.0)))
    for _ in range(2500):
        plant.step(0.004, np.array([0.5]), np.zeros((1, 3)))
    assert plant.X[0, 3] > 0.5  # drifts downwind


def test_rk4_is_fourth_order_and_stays_on_so3():
    """Against scipy's DOP853 at tight tolerances on a tumbling, thrusting vehicle."""
    X0 = Plant.at_rest([[0.0, 0.0, -10.0]])
    X0[0, 10:13] = [1.0, -0.5, 0.8]
    f, M = np.array([30.0]), np.array([[0.02, -0.01, 0.03]])

    def rhs(t, x):
        return derivatives(x[None, :], f, M, np.zeros((1, 3)), P.mass_kg, I)[0]

    ref = solve_ivp(rhs, (0, 2.0), X0[0], method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    errs = []
    for dt in (0.02, 0.01):
        X = X0.copy()
        for _ in range(round(2.0 / dt)):
            X = rk4_step(X, dt, f, M, np.zeros((1, 3)), P.mass_kg, I)
        errs.append(np.linalg.norm(X[0, :3] - ref[:3]))
        assert np.linalg.norm(X[0, 6:10]) == pytest.approx(1.0, abs=1e-14)
        R = quat_to_rotmat_batch(X[:, 6:10])[0]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-13)
    assert errs[0] / errs[1] > 12  # ~16 for a 4th-order method


def test_accelerate_then_turn_reaches_the_thesis_end_point():
    """Thesis §4.3.1: open-loop tilt/turn manoeuvre ends near [3, 2, 0] (NED, right turn), v = 0.6 m/s east."""
    ideal = ideal_end_state()
    X = fly(accelerate_then_turn(), 0.005)
    pos, vel, q = X[0, 0:3], X[0, 3:6], X[0, 6:10]
    yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
    # the thesis saw ~0.12 m from the ideal point; the difference is the finite tilt transients
    assert np.linalg.norm(pos - ideal["pos_ned_m"]) < 0.25
    assert abs(pos[2]) < 0.01                          # altitude held
    np.testing.assert_allclose(vel, ideal["vel_ned_mps"], atol=0.05)
    assert yaw == pytest.approx(ideal["yaw_rad"], abs=math.radians(1.0))
    np.testing.assert_allclose(X[0, 10:13], 0.0, atol=1e-3)  # rotation stopped
