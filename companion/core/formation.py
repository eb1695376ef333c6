"""The formation step: what each vehicle does next, decided once for the service and the fast loop.

Both closed loops (the deployed service's planner thread, ``companion/onboard/planner_loop.py``, and
the fast loop, ``companion/ground/fastloop.py``) call these functions at every re-plan; neither keeps a
copy of the rules. Everything is pure: the time ``t_s`` (vehicle/simulated seconds), the states, plans
and liveness of the fleet and the solver are arguments; nothing here reads a clock, logs or sends.

How to use it
-------------
1. Describe every other vehicle as a :class:`PeerView` (latest state and plan, their ages, liveliness,
   whether it is flying its formation plan).
2. Call :func:`leader_step` (leader) or :func:`follower_step` (follower) with the vehicle's plan start
   state, its current plan, its :class:`Memory` from the previous call, the :class:`StepConfig` and a
   ``solve`` callable (the planner: ``LeaderPlanner.replan`` / ``FollowerMPC.solve`` bound to their
   arguments). The step decides whether to solve at all.
3. Act on the returned :class:`StepOut`: adopt ``plan`` when it is not ``None`` (otherwise keep flying
   the current plan), land when ``action`` is ``LAND`` or ``LEADER_LOST_LAND``, keep ``memory`` for the
   next call.

Rules
-----
Peers (:func:`classify_peer`, :func:`peer_obstacles`)
    Every other vehicle is an obstacle to a follower, the leader included. A peer whose state is fresh (``<= peer_stale_s``), whose liveliness token exists, which is flying its
    formation and whose plan is fresh (``<= plan_stale_s``) is ``PREDICTED``: its published plan is a
    moving obstacle. A peer heard before but stale, dead, stopped or without a fresh plan is a
    ``STOPPED_OBSTACLE`` at its last known position (one heard holding while still moving: the box from there
    to its braking stop point ahead, ``companion.core.lost.hold_region``). A peer never heard is
    ``UNKNOWN`` (nothing to avoid).
Leader: goal braking
    The leader's plans end at the goal at cruise speed. As soon as braking within its limits would stop
    it inside ``goal_radius_m`` of the goal (or it is inside, or its plan has run out) it brakes to a
    hover (``BRAKE_AT_GOAL``) and stops re-planning (``AT_GOAL`` from then on); so it does, too, when the
    best moment to brake for the goal comes within ``goal_brake_window_s`` (a later step would miss it).
    The brake (:func:`goal_brake`) flies the current plan on until braking from it stops nearest the
    goal, so the leader stops at the goal, not anywhere up to ``goal_radius_m`` short of it or past it.
Failed solves (the ladder)
    A solve fails when its plan is not usable, is a ``FALLBACK`` (the previous plan's tail; for the
    leader only once less than ``tail_max_s`` of it remains) or it took longer than ``max_solve_s``.
    The leader's plan runs to the goal round the boxes it knows, so a late leader solve is not a
    failure while its current plan is still good: a usable result slower than ``max_solve_s`` is not
    adopted (its start has passed) and, when the step is given ``check_tail``, the tail of the current
    plan is checked again instead and, if it passes, flown as the step's ``FALLBACK`` (logged as
    such); a leader ``FALLBACK`` counts as failed only by what is left of it, never by its solve time.
    After a failure the vehicle flies the result's checked fallback (the tail, or the MPC's
    stop-and-hover) or, without one, its current plan (``TAIL``) for at most ``tail_max_s`` since the last
    good solve, then brakes to a hover (``HOVER``) for ``hover_s``, then lands (``LAND``). A good solve
    ends the ladder. Inside a lost peer's region or a downwash column (it grew over the follower) the
    MPC's fallback is a checked way out of it, flown in ``TAIL`` and, instead of the hover, in ``HOVER``.
Dead ends (followers)
    A follower farther than ``stuck_err_m`` from its slot target that has not got ``stuck_progress_m``
    closer for ``stuck_s``, nearly at rest (below ``stuck_speed_mps``) all that time (past its slot: it
    cannot fly backwards; or trapped among boxes) recovers
    (``RECOVER``): its MPC flies a reference back to the slot target (``companion.core.recovery``: the
    visibility-graph path, turning in place, straight legs) until it is within ``recover_done_m``.
Leader lost (followers)
    The leader's plan older than ``leader_lost_s`` or its liveliness gone: brake to a hover
    (``LEADER_LOST_HOLD``), and land (``LEADER_LOST_LAND``) once it has been lost for
    ``leader_lost_land_after_s`` (at once with ``leader_lost_land_at_once``). With ``succession`` (a
    follower order) the first follower of that order still alive and flying leads instead (``SUCCEED``):
    it takes the lost leader's last published plan, flies it at the leader's place (its MPC with slot
    ``[0, 0, 0]``), applies the leader's goal braking to it and publishes it as the formation's leader plan
    (a plan that came to a hover short of the goal goes on to it along the visibility-graph path round
    the static boxes, at ``recover_speed_mps``);
    the others re-slot on that plan. The switch happens at the first step after the loss is detected
    (``leader_lost_s`` + one period); without anybody able to lead, hold / land as above.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Callable, Mapping, Sequence

import numpy as np

from companion.core.elements import Element, Trajectory, TrajState
from companion.core.lost import LANDED_REGION, LossBehaviour, LostLimits, PeerMode, hold_region, lost_region
from companion.core.obstacles import Box
from companion.core.results import SolveStatus

HOVER_S = 1.0e4   # hover plans last "for ever" (longer than any flight)
TAIL_MIN_S = 0.5  # a tail with less than this left is not flown on: brake instead


class PeerUse(enum.Enum):
    """How another vehicle enters this vehicle's plan."""

    PREDICTED = "predicted"                # its published plan: a moving obstacle
    STOPPED_OBSTACLE = "stopped_obstacle"  # a static obstacle at its last known position
    UNKNOWN = "unknown"                    # never heard: nothing to avoid


class Action(enum.Enum):
    """What a vehicle does after one formation step."""

    WAIT = "wait"                          # nothing to plan yet (the initial plan has not started)
    REPLAN = "replan"                      # a good solve: fly its plan (or keep the checked current one)
    BRAKE_AT_GOAL = "brake_at_goal"        # leader: brake to a hover in the goal zone
    AT_GOAL = "at_goal"                    # leader: hovering at the goal, no more solves
    TAIL = "tail"                          # failed solve: fly the checked fallback / last plan's tail
    HOVER = "hover"                        # failures went on: brake and hover in place
    LAND = "land"                          # failures went on too long: land
    LEADER_LOST_HOLD = "leader_lost_hold"  # follower: the leader is lost, hover in place
    LEADER_LOST_LAND = "leader_lost_land"  # follower: the leader is lost for too long, land
    SUCCEED = "succeed"                    # follower: the leader is lost; this follower leads now
    RECOVER = "recover"                    # follower: stuck away from its slot, flying a way back


#: actions after which the vehicle should leave the formation and land
LANDING_ACTIONS = frozenset({Action.LAND, Action.LEADER_LOST_LAND})
#: actions that are failsafes (reported as such on the bus)
FAILSAFE_ACTIONS = frozenset({Action.TAIL, Action.HOVER, Action.LAND, Action.LEADER_LOST_HOLD,
                              Action.LEADER_LOST_LAND})


DOWNWASH_PREFIX = "downwash"   # name prefix of the column boxes (ranked like boxes in the MPC's slots)


@dataclass(frozen=True)
class Downwash:
    """The vertical exclusion column below every vehicle (no follower flies through another's downwash).

    The column of a vehicle is the vertical prism below its centre, ``radius_m`` wide (half-width, on top
    of both vehicles' radii, which the follower MPC adds to every vehicle-like object) and ``depth_m``
    deep (cut at the ground). A follower keeps out of every other vehicle's column and keeps every other
    vehicle out of its own: it neither flies under another vehicle nor over one, within ``depth_m``
    (``downwash_columns``). A stopped or lost vehicle's columns are one box from ``depth_m`` above to
    ``depth_m`` below its centre (or its lost region's box); a moving (predicted) vehicle's are two
    boxes that move with its published plan (``FollowingBox``) from ``top_m`` to ``depth_m`` below and
    above its centre (closer, its own sphere keeps others away).

    Attributes
    ----------
    depth_m : float
        Depth of the column below a vehicle's centre, m (0: no column).
    radius_m : float
        Extra horizontal half-width beyond both radii, m.
    top_m : float
        A moving vehicle's columns start this far below and above its centre, m (about both radii plus
        r_a: where its own sphere's exclusion ends).
    """

    depth_m: float = 3.0
    radius_m: float = 0.0
    top_m: float = 1.2

    def __post_init__(self):
        for k in ("depth_m", "radius_m", "top_m"):
            v = getattr(self, k)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"Downwash.{k} must be finite and >= 0, got {v}")


def downwash_of(scenario) -> Downwash:
    """The ``Downwash`` of a scenario (``[formation]`` ``downwash_depth_m`` / ``downwash_radius_m``)."""
    return Downwash(depth_m=float(scenario.downwash_depth_m), radius_m=float(scenario.downwash_radius_m))


def downwash_columns(lo_ned_m, hi_ned_m, dw: Downwash, ground_z_ned_m: float, gap_m: float,
                     name: str) -> tuple[Box, ...]:
    """The exclusion columns of a vehicle whose centre is somewhere in the box ``lo..hi`` (NED m): below
    it (its downwash) from ``gap_m`` under its lowest point to ``dw.depth_m`` under it (cut at the
    ground), and above it (where this follower's own downwash would hit it) from ``gap_m`` over its
    highest point to ``dw.depth_m`` over it; both widened by ``dw.radius_m``. With ``gap_m == 0`` the two
    are one box. Empty with depth 0."""
    lo, hi = np.asarray(lo_ned_m, float), np.asarray(hi_ned_m, float)
    if not dw.depth_m > gap_m:
        return ()
    w = dw.radius_m
    xy_lo, xy_hi = (float(lo[0] - w), float(lo[1] - w)), (float(hi[0] + w), float(hi[1] + w))
    z_bot = min(hi[2] + dw.depth_m, ground_z_ned_m)
    z_top = lo[2] - dw.depth_m
    if gap_m == 0.0:
        return (Box((*xy_lo, float(z_top)), (*xy_hi, float(max(z_bot, hi[2]))), f"{DOWNWASH_PREFIX}: {name}"),)
    out = [Box((*xy_lo, float(z_top)), (*xy_hi, float(lo[2] - gap_m)), f"{DOWNWASH_PREFIX}: above {name}")]
    if z_bot > hi[2] + gap_m:
        out.append(Box((*xy_lo, float(hi[2] + gap_m)), (*xy_hi, float(z_bot)), f"{DOWNWASH_PREFIX}: {name}"))
    return tuple(out)


@dataclass(frozen=True)
class FollowingBox(Box):
    """A box that moves with a vehicle's plan: its corners are where it is at ``t_ref_s`` and it keeps
    its offset from ``plan`` at every other time (a moving vehicle's downwash column)."""

    plan: Trajectory | None = None
    t_ref_s: float = 0.0
    ref_ned_m: tuple | None = field(default=None, compare=False)   # plan.sample(t_ref_s).pos_ned_m, if known

    @property
    def moving(self) -> bool:
        return self.plan is not None

    @cached_property
    def _ref_ned_m(self) -> np.ndarray:
        """The plan's position at ``t_ref_s`` (``ref_ned_m``, or sampled once per box)."""
        if self.ref_ned_m is not None:
            return np.asarray(self.ref_ned_m, float)
        return np.asarray(self.plan.sample(self.t_ref_s).pos_ned_m, float)

    def offset_at(self, t_s) -> np.ndarray:
        if self.plan is None:
            return np.zeros(np.shape(t_s) + (3,))
        t = np.asarray(t_s, float)
        return (self.plan.positions_many(t.reshape(-1)) - self._ref_ned_m).reshape(t.shape + (3,))

    def centers_from(self, plan_pos_ned_m: np.ndarray) -> np.ndarray:
        """``centers_at(ts)`` given the plan's positions ``[n, 3]`` at those times (``plan.positions_many(ts)``,
        shared with the peer itself and its other column)."""
        return self.center + (plan_pos_ned_m - self._ref_ned_m)


def _plan_columns(p, t_s: float, cfg: "StepConfig") -> tuple[Box, ...]:
    """The columns of a predicted peer: boxes that follow its plan, ``top_m`` to ``depth_m`` below and
    above its centre."""
    dw = cfg.downwash
    at = p.plan.positions_many(t_s)[0]   # = plan.sample(t_s).pos_ned_m
    out = []
    for b in downwash_columns(at, at, dw, cfg.lost.ground_z_ned_m, dw.top_m, p.name):
        out.append(FollowingBox(b.lo_ned_m, b.hi_ned_m, b.name, plan=p.plan, t_ref_s=float(t_s),
                                ref_ned_m=tuple(float(v) for v in at)))
    return tuple(out)


@dataclass(frozen=True)
class StepConfig:
    """The thresholds of the formation step (seconds of vehicle time, metres).

    Attributes
    ----------
    goal_ned_m : tuple of 3 floats
        The leader's goal.
    goal_radius_m : float
        The goal zone radius: the leader brakes so that it stops inside it.
    peer_stale_s, plan_stale_s : float
        A peer state / plan older than this is not fresh.
    leader_lost_s : float
        A follower considers the leader lost when its plan is older than this.
    leader_lost_land_after_s : float
        Hover this long without the leader, then land.
    leader_lost_land_at_once : bool
        Land at once when the leader is lost (no hover first).
    tail_max_s, hover_s : float
        The failure ladder: fly the tail at most ``tail_max_s`` since the last good solve, then hover
        ``hover_s``, then land.
    escape_max_s : float
        Inside a lost peer's region or a downwash column the ladder flies the MPC's checked way out
        instead of hovering, and instead of landing (a landing there descends where the lost vehicle may
        be) for at most this much longer, s; then it lands.
    max_solve_s : float
        A slower solve counts as failed (``math.inf``: never; the fast loop, whose budgets are lifted).
    lost : LostLimits
        What a lost peer can do (``companion.core.lost``): its speed limits, the ground, how long its
        autopilot keeps the last setpoint.
    succession : tuple of str
        Leader loss with succession (empty: hold or land): followers in the order they take over.
    stuck_s, stuck_err_m, stuck_progress_m, stuck_speed_mps : float
        Dead ends: a follower farther than ``stuck_err_m`` from its slot target whose distance has not
        shrunk by ``stuck_progress_m`` for ``stuck_s``, flying slower than ``stuck_speed_mps`` all that
        time, is stuck (past its slot, or in a pocket) and recovers (``RECOVER``); a follower lagging
        behind at speed (a wide turn) is not stuck.
    recover_done_m, recover_speed_mps, recover_clearance_m, recover_max_s : float
        Recovery: the follower's MPC flies a reference back to its slot target
        (``companion.core.recovery``: visibility-graph path round the boxes inflated by
        ``recover_clearance_m``, turn in place then straight legs at ``recover_speed_mps``) until it is
        within ``recover_done_m`` of its slot target, the reference has ended (the slot target moved on:
        the MPC takes over again, and a new recovery starts if it is still stuck), or for at most
        ``recover_max_s``.
    downwash : Downwash
        The exclusion column below every other vehicle (``Downwash``; depth 0 turns it off).
    goal_brake_window_s : float
        The leader brakes for the goal at this step when the best moment to start braking
        (:func:`goal_brake`) comes within this time, s: longer than the leader's re-plan period (a later
        step would be too late), default 1.0.
    """

    goal_ned_m: tuple[float, float, float]
    goal_radius_m: float
    peer_stale_s: float = 1.0
    plan_stale_s: float = 2.0
    leader_lost_s: float = 1.5
    leader_lost_land_after_s: float = 10.0
    leader_lost_land_at_once: bool = False
    tail_max_s: float = 2.0
    hover_s: float = 5.0
    escape_max_s: float = 15.0
    max_solve_s: float = math.inf
    lost: LostLimits = LostLimits()
    succession: tuple[str, ...] = ()
    stuck_s: float = 4.0
    stuck_err_m: float = 1.0
    stuck_progress_m: float = 0.2
    stuck_speed_mps: float = 0.3
    recover_done_m: float = 0.5
    recover_speed_mps: float = 1.0
    recover_clearance_m: float = 0.9
    recover_max_s: float = 60.0
    downwash: Downwash = Downwash()
    goal_brake_window_s: float = 1.0

    def __post_init__(self):
        for name in ("goal_radius_m", "peer_stale_s", "plan_stale_s", "leader_lost_s",
                     "leader_lost_land_after_s", "tail_max_s", "hover_s", "max_solve_s", "stuck_s",
                     "stuck_err_m", "stuck_progress_m", "stuck_speed_mps", "recover_done_m", "recover_speed_mps",
                     "recover_clearance_m", "recover_max_s", "goal_brake_window_s"):
            v = getattr(self, name)
            if not v >= 0:
                raise ValueError(f"StepConfig.{name} must be >= 0, got {v}")


@dataclass(frozen=True)
class PeerView:
    """What this vehicle knows of another one at the step's time.

    Attributes
    ----------
    name : str
    pos_ned_m : array (3,) or None
        Its last published position (``None``: never heard its state).
    state_age_s, plan_age_s : float or None
        Age of its last state / plan (``None``: never received).
    plan : Trajectory or None
        Its last published plan.
    alive : bool
        Its liveliness token exists.
    planning : bool
        It says it is flying its formation plan (not stopped, holding, landing or landed).
    is_leader : bool
    vel_ned_mps : array (3,) or None
        Its last published velocity.
    mode : PeerMode
        What its autopilot was doing when last heard (offboard, hold, land, return, other).
    loss : LossBehaviour
        Its published offboard-loss action (and return altitude, home).
    state_plan : Trajectory or None
        The plan that was its latest when its latest state arrived (``None``: not known; ``plan`` is used).
        A silent peer's region follows this one: a companion that no longer hears its autopilot (a MAVLink
        blackout) may go on publishing plans its vehicle never receives.
    state_t_s : float or None
        The time stamp of its last state (vehicle time, like the plans; ``None``: the step's ``t_s`` less
        ``state_age_s``). Where a silent peer's plan is sampled for the moment it was last seen: its age is
        measured by arrival on this vehicle's clock, which differs from vehicle time when the simulator runs
        slower than real time.
    """

    name: str
    pos_ned_m: np.ndarray | None
    state_age_s: float | None
    plan: Trajectory | None
    plan_age_s: float | None
    alive: bool = True
    planning: bool = True
    is_leader: bool = False
    vel_ned_mps: np.ndarray | None = None
    mode: PeerMode = PeerMode.OFFBOARD
    loss: LossBehaviour = LossBehaviour()
    state_plan: Trajectory | None = None
    state_t_s: float | None = None


@dataclass(frozen=True)
class Obstacles:
    """The other vehicles as one follower's MPC sees them (thesis eq. 6.3)."""

    plans: tuple[Trajectory, ...] = ()
    stopped_ned_m: tuple[np.ndarray, ...] = ()
    uses: Mapping[str, PeerUse] = field(default_factory=dict)
    regions: tuple[Box, ...] = ()   # lost (silent) peers: boxes of where their centres may be
    columns: tuple[Box, ...] = ()   # every other vehicle's downwash column (``Downwash``)

    @property
    def boxes(self) -> tuple[Box, ...]:
        """What the follower MPC's ``regions`` argument gets: the lost regions and the downwash columns."""
        return self.regions + self.columns


@dataclass(frozen=True)
class Memory:
    """What the step remembers of one vehicle between calls (start with ``Memory()``).

    Attributes
    ----------
    last_good_t_s : float or None
        Time of the last good solve (or of the plan start; ``None``: never).
    previous : object or None
        The last usable solver result (the follower MPC's warm start and fallback).
    at_goal : bool
        Leader: braked at the goal, no more solves.
    hovering : bool
        The current plan is a stop-and-hover the step made (made once; a new plan ends it).
    reference : Trajectory or None
        Successor only: the lost leader's last published plan (braked at the goal once due), which it
        flies at the leader's place and publishes as the formation's leader plan.
    """

    last_good_t_s: float | None = None
    previous: object | None = None
    at_goal: bool = False
    hovering: bool = False
    reference: Trajectory | None = None   # successor: the lost leader's last plan it leads on
    stuck_err_m: float | None = None      # dead ends: the slot error the progress is measured against
    stuck_t_s: float | None = None        # ... and since when
    recovery: Trajectory | None = None    # the reference back to the slot while recovering
    recovery_t_s: float | None = None


@dataclass(frozen=True)
class StepOut:
    """One vehicle's decision.

    Attributes
    ----------
    action : Action
    plan : Trajectory or None
        The plan to fly from now on (``None``: keep the current one).
    memory : Memory
        For the next call.
    result : object or None
        The solver result of this step (``None``: no solve).
    failed : bool
        The solve counted as failed.
    reason : str
        Why, in words (logged and published as the failsafe detail).
    obstacles : Obstacles
        Follower: the peers as its MPC saw them.
    lead_plan : Trajectory or None
        Set when this follower leads after a leader loss (succession): the formation's leader plan to
        publish on its plan key instead of its own plan (the others re-slot on it).
    acting_leader : str or None
        After a leader loss with succession: the vehicle the formation follows now.
    """

    action: Action
    plan: Trajectory | None
    memory: Memory
    result: object | None = None
    failed: bool = False
    reason: str = ""
    obstacles: Obstacles = Obstacles()
    lead_plan: Trajectory | None = None
    acting_leader: str | None = None


# ----------------------------------------------------------------------------------------------------
# peers


def _age_over(age_s: float | None, limit_s: float) -> bool:
    """``None`` (never received) or NaN counts as infinitely old."""
    return age_s is None or not (age_s <= limit_s)


def classify_peer(state_age_s: float | None, plan_age_s: float | None, alive: bool, planning: bool,
                  peer_stale_s: float, plan_stale_s: float) -> PeerUse:
    """How a peer enters this vehicle's plan (ages in s; ``None``: never received)."""
    if state_age_s is None and plan_age_s is None:
        return PeerUse.UNKNOWN
    fresh = (alive and planning and not _age_over(state_age_s, peer_stale_s)
             and not _age_over(plan_age_s, plan_stale_s))
    return PeerUse.PREDICTED if fresh else PeerUse.STOPPED_OBSTACLE


#: a heard peer slower than this is at rest (m/s): a stopped obstacle at its position
AT_REST_MPS = 0.05


def _moving(vel_ned_mps) -> bool:
    if vel_ned_mps is None:
        return False
    v = np.asarray(vel_ned_mps, float).reshape(3)
    return bool(np.all(np.isfinite(v)) and np.linalg.norm(v) > AT_REST_MPS)


def peer_obstacles(peers: Sequence[PeerView], t_s: float, cfg: StepConfig) -> Obstacles:
    """The obstacles the peers make at time ``t_s`` (see the module docstring).

    A peer still heard but not planning (stopped, holding, landing) is a stopped obstacle at its latest
    position; one heard holding while still moving is braking to its stop point ahead, the box from its
    position to that point (``companion.core.lost.hold_region``). A *silent* peer (state stale or liveliness gone) is modelled by what its autopilot will do
    (``companion.core.lost.lost_region``: boxes growing with the time since it was last heard, following its
    published offboard-loss action and the plan it was flying then, ``PeerView.state_plan``). A peer that published a plan but never a state stands where that
    plan put it when it was published.
    """
    plans, stopped, regions, columns, uses = [], [], [], [], {}
    gz = cfg.lost.ground_z_ned_m
    for p in peers:
        use = classify_peer(p.state_age_s, p.plan_age_s, p.alive, p.planning, cfg.peer_stale_s,
                            cfg.plan_stale_s)
        uses[p.name] = use
        if use is PeerUse.PREDICTED:
            plans.append(p.plan)
            columns.extend(_plan_columns(p, t_s, cfg))
        elif use is PeerUse.STOPPED_OBSTACLE:
            silent = (not p.alive) or _age_over(p.state_age_s, cfg.peer_stale_s)
            if p.pos_ned_m is not None and silent:
                age = math.inf if p.state_age_s is None else p.state_age_s + cfg.lost.lookahead_s
                t_seen = None if p.state_age_s is None else t_s - p.state_age_s
                if p.state_t_s is not None and p.state_age_s is not None and math.isfinite(p.state_t_s):
                    t_seen = float(p.state_t_s)   # the plans' own time base
                flown = p.state_plan if p.state_plan is not None else p.plan   # the plan flown when last seen
                lost = lost_region(p.pos_ned_m, p.vel_ned_mps, age, p.mode, p.loss, cfg.lost,
                                   plan=flown, t_seen_s=t_seen, from_age_s=p.state_age_s)
                regions.extend(lost)
                for b in lost:
                    if b.name != LANDED_REGION:   # a landed vehicle stands disarmed: no downwash either way
                        columns.extend(downwash_columns(b.lo_ned_m, b.hi_ned_m, cfg.downwash, gz, 0.0, p.name))
            elif p.pos_ned_m is not None and p.mode is PeerMode.HOLD and _moving(p.vel_ned_mps):
                # heard holding while still moving: braking to its stop point ahead (companion.core.lost)
                box = hold_region(p.pos_ned_m, p.vel_ned_mps, cfg.lost)
                regions.append(box)
                columns.extend(downwash_columns(box.lo_ned_m, box.hi_ned_m, cfg.downwash, gz, 0.0, p.name))
            else:
                if p.pos_ned_m is not None:
                    at = np.asarray(p.pos_ned_m, float).reshape(3)
                elif p.plan is not None:
                    at = np.asarray(p.plan.sample(t_s - (p.plan_age_s or 0.0)).pos_ned_m, float)
                else:
                    continue
                stopped.append(at)
                columns.extend(downwash_columns(at, at, cfg.downwash, gz, 0.0, p.name))
    return Obstacles(tuple(plans), tuple(stopped), uses, tuple(regions), tuple(columns))


# ----------------------------------------------------------------------------------------------------
# the failure ladder


def solve_failed(status: SolveStatus, solve_s: float, max_solve_s: float) -> bool:
    """A follower solve fails when its plan is not usable, is a fallback, or took longer than
    ``max_solve_s``."""
    return (not status.usable) or status is SolveStatus.FALLBACK or not (solve_s <= max_solve_s)


def leader_solve_failed(status: SolveStatus, solve_s: float, plan_remaining_s: float, max_solve_s: float,
                        tail_max_s: float) -> bool:
    """The leader's :func:`solve_failed`: its ``FALLBACK`` is the checked tail of its previous plan, which
    runs to the goal round the (static) obstacles it knows; it fails only once less than ``tail_max_s``
    of it remains, however long the call took (the tail is the plan already being flown, so the time
    it took to check it does not make it worse). Other results fail as in :func:`solve_failed`."""
    if status is SolveStatus.FALLBACK:
        return not (plan_remaining_s >= tail_max_s)
    return solve_failed(status, solve_s, max_solve_s)


def late_leader_result(res, t_s: float, current: Trajectory, max_solve_s: float,
                       check_tail: Callable[[Trajectory], tuple[bool, float, str]]):
    """A leader result that came too late (usable, not a ``FALLBACK``, slower than ``max_solve_s``)
    becomes the ``FALLBACK`` of the current plan's tail from ``t_s`` when ``check_tail`` passes that tail
    (``LeaderPlanner.check`` bound to the goal: ``(ok, min_clearance_m, reason)``); the solve time,
    iterations and solver message are kept. Any other result is returned unchanged."""
    if (res.status not in (SolveStatus.OK, SolveStatus.SUBOPTIMAL)
            or float(res.solve_time_s) <= max_solve_s):
        return res
    if current.t_end_s <= t_s:
        return res
    tail = current.shifted_tail(t_s)
    ok, clear, why = check_tail(tail)
    if not ok:
        return replace(res, message=f"{res.message}; late ({res.solve_time_s * 1e3:.0f} ms > max_solve_s "
                                    f"{max_solve_s * 1e3:.0f} ms) and the current tail fails the check ({why})")
    return replace(res, status=SolveStatus.FALLBACK, trajectory=tail, min_clearance_m=clear,
                   message=f"late ({res.solve_time_s * 1e3:.0f} ms > max_solve_s {max_solve_s * 1e3:.0f} ms; "
                           f"solver: {res.message}): flying the current plan, its tail checked again")


def ladder(failed: bool, since_last_good_s: float | None, tail_max_s: float, hover_s: float) -> Action:
    """``REPLAN`` after a good solve; else ``TAIL``, ``HOVER`` or ``LAND`` by the time since the last good
    one (``None``: there never was one)."""
    if not failed:
        return Action.REPLAN
    since = math.inf if since_last_good_s is None or not math.isfinite(since_last_good_s) else since_last_good_s
    if since <= tail_max_s:
        return Action.TAIL
    if since <= tail_max_s + hover_s:
        return Action.HOVER
    return Action.LAND


def _hover(mem: Memory, state: TrajState, limits) -> tuple[Trajectory | None, Memory]:
    """A stop-and-hover from ``state`` (once: ``None`` while the step's own hover is being flown)."""
    if mem.hovering:
        return None, mem
    return Trajectory.stop_from_state(state, HOVER_S, limits), replace(mem, hovering=True)


def _is_escape(res) -> bool:
    """The solve failed inside a region and its result is the MPC's checked way out of it."""
    return (getattr(res, "trajectory", None) is not None and res.status is SolveStatus.FALLBACK
            and "escape:" in str(getattr(res, "message", "")))


def _after_solve(t_s: float, state: TrajState, current: Trajectory, mem: Memory, res, failed: bool,
                 cfg: StepConfig, adopt: Trajectory | None, reason_ok: str) -> StepOut:
    """The ladder applied to one solve's outcome (shared by both roles)."""
    if not failed:
        mem = replace(mem, last_good_t_s=t_s, hovering=mem.hovering and adopt is None)
    if res.status.usable:
        mem = replace(mem, previous=res)
    since = None if mem.last_good_t_s is None else t_s - mem.last_good_t_s
    act = ladder(failed, since, cfg.tail_max_s, cfg.hover_s)
    if act is Action.REPLAN:
        return StepOut(act, adopt, mem, res, False, reason_ok)
    if act is Action.TAIL:
        fb = getattr(res, "trajectory", None)
        if fb is not None and res.status is not SolveStatus.NO_PATH and not mem.hovering:
            # the solver's own checked fallback: the tail of its previous plan or a stop-and-hover
            if res.status is SolveStatus.INFEASIBLE:
                why = "solve failed: checked stop-and-hover"
                if "fails the check" in str(getattr(res, "message", "")):
                    why += " (the previous tail fails the clearance)"
                return StepOut(act, fb, replace(mem, hovering=True), res, True, why)
            if _is_escape(res):
                return StepOut(act, fb, mem, res, True, "solve failed: flying the checked way out of a region it is in")
            return StepOut(act, fb, mem, res, True, "solve failed: flying the checked tail of the last plan")
        if current.t_end_s > t_s + TAIL_MIN_S:
            return StepOut(act, None, mem, res, True, "solve failed: flying the last plan's tail")
        plan, mem = _hover(mem, state, current.limits)
        return StepOut(act, plan, mem, res, True, "solve failed and the tail ran out: hover")
    if act is Action.HOVER:
        if _is_escape(res):   # hovering inside a lost peer's region or a column is worse than leaving it
            return StepOut(act, res.trajectory, replace(mem, hovering=False), res, True,
                           "solves failing: flying the checked way out of a region it is in, not hovering there")
        plan, mem = _hover(mem, state, current.limits)
        return StepOut(act, plan, mem, res, True, "solves failing: hovering")
    if _is_escape(res) and since is not None and since <= cfg.tail_max_s + cfg.hover_s + cfg.escape_max_s:
        return StepOut(Action.HOVER, res.trajectory, replace(mem, hovering=False), res, True,
                       "solves failing: flying the checked way out of a region it is in, not landing in it")
    return StepOut(act, None, mem, res, True, "solves failing: landing")


# ----------------------------------------------------------------------------------------------------
# the steps


GOAL_BRAKE_LOOKAHEAD_S = 2.0   # the goal brake may start this long after the step, on the current plan
GOAL_BRAKE_STEP_S = 0.02       # resolution of the goal brake's start time, s


def goal_brake_start(t_s: float, state: TrajState, current: Trajectory, goal_ned_m,
                     lookahead_s: float = GOAL_BRAKE_LOOKAHEAD_S,
                     step_s: float = GOAL_BRAKE_STEP_S) -> tuple[float, float] | None:
    """When to start braking on ``current`` to stop nearest the goal: ``(t_b, distance_m)``.

    ``t_b`` in ``[t_s, min(t_s + lookahead_s, current.t_end_s)]`` (resolution ``step_s``) is the start
    from which braking within the transition limits stops nearest ``goal_ned_m``, ``distance_m`` that stop's
    distance to the goal. ``None`` when ``state`` is not on ``current`` (a reset to the measured state) or
    the plan has run out: braking can then only start at once.
    """
    if not (current.t0_s <= t_s < current.t_end_s) or not current.elements:
        return None
    on = current.sample(t_s)
    if (float(np.linalg.norm(on.pos_ned_m - np.asarray(state.pos_ned_m, float))) > 1e-6
            or float(np.linalg.norm(on.vel_ned_mps - np.asarray(state.vel_ned_mps, float))) > 1e-6):
        return None
    goal = np.asarray(goal_ned_m, float)
    t_hi = min(t_s + lookahead_s, current.t_end_s)
    ts = np.append(np.arange(t_s, t_hi, step_s), t_hi)
    d = []
    for tb in ts:
        b = Trajectory.stop_from_state(current.sample(float(tb)), HOVER_S, current.limits)
        d.append(float(np.linalg.norm(b.sample(b.t0_s + 30.0).pos_ned_m - goal)))
    k = int(np.argmin(d))
    return float(ts[k]), d[k]


def goal_brake(t_s: float, state: TrajState, current: Trajectory, goal_ned_m,
               lookahead_s: float = GOAL_BRAKE_LOOKAHEAD_S, step_s: float = GOAL_BRAKE_STEP_S,
               start: tuple[float, float] | None = None) -> Trajectory:
    """The goal brake: a stop-and-hover that stops as near the goal as the plan being flown allows.

    Braking at once from ``state`` stops wherever the step happened to find the stopping point inside
    the goal zone: with a re-plan period of 0.5 s at 1.2 m/s that is anywhere up to the zone's radius
    short of the goal. Instead the plan being flown is followed on from ``t_s`` to the time ``t_b`` from
    which braking stops nearest the goal (:func:`goal_brake_start`; ``start``: its answer if known), and
    the brake starts there. When ``state`` is not on ``current`` (a reset to the measured state) or the
    plan has run out, the brake starts at once.

    Returns
    -------
    Trajectory
        Starts at ``t_s`` from ``state``; ends in a hover of ``HOVER_S``.
    """
    now = Trajectory.stop_from_state(state, HOVER_S, current.limits)
    start = goal_brake_start(t_s, state, current, goal_ned_m, lookahead_s, step_s) if start is None else start
    if start is None or start[0] <= t_s + 1e-9:
        return now
    t_b = start[0]
    tail = current.shifted_tail(t_s)
    cut, t = [], t_s
    for e in tail.elements:
        if t + e.duration_s >= t_b - 1e-9:
            if t_b - t > 1e-9:
                cut.append(Element(e.v_tau_mps, e.v_nu_mps, e.omega_radps, t_b - t))
            break
        cut.append(e)
        t += e.duration_s
    return Trajectory(t_s, tail.pos0_ned_m, tail.yaw0_rad, tuple(cut) + (Element(0.0, 0.0, 0.0, HOVER_S),),
                      tail.v0_tau_mps, tail.v0_nu_mps, current.limits)


def leader_step(t_s: float, state: TrajState, current: Trajectory, mem: Memory, cfg: StepConfig,
                solve: Callable[[], object],
                check_tail: Callable[[Trajectory], tuple[bool, float, str]] | None = None) -> StepOut:
    """One leader step at time ``t_s`` (see the module docstring).

    Parameters
    ----------
    t_s : float
        Start time of the next plan, s.
    state : TrajState
        Where the next plan starts (the current plan's prediction, or the measured state).
    current : Trajectory
        The plan being flown.
    mem : Memory
    cfg : StepConfig
    solve : callable
        ``solve() -> LeaderResult`` (``LeaderPlanner.replan(t_s, state, current, goal)``), called only
        when a re-plan is due.
    check_tail : callable, optional
        ``check_tail(tail) -> (ok, min_clearance_m, reason)`` (``LeaderPlanner.check`` bound to the
        goal): with it a late solve flies the current plan's checked tail (:func:`late_leader_result`);
        without it a late solve is a failure.
    """
    if mem.at_goal:
        return StepOut(Action.AT_GOAL, None, mem, reason="hovering at the goal")
    if t_s < current.t0_s:
        return StepOut(Action.WAIT, None, mem, reason="the initial plan has not started")
    goal = np.asarray(cfg.goal_ned_m, float)
    brake = Trajectory.stop_from_state(state, HOVER_S, current.limits)
    stop_at = brake.sample(t_s + 30.0).pos_ned_m
    inside = (np.linalg.norm(stop_at - goal) <= cfg.goal_radius_m or np.linalg.norm(state.pos_ned_m - goal)
              <= cfg.goal_radius_m or t_s >= current.t_end_s)
    start = None
    reach_m = float(np.linalg.norm(stop_at - state.pos_ned_m)) + float(np.linalg.norm(state.vel_ned_mps)) * (
        cfg.goal_brake_window_s + 0.1)
    if inside or np.linalg.norm(state.pos_ned_m - goal) <= cfg.goal_radius_m + reach_m:
        # the best moment to brake comes before a later step could take it: brake now (from then)
        start = goal_brake_start(t_s, state, current, goal)
        inside = inside or (start is not None and start[1] <= cfg.goal_radius_m
                            and start[0] - t_s < cfg.goal_brake_window_s)
    if inside:
        return StepOut(Action.BRAKE_AT_GOAL, goal_brake(t_s, state, current, goal, start=start),
                       replace(mem, at_goal=True, hovering=True), reason="goal: brake to a hover")
    res = solve()
    if check_tail is not None:
        res = late_leader_result(res, t_s, current, cfg.max_solve_s, check_tail)
    failed = leader_solve_failed(res.status, float(res.solve_time_s), current.t_end_s - t_s, cfg.max_solve_s,
                                 cfg.tail_max_s)
    adopt = None
    if not failed and res.status is not SolveStatus.FALLBACK:
        adopt = res.trajectory
    return _after_solve(t_s, state, current, mem, res, failed, cfg, adopt, "replan")


def leader_lost(leader: PeerView, cfg: StepConfig) -> Action | None:
    """``None`` while the leader is followed; else ``LEADER_LOST_HOLD`` or ``LEADER_LOST_LAND``."""
    lost = (not leader.alive) or _age_over(leader.plan_age_s, cfg.leader_lost_s)
    if not lost:
        return None
    if cfg.leader_lost_land_at_once:
        return Action.LEADER_LOST_LAND
    age = leader.plan_age_s
    lost_for = math.inf if age is None or not math.isfinite(age) else max(0.0, age - cfg.leader_lost_s)
    return Action.LEADER_LOST_LAND if lost_for > cfg.leader_lost_land_after_s else Action.LEADER_LOST_HOLD


def acting_leader(me: str, peers: Sequence[PeerView], cfg: StepConfig) -> str | None:
    """After a leader loss with succession: the first vehicle of ``cfg.succession`` that is this one or
    a peer heard, alive and flying its formation (``None``: nobody can lead)."""
    by_name = {p.name: p for p in peers}
    for n in cfg.succession:
        if n == me:
            return me
        p = by_name.get(n)
        if p is not None and p.alive and p.planning and not _age_over(p.state_age_s, cfg.peer_stale_s):
            return n
    return None


def _on_to_goal(t_s: float, ref: Trajectory, cfg: StepConfig, boxes: Sequence[Box]) -> Trajectory:
    """A successor's reference that has come to a hover short of the goal (the lost leader's last plan
    was a stop-and-hover: its solves were failing, or it braked for something) goes on to the goal: the
    visibility-graph path round the static boxes (``companion.core.recovery``, inflated by
    ``recover_clearance_m``, at ``recover_speed_mps``) spliced onto it, so that it still starts at the
    formation start (the others' slots need the path behind it)."""
    from companion.core.history import History
    from companion.core.recovery import recovery_reference

    st = ref.sample(t_s)
    goal = np.asarray(cfg.goal_ned_m, float)
    if float(np.linalg.norm(st.vel_ned_mps)) > 1e-6 or np.linalg.norm(st.pos_ned_m - goal) <= cfg.goal_radius_m:
        return ref
    if t_s < ref.t_end_s and float(np.linalg.norm(ref.sample(ref.t_end_s).pos_ned_m - st.pos_ned_m)) > 1e-3:
        return ref   # at rest now but its plan moves on later
    alt_min = -cfg.lost.ground_z_ned_m + cfg.recover_clearance_m
    on = recovery_reference(t_s, st.pos_ned_m, st.yaw_rad, goal, boxes, cfg.recover_clearance_m,
                            cfg.recover_speed_mps, alt_min_m=alt_min, limits=ref.limits)
    h = History(ref)
    h.adopt(t_s, on)
    return h.composite()


def _braked_reference(t_s: float, ref: Trajectory, cfg: StepConfig) -> Trajectory:
    """The leader's goal braking applied to a reference flown by a successor (once: the braked
    reference ends in a hover)."""
    from companion.core.history import History

    st = ref.sample(t_s)
    if float(np.linalg.norm(st.vel_ned_mps)) < 1e-6 and t_s >= ref.t_end_s:
        return ref   # already braked: a hover
    brake = Trajectory.stop_from_state(st, HOVER_S, ref.limits)
    goal = np.asarray(cfg.goal_ned_m, float)
    if (np.linalg.norm(brake.sample(t_s + 30.0).pos_ned_m - goal) <= cfg.goal_radius_m
            or np.linalg.norm(st.pos_ned_m - goal) <= cfg.goal_radius_m or t_s >= ref.t_end_s):
        h = History(ref)
        h.adopt(t_s, goal_brake(t_s, st, ref, goal))
        return h.composite()
    return ref


def follower_step(t_s: float, state: TrajState, current: Trajectory, mem: Memory, cfg: StepConfig,
                  leader: PeerView, peers: Sequence[PeerView],
                  solve: Callable[[Trajectory, Obstacles, object], object], me: str = "",
                  solve_lead: Callable[[Trajectory, Obstacles, object], object] | None = None,
                  slot=None, boxes: Sequence[Box] = ()) -> StepOut:
    """One follower step at time ``t_s`` (see the module docstring).

    Parameters
    ----------
    t_s, state, current, mem, cfg
        As for :func:`leader_step`.
    leader : PeerView
        The leader (its plan is the composite of its flown history and current plan).
    peers : sequence of PeerView
        The other followers.
    solve : callable
        ``solve(leader_plan, obstacles, previous) -> FollowerResult`` (``FollowerMPC.solve`` with
        ``obstacles.plans`` as neighbours, ``obstacles.stopped_ned_m`` as stopped vehicles and
        ``obstacles.boxes`` as lost vehicles' regions and downwash columns).
    me : str
        This vehicle's name (succession).
    solve_lead : callable, optional
        Like ``solve`` for an MPC whose slot is the leader's own place (``Slot(0, 0, 0)``): how a
        successor flies the lost leader's plan. Required with ``cfg.succession``; with ``slot`` also how
        a stuck follower flies its recovery reference.
    slot : companion.core.follower.Slot, optional
        This follower's slot: with it (and ``solve_lead``) dead ends are watched and recovered from
        (``StepConfig.stuck_s``).
    boxes : sequence of Box
        The static boxes the recovery reference goes round.
    """
    lost = leader_lost(leader, cfg)
    if lost is not None and cfg.succession and (leader.plan is not None or mem.reference is not None):
        out = _succession_step(t_s, state, current, mem, cfg, leader, peers, solve, me, solve_lead, boxes)
        if out is not None:
            return out
    if lost is not None:
        plan, mem2 = _hover(mem, state, current.limits)
        why = "leader lost: landing" if lost is Action.LEADER_LOST_LAND else "leader lost: hovering in place"
        return StepOut(lost, plan, mem2, reason=why)
    obs = peer_obstacles([*peers, leader], t_s, cfg)   # every vehicle is an obstacle, the leader included
    if slot is not None and solve_lead is not None and leader.plan is not None:
        mem = _watch_dead_end(t_s, state, mem, cfg, leader.plan, slot, boxes)
        if mem.recovery is not None:
            res = solve_lead(mem.recovery, obs, mem.previous)
            failed = solve_failed(res.status, float(res.solve_time_s), cfg.max_solve_s)
            out = _after_solve(t_s, state, current, mem, res, failed, cfg, None if failed else res.trajectory,
                               "recovering: flying back to the slot")
            act = Action.RECOVER if out.action is Action.REPLAN else out.action
            return replace(out, action=act, obstacles=obs)
    res = solve(leader.plan, obs, mem.previous)
    failed = solve_failed(res.status, float(res.solve_time_s), cfg.max_solve_s)
    out = _after_solve(t_s, state, current, mem, res, failed, cfg, None if failed else res.trajectory, "mpc")
    return replace(out, obstacles=obs)


def _watch_dead_end(t_s: float, state: TrajState, mem: Memory, cfg: StepConfig, leader_plan: Trajectory,
                    slot, boxes: Sequence[Box]) -> Memory:
    """Start, go on with or end a recovery (see ``StepConfig.stuck_s``)."""
    from companion.core.follower import slot_target
    from companion.core.recovery import recovery_reference

    target = slot_target(leader_plan, slot, t_s).pos_ned_m
    err = float(np.linalg.norm(np.asarray(state.pos_ned_m) - target))
    if mem.recovery is not None:
        arrived = t_s >= float(mem.recovery.element_start_times_s[-1]) + 1.0   # its final hover: slot moved on
        if err <= cfg.recover_done_m or arrived or t_s - (mem.recovery_t_s or t_s) > cfg.recover_max_s:
            return replace(mem, recovery=None, recovery_t_s=None, stuck_err_m=None, stuck_t_s=None)
        return mem
    moving = float(np.linalg.norm(np.asarray(state.vel_ned_mps))) > cfg.stuck_speed_mps
    if err <= cfg.stuck_err_m or moving:
        return replace(mem, stuck_err_m=None, stuck_t_s=None)
    if mem.stuck_err_m is None or err < mem.stuck_err_m - cfg.stuck_progress_m:
        return replace(mem, stuck_err_m=err, stuck_t_s=t_s)
    if t_s - mem.stuck_t_s < cfg.stuck_s:
        return mem
    alt_min = -cfg.lost.ground_z_ned_m + cfg.recover_clearance_m   # never under the boxes through the ground
    ref = recovery_reference(t_s, state.pos_ned_m, state.yaw_rad, target, boxes, cfg.recover_clearance_m,
                             cfg.recover_speed_mps, alt_min_m=alt_min, limits=leader_plan.limits)
    return replace(mem, recovery=ref, recovery_t_s=t_s, stuck_err_m=None, stuck_t_s=None)


def _succession_step(t_s, state, current, mem, cfg, leader, peers, solve, me, solve_lead,
                     boxes: Sequence[Box] = ()) -> StepOut | None:
    """Leader lost with succession: lead (first in order) or follow whoever leads now; ``None`` when
    nobody can lead (the caller then holds / lands as without succession)."""
    acting = acting_leader(me, peers, cfg)
    if acting is None:
        return None
    everyone = [*peers, leader]   # the lost leader stays an obstacle (by what its autopilot does)
    if acting == me:
        if solve_lead is None:
            raise ValueError("follower_step: succession needs solve_lead")
        from companion.core.follower import Slot

        if mem.reference is None:   # just took over: a recovery towards its old slot no longer applies
            mem = replace(mem, recovery=None, recovery_t_s=None, stuck_err_m=None, stuck_t_s=None)
        ref = mem.reference if mem.reference is not None else leader.plan
        ref = _braked_reference(t_s, _on_to_goal(t_s, ref, cfg, boxes), cfg)
        mem = replace(mem, reference=ref)
        obs = peer_obstacles(everyone, t_s, cfg)
        # dead ends as a follower's: stuck beside its reference (it went round a lost vehicle's region that
        # covered the goal, and cannot fly sideways) it flies the visibility-graph way back to it
        mem = _watch_dead_end(t_s, state, mem, cfg, ref, Slot(0.0, 0.0, 0.0), boxes)
        res = solve_lead(mem.recovery if mem.recovery is not None else ref, obs, mem.previous)
        failed = solve_failed(res.status, float(res.solve_time_s), cfg.max_solve_s)
        out = _after_solve(t_s, state, current, mem, res, failed, cfg, None if failed else res.trajectory,
                           "leading after the leader loss" if mem.recovery is None
                           else "leading after the leader loss: recovering to the reference")
        act = Action.SUCCEED if out.action is Action.REPLAN else out.action
        return replace(out, action=act, obstacles=obs, lead_plan=ref, acting_leader=me,
                       reason=out.reason if act is not Action.SUCCEED else f"leader lost: {me} leads")
    view = next(p for p in peers if p.name == acting)
    # a successor publishes the lost leader's composite plan, which starts at the formation start like
    # the leader's: until it does (at most one period), hold as without succession
    leading = (view.plan is not None and leader.plan is not None
               and view.plan.t0_s <= leader.plan.t0_s + 1e-6)
    if not leading or _age_over(view.plan_age_s, cfg.leader_lost_s):
        return None
    rest = [p for p in peers if p.name != acting]
    obs = peer_obstacles([*rest, leader, view], t_s, cfg)
    res = solve(view.plan, obs, mem.previous)
    failed = solve_failed(res.status, float(res.solve_time_s), cfg.max_solve_s)
    out = _after_solve(t_s, state, current, replace(mem, reference=None), res, failed, cfg,
                       None if failed else res.trajectory, f"mpc (following {acting})")
    return replace(out, obstacles=obs, acting_leader=acting)
