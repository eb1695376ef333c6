"""Where a lost vehicle can be: the region a peer that went silent may occupy, from what its autopilot does.

A peer whose companion stops publishing is still flying: its autopilot keeps the last setpoint for a
while (PX4: until ``COM_OF_LOSS_T`` has passed and the loss is detected, about 1.4 s in practice), then
runs its offboard-loss failsafe: hold in place, land straight down, or return (climb to the return
altitude, fly straight home, land there). Every vehicle publishes that action and its return altitude
(``messages.StatusMsg.loss_action`` / ``return_alt_m`` / ``home_ned_m``); this module turns them and the
peer's last state into axis-aligned boxes of *centre positions* it may occupy now and later. The
follower MPC keeps clear of them like of a stopped vehicle (its own and the peer's radius are added
there).

Pure: the time since the peer was last seen is an argument.

Model (:func:`lost_region`)
---------------------------
- Free flight: until its failsafe engages (its published autopilot timeout plus ``keep_margin_s``, else
  ``keep_s``, after it was last seen; at once when it was already
  holding, landing or returning) the peer keeps its last attitude setpoint. With its last published plan
  known (and its last position within ``plan_tracking_m`` of it) it keeps the setpoint it was flying:
  from its published position and velocity on with the acceleration its setpoint layer last commanded
  (the plan's then plus the feedback on its error, :func:`last_command_mps2`), within
  ``0.5 a_dev t^2 + state_error_m`` of that (``a_dev_mps2``: how far its acceleration may drift from that
  setpoint's; measured, docs/ARCHITECTURE.md); without a published velocity, along the plan within
  ``plan_tracking_m + 0.5 a_dev t^2``. Never further than its speed limits
  allow from where it was seen. Without a plan it may go anywhere its speed limits allow: a box round its
  last position growing by ``v_xy_max_mps`` horizontally, ``v_up_max_mps`` up and ``v_down_max_mps`` down
  per second. An unknown action (or a mode a pilot chose) never stops the growth.
- Then the failsafe, from that free-flight box plus its braking distance (``v^2 / (2 a_max)``: from its
  plan's velocity plus the deviation, axis by axis, when its plan is known; else from ``v_xy_max``):
  ``HOLD`` stays there; ``LAND`` extends the box down to the ground, and once it must be down (the
  failsafe's start plus ``land_delay_s`` plus its height over ``land_speed_min_mps``) the box is only the
  ground slab under it (``landed_height_m``): a landed vehicle no longer blocks the air above it;
  ``RETURN`` extends it up to the return altitude, adds a corridor of boxes along the straight line home at that altitude and the landing column
  at home.
- A peer already holding when last heard (heard still or silent) is braking to the stop point ahead of it
  and stays there: a real autopilot entering hold at speed computes that point from its velocity and
  its braking deceleration and jerk and brakes smoothly to it, without coming back (PX4 Hold, ArduCopter
  LOITER / BRAKE; the project simulator does the same, docs/SIMULATOR.md "Hold at speed"). Its region is
  the box from where it was heard to :func:`hold_stop_ned_m` (:func:`hold_region`).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from companion.core.obstacles import Box


#: the name of a landing peer's region once it must be on the ground (no downwash: its motors are off)
LANDED_REGION = "lost: landed"


class LossAction(enum.Enum):
    """What a vehicle's autopilot does when its companion's setpoints stop (published by every vehicle)."""

    HOLD = "hold"          # brake and hover where it is
    LAND = "land"          # land straight down (also disarm/terminate: it falls straight down)
    RETURN = "return"      # climb to the return altitude, fly home, land
    UNKNOWN = "unknown"    # not known: its region grows with its speed limits, for ever


class PeerMode(enum.Enum):
    """What the peer's autopilot was doing when it was last heard."""

    OFFBOARD = "offboard"  # flying its companion's setpoints: the loss failsafe comes after keep_s
    HOLD = "hold"
    LAND = "land"
    RETURN = "return"
    OTHER = "other"        # manual, position control, unknown: anything may happen


def px4_loss_action(com_obl_rc_act: float | None) -> LossAction:
    """PX4's offboard-loss action from ``COM_OBL_RC_ACT`` for a vehicle without RC (as flown here):
    0-3 (position, altitude, manual, return) end in Return, 4 Land, 5 Hold, 6-7 (terminate, disarm)
    drop it straight down (``LAND``); anything else ``UNKNOWN``."""
    if com_obl_rc_act is None or not math.isfinite(com_obl_rc_act):
        return LossAction.UNKNOWN
    a = int(round(com_obl_rc_act))
    if 0 <= a <= 3:
        return LossAction.RETURN
    return {4: LossAction.LAND, 5: LossAction.HOLD, 6: LossAction.LAND, 7: LossAction.LAND}.get(a, LossAction.UNKNOWN)


@dataclass(frozen=True)
class LossBehaviour:
    """A peer's published offboard-loss behaviour.

    Attributes
    ----------
    action : LossAction
    return_alt_m : float or None
        Return altitude above its home, m (``RETURN`` only).
    home_ned_m : tuple of 3 floats or None
        Its home, world NED m (``RETURN`` only).
    after_s : float or None
        How long after its companion went silent its autopilot's failsafe engages, as its autopilot is
        set (PX4 ``COM_OF_LOSS_T``, ArduPilot ``FS_GCS_TIMEOUT``), s; None: unknown
        (``LostLimits.keep_s`` is assumed).
    """

    action: LossAction = LossAction.UNKNOWN
    return_alt_m: float | None = None
    home_ned_m: tuple[float, float, float] | None = None
    after_s: float | None = None

    def keep_s(self, limits: "LostLimits") -> float:
        """How long it keeps flying its last setpoint before its failsafe engages, s: its published
        ``after_s`` plus ``limits.keep_margin_s``, else ``limits.keep_s``."""
        if self.after_s is None or not math.isfinite(self.after_s) or self.after_s < 0:
            return limits.keep_s
        return float(self.after_s) + limits.keep_margin_s


@dataclass(frozen=True)
class LostLimits:
    """What a lost peer can do (its speed limits) and where the ground is.

    Attributes
    ----------
    v_xy_max_mps, v_up_max_mps, v_down_max_mps : float
        Speed limits, m/s.
    a_max_mps2 : float
        Horizontal deceleration when its failsafe brakes, m/s^2.
    ground_z_ned_m : float
        NED z of the ground (``-ground_alt_m``).
    keep_s : float
        How long its autopilot keeps flying the last setpoint before the failsafe engages when the peer
        did not publish its autopilot's timeout (``LossBehaviour.after_s``), s.
    keep_margin_s : float
        Added to a published timeout: how much later than its timeout the failsafe was seen to act, s.
        0.4 s: PX4 SIH flew the last attitude setpoint for 1.41 s with ``COM_OF_LOSS_T`` = 1 s
        (docs/AUTOPILOTS.md); ArduCopter SITL switched to LAND 1.4 s after the kill with
        ``FS_GCS_TIMEOUT`` = 2 s (docs/AUTOPILOTS.md), before its timeout.
    corridor_step_m : float
        Spacing of the boxes along a return corridor, m.
    lookahead_s : float
        The formation step models a lost peer where it can be up to this long after now (about the
        follower MPC's horizon), s.
    a_dev_mps2 : float
        While it keeps its last setpoint, how much its acceleration may differ from its last published
        setpoint's, m/s^2. Measured in the project simulator (``./scripts/lostdev``, docs/ARCHITECTURE.md
        "Lost vehicles: measured deviation"): up to 0.40 (ArduPilot personality, which levels after
        ``GUID_TIMEOUT``) and 0.99 (PX4 personality, a vehicle 0.7 m off its plan) over ``keep_s``.
    plan_tracking_m : float
        Its plan is used only when its last position was within this of the plan, m (without a
        published velocity the deviation from the plan starts at this). 0.75 m: the model held in the
        measured flight of a vehicle 0.72 m off its plan (docs/ARCHITECTURE.md "Lost vehicles: measured
        deviation"); followers under load are often 0.5 m off theirs.
    state_error_m : float
        How far its true position may be from its published one (estimate and age), m.
    hold_acc_xy_mps2, hold_acc_z_mps2, hold_jerk_mps3 : float
        How a peer braking in its hold decelerates (horizontally, vertically, m/s^2) and how fast it
        reaches that deceleration (m/s^3): its stop point is ahead by :func:`hold_braking_distance_m`.
        The softest of the autopilots flown: ArduCopter's LOIT_BRK_ACCEL / PILOT_ACCEL_Z (2.5 m/s^2)
        and PX4's MPC_JERK_AUTO (4 m/s^3) defaults (PX4's MPC_ACC_HOR is 3 m/s^2, ArduCopter's
        LOIT_BRK_JERK 5 m/s^3: they stop shorter).
    hold_lag_s : float
        How far past that point its tracking lag may take it, as seconds at its speed: the project
        simulator's hold stops up to ``0.07 s * v`` beyond it (tests/test_sim_hold_braking.py).
    kp_xy_ps2, kp_z_ps2, kv_xy_ps, kv_z_ps : float
        The setpoint layer's feedback gains (``companion.onboard.setpoint.SetpointGains``): with them its
        last commanded acceleration is its plan's plus the feedback on its error then
        (:func:`last_command_mps2`).
    a_cmd_max_mps2 : float
        Horizontal acceleration its setpoint layer can command (its tilt limit), m/s^2.
    land_delay_s, land_speed_min_mps : float
        A landing failsafe starts descending at most ``land_delay_s`` after it engages (ArduCopter's
        failsafe LAND hovers 4 s first) and descends at least ``land_speed_min_mps`` on average down to
        the ground. Measured (docs/AUTOPILOTS.md, from about 2.5 m): PX4 SIH stood within 0.3 m of the
        ground 14.3 s after its companion was killed, ArduCopter SITL 10.4 s; the defaults (4 s, 0.15 m/s)
        give 23 s.
    landed_height_m : float
        How high above the ground a landed vehicle's centre may be, m (its region once it must be down).
    """

    v_xy_max_mps: float = 3.0
    v_up_max_mps: float = 1.5
    v_down_max_mps: float = 1.0
    a_max_mps2: float = 2.0
    ground_z_ned_m: float = 0.0
    keep_s: float = 1.4
    keep_margin_s: float = 0.4
    corridor_step_m: float = 1.0
    lookahead_s: float = 2.5
    a_dev_mps2: float = 1.0
    plan_tracking_m: float = 0.75
    state_error_m: float = 0.1
    hold_acc_xy_mps2: float = 2.5
    hold_acc_z_mps2: float = 2.5
    hold_jerk_mps3: float = 4.0
    hold_lag_s: float = 0.1
    kp_xy_ps2: float = 2.0
    kp_z_ps2: float = 3.0
    kv_xy_ps: float = 2.5
    kv_z_ps: float = 3.5
    a_cmd_max_mps2: float = 3.6
    land_delay_s: float = 4.0
    land_speed_min_mps: float = 0.15
    landed_height_m: float = 0.3

    def __post_init__(self):
        for k in ("v_xy_max_mps", "v_up_max_mps", "v_down_max_mps", "a_max_mps2", "corridor_step_m",
                  "land_speed_min_mps"):
            if not getattr(self, k) > 0:
                raise ValueError(f"LostLimits.{k} must be > 0")
        if not (self.keep_s >= 0 and self.keep_margin_s >= 0 and self.lookahead_s >= 0 and self.land_delay_s >= 0
                and self.landed_height_m >= 0 and self.hold_lag_s >= 0):
            raise ValueError("LostLimits.keep_s, keep_margin_s, lookahead_s, land_delay_s, landed_height_m and "
                             "hold_lag_s must be >= 0")
        for k in ("hold_acc_xy_mps2", "hold_acc_z_mps2", "hold_jerk_mps3"):
            if not getattr(self, k) > 0:
                raise ValueError(f"LostLimits.{k} must be > 0")


_MODE_ACTION = {PeerMode.HOLD: LossAction.HOLD, PeerMode.LAND: LossAction.LAND, PeerMode.RETURN: LossAction.RETURN}


def lost_region(pos_ned_m, vel_ned_mps, age_s: float, mode: PeerMode, behaviour: LossBehaviour,
                limits: LostLimits, plan=None, t_seen_s: float | None = None,
                from_age_s: float | None = None) -> tuple[Box, ...]:
    """Boxes of centre positions a peer last seen at ``pos_ned_m`` may occupy at any time from
    ``from_age_s`` (default ``age_s``) until ``age_s`` after it was seen (see the module docstring).
    ``plan`` (a ``Trajectory``) and ``t_seen_s`` (when it was last seen): its last published plan, followed
    while it keeps its last setpoint."""
    p = np.asarray(pos_ned_m, float).reshape(3)
    v = np.zeros(3) if vel_ned_mps is None else np.asarray(vel_ned_mps, float).reshape(3)
    age = math.inf if age_s is None or not math.isfinite(age_s) else max(0.0, float(age_s))
    if mode in _MODE_ACTION:
        action, t_fs = _MODE_ACTION[mode], 0.0          # already in its failsafe: it does that now
    elif mode is PeerMode.OFFBOARD:
        action, t_fs = behaviour.action, behaviour.keep_s(limits)
    else:
        action, t_fs = LossAction.UNKNOWN, math.inf
    if action is LossAction.RETURN and (behaviour.return_alt_m is None or behaviour.home_ned_m is None):
        action = LossAction.UNKNOWN
    if action is LossAction.UNKNOWN:
        t_fs = math.inf
    if mode is PeerMode.HOLD:   # already holding: braking to its stop point ahead, then there
        return (hold_region(p, v, limits, "lost: hold"),)
    t_free = min(age, t_fs)
    if not math.isfinite(t_free):
        t_free = 1.0e4   # "for ever": far beyond any formation
    lo = p - np.array([limits.v_xy_max_mps, limits.v_xy_max_mps, limits.v_up_max_mps]) * t_free
    hi = p + np.array([limits.v_xy_max_mps, limits.v_xy_max_mps, limits.v_down_max_mps]) * t_free
    if action is LossAction.UNKNOWN:
        return (_box(lo, hi, limits, "lost: unknown"),)
    v_xy = limits.v_xy_max_mps if t_free > 0 else float(np.hypot(v[0], v[1]))
    if (plan is not None and t_seen_s is not None and t_free > 0
            and np.linalg.norm(plan.sample(t_seen_s).pos_ned_m - p) <= limits.plan_tracking_m):
        # it keeps the setpoint it was flying when last heard: from its published state on with the
        # plan's acceleration then, within 0.5 a_dev t^2 of that (never beyond the speed-limit box)
        seen = plan.sample(t_seen_s)
        n = max(2, int(math.ceil(t_free / 0.1)) + 1)
        if vel_ned_mps is None:   # no velocity published: along the plan, from its tracking bound
            ts = np.linspace(t_seen_s, t_seen_s + t_free, n)
            pts, vels = plan.sample_many(ts)[:2]
            dev0, v_end = limits.plan_tracking_m, vels[-1]
        else:
            acc = last_command_mps2(seen, p, v, limits)
            tau = np.linspace(0.0, t_free, n)[:, None]
            pts = p + v * tau + 0.5 * acc * tau ** 2
            dev0, v_end = 0.0, v + acc * t_free
        dev = dev0 + 0.5 * limits.a_dev_mps2 * t_free ** 2 + limits.state_error_m
        lo_p, hi_p = np.maximum(lo, pts.min(axis=0) - dev), np.minimum(hi, pts.max(axis=0) + dev)
        if np.all(lo_p <= hi_p):
            # braking from that velocity plus the deviation, axis by axis in its direction
            dv = limits.a_dev_mps2 * t_free
            fwd = np.minimum(np.maximum(v_end[:2], 0.0) + dv, limits.v_xy_max_mps)
            back = np.minimum(np.maximum(-v_end[:2], 0.0) + dv, limits.v_xy_max_mps)
            lo, hi = lo_p, hi_p
            lo[:2] -= back ** 2 / (2.0 * limits.a_max_mps2)
            hi[:2] += fwd ** 2 / (2.0 * limits.a_max_mps2)
            v_xy = 0.0
    brake = v_xy * v_xy / (2.0 * limits.a_max_mps2)
    lo[:2] -= brake
    hi[:2] += brake
    if action is LossAction.HOLD:
        return (_box(lo, hi, limits, "lost: hold"),)
    if action is LossAction.LAND:
        gz = limits.ground_z_ned_m
        hi[2] = max(hi[2], gz)
        t_down = t_fs + limits.land_delay_s + max(0.0, gz - float(lo[2])) / limits.land_speed_min_mps
        start = age if from_age_s is None or not math.isfinite(from_age_s) else max(0.0, float(from_age_s))
        if math.isfinite(t_fs) and start >= t_down:
            lo[2], hi[2] = gz - limits.landed_height_m, gz
            return (_box(lo, hi, limits, LANDED_REGION),)
        return (_box(lo, hi, limits, "lost: land"),)
    home = np.asarray(behaviour.home_ned_m, float)
    ret_z = min(home[2] - float(behaviour.return_alt_m), lo[2])   # PX4: never descends to return
    lo[2] = min(lo[2], ret_z)
    boxes = [_box(lo, hi, limits, "lost: return climb")]
    half_xy = 0.5 * (hi[:2] - lo[:2])
    start_xy, home_xy = 0.5 * (hi[:2] + lo[:2]), home[:2]
    n = max(1, int(math.ceil(np.linalg.norm(home_xy - start_xy) / limits.corridor_step_m)))
    for k in range(1, n + 1):
        c = start_xy + (home_xy - start_xy) * k / n
        boxes.append(_box(np.array([c[0] - half_xy[0], c[1] - half_xy[1], ret_z]),
                          np.array([c[0] + half_xy[0], c[1] + half_xy[1], ret_z]), limits, "lost: return"))
    boxes.append(_box(np.array([home_xy[0] - half_xy[0], home_xy[1] - half_xy[1], ret_z]),
                      np.array([home_xy[0] + half_xy[0], home_xy[1] + half_xy[1], limits.ground_z_ned_m]),
                      limits, "lost: return landing"))
    return tuple(boxes)


def hold_braking_distance_m(speed_mps: float, acc_mps2: float, jerk_mps3: float) -> float:
    """How far a vehicle at ``speed_mps`` travels braking to rest with its deceleration ``acc_mps2``
    reached and released at ``jerk_mps3``: ``v^2 / (2 a) + v a / (2 j)`` when ``v >= a^2 / j``, else (too
    slow to reach ``a``) ``v sqrt(v / j)``, m."""
    v = max(float(speed_mps), 0.0)
    if v == 0.0:
        return 0.0
    if v >= acc_mps2 * acc_mps2 / jerk_mps3:
        return v * v / (2.0 * acc_mps2) + v * acc_mps2 / (2.0 * jerk_mps3)
    return v * math.sqrt(v / jerk_mps3)


def hold_stop_ned_m(pos_ned_m, vel_ned_mps, limits: LostLimits) -> np.ndarray:
    """Where a peer heard holding at ``pos_ned_m`` with ``vel_ned_mps`` (``None``: at rest) comes to rest:
    ahead along its horizontal velocity by :func:`hold_braking_distance_m` (``hold_acc_xy_mps2``) plus
    ``hold_lag_s`` at its speed, vertically the same with ``hold_acc_z_mps2``; world NED m."""
    p = np.asarray(pos_ned_m, float).reshape(3)
    if vel_ned_mps is None:
        return p.copy()
    v = np.asarray(vel_ned_mps, float).reshape(3)
    if not np.all(np.isfinite(v)):
        return p.copy()
    out = p.copy()
    h = float(np.hypot(v[0], v[1]))
    if h > 0.0:
        d = hold_braking_distance_m(h, limits.hold_acc_xy_mps2, limits.hold_jerk_mps3) + limits.hold_lag_s * h
        out[:2] += v[:2] / h * d
    if v[2] != 0.0:
        d = (hold_braking_distance_m(abs(v[2]), limits.hold_acc_z_mps2, limits.hold_jerk_mps3)
             + limits.hold_lag_s * abs(v[2]))
        out[2] += math.copysign(d, v[2])
    return out


def hold_region(pos_ned_m, vel_ned_mps, limits: LostLimits, name: str = "hold: braking") -> Box:
    """The box of centre positions a peer heard holding may occupy from now on: from where it was heard
    to its stop point (:func:`hold_stop_ned_m`; a point when it was at rest)."""
    p = np.asarray(pos_ned_m, float).reshape(3)
    q = hold_stop_ned_m(p, vel_ned_mps, limits)
    return _box(np.minimum(p, q), np.maximum(p, q), limits, name)


def last_command_mps2(seen, pos_ned_m, vel_ned_mps, limits: LostLimits) -> np.ndarray:
    """The acceleration a vehicle's setpoint layer last commanded (and its autopilot keeps once the
    companion is silent): its plan's at that time (``seen``: the plan's ``TrajState``) plus the feedback
    on its position and velocity error (``LostLimits.kp_*`` / ``kv_*``, the setpoint layer's gains),
    horizontally within ``a_cmd_max_mps2``."""
    e_p = np.asarray(seen.pos_ned_m, float) - np.asarray(pos_ned_m, float)
    e_v = np.asarray(seen.vel_ned_mps, float) - np.asarray(vel_ned_mps, float)
    kp = np.array([limits.kp_xy_ps2, limits.kp_xy_ps2, limits.kp_z_ps2])
    kv = np.array([limits.kv_xy_ps, limits.kv_xy_ps, limits.kv_z_ps])
    a = np.asarray(seen.acc_ned_mps2, float) + kp * e_p + kv * e_v
    h = float(np.hypot(a[0], a[1]))
    if h > limits.a_cmd_max_mps2:
        a[:2] *= limits.a_cmd_max_mps2 / h
    return a


def _box(lo, hi, limits: LostLimits, name: str) -> Box:
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    hi[2] = min(hi[2], max(limits.ground_z_ned_m, lo[2]))   # never below the ground
    return Box(tuple(float(x) for x in lo), tuple(float(x) for x in hi), name)
