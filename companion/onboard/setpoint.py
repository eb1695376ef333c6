"""Reference state -> attitude quaternion + normalised collective thrust, within hard limits (pure code).

Use :class:`SetpointController` (one per vehicle): ``step(t, dt, ref, pos, vel, quat)`` turns the plan's
reference state at ``t`` and the measured state into one :class:`AttitudeThrust` (what SET_ATTITUDE_TARGET
carries). :class:`SetpointLimits` holds the hard limits it enforces whatever the plan asks for; the service
builds them from the vehicle config's ``[limits]``. :class:`HoverThrustEstimator` refines the hover thrust
online.

The desired acceleration is the reference acceleration (the feed-forward; for control elements it holds
the tangential ``a_tau`` and the centripetal ``v_tau*omega``) plus a PD term on the position and velocity
errors and a small integral on the vertical position error (it absorbs the hover-thrust error that the
autopilot leaves to the companion in attitude mode, see ``docs/MAVLINK.md``). The specific force the
rotors must produce is ``f = a - g e3`` (NED, so ``-g e3`` points up); its direction is the body z axis
(FRD: z down, so ``b3 = -f/|f|``), its magnitude the collective thrust. With the hover thrust fraction
``h`` (normalised thrust that balances ``m g``) the normalised thrust is ``h |f| / g``.

For zero tracking errors this reduces to the thesis' closed forms: a straight acceleration ``a_tau``
gives pitch ``-atan(a_tau/g)`` (nose down, FRD), a steady turn of radius ``r`` at speed ``v_tau`` gives
roll ``atan(v_tau^2/(r g))`` and both give thrust ``h / cos(tilt)`` (``m g / cos`` in newtons).

Limits, in the order they act:

- **Velocity** (``v_xy_max_mps``, ``v_up_max_mps``, ``v_down_max_mps``): the reference velocity is
  clipped to the horizontal speed and the climb / descent rates (the feed-forward acceleration that would
  speed up past a clipped reference is dropped). The PD term and the speed-changing part of the
  feed-forward are then written as one velocity loop, ``a = a_turn + kv (v_cmd - v)`` with
  ``v_cmd = v_ref + (kp e_p + a_lead) / kv`` (``a_lead``: the feed-forward along the measured horizontal
  velocity and all of the vertical one; ``a_turn``: the rest, which only turns the velocity). This equals
  ``a_ff + kp e_p + kv e_v`` while nothing binds; ``v_cmd`` is clipped to the same limits, so neither the
  plan, nor the position feedback, nor the feed-forward can speed the vehicle past a limit, and a vehicle
  already faster (wind, a re-plan) is braked towards it. Near a limit the ramps are a little softer than
  planned (at most ``kv (v_max - v)``). An axis with ``kv = 0`` has no velocity loop: only its reference
  is clipped. The z integral (a thrust-model correction) is frozen while a vertical limit binds.
- **Yaw rate** (``yaw_rate_max_radps``): the commanded yaw follows the reference yaw at most this fast
  (it starts from the measured yaw when control is taken), and the feed-forward yaw rate is clipped.
- **Acceleration and tilt**: the horizontal acceleration and the downward acceleration are capped; when
  the tilt limit binds the vertical component is kept (thrust ``= -f_z / cos(tilt_max)``): altitude
  matters more than horizontal tracking near obstacles and the ground. Thrust is clipped to its range.

Every output is finite: a non-finite input yields a level hover setpoint flagged ``saturated``. Which
limits bound is reported in ``AttitudeThrust.bound``.

Nothing here reads a clock: time and the step length are arguments.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from companion.core.elements import TrajState
from companion.core.frames import rotmat_to_quat, wrap_pi

# frames.rotmat_to_quat imports scipy lazily; that first import takes ~0.5 s on a busy core, which
# must not happen inside the first tick of a 50 Hz setpoint stream, so pay for it at import time
import scipy.spatial.transform  # noqa: E402,F401  (side effect: warm import)

log = logging.getLogger(__name__)

G_MPS2 = 9.81
_E3 = np.array([0.0, 0.0, 1.0])


def _cross(a, b) -> np.ndarray:
    """``a x b`` of two 3-vectors (``np.cross`` costs ~50 us of argument handling per call at 60 Hz)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _last_row_of_rotmat(q_wxyz) -> np.ndarray:
    """The last row of ``quat_to_rotmat(q_wxyz)`` (body -> NED), i.e. the body components of NED down."""
    w, x, y, z = (float(v) for v in q_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])


def _rotmat_to_quat(R) -> np.ndarray:
    """Rotation matrix (body -> NED) -> unit quaternion ``[w, x, y, z]`` with w >= 0 (Shepperd's method:
    the largest of the four diagonal combinations is the pivot), as ``companion.core.frames.rotmat_to_quat``
    without its scipy call (~150 us per call)."""
    r = [[float(v) for v in row] for row in R]
    tr = r[0][0] + r[1][1] + r[2][2]
    piv = max(tr, r[0][0], r[1][1], r[2][2])
    if piv == tr:
        w = 0.5 * math.sqrt(1.0 + tr)
        s = 0.25 / w
        q = (w, (r[2][1] - r[1][2]) * s, (r[0][2] - r[2][0]) * s, (r[1][0] - r[0][1]) * s)
    elif piv == r[0][0]:
        x = 0.5 * math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2])
        s = 0.25 / x
        q = ((r[2][1] - r[1][2]) * s, x, (r[0][1] + r[1][0]) * s, (r[0][2] + r[2][0]) * s)
    elif piv == r[1][1]:
        y = 0.5 * math.sqrt(1.0 - r[0][0] + r[1][1] - r[2][2])
        s = 0.25 / y
        q = ((r[0][2] - r[2][0]) * s, (r[0][1] + r[1][0]) * s, y, (r[1][2] + r[2][1]) * s)
    else:
        z = 0.5 * math.sqrt(1.0 - r[0][0] - r[1][1] + r[2][2])
        s = 0.25 / z
        q = ((r[1][0] - r[0][1]) * s, (r[0][2] + r[2][0]) * s, (r[1][2] + r[2][1]) * s, z)
    n = math.sqrt(sum(v * v for v in q))
    sign = 1.0 if q[0] >= 0.0 else -1.0
    return np.array([sign * v / n for v in q])


def _yaw_of(q_wxyz) -> float:
    w, x, y, z = (float(c) for c in q_wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass(frozen=True)
class SetpointGains:
    """Feedback gains of the outer loop (acceleration per unit error).

    Attributes
    ----------
    kp_xy_ps2, kp_z_ps2 : float
        Position error -> acceleration, 1/s^2 (m/s^2 per m).
    kv_xy_ps, kv_z_ps : float
        Velocity error -> acceleration, 1/s (m/s^2 per m/s).
    ki_z_ps3 : float
        Integral of the vertical position error -> acceleration, 1/s^3. Small: it only has to absorb
        a hover-thrust error of a few percent.
    int_z_limit_mps2 : float
        Bound of the integral term, m/s^2.
    ff_tau_s : float
        Time constant of a first-order low-pass on the reference acceleration feed-forward, s (0: off;
        0.15 s tracked noticeably worse when passing a stopped vehicle in SITL, 0.08 s keeps both).
        A plan's speed changes are ramps at the transition acceleration limit, so every re-plan that changes
        speed would otherwise step the tilt setpoint by up to atan(a_max/g) for a fraction of a second; the
        filter turns those steps into smooth bumps and the PD terms absorb the small tracking lag.
    """

    kp_xy_ps2: float = 2.0
    kp_z_ps2: float = 3.0
    kv_xy_ps: float = 2.5
    kv_z_ps: float = 3.5
    ki_z_ps3: float = 0.6
    int_z_limit_mps2: float = 1.5
    ff_tau_s: float = 0.08

    def __post_init__(self):
        for name in ("kp_xy_ps2", "kp_z_ps2", "kv_xy_ps", "kv_z_ps", "ki_z_ps3", "int_z_limit_mps2", "ff_tau_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SetpointGains.{name}={v}: must be finite and >= 0")


@dataclass(frozen=True)
class SetpointLimits:
    """Output limits.

    Attributes
    ----------
    tilt_max_rad : float
        Largest angle between body z and the vertical, rad (PX4 MPC_TILTMAX_AIR is 35 deg).
    thrust_min, thrust_max : float
        Normalised collective thrust bounds, 0..1. A minimum above 0 keeps attitude authority.
    acc_xy_max_mps2 : float
        Horizontal acceleration cap applied to the total (feed-forward + feedback), m/s^2.
    acc_down_max_mps2 : float
        Largest commanded downward acceleration, m/s^2 (< g: the rotors never push down).
    v_xy_max_mps : float
        Horizontal speed the reference and the feedback may command, m/s (config ``limits.v_xy_max_mps``).
    v_up_max_mps, v_down_max_mps : float
        Climb / descent rate they may command, m/s, both > 0 (``limits.v_up_max_mps`` / ``v_down_max_mps``).
    yaw_rate_max_radps : float
        Fastest change of the commanded yaw and largest feed-forward yaw rate, rad/s
        (``limits.yaw_rate_max_degps``).

    Defaults are those of the config's ``[limits]``; ``math.inf`` turns a velocity or yaw-rate limit off.
    """

    tilt_max_rad: float = math.radians(35.0)
    thrust_min: float = 0.08
    thrust_max: float = 0.95
    acc_xy_max_mps2: float = 5.0
    acc_down_max_mps2: float = 0.7 * G_MPS2
    v_xy_max_mps: float = 3.0
    v_up_max_mps: float = 1.5
    v_down_max_mps: float = 1.0
    yaw_rate_max_radps: float = math.radians(90.0)

    def __post_init__(self):
        if not 0.0 < self.tilt_max_rad < math.radians(80.0):
            raise ValueError(f"SetpointLimits.tilt_max_rad={self.tilt_max_rad}: must be in (0, 80 deg)")
        if not 0.0 <= self.thrust_min < self.thrust_max <= 1.0:
            raise ValueError(f"SetpointLimits thrust range [{self.thrust_min}, {self.thrust_max}]: "
                             "need 0 <= min < max <= 1")
        if not self.acc_xy_max_mps2 > 0:
            raise ValueError("SetpointLimits.acc_xy_max_mps2: must be > 0")
        if not 0.0 <= self.acc_down_max_mps2 < G_MPS2:
            raise ValueError("SetpointLimits.acc_down_max_mps2: must be in [0, g)")
        for name in ("v_xy_max_mps", "v_up_max_mps", "v_down_max_mps", "yaw_rate_max_radps"):
            v = getattr(self, name)
            if not v > 0:   # also refuses nan; inf is allowed (limit off)
                raise ValueError(f"SetpointLimits.{name}={v}: must be > 0")


@dataclass(frozen=True)
class AttitudeThrust:
    """One attitude/thrust setpoint (what SET_ATTITUDE_TARGET carries).

    Attributes
    ----------
    quat_wxyz : np.ndarray, shape (4,)
        Desired attitude, unit quaternion body FRD -> NED, ``w >= 0``.
    thrust : float
        Normalised collective thrust, within the limits' [thrust_min, thrust_max].
    body_rates_radps : np.ndarray, shape (3,)
        Feed-forward body rates (roll, pitch, yaw), rad/s, from the reference yaw rate.
    tilt_rad : float
        Angle between the desired body z axis and the vertical, rad.
    saturated : bool
        A limit bound (any of ``bound``) or the input was not finite.
    acc_cmd_ned_mps2 : np.ndarray, shape (3,)
        The desired acceleration after the limits, m/s^2 (for logs and tests).
    bound : frozenset of str
        The limits that bound in this step: ``"v_xy"``, ``"v_up"``, ``"v_down"`` (reference or feedback
        velocity clipped), ``"yaw_rate"``, ``"acc"`` (acceleration, tilt or thrust).
    vel_cmd_ned_mps : np.ndarray, shape (3,)
        The velocity the step commanded after the limits (``v_cmd``), NED m/s (for logs and tests).
    yaw_cmd_rad : float
        The commanded yaw after the yaw-rate limit, rad.
    """

    quat_wxyz: np.ndarray
    thrust: float
    body_rates_radps: np.ndarray
    tilt_rad: float
    saturated: bool
    acc_cmd_ned_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bound: frozenset = frozenset()
    vel_cmd_ned_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_cmd_rad: float = 0.0

    @property
    def body_rates(self) -> np.ndarray:
        """Alias of ``body_rates_radps``."""
        return self.body_rates_radps


def clip_velocity(vel_ned_mps, limits: SetpointLimits) -> tuple[np.ndarray, frozenset]:
    """Clip a NED velocity to the horizontal speed and the climb / descent limits. Pure.

    Returns the clipped copy and the names of the limits that bound (``"v_xy"``, ``"v_up"``, ``"v_down"``).
    The horizontal part is scaled (its direction is kept); the vertical part is clipped to
    ``[-v_up_max, v_down_max]`` (NED: up is negative).
    """
    v = np.array(vel_ned_mps, float).reshape(3)
    bound = set()
    h = math.hypot(v[0], v[1])
    if h > limits.v_xy_max_mps:
        v[:2] *= limits.v_xy_max_mps / h
        bound.add("v_xy")
    if v[2] < -limits.v_up_max_mps:
        v[2] = -limits.v_up_max_mps
        bound.add("v_up")
    elif v[2] > limits.v_down_max_mps:
        v[2] = limits.v_down_max_mps
        bound.add("v_down")
    return v, frozenset(bound)


def limit_reference(vel_ref_ned_mps, acc_ref_ned_mps2, limits: SetpointLimits):
    """The reference velocity clipped to the limits and the feed-forward acceleration consistent with it.

    Where the horizontal reference speed is clipped, the tangential acceleration that would speed it up
    further is dropped and the normal (turning) part scaled with the speed ratio (the same turn rate at the
    lower speed); where the vertical reference is clipped, a vertical acceleration in the same direction
    is dropped. Pure.

    Returns
    -------
    (vel, acc, bound) : (ndarray (3,), ndarray (3,), frozenset of str)
    """
    v_in = np.asarray(vel_ref_ned_mps, float).reshape(3)
    a = np.array(acc_ref_ned_mps2, float).reshape(3)
    v, bound = clip_velocity(v_in, limits)
    if "v_xy" in bound:
        h = math.hypot(v_in[0], v_in[1])
        u = v_in[:2] / h
        a_t = float(a[:2] @ u)
        a_n = a[:2] - a_t * u
        a[:2] = min(a_t, 0.0) * u + a_n * (limits.v_xy_max_mps / h)
    if ("v_up" in bound and a[2] < 0.0) or ("v_down" in bound and a[2] > 0.0):
        a[2] = 0.0
    return v, a, bound


def attitude_from_acc(acc_ned_mps2, yaw_rad: float, hover_thrust_frac: float,
                      limits: SetpointLimits = SetpointLimits(), g: float = G_MPS2, tilt_compensation: bool = True):
    """Desired acceleration (NED) and yaw -> (R body->NED, thrust, tilt, saturated). Pure, no state.

    Parameters
    ----------
    acc_ned_mps2 : array (3,)
        Desired acceleration of the vehicle, NED, m/s^2 (finite).
    yaw_rad : float
        Desired heading, rad.
    hover_thrust_frac : float
        Normalised thrust that balances gravity.
    tilt_compensation : bool
        True (PX4): the thrust is the whole specific force along the body axis (``1/cos(tilt)`` at a
        constant altitude). False (ArduPilot, which applies its own angle boost): only its vertical part,
        so the ``1/cos(tilt)`` is applied once, by the autopilot.
    """
    a = np.array(acc_ned_mps2, float)
    saturated = False
    h = math.hypot(a[0], a[1])
    if h > limits.acc_xy_max_mps2:
        a[:2] *= limits.acc_xy_max_mps2 / h
        saturated = True
    if a[2] > limits.acc_down_max_mps2:
        a[2] = limits.acc_down_max_mps2
        saturated = True
    f = a - g * _E3                    # specific force, NED; f[2] < 0 (up) by the clip above
    b3 = -f / np.linalg.norm(f)
    tilt = math.acos(min(1.0, max(-1.0, b3[2])))
    if tilt > limits.tilt_max_rad:
        horiz = math.hypot(b3[0], b3[1])
        s = math.sin(limits.tilt_max_rad) / horiz
        b3 = np.array([b3[0] * s, b3[1] * s, math.cos(limits.tilt_max_rad)])
        tilt = limits.tilt_max_rad
        # keep the vertical acceleration: the thrust that gives -f_z along the limited axis
        f_along = -f[2] / b3[2]
        saturated = True
    else:
        f_along = float(np.linalg.norm(f))
    c = (math.cos(yaw_rad), math.sin(yaw_rad), 0.0)
    b2 = _cross(b3, c)
    b2 /= math.sqrt(float(b2 @ b2))   # |b3 x c| >= cos(tilt_max) > 0: never degenerate
    b1 = _cross(b2, b3)
    R = np.array([[b1[0], b2[0], b3[0]], [b1[1], b2[1], b3[1]], [b1[2], b2[2], b3[2]]])
    if not tilt_compensation:
        f_along = -float(f[2])        # = f_along * cos(tilt): the autopilot divides by cos(tilt) itself
    thrust = hover_thrust_frac * f_along / g
    if thrust < limits.thrust_min or thrust > limits.thrust_max:
        thrust = min(limits.thrust_max, max(limits.thrust_min, thrust))
        saturated = True
    return R, float(thrust), float(tilt), saturated


class SetpointController:
    """Tracks a reference state with attitude + thrust setpoints (stateful: the z integrator).

    Parameters
    ----------
    gains : SetpointGains
    hover_thrust_frac : float
        Normalised thrust that balances gravity (PX4: MPC_THR_HOVER, refined online by
        :class:`HoverThrustEstimator`; update with :meth:`set_hover_thrust`).
    limits : SetpointLimits
    tilt_compensation : bool
        Whether the thrust includes ``1/cos(tilt)`` (see :func:`attitude_from_acc`); chosen by the
        autopilot personality (``Personality.thrust_tilt_compensation``).
    """

    def __init__(self, gains: SetpointGains = SetpointGains(), hover_thrust_frac: float = 0.5,
                 limits: SetpointLimits = SetpointLimits(), tilt_compensation: bool = True):
        self.gains = gains
        self.limits = limits
        self.tilt_compensation = bool(tilt_compensation)
        self.hover_thrust_frac = 0.5
        self.set_hover_thrust(hover_thrust_frac)
        self.integ_z_mps2 = 0.0
        self.nonfinite_inputs = 0
        self._last_yaw_rad = 0.0
        self._a_ff: np.ndarray | None = None   # filtered reference acceleration (None: take the next one)
        self._yaw_cmd: float | None = None     # rate-limited commanded yaw (None: start from the measurement)

    def set_hover_thrust(self, hover_thrust_frac: float) -> None:
        """Change the hover thrust fraction (0.05..0.95; anything else is refused with ValueError)."""
        if not (math.isfinite(hover_thrust_frac) and 0.05 <= hover_thrust_frac <= 0.95):
            raise ValueError(f"hover thrust fraction {hover_thrust_frac}: must be in [0.05, 0.95]")
        self.hover_thrust_frac = float(hover_thrust_frac)

    def reset(self) -> None:
        """Forget the integrator, the feed-forward filter and the commanded yaw (call when control is
        (re)taken: the next step's yaw starts from the measured attitude)."""
        self.integ_z_mps2 = 0.0
        self._a_ff = None
        self._yaw_cmd = None

    def hover_setpoint(self, yaw_rad: float | None = None) -> AttitudeThrust:
        """Level attitude at the hover thrust, flagged saturated (the safe output for bad input)."""
        yaw = yaw_rad if yaw_rad is not None and math.isfinite(yaw_rad) else self._last_yaw_rad
        R, thrust, tilt, _ = attitude_from_acc(np.zeros(3), yaw, self.hover_thrust_frac, self.limits,
                                               tilt_compensation=self.tilt_compensation)
        return AttitudeThrust(rotmat_to_quat(R), thrust, np.zeros(3), tilt, True, np.zeros(3))

    def step(self, t_s: float, dt_s: float, ref: TrajState, meas_pos_ned_m, meas_vel_ned_mps,
             meas_quat_wxyz=None) -> AttitudeThrust:
        """One control step.

        Parameters
        ----------
        t_s : float
            Time of the step, s (only for logs; the reference is already sampled at it).
        dt_s : float
            Time since the previous step, s (integrator); clipped to [0, 0.1].
        ref : TrajState
            Reference position/velocity/acceleration (NED, m, m/s, m/s^2), yaw (rad), yaw rate (rad/s).
        meas_pos_ned_m, meas_vel_ned_mps : array (3,)
            Measured position and velocity in the reference's frame.
        meas_quat_wxyz : array (4,), optional
            Measured attitude; used for the body-rate feed-forward and as the start of the commanded yaw
            after :meth:`reset` (without it the commanded yaw starts at the reference yaw).

        Returns
        -------
        AttitudeThrust
            Always finite, within ``self.limits``.
        """
        try:
            p_ref = np.asarray(ref.pos_ned_m, float).reshape(3)
            v_ref = np.asarray(ref.vel_ned_mps, float).reshape(3)
            a_ref = np.asarray(ref.acc_ned_mps2, float).reshape(3)
            p = np.asarray(meas_pos_ned_m, float).reshape(3)
            v = np.asarray(meas_vel_ned_mps, float).reshape(3)
            yaw, yaw_rate = float(ref.yaw_rad), float(ref.yaw_rate_radps)
            dt = float(dt_s)
        except (TypeError, ValueError, AttributeError):
            return self._bad_input(t_s, None)
        if not (np.isfinite(p_ref).all() and np.isfinite(v_ref).all() and np.isfinite(a_ref).all()
                and np.isfinite(p).all() and np.isfinite(v).all() and math.isfinite(yaw)
                and math.isfinite(yaw_rate) and math.isfinite(dt)):
            return self._bad_input(t_s, yaw if math.isfinite(yaw) else None)
        dt = min(max(dt, 0.0), 0.1)
        gn, lim = self.gains, self.limits
        q_meas = None
        if meas_quat_wxyz is not None:
            q = np.asarray(meas_quat_wxyz, float)
            if q.shape == (4,) and np.isfinite(q).all() and 0.5 < np.linalg.norm(q) < 1.5:
                q_meas = q
        # velocity limits: the reference first, then the velocity the loop asks for
        v_ref, a_ref, bound = limit_reference(v_ref, a_ref, lim)
        tau = gn.ff_tau_s
        if self._a_ff is None or tau <= 0.0:
            self._a_ff = a_ref.copy()
        else:
            self._a_ff = self._a_ff + (1.0 - math.exp(-dt / tau)) * (a_ref - self._a_ff)
        a_ff = self._a_ff
        e_p = p_ref - p
        # the PD + feed-forward as a velocity loop: v_cmd = v_ref + (kp e_p + a_lead) / kv and
        # a = a_turn + kv (v_cmd - v), identical to a_ff + kp e_p + kv e_v while v_cmd is not clipped.
        # a_lead is the feed-forward that changes the speed (along the measured horizontal velocity, and
        # all of the vertical one); a_turn, the part across the horizontal velocity, only turns it.
        v_cmd = v_ref.copy()
        acc = np.zeros(3)
        if gn.kv_xy_ps > 0.0:
            vh = v[:2]
            sp = math.hypot(vh[0], vh[1])
            if sp > 0.05:
                u = vh / sp
                a_lead = float(a_ff[:2] @ u) * u
            else:
                a_lead = a_ff[:2]
            acc[:2] = a_ff[:2] - a_lead
            v_cmd[:2] += (gn.kp_xy_ps2 * e_p[:2] + a_lead) / gn.kv_xy_ps
        else:
            acc[:2] = a_ff[:2] + gn.kp_xy_ps2 * e_p[:2]
        if gn.kv_z_ps > 0.0:
            v_cmd[2] += (gn.kp_z_ps2 * e_p[2] + a_ff[2]) / gn.kv_z_ps
        else:
            acc[2] = a_ff[2] + gn.kp_z_ps2 * e_p[2]
        v_cmd, b_loop = clip_velocity(v_cmd, lim)
        bound = bound | b_loop
        if gn.kv_xy_ps > 0.0:
            acc[:2] += gn.kv_xy_ps * (v_cmd[:2] - v[:2])
        if gn.kv_z_ps > 0.0:
            acc[2] += gn.kv_z_ps * (v_cmd[2] - v[2])
        acc[2] += self.integ_z_mps2
        # yaw-rate limit: the commanded yaw follows the reference at most yaw_rate_max
        if self._yaw_cmd is None:
            self._yaw_cmd = (_yaw_of(q_meas) if q_meas is not None else yaw)
        step_max = lim.yaw_rate_max_radps * dt
        err = float(wrap_pi(yaw - self._yaw_cmd))
        if abs(err) > step_max:
            self._yaw_cmd = float(wrap_pi(self._yaw_cmd + math.copysign(step_max, err)))
            yaw_rate = math.copysign(lim.yaw_rate_max_radps, err)
            bound = bound | {"yaw_rate"}
        else:
            self._yaw_cmd = yaw
            if abs(yaw_rate) > lim.yaw_rate_max_radps:
                yaw_rate = math.copysign(lim.yaw_rate_max_radps, yaw_rate)
                bound = bound | {"yaw_rate"}
        yaw_cmd = self._yaw_cmd
        R, thrust, tilt, acc_sat = attitude_from_acc(acc, yaw_cmd, self.hover_thrust_frac, lim,
                                                     tilt_compensation=self.tilt_compensation)
        if acc_sat:
            bound = bound | {"acc"}
        if not (acc_sat or "v_up" in bound or "v_down" in bound):
            # conditional integration: no wind-up while a limit binds on the vertical
            ilim = gn.int_z_limit_mps2
            self.integ_z_mps2 = min(ilim, max(-ilim, self.integ_z_mps2 + gn.ki_z_ps3 * e_p[2] * dt))
        self._last_yaw_rad = yaw_cmd
        # feed-forward body rates: the (limited) yaw rate about NED down, seen in the body frame
        # R_body^T (0, 0, yaw_rate): the yaw rate times the last row of R_body
        rates = (_last_row_of_rotmat(q_meas) if q_meas is not None else R[2].copy()) * yaw_rate
        return AttitudeThrust(_rotmat_to_quat(R), thrust, rates, tilt, bool(bound), acc.copy(), frozenset(bound),
                              v_cmd, float(yaw_cmd))

    def _bad_input(self, t_s, yaw) -> AttitudeThrust:
        self.nonfinite_inputs += 1
        log.warning("setpoint: non-finite input at t=%s s; level hover setpoint", t_s)
        return self.hover_setpoint(yaw)


@dataclass(frozen=True)
class HoverEstimatorSettings:
    """Settings of :class:`HoverThrustEstimator`.

    Attributes
    ----------
    initial : float
        Starting estimate (PX4: MPC_THR_HOVER).
    min_frac, max_frac : float
        Hard bounds of the estimate.
    max_dev : float
        Largest deviation from ``initial`` the estimate may take (real PX4: 0.486-0.493 vs 0.5).
    tau_s : float
        Forgetting time constant of the least squares, s (slow: many seconds).
    window_s : float
        Length of the integration windows that form one measurement, s.
    max_tilt_rad : float
        Samples at larger tilt are skipped (the thrust model is least reliable there).
    max_acc_mps2 : float
        Windows whose mean vertical acceleration exceeds this are skipped (manoeuvres, ground contact).
    """

    initial: float = 0.5
    min_frac: float = 0.1
    max_frac: float = 0.9
    max_dev: float = 0.1
    tau_s: float = 8.0
    window_s: float = 0.5
    max_tilt_rad: float = math.radians(30.0)
    max_acc_mps2: float = 3.0

    def __post_init__(self):
        if not 0.0 < self.min_frac <= self.initial <= self.max_frac < 1.0:
            raise ValueError("HoverEstimatorSettings: need 0 < min_frac <= initial <= max_frac < 1")
        if not (self.tau_s > 0 and self.window_s > 0 and self.max_dev > 0):
            raise ValueError("HoverEstimatorSettings: tau_s, window_s and max_dev must be > 0")


class HoverThrustEstimator:
    """Online hover thrust from commanded thrust and measured vertical velocity (pure, time as argument).

    Model: along the vertical, ``dv_down/dt = g - g * (T cos(tilt)) / h`` with ``T`` the commanded
    normalised thrust and ``h`` the hover fraction. Integrating over a window of length ``W`` avoids
    differentiating noisy velocity: ``Y := g W - delta v_down = (1/h) * X`` with ``X := integral of
    g T cos(tilt) dt``. The estimate is the exponentially weighted least squares ``h = sum(X Y)/sum(Y^2)``
    seeded with ``initial`` (so it starts there and moves slowly), then clipped to its bounds.

    Feed it only while airborne; ``update`` takes an ``in_air`` flag and drops the window otherwise.
    """

    def __init__(self, settings: HoverEstimatorSettings = HoverEstimatorSettings()):
        self.s = settings
        h0 = settings.initial
        # the prior: tau's worth of hover windows that agree with the initial value; it fades with the
        # same forgetting as the data, so the estimate needs about tau seconds of flight to move
        y0 = G_MPS2 * settings.window_s
        n0 = settings.tau_s / settings.window_s
        self._sxy = n0 * h0 * y0 * y0
        self._syy = n0 * y0 * y0
        self._estimate = h0
        self.accepted_windows = 0
        self.rejected_windows = 0
        self._reset_window()

    def _reset_window(self) -> None:
        self._w_t0 = None
        self._w_v0 = 0.0
        self._w_x = 0.0
        self._w_tlast = None
        self._w_force = 0.0

    @property
    def hover_thrust(self) -> float:
        """Current estimate, normalised thrust (within the bounds)."""
        return self._estimate

    def update(self, t_s: float, thrust_cmd: float, quat_wxyz, vel_down_mps: float, in_air: bool) -> float:
        """Add one sample; returns the (possibly unchanged) estimate.

        Parameters
        ----------
        t_s : float
            Sample time, s (monotonic; a step back restarts the window).
        thrust_cmd : float
            Normalised thrust commanded at ``t_s`` (it acts from then until the next sample).
        quat_wxyz : array (4,)
            Measured attitude (body FRD -> NED).
        vel_down_mps : float
            Measured vertical velocity, NED down, m/s.
        in_air : bool
            Only airborne samples are used.
        """
        try:
            q = np.asarray(quat_wxyz, float).reshape(4)
            t, T, vz = float(t_s), float(thrust_cmd), float(vel_down_mps)
        except (TypeError, ValueError):
            self._reset_window()
            return self._estimate
        if not (in_air and np.isfinite(q).all() and math.isfinite(t) and math.isfinite(T)
                and math.isfinite(vz) and 0.0 < T <= 1.0):
            self._reset_window()
            return self._estimate
        n = float(np.linalg.norm(q))
        if not 0.5 < n < 1.5:
            self._reset_window()
            return self._estimate
        w, x, y, z = q / n
        cos_tilt = 1.0 - 2.0 * (x * x + y * y)      # R[2,2]: body z projected on the vertical
        if cos_tilt < math.cos(self.s.max_tilt_rad):
            self._reset_window()
            return self._estimate
        if self._w_t0 is None or self._w_tlast is None or t <= self._w_tlast or t - self._w_tlast > 0.2:
            self._w_t0, self._w_tlast, self._w_v0, self._w_x = t, t, vz, 0.0
            self._w_force = G_MPS2 * T * cos_tilt
            return self._estimate
        # the previous command acted over (t_last, t]; the velocity now shows its effect
        self._w_x += self._w_force * (t - self._w_tlast)
        self._w_force = G_MPS2 * T * cos_tilt
        self._w_tlast = t
        W = t - self._w_t0
        if W < self.s.window_s:
            return self._estimate
        dv = vz - self._w_v0
        X = self._w_x
        Y = G_MPS2 * W - dv
        self._w_t0, self._w_v0, self._w_x = t, vz, 0.0
        if abs(dv) / W > self.s.max_acc_mps2 or Y <= 0.3 * G_MPS2 * W:
            self.rejected_windows += 1
            return self._estimate
        keep = math.exp(-W / self.s.tau_s)
        self._sxy = keep * self._sxy + X * Y
        self._syy = keep * self._syy + Y * Y
        raw = self._sxy / self._syy
        lo = max(self.s.min_frac, self.s.initial - self.s.max_dev)
        hi = min(self.s.max_frac, self.s.initial + self.s.max_dev)
        self._estimate = float(min(hi, max(lo, raw)))
        self.accepted_windows += 1
        return self._estimate
