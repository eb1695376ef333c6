"""Clearance under load: ``./scripts/clearance_runs [--runs 5] [--hogs 2] [--scenario follower_failure]
[--out FILE.json]``.

Flies a SITL scenario (default ``follower_failure``: f2 stops and hovers, f1 must get past it) ``--runs``
times, one flight at a time, with ``--hogs`` busy-loop processes competing for the CPU for the whole of
every flight (started before the simulator, stopped after it), and reports per run from the simulator's
ground truth:

- ``min_follower_gap_m``: the smallest surface gap (centre distance minus both radii) of any pair of
  vehicles with a follower in it, against the followers' ``r_a_m``; ``margin_m`` = gap - r_a (the
  target: >= 0 in every run);
- ``downwash_s``: the seconds any follower spent in another vehicle's downwash column
  (``report.downwash_time_s``; the target: 0);
- ``tracking_rms_m`` / ``tracking_max_m``: the worst follower's distance to its own plan (RMS, max: how
  far real tracking strays from what the planner kept clear), ``contacts`` and ``outcome``.

A run counts only when the formation reached the goal and every companion exited 0 (``flew``): on a
starved machine the simulator can stall and every companion lose its autopilot link before take-off.
Prints a table and writes ``{"rows": [...], "summary": {...}}`` as JSON (exit 0 when every run flew and
met the targets, 1 otherwise, 2 on bad arguments). Each flight takes about a
minute of real time; the numbers are pessimistic on a loaded machine by design.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def _hogs(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass


def run_row(sc, run, metrics: dict) -> dict:
    """One run's row (see the module docstring) from a ``sitl.SitlRun`` and its ``sitl_metrics``."""
    from companion.scenario import Role

    radius = {v.name: v.radius_m for v in sc.vehicles}
    role = {v.name: v.role for v in sc.vehicles}
    best = math.inf
    from companion.ground.sitl import _split_pair

    for key, d in run.truth.get("min_separation_by_pair_m", {}).items():
        a, b = _split_pair(key, radius)
        if Role.FOLLOWER in (role[a], role[b]):
            best = min(best, d - radius[a] - radius[b])
    r_a = sc.follower_settings().r_a_m
    sp = metrics.get("setpoint_by_vehicle") or {}
    track = {v.name: (sp.get(v.name) or {}).get("track_err_rms_m") for v in sc.followers}
    rms = [x for x in track.values() if x is not None]
    mx = [x for x in ((sp.get(v.name) or {}).get("track_err_max_m") for v in sc.followers) if x is not None]
    return {"min_follower_gap_m": round(best, 3) if math.isfinite(best) else None, "r_a_m": r_a,
            "margin_m": round(best - r_a, 3) if math.isfinite(best) else None,
            "downwash_s": metrics.get("follower_downwash_s"),
            "tracking_rms_m": max(rms) if rms else None, "tracking_max_m": max(mx) if mx else None,
            "tracking_rms_by_follower_m": track,
            "contacts": int(run.truth.get("collisions", 0)), "outcome": run.record.outcome.value,
            "exit_codes": dict(run.exit_codes)}


def flew(row: dict) -> bool:
    """A run measures something only when the formation flew it to the goal with every companion exiting
    0 (a run whose companions all lost their autopilot link, the simulator starved, flew nothing)."""
    codes = row.get("exit_codes") or {}
    return row.get("outcome") == "reached" and bool(codes) and all(c == 0 for c in codes.values())


def summary(rows: list[dict]) -> dict:
    """Worst and median margin, worst downwash time, and whether every run flew and met the targets."""
    m = [r["margin_m"] for r in rows if r.get("margin_m") is not None]
    dw = [r["downwash_s"] or 0.0 for r in rows]
    return {"runs": len(rows), "runs_flown": sum(flew(r) for r in rows), "margin_worst_m": min(m) if m else None,
            "margin_median_m": statistics.median(m) if m else None, "downwash_worst_s": max(dw, default=None),
            "contacts": sum(r["contacts"] for r in rows),
            "passed": bool(rows) and len(m) == len(rows) and min(m) >= 0.0 and max(dw) == 0.0
            and all(r["contacts"] == 0 for r in rows) and all(flew(r) for r in rows)}


def main(argv=None) -> int:
    from companion import scenario
    from companion.ground import report, sitl

    ap = argparse.ArgumentParser(description="SITL clearance under CPU load (companion/ground/clearance.py)")
    ap.add_argument("--runs", type=int, default=5, help="flights (default 5)")
    ap.add_argument("--hogs", type=int, default=2, help="busy-loop processes during every flight (default 2)")
    ap.add_argument("--scenario", default="follower_failure", help="scenario name or path (default %(default)s)")
    ap.add_argument("--out", type=Path, default=None, help="JSON file for the rows and the summary")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run directories under this folder")
    a = ap.parse_args(argv)
    if a.runs < 1 or a.hogs < 0:
        print("clearance_runs: --runs must be >= 1 and --hogs >= 0", file=sys.stderr)
        return 2
    try:
        sc = scenario.load(a.scenario)
    except scenario.ScenarioError as exc:
        print(f"clearance_runs: {exc}", file=sys.stderr)
        return 2
    rows = []
    print(f"{'run':>3} {'gap_m':>6} {'r_a_m':>5} {'margin':>7} {'downwash_s':>10} {'track_rms':>9} "
          f"{'track_max':>9} {'contacts':>8} outcome", flush=True)
    for i in range(a.runs):
        base = a.keep if a.keep is not None else Path(tempfile.mkdtemp(prefix="clearance-"))
        out = base / f"run{i + 1}"
        out.mkdir(parents=True, exist_ok=True)
        hogs = _hogs(a.hogs)
        try:
            run = sitl.run(sc, out, sitl.SitlSettings())
        except sitl.SitlError as exc:
            rows.append({"run": i + 1, "error": str(exc), "margin_m": None, "downwash_s": None, "contacts": 0})
            print(f"{i + 1:3d} failed: {exc}", flush=True)
            continue
        finally:
            _stop(hogs)
        m = sitl.sitl_metrics(run, report.compute_metrics(run.record))
        row = {"run": i + 1, **run_row(sc, run, m), "dir": str(out)}
        rows.append(row)

        def f(x, w, p=3):
            return f"{x:{w}.{p}f}" if isinstance(x, (int, float)) and x is not None else f"{'-':>{w}}"

        print(f"{i + 1:3d} {f(row['min_follower_gap_m'], 6)} {row['r_a_m']:5.2f} {f(row['margin_m'], 7)} "
              f"{f(row['downwash_s'], 10, 2)} {f(row['tracking_rms_m'], 9)} {f(row['tracking_max_m'], 9)} "
              f"{row['contacts']:8d} {row['outcome']}", flush=True)
    s = summary(rows)
    print(f"{s['runs_flown']} of {s['runs']} runs flown to the goal; worst margin {s['margin_worst_m']} m, median "
          f"{s['margin_median_m']} m, worst downwash {s['downwash_worst_s']} s, contacts {s['contacts']}: "
          f"{'PASS' if s['passed'] else 'FAIL'}")
    if a.out is not None:
        a.out.write_text(json.dumps({"scenario": sc.name, "hogs": a.hogs, "rows": rows, "summary": s}, indent=1))
    return 0 if s["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
