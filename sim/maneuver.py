"""The thesis' accelerate-then-turn manoeuvre (§4.3.1) as a piecewise-constant input schedule.

Open loop, as in the thesis: moment impulses tilt the vehicle, a held tilt accelerates it to
``v_tau = 0.6 m/s`` over the first metre, it levels, rolls into a right turn of radius 2 m, keeps the
yaw rate with the gyroscopic "keeping" moment, and levels again after a quarter turn. The ideal end
point (instant tilts) is ``[3, 2, 0]`` m NED with velocity ``[0, 0.6, 0]`` and yaw +90 degrees. Every
switching time is a multiple of 5 ms, so every step size of thesis Table 4.1 (5e-6 ... 5e-3 s) lands
exactly on them and the integrators see the same inputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .physics import G_MPS2, QuadParams

V_TAU_MPS = 0.6
ACCEL_DIST_M = 1.0
TURN_RADIUS_M = 2.0
TILT_TIME_S = 0.1       # the thesis rotates to each tilt in 0.1 s
RAMP_S = 0.02           # each moment "impulse" lasts 20 ms
GRID_S = 0.005


def _grid(t: float) -> float:
    return round(t / GRID_S) * GRID_S


@dataclass(frozen=True)
class Segment:
    t0_s: float
    t1_s: float
    thrust_n: float
    moment_nm: tuple[float, float, float]


def accelerate_then_turn(params: QuadParams | None = None) -> list[Segment]:
    """Input schedule of the manoeuvre: list of segments with constant thrust and body moments."""
    params = params if params is not None else QuadParams()
    m, g = params.mass_kg, G_MPS2
    Jx, Jy, Jz = params.inertia_kg_m2
    a = V_TAU_MPS ** 2 / (2 * ACCEL_DIST_M)                  # eq. 4.12
    beta = math.atan(a / g)                                  # eq. 4.13
    alpha = math.atan(V_TAU_MPS ** 2 / (TURN_RADIUS_M * g))  # eq. 4.15
    w_tilt_b = beta / TILT_TIME_S                            # pitch rate while tilting
    w_tilt_a = alpha / TILT_TIME_S
    segs: list[Segment] = []
    t = 0.0

    def seg(dur, thrust, moment):
        nonlocal t
        segs.append(Segment(t, _grid(t + dur), thrust, moment))
        t = _grid(t + dur)

    def tilt(axis_J, rate, axis, thrust):
        """Spin up for RAMP_S, coast, spin down: net rotation rate * TILT_TIME_S."""
        mom = axis_J * rate / RAMP_S
        vec = [0.0, 0.0, 0.0]
        vec[axis] = mom
        seg(RAMP_S, thrust, tuple(vec))
        seg(TILT_TIME_S - RAMP_S, thrust, (0.0, 0.0, 0.0))
        vec[axis] = -mom
        seg(RAMP_S, thrust, tuple(vec))

    f_b = m * g / math.cos(beta)
    f_a = m * g / math.cos(alpha)
    t_acc = V_TAU_MPS / a
    # opening tilt: nose down (negative pitch in FRD) to accelerate north
    tilt(Jy, -w_tilt_b, 1, f_b)
    seg(t_acc - (TILT_TIME_S + RAMP_S), f_b, (0.0, 0.0, 0.0))
    tilt(Jy, w_tilt_b, 1, f_b)                                # closing tilt
    tilt(Jx, w_tilt_a, 0, f_a)                                # roll right into the turn
    # turning: body rates for a yaw rate omega about the vertical at roll alpha
    omega = V_TAU_MPS / TURN_RADIUS_M
    Om = np.array([0.0, omega * math.sin(alpha), omega * math.cos(alpha)])
    J = np.array([Jx, Jy, Jz])
    keep = np.cross(Om, J * Om)                               # Mkeep = Omega x J Omega
    init = J * Om / RAMP_S
    t_turn = (math.pi / 2) / omega
    seg(RAMP_S, f_a, tuple(init + keep))
    seg(t_turn - RAMP_S, f_a, tuple(keep))
    seg(RAMP_S, f_a, tuple(-init + keep))
    tilt(Jx, -w_tilt_a, 0, f_a)                               # level out
    return segs


def ideal_end_state() -> dict:
    """Closed-form end of the manoeuvre with instant tilts (thesis §4.3.1)."""
    t_end = accelerate_then_turn()[-1].t1_s
    return {"t_end_s": t_end, "pos_ned_m": np.array([ACCEL_DIST_M + TURN_RADIUS_M, TURN_RADIUS_M, 0.0]),
            "vel_ned_mps": np.array([0.0, V_TAU_MPS, 0.0]), "yaw_rad": math.pi / 2}


def input_at(segs: list[Segment], t_s: float) -> Segment:
    for s in segs:
        if s.t0_s - 1e-12 <= t_s < s.t1_s - 1e-12:
            return s
    return segs[-1]
