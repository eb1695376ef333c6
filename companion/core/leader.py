"""Leader planner (thesis ch. 5): visibility graph, Thales conversion, receding-horizon optimisation.

All coordinates are NED metres, times in seconds, angles in radians (yaw 0 = north, positive turns
right). Pure module: time is an argument; ``time.perf_counter`` is read only as instrumentation of the
solve time.

Pipeline
--------
1. ``initial_plan``: the known boxes (``known_to_leader=True`` only; the others are for the followers'
   short-horizon sensing) are grown by the formation clearance (``r_f_m`` across, ``r_f_above_m`` /
   ``r_f_below_m`` vertically) plus ``graph_margin_m``, and a 3D visibility graph plus Dijkstra gives a
   polyline (``companion.core.visgraph``): round or over, whichever is shorter.
2. The polyline becomes control elements by the Thales-circle construction (thesis §5.1.2, fig. 5.2;
   :func:`thales_elements`), split into elements of at most ``t_max``.
3. Only the first ``k_near`` elements are optimised (thesis §5.2); the far part is the Thales
   trajectory itself (the thesis' receding-horizon suggestion at the end of ch. 7, applied from the
   start), so the initial plan costs one small solve whatever the route's length.
4. ``replan``: the first ``k_near`` elements from the current state are re-optimised; they must join
   the previous plan's remainder at the same position, heading and speeds, so the far part stays where
   it was. The optimiser meets the join exactly in its model (equality constraints); a chord-Newton polish
   on the exact trajectory then puts it on the join to 1e-9 m, so the plan's end does not creep over hundreds of
   re-plans (``end_drift_tol_m`` rejects a re-plan whose end moved). Near the goal the near part ends
   where the previous plan ended. A failed or rejected solve returns the previous plan's tail with
   ``SolveStatus.FALLBACK``.
5. The formation clearance is held by the optimiser and the check (``hold_formation_clearance``): the
   leader keeps ``r_a`` from the boxes grown by ``r_f - r_a`` (so ``r_f`` from a face), not only ``r_a``
   from the real box, so the optimised path does not slide the followers back into the obstacle.

The optimisation model (CasADi)
-------------------------------
Variables per element ``(v_tau, v_nu, omega, t)`` plus one epigraph variable for the max-penalty term.
The element model is the transition model of ``companion.core.elements``: at the start of each element the
speeds ramp linearly from the previous speeds over ``T_r = max(|dv_tau|/a_tau, |dv_nu|/a_nu)``
(smoothed); the ramp's displacement is the exact closed form (its power series), so a large speed change
in a turn is modelled as flown (the ramp's mean speed, used before, was 0.1-0.2 m off there); the ramp
must fit inside the element.

Objective (thesis §5.2.1, weights in :class:`LeaderSettings`)::

    J = w_o F_o + w_g F_g + w_a sum |omega_i| + w_l sum L_i + w_t sum t_i

with ``F_o = max_samples pen(r)`` as an epigraph bound. The plan's end is pinned (the join to the kept
remainder, or the previous end), so ``F_g`` is switched off by a parameter in every solve the planner
makes now (it only stiffened the problem); ``w_goal`` is kept for a free-end target. The thesis penalty
``ro = [min(0, (r - r_s)/(r - r_a))]^2`` has a pole at ``r = r_a``; we use its bounded monotone image
``ro / (1 + ro)``, computed pole-free as ``u^2 / (u^2 + (1 - u)^2)`` with
``u = (r_s - r)/(r_s - r_a)`` smoothly clipped to [0, 1]: 0 beyond ``r_s``, 1/2 half-way, 1 at ``r_a``
and below. ``|.|`` and norms are smoothed with ``eps`` of 1-3 cm (docs/MPC.md: 1 mm makes interior-point
solvers cycle).

Constraints (thesis §5.2.2): ``r >= r_a + margin + (sample gap)/2`` at every sample for every (grown) box
(smoothed true box distance, never spheres; the half sample gap makes the samples conservative for the
continuous path), the end equal to the join target (position, and heading when a remainder is kept), altitude band, ``|v_tau omega| <=
a_lat``, ramp inside its element, and simple bounds on the controls and durations.

Solvers: a re-plan runs at most ``max_iter`` (10) iterations of CasADi's ``sqpmethod`` (exact Hessian
regularised to positive definite, dense active-set QP solver daqp) from the previous plan; the initial
plan's near part, which starts from the Thales trajectory, runs IPOPT (``solver_initial``). Each problem
is built once per planner and element count, its data passed as parameters (docs/MPC.md §5).

Every returned trajectory is checked independently with the exact box distance at dense samples of
``companion.core.elements.Trajectory`` (:meth:`LeaderPlanner.check`).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from companion.core.elements import Element, TrajState, Trajectory, TransitionLimits
from companion.core.obstacles import MOVING_HORIZON_S, Box, predicted_boxes, windowed_boxes
from companion.core.results import SolveStatus
from companion.core.visgraph import shortest_path

log = logging.getLogger(__name__)

_SQP_TOL_PR = 1e-5       # sqpmethod: primal tolerance (m, rad of the join; m of clearance)
_SQP_TOL_DU = 1e-2       # sqpmethod: dual tolerance (its convergence is linear near the optimum here)
_POLISH_REACH_M = 1e-2   # a capped solve's join error (m, rad) left to the polish rather than re-solved
_FAR_M = 1.0e4          # centre of an unused obstacle slot (its constraint is then inactive)


# ----------------------------------------------------------------------------------------------
# Settings and results
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LeaderSettings:
    """Leader planner settings (validated on construction).

    Attributes
    ----------
    r_f_m : float
        Formation clearance across the heading, m: the leader's centre keeps this horizontal distance
        from every known box so that the followers beside it (``|q|`` plus their size and clearance)
        stay clear (thesis ``r_f = r_max + r_uav``). ``companion.scenario.Scenario.leader_defaults``
        derives it from the slots.
    r_f_above_m, r_f_below_m : float or None
        Formation clearance above / below the leader's centre, m (followers with ``r > 0`` / ``r < 0``):
        a box over the leader keeps ``r_f_above_m`` between its underside and the leader, a box under it
        ``r_f_below_m`` between its top and the leader. ``None``: ``r_f_m`` (isotropic). Kept apart from
        ``r_f_m`` so that a flat formation flies over a box with only its own height as margin.
    hold_formation_clearance : bool
        True: the optimiser (and :meth:`LeaderPlanner.check`) keeps the formation clearance: every box
        is grown by ``(r_f - r_a)`` horizontally and ``(r_f_above - r_a)`` / ``(r_f_below - r_a)``
        vertically (never shrunk) and the leader keeps ``r_a`` from the grown box (so ``r_f`` from the
        faces, rounded by ``r_a`` at the edges). False: only ``r_a`` from the real box is held and ``r_f`` shapes only
        the graph path.
    graph_margin_m : float
        With ``hold_formation_clearance``, the graph's boxes are inflated by the formation clearance plus
        this margin, m, so that the Thales path starts strictly inside the optimiser's feasible set, whose
        sampled constraints add ``clearance_margin_m`` and half the gap between samples (up to ~0.3 m at
        the default speeds and ``samples_per_element``). 0.3 m left the warm start infeasible next to a
        box and 4 % of the bench's perturbed re-plans fell back; 0.5 m: none.
    r_t_m : float
        Turn radius of the Thales construction, m.
    t_max_s, t_min_s : float
        Longest / shortest element duration, s.
    r_a_m : float
        Hard clearance of the leader's centre from every box surface, m (thesis ``r_a``).
    r_s_m : float
        Soft safety radius where the penalty starts, m (``r_s > r_a``).
    r_goal_max_m : float
        The plan must end within this distance of the goal, m.
    v_cruise_mps : float
        Horizontal speed of the initial (Thales) trajectory, m/s.
    v_tau_min_mps, v_tau_max_mps : float
        Horizontal speed bounds in the optimisation, m/s (the minimum keeps the heading defined).
    v_nu_max_mps : float
        Largest vertical speed, m/s.
    omega_max_radps : float
        Largest yaw rate, rad/s.
    a_lat_max_mps2 : float
        Largest centripetal acceleration ``|v_tau omega|``, m/s^2 (tilt limit).
    limits : TransitionLimits
        Speed-transition limits, the same as the trajectories carry.
    alt_min_m, alt_max_m : float, float or None
        Altitude band (m, up): the plan stays at or above ``alt_min_m`` (NED ``z <= -alt_min``) and
        below ``alt_max_m`` when given. A start below the floor relaxes the floor to the start altitude.
    k_near : int
        Elements re-optimised by ``replan`` (the rest of the previous plan is kept).
    samples_per_element : int
        Obstacle samples per element after its speed ramp (plus one at the ramp's end).
    max_boxes : int
        Obstacle slots in the built problems; more known boxes than this -> the nearest are used.
    clearance_margin_m : float
        Extra clearance in the optimisation above ``r_a`` (covers the smoothing ``eps``), m.
    eps_m : float
        Smoothing of |.|, max and norms, m (1-3 cm).
    w_obstacle, w_goal, w_omega, w_length, w_time : float
        Objective weights of F_o (-), F_g (per m), sum |omega| (per rad/s), length (per m), time (per s).
    end_drift_tol_m : float
        A re-plan whose end moved further than this from the previous plan's end is rejected, m: the
        end stays where the initial plan put it over any number of re-plans.
    solver : str
        Solver of the re-plans: ``"sqp"`` (default: CasADi ``sqpmethod``, exact Hessian regularised to
        positive definite, dense QP solver daqp), ``"ipopt"``, ``"fatrop"`` or ``"slsqp"`` (scipy, on
        exact CasADi derivatives: the benchmark's baseline).
    solver_initial : str
        Solver of ``initial_plan``'s near part (same choices; default ``"ipopt"``: it starts from the
        Thales trajectory, further from the optimum than a re-plan's warm start).
    max_iter : int
        Iteration cap of a re-plan solve. Low on purpose (real-time iterations): a re-plan is warm-started
        from the previous plan and runs every re-plan period, so a capped solve (SUBOPTIMAL, still
        checked) keeps improving the plan over the next re-plans. 10 suits ``"sqp"`` (about 0.4 ms per
        iteration); IPOPT needs 20-30.
    max_iter_initial : int
        Iteration cap of ``initial_plan``'s near-part optimisation (its own solver instance; the
        re-plans' is built in the same call, so no re-plan in flight pays a build).
    max_solve_time_s : float
        Wall-time cap of one IPOPT solve (``max_wall_time``), s; the SQP is bounded by ``max_iter``.
    tol : float
        Solver tolerance.
    check_dt_s : float
        Sample spacing of the independent check, s.
    check_tol_m : float
        Slack of the independent clearance/goal check, m.
    edge_spacing_m : float or None
        Optional subdivision of inflated box edges in the visibility graph, m.
    """

    r_f_m: float = 0.9
    r_f_above_m: float | None = None
    r_f_below_m: float | None = None
    hold_formation_clearance: bool = True
    graph_margin_m: float = 0.5
    r_t_m: float = 0.8
    t_max_s: float = 1.5
    t_min_s: float = 0.1
    r_a_m: float = 0.5
    r_s_m: float = 1.0
    r_goal_max_m: float = 0.3
    v_cruise_mps: float = 1.0
    v_tau_min_mps: float = 0.05
    v_tau_max_mps: float = 1.5
    v_nu_max_mps: float = 0.6
    omega_max_radps: float = 1.5
    a_lat_max_mps2: float = 2.0
    limits: TransitionLimits = TransitionLimits()
    alt_min_m: float = 0.5
    alt_max_m: float | None = None
    k_near: int = 5
    samples_per_element: int = 4
    max_boxes: int = 8
    clearance_margin_m: float = 0.03
    eps_m: float = 0.02
    w_obstacle: float = 5.0
    w_goal: float = 2.0
    w_omega: float = 0.2
    w_length: float = 0.3
    w_time: float = 0.3
    end_drift_tol_m: float = 1e-3
    solver: str = "sqp"
    solver_initial: str = "ipopt"
    max_iter: int = 10
    max_iter_initial: int = 100
    max_solve_time_s: float = 0.25
    tol: float = 1e-4
    check_dt_s: float = 0.02
    check_tol_m: float = 1e-3
    edge_spacing_m: float | None = None

    def __post_init__(self):
        pos = ("r_f_m", "r_t_m", "t_max_s", "t_min_s", "r_a_m", "r_goal_max_m", "v_cruise_mps",
               "v_tau_max_mps", "v_nu_max_mps", "omega_max_radps", "a_lat_max_mps2", "eps_m",
               "max_solve_time_s", "tol", "check_dt_s", "end_drift_tol_m")
        for k in pos:
            if not getattr(self, k) > 0:
                raise ValueError(f"LeaderSettings.{k} = {getattr(self, k)} must be > 0")
        for k in ("r_f_above_m", "r_f_below_m"):
            v = getattr(self, k)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"LeaderSettings.{k} = {v} must be > 0 (or unset)")
        if self.graph_margin_m < 0:
            raise ValueError("LeaderSettings: graph_margin_m must be >= 0")
        if not self.r_s_m > self.r_a_m:
            raise ValueError(f"LeaderSettings: r_s_m ({self.r_s_m}) must be > r_a_m ({self.r_a_m})")
        if not self.t_min_s < self.t_max_s:
            raise ValueError("LeaderSettings: t_min_s must be < t_max_s")
        if not 0 <= self.v_tau_min_mps < self.v_cruise_mps <= self.v_tau_max_mps:
            raise ValueError("LeaderSettings: need 0 <= v_tau_min < v_cruise <= v_tau_max")
        if self.k_near < 2 or self.samples_per_element < 1 or self.max_boxes < 1:
            raise ValueError("LeaderSettings: k_near >= 2, samples_per_element >= 1, max_boxes >= 1")
        for k in ("solver", "solver_initial"):
            if getattr(self, k) not in ("sqp", "ipopt", "fatrop", "slsqp"):
                raise ValueError(f"LeaderSettings.{k} {getattr(self, k)!r}: use 'sqp', 'ipopt', 'fatrop' or 'slsqp'")
        if self.alt_max_m is not None and not self.alt_max_m > self.alt_min_m:
            raise ValueError("LeaderSettings: alt_max_m must be > alt_min_m")


    @property
    def r_f_up_m(self) -> float:
        """Formation clearance above the leader, m (``r_f_above_m`` or ``r_f_m``)."""
        return self.r_f_m if self.r_f_above_m is None else self.r_f_above_m

    @property
    def r_f_down_m(self) -> float:
        """Formation clearance below the leader, m (``r_f_below_m`` or ``r_f_m``)."""
        return self.r_f_m if self.r_f_below_m is None else self.r_f_below_m


def grown_box(box: Box, horizontal_m: float, above_m: float, below_m: float) -> Box:
    """``box`` grown by ``horizontal_m`` in x and y, by ``above_m`` under it and ``below_m`` over it.

    A vehicle ``above_m`` under the box (NED: larger z) has followers up to ``above_m`` above it; the
    box's underside therefore moves down by ``above_m`` and its top up by ``below_m``.
    """
    lo = np.asarray(box.lo_ned_m, float) - np.array([horizontal_m, horizontal_m, below_m])
    hi = np.asarray(box.hi_ned_m, float) + np.array([horizontal_m, horizontal_m, above_m])
    return dataclasses.replace(box, lo_ned_m=tuple(lo), hi_ned_m=tuple(hi))   # a moving box keeps its motion


@dataclass(frozen=True)
class LeaderResult:
    """Outcome of one leader planning call.

    Attributes
    ----------
    status : SolveStatus
        ``status.usable`` says whether ``trajectory`` may be flown.
    trajectory : Trajectory or None
        The plan (None only for NO_PATH / INFEASIBLE).
    path_ned_m : ndarray, shape (k, 3)
        The visibility-graph polyline (empty for a re-plan that kept the previous path).
    initial_trajectory : Trajectory or None
        The Thales trajectory before optimisation (the thesis figures draw it).
    solve_time_s : float
        Wall time of the whole planning call (graph search, conversion, optimisation, check), s
        (``perf_counter``; instrumentation only). The same meaning as ``FollowerResult.solve_time_s``.
    iterations : int
        Solver iterations.
    objective : float
        Objective value of the returned near part (nan when not optimised).
    min_clearance_m : float
        Smallest exact distance of the trajectory from a known box, m (inf without boxes).
    message : str
    solved : bool
        False for a call that ran no optimisation (arriving: the rest of the plan, then hold); reports
        keep those apart from the re-plan solve times.
    """

    status: SolveStatus
    trajectory: Trajectory | None
    path_ned_m: np.ndarray = field(repr=False)
    initial_trajectory: Trajectory | None = field(default=None, repr=False)
    solve_time_s: float = 0.0
    iterations: int = 0
    objective: float = float("nan")
    min_clearance_m: float = float("inf")
    message: str = ""
    solved: bool = True


# ----------------------------------------------------------------------------------------------
# Thales-circle conversion (thesis §5.1.2, fig. 5.2)
# ----------------------------------------------------------------------------------------------
def _heading(psi: float) -> np.ndarray:
    return np.array([math.cos(psi), math.sin(psi)])


def _right(psi: float) -> np.ndarray:
    # NED x north, y east: the right-hand side of heading psi.
    return np.array([-math.sin(psi), math.cos(psi)])


def thales_turn(p_xy, psi_rad: float, q_xy, r_t_m: float) -> tuple[int, float, float, float]:
    """Turn-then-straight from ``p`` with heading ``psi`` to ``q`` in the horizontal plane.

    The turn circle of radius ``r_t`` touches the heading line at ``p`` on the side of ``q``; the
    tangent point ``T`` from ``q`` is an intersection of the turn circle with the Thales circle over
    ``[S_t, q]`` (the angle at ``T`` subtended by that diameter is a right angle, so ``qT`` is tangent);
    of the two intersections the one whose tangent direction points at ``q`` is taken (the thesis'
    angle comparison). If ``q`` lies inside the turn circle there is no tangent: the circle through
    ``p`` tangent to the heading and through ``q`` is used instead (a tighter turn ending at ``q``).

    Parameters
    ----------
    p_xy, q_xy : array_like, shape (2,)
        NED north/east, m.
    psi_rad : float
        Heading at ``p``, rad.
    r_t_m : float
        Turn radius, m.

    Returns
    -------
    side : int
        +1 right turn, -1 left, 0 straight.
    radius_m : float
        Radius of the arc actually flown (inf when straight).
    dpsi_rad : float
        Signed heading change along the arc.
    straight_m : float
        Length of the straight piece after the arc.
    """
    p = np.asarray(p_xy, float)
    q = np.asarray(q_xy, float)
    d = q - p
    L = float(np.hypot(*d))
    h, n = _heading(psi_rad), _right(psi_rad)
    lon, lat = float(d @ h), float(d @ n)
    if L == 0.0:
        return 0, math.inf, 0.0, 0.0
    if abs(lat) <= 1e-9 * L and lon > 0:
        return 0, math.inf, 0.0, L
    s = 1 if lat >= 0 else -1
    centre = p + s * r_t_m * n
    rel = q - centre
    D = float(np.hypot(*rel))
    if D > r_t_m * (1 + 1e-9):
        # Thales circle: centre (S_t + q)/2, radius D/2; its intersections with the turn circle lie at
        # distance r_t^2/D from S_t along S_t->q, offset by +-sqrt(r_t^2 - a^2) across.
        u = rel / D
        a = r_t_m * r_t_m / D
        off = math.sqrt(max(r_t_m * r_t_m - a * a, 0.0))
        perp = np.array([-u[1], u[0]])
        best = None
        for sign in (1.0, -1.0):
            T = centre + a * u + sign * off * perp
            right_T = s * (centre - T) / r_t_m
            head_T = np.array([right_T[1], -right_T[0]])
            score = float((q - T) @ head_T)
            if best is None or score > best[0]:
                best = (score, T, head_T)
        _, T, head_T = best
        psi_T = math.atan2(head_T[1], head_T[0])
        dpsi = s * ((s * (psi_T - psi_rad)) % (2 * math.pi))
        return s, r_t_m, dpsi, float(np.hypot(*(q - T)))
    # q inside the turn circle: arc through q (chord angle doubled), no straight part.
    R = L * L / (2 * abs(lat))
    dpsi = s * 2 * math.atan2(abs(lat), lon)
    return s, R, dpsi, 0.0


def split_elements(elements: Sequence[Element], t_max_s: float) -> tuple[Element, ...]:
    """Split every element into equal pieces of at most ``t_max_s`` (s)."""
    out = []
    for e in elements:
        k = max(1, int(math.ceil(e.duration_s / t_max_s - 1e-9)))
        out += [Element(e.v_tau_mps, e.v_nu_mps, e.omega_radps, e.duration_s / k)] * k
    return tuple(out)


def _vertical_speed(dz_up_m: float, t_s: float, v_in_mps: float, st: LeaderSettings) -> float:
    """Vertical speed that climbs ``dz_up_m`` in ``t_s`` including the ramp from ``v_in_mps``.

    The ramp of ``companion.core.elements`` (rate ``a_vert_max``) loses ``(v - v_in)|v - v_in| / (2 a)``
    of altitude against an instant change; solving for ``v`` keeps the waypoints' altitudes exact
    (the thesis: "the time required for reaching the speed in the next interval has to be taken into
    account"). Falls back to ``dz/t`` when the ramp would not fit.
    """
    from scipy.optimize import brentq

    a = st.limits.a_vert_max_mps2
    vmax = st.v_nu_max_mps

    def f(v):
        return v * t_s - (v - v_in_mps) * abs(v - v_in_mps) / (2 * a) - dz_up_m

    plain = dz_up_m / t_s
    lo, hi = -vmax, vmax
    if f(lo) > 0 or f(hi) < 0:
        return float(np.clip(plain, lo, hi))
    v = brentq(f, lo, hi, xtol=1e-12)
    if abs(v - v_in_mps) / a > t_s:  # the ramp would not finish inside the segment
        return float(np.clip(plain, lo, hi))
    return float(v)


def thales_elements(path_ned_m, yaw0_rad: float, settings: LeaderSettings,
                    v0_nu_mps: float | None = None, v0_tau_mps: float | None = None) -> tuple[Element, ...]:
    """Convert a polyline into control elements (thesis §5.1.2), split to at most ``t_max``.

    Each segment is flown as an arc (turn radius ``r_t``, see :func:`thales_turn`) then a straight
    line, at ``v_cruise`` reduced where the yaw-rate, lateral-acceleration or vertical-speed limits
    need it; the vertical speed is the altitude change divided by the segment's time (corrected for the
    vertical speed ramp, :func:`_vertical_speed`), so the climb is spread over the whole segment. A
    purely vertical segment is a vertical element at ``v_nu_max``. With a constant horizontal speed the
    result passes through every waypoint (exactly in the ideal model, to solver precision with the
    ramps); where the horizontal speed changes, the ramps shift it by about ``dv^2 / (2 a)``.

    Parameters
    ----------
    path_ned_m : array_like, shape (k, 3)
        Waypoints, NED m.
    yaw0_rad : float
        Heading at the first waypoint, rad.
    settings : LeaderSettings
    v0_nu_mps : float or None
        Vertical speed at the start, m/s (``None``: already at the first element's, as ``Trajectory``).
    v0_tau_mps : float or None
        Horizontal speed at the start, m/s: when it differs from ``v_cruise``, a straight element first
        reaches the cruise speed along the start heading (if the first leg points ahead and is longer than
        twice the ramp), so the speed ramp does not shift the rest of the path. ``None``: no such element.

    Returns
    -------
    tuple of Element
    """
    pts = np.asarray(path_ned_m, float).reshape(-1, 3)
    st = settings
    psi = float(yaw0_rad)
    v_nu_in = v0_nu_mps
    out: list[Element] = []
    if v0_tau_mps is not None and len(pts) >= 2 and abs(st.v_cruise_mps - v0_tau_mps) > 1e-9:
        # Reach the cruise speed first, straight ahead: the speed ramp then shifts nothing after it
        # (without it the whole path lags by (v - v0)^2 / (2 a), 0.3-0.5 m from a hover).
        t_r = abs(st.v_cruise_mps - v0_tau_mps) / st.limits.a_tau_max_mps2
        d = 0.5 * (st.v_cruise_mps + v0_tau_mps) * t_r
        h = _heading(psi)
        seg = pts[1, :2] - pts[0, :2]
        L = float(np.hypot(*seg))
        if L > 2 * d and float(seg @ h) > 0.0:   # room ahead, and the first leg ahead
            out.append(Element(st.v_cruise_mps, 0.0, 0.0, t_r))
            pts = pts.copy()
            pts[0, :2] = pts[0, :2] + d * h
            v_nu_in = 0.0
    for p, q in zip(pts[:-1], pts[1:]):
        dz_up = -(q[2] - p[2])
        side, R, dpsi, straight = thales_turn(p[:2], psi, q[:2], st.r_t_m)
        arc = 0.0 if side == 0 else R * abs(dpsi)
        horiz = arc + straight
        if horiz < 1e-9:
            if abs(dz_up) > 1e-9:
                v_nu_in = math.copysign(st.v_nu_max_mps, dz_up)
                out.append(Element(0.0, v_nu_in, 0.0, abs(dz_up) / st.v_nu_max_mps))
            continue
        v = st.v_cruise_mps
        if side != 0:
            v = min(v, st.omega_max_radps * R, math.sqrt(st.a_lat_max_mps2 * R))
        t_seg = horiz / v
        if abs(dz_up) / t_seg > st.v_nu_max_mps:
            t_seg = abs(dz_up) / st.v_nu_max_mps
            v = horiz / t_seg
        v_nu = _vertical_speed(dz_up, t_seg, dz_up / t_seg if v_nu_in is None else v_nu_in, st)
        v_nu_in = v_nu
        if arc > 1e-12:
            out.append(Element(v, v_nu, side * v / R, arc / v))
            psi += dpsi
        if straight > 1e-12:
            out.append(Element(v, v_nu, 0.0, straight / v))
    return split_elements(out, st.t_max_s)


# ----------------------------------------------------------------------------------------------
# The optimisation problem (built once per element count, parameters for what changes)
# ----------------------------------------------------------------------------------------------
class _LeaderNlp:
    """Single-shooting NLP over ``n`` elements; see the module docstring for the equations.

    Decision vector ``w = [v_tau(n), v_nu(n), omega(n), t(n), s_pen]``. Parameter vector ``p``:
    start ``pos(3), psi, v_tau_in, v_nu_in``, join target ``pos(3), psi``, band ``z_floor, z_ceil``,
    ``goal_weight``, then ``max_boxes`` slots of ``centre(3), half(3)``.
    """

    def __init__(self, n: int, st: LeaderSettings, solver: str, max_iter: int, n_slots: int,
                 initial: bool = False):
        import casadi as ca

        self.n, self.st, self.solver_name = n, st, solver
        self._lam = None
        B, S = n_slots, st.samples_per_element
        self.n_slots = B
        eps = st.eps_m
        # SX: the expressions are scalar-heavy; SX evaluates them several times faster than MX.
        w = ca.SX.sym("w", 4 * n + 1)
        p = ca.SX.sym("p", 13 + 6 * B)
        vt, vn, om, dt = w[0:n], w[n:2 * n], w[2 * n:3 * n], w[3 * n:4 * n]
        s_pen = w[4 * n]
        pos0, psi0, vt_in, vn_in = p[0:3], p[3], p[4], p[5]
        tgt, psi_tgt = p[6:9], p[9]
        z_floor, z_ceil = p[10], p[11]
        goal_weight = p[12]   # 1: pull the end towards the target (F_g); 0: the terminal constraint alone
        boxes = [(p[13 + 6 * b:16 + 6 * b], p[16 + 6 * b:19 + 6 * b]) for b in range(B)]
        a_tau = st.limits.a_tau_max_mps2
        a_nu = st.limits.a_vert_max_mps2

        def sabs(x):
            return ca.sqrt(x * x + eps * eps) - eps

        def smax(a, b):
            return 0.5 * (a + b + ca.sqrt((a - b) ** 2 + eps * eps))

        def chord(v, w_, tau, psi):
            # Horizontal displacement of a constant-speed arc: v tau sinc(w tau/2) e^{i(psi + w tau/2)}.
            # sinc as its Taylor polynomial (Horner in x^2): no branch, cheap exact derivatives; the first
            # term left out, x^12 / 13!, is below 1e-9 relative for |x| = |omega| t / 2 <= 1.2 rad (the
            # defaults' 1.125) and below 1e-4 up to 3 rad
            x = w_ * tau / 2
            x2 = x * x
            sinc = 1 - x2 / 6 * (1 - x2 / 20 * (1 - x2 / 42 * (1 - x2 / 72 * (1 - x2 / 110))))
            ang = psi + x
            return ca.vertcat(v * tau * sinc * ca.cos(ang), v * tau * sinc * ca.sin(ang))

        def ramp_chord(v0, dv, w_, tau, psi):
            # Horizontal displacement over a ramp: speed v0 -> v0 + dv linearly in tau at yaw rate w_,
            # exactly as companion.core.elements (complex plane, north + i east):
            #   e^{i psi} (v0 tau E1(i x) + dv tau E2(i x)),  x = w_ tau,
            #   E1 = sum (i x)^n / (n + 1)!,  E2 = sum (i x)^n / (n! (n + 2)),
            # as polynomials (13 terms: below 1e-6 relative for |x| <= 2.5 rad).
            x = w_ * tau
            e1r = e1i = e2r = e2i = 0
            xn = 1
            fact = 1.0
            for k in range(13):
                if k > 0:
                    xn = xn * x
                    fact *= k
                c1, c2 = 1.0 / (fact * (k + 1)), 1.0 / (fact * (k + 2))
                sgn = (1, 1, -1, -1)[k % 4]          # i^k = 1, i, -1, -i
                if k % 2 == 0:
                    e1r, e2r = e1r + sgn * c1 * xn, e2r + sgn * c2 * xn
                else:
                    e1i, e2i = e1i + sgn * c1 * xn, e2i + sgn * c2 * xn
            re = tau * (v0 * e1r + dv * e2r)
            im = tau * (v0 * e1i + dv * e2i)
            c, s_ = ca.cos(psi), ca.sin(psi)
            return ca.vertcat(c * re - s_ * im, s_ * re + c * im)

        def dist(pt, c, h):
            # Parametric twin of companion.core.obstacles.box_distance_smooth_casadi (same formula).
            diff = pt - c
            ad = ca.sqrt(diff * diff + eps * eps) - eps
            d = ad - h
            pos = 0.5 * (d + ca.sqrt(d * d + eps * eps))
            return ca.sqrt(ca.sumsqr(pos) + eps * eps) - eps

        D = st.r_s_m - st.r_a_m
        ue = eps / D

        def pen(r):
            a = (st.r_s_m - r) / D
            sp = 0.5 * (a + ca.sqrt(a * a + ue * ue))
            sm = 0.5 * ((1 - a) + ca.sqrt((1 - a) ** 2 + ue * ue))
            return sp * sp / (sp * sp + sm * sm)

        g_clear, g_pen, g_zf, g_zc, g_lat, g_ramp = [], [], [], [], [], []
        pens = []
        xy = pos0[0:2]
        z = pos0[2]
        psi = psi0
        v_prev, vn_prev = vt_in, vn_in
        length = 0
        self._f_samples_parts = []
        for i in range(n):
            # -- transition ramp (companion.core.elements): linear, both components together
            tr = smax(sabs(vt[i] - v_prev) / a_tau, sabs(vn[i] - vn_prev) / a_nu)
            g_ramp.append(dt[i] - tr)
            vm, vnm = 0.5 * (vt[i] + v_prev), 0.5 * (vn[i] + vn_prev)
            L_ramp = ca.sqrt(vm * vm + vnm * vnm + eps * eps) * tr
            xy_r = xy + ramp_chord(v_prev, vt[i] - v_prev, om[i], tr, psi)
            z_r = z - vnm * tr
            psi_r = psi + om[i] * tr
            rest = dt[i] - tr
            L_rest = ca.sqrt(vt[i] ** 2 + vn[i] ** 2 + eps * eps) * rest
            gap = 0.5 * (L_ramp + L_rest / S)  # bounds half of the largest gap between samples
            pts = [ca.vertcat(xy_r, z_r)]
            for j in range(1, S + 1):
                tau = rest * j / S
                pts.append(ca.vertcat(xy_r + chord(vt[i], om[i], tau, psi_r), z_r - vn[i] * tau))
            for pt in pts:
                self._f_samples_parts.append(pt)
                for (c, h) in boxes:
                    r = dist(pt, c, h)
                    g_clear.append(r - gap)
                    g_pen.append(s_pen - pen(r))
                    pens.append(pen(r))
                g_zf.append(z_floor - pt[2])
                g_zc.append(pt[2] - z_ceil)
            g_lat.append(vt[i] * om[i])
            length = length + L_ramp + L_rest
            xy, z, psi = pts[-1][0:2], pts[-1][2], psi_r + om[i] * rest
            v_prev, vn_prev = vt[i], vn[i]
        end = ca.vertcat(xy, z)
        F_g = ca.sqrt(ca.sumsqr(end - tgt) + eps * eps)
        F_a = ca.sum1(ca.sqrt(om * om + eps * eps))
        F_t = ca.sum1(dt)
        J = (st.w_obstacle * s_pen + st.w_goal * goal_weight * F_g + st.w_omega * F_a + st.w_length * length
             + st.w_time * F_t)
        # the join as equalities (end position, end heading; the heading row is freed per solve when only
        # the end is pinned): a ball |end - tgt| <= r has no gradient at its centre, and interior-point
        # and SQP solvers crawl on it (IPOPT hit its 25-iteration cap in 51 of 60 bench re-plans)
        g_term = ca.vertcat(end - tgt, psi - psi_tgt)
        n_term = 4
        g = ca.vertcat(*g_clear, *g_pen, *g_zf, *g_zc, *g_lat, *g_ramp, g_term)
        n_s = n * (S + 1)
        r_min = st.r_a_m + st.clearance_margin_m
        lbg = np.concatenate([np.full(n_s * B, r_min), np.zeros(n_s * B), np.zeros(2 * n_s),
                              np.full(n, -st.a_lat_max_mps2), np.zeros(n), np.zeros(n_term)])
        ubg = np.concatenate([np.full(n_s * B, np.inf), np.full(n_s * B, np.inf), np.full(2 * n_s, np.inf),
                              np.full(n, st.a_lat_max_mps2), np.full(n, np.inf),
                              np.zeros(n_term)])
        self.lbg, self.ubg = lbg, ubg
        self.i_heading = self.n_g_rows = len(lbg) - 1   # the join's heading row
        self.lbx = np.concatenate([np.full(n, st.v_tau_min_mps), np.full(n, -st.v_nu_max_mps),
                                   np.full(n, -st.omega_max_radps), np.full(n, st.t_min_s), [0.0]])
        self.ubx = np.concatenate([np.full(n, st.v_tau_max_mps), np.full(n, st.v_nu_max_mps),
                                   np.full(n, st.omega_max_radps), np.full(n, st.t_max_s), [1.0]])
        self.n_g = g.shape[0]
        self.f_g = ca.Function("g", [w, p], [g])
        self._w, self._p, self._J, self._g = w, p, J, g
        self.f_end = ca.Function("end", [w, p], [end, psi])
        # the largest sample penalty: the consistent warm start of the epigraph variable s_pen
        self.f_pen_max = ca.Function("pen_max", [w, p], [ca.mmax(ca.vertcat(*pens)) if pens else ca.SX(0)])
        # d(end position, end heading)/dw of the model: the Jacobian of the join polish (LeaderPlanner)
        self.f_end_jac = ca.Function("end_jac", [w, p], [ca.jacobian(ca.vertcat(end, psi), w)])
        nlp = {"x": w, "p": p, "f": J, "g": g}
        if solver == "ipopt":
            opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                    "ipopt.max_iter": max_iter, "ipopt.tol": st.tol, "ipopt.acceptable_tol": 10 * st.tol,
                    "ipopt.acceptable_iter": 3, "ipopt.mu_init": 1e-3, "ipopt.warm_start_init_point": "yes",
                    "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
                    "ipopt.max_wall_time": float(st.max_solve_time_s) * (4.0 if initial else 1.0),
                    "ipopt.constr_viol_tol": 1e-4, "ipopt.bound_relax_factor": 1e-9}
            self.solver = ca.nlpsol("leader", "ipopt", nlp, opts)
        elif solver == "sqp":
            # SQP with the exact Hessian (regularised to positive definite) and the dense active-set QP
            # solver daqp: a few iterations from the warm start (real-time iterations, docs/MPC.md §5)
            opts = {"print_time": False, "print_header": False, "print_iteration": False,
                    "print_status": False, "max_iter": max_iter, "tol_pr": _SQP_TOL_PR, "tol_du": _SQP_TOL_DU,
                    "qpsol": "daqp", "qpsol_options": {"error_on_fail": False},
                    "hessian_approximation": "exact", "convexify_strategy": "regularize",
                    "convexify_margin": 1e-6}
            self.solver = ca.nlpsol("leader", "sqpmethod", nlp, opts)
        elif solver == "fatrop":
            opts = {"print_time": False, "structure_detection": "none",
                    "fatrop.print_level": 0, "fatrop.max_iter": max_iter, "fatrop.tol": st.tol,
                    "fatrop.mu_init": 1e-2}
            self.solver = ca.nlpsol("leader", "fatrop", nlp, opts)
        else:
            self.solver = None
        self._fg_fn = None

    @property
    def _fg(self):
        """Objective, gradient, constraints and Jacobian (exact; the scipy SLSQP path), built on first use."""
        if self._fg_fn is None:
            import casadi as ca

            w, J, g = self._w, self._J, self._g
            self._fg_fn = ca.Function("fg", [w, self._p], [J, ca.gradient(J, w), g, ca.jacobian(g, w)])
        return self._fg_fn

    def g_bounds(self, pin_heading: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(lbg, ubg)`` for a solve: the join's heading row free when ``pin_heading`` is False."""
        if pin_heading:
            return self.lbg, self.ubg
        lbg, ubg = self.lbg.copy(), self.ubg.copy()
        lbg[self.i_heading], ubg[self.i_heading] = -np.inf, np.inf
        return lbg, ubg

    # -- parameters -------------------------------------------------------------------------------
    def params(self, pos0, psi0, vt_in, vn_in, tgt, psi_tgt, z_floor, z_ceil,
               boxes: Sequence[Box], goal_weight: float = 1.0) -> np.ndarray:
        B = self.n_slots
        slots = np.zeros((B, 6))
        slots[:, 0:3] = _FAR_M
        for b, box in enumerate(boxes[:B]):
            slots[b, 0:3] = box.center
            slots[b, 3:6] = box.half_extent
        return np.concatenate([np.asarray(pos0, float), [psi0, vt_in, vn_in], np.asarray(tgt, float),
                               [psi_tgt, z_floor, z_ceil, goal_weight], slots.ravel()])

    def violation(self, w, p, lbg=None, ubg=None) -> tuple[float, float]:
        """Largest constraint violation of ``w`` (bounds on ``g``, same units as the constraints):
        ``(clearance, band, limits and ramps; the join)``."""
        lbg = self.lbg if lbg is None else lbg
        ubg = self.ubg if ubg is None else ubg
        g = np.asarray(self.f_g(w, p)).ravel()
        bad = ~np.isfinite(g)
        with np.errstate(invalid="ignore"):
            v = np.maximum(np.maximum(lbg - g, g - ubg), 0.0)
        v = np.where(bad, np.inf, v)                     # a constraint that did not evaluate is violated
        return float(np.max(v[:-4])), float(np.max(v[-4:]))

    def pack(self, elements: Sequence[Element]) -> np.ndarray:
        arr = np.array([[e.v_tau_mps, e.v_nu_mps, e.omega_radps, e.duration_s] for e in elements], float)
        w0 = np.concatenate([arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], [0.5]])
        return np.clip(w0, self.lbx, self.ubx)

    def unpack(self, w) -> tuple[Element, ...]:
        n = self.n
        w = np.asarray(w, float).ravel()
        return tuple(Element(float(w[i]), float(w[n + i]), float(w[2 * n + i]), float(w[3 * n + i]))
                     for i in range(n))

    # -- solve ------------------------------------------------------------------------------------
    def solve(self, w0, p, lbx=None, ubx=None, solver: str | None = None, max_iter: int | None = None,
              lbg=None, ubg=None):
        """Returns ``(w, success, iterations, objective, message)``."""
        lbx = self.lbx if lbx is None else lbx
        ubx = self.ubx if ubx is None else ubx
        lbg = self.lbg if lbg is None else lbg
        ubg = self.ubg if ubg is None else ubg
        solver = solver or self.solver_name
        if solver == "slsqp" or self.solver is None:
            # the baseline runs to convergence (SLSQP needs 10-30 iterations here), not to our real-time cap
            return self._solve_slsqp(w0, p, lbx, ubx, max(100, max_iter or 0), lbg, ubg)
        args = dict(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        if self._lam is not None:  # dual warm start from the previous solve of this problem
            args["lam_x0"], args["lam_g0"] = self._lam
        sol = self.solver(**args)
        try:
            stats = self.solver.stats()
        except RuntimeError:   # sqpmethod without a return status (a failed QP)
            stats = {"success": False, "return_status": "solver failed"}
        w = np.asarray(sol["x"]).ravel()
        if stats.get("success", False):
            self._lam = (np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
        else:
            self._lam = None
        return (w, bool(stats.get("success", False)), int(stats.get("iter_count", 0)),
                float(sol["f"]), str(stats.get("return_status", "")))

    def _solve_slsqp(self, w0, p, lbx, ubx, max_iter, lbg, ubg):
        from scipy.optimize import minimize

        cache = {}

        def ev(x):
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                f, gr, g, jg = self._fg(x, p)
                cache[key] = (float(f), np.asarray(gr).ravel(), np.asarray(g).ravel(),
                              np.asarray(jg.full() if hasattr(jg, "full") else jg))
            return cache[key]

        eq = lbg == ubg
        lo_fin, up_fin = np.isfinite(lbg) & ~eq, np.isfinite(ubg) & ~eq

        def cons(x):
            g = ev(x)[2]
            return np.concatenate([g[lo_fin] - lbg[lo_fin], ubg[up_fin] - g[up_fin]])

        def cons_jac(x):
            jg = ev(x)[3]
            return np.vstack([jg[lo_fin], -jg[up_fin]])

        cons_list = [{"type": "ineq", "fun": cons, "jac": cons_jac}]
        if np.any(eq):   # the join: equalities, as in our solvers
            cons_list.append({"type": "eq", "fun": lambda x: ev(x)[2][eq] - lbg[eq], "jac": lambda x: ev(x)[3][eq]})
        res = minimize(lambda x: ev(x)[0], np.clip(w0, lbx, ubx), jac=lambda x: ev(x)[1], method="SLSQP",
                       bounds=list(zip(lbx, ubx)), constraints=cons_list,
                       options={"maxiter": max_iter, "ftol": self.st.tol})
        return np.asarray(res.x), bool(res.success), int(res.nit), float(res.fun), str(res.message)


# ----------------------------------------------------------------------------------------------
# The planner
# ----------------------------------------------------------------------------------------------
class LeaderPlanner:
    """Leader trajectory planner over static box obstacles (thesis ch. 5).

    Parameters
    ----------
    settings : LeaderSettings
    obstacles : sequence of Box
        All obstacles of the scenario; only those with ``known_to_leader=True`` are planned around
        (the others are found by the followers' short-horizon sensing, thesis figs. 7.7-7.9).
    """

    def __init__(self, settings: LeaderSettings, obstacles: Sequence[Box]):
        self.settings = settings
        self.boxes: tuple[Box, ...] = tuple(b for b in obstacles if b.known_to_leader)
        self._moving = any(b.moving for b in self.boxes)
        self._set_view(predicted_boxes(self.boxes, 0.0) if self._moving else self.boxes)
        # The obstacle set is fixed for a planner, so the slots are sized to it (unused slots cost time).
        self._n_slots = max(1, min(settings.max_boxes, len(self.boxes)))
        self._nlps: dict = {}

    # -- moving boxes: the static view the graph and the optimiser plan against ----------------------------
    def _set_view(self, view: Sequence[Box]) -> None:
        """Grow the static boxes ``view`` (the known boxes, moving ones as static boxes) for the optimiser
        (``_hold_boxes``) and the graph (``_graph_boxes``)."""
        st = self.settings
        if st.hold_formation_clearance:
            # held by the optimiser and the check: r_a from these; the graph keeps a margin more
            # (a formation clearance below r_a holds r_a)
            self._hold_boxes = tuple(grown_box(b, max(0.0, st.r_f_m - st.r_a_m), max(0.0, st.r_f_up_m - st.r_a_m),
                                               max(0.0, st.r_f_down_m - st.r_a_m)) for b in view)
            gm = st.graph_margin_m
            self._graph_boxes = tuple(grown_box(b, st.r_f_m + gm, st.r_f_up_m + gm, st.r_f_down_m + gm)
                                      for b in view)
        else:
            self._hold_boxes = tuple(view)
            self._graph_boxes = tuple(grown_box(b, st.r_f_m, st.r_f_up_m, st.r_f_down_m) for b in view)

    def set_motion_epoch(self, t0_s: float) -> None:
        """Moving boxes are at their corners at ``t0_s`` in the time base of the following calls (the
        deployed leader plans at flight time 0, then re-plans in vehicle time from its formation start)."""
        self.boxes = tuple(b.retimed(t0_s) if b.moving else b for b in self.boxes)

    def _predict(self, t_s: float, ref_t_s, ref_pos_ned_m) -> None:
        """The static view of the moving boxes for a plan starting at ``t_s`` that follows the reference
        (``windowed_boxes``: each box where it will be while the reference passes near it)."""
        st = self.settings
        reach = max(st.r_f_m, st.r_f_up_m, st.r_f_down_m) + st.r_s_m + st.graph_margin_m
        self._set_view(windowed_boxes(self.boxes, t_s, ref_t_s, ref_pos_ned_m, reach))

    def _predict_straight(self, t_s: float, pos, goal) -> None:
        """``_predict`` along the straight line to the goal at cruise speed (no plan yet)."""
        pos, goal = np.asarray(pos, float), np.asarray(goal, float)
        d = float(np.linalg.norm(goal - pos))
        ts = t_s + np.linspace(0.0, MOVING_HORIZON_S, 41)
        frac = np.minimum(self.settings.v_cruise_mps * (ts - t_s) / max(d, 1e-9), 1.0)
        self._predict(t_s, ts, pos + frac[:, None] * (goal - pos))

    # -- problems, built once per size --------------------------------------------------------------
    def _nlp(self, n: int, solver: str | None = None, initial: bool = False) -> _LeaderNlp:
        st = self.settings
        solver = solver or (st.solver_initial if initial else st.solver)
        key = (n, solver, initial)
        if key not in self._nlps:
            t0 = time.perf_counter()
            self._nlps[key] = _LeaderNlp(n, st, solver, st.max_iter_initial if initial else st.max_iter,
                                         self._n_slots, initial)
            log.debug("leader NLP n=%d (%s) built in %.2f s", n, solver, time.perf_counter() - t0)
        return self._nlps[key]

    def _nearest_boxes(self, pts: np.ndarray) -> list[Box]:
        """At most ``max_boxes`` known boxes, nearest to the points first."""
        boxes = self._hold_boxes
        if len(boxes) <= self._n_slots:
            return list(boxes)
        dmin = [float(np.min(b.distance(pts))) for b in boxes]
        return [boxes[i] for i in np.argsort(dmin)[: self._n_slots]]

    def _band(self, z_start: float) -> tuple[float, float]:
        st = self.settings
        z_floor = max(-st.alt_min_m, z_start)
        z_ceil = -st.alt_max_m if st.alt_max_m is not None else -_FAR_M
        return z_floor, min(z_ceil, z_start)

    # -- join polish --------------------------------------------------------------------------------
    def _polish(self, nlp: _LeaderNlp, w: np.ndarray, p: np.ndarray, t_s: float, pos, yaw: float,
                vt0: float, vn0: float, tgt_pos, tgt_psi: float | None, lbx, ubx) -> tuple[np.ndarray, float, float]:
        """Move the near part's end exactly onto the join (position, and heading when given).

        The optimiser meets the join exactly in its own model, whose speed ramps are smoothed (see the
        module docstring); the kept remainder is rigid, so
        any error at the join moves the plan's end (a heading error by its lever arm). Chord-Newton:
        residual from the exact ``Trajectory``, Jacobian from the model (``f_end_jac``), least-norm
        steps on the free variables, until the residual is below 1e-9 m / 1e-10 rad (2-3 steps).
        Returns ``(w, position error m, heading error rad)``.
        """
        st = self.settings
        n = nlp.n
        rows = [0, 1, 2] + ([3] if tgt_psi is not None else [])
        w = np.array(w, float)
        tgt_pos = np.asarray(tgt_pos, float)
        err_p = err_a = math.inf
        for _ in range(8):
            # variables at a bound stay there (active set); the others take the step
            free = np.nonzero((w[:4 * n] > lbx[:4 * n] + 1e-7) & (w[:4 * n] < ubx[:4 * n] - 1e-7))[0]
            try:
                tr = Trajectory(t_s, pos, yaw, nlp.unpack(w), vt0, vn0, st.limits)
            except ValueError:
                break
            e = tr.sample(tr.t_end_s)
            r = list(e.pos_ned_m - tgt_pos)
            if tgt_psi is not None:
                r.append(math.remainder(e.yaw_rad - tgt_psi, 2 * math.pi))
            r = np.asarray(r)
            err_p = float(np.linalg.norm(r[:3]))
            err_a = abs(float(r[3])) if tgt_psi is not None else 0.0
            if err_p < 1e-9 and err_a < 1e-10:
                break
            J = np.asarray(nlp.f_end_jac(w, p))[rows][:, free]
            step, *_ = np.linalg.lstsq(J, -r, rcond=None)   # least-norm step
            w[free] = np.clip(w[free] + step, lbx[free], ubx[free])
        return w, err_p, err_a

    # -- checks ------------------------------------------------------------------------------------
    def _checker(self, goal):
        """``(accept, check)``: :meth:`check` against ``goal`` for ``_optimise_near`` and the caller,
        the second returning the first's result for the same trajectory object (one check per plan)."""
        memo: dict = {}

        def accept(tr):
            memo[id(tr)] = (tr, self.check(tr, goal))
            return memo[id(tr)][1]

        def checked(tr):
            hit = memo.get(id(tr))
            return hit[1] if hit is not None and hit[0] is tr else self.check(tr, goal)

        return accept, checked

    def check(self, traj: Trajectory, goal_ned_m, t_from_s: float | None = None) -> tuple[bool, float, str]:
        """Independent check of a trajectory: finite, clearance, limits, band and goal.

        Samples every ``check_dt_s`` with the exact box distance (``Box.distance``) against every
        known box. Returns ``(ok, min_clearance_m, reason)``.
        """
        st = self.settings
        t0 = traj.t0_s if t_from_s is None else t_from_s
        n = max(2, int(math.ceil((traj.t_end_s - t0) / st.check_dt_s)) + 1)
        ts = np.linspace(t0, traj.t_end_s, n)
        pos, vel, acc, yaw, yr = traj.sample_many(ts)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(yaw))):
            return False, float("nan"), "not finite"
        static = [b for b in self.boxes if not b.moving]
        clear = min((float(np.min(b.distance(pos))) for b in static), default=float("inf"))
        # moving boxes: where each is at every sample's time, over the prediction horizon
        soon = ts <= t0 + MOVING_HORIZON_S
        moving = [b for b in self.boxes if b.moving] if np.any(soon) else []
        for b in moving:
            clear = min(clear, float(np.min(b.distance_at(pos[soon], ts[soon]))))
        if clear < st.r_a_m - st.check_tol_m:
            return False, clear, f"clearance {clear:.3f} m < r_a {st.r_a_m} m"
        if st.hold_formation_clearance and self.boxes:
            if not self._moving:
                held = min(float(np.min(b.distance(pos))) for b in self._hold_boxes)
            else:   # the hold boxes are the optimiser's static view: judge the moving boxes where they are
                grow = (max(0.0, st.r_f_m - st.r_a_m), max(0.0, st.r_f_up_m - st.r_a_m),
                        max(0.0, st.r_f_down_m - st.r_a_m))
                held = min((float(np.min(grown_box(b, *grow).distance(pos))) for b in static), default=float("inf"))
                for b in moving:
                    held = min(held, float(np.min(grown_box(b, *grow).distance_at(pos[soon], ts[soon]))))
            if held < st.r_a_m - st.check_tol_m:
                return False, clear, (f"formation clearance {st.r_a_m - held:.3f} m short (boxes grown by the "
                                      f"formation clearance r_f {st.r_f_m} m, above {st.r_f_up_m} m, below "
                                      f"{st.r_f_down_m} m)")
        z_floor, z_ceil = self._band(float(pos[0, 2]))
        if np.max(pos[:, 2]) > z_floor + st.check_tol_m + 0.02:
            return False, clear, f"below the altitude floor ({-np.max(pos[:, 2]):.2f} m)"
        if np.min(pos[:, 2]) < z_ceil - st.check_tol_m - 0.02:
            return False, clear, "above the altitude ceiling"
        tol = 1e-6
        for e in traj.elements:
            if (abs(e.v_tau_mps) > st.v_tau_max_mps + tol or abs(e.v_nu_mps) > st.v_nu_max_mps + tol
                    or abs(e.omega_radps) > st.omega_max_radps + tol
                    or abs(e.v_tau_mps * e.omega_radps) > st.a_lat_max_mps2 + 1e-3):
                return False, clear, f"element {e} outside the limits"
        end = traj.sample(traj.t_end_s).pos_ned_m
        dg = float(np.linalg.norm(end - np.asarray(goal_ned_m, float)))
        if dg > st.r_goal_max_m + st.check_tol_m:
            return False, clear, f"ends {dg:.3f} m from the goal (> r_goal_max {st.r_goal_max_m} m)"
        return True, clear, "ok"

    # -- the near-part optimisation shared by initial_plan and replan ----------------------------------
    def _optimise_near(self, t_s: float, pos, yaw: float, vt0: float, vn0: float, elements,
                       end_target, solver: str | None, initial: bool = False, accept=None,
                       reference: Trajectory | None = None):
        """Re-optimise the first ``k_near`` of ``elements`` (flown from the given state) and keep the rest.

        The plan ends at ``end_target`` exactly: the kept remainder (translated to end there) is met
        exactly by the near part (position, heading, speeds; polished with :meth:`_polish`); without a
        remainder (fewer elements left) the near part itself ends there. ``initial``: the solver with the
        ``max_iter_initial`` cap (else ``max_iter``). ``reference``: the trajectory the elements came from
        (a re-plan's previous tail), which fixes where the remainder lies. ``accept(trajectory) -> (ok,
        clearance, why)``
        (:meth:`check`): a capped solve whose result it rejects is replaced by the warm start (the given
        elements' near part) polished onto the join, when that passes. Returns ``(trajectory or None, success, iterations,
        objective, message, solve_s)``; the trajectory is not yet checked.
        """
        st = self.settings
        K = st.k_near
        els = list(elements)
        while len(els) < K:  # split the longest element so that K near elements exist
            i = int(np.argmax([e.duration_s for e in els]))
            e = els[i]
            half = Element(e.v_tau_mps, e.v_nu_mps, e.omega_radps, e.duration_s / 2)
            els[i:i + 1] = [half, half]
        near, far = els[:K], els[K:]
        # where the kept remainder lies: the previous plan itself for a re-plan (not its elements flown from
        # the measured state, which would carry the state's error to the far end), else the elements
        ref = Trajectory(reference.t0_s, reference.pos0_ned_m, reference.yaw0_rad, tuple(els),
                         reference.v0_tau_mps, reference.v0_nu_mps, st.limits) if reference is not None \
            else Trajectory(t_s, pos, yaw, tuple(els), vt0, vn0, st.limits)
        end_target = np.asarray(end_target, float)
        # the kept remainder is rigid: translated so that it ends at end_target exactly (a re-plan's
        # remainder already does; a Thales remainder may be shifted by speed ramps, mm to cm)
        shift = end_target - ref.sample(ref.t_end_s).pos_ned_m
        t_join = t_s + sum(e.duration_s for e in near)
        nlp = self._nlp(K, solver, initial)
        samples = ref.positions_many(np.linspace(t_s, min(t_join + 1.0, ref.t_end_s), 30))
        samples = np.vstack([samples, np.asarray(pos, float)])
        z_floor, z_ceil = self._band(float(pos[2]))
        lbx, ubx = nlp.lbx.copy(), nlp.ubx.copy()
        if far:
            js = ref.sample(t_join)
            # The near part must end where the kept remainder starts, with its heading and speeds.
            tgt, psi_tgt = js.pos_ned_m + shift, js.yaw_rad
            last = near[-1]
            for off, val in ((0, last.v_tau_mps), (1, last.v_nu_mps)):
                lbx[off * K + K - 1] = ubx[off * K + K - 1] = val
            # unwrap the target heading to the branch nearest to the warm start's end heading
            psi_w = yaw + sum(e.omega_radps * e.duration_s for e in near)
            psi_tgt = psi_tgt + 2 * math.pi * round((psi_w - psi_tgt) / (2 * math.pi))
        else:
            # the near part is the whole rest: it ends at end_target
            tgt, psi_tgt = end_target, 0.0
        # the end is pinned (terminal constraint, then the polish): the goal-distance term only stiffens
        p = nlp.params(pos, yaw, vt0, vn0, tgt, psi_tgt, z_floor, z_ceil,
                       self._nearest_boxes(samples), goal_weight=0.0)
        lbg, ubg = nlp.g_bounds(pin_heading=bool(far))
        t0 = time.perf_counter()
        w0 = np.clip(nlp.pack(near), lbx, ubx)
        # consistent epigraph warm start: s_pen at the warm start's largest penalty (not a constant)
        w0[-1] = float(np.clip(float(nlp.f_pen_max(w0, p)) + 1e-3, lbx[-1], ubx[-1]))
        w, success, it_total, obj, msg = nlp.solve(w0, p, lbx, ubx, solver=solver, lbg=lbg, ubg=ubg)
        for _ in range(1):
            if success or not np.all(np.isfinite(w)):
                break
            v_other, v_join = nlp.violation(w, p, lbg, ubg)
            if v_other <= 1e-4 and v_join <= _POLISH_REACH_M:
                break   # the polish puts the near part on the join exactly (Newton from mm)
            # stopped at its iteration cap on an infeasible iterate (close to an obstacle): one more round
            # from there rather than a rejected plan
            w, success, it2, obj, msg = nlp.solve(w, p, lbx, ubx, solver=solver, lbg=lbg, ubg=ubg)
            it_total += it2

        def build(w_):
            """Polished trajectory of ``w_`` with the kept remainder, or (None, why)."""
            if not np.all(np.isfinite(w_)):
                return None, "solver returned non-finite values"
            w_, err_p, err_a = self._polish(nlp, w_, p, t_s, pos, yaw, vt0, vn0, tgt, psi_tgt if far else None,
                                            lbx, ubx)
            try:
                tr = Trajectory(t_s, pos, yaw, nlp.unpack(w_) + tuple(far), vt0, vn0, st.limits)
            except ValueError as exc:
                return None, f"solution not a valid trajectory ({exc})"
            drift = float(np.linalg.norm(tr.sample(tr.t_end_s).pos_ned_m - end_target))
            if drift > st.end_drift_tol_m:
                return None, (f"the join could not be met exactly (end {drift * 1e3:.2f} mm off; join error "
                              f"{err_p * 1e3:.3f} mm, {err_a:.1e} rad)")
            if accept is not None:
                ok, _, why_ = accept(tr)
                if not ok:
                    return None, f"solution rejected by the check: {why_}"
            return tr, ""

        traj, why = build(w)
        if traj is None and not success and np.all(np.isfinite(w)):
            # the capped solve's iterate failed: the warm start (the previous plan's near part) flown from
            # the current state and polished onto the join is usually still a checked, usable plan
            traj, why0 = build(w0)
            if traj is not None:
                msg = f"{msg}: {why}; the previous near part re-joined from the state"
                obj = float("nan")
            else:
                why = f"{why}; warm start: {why0}"
        dt = time.perf_counter() - t0
        if traj is None:
            return None, success, it_total, obj, f"{why} (solver: {msg})", dt
        return traj, success, it_total, obj, msg, dt

    # -- initial plan --------------------------------------------------------------------------------
    def initial_plan(self, t_s: float, pos_ned_m, yaw_rad: float, goal_ned_m,
                     v0_tau_mps: float = 0.0, v0_nu_mps: float = 0.0) -> LeaderResult:
        """Graph path, Thales trajectory and optimisation of its near part from a state (see
        ``_initial_plan``); ``solve_time_s`` is the whole call."""
        t_call = time.perf_counter()
        if self._moving:   # moving boxes where they will be as the leader flies straight to the goal
            self._predict_straight(t_s, pos_ned_m, goal_ned_m)
        res = self._initial_plan(t_s, pos_ned_m, yaw_rad, goal_ned_m, v0_tau_mps, v0_nu_mps)
        if self._moving and not res.status.usable:   # the detour changed the timing: their whole sweep
            self._set_view(predicted_boxes(self.boxes, t_s))
            res = self._initial_plan(t_s, pos_ned_m, yaw_rad, goal_ned_m, v0_tau_mps, v0_nu_mps)
        return dataclasses.replace(res, solve_time_s=time.perf_counter() - t_call)

    def _initial_plan(self, t_s: float, pos_ned_m, yaw_rad: float, goal_ned_m,
                      v0_tau_mps: float = 0.0, v0_nu_mps: float = 0.0) -> LeaderResult:
        """Graph path, Thales trajectory and optimisation of its near part from a state.

        Only the first ``k_near`` elements of the Thales trajectory are optimised (the thesis'
        receding-horizon idea, applied from the start); the far part is the Thales trajectory itself,
        which ends at the goal, and the re-plans refine it as the flight goes on. If the optimised plan
        fails :meth:`check`, the Thales trajectory is flown when it passes (SUBOPTIMAL).

        Parameters
        ----------
        t_s : float
            Absolute time at which the plan starts, s.
        pos_ned_m : array_like, shape (3,)
        yaw_rad : float
        goal_ned_m : array_like, shape (3,)
        v0_tau_mps, v0_nu_mps : float
            Current horizontal / vertical (up) speed, m/s.
        """
        st = self.settings
        pos = np.asarray(pos_ned_m, float).reshape(3)
        goal = np.asarray(goal_ned_m, float).reshape(3)
        accept, checked = self._checker(goal)
        z_floor, _ = self._band(pos[2])
        gp = shortest_path(pos, goal, self._graph_boxes, alt_min_m=-z_floor, alt_max_m=st.alt_max_m,
                           edge_spacing_m=st.edge_spacing_m)
        if not gp.found:
            return LeaderResult(SolveStatus.NO_PATH, None, gp.path_ned_m, message=gp.message)
        els = thales_elements(gp.path_ned_m, yaw_rad, st, v0_nu_mps, v0_tau_mps)
        if not els:  # already at the goal
            traj = Trajectory.hover(t_s, pos, yaw_rad, 1.0, v0_tau_mps, v0_nu_mps, st.limits)
            return LeaderResult(SolveStatus.OK, traj, gp.path_ned_m, traj, message="already at the goal")
        init = Trajectory(t_s, pos, yaw_rad, els, v0_tau_mps, v0_nu_mps, st.limits)
        try:
            traj, success, it, obj, msg, dt = self._optimise_near(t_s, pos, yaw_rad, v0_tau_mps, v0_nu_mps, els,
                                                                  goal, None, initial=True,
                                                                  accept=accept)
        except Exception as exc:  # a solver crash must not take the service down
            log.warning("leader initial solve raised %r", exc)
            traj, success, it, obj, msg, dt = None, False, 0, float("nan"), f"solver error: {exc}", 0.0
        why = msg
        if traj is not None:
            ok, clear, why = checked(traj)
            if ok:
                self._nlp(st.k_near)   # the re-plans' problem is built now, before the flight
                status = SolveStatus.OK if success else SolveStatus.SUBOPTIMAL
                return LeaderResult(status, traj, gp.path_ned_m, init, dt, it, obj, clear, msg)
        self._nlp(st.k_near)   # the re-plans' problem is built now, before the flight, not in its first re-plan
        # The Thales trajectory itself, if it passes the check, is a usable (if unoptimised) plan.
        ok, clear, why_init = self.check(init, goal)
        if ok:
            return LeaderResult(SolveStatus.SUBOPTIMAL, init, gp.path_ned_m, init, dt, it, float("nan"), clear,
                                f"optimisation rejected ({why}); flying the initial trajectory")
        return LeaderResult(SolveStatus.INFEASIBLE, None, gp.path_ned_m, init, dt, it, float("nan"), clear,
                            f"optimisation rejected ({why}); initial trajectory rejected ({why_init})")

    # -- receding horizon --------------------------------------------------------------------------
    def replan(self, t_s: float, state: TrajState, previous: Trajectory, goal_ned_m,
               solver: str | None = None) -> LeaderResult:
        """Re-optimise the near part of the plan (see ``_replan``); ``solve_time_s`` is the whole call."""
        t_call = time.perf_counter()
        if self._moving:   # moving boxes where they will be as the leader flies its plan
            ts = np.linspace(t_s, max(t_s, min(previous.t_end_s, t_s + MOVING_HORIZON_S)), 41)
            self._predict(t_s, ts, previous.positions_many(ts))
        res = self._replan(t_s, state, previous, goal_ned_m, solver)
        return dataclasses.replace(res, solve_time_s=time.perf_counter() - t_call)

    def _replan(self, t_s: float, state: TrajState, previous: Trajectory, goal_ned_m,
                solver: str | None = None) -> LeaderResult:
        """Re-optimise the near part of the plan from the current state (receding horizon).

        The first ``k_near`` elements of ``previous`` from ``t_s`` are re-optimised from ``state`` and
        must rejoin the rest of ``previous`` exactly (same position, heading, speeds) or, when fewer
        elements remain, end where ``previous`` ended: the plan's end stays where the initial plan put
        it. If the solve fails or its result does not pass :meth:`check`, the tail of ``previous`` from
        ``t_s`` is returned with ``SolveStatus.FALLBACK``.

        Parameters
        ----------
        t_s : float
            Absolute time of the new plan's start, s.
        state : TrajState
            Current (measured or predicted) state: position, velocity, yaw.
        previous : Trajectory
            The plan being flown.
        goal_ned_m : array_like, shape (3,)
        solver : str, optional
            Override of ``settings.solver`` for this call (benchmarks).
        """
        st = self.settings
        goal = np.asarray(goal_ned_m, float).reshape(3)
        tail = previous.shifted_tail(t_s)
        empty = np.zeros((0, 3))

        def fallback(why: str, dt: float = 0.0, it: int = 0) -> LeaderResult:
            ok, clear, reason = self.check(tail, goal)
            if ok:
                return LeaderResult(SolveStatus.FALLBACK, tail, empty, None, dt, it, float("nan"), clear,
                                    f"{why}; flying the previous plan's tail")
            # the tail fails its own check: a checked stop-and-hover instead (the caller's ladder lands)
            finite = np.all(np.isfinite(np.asarray(state.pos_ned_m, float))) and math.isfinite(state.yaw_rad)
            hov = Trajectory.stop_from_state(state if finite else tail.sample(t_s), 1.0e4, st.limits)
            ok_h, clear_h, reason_h = self.check(hov, hov.sample(hov.t_end_s).pos_ned_m)
            return LeaderResult(SolveStatus.INFEASIBLE, hov, empty, None, dt, it, float("nan"), clear_h,
                                f"{why}; the previous tail fails the check ({reason}): stop and hover"
                                + ("" if ok_h else f"; the stop-and-hover fails it too ({reason_h})"))

        pos = np.asarray(state.pos_ned_m, float)
        if not (np.all(np.isfinite(pos)) and math.isfinite(state.yaw_rad)):
            return fallback("state not finite")
        els = list(tail.elements)
        if previous.t_end_s - t_s < st.k_near * st.t_min_s * 2:
            # Arriving: keep the rest of the plan, then brake and hold (within the transition limits).
            rest = tuple(els) if previous.t_end_s - t_s > 1e-9 else ()
            hold = Trajectory(tail.t0_s, tail.pos0_ned_m, tail.yaw0_rad, rest + (Element(0.0, 0.0, 0.0, 2.0),),
                              tail.v0_tau_mps, tail.v0_nu_mps, st.limits)
            # the brake overshoots the plan's end by up to v^2 / (2 a): the goal of this check is where
            # the hold ends (clearance, limits and band are checked as for every plan)
            ok, clear, why = self.check(hold, hold.sample(hold.t_end_s).pos_ned_m)
            return LeaderResult(SolveStatus.OK if ok else SolveStatus.FALLBACK, hold, empty, None, 0.0, 0,
                                float("nan"), clear, "arriving: rest of the plan, then hold"
                                + ("" if ok else f" ({why})"), solved=False)
        end_prev = tail.sample(tail.t_end_s).pos_ned_m
        accept, checked = self._checker(goal)
        if np.linalg.norm(end_prev - goal) > st.r_goal_max_m + st.check_tol_m:
            # the goal moved: a new global plan is needed
            res = self.initial_plan(t_s, pos, state.yaw_rad, goal, state.v_tau_mps, state.v_nu_mps)
            return res if res.status.usable else fallback(f"goal moved and re-planning failed: {res.message}")
        try:
            traj, success, it, obj, msg, dt = self._optimise_near(t_s, pos, state.yaw_rad, state.v_tau_mps,
                                                                  state.v_nu_mps, els, end_prev, solver,
                                                                  accept=accept,
                                                                  reference=tail)
        except Exception as exc:  # a solver crash must not take the service down
            log.warning("leader replan solve raised %r", exc)
            return fallback(f"solver error: {exc}")
        if traj is None:
            return fallback(msg, dt, it)
        ok, clear, why = checked(traj)
        if not ok:
            return fallback(f"solution rejected by the check: {why} (solver: {msg})", dt, it)
        status = SolveStatus.OK if success else SolveStatus.SUBOPTIMAL
        return LeaderResult(status, traj, empty, None, dt, it, obj, clear, msg)
