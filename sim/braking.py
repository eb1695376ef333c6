"""How an emulated autopilot enters a position hold at speed: a braking reference to a stop point ahead.

A real PX4 (Hold / Loiter entry) or ArduCopter (LOITER, BRAKE, GUIDED stop) does not snap its position
target to where the vehicle was when the mode changed: it computes where the vehicle can stop from its
velocity and its braking deceleration and brakes smoothly to that point, without coming back. The flight
stacks here do the same with :class:`BrakingPath`: a straight-line reference from the entry point
``p0`` along the entry velocity ``v0`` (horizontally and vertically apart) whose deceleration rises to
``a`` at the jerk ``j``, stays there and falls back to zero as the speed reaches zero, with its velocity
and acceleration as feed-forward for the position controller; it ends at rest at
:func:`stop_point_ned_m`, ``p0`` plus :func:`braking_distance_m` along each direction::

    d(v) = v^2 / (2 a) + v a / (2 j)     (v >= a^2 / j; below: v sqrt(v / j), a triangular profile)

horizontally with ``v = |v0_xy|`` and the horizontal deceleration, vertically with ``|vz0|`` and the
deceleration braking a climb or a descent. The flight stacks track it with a little lag (their
attitude loop): from steady flight they stop up to about ``0.07 s * v`` beyond that point, never short
of it, and come back at most a few centimetres; a hold entered while still accelerating overruns it
further and comes back up to 0.1 m (``StackBase._braking_setpoint``; measured in
tests/test_sim_hold_braking.py, docs/SIMULATOR.md "Hold at speed").
A hold entered at rest is a plain position hold at ``p0``. Pure code: times are arguments.

Use: ``path = BrakingPath.start(p0, v0, t_s, acc_xy_mps2, acc_up_mps2, acc_down_mps2, jerk_mps3)`` on entry, then
``pos, vel, acc = path.sample(t_s)`` every position-controller tick.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _profile(speed: float, acc: float, jerk: float) -> tuple[float, float, float]:
    """The braking profile of ``speed`` with deceleration ``acc`` reached at ``jerk``: (peak deceleration,
    ramp time, constant-deceleration time). ``jerk`` inf: no ramps."""
    if not math.isfinite(jerk) or jerk <= 0.0:
        return acc, 0.0, speed / acc
    t_ramp = acc / jerk
    if speed >= acc * t_ramp:
        return acc, t_ramp, speed / acc - t_ramp
    peak = math.sqrt(speed * jerk)          # too slow to reach acc: a triangular profile
    return peak, peak / jerk, 0.0


def braking_distance_m(speed_mps: float, acc_mps2: float, jerk_mps3: float = math.inf) -> float:
    """How far a vehicle at ``speed_mps`` travels braking to rest with deceleration ``acc_mps2`` reached
    and released at ``jerk_mps3``: ``v^2 / (2 a) + v a / (2 j)`` (``v a / (2 j)`` only while ``v >= a^2 / j``;
    below, a triangular profile: ``v sqrt(v / j)``), m."""
    if speed_mps <= 0.0 or acc_mps2 <= 0.0:
        return 0.0
    peak, t_ramp, t_const = _profile(speed_mps, acc_mps2, jerk_mps3)
    return 0.5 * speed_mps * (2.0 * t_ramp + t_const)   # the speed curve is symmetric: mean speed v / 2


def _axis(speed: float, acc: float, jerk: float, tau: float) -> tuple[float, float, float]:
    """Distance, speed and acceleration (all along the braking direction) ``tau`` after entry."""
    if speed <= 0.0 or acc <= 0.0:
        return 0.0, 0.0, 0.0
    a, tr, tc = _profile(speed, acc, jerk)
    j = a / tr if tr > 0.0 else 0.0
    if tau >= 2.0 * tr + tc:
        return braking_distance_m(speed, acc, jerk), 0.0, 0.0
    if tau < tr:                                   # deceleration ramping up
        return speed * tau - j * tau ** 3 / 6.0, speed - 0.5 * j * tau * tau, -j * tau
    d1, v1 = speed * tr - a * tr * tr / 6.0, speed - 0.5 * a * tr
    s = tau - tr
    if s < tc:                                     # constant deceleration
        return d1 + v1 * s - 0.5 * a * s * s, v1 - a * s, -a
    d2, v2 = d1 + v1 * tc - 0.5 * a * tc * tc, v1 - a * tc
    s -= tc                                        # deceleration ramping down
    return (d2 + v2 * s - 0.5 * a * s * s + j * s ** 3 / 6.0, max(v2 - a * s + 0.5 * j * s * s, 0.0),
            -a + j * s)


def _vertical_acc(vz_ned_mps: float, acc_up_mps2: float, acc_down_mps2: float) -> float:
    """The deceleration braking a vertical speed (NED: positive down): a descent brakes by accelerating
    up (``acc_up``), a climb by accelerating down (``acc_down``)."""
    return acc_up_mps2 if vz_ned_mps > 0.0 else acc_down_mps2


def stop_point_ned_m(pos_ned_m, vel_ned_mps, acc_xy_mps2: float, acc_up_mps2: float, acc_down_mps2: float,
                     jerk_mps3: float = math.inf) -> np.ndarray:
    """Where a vehicle entering a hold at ``pos_ned_m`` with ``vel_ned_mps`` comes to rest (see the module
    docstring), world NED m."""
    p = np.asarray(pos_ned_m, float).reshape(3)
    v = np.asarray(vel_ned_mps, float).reshape(3)
    out = p.copy()
    h = math.hypot(v[0], v[1])
    if h > 0.0:
        out[:2] += v[:2] / h * braking_distance_m(h, acc_xy_mps2, jerk_mps3)
    if v[2] != 0.0:
        a_z = _vertical_acc(v[2], acc_up_mps2, acc_down_mps2)
        out[2] += math.copysign(braking_distance_m(abs(v[2]), a_z, jerk_mps3), v[2])
    return out


@dataclass(frozen=True)
class BrakingPath:
    """A braking reference from a hold entry (see the module docstring).

    Attributes
    ----------
    start_ned_m : tuple of 3 floats
        Where the hold was entered, world NED m.
    vel0_ned_mps : tuple of 3 floats
        The velocity then, m/s.
    t0_s : float
        When (sim time), s.
    acc_xy_mps2 : float
        Horizontal braking deceleration, m/s^2.
    acc_z_mps2 : float
        Vertical braking deceleration (the one for the entry's vertical direction), m/s^2.
    jerk_mps3 : float
        How fast the deceleration is reached and released, m/s^3 (inf: at once).
    """

    start_ned_m: tuple[float, float, float]
    vel0_ned_mps: tuple[float, float, float]
    t0_s: float
    acc_xy_mps2: float
    acc_z_mps2: float
    jerk_mps3: float = math.inf

    @staticmethod
    def start(pos_ned_m, vel_ned_mps, t_s: float, acc_xy_mps2: float, acc_up_mps2: float,
              acc_down_mps2: float, jerk_mps3: float = math.inf) -> "BrakingPath":
        """The path of a hold entered now at ``pos_ned_m`` with ``vel_ned_mps`` (a non-finite velocity:
        at rest)."""
        p = np.asarray(pos_ned_m, float).reshape(3)
        v = np.asarray(vel_ned_mps, float).reshape(3)
        if not np.all(np.isfinite(v)):
            v = np.zeros(3)
        return BrakingPath(tuple(float(x) for x in p), tuple(float(x) for x in v), float(t_s),
                           max(float(acc_xy_mps2), 0.0),
                           max(float(_vertical_acc(v[2], acc_up_mps2, acc_down_mps2)), 0.0), float(jerk_mps3))

    @property
    def stop_ned_m(self) -> np.ndarray:
        """Where it ends at rest, world NED m."""
        return self.sample(math.inf)[0]

    @property
    def t_stop_s(self) -> float:
        """When the reference comes to rest (sim time), s."""
        v0 = np.array(self.vel0_ned_mps)
        t = 0.0
        for speed, acc in ((math.hypot(v0[0], v0[1]), self.acc_xy_mps2), (abs(v0[2]), self.acc_z_mps2)):
            if speed > 0.0 and acc > 0.0:
                _, tr, tc = _profile(speed, acc, self.jerk_mps3)
                t = max(t, 2.0 * tr + tc)
        return self.t0_s + t

    def directions(self) -> tuple[np.ndarray, ...]:
        """The unit vectors it brakes along: horizontal along the entry velocity, vertical (each only when
        it moved that way)."""
        v0 = np.array(self.vel0_ned_mps)
        out = []
        h = math.hypot(v0[0], v0[1])
        if h > 0.0:
            out.append(np.array([v0[0] / h, v0[1] / h, 0.0]))
        if v0[2] != 0.0:
            out.append(np.array([0.0, 0.0, math.copysign(1.0, v0[2])]))
        return tuple(out)

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference position (m), velocity (m/s) and acceleration (m/s^2), world NED, at ``t_s``."""
        tau = max(0.0, t_s - self.t0_s)
        v0 = np.array(self.vel0_ned_mps)
        pos, vel, acc = np.array(self.start_ned_m), np.zeros(3), np.zeros(3)
        h = math.hypot(v0[0], v0[1])
        if h > 0.0:
            u = v0[:2] / h
            d, s, a = _axis(h, self.acc_xy_mps2, self.jerk_mps3, tau)
            pos[:2] += u * d
            vel[:2] = u * s
            acc[:2] = u * a
        if v0[2] != 0.0:
            sign = math.copysign(1.0, v0[2])
            d, s, a = _axis(abs(v0[2]), self.acc_z_mps2, self.jerk_mps3, tau)
            pos[2] += sign * d
            vel[2] = sign * s
            acc[2] = sign * a
        return pos, vel, acc
