"""The one module that converts frames.

Internal frame: local NED (x north, y east, z down), metres. Body frame FRD. Quaternions ``[w, x, y, z]``
rotate body vectors into NED (MAVLink convention). Config files and plots use ``[x_north, y_east, alt_up]``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation  # imported here: a first-call import stalls a 50 Hz loop

_FLIP = np.array([1.0, 1.0, -1.0])


def cfg_to_ned(p_cfg) -> np.ndarray:
    """``[x_north_m, y_east_m, alt_up_m]`` (any leading shape) -> NED metres."""
    return np.asarray(p_cfg, dtype=float) * _FLIP


def ned_to_cfg(p_ned) -> np.ndarray:
    """NED metres (any leading shape) -> ``[x_north_m, y_east_m, alt_up_m]``."""
    return np.asarray(p_ned, dtype=float) * _FLIP


def wrap_pi(angle_rad):
    """Wrap an angle (or array) to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """ZYX (yaw, pitch, roll) Euler angles -> quaternion ``[w, x, y, z]`` (body FRD -> NED)."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def euler_from_quat(q_wxyz) -> tuple[float, float, float]:
    """Quaternion ``[w, x, y, z]`` -> ZYX Euler ``(roll, pitch, yaw)`` in radians."""
    w, x, y, z = (float(v) for v in q_wxyz)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float(roll), float(pitch), float(yaw)


def quat_to_rotmat(q_wxyz) -> np.ndarray:
    """Quaternion ``[w, x, y, z]`` -> rotation matrix (body -> NED)."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_quat(R) -> np.ndarray:
    """Rotation matrix (body -> NED) -> unit quaternion ``[w, x, y, z]`` with w >= 0."""
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q
