"""Failsafe decisions of the companion service (pure: ages, statuses and times are arguments).

Every rule is a small function from what the service measured (ages in seconds of local monotonic time,
liveliness, solve outcomes) and the vehicle's configuration (``TimeoutsConfig``, ``FailsafeConfig``) to
an Enum decision. The service (``companion/onboard/service.py``) reads the clocks, calls these functions and acts;
nothing here reads a clock, logs or raises for a decision.

Rules (the README's failsafe table, docs/ARCHITECTURE.md "Companion service")
-----------------------------------------------------------------------------
``link_action``
    No autopilot heartbeat for more than ``timeouts.link_loss_s`` of the autopilot's time (a slower than
    real-time simulator stretches the local wait, up to ``timeouts.link_loss_max_s``) -> ``STOP_COMMANDING``: the companion
    sends nothing more and the autopilot's own offboard-loss failsafe (PX4 ``COM_OF_LOSS_T`` then
    ``COM_OBL_RC_ACT``) takes over.
``leader_action`` (followers)
    The leader's plan older than ``timeouts.leader_lost_s`` or its liveliness token gone -> the configured
    ``failsafe.on_leader_lost``: ``HOLD`` (hover in place, then ``LAND`` once it has been lost for
    ``failsafe.leader_lost_land_after_s`` more) or ``LAND`` at once. A leader heard again is followed again.
``mpc_action``
    After a failed solve (unusable status, a ``FALLBACK``, or slower than ``timeouts.max_solve_s``) the
    vehicle flies the tail of its last good plan for at most ``failsafe.mpc_tail_max_s`` (``TAIL``), then
    hovers for ``failsafe.mpc_hover_s`` (``HOVER``), then lands (``LAND``); a good solve ends it.
``classify_peer``
    A peer whose state is fresh (``<= timeouts.peer_stale_s``), whose liveliness token exists, which is
    flying its formation (not ``STOPPED``/holding) and whose plan is fresh (``<= timeouts.plan_stale_s``)
    is ``PREDICTED`` (its plan is used, eq. 6.3). A peer heard before but stale, dead, stopped or without
    a fresh plan is a ``STOPPED_OBSTACLE`` at its last known position (thesis 7.3). Never heard: ``UNKNOWN``.
``fence_action``
    Inside the geofence (or none configured) -> ``INSIDE``; outside -> ``HOLD`` (leave offboard through the
    autopilot's hold), and ``LAND`` once it has been outside for ``land_after_s``
    (``failsafe.geofence_land_after_s``). Reported as ``Failsafe.GEOFENCE``.

The formation-level rules (which peers are obstacles, the MPC failure ladder, leader lost) live in the
pure ``companion.core.formation`` (the step the service and the fast loop share); the functions here
adapt them to the config dataclasses.

``decide`` combines them with a fixed priority: link loss > control taken by someone else > geofence >
leader lost > MPC failure > normal flight, and returns one ``Decision`` with the ``messages.Failsafe``
that the status message reports.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

from companion.core import formation
from companion.core.formation import PeerUse
from companion.onboard.config import FailsafeConfig, Geofence, LeaderLostAction, TimeoutsConfig
from companion.onboard.messages import Failsafe, Phase
from companion.onboard.vehicle_clock import vehicle_timeout_s
from companion.core.results import SolveStatus


class LinkAction(enum.Enum):
    CONTINUE = "continue"
    STOP_COMMANDING = "stop_commanding"


class LeaderAction(enum.Enum):
    FOLLOW = "follow"   # the leader's plan is fresh: fly the formation
    HOLD = "hold"       # leader lost: hover in place (in offboard), waiting for it to come back
    LAND = "land"       # leader lost too long (or on_leader_lost = land)


class MpcAction(enum.Enum):
    PLAN = "plan"       # the last solve was good: fly its plan
    TAIL = "tail"       # fly the tail of the last good plan
    HOVER = "hover"     # then stop and hover
    LAND = "land"       # then land


class FenceAction(enum.Enum):
    INSIDE = "inside"
    HOLD = "hold"
    LAND = "land"


class Action(enum.Enum):
    """What the service does next (the outcome of ``decide``)."""

    FLY = "fly"                          # fly the current plan (normal flight or MPC tail)
    HOVER = "hover"                      # stop and hover in place, still in offboard
    HOLD = "hold"                        # leave offboard through the autopilot's HOLD
    LAND = "land"                        # leave offboard through LAND
    STOP_COMMANDING = "stop_commanding"  # send nothing more (link lost / control taken)


# Phases in which a peer is not flying its formation plan (it is an obstacle, not a planner).
NOT_PLANNING_PHASES = frozenset({Phase.STOPPED, Phase.HOLD, Phase.LANDING, Phase.LANDED})


def _age_over(age_s: float | None, limit_s: float) -> bool:
    """``None`` (never received) or NaN counts as infinitely old."""
    return age_s is None or not (age_s <= limit_s)


def link_timeout_s(timeouts: TimeoutsConfig, vehicle_rate: float = 1.0) -> float:
    """Local seconds of heartbeat silence that mean link loss: ``link_loss_s`` of vehicle time at the
    autopilot clock's ``vehicle_rate``, at most ``link_loss_max_s``, never below ``link_loss_s``."""
    return vehicle_timeout_s(timeouts.link_loss_s, timeouts.link_loss_max_s, vehicle_rate)


def link_action(heartbeat_age_s: float | None, timeouts: TimeoutsConfig, vehicle_rate: float = 1.0) -> LinkAction:
    """Rule 1: autopilot heartbeat older than :func:`link_timeout_s` (or never) -> stop commanding."""
    return (LinkAction.STOP_COMMANDING if _age_over(heartbeat_age_s, link_timeout_s(timeouts, vehicle_rate))
            else LinkAction.CONTINUE)


def leader_action(plan_age_s: float | None, alive: bool, timeouts: TimeoutsConfig,
                  failsafe: FailsafeConfig) -> LeaderAction:
    """Rule 2: a follower's reaction to the age of the leader's plan (s) and its liveliness.

    The time the leader has been lost is ``plan_age_s - leader_lost_s`` (a dead leader's last plan keeps
    ageing as well, so liveliness only makes the loss count earlier, never longer).
    """
    cfg = formation.StepConfig((0.0, 0.0, 0.0), 0.0, leader_lost_s=timeouts.leader_lost_s,
                               leader_lost_land_after_s=failsafe.leader_lost_land_after_s,
                               leader_lost_land_at_once=failsafe.on_leader_lost is LeaderLostAction.LAND)
    a = formation.leader_lost(formation.PeerView("leader", None, None, None, plan_age_s, alive=alive), cfg)
    return {None: LeaderAction.FOLLOW, formation.Action.LEADER_LOST_HOLD: LeaderAction.HOLD}.get(
        a, LeaderAction.LAND)


def solve_failed(status: SolveStatus, solve_s: float, timeouts: TimeoutsConfig) -> bool:
    """A solve counts as failed when its plan is not usable, is a fallback (the previous tail), or it
    took longer than ``max_solve_s`` (``formation.solve_failed``)."""
    return formation.solve_failed(status, solve_s, timeouts.max_solve_s)


def leader_solve_failed(status: SolveStatus, solve_s: float, plan_remaining_s: float,
                        timeouts: TimeoutsConfig, failsafe: FailsafeConfig) -> bool:
    """The leader's version of :func:`solve_failed`.

    A leader's ``FALLBACK`` is the checked tail of its previous plan (``formation.leader_solve_failed``).
    """
    return formation.leader_solve_failed(status, solve_s, plan_remaining_s, timeouts.max_solve_s,
                                         failsafe.mpc_tail_max_s)


def mpc_action(last_failed: bool, since_last_good_s: float | None, failsafe: FailsafeConfig) -> MpcAction:
    """Rule 3: escalation after failed solves. ``since_last_good_s``: time since the last good solve
    (``None``: there never was one, so there is no tail to fly)."""
    a = formation.ladder(last_failed, since_last_good_s, failsafe.mpc_tail_max_s, failsafe.mpc_hover_s)
    return {formation.Action.REPLAN: MpcAction.PLAN, formation.Action.TAIL: MpcAction.TAIL,
            formation.Action.HOVER: MpcAction.HOVER}.get(a, MpcAction.LAND)


def classify_peer(state_age_s: float | None, plan_age_s: float | None, alive: bool, phase: Phase | None,
                  timeouts: TimeoutsConfig) -> PeerUse:
    """Rule 4: how a peer enters this vehicle's plan (ages in s; ``None``: never received)."""
    return formation.classify_peer(state_age_s, plan_age_s, alive, phase not in NOT_PLANNING_PHASES,
                                   timeouts.peer_stale_s, timeouts.plan_stale_s)


def fence_action(fence: Geofence | None, pos_ned_m, outside_for_s: float, land_after_s: float) -> FenceAction:
    """Rule 5: geofence. ``outside_for_s``: how long the vehicle has been outside (0 when just found)."""
    if fence is None or fence.contains(pos_ned_m):
        return FenceAction.INSIDE
    return FenceAction.LAND if outside_for_s > land_after_s else FenceAction.HOLD


@dataclass(frozen=True)
class SafetyInputs:
    """Everything ``decide`` looks at (ages in seconds).

    Attributes
    ----------
    heartbeat_age_s : float or None
        Since the last autopilot heartbeat.
    control_taken : bool
        The autopilot left offboard on its own (pilot, its failsafe, another GCS).
    fence : FenceAction
        From ``fence_action``.
    leader : LeaderAction
        From ``leader_action`` (``FOLLOW`` for the leader itself).
    mpc : MpcAction
        From ``mpc_action``.
    vehicle_rate : float
        The autopilot clock's rate against local time (``VehicleClock.rate``; 1 on real hardware).
    """

    heartbeat_age_s: float | None
    control_taken: bool = False
    fence: FenceAction = FenceAction.INSIDE
    leader: LeaderAction = LeaderAction.FOLLOW
    mpc: MpcAction = MpcAction.PLAN
    vehicle_rate: float = 1.0


@dataclass(frozen=True)
class Decision:
    """The combined decision: what to do, which failsafe the status reports, and why."""

    action: Action
    failsafe: Failsafe
    reason: str


def decide(inp: SafetyInputs, timeouts: TimeoutsConfig) -> Decision:
    """Combine the rules with their priority (see the module docstring)."""
    if link_action(inp.heartbeat_age_s, timeouts, inp.vehicle_rate) is LinkAction.STOP_COMMANDING:
        return Decision(Action.STOP_COMMANDING, Failsafe.LINK_LOST,
                        f"no autopilot heartbeat for > {link_timeout_s(timeouts, inp.vehicle_rate):.3g} s")
    if inp.control_taken:
        return Decision(Action.STOP_COMMANDING, Failsafe.AUTOPILOT, "the autopilot left offboard: never fight it")
    if inp.fence is FenceAction.LAND:
        return Decision(Action.LAND, Failsafe.GEOFENCE, "outside the geofence too long: landing")
    if inp.fence is FenceAction.HOLD:
        return Decision(Action.HOLD, Failsafe.GEOFENCE, "outside the geofence: holding")
    if inp.leader is LeaderAction.LAND:
        return Decision(Action.LAND, Failsafe.LEADER_LOST, "leader lost")
    if inp.leader is LeaderAction.HOLD:
        return Decision(Action.HOVER, Failsafe.LEADER_LOST, "leader lost: hovering in place")
    if inp.mpc is MpcAction.LAND:
        return Decision(Action.LAND, Failsafe.MPC_LAND, "solves failing: landing")
    if inp.mpc is MpcAction.HOVER:
        return Decision(Action.HOVER, Failsafe.MPC_HOVER, "solves failing: hovering")
    if inp.mpc is MpcAction.TAIL:
        return Decision(Action.FLY, Failsafe.MPC_TAIL, "solve failed: flying the last plan's tail")
    return Decision(Action.FLY, Failsafe.NONE, "ok")


def step_config(goal_ned_m, goal_radius_m: float, timeouts: TimeoutsConfig, failsafe: FailsafeConfig,
                limits=None, ground_alt_m: float = 0.0, succession=(),
                downwash: formation.Downwash | None = None, lost_overrides=None) -> formation.StepConfig:
    """The formation step's thresholds (``companion.core.formation.StepConfig``) from the config; a lost
    peer is assumed to have the fleet's ``[limits]`` speeds (``limits``: a ``LimitsConfig``) and the rest of
    ``companion.core.lost.LostLimits`` from ``lost_overrides`` (the config's ``[lost]``);
    ``succession``: the follower order used with ``on_leader_lost = "succeed"``; ``downwash``: the
    scenario's downwash column (``formation.downwash_of``)."""
    from companion.core.lost import LostLimits

    speeds = {} if limits is None else dict(v_xy_max_mps=limits.v_xy_max_mps, v_up_max_mps=limits.v_up_max_mps,
                                            v_down_max_mps=limits.v_down_max_mps)
    lost = LostLimits(**{**dict(lost_overrides or {}), **speeds, "ground_z_ned_m": -float(ground_alt_m)})
    return formation.StepConfig(
        tuple(float(x) for x in goal_ned_m), float(goal_radius_m), lost=lost, peer_stale_s=timeouts.peer_stale_s,
        plan_stale_s=timeouts.plan_stale_s, leader_lost_s=timeouts.leader_lost_s,
        leader_lost_land_after_s=failsafe.leader_lost_land_after_s,
        leader_lost_land_at_once=failsafe.on_leader_lost is LeaderLostAction.LAND,
        tail_max_s=failsafe.mpc_tail_max_s, hover_s=failsafe.mpc_hover_s, escape_max_s=failsafe.mpc_escape_max_s,
        max_solve_s=timeouts.max_solve_s,
        succession=tuple(succession) if failsafe.on_leader_lost is LeaderLostAction.SUCCEED else (),
        downwash=formation.Downwash() if downwash is None else downwash)


_STEP_DECISIONS = {
    formation.Action.TAIL: (Action.FLY, Failsafe.MPC_TAIL),
    formation.Action.HOVER: (Action.HOVER, Failsafe.MPC_HOVER),
    formation.Action.LAND: (Action.LAND, Failsafe.MPC_LAND),
    formation.Action.LEADER_LOST_HOLD: (Action.HOVER, Failsafe.LEADER_LOST),
    formation.Action.LEADER_LOST_LAND: (Action.LAND, Failsafe.LEADER_LOST),
    formation.Action.SUCCEED: (Action.FLY, Failsafe.LEADER_LOST),
}


def decision_from_step(action: formation.Action, reason: str) -> Decision:
    """The ``Decision`` (action and reported failsafe) of a formation step's ``Action``."""
    act, fs = _STEP_DECISIONS.get(action, (Action.FLY, Failsafe.NONE))
    return Decision(act, fs, reason if fs is not Failsafe.NONE else "ok")
