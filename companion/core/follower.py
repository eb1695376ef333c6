"""Follower formation MPC (thesis ch. 6): slot (eq. 6.1), seeding (eq. 6.2), short-horizon optimisation.

Frames and conventions: local NED, metres, seconds, radians; yaw 0 = north, positive yaw rate turns right.
A formation slot ``(p, q, r)`` is ``p`` metres of arc length behind the leader along its path, ``q``
metres to the **right** of the leader's heading (q < 0: left) and ``r`` metres **above** it.

Problem (one solve)
-------------------
Decision: ``N`` elements of fixed duration ``dt`` with controls ``u_k = (v_tau, v_nu, omega)``.
Multiple shooting: the state at each element start is ``x_k = (n, e, d, psi, v_tau_in, v_nu_in, m_o,
m_fd)``: position, heading, the speeds entering the element (they drive the linear speed ramp of
``companion.core.elements``), and two epigraph variables held constant along the horizon (max obstacle
penalty, max slot deviation). The element map is the closed form of ``companion.core.elements`` (ramp, then
cruise) with the power series of ``E1``/``E2`` so it is smooth at ``omega = 0``; the speed change
between elements is bounded by ``a * dt`` so the ramp always ends inside its element (the model is then
the exact trajectory model up to a 1e-4 m smoothing of the ramp length).

Each element is sampled at ``samples_per_element`` equally spaced times (element start included) plus
the horizon end. Objective (weighted sum, thesis 6.3.1):

- ``w_obstacle * max penalty``: ``pen(r) = [sp(r_s - r) / (delta + sp(r - r_a))]^2`` with the smooth
  positive part ``sp``; this is the thesis' ``[min(0, (r - r_s)/(r - r_a))]^2`` with its pole replaced by
  a bounded positive denominator: monotone, finite everywhere, ~0 beyond ``r_s``;
- slot deviation: ``w_fd_mean * mean |p - p_slot|``, ``w_fd_max * max``, ``w_fd_xy * mean xy``,
  ``w_fd_z * mean |z|`` (smoothed norms, eps ``eps_m``);
- ``w_omega * sum |omega|`` (smoothed) and ``w_control * sum ||u_k - u_seed_k||^2`` (the difference from
  the leader's corrected controls; squared rather than absolute for conditioning).

Constraints (thesis 6.3.2): clearance ``r >= r_a`` becomes ``pen <= m_o <= pen(r_a + margin)`` (exact
equivalence because ``pen`` is strictly decreasing); slot region ``|p - p_slot| <= m_fd <= r_fd_max``
(relaxed to the current deviation + ``fd_relax_m`` when the follower starts outside it). ``margin`` covers
the gap between samples: a 1-Lipschitz distance can drop by at most ``v_rel * h / 2`` between two samples
``h`` apart, plus the smoothing error. Only ``n_object_slots`` objects (boxes, neighbours' predicted
positions at the same times — eq. 6.3, the leader among them —, stopped vehicles) are in the NLP per
element: stopped vehicles within reach first, then the nearest (``FollowerMPC._nearest``); if anything
else comes near the solution, the slots are refilled and the problem is re-solved once.

Solver: CasADi ``nlpsol('fatrop')`` with automatic OCP structure detection, warm-started from the
previous plan shifted by the elapsed elements; built once per settings and object-slot count and reused
through parameters. Its functions run compiled when the caller passes a ``CompiledFunctions`` loader that
finds a compiled object for this structure (the on-disk cache of ``companion.onboard.codecache``; the core
itself never compiles nor touches files), else interpreted. Every returned plan is checked independently with ``companion.core.elements`` and exact
distances against ``required_clearance`` (``min(r_a, r_now)``; from a static object it is already closer
than ``r_a`` to, no less than braking at once keeps); a failed check falls back, inside such an object, to
a checked way out of it (``FALLBACK``), else to the previous plan's tail (``FALLBACK``) or a stop-and-hover
(``INFEASIBLE``).

Use: ``mpc = FollowerMPC(FollowerSettings(...), slot, boxes, compiled=loader)`` once, then at every re-plan
``mpc.solve(t_s, state, leader_plan, neighbours, stopped, previous)`` -> ``FollowerResult`` (its
``status.usable`` says whether ``trajectory`` may be flown). Why this formulation, what each choice was
measured to give, and the tuning history: docs/MPC.md.
"""
from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from companion.core.elements import Element, Trajectory, TrajState, TransitionLimits
from companion.core.obstacles import Box
from companion.core.results import SolveStatus

log = logging.getLogger(__name__)

_FAR_M = 1.0e3   # unused object slots are parked this far away (penalty and constraint inactive)
_NX = 8          # n, e, d, psi, v_tau_in, v_nu_in, m_o, m_fd
_NC = 3          # controls proper: v_tau, v_nu, omega (then the lifted sample positions)
_DETOUR_MIN_ALT_M = 0.5  # detour guesses never pass under an object lower than this (m above ground)
_LIFT_SAMPLES = True  # interior samples as lifted variables (measurements: docs/MPC.md)
_REFILL_ROOM_M = 0.2  # re-solve with refilled object slots when an unconsidered object is this near the clearance


class CompileMode(str, enum.Enum):
    """How the NLP's functions are compiled (``FollowerSettings.compiled``; carried out by the loader the
    caller passes, ``companion.onboard.codecache``)."""

    AUTO = "auto"
    CACHED = "cached"
    WAIT = "wait"
    OFF = "off"


CompiledFunctions = Callable[[str, tuple, Callable[[], object]], Optional[str]]
"""A loader of compiled NLP functions: ``loader(name, structure, make_solver) -> path or None``.

``structure`` is a tuple of strings that identifies the problem (the serialised objective and constraint
functions and the options that shape them); ``make_solver()`` returns the interpreted ``nlpsol`` whose
functions are to be compiled (called only when the loader generates code). The loader returns the path of
a shared object holding them, or None (the problem then runs interpreted). It must never raise.
"""


# ----------------------------------------------------------------------------------------------
# Formation slot (eq. 6.1)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Slot:
    """Formation slot of a follower relative to the leader (thesis 6.1).

    Attributes
    ----------
    p_m : float
        Arc length behind the leader along its path, m (>= 0).
    q_m : float
        Offset across the leader's heading, m; **positive to the right**.
    r_m : float
        Offset above the leader, m; positive up.
    """

    p_m: float
    q_m: float
    r_m: float

    def __post_init__(self):
        if not all(math.isfinite(v) for v in (self.p_m, self.q_m, self.r_m)):
            raise ValueError(f"slot {self}: must be finite")
        if self.p_m < 0:
            raise ValueError(f"slot p = {self.p_m} m must be >= 0 (behind the leader)")


def _slot_one(leader: Trajectory, slot: Slot, t_s: float):
    """Desired position, velocity, acceleration, yaw, yaw rate at ``t_s`` (see ``slot_target``)."""
    s_now = float(leader.arc_length_at(t_s))
    s_p = s_now - slot.p_m
    v_now = leader.sample(t_s)
    speed_now = float(np.linalg.norm(v_now.vel_ned_mps))
    if s_p < 0.0:
        # The leader has not yet flown p metres: the slot runs on a straight line extending the leader's
        # start backwards along its initial heading, at the leader's current speed (thesis 6.2).
        psi = leader.yaw0_rad
        h = np.array([math.cos(psi), math.sin(psi), 0.0])
        base = np.asarray(leader.pos0_ned_m) + s_p * h
        vel = speed_now * h
        acc = np.zeros(3)
        yaw_rate = 0.0
    else:
        t_p = leader.time_at_arc_length(s_p) if s_p > 0 else min(leader.t0_s, t_s)
        st = leader.sample(t_p)
        psi = st.yaw_rad
        base = st.pos_ned_m
        sp_p = float(np.linalg.norm(st.vel_ned_mps))
        ratio = speed_now / sp_p if sp_p > 1e-9 else 0.0  # dt_p/dt: the slot moves at the leader's speed
        vel = st.vel_ned_mps * ratio
        acc = st.acc_ned_mps2 * ratio * ratio  # approximate: ignores the change of the ratio
        yaw_rate = st.yaw_rate_radps * ratio
    right = np.array([-math.sin(psi), math.cos(psi), 0.0])
    pos = base + slot.q_m * right + np.array([0.0, 0.0, -slot.r_m])
    # the offset rotates with the heading: d/dt(q * right) = -q * psi_dot * heading
    vel = vel - slot.q_m * yaw_rate * np.array([math.cos(psi), math.sin(psi), 0.0])
    acc = acc - slot.q_m * yaw_rate * yaw_rate * right
    return pos, vel, acc, psi, yaw_rate


def slot_target(leader: Trajectory, slot: Slot, t_s: float) -> TrajState:
    """Desired follower state at ``t_s`` (thesis eq. 6.1, NED).

    ``t_p`` is the time at which the leader was (or will be) ``p`` metres of arc length behind its state
    at ``t_s``; the desired position is ``x_L(t_p) + q * right(psi_L(t_p)) + r * up`` and the yaw is the
    leader's yaw at ``t_p``. When the leader has flown less than ``p`` metres since its ``t0_s``, the path
    is extended backwards from its start along its initial heading (horizontally). Velocity is exact;
    acceleration ignores the change of ``dt_p/dt`` (approximate during leader speed changes).

    The leader trajectory must cover the last ``p`` metres it flew (e.g. its whole mission plan, or the
    executed elements plus the plan); otherwise the backward extension is used.
    """
    pos, vel, acc, psi, yr = _slot_one(leader, slot, float(t_s))
    return TrajState(float(t_s), pos, vel, acc, float(psi), float(yr))


def slot_positions(leader: Trajectory, slot: Slot, ts) -> np.ndarray:
    """Desired positions ``[n, 3]`` (NED m) at times ``ts`` (s); vectorised ``slot_target`` positions."""
    ts = np.atleast_1d(np.asarray(ts, float))
    s_p = np.asarray(leader.arc_length_at(ts)) - slot.p_m
    back = s_p < 0.0
    t_p = leader.times_at_arc_length(s_p)
    pos, _, _, yaw, _ = leader.sample_many(t_p)
    if np.any(back):
        psi0 = leader.yaw0_rad
        h = np.array([math.cos(psi0), math.sin(psi0), 0.0])
        pos[back] = np.asarray(leader.pos0_ned_m) + s_p[back, None] * h
        yaw[back] = psi0
    right = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], axis=1)
    return pos + slot.q_m * right + np.array([0.0, 0.0, -slot.r_m])


def seed_elements(leader: Trajectory, slot: Slot, t_s: float, n: int, dt_s: float) -> list[Element]:
    """Initial follower elements from the leader's plan (thesis 6.2, eq. 6.2).

    Element ``k`` copies the leader's element active at ``t_p`` of the element's midpoint, with the
    tangential speed corrected for the lateral offset: ``v_tau = v_tau_L - q * omega`` (q > 0 right and
    omega > 0 turning right: the right-hand follower is on the inside of a right turn). While the
    leader has not yet flown ``p`` metres the seed is a straight line at the leader's current speed.
    """
    tm = t_s + (np.arange(n) + 0.5) * dt_s
    s_p = np.atleast_1d(np.asarray(leader.arc_length_at(tm), float)) - slot.p_m
    back = (s_p < 0.0) | (not leader.elements)
    out: list = [None] * n
    if np.any(back):
        _, vel, _, _, _ = leader.sample_many(tm[back])
        for k, v in zip(np.nonzero(back)[0], vel):
            # TrajState.v_nu_mps is climb (positive up): -vel_d
            out[k] = Element(float(np.linalg.norm(v[:2])), float(-v[2]), 0.0, dt_s)
    ahead = np.nonzero(~back)[0]
    for k, t_p in zip(ahead, leader.times_at_arc_length(s_p[ahead]).tolist()):
        e = leader.elements[leader.element_index_at(t_p)] if t_p < leader.t_end_s else leader.elements[-1]
        out[k] = Element(e.v_tau_mps - slot.q_m * e.omega_radps, e.v_nu_mps, e.omega_radps, dt_s)
    return out


# ----------------------------------------------------------------------------------------------
# Settings and result
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FollowerSettings:
    """Follower MPC settings (defaults: metre-scale formations of 4.34 kg quadrotors).

    Attributes
    ----------
    n_elements : int
        Horizon ``N`` (thesis: 3, 5, 10).
    dt_s : float
        Duration of every element, s.
    samples_per_element : int
        Constraint/objective samples per element (element start included), plus the horizon end.
    n_object_slots : int
        Objects (boxes, vehicles) considered per element in the NLP: the nearest ones.
    radius_m : float
        This vehicle's radius, m (eq. 6.3).
    neighbour_radius_m : float
        Radius assumed for other vehicles, m.
    r_a_m : float
        Hard minimum clearance, m (surface to surface).
    r_s_m : float
        Safety radius where the obstacle penalty starts, m (> r_a).
    r_fd_max_m : float
        Slot region radius, m: max distance from the slot along the horizon.
    fd_relax_m : float
        When starting outside the slot region, the bound becomes the current deviation + this, m.
    v_tau_max_mps, v_nu_max_mps, omega_max_radps : float
        Control bounds (v_tau in [0, max]).
    limits : TransitionLimits
        Ramp model of the trajectories (acceleration/tilt); also bounds ``|v_tau * omega|``.
    neighbour_speed_max_mps : float
        Used for the sample-gap margin against moving vehicles, m/s.
    w_obstacle, w_fd_mean, w_fd_max, w_fd_xy, w_fd_z, w_omega, w_control : float
        Objective weights (thesis 6.3.1).
    eps_m : float
        Smoothing of norms/abs/max (1-3 cm, docs/MPC.md).
    max_iter : int
        Solver iteration cap (0 forces a fallback; used in tests).
    time_budget_s : float
        Soft budget: a re-solve for refilled object slots is skipped when the first solve used it up.
    mu_init, tol : float
        fatrop barrier start and tolerance.
    check_samples_per_element : int
        Density of the independent feasibility check.
    interp_margin_m : float
        Margin for the cubic-Hermite interpolation of the interior samples, m.
    tracking_margin_m : float
        Added to r_a in the NLP against every object (not in the independent check, which keeps
        min(r_a, r_now)): room for the vehicles' tracking error, m (README "Clearance under load").
    compiled : str
        A ``CompileMode`` for the loader of compiled NLP functions (``companion.onboard.codecache``):
        ``"auto"`` (load, or build in the background for the next process), ``"cached"`` (load only),
        ``"wait"`` (build now), ``"off"``. The core only carries it; the loader applies it.
    jit : bool
        Compile the NLP's functions with CasADi's ``jit`` in this process when the problem is built (a
        compile in every process; ``compiled`` reuses one across processes). Takes precedence over
        ``compiled``.
    """

    n_elements: int = 10
    dt_s: float = 0.5
    samples_per_element: int = 4
    n_object_slots: int = 3
    radius_m: float = 0.3
    neighbour_radius_m: float = 0.3
    r_a_m: float = 0.2
    r_s_m: float = 0.8
    r_fd_max_m: float = 2.0
    fd_relax_m: float = 0.5
    v_tau_max_mps: float = 1.5
    v_nu_max_mps: float = 0.8
    omega_max_radps: float = 1.2
    limits: TransitionLimits = TransitionLimits()
    neighbour_speed_max_mps: float = 1.5
    w_obstacle: float = 1.0
    w_fd_mean: float = 1.0
    w_fd_max: float = 0.5
    w_fd_xy: float = 0.5
    w_fd_z: float = 0.5
    w_omega: float = 0.05
    w_control: float = 0.1
    eps_m: float = 0.02
    max_iter: int = 60
    time_budget_s: float = 0.1
    mu_init: float = 1e-4
    tol: float = 1e-4
    check_samples_per_element: int = 10
    interp_margin_m: float = 0.02
    tracking_margin_m: float = 0.0
    jit: bool = False
    compiled: str = "auto"

    def __post_init__(self):
        problems = []
        if self.compiled not in {m.value for m in CompileMode}:
            problems.append(f"compiled must be one of {[m.value for m in CompileMode]}")
        if self.n_elements < 1:
            problems.append("n_elements must be >= 1")
        if not self.dt_s > 0:
            problems.append("dt_s must be > 0")
        if self.samples_per_element < 1 or self.n_object_slots < 1:
            problems.append("samples_per_element and n_object_slots must be >= 1")
        if not (0 <= self.r_a_m < self.r_s_m):
            problems.append("need 0 <= r_a_m < r_s_m")
        if self.omega_max_radps * self.dt_s > 1.5:
            problems.append("omega_max_radps * dt_s must be <= 1.5 rad (series accuracy of the element map)")
        if min(self.v_tau_max_mps, self.v_nu_max_mps, self.omega_max_radps, self.r_fd_max_m) <= 0:
            problems.append("limits and r_fd_max_m must be > 0")
        if self.max_iter < 0:
            problems.append("max_iter must be >= 0")
        if not (self.tracking_margin_m >= 0 and self.r_a_m + self.tracking_margin_m < self.r_s_m):
            problems.append("need tracking_margin_m >= 0 and r_a_m + tracking_margin_m < r_s_m")
        if problems:
            raise ValueError("FollowerSettings: " + "; ".join(problems))

    @property
    def sample_gap_s(self) -> float:
        return self.dt_s / self.samples_per_element

    @property
    def static_margin_m(self) -> float:
        """Tightening against static objects: own max speed * half a sample gap + smoothing + the tracking
        margin, m."""
        v = math.hypot(self.v_tau_max_mps, self.v_nu_max_mps)
        return 0.5 * v * self.sample_gap_s + self.eps_m + self.interp_margin_m + self.tracking_margin_m

    @property
    def moving_margin_m(self) -> float:
        """Tightening against moving vehicles (relative speed; plus the tracking margin), m."""
        v = math.hypot(self.v_tau_max_mps, self.v_nu_max_mps) + self.neighbour_speed_max_mps
        return 0.5 * v * self.sample_gap_s + self.eps_m + self.interp_margin_m + self.tracking_margin_m


@dataclass(frozen=True)
class FollowerResult:
    """One follower solve.

    Attributes
    ----------
    status : SolveStatus
    trajectory : Trajectory
        The plan to fly (from ``t_s``): the solution, or the fallback.
    elements : tuple of Element
    solve_time_s : float
        Wall time of the whole ``solve`` call (instrumentation only), s.
    iterations : int
        Solver iterations (summed over a re-solve).
    objective : float
        NLP objective of the returned solution (nan for fallbacks).
    min_clearance_m : float
        Exact minimum clearance of the returned plan at the check samples, m.
    message : str
    t_s : float
        Time of the solve, s.
    """

    status: SolveStatus
    trajectory: Trajectory
    elements: tuple
    solve_time_s: float
    iterations: int
    objective: float
    min_clearance_m: float
    message: str
    t_s: float = 0.0


# ----------------------------------------------------------------------------------------------
# Objects the follower must keep clear of
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Objects:
    """All objects of one solve, evaluated at given times: centres [n_obj, n_t, 3], half, radius."""

    centres: np.ndarray
    half: np.ndarray
    radius: np.ndarray
    moving: np.ndarray
    vehicle: np.ndarray | None = None   # bool [n_obj]: a vehicle (or a lost vehicle's region), not a box

    @property
    def stopped_vehicle(self) -> np.ndarray:
        """bool [n_obj]: stopped vehicles and lost vehicles' regions (ranked first for the object slots)."""
        if self.vehicle is None:
            return ~self.moving & np.all(self.half == 0.0, axis=1)
        return self.vehicle & ~self.moving

    def clearance(self, pos: np.ndarray) -> np.ndarray:
        """Exact clearances ``[n_obj, n_t]`` of positions ``pos [n_t, 3]`` (surface to surface), m."""
        if self.centres.shape[0] == 0:
            return np.full((0, pos.shape[0]), np.inf)
        d = np.abs(pos[None, :, :] - self.centres) - self.half[:, None, :]
        m = np.maximum(d, 0.0)
        outside = np.sqrt(np.add.reduce(m * m, axis=-1))   # np.linalg.norm(m, axis=-1), without its overhead
        inside = np.minimum(d.max(axis=-1), 0.0)
        return outside + inside - self.radius[:, None]


@dataclass(frozen=True)
class _BoxTable:
    """Boxes as arrays (built once per follower): centres, half extents and the moving ones."""

    boxes: tuple
    centre: np.ndarray    # [n, 3]
    half: np.ndarray      # [n, 3]
    moving: tuple         # indices of moving boxes

    @staticmethod
    def of(boxes: Sequence[Box]) -> "_BoxTable":
        boxes = tuple(boxes)
        return _BoxTable(boxes, np.array([b.center for b in boxes], float).reshape(-1, 3),
                         np.array([b.half_extent for b in boxes], float).reshape(-1, 3),
                         tuple(i for i, b in enumerate(boxes) if getattr(b, "moving", False)))


def _objects_at(ts: np.ndarray, boxes, neighbours: Sequence[Trajectory],
                stopped: Sequence[np.ndarray], s: FollowerSettings, regions: Sequence[Box] = ()) -> _Objects:
    """Every object of one solve at the times ``ts``: boxes (moving ones at their predicted centres),
    neighbours at their predicted positions, stopped vehicles, lost vehicles' regions (in that order).

    ``boxes`` is a sequence of ``Box`` or a ``_BoxTable`` of them (the same, without rebuilding arrays).
    """
    ts = np.asarray(ts, float)
    n_t = len(ts)
    table = boxes if isinstance(boxes, _BoxTable) else _BoxTable.of(boxes)
    n_b, n_v, n_s, n_r = len(table.boxes), len(neighbours), len(stopped), len(regions)
    n = n_b + n_v + n_s + n_r
    if n == 0:
        return _Objects(np.zeros((0, n_t, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool), np.zeros(0, bool))
    cen = np.empty((n, n_t, 3))
    half = np.zeros((n, 3))
    rad = np.full(n, s.radius_m + s.neighbour_radius_m)
    rad[:n_b] = s.radius_m
    mov = np.zeros(n, bool)
    veh = np.ones(n, bool)
    veh[:n_b] = False
    cen[:n_b] = table.centre[:, None, :]
    half[:n_b] = table.half
    for i in table.moving:   # a moving box at its predicted positions at the same times (like a neighbour)
        cen[i] = table.boxes[i].centers_at(ts)
        mov[i] = True
    plan_pos: dict = {}   # id(plan) -> its positions at ts: a peer's plan and its downwash columns share them

    def positions(tr):
        if id(tr) not in plan_pos:
            plan_pos[id(tr)] = (tr, tr.positions_many(ts))
        return plan_pos[id(tr)][1]

    for i, tr in enumerate(neighbours, n_b):
        cen[i] = positions(tr)
        mov[i] = True
    for i, q in enumerate(stopped, n_b + n_v):
        cen[i] = np.asarray(q, float).reshape(3)
    for i, b in enumerate(regions, n_b + n_v + n_s):   # a lost vehicle's region: both radii added
        moving = bool(getattr(b, "moving", False))      # a moving vehicle's downwash column
        if moving and getattr(b, "plan", None) is not None and hasattr(b, "centers_from"):
            cen[i] = b.centers_from(positions(b.plan))   # a column following a plan (formation.FollowingBox)
        else:
            cen[i] = b.centers_at(ts) if moving else b.center
        half[i] = b.half_extent
        mov[i] = moving
        veh[i] = not b.name.startswith("downwash")      # a downwash column is ranked like a box
    return _Objects(cen, half, rad, mov, veh)


# ----------------------------------------------------------------------------------------------
# The NLP (CasADi), built once per settings
# ----------------------------------------------------------------------------------------------
def _series_e1_e2(ca, x):
    """Real/imaginary parts of E1(x), E2(x) (see ``companion.core.elements``) as Horner polynomials.

    ``E1 = sum (ix)^n/(n+1)!``, ``E2 = sum (ix)^n/(n!(n+2))`` up to n = 11: error < 1e-7 at |x| = 1.5,
    smooth and branch-free at x = 0 (the closed forms divide by x).
    """
    y = x * x
    terms = 6

    def horner(coefs):
        acc = coefs[-1]
        for c in reversed(coefs[:-1]):
            acc = c + y * acc
        return acc

    e1r = horner([(-1) ** m / math.factorial(2 * m + 1) for m in range(terms)])
    e1i = x * horner([(-1) ** m / math.factorial(2 * m + 2) for m in range(terms)])
    e2r = horner([(-1) ** m / (math.factorial(2 * m) * (2 * m + 2)) for m in range(terms)])
    e2i = x * horner([(-1) ** m / (math.factorial(2 * m + 1) * (2 * m + 3)) for m in range(terms)])
    return e1r, e1i, e2r, e2i


def _displacement(ca, psi, v0, a, om, tau):
    """Horizontal displacement (north, east) of a constant-omega, linear-speed piece."""
    e1r, e1i, e2r, e2i = _series_e1_e2(ca, om * tau)
    re = v0 * tau * e1r + a * tau * tau * e2r
    im = v0 * tau * e1i + a * tau * tau * e2i
    c, s = ca.cos(psi), ca.sin(psi)
    return c * re - s * im, s * re + c * im


@dataclass
class _Problem:
    """Built NLP: solver, functions for the baseline, layout of variables and parameters."""

    solver: object
    nlp_f: object
    nlp_g: object
    n_x: int
    n_g: int
    n_p: int
    lbg: np.ndarray
    ubg: np.ndarray
    x_index: list          # per stage: slice of the state in the decision vector
    u_index: list          # per stage: slice of the control
    p_layout: dict
    build_time_s: float
    f_fun: object = None
    sample_pos_fun: object = None
    g_kind: np.ndarray = None   # per constraint: "gap", "x0", "lift", "dv", "pen", "fd"
    lift_x: np.ndarray = None   # decision indices of the lifted sample positions (order of the "lift" rows)
    compiled: bool = False      # the solver runs compiled functions from the on-disk cache
    library: str | None = None  # that shared object
    g_eval: object = None       # the constraint function to evaluate numerically: the compiled one if any


class _InPlace:
    """A CasADi function evaluated in place on numpy arrays (``Function.buffer``).

    Calling a CasADi function from Python converts every argument to a ``DM`` and every result back,
    ~0.2 ms a call for the follower's vectors; a buffer evaluates on fixed numpy arrays instead. One per
    ``FollowerMPC`` (a buffer holds its own solver memory, so followers in different threads do not
    share one). ``__call__`` returns the result arrays themselves: copy what must outlive the next call.
    """

    def __init__(self, fn):
        self._buf, self._eval = fn.buffer()
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *args) -> list:
        for dst, a in zip(self.args, args):
            dst[:] = a
        self._eval()
        return self.res

    def stats(self) -> dict:
        """The statistics of the last evaluation (``Function.stats`` of this buffer's memory)."""
        return self._buf.stats()


_CACHE: dict = {}


def _build(s: FollowerSettings, solver_name: str = "fatrop", compiled: CompiledFunctions | None = None) -> _Problem:
    import casadi as ca

    t_build = time.perf_counter()
    N, S, M, dt = s.n_elements, s.samples_per_element, s.n_object_slots, s.dt_s
    eps = s.eps_m
    a_t, a_n = s.limits.a_tau_max_mps2, s.limits.a_vert_max_mps2
    a_lat = s.limits.a_horizontal_max_mps2
    delta = 0.25 * (s.r_s_m - s.r_a_m)

    def sp(x):  # smooth positive part
        return 0.5 * (x + ca.sqrt(x * x + eps * eps))

    def sabs(x):
        return ca.sqrt(x * x + eps * eps) - eps

    def pen(r):
        return (sp(s.r_s_m - r) / (delta + sp(r - s.r_a_m))) ** 2

    def clearance(p, c, h, rad):
        diff = p - c
        d = (ca.sqrt(diff * diff + eps * eps) - eps) - h
        pos = 0.5 * (d + ca.sqrt(d * d + eps * eps))
        return ca.sqrt(ca.sumsqr(pos) + eps * eps) - eps - rad

    # parameters
    P_x0 = ca.SX.sym("x0", 6)
    P_tgt = [ca.SX.sym(f"tgt{k}", 3, S) for k in range(N)] + [ca.SX.sym("tgtN", 3, 1)]
    P_seed = [ca.SX.sym(f"seed{k}", 3) for k in range(N)]
    P_obj_c = [ca.SX.sym(f"oc{k}", 3 * S, M) for k in range(N)] + [ca.SX.sym("ocN", 3, M)]
    P_obj_h = [ca.SX.sym(f"oh{k}", 3, M) for k in range(N + 1)]
    P_obj_r = [ca.SX.sym(f"or{k}", 1, M) for k in range(N + 1)]
    p_parts = [P_x0] + [ca.vec(v) for v in P_tgt] + P_seed + [ca.vec(v) for v in P_obj_c] \
        + [ca.vec(v) for v in P_obj_h] + [ca.vec(v) for v in P_obj_r]
    P = ca.vertcat(*p_parts)
    layout, off = {}, 0
    names = ["x0"] + [f"tgt{k}" for k in range(N + 1)] + [f"seed{k}" for k in range(N)] \
        + [f"oc{k}" for k in range(N + 1)] + [f"oh{k}" for k in range(N + 1)] + [f"or{k}" for k in range(N + 1)]
    for nm, part in zip(names, p_parts):
        layout[nm] = (off, part.numel())
        off += part.numel()

    X = [ca.SX.sym(f"x{k}", _NX) for k in range(N + 1)]
    lift = _LIFT_SAMPLES
    nu = _NC + (3 * (S - 1) if lift else 0)  # controls (+ lifted interior sample positions)
    U = [ca.SX.sym(f"u{k}", nu) for k in range(N)]
    w, x_index, u_index = [], [], []
    pos_w = 0
    for k in range(N + 1):
        w.append(X[k]); x_index.append(slice(pos_w, pos_w + _NX)); pos_w += _NX
        if k < N:
            w.append(U[k]); u_index.append(slice(pos_w, pos_w + nu)); pos_w += nu
    W = ca.vertcat(*w)

    g, lbg, ubg, eq, kind = [], [], [], [], []

    def add(expr, lo, hi, is_eq=False, what="dv"):
        n = expr.numel()
        g.append(expr); lbg.extend([lo] * n); ubg.extend([hi] * n); eq.extend([is_eq] * n)
        kind.extend([what] * n)

    n_samples = N * S  # samples with deviation terms (stage-0 start excluded, horizon end included)
    J = 0
    sample_pos = []
    for k in range(N):
        xk, uk = X[k], U[k]
        pn, pe, pd, psi, vt_in, vn_in, m_o, m_fd = (xk[i] for i in range(_NX))
        vt, vn, om = uk[0], uk[1], uk[2]
        dvt, dvn = vt - vt_in, vn - vn_in
        # ramp duration: smooth max of |dv|/a (exact model up to ~1e-4 m); >= ~eps/a > 0
        t1 = sabs(dvt) / a_t + 0.5 * eps / a_t
        t2 = sabs(dvn) / a_n + 0.5 * eps / a_n
        tr = 0.5 * (t1 + t2 + ca.sqrt((t1 - t2) ** 2 + (0.1 * eps) ** 2))
        at_, an_ = dvt / tr, dvn / tr

        # element end in closed form: ramp of length tr, then cruise (tr <= dt by the constraint below)
        dn1, de1 = _displacement(ca, psi, vt_in, at_, om, tr)
        dn2, de2 = _displacement(ca, psi + om * tr, vt, 0, om, dt - tr)
        dz = -(vn_in * tr + 0.5 * an_ * tr * tr + vn * (dt - tr))
        p_end = ca.vertcat(pn + dn1 + dn2, pe + de1 + de2, pd + dz)
        v_start = ca.vertcat(vt_in * ca.cos(psi), vt_in * ca.sin(psi), -vn_in)
        v_end = ca.vertcat(vt * ca.cos(psi + om * dt), vt * ca.sin(psi + om * dt), -vn)

        def hermite(tau):
            # interior samples: cubic Hermite between the exact end points and velocities (cheap
            # derivatives; its error against the ramp/arc model is covered by interp_margin_m)
            r = tau / dt
            h00, h10 = 2 * r ** 3 - 3 * r ** 2 + 1, r ** 3 - 2 * r ** 2 + r
            h01, h11 = -2 * r ** 3 + 3 * r ** 2, r ** 3 - r ** 2
            return h00 * xk[:3] + h10 * dt * v_start + h01 * p_end + h11 * dt * v_end

        # -- gap-closing constraint first (fatrop structure): x_{k+1} - F(x_k, u_k) = 0
        F = ca.vertcat(p_end, psi + om * dt, vt, vn, m_o, m_fd)
        add(X[k + 1] - F, 0.0, 0.0, True, "gap")
        # -- path constraints of stage k
        if k == 0:
            add(xk[:6] - P_x0, 0.0, 0.0, True, "x0")
        # lifted sample positions: the obstacle terms then only differentiate w.r.t. 3 variables
        for j in range(1, S if lift else 1):
            add(uk[_NC + 3 * (j - 1):_NC + 3 * j] - hermite(j * dt / S), 0.0, 0.0, True, "lift")
        lim_t, lim_n = 0.98 * a_t * dt, 0.98 * a_n * dt
        add(dvt, -lim_t, lim_t)
        add(dvn, -lim_n, lim_n)
        add(vt * om, -a_lat, a_lat)
        for j in range(S):
            if k == 0 and j == 0:
                continue  # the current position is fixed: nothing to decide there
            tau = j * dt / S
            p = xk[:3] if j == 0 else (uk[_NC + 3 * (j - 1):_NC + 3 * j] if lift else hermite(tau))
            sample_pos.append(p)
            for o in range(M):
                c = P_obj_c[k][3 * j:3 * j + 3, o]
                r = clearance(p, c, P_obj_h[k][:, o], P_obj_r[k][0, o])
                add(pen(r) - m_o, -ca.inf, 0.0, what="pen")
            dv = p - P_tgt[k][:, j]
            dist = ca.sqrt(ca.sumsqr(dv) + eps * eps) - eps
            add(dist - m_fd, -ca.inf, 0.0, what="fd")
            dxy = ca.sqrt(dv[0] ** 2 + dv[1] ** 2 + eps * eps) - eps
            J += (s.w_fd_mean * dist + s.w_fd_xy * dxy + s.w_fd_z * sabs(dv[2])) / n_samples
        J += s.w_omega * sabs(om)
        J += s.w_control * ca.sumsqr(uk[:_NC] - P_seed[k])
        if k == 0:
            J += s.w_obstacle * m_o + s.w_fd_max * m_fd
    # terminal stage
    xN = X[N]
    pN = xN[:3]
    sample_pos.append(pN)
    for o in range(M):
        r = clearance(pN, P_obj_c[N][:, o], P_obj_h[N][:, o], P_obj_r[N][0, o])
        add(pen(r) - xN[6], -ca.inf, 0.0, what="pen")
    dv = pN - P_tgt[N]
    dist = ca.sqrt(ca.sumsqr(dv) + eps * eps) - eps
    add(dist - xN[7], -ca.inf, 0.0, what="fd")
    dxy = ca.sqrt(dv[0] ** 2 + dv[1] ** 2 + eps * eps) - eps
    J += (s.w_fd_mean * dist + s.w_fd_xy * dxy + s.w_fd_z * sabs(dv[2])) / n_samples

    G = ca.vertcat(*g)
    nlp = {"x": W, "p": P, "f": J, "g": G}
    opts = {"print_time": False}
    if s.jit:
        opts.update({"jit": True, "compiler": "shell", "jit_cleanup": True,
                     "jit_options": {"flags": ["-O1"], "verbose": False}})
    if solver_name == "fatrop":
        opts.update({"structure_detection": "auto", "equality": eq, "expand": True,
                     "fatrop": {"print_level": 0, "mu_init": s.mu_init, "tol": s.tol,
                                "max_iter": int(s.max_iter)}})
    elif solver_name == "ipopt":
        opts.update({"ipopt": {"print_level": 0, "sb": "yes", "tol": s.tol, "mu_init": s.mu_init,
                               "max_iter": int(s.max_iter)}})
    f_fun = ca.Function("f", [W, P], [J])
    g_fun = ca.Function("g", [W, P], [G])
    spf = ca.Function("sample_pos", [W], [ca.horzcat(*sample_pos).T])
    library = None
    if solver_name == "fatrop" and not s.jit and compiled is not None:
        # compiled functions from the caller's loader: the structure identifies them (the fatrop options
        # apply when the object is loaded, they are not part of it)
        structural = {k: v for k, v in opts.items() if k != "fatrop"}
        structure = (f_fun.serialize(), g_fun.serialize(), repr(sorted(structural.items())))
        try:
            library = compiled("follower", structure, lambda: ca.nlpsol("follower", solver_name, nlp, opts))
        except Exception as exc:  # noqa: BLE001 - a loader must not take the planner down
            log.warning("compiled follower NLP unavailable (%s): interpreted", exc)
            library = None
    solver = None
    if library is not None:
        try:
            solver = ca.nlpsol("follower", solver_name, str(library), {**opts, "expand": False})
        except Exception as exc:  # noqa: BLE001 - a damaged cache file: interpreted
            log.warning("compiled follower NLP %s could not be loaded (%s): interpreted", library, exc)
            library = None
    if solver is None:
        solver = ca.nlpsol("follower", solver_name, nlp, opts)
    build = time.perf_counter() - t_build
    log.info("follower NLP built: N=%d, %d variables, %d constraints, %.2f s, %s", N, W.numel(), G.numel(), build,
             f"compiled ({library})" if library is not None else ("jit" if s.jit else "interpreted"))
    lift_x = np.array([ui.start + _NC + i for ui in u_index for i in range(nu - _NC)], int)
    g_eval = g_fun
    if library is not None:
        try:  # the same expression compiled (the library holds the solver's nlp_g(x, p) -> g)
            g_eval = ca.external("nlp_g", str(library))
        except Exception as exc:  # noqa: BLE001 - interpreted then
            log.warning("compiled nlp_g of %s could not be loaded (%s): interpreted", library, exc)
    return _Problem(solver, f_fun, g_fun, W.numel(), G.numel(), P.numel(), np.array(lbg), np.array(ubg),
                    x_index, u_index, layout, build, f_fun, spf, np.array(kind), lift_x,
                    library is not None, str(library) if library is not None else None, g_eval)


def get_problem(s: FollowerSettings, solver_name: str = "fatrop",
                compiled: CompiledFunctions | None = None) -> _Problem:
    """The built NLP for these settings (cached: built once per process, settings and loader).

    ``compiled``: the loader of compiled functions (``CompiledFunctions``), or None for interpreted ones.
    """
    key = (s, solver_name, _LIFT_SAMPLES, compiled)
    if key not in _CACHE:
        _CACHE[key] = _build(s, solver_name, compiled)
    return _CACHE[key]


# ----------------------------------------------------------------------------------------------
# The controller
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Instance:
    """Everything numeric one NLP solve needs (also reused by the SLSQP baseline)."""

    p: np.ndarray
    w0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    slots: np.ndarray   # chosen object indices per stage [N + 1, M]


class FollowerMPC:
    """Follower formation MPC (thesis ch. 6).

    Parameters
    ----------
    settings : FollowerSettings
    slot : Slot
        This follower's slot.
    obstacles : sequence of Box
        Static obstacles this follower knows (NED).
    solver_name : str
        ``"fatrop"`` (default) or ``"ipopt"`` (for comparisons).
    compiled : CompiledFunctions or None
        Loader of the compiled NLP functions (``companion.onboard.codecache.loader``); None: interpreted.
    """

    @property
    def obstacles(self) -> tuple:
        """The static and moving boxes this follower knows; setting them (e.g. re-timed into vehicle time)
        rebuilds their array table."""
        return self._obstacles

    @obstacles.setter
    def obstacles(self, boxes: Sequence[Box]) -> None:
        self._obstacles = tuple(boxes)
        self._box_table = _BoxTable.of(self._obstacles)

    def __init__(self, settings: FollowerSettings, slot: Slot, obstacles: Sequence[Box] = (),
                 solver_name: str = "fatrop", compiled: CompiledFunctions | None = None):
        self.settings = settings
        self.slot = slot
        self.obstacles = obstacles
        self.solver_name = solver_name
        self.problem = get_problem(settings, solver_name, compiled)
        self.last_instances: list = []  # NLP instances of the last solve (for baselines/diagnostics)
        self._seed_memo = None
        self._slot_memo = None
        self._traj_memo: dict = {}
        self._ix: dict | None = None
        self._solver_call: _InPlace | None = None   # built on first use (see ``_InPlace``)
        self._g_call: _InPlace | None = None

    # -- times ---------------------------------------------------------------------------------
    def _sample_times(self, t_s: float) -> np.ndarray:
        """Absolute times of the NLP samples per stage: [N + 1, S] (terminal row: only column 0)."""
        s = self.settings
        k = np.arange(s.n_elements + 1)[:, None]
        j = np.arange(s.samples_per_element)[None, :]
        return t_s + k * s.dt_s + j * s.sample_gap_s

    # -- per-solve memos (several steps of one solve need the same leader-derived data) ----------
    def _seed(self, leader_plan, t_s) -> list[Element]:
        key = (leader_plan, float(t_s))
        if self._seed_memo is None or self._seed_memo[0][0] is not leader_plan or self._seed_memo[0][1] != key[1]:
            s = self.settings
            self._seed_memo = (key, seed_elements(leader_plan, self.slot, t_s, s.n_elements, s.dt_s))
        return list(self._seed_memo[1])

    def _slot_positions(self, leader_plan, ts) -> np.ndarray:
        ts = np.asarray(ts, float)
        m = self._slot_memo
        if m is None or m[0] is not leader_plan or m[1].shape != ts.shape or not np.array_equal(m[1], ts):
            self._slot_memo = m = (leader_plan, ts.copy(), slot_positions(leader_plan, self.slot, ts))
        return m[2].copy()

    # -- warm start ------------------------------------------------------------------------------
    def _initial_elements(self, t_s, leader_plan, previous) -> list[Element]:
        s = self.settings
        seed = self._seed(leader_plan, t_s)
        if previous is None or not previous.status.usable or previous.status is SolveStatus.FALLBACK:
            return seed
        shift = int(round((t_s - previous.trajectory.t0_s) / s.dt_s))
        prev = list(previous.elements)[max(shift, 0):]
        if not prev or shift < 0:
            return seed
        els = [Element(e.v_tau_mps, e.v_nu_mps, e.omega_radps, s.dt_s) for e in prev[:s.n_elements]]
        return els + seed[len(els):]

    def _clip(self, e: Element) -> Element:
        s = self.settings
        return Element(min(max(float(e.v_tau_mps), 0.0), s.v_tau_max_mps),
                       min(max(float(e.v_nu_mps), -s.v_nu_max_mps), s.v_nu_max_mps),
                       min(max(float(e.omega_radps), -s.omega_max_radps), s.omega_max_radps), s.dt_s)

    # -- instance --------------------------------------------------------------------------------
    def _layout(self) -> dict:
        """Index arrays of the parameter and decision vectors (once per follower).

        The NLP's parameters are laid out per kind, stage after stage (``_build``): ``x0``, the slot
        targets of every sample, the seed controls, the object centres, half extents and radii. Each kind
        is one contiguous block, so an instance fills it with one vectorised assignment.
        """
        if self._ix is not None:
            return self._ix
        s, pr = self.settings, self.problem
        N = s.n_elements
        lay = pr.p_layout

        def block(prefix, n):
            start = lay[f"{prefix}0"][0]
            size = 0
            for k in range(n):
                o, m = lay[f"{prefix}{k}"]
                assert o == start + size, f"parameter block {prefix} is not contiguous"
                size += m
            return slice(start, start + size)

        xs = np.array([xi.start for xi in pr.x_index], int)
        us = np.array([ui.start for ui in pr.u_index], int)
        lbx = np.full(pr.n_x, -np.inf)
        ubx = np.full(pr.n_x, np.inf)
        lbx[xs + 6] = 0.0
        lbx[xs + 7] = 0.0
        lbx[us[:, None] + np.arange(_NC)] = [0.0, -s.v_nu_max_mps, -s.omega_max_radps]
        ubx[us[:, None] + np.arange(_NC)] = [s.v_tau_max_mps, s.v_nu_max_mps, s.omega_max_radps]
        o, m = lay["x0"]
        self._ix = {"x0": slice(o, o + m), "tgt": block("tgt", N + 1), "seed": block("seed", N),
                    "oc": block("oc", N + 1), "oh": block("oh", N + 1), "or": block("or", N + 1),
                    "xs": xs, "us": us, "lbx": lbx, "ubx": ubx,
                    # the constraint rows and epigraph variables _consistent_guess adjusts
                    "g_lift": pr.g_kind == "lift", "g_pen": pr.g_kind == "pen", "g_fd": pr.g_kind == "fd",
                    "x_pen": xs + 6, "x_fd": xs + 7,
                    "nlift": (pr.u_index[0].stop - pr.u_index[0].start - _NC) if N else 0}
        return self._ix

    def _instance(self, t_s, state, leader_plan, objs_fn, guess: list[Element], slots=None,
                  w_guess=None, bend=True, pos_guess=None, tgt=None) -> _Instance:
        s, pr = self.settings, self.problem
        N, S = s.n_elements, s.samples_per_element
        ts = self._sample_times(t_s)
        v0t = min(max(float(state.v_tau_mps), -s.v_tau_max_mps), s.v_tau_max_mps)
        v0n = min(max(float(state.v_nu_mps), -s.v_nu_max_mps), s.v_nu_max_mps)
        x0 = np.array([*state.pos_ned_m, state.yaw_rad, v0t, v0n])
        guess = [self._clip(e) for e in guess]
        flat_t = np.concatenate([ts[:N].ravel(), ts[N, :1]])
        objs = objs_fn(flat_t)
        g_traj = g_samples = None
        if w_guess is None or slots is None:  # (a refill re-solve has both: no guess to roll out)
            g_traj = Trajectory(t_s, state.pos_ned_m, state.yaw_rad, guess, v0t, v0n, s.limits)
            if w_guess is None and slots is None and bend:
                guess, g_traj = self._break_symmetry(t_s, state, guess, g_traj, objs, flat_t, v0t, v0n,
                                                     leader_plan)
            g_samples = g_traj.sample_many(flat_t)  # element starts are every S-th sample
        # -- choose the nearest objects per stage (from the guess, or given)
        g_clr = None if g_samples is None else objs.clearance(g_samples[0])   # exact clearances of the guess
        if slots is None:
            slots = self._nearest(objs, g_samples[0], g_clr)
        ix = self._layout()
        tgt = self._slot_positions(leader_plan, flat_t) if tgt is None else np.asarray(tgt, float)
        seed = self._seed(leader_plan, t_s)
        # -- parameters, assembled by blocks (the layout is contiguous per kind: see ``_layout``)
        p = np.empty(pr.n_p)
        p[ix["x0"]] = x0
        p[ix["tgt"]] = tgt.ravel()
        p[ix["seed"]] = np.array([(e.v_tau_mps, e.v_nu_mps, e.omega_radps) for e in seed[:N]], float).ravel()
        n_obj = objs.centres.shape[0]
        sl = np.asarray(slots, int)
        sl = np.where((sl < 0) | (sl >= n_obj), n_obj, sl)   # an empty slot: a far, point-like object
        cen = np.concatenate([objs.centres, np.full((1,) + objs.centres.shape[1:], _FAR_M)])
        stage = cen[:, :N * S].reshape(n_obj + 1, N, S, 3)
        oc_body = stage[sl[:N], np.arange(N)[:, None]]   # [N, M, S, 3]: per stage, per slot, its samples
        p[ix["oc"]] = np.concatenate([oc_body.ravel(), cen[sl[N], N * S].ravel()])
        half = np.concatenate([objs.half, np.zeros((1, 3))])
        p[ix["oh"]] = half[sl].ravel()
        rad = np.concatenate([objs.radius + np.where(objs.moving, s.moving_margin_m, s.static_margin_m), [0.0]])
        p[ix["or"]] = rad[sl].ravel()
        # -- bounds
        lbx, ubx = ix["lbx"].copy(), ix["ubx"].copy()
        r_now = self._r_now(objs, state)
        # near (or inside) an object: do not get worse than now; no floor, so that the NLP asks for what the
        # independent check accepts (``required_clearance``: min(r_a, r_now), or no deeper than braking at
        # once into an object it is already closer than r_a to) however deep the start is
        r_need = s.r_a_m + s.static_margin_m
        r_bound = r_need if r_now >= r_need + s.moving_margin_m else min(r_need, r_now - s.moving_margin_m)
        pen_max = float(self._pen(r_bound))
        d_now = float(np.linalg.norm(np.asarray(state.pos_ned_m) - tgt[0]))
        fd_bound = max(s.r_fd_max_m, d_now + s.fd_relax_m)
        xs, us = ix["xs"], ix["us"]
        ubx[xs + 6] = pen_max
        ubx[xs + 7] = fd_bound
        # -- initial guess: rolled-out states of the guess elements
        if w_guess is None:
            w0 = np.zeros(pr.n_x)
            g_pos_all, yaw = g_samples[0], g_samples[3][::S]
            clr = g_clr
            if pos_guess is not None:  # positions given (a detour): the states start there
                g_pos_all = np.asarray(pos_guess, float)
                clr = objs.clearance(g_pos_all)
            pos = g_pos_all[::S]
            pen0 = min(float(np.max(self._pen(clr), initial=0.0)), pen_max) if clr.size else 0.0
            dev0 = min(float(np.max(np.linalg.norm(g_pos_all - tgt, axis=1))), fd_bound)
            ctl = np.array([(e.v_tau_mps, e.v_nu_mps, e.omega_radps) for e in guess[:N]], float)
            prev_v = np.concatenate([[[v0t, v0n]], ctl[:, :2]])
            w0[xs[:, None] + np.arange(3)] = pos[:N + 1]
            w0[xs + 3] = yaw[:N + 1]
            w0[xs[:, None] + np.arange(4, 6)] = prev_v
            w0[xs + 6] = pen0
            w0[xs + 7] = dev0
            w0[us[:, None] + np.arange(_NC)] = ctl
            if ix["nlift"]:
                w0[us[:, None] + _NC + np.arange(ix["nlift"])] = \
                    g_pos_all[:N * S].reshape(N, S, 3)[:, 1:, :].reshape(N, -1)
        else:
            w0 = np.clip(w_guess, lbx, ubx)
        w0 = self._consistent_guess(w0, p, lbx, ubx)
        return _Instance(p, w0, lbx, ubx, pr.lbg, pr.ubg, np.asarray(slots))

    def _consistent_guess(self, w0, p, lbx, ubx) -> np.ndarray:
        """Make the warm start satisfy the constraints it can satisfy by construction.

        The lifted samples are set to the NLP's own interpolation of the guessed states (an exact
        update: the interpolation does not depend on them), and the epigraph variables to the largest
        penalty / slot deviation the NLP itself sees at the guess (its object radii include the sample-
        gap margins, which an estimate from exact distances misses). Without this the interior point
        starts up to several penalty units infeasible and spends 10-40 iterations on short steps.
        """
        pr = self.problem
        ix = self._layout()
        if self._g_call is None:
            self._g_call = _InPlace(pr.g_eval)
        w = np.array(w0, float)
        g = self._g_call(w, p)[0]
        w[pr.lift_x] -= g[ix["g_lift"]]
        g = self._g_call(w, p)[0]
        for col, rows in ((ix["x_pen"], ix["g_pen"]), (ix["x_fd"], ix["g_fd"])):
            need = float(np.max(g[rows] + w[col[0]], initial=0.0))  # constraint rows: value - m
            w[col] = np.clip(need, lbx[col], ubx[col])
        return w

    def _break_symmetry(self, t_s, state, guess, g_traj, objs, flat_t, v0t, v0n, leader_plan):
        """Bend a guess that runs into an object so the solver does not sit on the symmetric saddle.

        An object dead ahead on the guess (e.g. a stopped vehicle on the slot path) makes the straight
        guess a stationary point of the NLP by symmetry: the solver then brakes instead of passing. We
        turn the guess away from the object's side before the closest approach (dead ahead: to the right,
        as the rules of the air do).
        """
        s = self.settings
        if objs.centres.shape[0] == 0:
            return guess, g_traj
        if any(abs(e.omega_radps) > 0.1 * s.omega_max_radps for e in guess[:2]):
            return guess, g_traj  # already turning: keep the warm start
        # detect on the leader-derived seed flown from here (the previous plan may already be braking)
        seed = [self._clip(e) for e in self._seed(leader_plan, t_s)]
        s_traj = g_traj if seed == list(guess) else \
            Trajectory(t_s, state.pos_ned_m, state.yaw_rad, seed, v0t, v0n, s.limits)
        pos = s_traj.positions_many(flat_t)
        clr = objs.clearance(pos)
        o, j = np.unravel_index(np.argmin(clr), clr.shape)
        if clr[o, j] >= s.r_a_m + s.moving_margin_m or j == 0:
            return guess, g_traj
        yaw = s_traj.sample_many([flat_t[j]])[3][0]
        right = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        lateral = float((objs.centres[o, j] - pos[j]) @ right)
        if abs(lateral) > 0.1:
            return guess, g_traj  # not a symmetric blockage: the solver picks the side itself
        guess_in, guess = guess, seed
        turn = 1.0 if abs(lateral) < 0.05 else -math.copysign(1.0, lateral)
        k_close = min(int((flat_t[j] - t_s) // s.dt_s), len(guess) - 1)
        n_turn = max(1, (k_close + 1) // 2)
        om = 0.5 * s.omega_max_radps * turn
        new = [Element(e.v_tau_mps, e.v_nu_mps, om if k < n_turn else (-om if k < 2 * n_turn else e.omega_radps),
                       e.duration_s) for k, e in enumerate(guess)]
        new = [self._clip(e) for e in new]
        b_traj = Trajectory(t_s, state.pos_ned_m, state.yaw_rad, new, v0t, v0n, s.limits)
        # a bend that runs deeper into an object (another one, beside the blockage) than the warm start
        # does is no help: the solver then starts far inside the penalty and spends its iterations there
        if float(objs.clearance(b_traj.positions_many(flat_t)).min()) < \
                float(objs.clearance(g_traj.positions_many(flat_t)).min()):
            return guess_in, g_traj
        return new, b_traj

    # -- detour guesses round a blocking object --------------------------------------------------
    def _detour_elements(self, t_s, state, leader_plan, objs, flat_t, tgt, previous):
        """A way ``(elements, sample positions [N*S + 1, 3])`` round a static object blocking the
        way to the slot, or None.

        Head-on to a box face the clearance has no sideways gradient and the plan that brakes in front
        of it is a stationary point of the NLP (the head-on stall, docs/MPC.md): the solver never finds the way
        round from there. The way the follower wants to go is the line from its position towards the
        slot targets at ``v_tau_max``; if it comes within the clearance of a static object, the samples
        are shifted out of the object (inflated by the clearance) across that line: left, right, over
        or under, whichever is shortest and clear of the other static objects (the side the previous
        plan already took is kept). The shifted points are the warm start's positions (multiple shooting
        lets the guess have gaps) and fix its controls.
        """
        s = self.settings
        static = np.nonzero(~objs.moving)[0]
        if static.size == 0:
            return None
        pos0 = np.asarray(state.pos_ned_m, float)
        tau = flat_t - t_s
        d = tgt - pos0
        dn = np.linalg.norm(d, axis=1)
        reach = s.v_tau_max_mps * 0.8 * tau
        q = pos0 + d * np.minimum(1.0, reach / np.maximum(dn, 1e-9))[:, None]
        # blocked: the straight way would break the clearance itself (passing near is the NLP's job)
        clr = objs.clearance(q)[static]
        blocked = clr < s.r_a_m
        if not blocked.any():
            return None
        o_rows, j_idx = np.nonzero(blocked)
        first = int(j_idx.min())
        o = int(static[o_rows[np.argmin(j_idx)]])
        cols = blocked[np.nonzero(static == o)[0][0]]
        # the object, inflated by the clearance plus a little room
        c = objs.centres[o, 0]
        h = objs.half[o] + objs.radius[o] + s.r_a_m + s.static_margin_m + 0.25
        heading = q[-1] - pos0
        heading[2] = 0.0
        if np.linalg.norm(heading) < 1e-6:
            heading = np.array([math.cos(state.yaw_rad), math.sin(state.yaw_rad), 0.0])
        heading /= np.linalg.norm(heading)
        right = np.array([-heading[1], heading[0], 0.0])
        dirs = {"right": right, "left": -right, "over": np.array([0.0, 0.0, -1.0]),
                "under": np.array([0.0, 0.0, 1.0])}
        # ramp the shift in from the start (0 now, full at the first blocked sample), then hold it
        t_first = max(tau[first], s.dt_s)
        ramp = np.clip(tau / t_first, 0.0, 1.0)[:, None]
        prev_pos = None
        if previous is not None and previous.status.usable:
            prev_pos = previous.trajectory.positions_many(flat_t)
        best = None
        for name, u in dirs.items():
            # distance along u to leave the inflated box, from every blocked sample
            shift = 0.0
            for j in np.nonzero(cols)[0]:
                rel = q[j] - c
                with np.errstate(divide="ignore", invalid="ignore"):
                    t_exit = np.where(np.abs(u) > 1e-9, (np.sign(u) * h - rel) / u, np.inf)
                shift = max(shift, float(np.min(np.where(t_exit > 0, t_exit, np.inf))))
            if not math.isfinite(shift):
                continue
            cand = q + ramp * shift * u
            if -cand[:, 2].max() < _DETOUR_MIN_ALT_M:
                continue  # not under it: too near the ground
            others = [i for i in static if i != o]
            if others and objs.clearance(cand)[others].min() < s.r_a_m + s.static_margin_m:
                continue
            cost = shift
            if prev_pos is not None and float(np.mean((prev_pos - q) @ u)) > 0.2:
                cost -= 100.0  # the previous plan already goes this way: keep the side
            if best is None or cost < best[0]:
                best = (cost, name, cand, shift)
        if best is None:
            return None
        return self._elements_through(state, best[2]), best[2]

    def _elements_through(self, state, pts) -> list[Element]:
        """Elements whose chords pass (roughly) through ``pts`` at the element boundaries."""
        s = self.settings
        S, N = s.samples_per_element, s.n_elements
        bound = [pts[k * S] for k in range(N + 1)]  # pts[m]: flat sample m; element k starts at k * S
        psi = float(state.yaw_rad)
        out = []
        for k in range(N):
            chord = bound[k + 1] - bound[k]
            lxy = float(np.hypot(chord[0], chord[1]))
            if lxy > 1e-3:
                turn = (math.atan2(chord[1], chord[0]) - psi + math.pi) % (2 * math.pi) - math.pi
                om = 2.0 * turn / s.dt_s  # an arc's chord points half the turn ahead
            else:
                om = 0.0
            e = self._clip(Element(lxy / s.dt_s, -chord[2] / s.dt_s, om, s.dt_s))
            out.append(e)
            psi += e.omega_radps * s.dt_s
        return out

    def _pen(self, r):
        """The NLP's penalty in numpy (smoothing included), for bounds and diagnostics."""
        s = self.settings
        eps = s.eps_m
        delta = 0.25 * (s.r_s_m - s.r_a_m)
        r = np.asarray(r, float)

        def sp(x):
            return 0.5 * (x + np.sqrt(x * x + eps * eps))

        return (sp(s.r_s_m - r) / (delta + sp(r - s.r_a_m))) ** 2

    def _nearest(self, objs: _Objects, pos: np.ndarray, clr: np.ndarray | None = None) -> np.ndarray:
        """The ``M`` objects per stage that enter the NLP (-1 = empty slot): [N + 1, M].

        Ranking: stopped vehicles within reach (clearance below ``r_s_m`` plus one element at full speed)
        first, nearest first, then every other object by clearance. A stopped vehicle is the one object
        that never moves out of the way, and a crowd of moving neighbours (the leader among them) must not
        push it out of the slots: that is how a follower once passed a stopped one 1 cm apart.
        """
        s = self.settings
        N, M = s.n_elements, s.n_object_slots
        out = np.full((N + 1, M), -1, int)
        if objs.centres.shape[0] == 0:
            return out
        if clr is None:
            clr = objs.clearance(pos)  # [n_obj, N*S + 1]
        # per stage: its samples plus its end, so the object closest at the boundary is kept
        dmin = self._stage_min(clr).T   # [N + 1, n_obj]
        first = objs.stopped_vehicle[None, :] & (dmin <= s.r_s_m + s.v_tau_max_mps * s.dt_s)
        # stopped vehicles within reach first, then by clearance (a stable sort: ties keep the index order)
        key = np.where(first, dmin - 1e9, dmin)
        order = np.argsort(key, axis=1, kind="stable")[:, :M]
        out[:, :order.shape[1]] = order
        return out

    # -- solve -------------------------------------------------------------------------------------
    def _run(self, inst: _Instance):
        pr = self.problem
        if self._solver_call is None:
            assert pr.solver.name_in() == ["x0", "p", "lbx", "ubx", "lbg", "ubg", "lam_x0", "lam_g0"]
            self._solver_call = _InPlace(pr.solver)
        call = self._solver_call
        # inputs x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0 (no multiplier warm start: zeros)
        res = call(inst.w0, inst.p, inst.lbx, inst.ubx, inst.lbg, inst.ubg, 0.0, 0.0)
        st = call.stats()
        return res[0].copy(), float(res[1][0]), bool(st.get("success", False)), \
            int(st.get("iter_count", 0) or 0), str(st.get("return_status", ""))

    def elements_from_w(self, w: np.ndarray) -> list[Element]:
        s, pr = self.settings, self.problem
        # interior-point iterates may sit a solver tolerance outside the bounds: clip (the check then
        # verifies the clipped plan)
        return [self._clip(Element(float(w[ui.start]), float(w[ui.start + 1]), float(w[ui.start + 2]), s.dt_s))
                for ui in pr.u_index]

    def solve(self, t_s: float, state: TrajState, leader_plan: Trajectory,
              neighbours: Sequence[Trajectory] = (), stopped: Sequence[np.ndarray] = (),
              previous: FollowerResult | None = None, regions: Sequence[Box] = ()) -> FollowerResult:
        """Plan the next ``N`` elements from ``state`` at time ``t_s`` (s).

        Parameters
        ----------
        t_s : float
            Absolute time of the plan start, s.
        state : TrajState
            Current state (NED); its position, yaw and speeds start the plan.
        leader_plan : Trajectory
            The leader's trajectory covering its last ``p`` metres and the horizon.
        neighbours : sequence of Trajectory
            Other vehicles' predicted plans (absolute times).
        stopped : sequence of positions (3,)
            Stopped/failed vehicles (NED m): static obstacles of radius ``neighbour_radius_m``.
        previous : FollowerResult or None
            Last result: warm start, and the fallback tail.
        regions : sequence of Box
            Lost vehicles' regions (``companion.core.lost``): boxes of their possible centres, kept
            clear of by ``radius_m + neighbour_radius_m`` like stopped vehicles.
        """
        t_start = time.perf_counter()
        s = self.settings
        t_s = float(t_s)
        nbrs, stp, rgn = tuple(neighbours), tuple(stopped), tuple(regions)
        self._traj_memo = {}

        memo: dict = {}

        def objs_fn(ts):  # memoised: the same sample times are asked for by several steps below
            ts = np.asarray(ts, float)
            key = ts.tobytes()
            if key not in memo:
                memo[key] = _objects_at(ts, self._box_table, nbrs, stp, s, rgn)
            return memo[key]

        try:
            flat_t = np.concatenate([self._sample_times(t_s)[:s.n_elements].ravel(), [t_s + s.n_elements * s.dt_s]])
            detour = self._detour_elements(t_s, state, leader_plan, objs_fn(flat_t), flat_t,
                                           self._slot_positions(leader_plan, flat_t), previous)
            w = None
            iters = 0
            if detour is not None:
                # a static object on the way to the slot: track the way round it instead of the slot for
                # this horizon (a virtual slot). Head-on to a box face the slot pulls straight into the
                # face and the best short-horizon plan is to wait in front of it (the head-on stall).
                inst = self._instance(t_s, state, leader_plan, objs_fn, detour[0], bend=False,
                                      pos_guess=detour[1], tgt=detour[1])
                w, f, ok, iters, msg = self._run(inst)
                els = self.elements_from_w(w)
                msg += " (detour)"
                if not self._checks(t_s, state, objs_fn, els, f):
                    w = None
            if w is None:
                guess = self._initial_elements(t_s, leader_plan, previous)
                inst = self._instance(t_s, state, leader_plan, objs_fn, guess)
                w, f, ok, it1, msg = self._run(inst)
                iters += it1
                els = self.elements_from_w(w)
            self.last_instances = [inst]
            # refill the object slots once if the solution went near an object outside them
            if np.all(np.isfinite(w)) and (time.perf_counter() - t_start) < s.time_budget_s:
                new_slots = self._refill(objs_fn, t_s, state, els, inst.slots)
                if new_slots is not None:
                    inst2 = self._instance(t_s, state, leader_plan, objs_fn, els, slots=new_slots, w_guess=w)
                    self.last_instances.append(inst2)
                    w2, f2, ok2, it2, msg2 = self._run(inst2)
                    iters += it2
                    w, f, ok, msg, els = w2, f2, ok2, msg2 + " (slots refilled)", self.elements_from_w(w2)
        except Exception as exc:  # the solver must never take the vehicle down: fall back
            log.exception("follower solve raised")
            w, f, ok, iters, msg, els = None, math.nan, False, 0, f"exception: {exc}", None
        return self._finish(t_start, t_s, state, els, f, ok, iters, msg, objs_fn, previous)

    def _checks(self, t_s, state, objs_fn, els, f) -> bool:
        """Does a solution pass the independent check (as ``_finish`` will apply it)?"""
        if not math.isfinite(f):
            return False
        try:
            return self.check(self._trajectory(t_s, state, els), objs_fn, t_s,
                              self.required_clearance(t_s, state, objs_fn))[0]
        except ValueError:
            return False

    def _trajectory(self, t_s, state, els) -> Trajectory:
        """The plan of ``els`` from ``state`` (memoised within one solve; raises ValueError)."""
        s = self.settings
        key = (float(t_s), tuple(np.asarray(state.pos_ned_m, float)), float(state.yaw_rad),
               float(state.v_tau_mps), float(state.v_nu_mps), tuple(els))
        tr = self._traj_memo.get(key)
        if tr is None:
            tr = Trajectory(t_s, state.pos_ned_m, state.yaw_rad, els,
                            float(np.clip(state.v_tau_mps, -s.v_tau_max_mps, s.v_tau_max_mps)),
                            float(np.clip(state.v_nu_mps, -s.v_nu_max_mps, s.v_nu_max_mps)), s.limits)
            self._traj_memo[key] = tr
        return tr

    def _flat_times(self, t_s) -> np.ndarray:
        """The NLP's sample times flattened: ``[N * S + 1]`` (the first is ``t_s``)."""
        s = self.settings
        return np.concatenate([self._sample_times(t_s)[:s.n_elements].ravel(), [t_s + s.n_elements * s.dt_s]])

    @staticmethod
    def _r_now(objs: _Objects, state) -> float:
        """Current clearance (m) from objects evaluated at sample times whose first one is now."""
        return float(np.min(FollowerMPC._r_now_each(objs, state), initial=np.inf))

    @staticmethod
    def _r_now_each(objs: _Objects, state) -> np.ndarray:
        """Current clearance (m) to each object ``[n_obj]`` (objects evaluated at times whose first is now)."""
        now = _Objects(objs.centres[:, :1], objs.half, objs.radius, objs.moving, objs.vehicle)
        return now.clearance(np.asarray(state.pos_ned_m, float)[None, :])[:, 0]

    def _stop_plan(self, t_s: float, state) -> Trajectory:
        """Braking at once to a hover from ``state`` over the horizon (the fallback's stop-and-hover)."""
        s = self.settings
        return Trajectory.stop_from_state(TrajState(t_s, np.asarray(state.pos_ned_m, float),
                                                    np.asarray(state.vel_ned_mps, float), np.zeros(3),
                                                    float(state.yaw_rad), 0.0),
                                          duration_s=s.n_elements * s.dt_s, limits=s.limits)

    def required_clearance(self, t_s: float, state, objs_fn) -> np.ndarray:
        """The clearance (m) a plan from ``state`` at ``t_s`` must keep from each object ``[n_obj]``.

        ``min(r_a, r_now)`` from every object (``r_now``: the current clearance, to the nearest object);
        from a static object the follower is already closer than ``r_a`` to (a lost vehicle's region or a
        downwash column that grew over it, a box it was pushed towards) no less than braking at once keeps
        (the stop-and-hover's least clearance to it): its speed towards it cannot be undone faster, so the
        check asks for no plan that goes deeper than braking would and no plan that goes deeper than now
        where braking would not. Memoised within one solve.
        """
        s = self.settings
        key = ("required", id(objs_fn), float(t_s), tuple(np.asarray(state.pos_ned_m, float)),
               tuple(np.asarray(state.vel_ned_mps, float)), float(state.yaw_rad))
        hit = self._traj_memo.get(key)
        if hit is not None and hit[0] is objs_fn:
            return hit[1]
        n = s.n_elements * s.check_samples_per_element + 1
        ts = np.linspace(t_s, t_s + s.n_elements * s.dt_s, n)
        objs = objs_fn(ts)
        each = self._r_now_each(objs, state)
        req = np.full(each.shape, min(s.r_a_m, float(np.min(each, initial=np.inf))))
        inside = (each < s.r_a_m) & ~np.asarray(objs.moving, bool)
        if np.any(inside):
            stop = self._stop_plan(t_s, state)
            braked = objs.clearance(stop.sample_many(ts)[0])[inside].min(axis=1)
            req[inside] = np.minimum(req[inside], braked)
        self._traj_memo[key] = (objs_fn, req)
        return req

    def _refill(self, objs_fn, t_s, state, els, slots):
        s = self.settings
        objs = objs_fn(np.concatenate([self._sample_times(t_s)[:s.n_elements].ravel(),
                                       [t_s + s.n_elements * s.dt_s]]))
        if objs.centres.shape[0] <= s.n_object_slots:
            return None
        try:
            tr = self._trajectory(t_s, state, els)
        except ValueError:
            return None
        ts = np.concatenate([self._sample_times(t_s)[:s.n_elements].ravel(), [t_s + s.n_elements * s.dt_s]])
        pos = tr.positions_many(ts)
        clr = objs.clearance(pos)
        near = self._stage_min(clr) < s.r_a_m + s.moving_margin_m + _REFILL_ROOM_M   # [n_obj, N + 1]
        if not near.any():
            return None
        in_slot = np.zeros_like(near)
        sl = np.asarray(slots, int)
        k_idx, m_idx = np.nonzero((sl >= 0) & (sl < near.shape[0]))
        in_slot[sl[k_idx, m_idx], k_idx] = True
        if np.any(near & ~in_slot):
            return self._nearest(objs, pos, clr)
        return None

    def _stage_min(self, clr: np.ndarray) -> np.ndarray:
        """Per object, the least clearance over each stage's samples and its end: ``[n_obj, N + 1]``."""
        s = self.settings
        N, S = s.n_elements, s.samples_per_element
        out = np.empty((clr.shape[0], N + 1))
        out[:, :N] = np.minimum(clr[:, :N * S].reshape(-1, N, S).min(axis=2), clr[:, S:N * S + 1:S])
        out[:, N] = clr[:, N * S]
        return out

    # -- independent check and fallback ----------------------------------------------------------
    def check(self, traj: Trajectory, objs_fn, t_s: float, r_required) -> tuple[bool, float, str]:
        """Independent feasibility check of a plan with ``companion.core.elements`` and exact distances:
        its clearance to every object at least ``r_required`` (m; a float, or one per object as
        ``required_clearance`` gives) less 1 mm, its controls within their bounds."""
        key = ("check", id(traj), id(objs_fn), float(t_s), np.asarray(r_required, float).tobytes())
        hit = self._traj_memo.get(key)
        if hit is not None and hit[0] is traj and hit[1] is objs_fn:  # the same plan checked twice in a solve
            return hit[2]
        out = self._check(traj, objs_fn, t_s, r_required)
        self._traj_memo[key] = (traj, objs_fn, out)
        return out

    def _check(self, traj: Trajectory, objs_fn, t_s: float, r_required: float) -> tuple[bool, float, str]:
        s = self.settings
        n = max(1, len(traj.elements)) * s.check_samples_per_element + 1
        ts = np.linspace(t_s, max(traj.t_end_s, t_s + 1e-6), n)
        pos, vel, acc, yaw, yr = traj.sample_many(ts)
        if not all(np.all(np.isfinite(a)) for a in (pos, vel, acc, yaw, yr)):
            return False, math.nan, "non-finite plan"
        objs = objs_fn(ts)
        clr = objs.clearance(pos)
        rmin = float(clr.min()) if clr.size else math.inf
        tol = 1e-6
        for e in traj.elements:
            if not (-tol <= e.v_tau_mps <= s.v_tau_max_mps + tol and abs(e.v_nu_mps) <= s.v_nu_max_mps + tol
                    and abs(e.omega_radps) <= s.omega_max_radps + tol):
                return False, rmin, f"control out of bounds: {e}"
        req = np.broadcast_to(np.asarray(r_required, float), clr.shape[:1])
        short = clr.min(axis=1) - req if clr.size else np.zeros(0)
        if short.size and float(short.min()) < -1e-3:
            o = int(np.argmin(short))
            return False, rmin, f"clearance {float(clr[o].min()):.3f} m < required {float(req[o]):.3f} m"
        return True, rmin, "ok"

    def _finish(self, t_start, t_s, state, els, f, ok, iters, msg, objs_fn, previous) -> FollowerResult:
        s = self.settings
        r_required = self.required_clearance(t_s, state, objs_fn)
        if els is not None and all(math.isfinite(v) for e in els for v in (e.v_tau_mps, e.v_nu_mps,
                                                                             e.omega_radps)):
            try:
                traj = self._trajectory(t_s, state, els)
                good, rmin, why = self.check(traj, objs_fn, t_s, r_required)
            except ValueError as exc:
                good, rmin, why = False, math.nan, str(exc)
            if good:
                status = SolveStatus.OK if ok else SolveStatus.SUBOPTIMAL
                if not ok and iters >= s.max_iter and s.max_iter == 0:
                    good = False  # a zero-iteration "solve" is the guess, not a plan
                    why = "no iterations"
                if good:
                    return FollowerResult(status, traj, tuple(els), time.perf_counter() - t_start, iters, f,
                                          rmin, msg, t_s)
            msg = f"{msg}; check failed: {why}"
        return self._fallback(t_start, t_s, state, iters, msg, objs_fn, previous, r_required)

    def _escape(self, t_s: float, state, objs_fn, r_required) -> tuple[Trajectory, float, str] | None:
        """A way out of the static objects the follower is already closer than ``r_a`` to, or ``None``.

        Candidates: turn (at up to ``omega_max``) towards a heading and fly it, level or climbing at
        ``v_nu_max``, at the current speed, half ``v_tau_max`` or ``v_tau_max``; the headings are the
        outward direction of the nearest such object (its clearance gradient) and the eight compass
        points; plus braking while climbing. Never down: the regions and columns it can be inside reach
        the ground or another vehicle below. Each passes the solution's check (``r_required``) or is
        dropped; of those left, the one furthest from those objects at its end (the least clearance to
        any of them), returned as ``(plan, min_clearance_m, what)``.
        """
        s = self.settings
        n = s.n_elements * s.check_samples_per_element + 1
        ts = np.linspace(t_s, t_s + s.n_elements * s.dt_s, n)
        objs = objs_fn(ts)
        each = self._r_now_each(objs, state)
        inside = np.nonzero((each < s.r_a_m) & ~np.asarray(objs.moving, bool))[0]
        if inside.size == 0:
            return None
        o = int(inside[np.argmin(each[inside])])
        p0 = np.asarray(state.pos_ned_m, float)
        one = _Objects(objs.centres[o:o + 1, :1], objs.half[o:o + 1], objs.radius[o:o + 1],
                       objs.moving[o:o + 1], None)
        h = 0.05
        grad = np.array([(one.clearance((p0 + h * e)[None, :])[0, 0] - one.clearance((p0 - h * e)[None, :])[0, 0])
                         / (2 * h) for e in np.eye(3)])
        headings = [k * math.pi / 4 for k in range(8)]
        if float(np.hypot(grad[0], grad[1])) > 0.1:
            headings.insert(0, math.atan2(grad[1], grad[0]))
        yaw0 = float(state.yaw_rad)
        v0 = float(np.clip(state.v_tau_mps, 0.0, s.v_tau_max_mps))
        speeds = sorted({round(v0, 6), round(0.5 * s.v_tau_max_mps, 6), round(s.v_tau_max_mps, 6)})
        cands = [([Element(0.0, s.v_nu_max_mps, 0.0, s.dt_s)] * s.n_elements,
                  f"brake, climb at {s.v_nu_max_mps:.2f} m/s")]
        for psi in headings:
            for v in speeds:
                for vz in (0.0, s.v_nu_max_mps):
                    els, yaw = [], yaw0
                    for _ in range(s.n_elements):
                        turn = math.remainder(psi - yaw, 2 * math.pi)
                        om = float(np.clip(turn / s.dt_s, -s.omega_max_radps, s.omega_max_radps))
                        els.append(Element(v, vz, om, s.dt_s))
                        yaw += om * s.dt_s
                    cands.append((els, f"turn to {math.degrees(psi):.0f} deg at {v:.2f} m/s, climb {vz:.2f} m/s"))
        t_end = np.array([t_s + s.n_elements * s.dt_s])
        best = None
        for els, what in cands:
            try:
                tr = self._trajectory(t_s, state, els)
                ok, rmin, _ = self.check(tr, objs_fn, t_s, r_required)
            except ValueError:
                continue
            if not ok:
                continue
            end = tr.sample(float(t_end[0])).pos_ned_m
            score = float(objs_fn(t_end).clearance(end[None, :])[inside, 0].min())
            if best is None or score > best[0] + 1e-9:
                best = (score, tr, rmin, what)
        return None if best is None else (best[1], best[2], best[3])

    def _fallback(self, t_start, t_s, state, iters, msg, objs_fn, previous, r_required) -> FollowerResult:
        """Closer than ``r_a`` to a static object (a lost vehicle's region or a downwash column that grew
        over it): the best checked way out of it (``_escape``); else the previous plan's tail if it passes
        the same check as a solution (``r_required`` against the current objects); else a stop-and-hover,
        checked too (its message says when even that is below
        ``r_required``: braking at once is then the shortest way out, and the ladder takes over)."""
        esc = self._escape(t_s, state, objs_fn, r_required)
        if esc is not None:
            log.warning("follower fallback: escaping the object it is inside (%s)", msg)
            return FollowerResult(SolveStatus.FALLBACK, esc[0], esc[0].elements, time.perf_counter() - t_start,
                                  iters, math.nan, esc[1], f"{msg}; escape: {esc[2]}", t_s)
        if previous is not None and previous.status.usable and previous.trajectory.t_end_s > t_s:
            tail = previous.trajectory.shifted_tail(t_s)
            ok, rmin, why = self.check(tail, objs_fn, t_s, r_required)
            if ok:
                log.warning("follower fallback to the previous plan's tail: %s", msg)
                return FollowerResult(SolveStatus.FALLBACK, tail, tail.elements, time.perf_counter() - t_start,
                                      iters, math.nan, rmin, msg, t_s)
            msg = f"{msg}; the previous tail fails the check ({why}): stop and hover"
        hov = self._stop_plan(t_s, state)
        ok, rmin, why = self.check(hov, objs_fn, t_s, r_required)
        if not ok:
            msg = f"{msg}; the stop-and-hover fails the check too ({why})"
        log.warning("follower infeasible: stop and hover (%s)", msg)
        return FollowerResult(SolveStatus.INFEASIBLE, hov, hov.elements, time.perf_counter() - t_start,
                              iters, math.nan, rmin, msg, t_s)


# ----------------------------------------------------------------------------------------------
# Baseline: the same NLP solved the thesis' way (SQP), with scipy SLSQP and exact CasADi derivatives
# ----------------------------------------------------------------------------------------------
def solve_instance_slsqp(mpc: FollowerMPC, inst, max_iter: int = 200):
    """Solve one recorded NLP instance with ``scipy.optimize.minimize(method='SLSQP')``.

    Returns ``(elements, objective, success, iterations, wall_time_s)``.
    """
    import casadi as ca
    from scipy.optimize import minimize

    pr = mpc.problem
    if not hasattr(pr, "_slsqp"):
        W = ca.SX.sym("w", pr.n_x)
        Pp = ca.SX.sym("p", pr.n_p)
        f = pr.nlp_f(W, Pp)
        g = pr.nlp_g(W, Pp)
        funs = (ca.Function("f", [W, Pp], [f]), ca.Function("df", [W, Pp], [ca.gradient(f, W)]),
                ca.Function("g", [W, Pp], [g]), ca.Function("dg", [W, Pp], [ca.jacobian(g, W)]))
        pr._slsqp = funs
    ff, df, gf, dg = pr._slsqp
    p = inst.p
    lbg, ubg = inst.lbg, inst.ubg
    eq = np.isfinite(lbg) & np.isfinite(ubg) & (lbg == ubg)
    lo = ~eq & np.isfinite(lbg)
    hi = ~eq & np.isfinite(ubg)

    cache: dict = {}

    def g_all(w):  # cached: SLSQP asks for the equality and inequality parts separately
        key = ("g", w.tobytes())
        if key not in cache:
            cache[key] = np.asarray(gf(w, p)).ravel()
        return cache[key]

    def jac_all(w):
        key = ("j", w.tobytes())
        if key not in cache:
            cache[key] = np.asarray(ca.densify(dg(w, p)))
        return cache[key]

    cons = [
        {"type": "eq", "fun": lambda w: g_all(w)[eq] - lbg[eq], "jac": lambda w: jac_all(w)[eq]},
        {"type": "ineq", "fun": lambda w: np.concatenate([g_all(w)[lo] - lbg[lo], ubg[hi] - g_all(w)[hi]]),
         "jac": lambda w: np.vstack([jac_all(w)[lo], -jac_all(w)[hi]])},
    ]
    bounds = list(zip(np.where(np.isfinite(inst.lbx), inst.lbx, None), np.where(np.isfinite(inst.ubx), inst.ubx, None)))
    t0 = time.perf_counter()
    res = minimize(lambda w: float(ff(w, p)), inst.w0, jac=lambda w: np.asarray(df(w, p)).ravel(),
                   bounds=bounds, constraints=cons, method="SLSQP",
                   options={"maxiter": max_iter, "ftol": 1e-6})
    wall = time.perf_counter() - t0
    return mpc.elements_from_w(res.x), float(res.fun), bool(res.success), int(res.nit), wall
