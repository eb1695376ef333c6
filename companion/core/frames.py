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


# --- geodetic <-> local NED (flat earth around a fleet origin) ---------------------------------------

#: WGS-84 semi-major axis, m, and first eccentricity squared
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3


class GeodeticFrame:
    """A local NED frame tangent to the WGS-84 ellipsoid at a geodetic origin (flat earth).

    ``to_ned`` scales latitude / longitude differences by the ellipsoid's meridional and prime-vertical
    radii of curvature at the origin and takes altitude differences as down: within 500 m of the origin
    the horizontal error against an exact geodetic conversion is below 0.05 m (it grows with the square
    of the distance: ~0.2 m at 1 km), and the vertical error is the earth's curvature drop,
    d^2 / (2 R): 0.02 m at 500 m, 0.08 m at 1 km. Altitudes are AMSL as the autopilots report them; the
    frame is only as good as the origin's survey.

    Parameters
    ----------
    lat_deg, lon_deg : float
        Origin, degrees (WGS-84).
    alt_amsl_m : float
        Origin altitude above mean sea level, m (the world frame's ground, altitude 0).
    """

    def __init__(self, lat_deg: float, lon_deg: float, alt_amsl_m: float):
        if not (np.isfinite([lat_deg, lon_deg, alt_amsl_m]).all() and -90.0 < lat_deg < 90.0
                and -180.0 <= lon_deg <= 180.0):
            raise ValueError(f"bad geodetic origin {lat_deg!r}, {lon_deg!r}, {alt_amsl_m!r}")
        self.lat_deg, self.lon_deg, self.alt_amsl_m = float(lat_deg), float(lon_deg), float(alt_amsl_m)
        s = np.sin(np.radians(self.lat_deg))
        w = np.sqrt(1.0 - WGS84_E2 * s * s)
        self.m_per_rad_north = WGS84_A_M * (1.0 - WGS84_E2) / w ** 3          # meridional radius M
        self.m_per_rad_east = WGS84_A_M / w * np.cos(np.radians(self.lat_deg))  # N cos(lat)

    def to_ned(self, lat_deg, lon_deg, alt_amsl_m) -> np.ndarray:
        """Geodetic (scalars or arrays) -> NED metres, shape ``(..., 3)``."""
        dlat = np.radians(np.asarray(lat_deg, float) - self.lat_deg)
        dlon = np.radians((np.asarray(lon_deg, float) - self.lon_deg + 180.0) % 360.0 - 180.0)
        return np.stack([dlat * self.m_per_rad_north, dlon * self.m_per_rad_east,
                         self.alt_amsl_m - np.asarray(alt_amsl_m, float)], axis=-1)

    def to_geodetic(self, pos_ned_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """NED metres ``(..., 3)`` -> (lat_deg, lon_deg, alt_amsl_m)."""
        p = np.asarray(pos_ned_m, float)
        return (self.lat_deg + np.degrees(p[..., 0] / self.m_per_rad_north),
                self.lon_deg + np.degrees(p[..., 1] / self.m_per_rad_east),
                self.alt_amsl_m - p[..., 2])
