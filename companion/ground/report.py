"""Flight report: the thesis-style figure ``flight.png`` and ``metrics.json`` from a ``FlightRecord``.

Metrics (all from the recorded tracks, independent of what the planners believed)
--------------------------------------------------------------------------------
``collisions``
    List of contacts: vehicle pairs whose centres came closer than the sum of their ``radius_m``, and
    vehicles whose centre came closer than ``radius_m`` to a box (or entered it). One entry per pair with
    the first time and the worst distance.
``min_separation_m``
    Smallest surface gap between two vehicles over the flight: centre distance minus both radii (thesis
    eq. 6.3, the quantity the followers keep above ``r_a``). ``min_separation_pair`` names the pair.
``min_obstacle_clearance_m``
    Smallest surface gap between a vehicle and a box: centre-to-box-surface distance minus the vehicle's
    radius (negative: contact), the same quantity as the simulator's ``truth.json`` key of that name.
``min_obstacle_centre_distance_m``
    Smallest distance from any vehicle's centre to any box surface (the leader planner's ``r``; negative
    inside). ``min_follower_obstacle_centre_distance_m`` / ``min_leader_obstacle_centre_distance_m`` split
    it by role, ``obstacle_centre_distance_by_vehicle_m`` by vehicle.
``min_ground_clearance_m``
    Smallest surface gap between a vehicle and the ground over the recorded flight: altitude above
    ``[world].ground_alt_m`` minus the vehicle's radius (negative: contact; ``ground_clearance_by_vehicle_m``
    per vehicle). A negative gap is also a ``collisions`` entry of kind ``"ground"``. The record is the
    formation flight (the fast loop starts hovering; the SITL record runs from the formation start to the
    leader's landing), so take-off and touch-down are not ground contacts.
``downwash_s`` / ``follower_downwash_s``
    Seconds each vehicle's centre spent in another vehicle's downwash column over the recorded flight
    (``[formation]`` ``downwash_depth_m`` / ``downwash_radius_m``): horizontally closer to the other's
    centre than the two radii plus ``downwash_radius_m`` and lower than it by more than 0 and at most
    ``downwash_depth_m`` (:func:`downwash_time_s`; from the ground truth in SITL). ``follower_downwash_s``
    is the largest of the followers' (the quantity a flight asserts 0 for).
``all_reached_goal``
    At the end of the flight the leader is within ``goal.radius_m`` of the goal, and every follower that
    was not stopped by a fault is within ``goal.follower_tolerance_m`` of its slot target (thesis eq. 6.1
    on the leader's flown path up to the final time). Stopped vehicles are excluded (listed in
    ``stopped``). This is ``companion.core.arrival.arrival``, the function the leader's finish check
    calls on its own state history and its followers' states, here on the ground-truth tracks:
    ``leader_goal_distance_m`` and ``final_slot_error_m`` are its distances.
Slot targets (``all_reached_goal``, formation errors)
    Thesis eq. 6.1 on the leader's *flown path* (``companion.core.arrival.flown_path``): ``p`` metres of
    arc behind the leader's progress along it, ``q`` right of the path's heading there, ``r`` up. Hover
    jitter adds no arc length and a drift back at the goal neither moves the targets nor turns their
    heading, which is taken from the path, never from the velocity.
``formation_error_rms_m`` / ``formation_error_max_m``
    Distance of each active follower to its slot target, pooled over all followers and over the *cruise
    phase*: from the start until the leader first enters the goal zone (the final settling is excluded;
    a stopped follower is excluded from its stop on). RMS and maximum.
``duration_s``, ``real_time_factor``
    Simulated flight time, and simulated seconds per wall-clock second of the flight loop (solver
    building and the leader's initial plan, ``setup_time_s``, excluded).
``solve_ms_p50`` / ``solve_ms_p99``
    Percentiles of the re-plan times (leader and followers pooled), ms: ``solve_time_s`` is the whole
    planner call for both roles. The leader's one-off initial plan (``initial_plan_ms``) and the calls that
    ran no optimisation (the leader arriving: ``n_non_solves``) are kept out of them; the per-role split
    is in ``solve_ms_by_role``.
``solve_wall_ms_by_vehicle`` / ``solve_cpu_ms_by_vehicle``
    Per vehicle, ``{"n", "p50", "p99", "max"}`` (ms) of its re-plans' wall-clock time and the planner
    thread's CPU time (``time.thread_time``), both measured around each planner call by the flight loop
    (``companion.onboard.solve_timing``; the SITL companions log them as the ``solve`` events' ``wall_ms``
    and ``cpu_ms``). Wall well above CPU means the planner waited for a core (an overloaded computer),
    not that the solve was slow; CPU never exceeds wall.
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.ground.fastloop import FlightRecord
from companion.core.arrival import FlownPath, arrival, flown_path  # noqa: F401 - re-exported
from companion.core.frames import ned_to_cfg
from companion.scenario import Role

log = logging.getLogger(__name__)

# thesis figure colours: leader blue, followers red, green, then others
_LEADER_COLOUR = "tab:blue"
_FOLLOWER_COLOURS = ["tab:red", "tab:green", "tab:purple", "tab:orange", "tab:cyan", "tab:brown",
                     "tab:pink", "tab:olive", "tab:gray"]


# ----------------------------------------------------------------------------------------------------
# slot targets from the leader's flown path


# FlownPath / flown_path live in companion.core.arrival (the leader's finish check uses them too)


# ----------------------------------------------------------------------------------------------------
# metrics


def _leader_arrival_time(rec: FlightRecord) -> float:
    sc = rec.scenario
    tr = rec.track(sc.leader.name)
    d = np.linalg.norm(tr.pos_ned_m - np.asarray(sc.goal.pos_ned_m), axis=1)
    inside = np.nonzero(d <= sc.goal.radius_m)[0]
    return float(tr.t_s[inside[0]]) if len(inside) else float(tr.t_s[-1])


def leader_flown_path(rec: FlightRecord) -> FlownPath:
    """:func:`flown_path` of the record's leader track (start heading: the scenario's)."""
    lt = rec.track(rec.scenario.leader.name)
    return flown_path(lt.t_s, lt.pos_ned_m, rec.scenario.start_yaw_rad)


def formation_errors(rec: FlightRecord) -> dict[str, np.ndarray]:
    """Per follower: distance to its slot target at each record sample of the cruise phase, m."""
    sc = rec.scenario
    path = leader_flown_path(rec)
    t_arr = _leader_arrival_time(rec)
    out = {}
    for v in sc.followers:
        tr = rec.track(v.name)
        t_stop = rec.stop_times_s.get(v.name, math.inf)
        keep = (tr.t_s <= t_arr + 1e-9) & (tr.t_s < t_stop)
        keep &= np.cumprod(keep).astype(bool)     # up to the first sample outside
        if not np.any(keep):
            out[v.name] = np.zeros(0)
            continue
        tgt = path.slot_targets(v.slot, tr.t_s[keep])
        out[v.name] = np.linalg.norm(tr.pos_ned_m[keep] - tgt, axis=1)
    return out


def compute_metrics(rec: FlightRecord) -> dict[str, Any]:
    """The ``metrics.json`` dictionary (see the module docstring for the definitions)."""
    sc = rec.scenario
    names = [v.name for v in sc.vehicles]
    radius = {v.name: v.radius_m for v in sc.vehicles}
    role = {v.name: v.role for v in sc.vehicles}
    n = min(len(rec.track(nm).t_s) for nm in names)
    pos = {nm: rec.track(nm).pos_ned_m[:n] for nm in names}
    t = rec.track(names[0]).t_s[:n]
    landing_t = getattr(rec, "landing_t_s", None)
    airborne = t < landing_t - 1e-9 if landing_t is not None else np.ones(len(t), bool)
    collisions = []

    # vehicle-vehicle
    min_sep, min_pair = math.inf, None
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            gap = np.linalg.norm(pos[a] - pos[b], axis=1) - radius[a] - radius[b]
            k = int(np.argmin(gap))
            if gap[k] < min_sep:
                min_sep, min_pair = float(gap[k]), [a, b]
            hit = np.nonzero(gap < 0.0)[0]
            if len(hit):
                collisions.append({"kind": "vehicle", "a": a, "b": b, "t_s": float(t[hit[0]]),
                                   "worst_gap_m": float(gap[k])})

    # vehicle-box
    clear = {nm: math.inf for nm in names}
    for box in sc.obstacles:
        for nm in names:
            d = box.distance_at(pos[nm], t) if box.moving else box.distance(pos[nm])   # where it is then
            k = int(np.argmin(d))
            clear[nm] = min(clear[nm], float(d[k]))
            hit = np.nonzero(d < radius[nm])[0]
            if len(hit):
                collisions.append({"kind": "obstacle", "a": nm, "b": box.name, "t_s": float(t[hit[0]]),
                                   "worst_clearance_m": float(d[k])})

    # the ground (an obstacle for every vehicle): surface gap = altitude above the ground - radius
    ground_gap = {}
    for nm in names:
        gap = (-pos[nm][:, 2] - sc.ground_alt_m - radius[nm])[airborne]
        k = int(np.argmin(gap)) if len(gap) else 0
        ground_gap[nm] = float(gap[k]) if len(gap) else math.inf
        hit = np.nonzero(gap < 0.0)[0]
        if len(hit):
            collisions.append({"kind": "ground", "a": nm, "b": "ground", "t_s": float(t[airborne][hit[0]]),
                               "worst_clearance_m": ground_gap[nm]})

    # goal and formation
    lt = rec.track(sc.leader.name)
    goal = np.asarray(sc.goal.pos_ned_m)
    def last(tr):   # the final sample before the recorded landing (the last one without)
        if landing_t is None:
            return len(tr.t_s) - 1
        return max(int(np.searchsorted(tr.t_s, landing_t - 1e-9)) - 1, 0)

    # the leader's finish check's definition (companion.core.arrival), on the ground truth at the end
    kl = last(lt)
    fin = arrival(float(lt.t_s[kl]), lt.t_s[:kl + 1], lt.pos_ned_m[:kl + 1], sc.start_yaw_rad, goal,
                  sc.goal.radius_m, {v.name: (rec.track(v.name).pos_ned_m[last(rec.track(v.name))], v.slot)
                                     for v in sc.followers if v.name not in rec.stop_times_s},
                  sc.goal.follower_tolerance_m)
    leader_goal_d = fin.leader_goal_distance_m
    reached = {sc.leader.name: fin.leader_arrived, **fin.follower_arrived}
    final_slot_err = dict(fin.slot_error_m)
    ferr = formation_errors(rec)
    pooled = np.concatenate([e for e in ferr.values()]) if ferr else np.zeros(0)

    # solves
    replans = [s for s in rec.solves if getattr(s, "kind", "replan") == "replan"]
    initial = [s for s in rec.solves if getattr(s, "kind", "replan") == "initial"]
    n_non_solves = sum(getattr(s, "kind", "replan") == "non_solve" for s in rec.solves)
    st = np.array([s.solve_time_s for s in replans], float) * 1e3
    by_role = {}
    for r in Role:
        x = np.array([s.solve_time_s for s in replans if role.get(s.vehicle) is r], float) * 1e3
        if len(x):
            by_role[r.value] = {"n": int(len(x)), "p50": float(np.percentile(x, 50)),
                                "p99": float(np.percentile(x, 99)), "max": float(x.max())}
    # per vehicle: the re-plans' wall and thread CPU time measured around each planner call by its caller
    # (wall >> CPU: the planner thread waited for a core; alike: the solve itself took that long)
    timed: dict[str, dict[str, dict]] = {"wall": {}, "cpu": {}}
    for v in sc.vehicles:
        mine = [s for s in replans if s.vehicle == v.name]
        for key, attr in (("wall", "wall_time_s"), ("cpu", "cpu_time_s")):
            x = np.array([getattr(s, attr, math.nan) for s in mine], float) * 1e3
            x = x[np.isfinite(x)]
            if len(x):
                timed[key][v.name] = {"n": int(len(x)), "p50": float(np.percentile(x, 50)),
                                      "p99": float(np.percentile(x, 99)), "max": float(x.max())}
    statuses: dict[str, int] = {}
    for s in rec.solves:
        statuses[s.status.value] = statuses.get(s.status.value, 0) + 1

    follower_clear = [clear[v.name] for v in sc.followers]
    radius_of = {v.name: v.radius_m for v in sc.vehicles}
    m = {
        "scenario": sc.name,
        "loop": rec.loop,
        "outcome": rec.outcome.value,
        "collisions": collisions,
        "min_separation_m": _num(min_sep),
        "min_separation_pair": min_pair,
        "min_obstacle_clearance_m": _num(min((c - radius_of[k] for k, c in clear.items()), default=math.inf)),
        "min_obstacle_centre_distance_m": _num(min(clear.values()) if clear else math.inf),
        "min_leader_obstacle_centre_distance_m": _num(clear[sc.leader.name]),
        "min_follower_obstacle_centre_distance_m": _num(min(follower_clear) if follower_clear else math.inf),
        "obstacle_centre_distance_by_vehicle_m": {k: _num(v) for k, v in clear.items()},
        "min_ground_clearance_m": _num(min(ground_gap.values(), default=math.inf)),
        "ground_clearance_by_vehicle_m": {k: _num(v) for k, v in ground_gap.items()},
        "all_reached_goal": bool(all(reached.values())),
        "reached_goal": reached,
        "leader_goal_distance_m": leader_goal_d,
        "final_slot_error_m": final_slot_err,
        "stopped": dict(rec.stop_times_s),
        "formation_error_rms_m": float(np.sqrt(np.mean(pooled ** 2))) if len(pooled) else 0.0,
        "formation_error_max_m": float(pooled.max()) if len(pooled) else 0.0,
        "formation_error_rms_by_follower_m": {k: float(np.sqrt(np.mean(e ** 2))) if len(e) else 0.0
                                              for k, e in ferr.items()},
        "cruise_end_s": _leader_arrival_time(rec),
        "duration_s": float(rec.duration_s),
        "wall_time_s": float(rec.wall_time_s),
        "setup_time_s": float(rec.setup_time_s),
        "real_time_factor": _num(rec.real_time_factor),
        "solve_ms_p50": float(np.percentile(st, 50)) if len(st) else None,
        "solve_ms_p99": float(np.percentile(st, 99)) if len(st) else None,
        "solve_ms_by_role": by_role,
        "solve_wall_ms_by_vehicle": timed["wall"],
        "solve_cpu_ms_by_vehicle": timed["cpu"],
        "solve_status_counts": statuses,
        "n_solves": int(len(st)),
        "initial_plan_ms": float(initial[0].solve_time_s * 1e3) if initial else None,
        "n_non_solves": int(n_non_solves),
    }
    dw = downwash_time_s(t[airborne], {nm: pos[nm][airborne] for nm in names}, radius,
                         float(getattr(sc, "downwash_depth_m", 3.0)), float(getattr(sc, "downwash_radius_m", 0.0)))
    m["downwash_s"] = dw
    m["follower_downwash_s"] = max((dw[v.name] for v in sc.followers), default=0.0)
    m["leader_min_distance_to_unseen_m"] = _num(min(
        (float(np.min(b.distance(lt.pos_ned_m))) for b in sc.obstacles if not b.known_to_leader),
        default=math.inf))
    return m


def follower_surface_gap_m(sc, metrics: dict[str, Any]) -> float | None:
    """The smallest surface gap a follower of scenario ``sc`` kept: to another vehicle
    (``min_separation_m``, every pair) or to a box (its centre distance minus its radius), m; None when
    there is nothing to measure."""
    gaps = [metrics["min_separation_m"]] if metrics.get("min_separation_m") is not None else []
    by_vehicle = metrics.get("obstacle_centre_distance_by_vehicle_m") or {}
    for v in sc.followers:
        d = by_vehicle.get(v.name)
        if d is not None:
            gaps.append(d - v.radius_m)
    return min(gaps) if gaps else None


def check_expectations(rec: FlightRecord, metrics: dict[str, Any], unseen_margin_m: float,
                       expect=None) -> list[str]:
    """Violations of the scenario's ``[expect]`` table, as readable sentences (empty: all met).

    ``unseen_margin_m``: the leader "enters" an unseen obstacle's region when its flown path comes closer
    than this (the formation radius a leader that knew the obstacle would have kept). ``expect``: the
    bounds to check (``Scenario.expect_for(loop)``; default the scenario's ``[expect]``, the fast loop's).
    """
    e = rec.scenario.expect if expect is None else expect
    bad = []
    if e.no_collision and metrics["collisions"]:
        bad.append(f"{len(metrics['collisions'])} collision(s): {metrics['collisions'][:3]}")
    if e.all_reach_goal and not metrics["all_reached_goal"]:
        bad.append(f"not all reached the goal: {metrics['reached_goal']}")
    if metrics["formation_error_rms_m"] > e.formation_error_rms_max_m:
        bad.append(f"formation_error_rms_m {metrics['formation_error_rms_m']:.2f} > "
                   f"{e.formation_error_rms_max_m}")
    if metrics["formation_error_max_m"] > e.formation_error_max_max_m:
        bad.append(f"formation_error_max_m {metrics['formation_error_max_m']:.2f} > "
                   f"{e.formation_error_max_max_m}")
    if e.leader_enters_unseen and not (metrics["leader_min_distance_to_unseen_m"] < unseen_margin_m):
        bad.append(f"leader kept {metrics['leader_min_distance_to_unseen_m']:.2f} m >= {unseen_margin_m:.2f} m "
                   "from the unseen obstacles: the followers were never challenged")
    if math.isfinite(e.surface_margin_m):
        r_a_m = rec.scenario.follower_settings().r_a_m
        gap = follower_surface_gap_m(rec.scenario, metrics)
        if gap is not None and gap < r_a_m - e.surface_margin_m:
            bad.append(f"a follower's surface gap was {gap:.2f} m < r_a {r_a_m:.2f} m - margin "
                       f"{e.surface_margin_m:.2f} m")
    return bad


def downwash_time_s(t_s, pos_ned_m: dict, radius_m: dict, depth_m: float, extra_radius_m: float) -> dict:
    """Seconds each vehicle spent in another's downwash column (see the module docstring): ``t_s`` [n]
    sample times, ``pos_ned_m`` name -> [n, 3] positions at them, ``radius_m`` name -> radius. A sample
    counts for the time to the next one (the last for the median spacing)."""
    t = np.asarray(t_s, float)
    out = {nm: 0.0 for nm in pos_ned_m}
    if len(t) == 0 or not depth_m > 0:
        return out
    dt = np.diff(t, append=t[-1] + (float(np.median(np.diff(t))) if len(t) > 1 else 0.0))
    for a, pa in pos_ned_m.items():
        inside = np.zeros(len(t), bool)
        for b, pb in pos_ned_m.items():
            if b == a:
                continue
            below = pa[:, 2] - pb[:, 2]   # NED: a lower than b by this much
            h = np.hypot(pa[:, 0] - pb[:, 0], pa[:, 1] - pb[:, 1])
            inside |= (below > 0.0) & (below <= depth_m) & (h < radius_m[a] + radius_m[b] + extra_radius_m)
        out[a] = round(float(np.sum(dt[inside])), 3)
    return out


def _num(x):
    """JSON has no infinity: +-inf and NaN become None."""
    return float(x) if x is not None and math.isfinite(x) else None


def write_metrics(metrics: dict[str, Any], path: Path) -> None:
    Path(path).write_text(json.dumps(metrics, indent=2, sort_keys=False) + "\n")


# ----------------------------------------------------------------------------------------------------
# figure


def _box_faces(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])
    idx = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 3, 7, 4]]
    return [[v[i] for i in f] for f in idx]


def plot_flight(rec: FlightRecord, path: Path, safety_radius_m: float | None = None,
                n_snapshots: int = 4, title: str | None = None) -> None:
    """Write the thesis-style figure (3D view top-left, xz top-right, xy bottom-left) to ``path``.

    Axes are the config frame: x north, y east, z altitude up, metres. Known obstacles are grey boxes,
    obstacles unknown to the leader orange; a moving box is drawn where it starts, its centre's path as a
    dotted line and its outline at the end of the flight dashed. Circles of ``safety_radius_m`` (default: each vehicle's radius)
    are drawn round every vehicle at ``n_snapshots`` instants. The xy view leaves out boxes entirely above
    every flown path (they would hide the paths, as in the thesis' figures).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    sc = rec.scenario
    fig = plt.figure(figsize=(12, 10), dpi=110)
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    axz = fig.add_subplot(2, 2, 2)
    axy = fig.add_subplot(2, 2, 3)
    axl = fig.add_subplot(2, 2, 4)
    axl.axis("off")

    colours = {sc.leader.name: _LEADER_COLOUR}
    for i, v in enumerate(sc.followers):
        colours[v.name] = _FOLLOWER_COLOURS[i % len(_FOLLOWER_COLOURS)]
    labels = {sc.leader.name: "Leader"}
    for i, v in enumerate(sc.followers):
        labels[v.name] = f"Follower {i + 1} ({v.name})"

    cfg = {tr.name: ned_to_cfg(tr.pos_ned_m) for tr in rec.tracks}
    z_top = max(float(c[:, 2].max()) for c in cfg.values()) if cfg else 0.0

    # 3D view limits: the flown paths plus a margin; boxes are cut to them (mplot3d does not clip)
    allp = np.concatenate(list(cfg.values()))
    lim_lo, lim_hi = allp.min(axis=0) - 1.0, allp.max(axis=0) + 1.0
    lim_lo[2] = 0.0
    lim_hi[2] = max(lim_hi[2], 1.0)

    # obstacles
    for b in sc.obstacles:
        lo = ned_to_cfg(b.lo_ned_m)
        hi = ned_to_cfg(b.hi_ned_m)
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        col = "0.55" if b.known_to_leader else "tab:orange"
        lo3, hi3 = np.maximum(lo, lim_lo), np.minimum(hi, lim_hi)
        if np.all(hi3 > lo3):
            ax3.add_collection3d(Poly3DCollection(_box_faces(lo3, hi3), facecolor=col, edgecolor="0.3",
                                                  alpha=0.25, linewidths=0.5))
        axz.add_patch(Rectangle((lo[0], lo[2]), hi[0] - lo[0], hi[2] - lo[2], facecolor=col, alpha=0.35,
                                edgecolor="0.3", lw=0.6))
        if lo[2] <= z_top:
            axy.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], facecolor=col,
                                    alpha=0.35, edgecolor="0.3", lw=0.6))
        if b.moving:   # a moving box: its centre's path over the flight and its outline at the end
            t_end = float(rec.tracks[0].t_s[-1]) if len(rec.tracks[0].t_s) else 0.0
            ts = np.linspace(0.0, t_end, 200)
            c = ned_to_cfg(b.centers_at(ts))
            for ax, (i, j) in ((axy, (0, 1)), (axz, (0, 2))):
                ax.plot(c[:, i], c[:, j], color="0.3", ls=":", lw=1.2)
            ax3.plot(c[:, 0], c[:, 1], c[:, 2], color="0.3", ls=":", lw=1.2)
            off = ned_to_cfg(b.offset_at(t_end))
            if lo[2] <= z_top:
                axy.add_patch(Rectangle((lo[0] + off[0], lo[1] + off[1]), hi[0] - lo[0], hi[1] - lo[1],
                                        fill=False, edgecolor="0.3", ls="--", lw=0.8))

    # the leader's initial trajectory
    handles = []
    if rec.leader_initial is not None:
        init = rec.leader_initial
        ts = np.linspace(init.t0_s, init.t_end_s, 300)
        p = ned_to_cfg(init.sample_many(ts)[0])
        kw = dict(color="k", ls="--", lw=1.0)
        (h,) = ax3.plot(p[:, 0], p[:, 1], p[:, 2], **kw)
        axz.plot(p[:, 0], p[:, 2], **kw)
        axy.plot(p[:, 0], p[:, 1], **kw)
        handles.append((h, "Initial trajectory"))

    # flown paths
    for v in sc.vehicles:
        c = cfg[v.name]
        kw = dict(color=colours[v.name], lw=1.6 if v.role is Role.LEADER else 1.2)
        (h,) = ax3.plot(c[:, 0], c[:, 1], c[:, 2], **kw)
        axz.plot(c[:, 0], c[:, 2], **kw)
        axy.plot(c[:, 0], c[:, 1], **kw)
        handles.append((h, labels[v.name]))
        if v.name in rec.stop_times_s:
            k = int(np.searchsorted(rec.track(v.name).t_s, rec.stop_times_s[v.name]))
            k = min(k, len(c) - 1)
            for ax, (i, j) in ((axz, (0, 2)), (axy, (0, 1))):
                ax.plot(c[k, i], c[k, j], marker="x", ms=9, mew=2, color=colours[v.name])
            ax3.scatter(c[k, 0], c[k, 1], c[k, 2], marker="x", s=60, color=colours[v.name])

    # safety circles at a few instants
    t_all = rec.tracks[0].t_s
    if len(t_all) > 1 and n_snapshots > 0:
        snaps = np.linspace(0, len(t_all) - 1, n_snapshots + 2)[1:-1].astype(int)
        for v in sc.vehicles:
            r = safety_radius_m if safety_radius_m is not None else v.radius_m
            c = cfg[v.name]
            for k in snaps:
                k = min(k, len(c) - 1)
                axz.add_patch(Circle((c[k, 0], c[k, 2]), r, fill=False, color=colours[v.name], lw=0.7,
                                     ls=":"))
                axy.add_patch(Circle((c[k, 0], c[k, 1]), r, fill=False, color=colours[v.name], lw=0.7,
                                     ls=":"))
        (h,) = axl.plot([], [], color="0.2", ls=":", lw=0.7)
        handles.append((h, f"Safety radius ({'%.2f m' % safety_radius_m if safety_radius_m else 'vehicle'})"
                        " at t = " + ", ".join(f"{t_all[k]:.1f}" for k in snaps) + " s"))

    # goal
    g = ned_to_cfg(sc.goal.pos_ned_m)
    for ax, (i, j) in ((axz, (0, 2)), (axy, (0, 1))):
        ax.add_patch(Circle((g[i], g[j]), sc.goal.radius_m, fill=False, color="k", lw=0.8))
        ax.plot(g[i], g[j], marker="*", color="k", ms=8)
    ax3.scatter(g[0], g[1], g[2], marker="*", color="k", s=50)

    ax3.set_xlabel("x north [m]")
    ax3.set_ylabel("y east [m]")
    ax3.set_zlabel("z alt [m]")
    axz.set_xlabel("x north [m]")
    axz.set_ylabel("z alt [m]")
    axy.set_xlabel("x north [m]")
    axy.set_ylabel("y east [m]")
    for ax in (axz, axy):
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
    # 3D view: equal scale on all axes, limits from the flown paths (and the obstacles near them)
    lo, hi = lim_lo, lim_hi
    ax3.set_xlim(lo[0], hi[0])
    ax3.set_ylim(lo[1], hi[1])
    ax3.set_zlim(lo[2], hi[2])
    try:
        ax3.set_box_aspect(tuple(np.maximum(hi - lo, 0.35 * float(np.max(hi - lo)))))
    except AttributeError:  # old matplotlib
        pass
    axl.legend([h for h, _ in handles], [s for _, s in handles], loc="upper left", frameon=False)
    fig.suptitle(title or f"{sc.name} ({rec.loop} loop, {rec.outcome.value}, {rec.duration_s:.1f} s)")
    fig.tight_layout()
    fig.subplots_adjust(wspace=0.35)   # room between the 3D view's z label and the xz view's y label
    fig.savefig(path)
    plt.close(fig)


def write_report(rec: FlightRecord, out_dir: Path, safety_radius_m: float | None = None) -> dict[str, Any]:
    """Write ``flight.png`` and ``metrics.json`` into ``out_dir`` (created); return the metrics."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    m = compute_metrics(rec)
    write_metrics(m, out_dir / "metrics.json")
    plot_flight(rec, out_dir / "flight.png", safety_radius_m)
    return m
