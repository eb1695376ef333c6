"""Repeated flights for the scenarios' ``[expect]`` bounds: fly, then summarise worst and median per loop.

Usage::

    python -m companion.ground.bounds fly --loop fast|sitl [--runs 5] [--out DIR] [--speedup K] [SCENARIO ...]
    python -m companion.ground.bounds summary DIR [--json FILE]

``fly`` flies each scenario (default: every file in ``config/scenarios/``) ``--runs`` times with
``./scripts/fly``'s entry point in a subprocess, one flight at a time, into
``DIR/<scenario>/<loop>-<i>/`` (each run folder holds the flight's ``metrics.json``; an existing
``metrics.json`` is kept, so an interrupted series resumes where it stopped). ``DIR/meta.json`` records the
commit and the date. ``summary`` reads every run folder under ``DIR`` and prints, per scenario and loop,
the worst and the median of each bounded metric and the bound the project's rule derives from them
(:func:`derived_bound`: the worst of the runs times :data:`MARGIN`, rounded up to 0.05 m).

The statistics are pure functions of the metrics dictionaries (:func:`summarise`).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]

#: The rule for a bound: the worst of the repeated runs times this factor.
MARGIN = 1.2
#: Bounds are rounded up to this step, m.
STEP_M = 0.05

#: Metrics with an upper bound (larger is worse) and their ``[expect]`` key.
UPPER = {"formation_error_rms_m": "formation_error_rms_max_m",
         "formation_error_max_m": "formation_error_max_max_m"}
#: Metrics where smaller is worse (reported, not bounded by the factor rule).
LOWER = ("min_separation_m", "min_obstacle_clearance_m")


def derived_bound(worst: float, margin: float = MARGIN, step_m: float = STEP_M) -> float:
    """``worst * margin`` rounded up to a multiple of ``step_m``.

    >>> derived_bound(0.81)
    1.0
    """
    x = worst * margin
    return round(math.ceil(x / step_m - 1e-9) * step_m, 10)


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Worst, median and derived bound of each bounded metric over ``runs`` (metrics.json dictionaries).

    Returns ``{"n": n, "all_reached_goal": k, "collisions": c, metric: {"worst", "median", "bound"}}``;
    for the LOWER metrics ``worst`` is the smallest value and there is no ``bound``.
    """
    out: dict[str, Any] = {"n": len(runs),
                           "all_reached_goal": sum(bool(r.get("all_reached_goal")) for r in runs),
                           "collisions": sum(len(r.get("collisions") or []) for r in runs)}
    for m in UPPER:
        xs = [float(r[m]) for r in runs if r.get(m) is not None]
        if xs:
            out[m] = {"worst": max(xs), "median": statistics.median(xs), "bound": derived_bound(max(xs))}
    for m in LOWER:
        xs = [float(r[m]) for r in runs if r.get(m) is not None]
        if xs:
            out[m] = {"worst": min(xs), "median": statistics.median(xs)}
    return out


def _git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _scenarios(names: list[str]) -> list[str]:
    if names:
        return names
    return sorted(p.stem for p in (ROOT / "config" / "scenarios").glob("*.toml"))


def cmd_fly(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    meta.setdefault("commit", _git_commit())
    meta.setdefault("started_utc", _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M"))
    meta.setdefault("speedup", {})[args.loop] = args.speedup
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    for name in _scenarios(args.scenarios):
        for i in range(args.runs):
            run_dir = out / name / f"{args.loop}-{i}"
            if (run_dir / "metrics.json").exists():
                continue
            cmd = [sys.executable, "-m", "companion.ground.fly", name, "--loop", args.loop,
                   "--out", str(run_dir), "--quiet"]
            if args.loop == "sitl" and args.speedup != 1.0:
                cmd += ["--speedup", str(args.speedup)]
            t0 = _dt.datetime.now()
            rc = subprocess.run(cmd, cwd=ROOT).returncode
            dt = (_dt.datetime.now() - t0).total_seconds()
            print(f"{name} {args.loop}-{i}: exit {rc}, {dt:.0f} s", flush=True)
    return 0


def collect(out: Path) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """``{scenario: {loop: [metrics, ...]}}`` from the run folders under ``out``."""
    res: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for p in sorted(Path(out).glob("*/*-*/metrics.json")):
        loop = p.parent.name.rsplit("-", 1)[0]
        res.setdefault(p.parent.parent.name, {}).setdefault(loop, []).append(json.loads(p.read_text()))
    return res


def cmd_summary(args) -> int:
    data = collect(Path(args.out))
    table = {sc: {loop: summarise(runs) for loop, runs in loops.items()} for sc, loops in data.items()}
    for sc, loops in table.items():
        for loop, s in sorted(loops.items()):
            cells = []
            for m in (*UPPER, *LOWER):
                if m in s:
                    v = s[m]
                    b = f" -> {v['bound']:.2f}" if "bound" in v else ""
                    cells.append(f"{m} worst {v['worst']:.2f} med {v['median']:.2f}{b}")
            print(f"{sc:34s} {loop:4s} n={s['n']} goal={s['all_reached_goal']} coll={s['collisions']} | "
                  + " | ".join(cells))
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bounds", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fly", help="fly every scenario --runs times in one loop")
    f.add_argument("scenarios", nargs="*")
    f.add_argument("--loop", choices=("fast", "sitl"), required=True)
    f.add_argument("--runs", type=int, default=5)
    f.add_argument("--out", default=str(ROOT / "runs" / "bounds"))
    f.add_argument("--speedup", type=float, default=1.0)
    s = sub.add_parser("summary", help="worst/median per scenario and loop")
    s.add_argument("out")
    s.add_argument("--json", default=None)
    args = p.parse_args(argv)
    return cmd_fly(args) if args.cmd == "fly" else cmd_summary(args)


if __name__ == "__main__":
    raise SystemExit(main())
