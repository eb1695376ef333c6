"""Emulated autopilot inner loop (pure code): attitude/rate control and a simple position controller.

The attitude controller is the geometric SO(3) controller of Lee, Leok and McClamroch (the thesis'
reference [10]), batched over vehicles. Gains are set from a natural frequency and damping per axis so
that a 5 degree roll step reaches 90 % in about 0.4 s with a few percent overshoot, as measured on PX4
SITL (docs/MAVLINK.md section C).

The position controller (used by AUTO modes: takeoff, loiter, land, RTL, and by offboard position
setpoints) is a cascaded P (position -> velocity) / PI (velocity -> acceleration) loop whose acceleration
is turned into a thrust vector with the hover-thrust feed-forward from the MPC_THR_HOVER parameter, like
PX4's multicopter position controller.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .physics import G_MPS2, quat_to_rotmat_batch


@dataclass(frozen=True)
class AttitudeGains:
    """Natural frequency [rad/s] and damping of the attitude loop, per body axis."""

    omega_n_radps: tuple[float, float, float] = (7.0, 7.0, 4.0)
    zeta: tuple[float, float, float] = (0.8, 0.8, 0.9)
    rate_omega_radps: tuple[float, float, float] = (25.0, 25.0, 12.0)  # body-rate mode bandwidth


def _vee(S):
    return np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=1)


def attitude_control(R: np.ndarray, omega: np.ndarray, R_des: np.ndarray, rates_des: np.ndarray,
                     use_rates: np.ndarray, inertia: np.ndarray, gains: AttitudeGains) -> np.ndarray:
    """Body moments ``(n,3)`` [N m] that track ``R_des`` (or pure body rates where ``use_rates``).

    Parameters
    ----------
    R, R_des : (n,3,3) current and desired rotation (body -> NED).
    omega, rates_des : (n,3) current and feed-forward/desired body rates [rad/s].
    use_rates : (n,) bool; True selects body-rate tracking (attitude ignored).
    """
    wn = np.asarray(gains.omega_n_radps)
    kR = inertia * wn ** 2
    kW = inertia * 2.0 * np.asarray(gains.zeta) * wn
    kRate = inertia * np.asarray(gains.rate_omega_radps)
    E = np.matmul(np.swapaxes(R_des, 1, 2), R)          # Rd^T R
    # vee(E - E^T) / 2
    eR = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=1)
    om_des_body = np.matmul(rates_des[:, None, :], E)[:, 0, :]   # (R^T Rd) rates = E^T rates
    Jw = inertia * omega
    gyro = np.stack([omega[:, 1] * Jw[:, 2] - omega[:, 2] * Jw[:, 1],
                     omega[:, 2] * Jw[:, 0] - omega[:, 0] * Jw[:, 2],
                     omega[:, 0] * Jw[:, 1] - omega[:, 1] * Jw[:, 0]], axis=1)
    M_att = gyro - kR * eR - kW * (omega - om_des_body)
    if not use_rates.any():
        return M_att
    M_rate = gyro - kRate * (omega - rates_des)
    return np.where(use_rates[:, None], M_rate, M_att)


def quat_to_rotmat(q):
    return quat_to_rotmat_batch(np.asarray(q, float)[None, :])[0]


@dataclass(frozen=True)
class PositionGains:
    kp_xy: float = 1.0        # 1/s, position error -> velocity
    kp_z: float = 1.2
    kv_xy: float = 2.0        # 1/s, velocity error -> acceleration
    kv_z: float = 3.0
    ki_z: float = 1.0         # 1/s^2, vertical velocity integral (absorbs hover-thrust error)
    ki_xy: float = 0.2
    tilt_max_rad: float = np.radians(35.0)
    acc_xy_max_mps2: float = 4.0
    int_limit_mps2: float = 3.0


@dataclass
class PositionControllerState:
    integ_ned_mps2: np.ndarray

    @staticmethod
    def zero() -> "PositionControllerState":
        return PositionControllerState(np.zeros(3))


def velocity_setpoint(pos_ned_m, target_ned_m, vel_ff_ned_mps, vxy_max, vz_up_max, vz_dn_max,
                      gains: PositionGains) -> np.ndarray:
    """Position error -> saturated velocity setpoint [m/s] (NED)."""
    err = np.asarray(target_ned_m) - pos_ned_m
    v = np.array([gains.kp_xy * err[0], gains.kp_xy * err[1], gains.kp_z * err[2]]) + vel_ff_ned_mps
    h = np.hypot(v[0], v[1])
    if h > vxy_max:
        v[:2] *= vxy_max / h
    v[2] = np.clip(v[2], -vz_up_max, vz_dn_max)
    return v


def thrust_from_velocity(vel_ned_mps, vel_sp_ned_mps, yaw_sp_rad, hover_frac, dt_s,
                         state: PositionControllerState, gains: PositionGains,
                         acc_ff_ned_mps2=None):
    """Velocity setpoint -> (desired rotation 3x3, normalised thrust). Updates ``state`` (integrator)."""
    ev = np.asarray(vel_sp_ned_mps) - vel_ned_mps
    acc = np.array([gains.kv_xy * ev[0], gains.kv_xy * ev[1], gains.kv_z * ev[2]])
    if acc_ff_ned_mps2 is not None:
        acc = acc + acc_ff_ned_mps2
    ki = np.array([gains.ki_xy, gains.ki_xy, gains.ki_z])
    state.integ_ned_mps2 = np.clip(state.integ_ned_mps2 + ki * ev * dt_s, -gains.int_limit_mps2,
                                   gains.int_limit_mps2)
    acc = acc + state.integ_ned_mps2
    h = np.hypot(acc[0], acc[1])
    if h > gains.acc_xy_max_mps2:
        acc[:2] *= gains.acc_xy_max_mps2 / h
    return attitude_thrust_from_acc(acc, yaw_sp_rad, hover_frac, gains.tilt_max_rad)


def attitude_thrust_from_acc(acc_ned_mps2, yaw_rad, hover_frac, tilt_max_rad, g=G_MPS2):
    """Desired acceleration (NED) and yaw -> (desired rotation body->NED, normalised thrust).

    The thrust vector is ``m (acc - g e3)``; its direction gives the body z axis (tilt limited), and the
    normalised thrust uses the hover fraction: ``T = hover * |acc - g e3| / g`` projected onto the tilt.
    """
    F = np.asarray(acc_ned_mps2, float) - np.array([0.0, 0.0, g])   # points up (negative z) in hover
    if F[2] > -0.1 * g:                                             # never ask for downward thrust
        F[2] = -0.1 * g
    b3 = -F / np.linalg.norm(F)
    tilt = np.arccos(np.clip(b3[2], -1.0, 1.0))     # angle between body z (down) and NED down
    if tilt > tilt_max_rad:
        horiz = np.hypot(b3[0], b3[1])
        s = np.sin(tilt_max_rad) / horiz
        b3 = np.array([b3[0] * s, b3[1] * s, np.cos(tilt_max_rad)])
    c = np.array([np.cos(yaw_rad), np.sin(yaw_rad), 0.0])
    b2 = np.cross(b3, c)
    b2 /= np.linalg.norm(b2)
    b1 = np.cross(b2, b3)
    R_des = np.stack([b1, b2, b3], axis=1)
    thrust = hover_frac * float(-F @ b3) / g
    return R_des, float(np.clip(thrust, 0.0, 1.0))
