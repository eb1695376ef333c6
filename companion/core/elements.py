"""Control elements and trajectories (thesis ch. 4.4), sampled in closed form.

A trajectory is a sequence of constant control elements ``(v_tau, v_nu, omega, duration)``:
horizontal speed along the heading, vertical speed (positive **up**), yaw rate (NED sense, positive
turns right) and duration. Internal frame: local NED, metres, seconds, radians. The heading equals the
yaw: the body x axis points along the horizontal velocity.

Transition model
----------------
The thesis inserts an intermediate interval between two elements in which the speeds are adjusted. We
model it as a *linear ramp at the start of each element*:

- entering element ``k`` with speeds ``(v_tau_in, v_nu_in)`` (the speeds reached at the end of element
  ``k - 1``, or ``v0_tau_mps``/``v0_nu_mps`` for the first element), the speeds change linearly towards
  ``(v_tau_k, v_nu_k)`` over ``T_r = max(|dv_tau| / a_tau_max, |dv_nu| / a_nu_max)`` where
  ``a_tau_max = min(a_max_mps2, g * tan(tilt_max_rad))`` and ``a_nu_max = a_vert_max_mps2``;
  both components reach their targets together, so neither exceeds its limit;
- the yaw rate is ``omega_k`` for the whole element (it switches instantly, a yaw-rate step is cheap for
  a quadrotor) and the ramp is part of the element's duration;
- if ``T_r`` is longer than the element, the ramp is cut at the element's end: the next element starts
  from the speeds actually reached. Accelerations therefore never exceed the limits, at the cost of a
  speed that lags the plan for very short elements.

The centripetal acceleration ``v_tau * omega`` is set by the plan itself; keeping it within the tilt
limit is the planners' job (``TransitionLimits.lateral_ok`` helps them check).

Over a piece with constant ``omega`` and linearly varying speed ``v(s) = v0 + a s`` the horizontal
position is, writing the horizontal plane as complex numbers ``x + i y`` (north + i east)::

    p(t) = p0 + exp(i psi0) * (v0 t E1(omega t) + a t^2 E2(omega t)),
    E1(x) = (exp(i x) - 1) / (i x),        E2(x) = exp(i x) / (i x) + (exp(i x) - 1) / x^2,

with the power series ``E1 = sum (i x)^n / (n+1)!`` and ``E2 = sum (i x)^n / (n! (n+2))`` near
``x = 0``, so the formulas are exact and smooth at ``omega = 0``. The altitude changes as
``v_nu0 t + a_nu t^2 / 2``.

Out of range
------------
Before ``t0_s`` ``sample`` returns the start position and yaw with the start velocity, zero
acceleration and zero yaw rate (the vehicle "waits" at the start). After ``t_end_s`` the state is
extrapolated with the last element's yaw rate at the speeds reached at the end, without acceleration.
"""
from __future__ import annotations

import bisect
import cmath
import math
import struct
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

G_MPS2 = 9.81
_SERIES_X = 0.2          # below |omega t| = 0.2 the power series (12 terms) is accurate to ~1e-16
_SERIES_TERMS = 12


# ----------------------------------------------------------------------------------------------
# Boundary types
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Element:
    """One constant control element (thesis fig. 4.7).

    Attributes
    ----------
    v_tau_mps : float
        Horizontal speed along the heading, m/s (>= 0 in plans; a negative sign is kept).
    v_nu_mps : float
        Vertical speed, m/s, positive **up** (climb).
    omega_radps : float
        Yaw rate, rad/s, NED sense: positive turns right (clockwise seen from above).
    duration_s : float
        Duration, s, > 0.
    """

    v_tau_mps: float
    v_nu_mps: float
    omega_radps: float
    duration_s: float

    def __post_init__(self):
        vals = (self.v_tau_mps, self.v_nu_mps, self.omega_radps, self.duration_s)
        if not all(math.isfinite(float(v)) for v in vals):
            raise ValueError(f"element {vals}: all fields must be finite")
        if not float(self.duration_s) > 0.0:
            raise ValueError(f"element duration {self.duration_s} s must be > 0")

    @property
    def turn_radius_m(self) -> float:
        """Signed horizontal turn radius ``v_tau/omega`` in m (inf for a straight line)."""
        return math.inf if self.omega_radps == 0.0 else self.v_tau_mps / self.omega_radps


@dataclass(frozen=True)
class TransitionLimits:
    """Limits of the speed transitions between elements.

    Attributes
    ----------
    a_max_mps2 : float
        Horizontal (tangential) acceleration cap, m/s^2.
    tilt_max_rad : float
        Maximum tilt, rad; ``g * tan(tilt_max)`` also caps the tangential acceleration.
    a_vert_max_mps2 : float
        Vertical acceleration cap, m/s^2.
    """

    a_max_mps2: float = 2.0
    tilt_max_rad: float = math.radians(20.0)
    a_vert_max_mps2: float = 1.5

    def __post_init__(self):
        if not (self.a_max_mps2 > 0 and self.a_vert_max_mps2 > 0 and 0 < self.tilt_max_rad < math.pi / 2):
            raise ValueError(f"transition limits {self}: accelerations must be > 0, tilt in (0, pi/2)")

    @property
    def a_tau_max_mps2(self) -> float:
        """Tangential acceleration used in the ramps, m/s^2."""
        return min(self.a_max_mps2, G_MPS2 * math.tan(self.tilt_max_rad))

    @property
    def a_horizontal_max_mps2(self) -> float:
        """Largest horizontal acceleration the tilt allows, m/s^2."""
        return G_MPS2 * math.tan(self.tilt_max_rad)

    def lateral_ok(self, element: Element) -> bool:
        """True when the element's centripetal acceleration ``|v_tau omega|`` is within the tilt limit."""
        return abs(element.v_tau_mps * element.omega_radps) <= self.a_horizontal_max_mps2 + 1e-12


@dataclass(frozen=True)
class TrajState:
    """The state of a trajectory at one time, NED.

    Attributes
    ----------
    t_s : float
        Absolute time, s.
    pos_ned_m, vel_ned_mps, acc_ned_mps2 : np.ndarray, shape (3,)
        Position (m), velocity (m/s), acceleration (m/s^2, includes the centripetal ``v_tau*omega``).
    yaw_rad : float
        Heading = yaw, rad (0 north, +pi/2 east). Not wrapped: it accumulates along turns.
    yaw_rate_radps : float
        rad/s, positive turns right.
    """

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    acc_ned_mps2: np.ndarray
    yaw_rad: float
    yaw_rate_radps: float

    @property
    def v_tau_mps(self) -> float:
        """Horizontal speed along the heading, m/s (negative when flying backwards)."""
        return float(self.vel_ned_mps[0] * math.cos(self.yaw_rad) + self.vel_ned_mps[1] * math.sin(self.yaw_rad))

    @property
    def v_nu_mps(self) -> float:
        """Vertical speed, m/s, positive up."""
        return float(-self.vel_ned_mps[2])


# ----------------------------------------------------------------------------------------------
# Closed-form kernels (vectorised)
# ----------------------------------------------------------------------------------------------
# The power series of E1 and E2 split into real and imaginary parts, each a polynomial in y = x^2 of
# _SERIES_TERMS / 2 terms (the same truncation as the scalar series): E1 = sum (ix)^n/(n+1)!,
# E2 = sum (ix)^n/(n!(n+2)). Columns: Re E1, Im E1 / x, Re E2, Im E2 / x; rows: the powers of y.
_SERIES_POWERS = np.arange(_SERIES_TERMS // 2, dtype=float)
_SERIES_COEFS = np.array([[(-1) ** m / math.factorial(2 * m + 1), (-1) ** m / math.factorial(2 * m + 2),
                           (-1) ** m / (math.factorial(2 * m) * (2 * m + 2)),
                           (-1) ** m / (math.factorial(2 * m + 1) * (2 * m + 3))]
                          for m in range(_SERIES_TERMS // 2)])


def _e1_e2(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``E1(x) = int_0^1 exp(i x u) du`` and ``E2(x) = int_0^1 u exp(i x u) du``, complex, any shape.

    Below ``|x| = _SERIES_X`` the power series (the closed forms cancel catastrophically there), as
    four real polynomials in ``x^2`` evaluated by one matrix product; above, the closed forms in real
    arithmetic. Agrees with ``_e1_e2_scalar`` to a few 1e-16.
    """
    x = np.asarray(x, dtype=float)
    small = np.abs(x) < _SERIES_X
    n_small = int(np.count_nonzero(small))
    if n_small:
        xs = x if n_small == x.size else np.where(small, x, 0.0)
        acc = np.power((xs * xs)[..., None], _SERIES_POWERS) @ _SERIES_COEFS   # [..., 4]
        e1s = acc[..., 0] + 1j * (xs * acc[..., 1])
        e2s = acc[..., 2] + 1j * (xs * acc[..., 3])
        if n_small == x.size:
            return e1s, e2s
    xl = np.where(small, 1.0, x) if n_small else x
    c, s = np.cos(xl), np.sin(xl)
    inv = 1.0 / xl
    # E1 = (e^{ix} - 1) / (ix),  E2 = e^{ix} / (ix) + (e^{ix} - 1) / x^2
    e1l = s * inv + 1j * ((1.0 - c) * inv)
    e2l = (s + (c - 1.0) * inv) * inv + 1j * ((s * inv - c) * inv)
    if not n_small:
        return e1l, e2l
    return np.where(small, e1s, e1l), np.where(small, e2s, e2l)


def _arc_kernel(tau: np.ndarray, vt0, at, vn0, an) -> np.ndarray:
    """``int_0^tau |(vt0 + at s, vn0 + an s)| ds`` in closed form (vectorised), m."""
    tau, vt0, at, vn0, an = np.broadcast_arrays(*(np.asarray(v, float) for v in (tau, vt0, at, vn0, an)))
    a2 = at * at + an * an
    out = np.hypot(vt0, vn0) * tau  # a = 0: constant speed
    acc = a2 > 1e-24
    if np.any(acc):
        A = np.sqrt(a2[acc])
        u0 = (vt0[acc] * at[acc] + vn0[acc] * an[acc]) / a2[acc]  # shift so the speed is A*sqrt(u^2 + c^2)
        h = np.abs(vt0[acc] * an[acc] - vn0[acc] * at[acc]) / A  # speed component perpendicular to the ramp
        c = h / A

        def prim(u):
            f = np.sqrt(u * u + c * c)
            with np.errstate(divide="ignore", invalid="ignore"):
                lg = np.where(c > 0, c * c * np.arcsinh(np.where(c > 0, u / np.where(c > 0, c, 1.0), 0.0)), 0.0)
            return 0.5 * A * (u * f + lg)

        out = out.copy()
        out[acc] = prim(u0 + tau[acc]) - prim(u0)
    return out


def _e1_e2_scalar(x: float) -> tuple[complex, complex]:
    """Scalar ``_e1_e2`` (construction of trajectories calls it per piece; numpy is slow for one value)."""
    if abs(x) < _SERIES_X:
        e1 = e2 = 0j
        term = 1 + 0j
        for n in range(_SERIES_TERMS):
            e1 += term / (n + 1)
            e2 += term / (n + 2)
            term *= 1j * x / (n + 1)
        return e1, e2
    ex = cmath.exp(1j * x)
    return (ex - 1.0) / (1j * x), ex / (1j * x) + (ex - 1.0) / (x * x)


def _arc_scalar(tau: float, vt0: float, at: float, vn0: float, an: float) -> float:
    """Scalar ``_arc_kernel``."""
    a2 = at * at + an * an
    if a2 <= 1e-24:
        return math.hypot(vt0, vn0) * tau
    A = math.sqrt(a2)
    u0 = (vt0 * at + vn0 * an) / a2
    c = abs(vt0 * an - vn0 * at) / A / A

    def prim(u):
        f = math.sqrt(u * u + c * c)
        return 0.5 * A * (u * f + (c * c * math.asinh(u / c) if c > 0 else 0.0))

    return prim(u0 + tau) - prim(u0)


@dataclass(frozen=True)
class _Pieces:
    """Flat arrays of the constant-omega, linear-speed pieces (one or two per element)."""

    t_start: np.ndarray
    dur: np.ndarray
    xy0: np.ndarray     # complex
    z0: np.ndarray      # NED down
    psi0: np.ndarray
    vt0: np.ndarray
    at: np.ndarray
    vn0: np.ndarray
    an: np.ndarray
    om: np.ndarray
    s0: np.ndarray      # arc length at the start of the piece


def _eval_pos(pc: _Pieces, idx: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Closed-form positions ``[n, 3]`` of piece ``idx`` at local time ``tau`` (``_eval``'s first output)."""
    psi0, om, vt0, at = pc.psi0[idx], pc.om[idx], pc.vt0[idx], pc.at[idx]
    vn0, an = pc.vn0[idx], pc.an[idx]
    e1, e2 = _e1_e2(om * tau)
    rot0 = np.exp(1j * psi0)
    xy = pc.xy0[idx] + rot0 * (vt0 * tau * e1 + at * tau * tau * e2)
    z = pc.z0[idx] - (vn0 * tau + 0.5 * an * tau * tau)
    pos = np.empty((np.size(tau), 3))
    pos[:, 0], pos[:, 1], pos[:, 2] = xy.real, xy.imag, z
    return pos


def _eval(pc: _Pieces, idx: np.ndarray, tau: np.ndarray):
    """Closed-form state of piece ``idx`` at local time ``tau`` (arrays)."""
    psi0, om, vt0, at = pc.psi0[idx], pc.om[idx], pc.vt0[idx], pc.at[idx]
    vn0, an = pc.vn0[idx], pc.an[idx]
    pos = _eval_pos(pc, idx, tau)
    psi = psi0 + om * tau
    rot = np.exp(1j * psi)
    vt = vt0 + at * tau
    vxy = vt * rot
    axy = at * rot + 1j * om * vt * rot  # tangential + centripetal (to the right for om > 0)
    n = np.size(tau)
    vel = np.empty((n, 3))
    acc = np.empty((n, 3))
    vel[:, 0], vel[:, 1], vel[:, 2] = vxy.real, vxy.imag, -(vn0 + an * tau)
    acc[:, 0], acc[:, 1], acc[:, 2] = axy.real, axy.imag, -an
    return pos, vel, acc, psi, om.copy()


# ----------------------------------------------------------------------------------------------
# Trajectory
# ----------------------------------------------------------------------------------------------
_MAGIC = b"TRJ"
_VERSION = 1
_HEADER = struct.Struct("<3sBI")       # magic, version, number of elements
_BODY = struct.Struct("<10d")          # t0, pos0[3], yaw0, v0_tau, v0_nu, a_max, tilt_max, a_vert_max
_ELEM = struct.Struct("<4d")


@dataclass(frozen=True)
class Trajectory:
    """A sequence of control elements starting at absolute time ``t0_s`` (NED).

    Parameters
    ----------
    t0_s : float
        Absolute start time of the first element, s.
    pos0_ned_m : array-like, shape (3,)
        Start position, NED m.
    yaw0_rad : float
        Start heading/yaw, rad.
    elements : sequence of Element
        May be empty (then the start state is extrapolated at constant speed, straight).
    v0_tau_mps, v0_nu_mps : float or None
        Speeds at ``t0_s`` (m/s); ``None`` means "already at the first element's speeds" (no initial
        transition).
    limits : TransitionLimits
        Acceleration/tilt limits of the transitions (see the module docstring).
    """

    t0_s: float
    pos0_ned_m: tuple
    yaw0_rad: float
    elements: tuple
    v0_tau_mps: float | None = None
    v0_nu_mps: float | None = None
    limits: TransitionLimits = TransitionLimits()
    _pc: _Pieces = field(init=False, repr=False, compare=False)
    _elem_t: tuple = field(init=False, repr=False, compare=False)
    _end: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        p0 = tuple(float(v) for v in np.asarray(self.pos0_ned_m, float).reshape(3))
        object.__setattr__(self, "pos0_ned_m", p0)
        object.__setattr__(self, "t0_s", float(self.t0_s))
        object.__setattr__(self, "yaw0_rad", float(self.yaw0_rad))
        els = tuple(self.elements)
        if not all(isinstance(e, Element) for e in els):
            raise TypeError("elements must be Element instances")
        object.__setattr__(self, "elements", els)
        first = els[0] if els else None
        v0t = self.v0_tau_mps if self.v0_tau_mps is not None else (first.v_tau_mps if first else 0.0)
        v0n = self.v0_nu_mps if self.v0_nu_mps is not None else (first.v_nu_mps if first else 0.0)
        object.__setattr__(self, "v0_tau_mps", float(v0t))
        object.__setattr__(self, "v0_nu_mps", float(v0n))
        if not all(math.isfinite(v) for v in (*p0, self.t0_s, self.yaw0_rad, v0t, v0n)):
            raise ValueError("trajectory start state must be finite")
        self._build()

    # -- construction of the pieces -----------------------------------------------------------
    def _build(self):
        lim = self.limits
        rows = []   # one tuple per piece, in the order of the _Pieces fields
        t = self.t0_s
        xy = complex(self.pos0_ned_m[0], self.pos0_ned_m[1])
        z = self.pos0_ned_m[2]
        psi = self.yaw0_rad
        vt, vn = self.v0_tau_mps, self.v0_nu_mps
        s = 0.0
        elem_t = []

        def add(dur, at, an, om):
            nonlocal t, xy, z, psi, vt, vn, s
            rows.append((t, dur, xy, z, psi, vt, at, vn, an, om, s))
            if not math.isfinite(dur):
                return
            e1, e2 = _e1_e2_scalar(om * dur)
            xy = xy + cmath.exp(1j * psi) * (vt * dur * e1 + at * dur * dur * e2)
            z = z - (vn * dur + 0.5 * an * dur * dur)
            s = s + _arc_scalar(dur, vt, at, vn, an)
            psi = psi + om * dur
            vt, vn = vt + at * dur, vn + an * dur
            t = t + dur

        for e in self.elements:
            elem_t.append(t)
            dvt, dvn = e.v_tau_mps - vt, e.v_nu_mps - vn
            tr = max(abs(dvt) / lim.a_tau_max_mps2, abs(dvn) / lim.a_vert_max_mps2)
            t_end_e = t + e.duration_s
            if tr > 0.0:
                at, an = dvt / tr, dvn / tr
                if tr >= e.duration_s:
                    add(e.duration_s, at, an, e.omega_radps)
                else:
                    add(tr, at, an, e.omega_radps)
                    vt, vn = e.v_tau_mps, e.v_nu_mps  # exact targets, no round-off drift
                    add(t_end_e - t, 0.0, 0.0, e.omega_radps)
            else:
                add(e.duration_s, 0.0, 0.0, e.omega_radps)
            t = t_end_e
        # Virtual piece: extrapolation after the end (constant speeds, last yaw rate).
        om_last = self.elements[-1].omega_radps if self.elements else 0.0
        add(math.inf, 0.0, 0.0, om_last)
        cols = list(zip(*rows))
        arr = [np.array(v, dtype=complex if i == 2 else float) for i, v in enumerate(cols)]
        object.__setattr__(self, "_pc", _Pieces(*arr))
        object.__setattr__(self, "_elem_t", tuple(elem_t))
        object.__setattr__(self, "_end", (vt, vn))

    # -- time span ------------------------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        """Total duration of the elements, s."""
        return float(sum(e.duration_s for e in self.elements))

    @property
    def t_end_s(self) -> float:
        """Absolute end time of the last element, s."""
        return float(self._pc.t_start[-1])

    @property
    def element_start_times_s(self) -> tuple:
        """Absolute start time of each element, s."""
        return self._elem_t

    def element_index_at(self, t_s: float) -> int:
        """Index of the element active at ``t_s`` (clipped to ``[0, len - 1]``; -1 if empty)."""
        if not self.elements:
            return -1
        return max(0, min(len(self.elements) - 1, bisect.bisect_right(self._elem_t, float(t_s)) - 1))

    # -- sampling -------------------------------------------------------------------------------
    def sample_many(self, ts) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """States at times ``ts`` (s, any order).

        Returns
        -------
        pos[n,3] (m), vel[n,3] (m/s), acc[n,3] (m/s^2), yaw[n] (rad), yaw_rate[n] (rad/s), NED.
        """
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        pc = self._pc
        before = ts < self.t0_s
        tc = np.where(before, self.t0_s, ts)
        idx = np.clip(np.searchsorted(pc.t_start, tc, side="right") - 1, 0, len(pc.t_start) - 1)
        pos, vel, acc, yaw, yr = _eval(pc, idx, tc - pc.t_start[idx])
        if np.any(before):
            acc[before] = 0.0
            yr[before] = 0.0
        return pos, vel, acc, yaw, yr

    def positions_many(self, ts) -> np.ndarray:
        """Positions ``[n, 3]`` (NED m) at times ``ts``: ``sample_many(ts)[0]`` without the other outputs."""
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        pc = self._pc
        tc = np.where(ts < self.t0_s, self.t0_s, ts)
        idx = np.clip(np.searchsorted(pc.t_start, tc, side="right") - 1, 0, len(pc.t_start) - 1)
        return _eval_pos(pc, idx, tc - pc.t_start[idx])

    def sample(self, t_s: float) -> TrajState:
        """State at absolute time ``t_s`` (see the module docstring for times out of range)."""
        pos, vel, acc, yaw, yr = self.sample_many([t_s])
        return TrajState(float(t_s), pos[0], vel[0], acc[0], float(yaw[0]), float(yr[0]))

    def sample_fast(self, t_s: float) -> TrajState:
        """``sample(t_s)`` in scalar arithmetic (about 10x cheaper for one time: the 60 Hz setpoint stream).

        The same closed form as ``sample``; the values agree to rounding (~1e-15), not bit for bit, so
        planners keep ``sample``/``sample_many``.
        """
        pc = self._pc
        t = float(t_s)
        before = t < self.t0_s
        tc = self.t0_s if before else t
        k = min(max(bisect.bisect_right(pc.t_start, tc) - 1, 0), len(pc.t_start) - 1)
        tau = tc - float(pc.t_start[k])
        psi0, om, vt0, at = float(pc.psi0[k]), float(pc.om[k]), float(pc.vt0[k]), float(pc.at[k])
        vn0, an = float(pc.vn0[k]), float(pc.an[k])
        e1, e2 = _e1_e2_scalar(om * tau)
        xy = complex(pc.xy0[k]) + cmath.exp(1j * psi0) * (vt0 * tau * e1 + at * tau * tau * e2)
        z = float(pc.z0[k]) - (vn0 * tau + 0.5 * an * tau * tau)
        psi = psi0 + om * tau
        rot = cmath.exp(1j * psi)
        vt = vt0 + at * tau
        vxy = vt * rot
        if before:
            axy, a_d, yr = 0j, 0.0, 0.0
        else:
            axy, a_d, yr = at * rot + 1j * om * vt * rot, -an, om
        return TrajState(t, np.array([xy.real, xy.imag, z]), np.array([vxy.real, vxy.imag, -(vn0 + an * tau)]),
                         np.array([axy.real, axy.imag, a_d if not before else 0.0]), psi, yr)

    def end_speeds(self) -> tuple[float, float]:
        """``(v_tau, v_nu)`` reached at the end, m/s."""
        return self._end

    # -- arc length -----------------------------------------------------------------------------
    def arc_length_at(self, t_s) -> np.ndarray | float:
        """Travelled 3D arc length (horizontal and vertical) from ``t0_s`` to ``t_s``, m (0 before t0)."""
        scalar = np.ndim(t_s) == 0
        ts = np.maximum(np.atleast_1d(np.asarray(t_s, float)), self.t0_s)
        pc = self._pc
        idx = np.clip(np.searchsorted(pc.t_start, ts, side="right") - 1, 0, len(pc.t_start) - 1)
        s = pc.s0[idx] + _arc_kernel(ts - pc.t_start[idx], pc.vt0[idx], pc.at[idx], pc.vn0[idx], pc.an[idx])
        return float(s[0]) if scalar else s

    def time_at_arc_length(self, s_m: float) -> float:
        """The first absolute time at which the arc length reaches ``s_m``, s.

        ``s_m <= 0`` gives ``t0_s``; beyond the end the last speeds are extrapolated (``inf`` if the
        trajectory ends stopped and ``s_m`` is never reached).
        """
        s_m = float(s_m)
        pc = self._pc
        if s_m <= 0.0:
            return self.t0_s
        # the piece with s0[k] < s_m <= s0[k + 1] (zero-length pieces share s0 and are skipped)
        k = max(0, int(np.searchsorted(pc.s0, s_m, side="left")) - 1)
        vt0, at, vn0, an, dur = pc.vt0[k], pc.at[k], pc.vn0[k], pc.an[k], pc.dur[k]
        target = s_m - pc.s0[k]
        if at == 0.0 and an == 0.0:
            sp = math.hypot(vt0, vn0)
            if sp <= 0.0:
                return math.inf if not math.isfinite(dur) else float(pc.t_start[k] + dur)
            return float(pc.t_start[k] + min(target / sp, dur))
        # Ramp piece: arc length is monotone in tau; bracketed Newton/bisection on the closed form.
        lo, hi = 0.0, float(dur)
        tau = 0.5 * (lo + hi)
        for _ in range(100):
            f = _arc_scalar(tau, vt0, at, vn0, an) - target
            if f > 0:
                hi = tau
            else:
                lo = tau
            sp = math.hypot(vt0 + at * tau, vn0 + an * tau)
            nt = tau - f / sp if sp > 1e-12 else 0.5 * (lo + hi)
            if not (lo < nt < hi):
                nt = 0.5 * (lo + hi)
            if abs(nt - tau) < 1e-14 * max(1.0, abs(tau)) or hi - lo < 1e-15:
                tau = nt
                break
            tau = nt
        return float(pc.t_start[k] + tau)

    def times_at_arc_length(self, s_m) -> np.ndarray:
        """``time_at_arc_length`` of every value of ``s_m`` (array), s: the same values, vectorised over
        the constant-speed pieces (a closed form); values on speed ramps take the scalar root-finder."""
        s = np.atleast_1d(np.asarray(s_m, float))
        pc = self._pc
        out = np.full(s.shape, self.t0_s)
        pos = s > 0.0
        if not pos.any():
            return out
        k = np.maximum(np.searchsorted(pc.s0, s, side="left") - 1, 0)
        const = pos & (pc.at[k] == 0.0) & (pc.an[k] == 0.0)
        if const.any():
            kc = k[const]
            # math.hypot per piece: the scalar version's rounding (np.hypot can differ in the last bit)
            sp = np.array([math.hypot(a, b) for a, b in zip(pc.vt0.tolist(), pc.vn0.tolist())])[kc]
            dur = pc.dur[kc]
            moving = sp > 0.0
            with np.errstate(divide="ignore", invalid="ignore"):
                run = pc.t_start[kc] + np.minimum((s[const] - pc.s0[kc]) / np.where(moving, sp, 1.0), dur)
            stopped = np.where(np.isfinite(dur), pc.t_start[kc] + dur, np.inf)
            out[const] = np.where(moving, run, stopped)
        for i in np.nonzero(pos & ~const)[0]:
            out[i] = self.time_at_arc_length(float(s[i]))
        return out

    # -- derived trajectories --------------------------------------------------------------------
    def shifted_tail(self, t_s: float, extend_s: float = 1.0) -> "Trajectory":
        """The rest of the plan from absolute time ``t_s``: flies exactly like ``self`` from there on.

        Starts at ``t_s`` from this trajectory's state (position, yaw, speeds, and the ongoing speed
        ramp continues at the same rates). If ``t_s`` is at or past the end, returns one element of
        ``extend_s`` seconds with the last controls at the speeds reached (used for fallbacks).
        """
        t_s = max(float(t_s), self.t0_s)
        st = self.sample(t_s)
        vt, vn = self._speeds_at(t_s)
        if not self.elements:
            return Trajectory(t_s, st.pos_ned_m, st.yaw_rad, (), vt, vn, self.limits)
        if t_s >= self.t_end_s - 1e-9:
            last = self.elements[-1]
            vte, vne = self._end
            el = Element(vte, vne, last.omega_radps, extend_s)
            return Trajectory(t_s, st.pos_ned_m, st.yaw_rad, (el,), vte, vne, self.limits)
        k = self.element_index_at(t_s)
        e = self.elements[k]
        rest = self._elem_t[k] + e.duration_s - t_s
        head = (Element(e.v_tau_mps, e.v_nu_mps, e.omega_radps, rest),) if rest > 1e-9 else ()
        return Trajectory(t_s, st.pos_ned_m, st.yaw_rad, head + self.elements[k + 1:], vt, vn, self.limits)

    def _speeds_at(self, t_s: float) -> tuple[float, float]:
        pc = self._pc
        tc = max(float(t_s), self.t0_s)
        k = int(np.clip(np.searchsorted(pc.t_start, tc, side="right") - 1, 0, len(pc.t_start) - 1))
        tau = tc - pc.t_start[k]
        return float(pc.vt0[k] + pc.at[k] * tau), float(pc.vn0[k] + pc.an[k] * tau)

    @staticmethod
    def hover(t0_s: float, pos_ned_m, yaw_rad: float, duration_s: float = 5.0,
              v0_tau_mps: float = 0.0, v0_nu_mps: float = 0.0,
              limits: TransitionLimits = TransitionLimits()) -> "Trajectory":
        """A stop-and-hover trajectory: brake from ``(v0_tau, v0_nu)`` within the limits, then hold."""
        return Trajectory(t0_s, pos_ned_m, yaw_rad, (Element(0.0, 0.0, 0.0, duration_s),),
                          v0_tau_mps, v0_nu_mps, limits)

    @staticmethod
    def stop_from_state(state: TrajState, duration_s: float = 5.0,
                        limits: TransitionLimits = TransitionLimits()) -> "Trajectory":
        """Stop-and-hover from a ``TrajState`` (its time, position, yaw and speeds)."""
        return Trajectory.hover(state.t_s, state.pos_ned_m, state.yaw_rad, duration_s,
                                state.v_tau_mps, state.v_nu_mps, limits)

    # -- serialisation --------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        """Compact versioned little-endian encoding (``b'TRJ'``, version, count, float64 fields)."""
        lim = self.limits
        out = [_HEADER.pack(_MAGIC, _VERSION, len(self.elements)),
               _BODY.pack(self.t0_s, *self.pos0_ned_m, self.yaw0_rad, self.v0_tau_mps, self.v0_nu_mps,
                          lim.a_max_mps2, lim.tilt_max_rad, lim.a_vert_max_mps2)]
        out += [_ELEM.pack(e.v_tau_mps, e.v_nu_mps, e.omega_radps, e.duration_s) for e in self.elements]
        return b"".join(out)

    @staticmethod
    def from_bytes(b: bytes) -> "Trajectory":
        """Decode ``to_bytes``; raises ``ValueError`` on a malformed or unknown-version payload."""
        b = bytes(b)
        if len(b) < _HEADER.size + _BODY.size:
            raise ValueError("trajectory payload too short")
        magic, ver, n = _HEADER.unpack_from(b, 0)
        if magic != _MAGIC:
            raise ValueError("not a trajectory payload")
        if ver != _VERSION:
            raise ValueError(f"trajectory payload version {ver} unsupported (expected {_VERSION})")
        if len(b) != _HEADER.size + _BODY.size + n * _ELEM.size:
            raise ValueError("trajectory payload length does not match its element count")
        t0, x, y, z, yaw, vt, vn, am, tilt, av = _BODY.unpack_from(b, _HEADER.size)
        off = _HEADER.size + _BODY.size
        els = tuple(Element(*_ELEM.unpack_from(b, off + i * _ELEM.size)) for i in range(n))
        return Trajectory(t0, (x, y, z), yaw, els, vt, vn, TransitionLimits(am, tilt, av))


def stack_elements(elements: Sequence[Element]) -> np.ndarray:
    """Elements as an array ``[n, 4]`` of ``(v_tau, v_nu, omega, duration)``."""
    return np.array([[e.v_tau_mps, e.v_nu_mps, e.omega_radps, e.duration_s] for e in elements], float).reshape(-1, 4)
