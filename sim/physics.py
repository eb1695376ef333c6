"""Rigid-body quadrotor plant (thesis eq. 4.1-4.4), batched over vehicles.

    x' = v
    m v' = m g e3 - f R e3 + F_ext
    R' = R hat(Omega)            (carried as a unit quaternion q, q' = 1/2 q (x) [0, Omega])
    J Omega' + Omega x J Omega = M

Frames: NED world, FRD body; ``q = [w, x, y, z]`` rotates body vectors into NED. The state of ``n``
vehicles is one array ``X`` of shape ``(n, 13)``: ``pos_ned_m[0:3] vel_ned_mps[3:6] quat_wxyz[6:10]
omega_body_radps[10:13]``; :func:`pack` / :func:`unpack` are the only place that knows the layout.

Integration: classic RK4 with the inputs held over the step, then the quaternion is renormalised, so the
attitude stays exactly on SO(3) (the thesis integrated R with explicit Euler, which drifts off it).
Ground contact, thrust limits, motor lag and wind are applied around the RK4 step by :class:`Plant`.
Pure code: no clock, no I/O; time is an argument.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

G_MPS2 = 9.81
E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class QuadParams:
    """Physical parameters of one airframe (thesis eq. 4.5 by default).

    Attributes
    ----------
    mass_kg : total mass.
    inertia_kg_m2 : diagonal of J in the body frame.
    max_thrust_n : collective thrust at normalised thrust 1.0. The hover thrust fraction is
        ``mass_kg * g / max_thrust_n`` (0.5 by default), which the MAVLink layer reports as MPC_THR_HOVER.
    max_moment_nm : per-axis moment saturation (roll, pitch, yaw).
    motor_tau_s : first-order lag of thrust and moments; 0 disables it.
    drag_nspm : linear aerodynamic drag coefficient (force per airspeed); only acts together with wind
        or when > 0 (default 0: the thesis model has no drag).
    """

    mass_kg: float = 4.34
    inertia_kg_m2: tuple[float, float, float] = (0.0820, 0.0845, 0.1377)
    max_thrust_n: float = 2.0 * 4.34 * G_MPS2
    max_moment_nm: tuple[float, float, float] = (3.0, 3.0, 1.0)
    motor_tau_s: float = 0.0
    drag_nspm: float = 0.0
    g_mps2: float = G_MPS2

    def __post_init__(self):
        if not (self.mass_kg > 0 and all(j > 0 for j in self.inertia_kg_m2)):
            raise ValueError("mass and inertia must be positive")
        if not self.max_thrust_n > self.mass_kg * self.g_mps2:
            raise ValueError(f"max_thrust_n={self.max_thrust_n} cannot lift {self.mass_kg} kg")
        if self.motor_tau_s < 0 or self.drag_nspm < 0:
            raise ValueError("motor_tau_s and drag_nspm must be >= 0")

    @property
    def hover_thrust_fraction(self) -> float:
        return self.mass_kg * self.g_mps2 / self.max_thrust_n


def pack(pos, vel, quat, omega) -> np.ndarray:
    """Stack per-vehicle arrays ``(n,3) (n,3) (n,4) (n,3)`` into the state ``(n,13)``."""
    return np.concatenate([np.atleast_2d(pos), np.atleast_2d(vel), np.atleast_2d(quat),
                           np.atleast_2d(omega)], axis=1).astype(float)


def unpack(X: np.ndarray):
    """Views ``pos, vel, quat, omega`` into the state ``X`` of shape ``(n,13)``."""
    return X[:, 0:3], X[:, 3:6], X[:, 6:10], X[:, 10:13]


def quat_to_rotmat_batch(q: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(n,4)`` [w,x,y,z] -> rotation matrices ``(n,3,3)`` (body -> NED)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat_batch(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(n,3,3)`` -> unit quaternions ``(n,4)`` with w >= 0."""
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(R).as_quat()
    q = np.concatenate([xyzw[:, 3:4], xyzw[:, 0:3]], axis=1)
    q[q[:, 0] < 0] *= -1.0
    return q


def derivatives(X: np.ndarray, thrust_n: np.ndarray, moment_nm: np.ndarray, force_ext_n: np.ndarray,
                mass_kg: float, inertia: np.ndarray, g_mps2: float = G_MPS2) -> np.ndarray:
    """Time derivative of the batched state (eq. 4.1-4.4) for inputs held constant.

    ``thrust_n (n,)`` along -body z, ``moment_nm (n,3)`` body, ``force_ext_n (n,3)`` NED.
    """
    w, x, y, z = X[:, 6], X[:, 7], X[:, 8], X[:, 9]
    ox, oy, oz = X[:, 10], X[:, 11], X[:, 12]
    out = np.empty_like(X)
    out[:, 0:3] = X[:, 3:6]
    k = thrust_n / mass_kg
    # minus the third column of R (body z axis in NED) scaled by thrust/mass, plus gravity
    out[:, 3] = -k * 2 * (x * z + w * y) + force_ext_n[:, 0] / mass_kg
    out[:, 4] = -k * 2 * (y * z - w * x) + force_ext_n[:, 1] / mass_kg
    out[:, 5] = g_mps2 - k * (1 - 2 * (x * x + y * y)) + force_ext_n[:, 2] / mass_kg
    out[:, 6] = 0.5 * (-x * ox - y * oy - z * oz)
    out[:, 7] = 0.5 * (w * ox + y * oz - z * oy)
    out[:, 8] = 0.5 * (w * oy - x * oz + z * ox)
    out[:, 9] = 0.5 * (w * oz + x * oy - y * ox)
    jx, jy, jz = inertia[0], inertia[1], inertia[2]
    # J Omega' = M - Omega x J Omega, J diagonal
    out[:, 10] = (moment_nm[:, 0] - (jz - jy) * oy * oz) / jx
    out[:, 11] = (moment_nm[:, 1] - (jx - jz) * oz * ox) / jy
    out[:, 12] = (moment_nm[:, 2] - (jy - jx) * ox * oy) / jz
    return out


def rk4_step(X, dt_s, thrust_n, moment_nm, force_ext_n, mass_kg, inertia, g_mps2=G_MPS2) -> np.ndarray:
    """One RK4 step of length ``dt_s`` with inputs held; the quaternion is renormalised after it."""
    args = (thrust_n, moment_nm, force_ext_n, mass_kg, inertia, g_mps2)
    k1 = derivatives(X, *args)
    k2 = derivatives(X + 0.5 * dt_s * k1, *args)
    k3 = derivatives(X + 0.5 * dt_s * k2, *args)
    k4 = derivatives(X + dt_s * k3, *args)
    Xn = X + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    q = Xn[:, 6:10]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Xn


def euler_step_rotmat(pos, vel, R, om, dt_s, thrust_n, moment_nm, mass_kg, inertia, g_mps2=G_MPS2):
    """The thesis' integrator, for comparison only: explicit Euler on ``(x, v, R, Omega)``.

    Single vehicle, ``R`` a 3x3 matrix integrated as ``R += dt R hat(Omega)`` (it drifts off SO(3)).
    """
    acc = g_mps2 * E3 - (thrust_n / mass_kg) * R[:, 2]
    hat = np.array([[0.0, -om[2], om[1]], [om[2], 0.0, -om[0]], [-om[1], om[0], 0.0]])
    omdot = (moment_nm - np.cross(om, inertia * om)) / inertia
    return pos + dt_s * vel, vel + dt_s * acc, R + dt_s * (R @ hat), om + dt_s * omdot


@dataclass
class Disturbances:
    """Optional wind (mean + Ornstein-Uhlenbeck gusts). All off by default; seedable."""

    wind_mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0
    gust_tau_s: float = 2.0
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)
    _gust: np.ndarray | None = field(init=False, default=None, repr=False)

    def __post_init__(self):
        self._rng = np.random.default_rng(self.seed)

    @property
    def enabled(self) -> bool:
        return self.gust_std_mps > 0 or any(w != 0 for w in self.wind_mean_ned_mps)

    def wind(self, n: int, dt_s: float) -> np.ndarray:
        """Wind velocity (n,3) NED after advancing the gust process by ``dt_s``."""
        if self._gust is None or self._gust.shape[0] != n:
            self._gust = np.zeros((n, 3))
        if self.gust_std_mps > 0:
            a = np.exp(-dt_s / self.gust_tau_s)
            self._gust = a * self._gust + self.gust_std_mps * np.sqrt(1 - a * a) * self._rng.standard_normal((n, 3))
        return np.asarray(self.wind_mean_ned_mps) + self._gust


class Plant:
    """``n`` quadrotors in one world: RK4 rigid bodies plus ground contact, limits, lag and wind.

    Ground: the plane NED z = 0 (altitude 0). A vehicle at or below it whose thrust cannot lift it rests
    on it (no sinking, no sliding, attitude levelled to its yaw); one with enough thrust lifts off.
    """

    def __init__(self, params: QuadParams, X0: np.ndarray, disturbances: Disturbances | None = None):
        self.p = params
        self.X = np.array(X0, dtype=float)
        self.n = self.X.shape[0]
        self.inertia = np.asarray(params.inertia_kg_m2, float)
        self.dist = disturbances or Disturbances()
        self.thrust_act_n = np.zeros(self.n)
        self.moment_act_nm = np.zeros((self.n, 3))
        self.on_ground = self.X[:, 2] >= -1e-9
        self.touchdown_speed_mps = np.zeros(self.n)
        self.max_touchdown_speed_mps = np.zeros(self.n)
        self._mmax = np.asarray(params.max_moment_nm, float)
        self._zero_f = np.zeros((self.n, 3))

    @staticmethod
    def at_rest(positions_ned_m, yaws_rad=None) -> np.ndarray:
        """Initial state: vehicles at rest, level, at the given positions and yaws."""
        pos = np.atleast_2d(np.asarray(positions_ned_m, float))
        n = pos.shape[0]
        yaw = np.zeros(n) if yaws_rad is None else np.asarray(yaws_rad, float)
        q = np.stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)], axis=1)
        return pack(pos, np.zeros((n, 3)), q, np.zeros((n, 3)))

    def step(self, dt_s: float, thrust_frac: np.ndarray, moment_cmd_nm: np.ndarray) -> None:
        """Advance every vehicle by ``dt_s`` with the commanded normalised thrust and body moments."""
        p = self.p
        # inputs are validated upstream; NaN would still be caught here and treated as zero
        f_cmd = np.clip(thrust_frac, 0.0, 1.0) * p.max_thrust_n
        m_cmd = np.clip(moment_cmd_nm, -self._mmax, self._mmax)
        if not (np.isfinite(f_cmd).all() and np.isfinite(m_cmd).all()):
            f_cmd = np.where(np.isfinite(f_cmd), f_cmd, 0.0)
            m_cmd = np.where(np.isfinite(m_cmd), m_cmd, 0.0)
        if p.motor_tau_s > 0:
            a = 1.0 - np.exp(-dt_s / p.motor_tau_s)
            self.thrust_act_n += a * (f_cmd - self.thrust_act_n)
            self.moment_act_nm += a * (m_cmd - self.moment_act_nm)
        else:
            self.thrust_act_n, self.moment_act_nm = f_cmd, m_cmd
        if self.dist.enabled or p.drag_nspm > 0:
            wind = self.dist.wind(self.n, dt_s) if self.dist.enabled else 0.0
            f_ext = p.drag_nspm * (wind - self.X[:, 3:6])
        else:
            f_ext = self._zero_f
        self.X = rk4_step(self.X, dt_s, self.thrust_act_n, self.moment_act_nm, f_ext, p.mass_kg,
                          self.inertia, p.g_mps2)
        self._ground_contact()

    def _ground_contact(self) -> None:
        pos, vel, q, om = unpack(self.X)
        below = pos[:, 2] >= 0.0
        if not below.any():
            if self.on_ground.any():
                self.on_ground = below
            return
        R33 = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)
        lift = self.thrust_act_n * R33  # upward component of thrust
        rests = below & (lift <= self.p.mass_kg * self.p.g_mps2)
        hit = below & ~self.on_ground
        self.touchdown_speed_mps[hit] = np.linalg.norm(vel[hit], axis=1)
        self.max_touchdown_speed_mps = np.maximum(self.max_touchdown_speed_mps, self.touchdown_speed_mps)
        # cannot be below ground; lifting vehicles keep their upward velocity
        pos[below, 2] = 0.0
        vel[below, 2] = np.minimum(vel[below, 2], 0.0)
        if np.any(rests):
            vel[rests] = 0.0
            om[rests] = 0.0
            qr = q[rests]
            yaw = np.arctan2(2 * (qr[:, 0] * qr[:, 3] + qr[:, 1] * qr[:, 2]), 1 - 2 * (qr[:, 2] ** 2 + qr[:, 3] ** 2))
            q[rests] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
        self.on_ground = rests
