"""Companion benchmark sections (see ``scripts/bench.py``): ``section(quick) -> dict``."""
from __future__ import annotations

import time

import numpy as np


def leader_section(quick: bool) -> dict:
    """Leader planner: initial plan and receding-horizon re-plan times, IPOPT vs scipy SLSQP baseline.

    Two layouts: ``wall`` (a box between start and goal 8 m apart, thesis fig. 7.6 scale x2) and
    ``big`` (an 8 x 8 x 6 m block, start and goal 24 m apart, ceiling 5 m: the path goes round it).
    The re-plan sequence follows the plan every 0.5 s from a state perturbed by a few cm / 0.02 rad
    (seeded); at every step the same problem is also solved with SLSQP (exact CasADi derivatives),
    which does not drive the sequence. Times are ``perf_counter`` around the whole call.
    """
    from companion.elements import TrajState
    from companion.frames import cfg_to_ned
    from companion.leader import LeaderPlanner, LeaderSettings
    from companion.obstacles import Box

    layouts = {
        "wall": (LeaderSettings(), [Box.from_corners(cfg_to_ned([3, -1, 0]), cfg_to_ned([5, 1, 2]), "wall")],
                 cfg_to_ned([0, 0, 1]), cfg_to_ned([8, 0, 1])),
        "big": (LeaderSettings(alt_max_m=5.0),
                [Box.from_corners(cfg_to_ned([8, -4, 0]), cfg_to_ned([16, 4, 6]), "block")],
                cfg_to_ned([0, 0, 2]), cfg_to_ned([24, 0, 2])),
    }
    rng = np.random.default_rng(7)
    reps_initial = 2 if quick else 5
    out: dict = {}
    init_ms, build_ms, rep_ms, base_ms, usable, ratios, obj_rel = [], [], [], [], [], [], []
    fatrop_ms, fatrop_usable = [], []
    print(f"{'layout':6} {'what':24} {'p50 ms':>8} {'p90':>8} {'p99':>8} {'max':>8}  notes")
    for name, (st, boxes, start, goal) in layouts.items():
        planner = LeaderPlanner(st, boxes)
        t0 = time.perf_counter()
        res = planner.initial_plan(0.0, start, 0.0, goal)
        build_ms.append((time.perf_counter() - t0) * 1e3)
        times = []
        for _ in range(reps_initial):
            t0 = time.perf_counter()
            res = planner.initial_plan(0.0, start, 0.0, goal)
            times.append((time.perf_counter() - t0) * 1e3)
        init_ms += times
        print(f"{name:6} {'initial (built)':24} {np.median(times):8.1f} {'':8} {'':8} {max(times):8.1f}  "
              f"first call incl. build {build_ms[-1]:.0f} ms, {res.status.value}, "
              f"{len(res.trajectory.elements) if res.trajectory else 0} elements, "
              f"path {len(res.path_ned_m)} pts, clearance {res.min_clearance_m:.2f} m")
        out[f"leader_{name}_initial_status"] = res.status.value
        if not res.status.usable:
            continue
        prev = res.trajectory
        t = 0.0
        step = 0
        max_steps = 8 if quick else 60
        rep, base, fat = [], [], []
        while step < max_steps and t + 0.5 < prev.t_end_s - 1.0:
            t += 0.5
            step += 1
            s = prev.sample(t)
            state = TrajState(t, s.pos_ned_m + rng.normal(0, 0.03, 3), s.vel_ned_mps, s.acc_ned_mps2,
                              s.yaw_rad + rng.normal(0, 0.02), s.yaw_rate_radps)
            t0 = time.perf_counter()
            rr = planner.replan(t, state, prev, goal)
            rep.append((time.perf_counter() - t0) * 1e3)
            usable.append(rr.status.usable and rr.status.name != "FALLBACK")
            t0 = time.perf_counter()
            rb = planner.replan(t, state, prev, goal, solver="slsqp")
            base.append((time.perf_counter() - t0) * 1e3)
            if not quick or step <= 3:
                t0 = time.perf_counter()
                rf = planner.replan(t, state, prev, goal, solver="fatrop")
                fat.append((time.perf_counter() - t0) * 1e3)
                fatrop_usable.append(rf.status.usable and rf.status.name != "FALLBACK")
            if np.isfinite(rr.objective) and np.isfinite(rb.objective) and rb.objective > 0:
                obj_rel.append(rr.objective / rb.objective)
            ratios.append(base[-1] / rep[-1])
            prev = rr.trajectory
        rep_ms += rep
        base_ms += base
        fatrop_ms += fat
        for label, arr in (("replan ipopt", rep), ("replan slsqp baseline", base), ("replan fatrop", fat)):
            if arr:
                q = np.percentile(arr, [50, 90, 99])
                print(f"{name:6} {label:24} {q[0]:8.1f} {q[1]:8.1f} {q[2]:8.1f} {max(arr):8.1f}  n={len(arr)}")
    if init_ms:
        out["leader_initial_p50_ms"] = float(np.median(init_ms))
        out["leader_initial_first_call_ms"] = float(np.max(build_ms))
    if rep_ms:
        q = np.percentile(rep_ms, [50, 90, 99])
        out.update(leader_replan_p50_ms=float(q[0]), leader_replan_p90_ms=float(q[1]),
                   leader_replan_p99_ms=float(q[2]), leader_replan_max_ms=float(np.max(rep_ms)),
                   leader_replan_baseline_p50_ms=float(np.median(base_ms)),
                   leader_replan_baseline_p99_ms=float(np.percentile(base_ms, 99)),
                   leader_replan_baseline_ratio_p50=float(np.median(ratios)),
                   leader_replan_objective_vs_baseline_p50=float(np.median(obj_rel)) if obj_rel else None,
                   leader_replan_usable_fraction=float(np.mean(usable)),
                   leader_replan_n=len(rep_ms))
    if fatrop_ms:
        out["leader_replan_fatrop_p50_ms"] = float(np.median(fatrop_ms))
        out["leader_replan_fatrop_usable_fraction"] = float(np.mean(fatrop_usable))
    print(f"baseline/ipopt time ratio p50 {out.get('leader_replan_baseline_ratio_p50', float('nan')):.2f}, "
          f"objective ipopt/slsqp p50 {out.get('leader_replan_objective_vs_baseline_p50') or float('nan'):.4f}, "
          f"usable (not fallback) {out.get('leader_replan_usable_fraction', float('nan')):.3f}")
    return out


SECTIONS = {"leader": leader_section}
