"""The fast closed loop: the whole formation flown without MAVLink, many times faster than real time.

What it models
--------------
- Simulated time advances in steps of ``min(leader_period, follower_period)``. Every vehicle *executes its
  current plan exactly*: its state at time ``t`` is its plan sampled at ``t`` (the plant is replaced by a
  perfect tracker of the element model; the SITL loop is where the real dynamics live). Optional
  ``tracking_noise_m``: the state handed to a planner at a re-plan gets a Gaussian position error (seeded),
  and the new plan starts from that perturbed state, so the flown path carries a bounded, random tracking
  error of that size. Zero by default.
- Every ``leader_period_s`` / ``follower_period_s`` each vehicle takes one formation step
  (``companion.core.formation``, the same rules as the deployed service): the leader brakes to a hover
  once its stopping point is in the goal zone, else re-plans (``LeaderPlanner.replan`` from its state
  sampled on its own plan); every follower solves its MPC with the leader's flown history plus plan and
  the other followers' latest predicted trajectories (as published at the *start* of the step: all
  followers plan concurrently, as on separate computers), stopped vehicles' positions as obstacles.
- Moving boxes (``velocity_mps``): the followers' MPC sees each at its predicted positions at its own
  sample times (like a neighbour's plan); the leader plans against each as the static box covering its
  predicted positions while its plan passes near it (``companion.core.obstacles.windowed_boxes``) and
  checks its plans against where the box is at each sample's time.
- Faults: ``stop`` freezes the vehicle where it is at ``at_s`` (hover in place); from then on it publishes
  no plan and the others see it only as a stopped obstacle (thesis 7.3).
- Failed solves follow the formation step's ladder (checked fallback or tail, then hover, then land); a
  vehicle told to land leaves the formation where it is (a stopped obstacle, no longer waited for). Slow
  solves never count as failed here: the wall-clock budgets are lifted (``reproducible``).
- Start: every vehicle hovers at its start position lifted to the formation's start altitude (followers
  ``+ r`` of their slot), yaw ``[formation].start_yaw_deg``. Take-off is the SITL loop's job.
- End: the leader is within ``goal.radius_m`` of the goal and every active follower within
  ``goal.follower_tolerance_m`` of its slot target, continuously for ``goal.settle_s``; or the time limit.
  (``companion.core.arrival``, as the leader's companion and the metrics decide it.)
  With ``FastLoopSettings.land`` the formation then lands (landing offsets, descent) and the record
  goes on until every vehicle rests on the ground.

Pure code: simulated time is a variable here; the wall clock is read only to measure solve times and the
real-time factor. Progress goes to an optional callback (the CLI draws it).
"""
from __future__ import annotations

import dataclasses
import enum
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from companion.core import formation
from companion.core.arrival import arrival
from companion.core.elements import Trajectory, TrajState
from companion.core.history import History
from companion.core.lost import LostLimits, PeerMode
from companion.core.results import SolveStatus
from companion.onboard import codecache
from companion.onboard.solve_timing import SolveTimer
from companion.scenario import FaultKind, Role, Scenario, Slot

log = logging.getLogger(__name__)

_HOVER_S = formation.HOVER_S


class LoopOutcome(enum.Enum):
    """How a fast-loop flight ended."""

    REACHED = "reached"          # leader at the goal, followers in their slots, settled
    TIME_LIMIT = "time_limit"    # simulated time ran out first
    NO_PATH = "no_path"          # the leader found no initial plan: nothing flew


@dataclass(frozen=True)
class FastLoopSettings:
    """Knobs of the fast loop (``None``: take the scenario's value).

    Attributes
    ----------
    leader_period_s, follower_period_s : float or None
        Re-plan periods, s (default ``[planner]`` of the scenario).
    record_dt_s : float
        Sampling of the recorded time series, s.
    tracking_noise_m : float
        Standard deviation of the position error injected at each re-plan, m (0: perfect tracking).
    seed : int
        Seed of the noise generator.
    time_limit_s : float or None
        Simulated flight-time limit, s (default ``goal.time_limit_s``).
    succession : tuple of str
        Leader loss with succession (``companion.core.formation``): the followers in the order they take
        over (empty: the followers hold, then land, as ``on_leader_lost = "hold"``).
    land : bool
        After the formation has arrived, fly the landing too (``companion.core.landing``: stacked
        vehicles move sideways by their landing offset, then everybody descends to the ground) and record
        it, so that the metrics check the touch-downs (vehicle contacts while landing).
    reproducible : bool
        Lift the planners' wall-clock budgets (leader ``max_solve_time_s``, follower ``time_budget_s``)
        so that only their iteration caps bound a solve: the flight is then the same on a loaded and on
        an idle machine (the budgets otherwise make solves, hence flights, depend on CPU load).
    """

    leader_period_s: float | None = None
    follower_period_s: float | None = None
    record_dt_s: float = 0.05
    tracking_noise_m: float = 0.0
    seed: int = 0
    time_limit_s: float | None = None
    reproducible: bool = True
    succession: tuple[str, ...] = ()
    land: bool = False

    def __post_init__(self):
        for name in ("leader_period_s", "follower_period_s", "time_limit_s"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"FastLoopSettings.{name} must be > 0, got {v}")
        if not self.record_dt_s > 0 or self.tracking_noise_m < 0:
            raise ValueError("FastLoopSettings: record_dt_s must be > 0 and tracking_noise_m >= 0")


@dataclass(frozen=True)
class VehicleTrack:
    """Recorded time series of one vehicle (NED metres, seconds, radians)."""

    name: str
    t_s: np.ndarray          # (n,)
    pos_ned_m: np.ndarray    # (n, 3)
    vel_ned_mps: np.ndarray  # (n, 3)
    yaw_rad: np.ndarray      # (n,)


@dataclass(frozen=True)
class PlanRecord:
    """A plan a vehicle adopted (published) at ``t_s``."""

    vehicle: str
    t_s: float
    trajectory: Trajectory


@dataclass(frozen=True)
class SolveRecord:
    """Statistics of one planner/MPC solve."""

    vehicle: str
    t_s: float
    status: SolveStatus
    solve_time_s: float
    iterations: int
    min_clearance_m: float
    message: str = ""
    kind: str = "replan"   # "initial" (the leader's one-off plan), "replan", "non_solve" (arriving: no optimisation)
    wall_time_s: float = math.nan   # the planner call timed around it by its caller (``SolveTimer``); nan: untimed
    cpu_time_s: float = math.nan    # the calling thread's CPU time over that call


@dataclass(frozen=True)
class FlightRecord:
    """Everything a flight produced; ``companion.ground.report`` turns it into ``flight.png``/``metrics.json``.

    Attributes
    ----------
    scenario : Scenario
    loop : str
        ``"fast"`` here (the SITL loop produces the same record).
    outcome : LoopOutcome
    tracks : tuple of VehicleTrack
        In the scenario's vehicle order.
    plans, solves : tuple
        Every adopted plan and every solve, in time order.
    leader_initial : Trajectory or None
        The leader's initial trajectory (thesis figures' "Initial trajectory").
    leader_path_ned_m : np.ndarray or None
        The leader's visibility-graph path, (k, 3).
    stop_times_s : mapping
        Vehicle name -> time of its ``stop`` fault.
    duration_s : float
        Simulated flight time, s.
    wall_time_s : float
        Wall-clock time of the flight loop, s (after the set-up).
    settings : FastLoopSettings
    setup_time_s : float
        Wall-clock time of the set-up: building the solvers and the leader's initial plan, s.
    landing_t_s : float or None
        When the recorded landing starts (``FastLoopSettings.land``; ``None``: the record ends at the
        goal). Goal and formation metrics are taken at this time, contacts over the whole record.
    """

    scenario: Scenario
    loop: str
    outcome: LoopOutcome
    tracks: tuple[VehicleTrack, ...]
    plans: tuple[PlanRecord, ...]
    solves: tuple[SolveRecord, ...]
    leader_initial: Trajectory | None
    leader_path_ned_m: np.ndarray | None
    stop_times_s: Mapping[str, float]
    duration_s: float
    wall_time_s: float
    settings: FastLoopSettings = FastLoopSettings()
    setup_time_s: float = 0.0
    landing_t_s: float | None = None

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second of the flight loop (set-up excluded)."""
        return self.duration_s / self.wall_time_s if self.wall_time_s > 0 else math.inf

    def track(self, name: str) -> VehicleTrack:
        return next(t for t in self.tracks if t.name == name)


@dataclass(frozen=True)
class Progress:
    """What the loop reports to its progress callback after each step."""

    t_s: float
    time_limit_s: float
    leader_goal_distance_m: float
    n_solves: int
    n_failed: int


# ----------------------------------------------------------------------------------------------------
# slot targets from a flown path (independent of the follower MPC's own implementation)


def slot_target_from_track(t_hist: np.ndarray, pos_hist: np.ndarray, yaw_hist: np.ndarray, slot: Slot,
                           t_s: float) -> np.ndarray:
    """Desired follower position (thesis eq. 6.1) from the leader's *flown* history, NED metres.

    The leader state is taken where its travelled 3D arc length was ``p`` metres less than at ``t_s``
    (linear interpolation of the recorded samples); before the start, the path is extended straight back
    from the start along the start heading. Offset ``q`` to the right of that heading, ``r`` up.
    """
    t_hist = np.asarray(t_hist, float)
    pos_hist = np.asarray(pos_hist, float)
    yaw_hist = np.asarray(yaw_hist, float)
    seg = np.linalg.norm(np.diff(pos_hist, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_now = float(np.interp(t_s, t_hist, s))
    s_back = s_now - slot.p_m
    if s_back >= 0.0:
        k = int(np.clip(np.searchsorted(s, s_back, side="right") - 1, 0, len(s) - 2)) if len(s) > 1 else 0
        if len(s) > 1 and s[k + 1] > s[k]:
            w = (s_back - s[k]) / (s[k + 1] - s[k])
        else:
            w = 0.0
        k1 = min(k + 1, len(s) - 1)
        base = (1 - w) * pos_hist[k] + w * pos_hist[k1]
        yaw = (1 - w) * yaw_hist[k] + w * yaw_hist[k1]
    else:
        yaw = float(yaw_hist[0])
        base = pos_hist[0] + s_back * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return base + np.array([-slot.q_m * math.sin(yaw), slot.q_m * math.cos(yaw), -slot.r_m])


# ----------------------------------------------------------------------------------------------------
# the loop


@dataclass
class _Vehicle:
    name: str
    role: Role
    plan: Trajectory
    slot: Slot | None = None
    mpc: object = None
    previous: object = None
    stopped: bool = False
    memory: formation.Memory = formation.Memory(last_good_t_s=0.0)
    failsafe: str = ""
    published: Trajectory | None = None   # what it publishes as its plan when it differs (a successor)
    last_published: Trajectory | None = None   # its last plan before it stopped
    stop_t_s: float = math.inf
    lead_mpc: object = None
    samples: list = field(default_factory=list)


def _view(veh: _Vehicle, t: float) -> formation.PeerView:
    """What the others know of ``veh`` at ``t``: everything, fresh, unless it stopped (then it publishes
    nothing: its last state, as old as its stop, is all they have)."""
    pos = veh.plan.sample(t).pos_ned_m
    if veh.stopped:   # it switched its autopilot to hold and went silent once at rest
        age = t - veh.stop_t_s
        return formation.PeerView(veh.name, pos, age, veh.last_published, age, alive=False, planning=False,
                                  is_leader=veh.role is Role.LEADER, vel_ned_mps=np.zeros(3),
                                  mode=PeerMode.HOLD)
    plan = veh.published if veh.published is not None else veh.plan
    return formation.PeerView(veh.name, pos, 0.0, plan, 0.0, is_leader=veh.role is Role.LEADER)


def _failsafe_stop(veh: _Vehicle, t: float, reason: str) -> None:
    """A vehicle whose formation step says land leaves the formation: in the fast loop it hovers where it
    is (a stopped obstacle to the others) and is no longer waited for."""
    st = veh.plan.sample(t)
    veh.last_published = veh.plan
    veh.plan = Trajectory.hover(t, st.pos_ned_m, st.yaw_rad, _HOVER_S)
    veh.stopped, veh.stop_t_s = True, t
    veh.failsafe = reason
    log.warning("t=%.2f s: %s leaves the formation: %s", t, veh.name, reason)


def _start_states(scenario: Scenario) -> dict[str, tuple[np.ndarray, float]]:
    out = {}
    for v in scenario.vehicles:
        p = scenario.hover_start_ned_m(v.name)
        out[v.name] = (p, scenario.start_yaw_rad)
    return out


def run(scenario: Scenario, settings: FastLoopSettings = FastLoopSettings(),
        progress: Callable[[Progress], None] | None = None,
        leader_settings=None, follower_settings=None) -> FlightRecord:
    """Fly ``scenario`` in the fast loop and return the ``FlightRecord``.

    Parameters
    ----------
    scenario : Scenario
    settings : FastLoopSettings
    progress : callable, optional
        Called with a ``Progress`` after every step.
    leader_settings, follower_settings : optional
        Override the settings built from the scenario's ``[planner.*]`` tables.
    """
    from companion.core.follower import FollowerMPC
    from companion.core.follower import Slot as MpcSlot
    from companion.core.leader import LeaderPlanner

    wall0 = time.perf_counter()
    rng = np.random.default_rng(settings.seed)
    lp = settings.leader_period_s or scenario.leader_period_s
    fp = settings.follower_period_s or scenario.follower_period_s
    t_limit = settings.time_limit_s or scenario.goal.time_limit_s
    step = min(lp, fp)
    goal = np.asarray(scenario.goal.pos_ned_m, float)
    ls = leader_settings if leader_settings is not None else scenario.leader_settings()
    fs = follower_settings if follower_settings is not None else scenario.follower_settings()
    if settings.reproducible:
        ls = _without_wall_budget(ls, "max_solve_time_s")
        fs = _without_wall_budget(fs, "time_budget_s")

    starts = _start_states(scenario)
    vehicles: dict[str, _Vehicle] = {}
    for v in scenario.vehicles:
        p, yaw = starts[v.name]
        vehicles[v.name] = _Vehicle(v.name, v.role, Trajectory.hover(0.0, p, yaw, _HOVER_S), v.slot)

    plans: list[PlanRecord] = []
    solves: list[SolveRecord] = []
    stop_times: dict[str, float] = {}

    timer = SolveTimer()   # wall and CPU time of every planner call (SolveRecord.wall_time_s / cpu_time_s)

    def record_solve(name, t, res, kind=None):
        spent = timer.take()
        solves.append(SolveRecord(name, t, res.status, float(res.solve_time_s), int(res.iterations),
                                  float(getattr(res, "min_clearance_m", math.nan)),
                                  str(getattr(res, "message", "")), kind or solve_kind(res),
                                  math.nan if spent is None else spent.wall_s,
                                  math.nan if spent is None else spent.cpu_s))

    def perturbed(st: TrajState) -> TrajState:
        if settings.tracking_noise_m <= 0:
            return st
        return TrajState(st.t_s, st.pos_ned_m + rng.normal(0.0, settings.tracking_noise_m, 3),
                         st.vel_ned_mps, st.acc_ned_mps2, st.yaw_rad, st.yaw_rate_radps)

    # -- leader's initial plan --------------------------------------------------------------------
    leader_name = scenario.leader.name
    leader = vehicles[leader_name]
    # moving boxes: the leader plans against where they will be as it passes (it predicts them itself at
    # every plan, companion.core.obstacles.windowed_boxes); the time base is the flight's (box epoch 0)
    planner = LeaderPlanner(ls, scenario.obstacles)
    p0, yaw0 = starts[leader_name]
    res = timer.wrap(planner.initial_plan)(0.0, p0, yaw0, goal)
    record_solve(leader_name, 0.0, res, "initial")
    leader_initial = getattr(res, "initial_trajectory", None)
    leader_path = getattr(res, "path_ned_m", None)
    if not res.status.usable:
        log.error("leader found no initial plan: %s %s", res.status, getattr(res, "message", ""))
        tracks = tuple(_finish_track(v.name, [(0.0, *_sample_row(vehicles[v.name].plan, 0.0))])
                       for v in scenario.vehicles)
        return FlightRecord(scenario, "fast", LoopOutcome.NO_PATH, tracks, tuple(plans), tuple(solves),
                            leader_initial, leader_path, {}, 0.0, time.perf_counter() - wall0, settings)
    leader.plan = res.trajectory
    plans.append(PlanRecord(leader_name, 0.0, res.trajectory))

    radii = {v.name: v.radius_m for v in scenario.vehicles}
    for v in scenario.followers:
        veh = vehicles[v.name]
        # each follower knows its own size; the others are assumed as large as the largest of them
        others = max((r for n, r in radii.items() if n != v.name), default=v.radius_m)
        fs_v = dataclasses.replace(fs, radius_m=v.radius_m, neighbour_radius_m=others) \
            if hasattr(fs, "radius_m") else fs
        veh.mpc = FollowerMPC(fs_v, MpcSlot(v.slot.p_m, v.slot.q_m, v.slot.r_m), scenario.follower_boxes(),
                               compiled=codecache.loader(fs_v.compiled))

    # The followers need the leader's trajectory over the last p metres it flew (slot_target), not only
    # its plan from now on: ``history`` holds the executed elements since t = 0, spliced exactly (the new
    # plan starts from the state and speeds the old one had at the splice time).
    history = History(leader.plan)
    # the fast loop's formation step: the service's rules, with the budgets lifted (no slow solves)
    step_cfg = formation.StepConfig(tuple(goal), scenario.goal.radius_m,
                                    max_solve_s=math.inf if settings.reproducible else 1.0e3,
                                    succession=tuple(settings.succession),
                                    lost=dataclasses.replace(LostLimits(), ground_z_ned_m=scenario.ground_z_ned_m),
                                    downwash=formation.downwash_of(scenario))
    acting: dict[str, str | None] = {"name": None}

    setup_s = time.perf_counter() - wall0
    wall1 = time.perf_counter()
    faults = sorted((f for f in scenario.faults if f.kind is FaultKind.STOP), key=lambda f: f.at_s)
    t = 0.0
    next_leader = lp
    next_follower = 0.0
    arrived_since: float | None = None
    outcome = LoopOutcome.TIME_LIMIT
    n_failed = 0
    # recording grid: every record_dt, sampled from the plan that was current then
    rec_dt = settings.record_dt_s
    next_rec = 0.0

    def leader_hist():
        s = leader.samples
        return (np.array([r[0] for r in s]), np.array([r[1] for r in s]), np.array([r[3] for r in s]))

    while True:
        # -- faults due now ---------------------------------------------------------------------------
        while faults and faults[0].at_s <= t + 1e-9:
            f = faults.pop(0)
            veh = vehicles[f.vehicle]
            if not veh.stopped:
                st = veh.plan.sample(t)
                veh.last_published = history.composite() if veh is leader else veh.plan
                veh.plan = Trajectory.hover(t, st.pos_ned_m, st.yaw_rad, _HOVER_S)
                veh.stopped, veh.stop_t_s = True, t
                stop_times[veh.name] = t
                log.info("t=%.2f s: %s stopped (fault)", t, veh.name)

        # -- leader: the formation step decides (goal braking, re-plan, failure ladder) ---------------
        if not leader.stopped and t >= next_leader - 1e-9:
            next_leader += lp
            st = perturbed(leader.plan.sample(t))
            timer.take()
            out = formation.leader_step(t, st, leader.plan, leader.memory, step_cfg,
                                        timer.wrap(lambda: planner.replan(t, st, leader.plan, goal)),
                                        check_tail=lambda tail: planner.check(tail, goal))
            leader.memory = out.memory
            if out.result is not None:
                record_solve(leader_name, t, out.result)
                n_failed += int(out.failed)
            if out.plan is not None:
                leader.plan = out.plan
                history.adopt(t, leader.plan)
                plans.append(PlanRecord(leader_name, t, leader.plan))
            if out.action in formation.LANDING_ACTIONS:
                _failsafe_stop(leader, t, out.reason)

        # -- followers (concurrently: all see the plans published before this step) ------------------
        if t >= next_follower - 1e-9:
            next_follower += fp
            views = {n: _view(v, t) for n, v in vehicles.items()}
            leader_view = views[leader_name] if leader.stopped else \
                dataclasses.replace(views[leader_name], plan=history.composite())
            new_plans = {}
            for v in scenario.followers:
                veh = vehicles[v.name]
                if veh.stopped:
                    continue
                st = perturbed(veh.plan.sample(t))
                peers = [views[n] for n in views if n != v.name and n != leader_name]

                def solve(leader_plan, obs, previous, veh=veh, st=st):
                    return veh.mpc.solve(t, st, leader_plan, obs.plans, obs.stopped_ned_m, previous,
                                         regions=obs.boxes)

                def solve_lead(ref, obs, previous, veh=veh, st=st, v=v):
                    if veh.lead_mpc is None:   # built at the takeover: its slot is the leader's place
                        veh.lead_mpc = FollowerMPC(veh.mpc.settings, MpcSlot(0.0, 0.0, 0.0), scenario.follower_boxes(),
                                                   compiled=codecache.loader(veh.mpc.settings.compiled))
                    return veh.lead_mpc.solve(t, st, ref, obs.plans, obs.stopped_ned_m, previous,
                                              regions=obs.boxes)

                timer.take()
                out = formation.follower_step(t, st, veh.plan, veh.memory, step_cfg, leader_view, peers,
                                              timer.wrap(solve), me=v.name, solve_lead=timer.wrap(solve_lead),
                                              slot=veh.mpc.slot, boxes=scenario.obstacles)
                veh.published = out.lead_plan
                if out.acting_leader is not None and out.acting_leader != acting["name"]:
                    acting["name"] = out.acting_leader
                    log.warning("t=%.2f s: leader lost, %s leads the formation", t, out.acting_leader)
                veh.memory = out.memory
                if out.result is not None:
                    record_solve(v.name, t, out.result)
                    n_failed += int(out.failed)
                if out.plan is not None:
                    new_plans[v.name] = out.plan
                if out.action in formation.LANDING_ACTIONS:
                    new_plans.pop(v.name, None)
                    _failsafe_stop(veh, t, out.reason)
            for n, p in new_plans.items():
                vehicles[n].plan = p
                plans.append(PlanRecord(n, t, p))

        # -- record up to the next step ----------------------------------------------------------------
        t_next = t + step
        ts_rec = []
        while next_rec < t_next - 1e-9:
            ts_rec.append(next_rec)
            next_rec += rec_dt
        if ts_rec:   # every vehicle's plan sampled at all these times at once
            for veh in vehicles.values():
                pos, vel, _, yaw, _ = veh.plan.sample_many(ts_rec)
                veh.samples.extend((tr, pos[i], vel[i], float(yaw[i])) for i, tr in enumerate(ts_rec))

        # -- end conditions ----------------------------------------------------------------------------
        lst = leader.plan.sample(t)
        d_goal = float(np.linalg.norm(lst.pos_ned_m - goal))
        if progress is not None:
            progress(Progress(t, t_limit, d_goal, len(solves), n_failed))
        succ = vehicles.get(acting["name"]) if acting["name"] is not None else None
        if succ is not None and succ.published is not None:
            d_goal = float(np.linalg.norm(succ.plan.sample(t).pos_ned_m - goal))
            arrived = _all_arrived_after_succession(scenario, vehicles, succ, t, d_goal)
        else:
            arrived = _all_arrived(scenario, vehicles, leader_hist, t, d_goal)
        if arrived:
            arrived_since = t if arrived_since is None else arrived_since
            if t - arrived_since >= scenario.goal.settle_s - 1e-9:
                outcome = LoopOutcome.REACHED
                break
        else:
            arrived_since = None
        if t_next > t_limit + 1e-9:
            break
        t = t_next

    landing_t = None
    if settings.land and outcome is LoopOutcome.REACHED:
        landing_t = _land(scenario, vehicles, next_rec, rec_dt, plans,
                          None if acting["name"] is not None else history.composite())
    tracks = tuple(_finish_track(v.name, vehicles[v.name].samples) for v in scenario.vehicles)
    return FlightRecord(scenario, "fast", outcome, tracks, tuple(plans), tuple(solves), leader_initial,
                        None if leader_path is None else np.asarray(leader_path, float),
                        dict(stop_times), float(tracks[0].t_s[-1]), time.perf_counter() - wall1, settings,
                        setup_s, landing_t)


def _land(scenario: Scenario, vehicles: Mapping[str, "_Vehicle"], t_land: float, rec_dt: float,
          plans: list, leader_plan: Trajectory | None = None) -> float:
    """The formation lands (``FastLoopSettings.land``): every vehicle flies its landing trajectory from
    ``t_land`` (``companion.core.landing``: to its landing point on ``leader_plan``, ``Scenario.landing_points``,
    as the companions do; without a leader plan the scenario's nominal landing offset; then the descent;
    stopped vehicles straight down), recorded until the last one rests on the ground. Returns ``t_land``."""
    from companion.core.landing import landing_trajectory, offset_to

    offsets = scenario.landing_offsets()
    points = scenario.landing_points(leader_plan, t_land) if leader_plan is not None else None
    t_end = t_land
    for v in scenario.vehicles:
        veh = vehicles[v.name]
        st = veh.plan.sample(t_land)
        if veh.stopped:
            off = np.zeros(2)
        elif points is not None:
            off = offset_to(st.pos_ned_m, st.yaw_rad, points[v.name])
        else:
            off = offsets[v.name]
        veh.plan = landing_trajectory(t_land, st.pos_ned_m, st.yaw_rad, off, scenario.ground_z_ned_m,
                                      limits=veh.plan.limits)
        plans.append(PlanRecord(v.name, t_land, veh.plan))
        t_end = max(t_end, float(veh.plan.element_start_times_s[-1]) + 1.0)
    t = t_land
    while t <= t_end + 1e-9:
        for veh in vehicles.values():
            veh.samples.append((t, *_sample_row(veh.plan, t)))
        t += rec_dt
    return t_land


def solve_kind(res) -> str:
    """``"replan"`` for a planner call that optimised, ``"non_solve"`` for one that did not (the leader
    arriving: the rest of its plan, then hold)."""
    return "replan" if getattr(res, "solved", True) else "non_solve"


def _without_wall_budget(settings, name: str, budget_s: float = 1.0e3):
    if dataclasses.is_dataclass(settings) and hasattr(settings, name):
        return dataclasses.replace(settings, **{name: budget_s})
    return settings


def _all_arrived(scenario: Scenario, vehicles, leader_hist, t: float, d_goal: float) -> bool:
    """The leader's finish check of the service (``companion.core.arrival``, the metrics' definition) on
    the leader's recorded track and the active followers' positions at ``t``."""
    if d_goal > scenario.goal.radius_m:
        return False
    th, ph, _ = leader_hist()
    if len(th) < 2:
        return False
    followers = {v.name: (vehicles[v.name].plan.sample(t).pos_ned_m, v.slot) for v in scenario.followers
                 if not vehicles[v.name].stopped}
    return arrival(t, th, ph, scenario.start_yaw_rad, scenario.goal.pos_ned_m, scenario.goal.radius_m,
                   followers, scenario.goal.follower_tolerance_m).all_arrived


def _all_arrived_after_succession(scenario: Scenario, vehicles, succ, t: float, d_goal: float) -> bool:
    """After a succession: the successor in the goal zone and every other active follower within
    tolerance of its slot on the reference the successor leads on."""
    from companion.core.follower import Slot as MpcSlot, slot_target

    if d_goal > scenario.goal.radius_m:
        return False
    for v in scenario.followers:
        veh = vehicles[v.name]
        if veh.stopped or veh is succ:
            continue
        target = slot_target(succ.published, MpcSlot(v.slot.p_m, v.slot.q_m, v.slot.r_m), t).pos_ned_m
        if np.linalg.norm(veh.plan.sample(t).pos_ned_m - target) > scenario.goal.follower_tolerance_m:
            return False
    return True


def _sample_row(plan: Trajectory, t: float):
    st = plan.sample(t)
    return st.pos_ned_m, st.vel_ned_mps, st.yaw_rad


def _finish_track(name: str, rows: Sequence) -> VehicleTrack:
    return VehicleTrack(name, np.array([r[0] for r in rows], float), np.array([r[1] for r in rows], float),
                        np.array([r[2] for r in rows], float), np.array([r[3] for r in rows], float))
