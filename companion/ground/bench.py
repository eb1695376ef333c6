"""Benchmarks of the planning core and the simulator's speed-up: ``SECTIONS = {"follower": fn, ...}``, ``fn(quick) -> dict``.

Each section prints a table and returns JSON-able numbers (collected by ``scripts/bench.py``).
This module is an adapter (it prints and reads clocks); the planners it measures are pure.
"""
from __future__ import annotations

import math
import time

import numpy as np

from companion.core.elements import Element, Trajectory, TrajState
from companion.core.follower import FollowerMPC, FollowerSettings, Slot, _objects_at, seed_elements, slot_target, \
    solve_instance_slsqp
from companion.core.obstacles import Box
from companion.core.results import SolveStatus
from companion.onboard import codecache


# ----------------------------------------------------------------------------------------------
# A closed-loop follower scenario
# ----------------------------------------------------------------------------------------------
def leader_with_turn(t0_s: float = 0.0) -> Trajectory:
    """Leader plan: 4 s straight north at 1 m/s, a 90 deg right turn (r = 2.5 m), then east, 2 m up."""
    om = 1.0 / 2.5
    return Trajectory(t0_s, (0.0, 0.0, -2.0), 0.0,
                      [Element(1.0, 0.0, 0.0, 6.0), Element(1.0, 0.0, om, (math.pi / 2) / om),
                       Element(1.0, 0.0, 0.0, 20.0)], 1.0, 0.0)


def _obstacles(n: int, rng: np.random.Generator, leader: Trajectory, slot: Slot) -> list[Box]:
    """``n`` boxes scattered around the formation's path, never on the slot path itself."""
    boxes = []
    ts = np.linspace(0.0, 20.0, 400)
    path = np.array([slot_target(leader, slot, t).pos_ned_m for t in ts[::8]])
    tries = 0
    while len(boxes) < n and tries < 5000:
        tries += 1
        t = rng.uniform(2.0, 18.0)
        c = slot_target(leader, slot, t).pos_ned_m + rng.normal(0, 1.6, 3) * np.array([1, 1, 0.3])
        h = rng.uniform(0.15, 0.4, 3)
        b = Box(tuple(c - h), tuple(c + h), f"b{len(boxes)}")
        d = b.distance(path).min()
        # near enough to matter (inside the penalty zone sometimes), never blocking the slot
        if 0.55 < d < 2.5:
            boxes.append(b)
    return boxes


def closed_loop(settings: FollowerSettings, n_steps: int, n_neigh: int, n_obs: int, seed: int = 0,
                baseline: bool | int = False, exec_s: float | None = None, blocking_box: bool = False,
                stopped_ahead: bool = False):
    """Follower re-planning every ``exec_s`` behind ``leader_with_turn``; returns per-solve records.

    ``baseline``: also solve every instance (or every ``baseline``-th, an int > 1) with SLSQP.
    Hard instances: ``blocking_box`` puts a 0.6 x 1.6 x 1.2 m box across the slot path 2.5 s of flight
    ahead of the start (the detour path); ``stopped_ahead`` a stopped vehicle on the slot path 6 s ahead.
    """
    rng = np.random.default_rng(seed)
    leader = leader_with_turn()
    slot = Slot(1.5, 1.0, 0.0)
    boxes = _obstacles(n_obs, rng, leader, slot)
    stopped = ()
    if blocking_box:
        c = slot_target(leader, slot, 4.5).pos_ned_m
        boxes.append(Box(tuple(c - [0.3, 0.8, 0.6]), tuple(c + [0.3, 0.8, 0.6]), "across"))
    if stopped_ahead:
        stopped = (slot_target(leader, slot, 8.0).pos_ned_m,)
    # neighbours: other formation members flying their own slots (predicted plans, moving)
    nslots = [Slot(1.5, -1.0, 0.0), Slot(3.0, 0.0, 0.0), Slot(0.0, 1.4, 0.5), Slot(3.0, 1.6, -0.4),
              Slot(1.5, 0.0, 1.2), Slot(4.0, -1.2, 0.3)][:n_neigh]
    mpc = FollowerMPC(settings, slot, boxes, compiled=codecache.loader(settings.compiled))
    exec_s = settings.dt_s if exec_s is None else exec_s
    t = 2.0
    st0 = slot_target(leader, slot, t)
    state = TrajState(t, st0.pos_ned_m + np.array([-0.3, 0.2, 0.1]), st0.vel_ned_mps, np.zeros(3), st0.yaw_rad, 0.0)
    prev = None
    rec = []
    for _ in range(n_steps):
        neigh = []
        for ns in nslots:
            st = slot_target(leader, ns, t)
            els = seed_elements(leader, ns, t, settings.n_elements, settings.dt_s)
            neigh.append(Trajectory(t, st.pos_ned_m, st.yaw_rad, els, None, None, settings.limits))
        cpu0 = time.process_time()
        res = mpc.solve(t, state, leader, neigh, stopped, prev)
        item = {"t": t, "status": res.status, "time_s": res.solve_time_s, "obj": res.objective,
                "cpu_s": time.process_time() - cpu0,
                "iters": res.iterations, "clear": res.min_clearance_m, "compiled": mpc.problem.compiled,
                "dev": float(np.linalg.norm(state.pos_ned_m - slot_target(leader, slot, t).pos_ned_m)),
                "instances": tuple(mpc.last_instances)}
        if baseline and len(rec) % max(1, int(baseline)) == 0:
            # the same instance our returned plan solved (after any slot refill)
            inst = mpc.last_instances[-1] if mpc.last_instances else None
            good_b, f_b, wall_b = False, math.nan, math.nan
            if inst is not None:
                els_b, f_b, ok_b, it_b, wall_b = solve_instance_slsqp(mpc, inst, max_iter=100)
                try:
                    tr_b = Trajectory(t, state.pos_ned_m, state.yaw_rad, els_b, inst.p[4], inst.p[5],
                                      settings.limits)
                    objs_fn = lambda ts: _objects_at(np.asarray(ts), boxes, neigh, stopped, settings)
                    good_b = ok_b and mpc.check(tr_b, objs_fn, t, settings.r_a_m)[0]
                except ValueError:
                    pass
            item.update({"base_time_s": wall_b, "base_obj": f_b if good_b else math.nan, "base_ok": good_b,
                         "ours_obj": res.objective, "n_solves": len(mpc.last_instances)})
        rec.append(item)
        prev = res
        t = t + exec_s
        state = res.trajectory.sample(t)
    return rec


def _pct(a, q):
    a = np.asarray([x for x in a if np.isfinite(x)])
    return float(np.percentile(a, q)) if a.size else math.nan


def _stats(prefix: str, values) -> dict:
    """``{prefix}_p50_ms``, ``_p99_ms``, ``_max_ms`` and ``_n`` of solve times in ms."""
    v = [x for x in values if np.isfinite(x)]
    return {f"{prefix}_p50_ms": _pct(v, 50), f"{prefix}_p99_ms": _pct(v, 99),
            f"{prefix}_max_ms": float(np.max(v)) if v else math.nan, f"{prefix}_n": len(v)}


def follower_n10_section(quick: bool) -> dict:
    """The follower target case (issue 14): N = 10, 3 neighbours, 10 boxes, >= 200 closed-loop solves.

    Five closed loops of 40 re-plans (different box layouts) plus hard instances: a box across the slot
    path (detour), a stopped vehicle on the slot path, 6 neighbours, 30 boxes, and both. The p50/p99 are
    over all solves (regular and hard); ``hard_*`` over the hard ones. The SLSQP baseline solves the same
    NLP instances our solver solved (every ``k``-th regular one), in the same process, and the speed-up
    is the ratio of the medians over those instances; the objective ratio says both reached the same
    optimum. ``feasible_fraction``: OK or SUBOPTIMAL (not FALLBACK or INFEASIBLE).
    """
    s = FollowerSettings(n_elements=10)
    n_hard = 24 if quick else 40
    every = 4 if quick else 1
    regular = [r for i in range(5) for r in closed_loop(s, 40, 3, 10, seed=1000 + i, baseline=every)]
    hard_cases = {"box_across": dict(n_neigh=3, n_obs=10, blocking_box=True),
                  "stopped_ahead": dict(n_neigh=3, n_obs=10, stopped_ahead=True),
                  "nb6": dict(n_neigh=6, n_obs=10), "obs30": dict(n_neigh=3, n_obs=30),
                  "nb6_obs30": dict(n_neigh=6, n_obs=30)}
    hard = {}
    for i, (name, kw) in enumerate(hard_cases.items()):
        hard[name] = closed_loop(s, n_hard, seed=2000 + i, **kw)
    every_rec = regular + [r for v in hard.values() for r in v]
    ms = lambda recs: [r["time_s"] * 1e3 for r in recs]
    ok = lambda r: r["status"] in (SolveStatus.OK, SolveStatus.SUBOPTIMAL)
    out = _stats("follower_n10", ms(every_rec))
    # CPU time of the same solves: on a loaded machine wall time includes waiting for a core
    out.update(_stats("follower_n10_cpu", [r["cpu_s"] * 1e3 for r in every_rec]))
    out.update(_stats("follower_n10_hard", ms([r for v in hard.values() for r in v])))
    based = [r for r in regular if "base_time_s" in r]
    b = _stats("follower_n10_baseline", [r["base_time_s"] * 1e3 for r in based])
    ours_same = _pct(ms(based), 50)
    ratio_obj = [r["ours_obj"] / r["base_obj"] for r in based
                 if np.isfinite(r["base_obj"]) and np.isfinite(r["ours_obj"]) and r["base_obj"] > 0]
    out.update(b)
    out.update({"follower_n10_same_instances_p50_ms": ours_same,
                "follower_n10_speedup_p50": b["follower_n10_baseline_p50_ms"] / ours_same,
                "follower_n10_obj_ratio_median": _pct(ratio_obj, 50),
                "follower_n10_baseline_feasible_fraction": float(np.mean([r["base_ok"] for r in based])),
                "follower_n10_feasible_fraction": float(np.mean([ok(r) for r in every_rec])),
                "follower_n10_iters_p50": _pct([r["iters"] for r in every_rec], 50),
                "follower_n10_compiled": bool(every_rec[0]["compiled"])})
    # the same NLP instances solved by the solver alone, compiled and interpreted functions alternately
    # (CPU time, best of 2): what the compiled functions give, measured in this process
    import dataclasses

    from companion.core.follower import get_problem

    solvers = {"compiled": get_problem(s, compiled=codecache.loader(s.compiled)).solver
               if out["follower_n10_compiled"] else None,
               "interpreted": get_problem(dataclasses.replace(s, compiled="off")).solver}
    cpu: dict = {k: [] for k in solvers}
    for r in regular[::2]:
        for inst in r["instances"]:
            for k, sol in solvers.items():
                if sol is None:
                    continue
                best = math.inf
                for _ in range(2):
                    c0 = time.process_time()
                    sol(x0=inst.w0, p=inst.p, lbx=inst.lbx, ubx=inst.ubx, lbg=inst.lbg, ubg=inst.ubg)
                    best = min(best, time.process_time() - c0)
                cpu[k].append(best * 1e3)
    out.update(_stats("follower_n10_solver_interpreted_cpu", cpu["interpreted"]))
    if cpu["compiled"]:
        out.update(_stats("follower_n10_solver_compiled_cpu", cpu["compiled"]))
        out["follower_n10_compiled_speedup_p50"] = float(np.median(np.array(cpu["interpreted"]) /
                                                                  np.array(cpu["compiled"])))
    print(f"N = 10 target case ({'compiled' if out['follower_n10_compiled'] else 'interpreted'} NLP functions)")
    print(f"{'set':14} {'n':>4} {'p50 ms':>7} {'p99':>7} {'max':>7} {'cpu p50':>7} {'feas':>5} {'iters p50':>9}")
    for name, recs in [("regular", regular), *hard.items(), ("all", every_rec)]:
        t_ = ms(recs)
        print(f"{name:14} {len(t_):4d} {_pct(t_, 50):7.1f} {_pct(t_, 99):7.1f} {max(t_):7.1f} "
              f"{_pct([r['cpu_s'] * 1e3 for r in recs], 50):7.1f} "
              f"{np.mean([ok(r) for r in recs]):5.2f} {_pct([r['iters'] for r in recs], 50):9.0f}")
        if name in hard:
            out[f"follower_n10_hard_{name}_p50_ms"] = _pct(t_, 50)
            out[f"follower_n10_hard_{name}_feasible_fraction"] = float(np.mean([ok(r) for r in recs]))
    print(f"SLSQP baseline on {len(based)} of the same instances: p50 {b['follower_n10_baseline_p50_ms']:.1f} ms "
          f"(ours {ours_same:.1f} ms, {out['follower_n10_speedup_p50']:.1f}x), objective ours/baseline median "
          f"{out['follower_n10_obj_ratio_median']:.4f}, baseline feasible "
          f"{out['follower_n10_baseline_feasible_fraction']:.2f}", flush=True)
    if cpu["compiled"]:
        print(f"solver alone on {len(cpu['compiled'])} of the instances, CPU p50: compiled "
              f"{out['follower_n10_solver_compiled_cpu_p50_ms']:.2f} ms, interpreted "
              f"{out['follower_n10_solver_interpreted_cpu_p50_ms']:.2f} ms "
              f"({out['follower_n10_compiled_speedup_p50']:.2f}x)", flush=True)
    return out


def follower_section(quick: bool) -> dict:
    """Follower solve times over closed-loop re-plans, and the SLSQP baseline on the same instances."""
    out = follower_n10_section(quick)
    steps = 16 if quick else 40
    grid = [(5, 3, 10), (3, 3, 10)] if quick else \
        [(n, nb, no) for n in (3, 5, 10) for nb, no in ((0, 3), (3, 10), (6, 30), (3, 30), (0, 10))]
    print(f"{'N':>3} {'nbr':>3} {'obs':>3} | {'p50 ms':>7} {'p90':>7} {'p99':>7} {'max':>7} {'feas':>5} |"
          f" {'SLSQP p50':>9} {'ratio':>6} {'obj ours/base (median)':>22} {'base feas':>9}")
    for n, nb, no in grid:
        s = FollowerSettings(n_elements=n)
        baseline = (nb, no) == (3, 10)
        rec = closed_loop(s, steps, nb, no, seed=n * 100 + nb * 10 + no, baseline=baseline)
        ts = [r["time_s"] * 1e3 for r in rec]
        feas = float(np.mean([r["status"] in (SolveStatus.OK, SolveStatus.SUBOPTIMAL) for r in rec]))
        key = f"follower_n{n}_nb{nb}_obs{no}"
        row = {f"{key}_p50_ms": _pct(ts, 50), f"{key}_p90_ms": _pct(ts, 90), f"{key}_p99_ms": _pct(ts, 99),
               f"{key}_max_ms": float(np.max(ts)), f"{key}_feasible_fraction": feas,
               f"{key}_mean_slot_dev_m": float(np.mean([r["dev"] for r in rec])),
               f"{key}_iters_p50": _pct([r["iters"] for r in rec], 50)}
        line = (f"{n:>3} {nb:>3} {no:>3} | {row[key + '_p50_ms']:7.1f} {row[key + '_p90_ms']:7.1f} "
                f"{row[key + '_p99_ms']:7.1f} {row[key + '_max_ms']:7.1f} {feas:5.2f} |")
        if baseline:
            bt = [r["base_time_s"] * 1e3 for r in rec]
            ratio_obj = [r["ours_obj"] / r["base_obj"] for r in rec
                         if np.isfinite(r["base_obj"]) and np.isfinite(r["ours_obj"]) and r["base_obj"] > 0]
            bfeas = float(np.mean([r["base_ok"] for r in rec]))
            row.update({f"{key}_baseline_p50_ms": _pct(bt, 50), f"{key}_baseline_p99_ms": _pct(bt, 99),
                        f"{key}_speedup_p50": _pct(bt, 50) / row[key + "_p50_ms"],
                        f"{key}_obj_ratio_median": _pct(ratio_obj, 50),
                        f"{key}_baseline_feasible_fraction": bfeas})
            line += (f" {row[key + '_baseline_p50_ms']:9.1f} {row[key + '_speedup_p50']:6.1f}"
                     f" {row[key + '_obj_ratio_median']:22.3f} {bfeas:9.2f}")
            if n == 10:   # the target case has its own keys (follower_n10_section)
                print(line, flush=True)
                out.update(row)
                continue
            out.update({f"follower_n{n}_p50_ms": row[key + "_p50_ms"], f"follower_n{n}_p99_ms": row[key + "_p99_ms"],
                        f"follower_n{n}_baseline_p50_ms": row[key + "_baseline_p50_ms"],
                        f"follower_n{n}_feasible_fraction": feas,
                        f"follower_n{n}_speedup_p50": row[key + "_speedup_p50"],
                        f"follower_n{n}_obj_ratio_median": row[key + "_obj_ratio_median"]})
        print(line, flush=True)
        out.update(row)
    return out


SECTIONS = {"follower": follower_section}


# -- leader planner (companion/core/leader.py owner) ------------------------------------------------------
def _leader_scenario_planner(name: str):
    """Planner, start, yaw and goal of a shipped scenario's leader (its own settings, no wall budget)."""
    import dataclasses

    from companion import scenario as sm
    from companion.core.leader import LeaderPlanner

    sc = sm.load(name)
    st = dataclasses.replace(sc.leader_settings(), max_solve_time_s=1e3)
    return (LeaderPlanner(st, sc.obstacles), sc.hover_start_ned_m(sc.leader.name), sc.start_yaw_rad,
            np.asarray(sc.goal.pos_ned_m, float))


def long_flight_replans(name: str = "big_obstacle", period_s: float = 0.5) -> dict:
    """The leader alone on a shipped scenario: initial plan, then a re-plan every ``period_s`` from the
    state on its plan (the fast loop's leader without noise) until the last second of the plan.

    Returns the number of re-plans, how many were rejected (FALLBACK: the previous tail was flown) and
    how far the plan's end moved from where the initial plan put it (m).
    """
    planner, start, yaw, goal = _leader_scenario_planner(name)
    res = planner.initial_plan(0.0, start, yaw, goal)
    if not res.status.usable:
        return {"n": 0, "rejected": None, "end_drift_max_m": None, "message": res.message}
    plan = res.trajectory
    end0 = plan.sample(plan.t_end_s).pos_ned_m
    t, n, rejected, drift, times = 0.0, 0, 0, 0.0, []
    reasons = []
    while t + period_s < plan.t_end_s - 1.0:
        t += period_s
        t0 = time.perf_counter()
        rr = planner.replan(t, plan.sample(t), plan, goal)
        times.append((time.perf_counter() - t0) * 1e3)
        n += 1
        if rr.status is SolveStatus.FALLBACK:
            rejected += 1
            reasons.append(rr.message)
        plan = rr.trajectory
        drift = max(drift, float(np.linalg.norm(plan.sample(plan.t_end_s).pos_ned_m - end0)))
    return {"n": n, "rejected": rejected, "end_drift_max_m": drift, "times_ms": times,
            "reasons": reasons[:3]}


def leader_section(quick: bool) -> dict:
    """Leader planner: initial plans of two shipped scenarios, re-plan times against the SLSQP baseline,
    and the re-plans rejected on a long flight.

    - ``leader_initial_big_ms``: ``big_obstacle``'s initial plan, the first leader call of the process
      (its NLPs are built and the solver plugins loaded in the call; ``..._cpu_ms`` its CPU time);
      ``leader_initial_big_warm_ms``: the same on a new planner once the plugins are loaded.
      ``leader_initial_avoidance_ms``: ``leader_avoidance``'s, median of repeated calls (``..._first_ms``:
      its first call).
    - Re-plans: two layouts, ``wall`` (a box between start and goal 8 m apart) and ``big`` (an
      8 x 8 x 6 m block, start and goal 24 m apart, ceiling 5 m). The sequence follows the plan every
      0.5 s from a state perturbed by a few cm / 0.02 rad (seeded); at every step the same problem is
      also solved with SLSQP (the same NLP: objective, constraints and warm start; exact CasADi
      derivatives; run to convergence), which does not drive the sequence. Times are ``perf_counter``
      (wall) and ``thread_time`` (``*_cpu_*``) around the whole call. "usable" means not a FALLBACK.
    - ``leader_long_replan_rejected``: FALLBACKs among the re-plans of ``long_flight_replans`` on
      ``big_obstacle`` (target 0), with ``leader_long_end_drift_max_m``.
    """
    from companion.core.elements import TrajState
    from companion.core.frames import cfg_to_ned
    from companion.core.leader import LeaderPlanner, LeaderSettings
    from companion.core.obstacles import Box

    out: dict = {}
    print(f"{'layout':8} {'what':24} {'p50 ms':>8} {'p90':>8} {'p99':>8} {'max':>8}  notes")
    planner, start, yaw, goal = _leader_scenario_planner("big_obstacle")
    c0, t0 = time.thread_time(), time.perf_counter()
    res = planner.initial_plan(0.0, start, yaw, goal)
    big_ms = (time.perf_counter() - t0) * 1e3
    out.update(leader_initial_big_ms=big_ms, leader_initial_big_n=1,
               leader_initial_big_cpu_ms=(time.thread_time() - c0) * 1e3,
               leader_initial_big_status=res.status.value)
    planner, start, yaw, goal = _leader_scenario_planner("big_obstacle")
    t0 = time.perf_counter()
    planner.initial_plan(0.0, start, yaw, goal)
    out.update(leader_initial_big_warm_ms=(time.perf_counter() - t0) * 1e3)
    print(f"{'big_obs':8} {'initial, first call':24} {big_ms:8.1f} {'':8} {'':8} {big_ms:8.1f}  {res.status.value}, "
          f"{len(res.trajectory.elements) if res.trajectory else 0} elements, it {res.iterations}, "
          f"CPU {out['leader_initial_big_cpu_ms']:.0f} ms, new planner {out['leader_initial_big_warm_ms']:.0f} ms")
    planner, start, yaw, goal = _leader_scenario_planner("leader_avoidance")
    t0 = time.perf_counter()
    res = planner.initial_plan(0.0, start, yaw, goal)
    first = (time.perf_counter() - t0) * 1e3
    times, cpus = [], []
    for _ in range(3 if quick else 9):
        c0, t0 = time.thread_time(), time.perf_counter()
        res = planner.initial_plan(0.0, start, yaw, goal)
        times.append((time.perf_counter() - t0) * 1e3)
        cpus.append((time.thread_time() - c0) * 1e3)
    out.update(leader_initial_avoidance_ms=float(np.median(times)), leader_initial_avoidance_max_ms=max(times),
               leader_initial_avoidance_n=len(times), leader_initial_avoidance_first_ms=first,
               leader_initial_avoidance_cpu_ms=float(np.median(cpus)),
               leader_initial_avoidance_status=res.status.value)
    print(f"{'avoid':8} {'initial':24} {np.median(times):8.1f} {'':8} {'':8} {max(times):8.1f}  n={len(times)}, "
          f"first call {first:.0f} ms, CPU p50 {np.median(cpus):.0f} ms, {res.status.value}")

    layouts = {
        "wall": (LeaderSettings(max_solve_time_s=1e3),
                 [Box.from_corners(cfg_to_ned([3, -1, 0]), cfg_to_ned([5, 1, 2]), "wall")],
                 cfg_to_ned([0, 0, 1]), cfg_to_ned([8, 0, 1])),
        "big": (LeaderSettings(alt_max_m=5.0, max_solve_time_s=1e3),
                [Box.from_corners(cfg_to_ned([8, -4, 0]), cfg_to_ned([16, 4, 6]), "block")],
                cfg_to_ned([0, 0, 2]), cfg_to_ned([24, 0, 2])),
    }
    rng = np.random.default_rng(7)
    rep_ms, base_ms, usable, base_usable, ratios, obj_rel = [], [], [], [], [], []
    rep_cpu, base_cpu, cpu_ratios = [], [], []
    fat_ms, fat_usable = [], []
    for name, (st, boxes, start, goal) in layouts.items():
        planner = LeaderPlanner(st, boxes)
        res = planner.initial_plan(0.0, start, 0.0, goal)
        out[f"leader_{name}_initial_status"] = res.status.value
        if not res.status.usable:
            continue
        prev = res.trajectory
        t = 0.0
        step = 0
        max_steps = 8 if quick else 60
        rep, base = [], []
        solver_name = planner.settings.solver
        while step < max_steps and t + 0.5 < prev.t_end_s - 1.0:
            t += 0.5
            step += 1
            s = prev.sample(t)
            state = TrajState(t, s.pos_ned_m + rng.normal(0, 0.03, 3), s.vel_ned_mps, s.acc_ned_mps2,
                              s.yaw_rad + rng.normal(0, 0.02), s.yaw_rate_radps)
            c0, t0 = time.thread_time(), time.perf_counter()
            rr = planner.replan(t, state, prev, goal)
            rep.append((time.perf_counter() - t0) * 1e3)
            rep_cpu.append((time.thread_time() - c0) * 1e3)
            usable.append(rr.status.usable and rr.status is not SolveStatus.FALLBACK)
            c0, t0 = time.thread_time(), time.perf_counter()
            rb = planner.replan(t, state, prev, goal, solver="slsqp")
            base.append((time.perf_counter() - t0) * 1e3)
            base_cpu.append((time.thread_time() - c0) * 1e3)
            cpu_ratios.append(base_cpu[-1] / max(rep_cpu[-1], 1e-3))
            base_usable.append(rb.status.usable and rb.status is not SolveStatus.FALLBACK)
            if np.isfinite(rr.objective) and np.isfinite(rb.objective) and rb.objective > 0:
                obj_rel.append(rr.objective / rb.objective)
            ratios.append(base[-1] / rep[-1])
            if not quick:
                t0 = time.perf_counter()
                rf = planner.replan(t, state, prev, goal, solver="fatrop")
                fat_ms.append((time.perf_counter() - t0) * 1e3)
                fat_usable.append(rf.status.usable and rf.status is not SolveStatus.FALLBACK)
            prev = rr.trajectory
        rep_ms += rep
        base_ms += base
        for label, arr in ((f"replan {solver_name}", rep), ("replan slsqp baseline", base)):
            if arr:
                q = np.percentile(arr, [50, 90, 99])
                print(f"{name:8} {label:24} {q[0]:8.1f} {q[1]:8.1f} {q[2]:8.1f} {max(arr):8.1f}  n={len(arr)}")
    if rep_ms:
        q = np.percentile(rep_ms, [50, 90, 99])
        out.update(leader_replan_p50_ms=float(q[0]), leader_replan_p90_ms=float(q[1]),
                   leader_replan_p99_ms=float(q[2]), leader_replan_max_ms=float(np.max(rep_ms)),
                   leader_replan_n=len(rep_ms),
                   leader_replan_baseline_p50_ms=float(np.median(base_ms)),
                   leader_replan_baseline_p99_ms=float(np.percentile(base_ms, 99)),
                   leader_replan_baseline_max_ms=float(np.max(base_ms)),
                   leader_replan_baseline_ratio_p50=float(np.median(ratios)),
                   leader_replan_objective_vs_baseline_p50=float(np.median(obj_rel)) if obj_rel else None,
                   leader_replan_usable_fraction=float(np.mean(usable)),
                   leader_replan_cpu_p50_ms=float(np.median(rep_cpu)),
                   leader_replan_cpu_max_ms=float(np.max(rep_cpu)), leader_replan_cpu_n=len(rep_cpu),
                   leader_replan_baseline_cpu_p50_ms=float(np.median(base_cpu)),
                   leader_replan_baseline_cpu_max_ms=float(np.max(base_cpu)),
                   leader_replan_baseline_cpu_n=len(base_cpu),
                   leader_replan_baseline_cpu_ratio_p50=float(np.median(cpu_ratios)),
                   leader_replan_solver=solver_name,
                   leader_replan_baseline_usable_fraction=float(np.mean(base_usable)))
    if fat_ms:
        out.update(leader_replan_fatrop_p50_ms=float(np.median(fat_ms)),
                   leader_replan_fatrop_max_ms=float(np.max(fat_ms)), leader_replan_fatrop_n=len(fat_ms),
                   leader_replan_fatrop_usable_fraction=float(np.mean(fat_usable)))
    # the keys of earlier versions of this section
    out["leader_initial_first_call_ms"] = out["leader_initial_big_ms"]
    out["leader_initial_p50_ms"] = out["leader_initial_avoidance_ms"]
    lf = long_flight_replans("big_obstacle")
    out.update(leader_long_replan_n=lf["n"], leader_long_replan_rejected=lf["rejected"],
               leader_long_end_drift_max_m=lf["end_drift_max_m"])
    if lf.get("times_ms"):
        out.update(leader_long_replan_p50_ms=float(np.median(lf["times_ms"])),
                   leader_long_replan_max_ms=float(np.max(lf["times_ms"])))
    print(f"{'big_obs':8} {'long flight re-plans':24} {out.get('leader_long_replan_p50_ms', math.nan):8.1f} "
          f"{'':8} {'':8} {out.get('leader_long_replan_max_ms', math.nan):8.1f}  n={lf['n']}, rejected "
          f"{lf['rejected']}, end moved <= {1e3 * (lf['end_drift_max_m'] or 0):.2f} mm {lf['reasons']}")
    print(f"re-plan CPU p50 {out.get('leader_replan_cpu_p50_ms', float('nan')):.1f} ms, baseline "
          f"{out.get('leader_replan_baseline_cpu_p50_ms', float('nan')):.1f} ms (thread_time); baseline/ours "
          f"time ratio p50 {out.get('leader_replan_baseline_ratio_p50', float('nan')):.2f} wall, "
          f"{out.get('leader_replan_baseline_cpu_ratio_p50', float('nan')):.2f} CPU, "
          f"objective ours/slsqp p50 {out.get('leader_replan_objective_vs_baseline_p50') or float('nan'):.4f}, "
          f"usable (not fallback) {out.get('leader_replan_usable_fraction', float('nan')):.3f}")
    return out


SECTIONS["leader"] = leader_section


# -- the simulator's --speedup (timing that tests must not assert) ------------------------------------------
def speedup_section(quick: bool) -> dict:
    """How fast ``python -m sim --speedup K`` really runs: sim seconds per wall second of its loop.

    One vehicle with full telemetry, K = 1, 2, 5; each run flies ``--duration`` sim seconds and the sim
    reports its own loop's real-time factor in its ground truth (start-up excluded). Median of the runs.
    The tests check only that every time field follows sim time (behaviour); this is the timing, which
    depends on the machine and its load.
    """
    import json
    import os
    import socket
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    reps, dur = (1, 4.0) if quick else (3, 10.0)
    out: dict = {}
    print(f"\nsim --speedup K, 1 vehicle, {dur:g} sim s per run, median of {reps}")
    print(f"{'K':>4} {'achieved':>9} {'ratio':>6}")
    with tempfile.TemporaryDirectory() as tmp:
        for k in (1.0, 2.0, 5.0):
            rtf = []
            for r in range(reps):
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    s.bind(("127.0.0.1", 0))
                    port = s.getsockname()[1]
                truth = Path(tmp) / f"truth-{k:g}-{r}.json"
                env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
                subprocess.run([sys.executable, "-m", "sim", "--vehicles", "1", "--port-base", str(port),
                                "--speedup", str(k), "--duration", str(dur), "--truth", str(truth)],
                               cwd=root, env=env, check=True, capture_output=True, timeout=120 + dur / k * 4)
                rtf.append(json.loads(truth.read_text())["run"]["real_time_factor"])
            med = float(np.median(rtf))
            out[f"sim_speedup_{k:g}_achieved"] = round(med, 3)
            out[f"sim_speedup_{k:g}_ratio"] = round(med / k, 3)
            print(f"{k:4g} {med:9.2f} {med / k:6.2f}", flush=True)
    return out


SECTIONS["speedup"] = speedup_section


# ----------------------------------------------------------------------------------------------
# The Zenoh bus: plain TCP against mutual TLS + access control (the default fleet)
# ----------------------------------------------------------------------------------------------
def zenoh_tls_section(quick: bool) -> dict:
    """Start-up time and one-way latency of the bus on loopback, plain TCP vs mTLS + access control.

    Each trial opens two fresh sessions in this process (``bus.benchmark``); trials alternate between the
    two transports so that machine load hits both alike. Medians over the trials are reported.
    """
    import statistics
    import tempfile

    from companion.ground.certs import make_fleet_certs
    from companion.onboard.bus import benchmark

    trials = 3 if quick else 7
    n_msgs, rate_hz = (300, 200.0) if quick else (1000, 200.0)
    res: dict[str, list[dict]] = {"tcp": [], "mtls+acl": []}
    with tempfile.TemporaryDirectory() as d:
        make_fleet_certs(d, "bench", ["bench_tx", "bench_rx"], monitor=False, force=True)
        for _ in range(trials):
            res["tcp"].append(benchmark(n_msgs, rate_hz))
            res["mtls+acl"].append(benchmark(n_msgs, rate_hz, certs_dir=d))
    out = {}
    print(f"{'transport':10s} {'startup ms':>10s} {'lat p50 ms':>10s} {'lat p99 ms':>10s} {'cpu us/msg':>10s} lost")
    for name, rs in res.items():
        row = {"startup_ms_p50": 1e3 * statistics.median(r["startup_s"] for r in rs),
               "latency_ms_p50": statistics.median(r["latency_ms"]["p50"] for r in rs),
               "latency_ms_p99": statistics.median(r["latency_ms"]["p99"] for r in rs),
               "cpu_us_per_msg": statistics.median(r["cpu_us_per_msg"] for r in rs),
               "lost": sum(r["lost"] for r in rs), "trials": trials, "messages": n_msgs, "rate_hz": rate_hz}
        out[name] = row
        print(f"{name:10s} {row['startup_ms_p50']:10.1f} {row['latency_ms_p50']:10.3f} {row['latency_ms_p99']:10.3f} "
              f"{row['cpu_us_per_msg']:10.1f} {row['lost']}")
    return {"zenoh_tls": out}


SECTIONS["zenoh_tls"] = zenoh_tls_section


# ----------------------------------------------------------------------------------------------
# The fast loop's speed on every scenario (issue 14 item 4)
# ----------------------------------------------------------------------------------------------
def fastloop_section(quick: bool) -> dict:
    """Real-time factor of ``./scripts/fly SCENARIO --loop fast`` on every file of ``config/scenarios/``.

    Simulated flight seconds per wall second of the flight loop (set-up, i.e. building the planners and the
    leader's initial plan, excluded: ``FlightRecord.real_time_factor``), reproducible settings (the
    planners' wall-clock budgets lifted, as the tests fly it). ``fastloop_rtf_min`` is the slowest scenario.
    """
    from companion import scenario as scenario_mod
    from companion.ground import fastloop
    from companion.core.follower import get_problem

    out: dict = {}
    print(f"{'scenario':34} {'flight s':>8} {'wall s':>7} {'RTF':>6} {'setup s':>7} {'solves':>6} outcome  NLP")
    for name in scenario_mod.available():
        sc = scenario_mod.load(name)
        cpu0 = time.process_time()
        rec = fastloop.run(sc, fastloop.FastLoopSettings())
        cpu_s = time.process_time() - cpu0
        fs = sc.follower_settings() if sc.followers else None
        compiled = get_problem(fs, compiled=codecache.loader(fs.compiled)).compiled if fs else False
        rtf = rec.real_time_factor
        out[f"fastloop_{name}_rtf"] = rtf
        # flight seconds per CPU second of this process, set-up included (conservative): what an idle
        # core would give; the wall-clock factor above also counts waiting for a core on a loaded machine
        out[f"fastloop_{name}_rtf_cpu"] = rec.duration_s / cpu_s if cpu_s > 0 else math.inf
        print(f"{name:34} {rec.duration_s:8.1f} {rec.wall_time_s:7.1f} {rtf:6.1f} {rec.setup_time_s:7.1f} "
              f"{len(rec.solves):6d} {rec.outcome.value:8} {'compiled' if compiled else 'interpreted'}"
              f"  (flight s per CPU s {out[f'fastloop_{name}_rtf_cpu']:.1f})", flush=True)
    rtfs = [v for k, v in out.items() if k.endswith("_rtf")]
    out["fastloop_rtf_cpu_min"] = float(min(v for k, v in out.items() if k.endswith("_rtf_cpu")))
    out["fastloop_rtf_min"] = float(min(rtfs))
    out["fastloop_rtf_p50"] = float(np.median(rtfs))
    out["fastloop_rtf_n"] = len(rtfs)
    return out


SECTIONS["fastloop"] = fastloop_section


# ----------------------------------------------------------------------------------------------
# Whole companions in SITL: CPU of one companion, setpoint rate of a 7-vehicle fleet (issue 14 item 3)
# ----------------------------------------------------------------------------------------------
def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` (Linux ``/proc``), s; None when it is gone."""
    import os

    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _sitl_flight(sc, out_dir) -> tuple[dict, dict]:
    """Fly ``sc`` in SITL; returns (sitl metrics, CPU fraction of one core per companion over the formation)."""
    from companion.ground import report, sitl

    marks: dict = {}   # vehicle -> [(wall s, cpu s) at the formation's start, the latest sample]

    def hook(ctx, snap):
        if snap.flight_t_s is None:
            return
        now = time.monotonic()
        for name, proc in ctx.companions.items():
            if proc.poll() is not None:
                continue
            c = _cpu_seconds(proc.pid)
            if c is None:
                continue
            marks.setdefault(name, [(now, c), (now, c)])[1] = (now, c)

    run_ = sitl.run(sc, out_dir, sitl.SitlSettings(), hook=hook)
    metrics = sitl.sitl_metrics(run_, report.compute_metrics(run_.record))
    cpu = {n: (m[1][1] - m[0][1]) / (m[1][0] - m[0][0]) for n, m in marks.items() if m[1][0] > m[0][0] + 5.0}
    return metrics, cpu


def _seven_vehicle_scenario(path) -> None:
    """``formation_keeping`` with three more followers: leader + 6 (the fleet of issue 14)."""
    from companion import scenario as scenario_mod

    src = scenario_mod.resolve("formation_keeping").read_text()
    extra = "".join(f'\n[[vehicle]]\nname = "f{i}"\nrole = "follower"\nstart = [{sx}, {sy}, 0.0]\nradius_m = 0.35\n'
                    f'slot = [{p}, {q}, {r}]\n'
                    for i, (sx, sy, p, q, r) in enumerate([(-4.0, -3.5, 4.0, -3.5, 0.0), (-4.0, 3.5, 4.0, 3.5, 0.0),
                                                            (-6.5, 0.0, 6.5, 0.0, 0.0)], start=4))
    head, tail = src.split("[formation]", 1)
    text = head + extra + "\n[formation]" + tail
    text = text.replace('name = "formation_keeping"', 'name = "formation_keeping_7"')
    path.write_text(text)


def companion_section(quick: bool) -> dict:
    """SITL flights with one companion process per vehicle and the simulator on this machine.

    ``formation_keeping`` (leader + 3 followers, 60 Hz stream, re-plans every 0.5 s, N = 10): each
    companion's CPU time over the formation (from the formation's start to its last sample, Linux
    ``/proc``) divided by the wall time, as a fraction of one core; ``companion_cpu_fraction`` is the mean
    over the followers. Then leader + 6 followers (``formation_keeping`` plus three slots):
    ``e2e_7_setpoint_rate_min_hz`` is the fewest setpoints any vehicle sent in a 1 s window while it
    streamed (``sitl_metrics``). Both depend on the machine's load: run them on a quiet machine.
    """
    import tempfile
    from pathlib import Path

    from companion import scenario as scenario_mod

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        m, cpu = _sitl_flight(scenario_mod.load("formation_keeping"), Path(tmp) / "fk")
        sc = scenario_mod.load("formation_keeping")
        fol = [cpu[v.name] for v in sc.followers if v.name in cpu]
        out.update({"companion_cpu_fraction": float(np.mean(fol)) if fol else math.nan,
                    "companion_cpu_fraction_max": float(np.max(fol)) if fol else math.nan,
                    "companion_cpu_fraction_n": len(fol),
                    "companion_cpu_fraction_leader": cpu.get(sc.leader.name, math.nan),
                    "e2e_4_setpoint_rate_min_hz": m.get("setpoint_rate_min_hz")})
        print("formation_keeping (leader + 3), CPU fraction of one core per companion over the formation: "
              + ", ".join(f"{k} {v:.3f}" for k, v in sorted(cpu.items()))
              + f"; fewest setpoints in a 1 s window {m.get('setpoint_rate_min_hz')}", flush=True)
        if not quick:
            p7 = Path(tmp) / "formation_keeping_7.toml"
            _seven_vehicle_scenario(p7)
            m7, cpu7 = _sitl_flight(scenario_mod.load(p7), Path(tmp) / "fk7")
            out.update({"e2e_7_setpoint_rate_min_hz": m7.get("setpoint_rate_min_hz"),
                        "e2e_7_cpu_fraction_mean": float(np.mean(list(cpu7.values()))) if cpu7 else math.nan,
                        "e2e_7_all_reached_goal": m7.get("all_reached_goal")})
            print(f"leader + 6: fewest setpoints in a 1 s window {m7.get('setpoint_rate_min_hz')}, CPU per companion "
                  + ", ".join(f"{k} {v:.3f}" for k, v in sorted(cpu7.items())), flush=True)
    return out


SECTIONS["companion"] = companion_section
