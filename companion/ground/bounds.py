"""Repeated flights for the scenarios' ``[expect]`` bounds: fly, then summarise worst and median per loop.

Usage::

    python -m companion.ground.bounds fly --loop fast|sitl [--runs 5] [--out DIR] [--speedup K] [SCENARIO ...]
    python -m companion.ground.bounds summary DIR [--json FILE]
    python -m companion.ground.bounds results DIR [--dest docs/results]
    python -m companion.ground.bounds annotate DIR [SCENARIO ...]
    python -m companion.ground.bounds table DIR

``fly`` flies each scenario (default: every file in ``config/scenarios/``) ``--runs`` times with
``./scripts/fly``'s entry point in a subprocess, one flight at a time, into
``DIR/<scenario>/<loop>-<i>/`` (each run folder holds the flight's ``metrics.json``; an existing
``metrics.json`` is kept, so an interrupted series resumes where it stopped). ``DIR/meta.json`` records the
commit and the date. ``summary`` reads every run folder under ``DIR`` and prints, per scenario and loop,
the worst and the median of each bounded metric and the bound the project's rule derives from them
(:func:`derived_bound`: the worst of the runs times :data:`MARGIN`, rounded up to 0.05 m; the clearance's
tracking margin from the worst follower surface gap, :func:`derived_surface_margin`). Runs in which a
companion failed (exit code not 0) are left out of the statistics and counted apart. ``results`` writes
``docs/results/<scenario>-<loop>.json`` (summary, every run's key numbers, the median run's full metrics,
the commit and date); ``annotate`` rewrites each scenario's ``[expect]`` / ``[expect.sitl]`` tables
(the last tables of the file) with the derived bounds and the measurements as comments; ``table`` prints
the README's table.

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
#: The smallest tracking margin of the clearance bound, m (a margin of 0 would fail on sampling alone).
MIN_SURFACE_MARGIN_M = 0.05

#: Metrics with an upper bound (larger is worse) and their ``[expect]`` key.
UPPER = {"formation_error_rms_m": "formation_error_rms_max_m",
         "formation_error_max_m": "formation_error_max_max_m"}
#: Metrics where smaller is worse (reported; the follower gap gives ``surface_margin_m``).
LOWER = ("follower_surface_gap_m", "min_separation_m", "min_obstacle_clearance_m")


def derived_bound(worst: float, margin: float = MARGIN, step_m: float = STEP_M) -> float:
    """``worst * margin`` rounded up to a multiple of ``step_m``.

    >>> derived_bound(0.81)
    1.0
    """
    x = worst * margin
    return round(math.ceil(x / step_m - 1e-9) * step_m, 10)


def derived_surface_margin(worst_gap_m: float, r_a_m: float, margin: float = MARGIN,
                           step_m: float = STEP_M, floor_m: float = MIN_SURFACE_MARGIN_M) -> float:
    """The tracking margin of the clearance bound ``gap >= r_a - margin``: the worst shortfall of a
    follower's surface gap below ``r_a`` times ``margin``, rounded up to ``step_m``, at least ``floor_m``
    and never more than ``r_a`` itself: a bound never allows contact (``gap >= 0``), however close the
    measured runs came.

    >>> derived_surface_margin(0.10, 0.25), derived_surface_margin(0.40, 0.25), derived_surface_margin(0.02, 0.25)
    (0.2, 0.05, 0.25)
    """
    return min(r_a_m, max(floor_m, derived_bound(max(0.0, r_a_m - worst_gap_m), margin, step_m)))


def valid(run: dict[str, Any]) -> bool:
    """A run counts for the statistics unless a companion exited with a failure (SITL: on a loaded
    machine the simulator can stall past the companions' link-loss timeout; such runs measure the machine,
    and are reported apart)."""
    codes = run.get("companion_exit_codes")
    return not codes or all(c == 0 for c in codes.values())


def summarise(runs: list[dict[str, Any]], r_a_m: float | None = None) -> dict[str, Any]:
    """Worst, median and derived bound of each bounded metric over the valid ``runs`` (metrics.json
    dictionaries, with ``follower_surface_gap_m`` and ``follower_track_err_rms_m`` (the worst follower's
    RMS distance from its plan, SITL only) added by :func:`collect`).

    Returns ``{"n": n, "n_valid": k, "invalid": [...], "all_reached_goal": ..., "collisions": ...,
    metric: {"worst", "median", "bound"}}``; for the LOWER metrics ``worst`` is the smallest value and
    the follower gap's entry has the median tracking error ``tracking_m`` and the derived
    ``surface_margin_m`` when ``r_a_m`` is given.
    """
    ok = [r for r in runs if valid(r)]
    out: dict[str, Any] = {"n": len(runs), "n_valid": len(ok),
                           "invalid": [{"outcome": r.get("outcome"), "exit_codes": r.get("companion_exit_codes")}
                                       for r in runs if not valid(r)],
                           "all_reached_goal": sum(bool(r.get("all_reached_goal")) for r in ok),
                           "collisions": sum(len(r.get("collisions") or []) for r in ok)}
    for m in UPPER:
        xs = [float(r[m]) for r in ok if r.get(m) is not None]
        if xs:
            out[m] = {"worst": max(xs), "median": statistics.median(xs), "bound": derived_bound(max(xs))}
    for m in LOWER:
        xs = [float(r[m]) for r in ok if r.get(m) is not None]
        if xs:
            out[m] = {"worst": min(xs), "median": statistics.median(xs)}
            if m == "follower_surface_gap_m" and r_a_m is not None:
                tr = [float(r["follower_track_err_rms_m"]) for r in ok if r.get("follower_track_err_rms_m") is not None]
                out[m]["tracking_m"] = statistics.median(tr) if tr else 0.0
                out[m]["surface_margin_m"] = derived_surface_margin(min(xs), r_a_m)
    out["outcome_reached"] = sum(r.get("outcome") == "reached" for r in ok)
    out["reached"] = sum(r.get("outcome") == "reached" and bool(r.get("all_reached_goal")) for r in ok)
    held = [r for r in ok if r.get("leader_lost_holds")]
    if any("leader_lost_holds" in r for r in ok):
        out["runs_with_leader_lost_holds"] = len(held)
        quiet = [r for r in ok if not r.get("leader_lost_holds")]
        if quiet:
            out["quiet_runs"] = {m: {"worst": max(r[m] for r in quiet), "median": statistics.median(r[m] for r in quiet)}
                                 for m in UPPER if all(r.get(m) is not None for r in quiet)}
            out["quiet_runs"]["n"] = len(quiet)
    rt = [r["sim_run"]["real_time_factor"] for r in ok if isinstance(r.get("sim_run"), dict)]
    if rt:
        out["sim_real_time_factor_median"] = statistics.median(rt)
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
    """``{scenario: {loop: [metrics, ...]}}`` from the run folders under ``out``; each run gets
    ``run_dir`` and, when its scenario loads, ``follower_surface_gap_m``."""
    from companion import scenario as scenario_mod
    from companion.ground.report import follower_surface_gap_m

    res: dict[str, dict[str, list[dict[str, Any]]]] = {}
    scs: dict[str, Any] = {}
    for p in sorted(Path(out).glob("*/*-*/metrics.json")):
        loop = p.parent.name.rsplit("-", 1)[0]
        name = p.parent.parent.name
        m = json.loads(p.read_text())
        m["run_dir"] = str(p.parent)
        logs = sorted((p.parent / "logs").glob("*/*.jsonl"))
        if logs:   # SITL: how often a follower held because the leader's plan had gone stale
            m["leader_lost_holds"] = sum(ln.count('"failsafe": "leader_lost"') for f in logs
                                         for ln in f.read_text().splitlines())
        try:
            sc = scs.setdefault(name, scenario_mod.load(name))
            m["follower_surface_gap_m"] = follower_surface_gap_m(sc, m)
            track = [(m.get("setpoint_by_vehicle") or {}).get(v.name, {}).get("track_err_rms_m")
                     for v in sc.followers]
            track = [x for x in track if x is not None]
            m["follower_track_err_rms_m"] = max(track) if track else None
        except (scenario_mod.ScenarioError, FileNotFoundError, KeyError):
            pass
        res.setdefault(name, {}).setdefault(loop, []).append(m)
    return res


def _r_a_m(name: str) -> float | None:
    from companion import scenario as scenario_mod

    try:
        return scenario_mod.load(name).follower_settings().r_a_m
    except (scenario_mod.ScenarioError, FileNotFoundError):
        return None


def tables(out: Path) -> dict[str, dict[str, dict[str, Any]]]:
    """``{scenario: {loop: summarise(...)}}`` of the runs under ``out``."""
    return {sc: {loop: summarise(runs, _r_a_m(sc)) for loop, runs in loops.items()}
            for sc, loops in collect(out).items()}


def cmd_summary(args) -> int:
    table = tables(Path(args.out))
    for sc, loops in table.items():
        for loop, s in sorted(loops.items()):
            cells = []
            for m in (*UPPER, *LOWER):
                if m in s:
                    v = s[m]
                    b = f" -> {v['bound']:.2f}" if "bound" in v else ""
                    b += f" -> margin {v['surface_margin_m']:.2f}" if "surface_margin_m" in v else ""
                    cells.append(f"{m} worst {v['worst']:.2f} med {v['median']:.2f}{b}")
            print(f"{sc:32s} {loop:4s} n={s['n']} valid={s['n_valid']} goal={s['all_reached_goal']} "
                  f"coll={s['collisions']} | " + " | ".join(cells))
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=2) + "\n")
    return 0


def run_commit(meta: dict[str, Any], scenario: str, loop: str) -> str:
    """The commit a scenario's runs in ``loop`` were flown on: ``meta["commit_by"]["<scenario>/<loop>"]``
    (a series assembled from several measurements) or ``meta["commit"]``."""
    return meta.get("commit_by", {}).get(f"{scenario}/{loop}", meta.get("commit", "unknown"))


def _meta(out: Path) -> dict[str, Any]:
    p = Path(out) / "meta.json"
    return json.loads(p.read_text()) if p.exists() else {}


def cmd_results(args) -> int:
    """docs/results/<scenario>-<loop>.json: the summary, every run's key numbers and the full metrics of
    the median run (by formation error RMS), with the commit and date they were measured at."""
    out, meta = Path(args.out), _meta(Path(args.out))
    dest = Path(args.dest)
    dest.mkdir(parents=True, exist_ok=True)
    keys = ("outcome", "all_reached_goal", "formation_error_rms_m", "formation_error_max_m",
            "follower_surface_gap_m", "follower_track_err_rms_m", "min_separation_m", "min_obstacle_clearance_m",
            "setpoint_rate_min_hz", "leader_lost_holds",
            "companion_exit_codes", "sim_run")
    for sc, loops in collect(out).items():
        for loop, runs in loops.items():
            ok = sorted((r for r in runs if valid(r)), key=lambda r: r["formation_error_rms_m"])
            median_run = ok[(len(ok) - 1) // 2] if ok else runs[0]
            doc = {"scenario": sc, "loop": loop, "commit": run_commit(meta, sc, loop),
                   "measured_utc": meta.get("started_utc"), "speedup": meta.get("speedup", {}).get(loop, 1.0),
                   "rule": f"bound = worst of the valid runs x {MARGIN}, rounded up to {STEP_M} m",
                   "summary": summarise(runs, _r_a_m(sc)),
                   "runs": [{k: r.get(k) for k in keys} for r in runs],
                   "median_run_metrics": {k: v for k, v in median_run.items() if k != "run_dir"}}
            (dest / f"{sc}-{loop}.json").write_text(json.dumps(doc, indent=2) + "\n")
            print(f"wrote {dest / f'{sc}-{loop}.json'}")
    return 0


def expect_section(name: str, table: dict[str, dict[str, Any]], meta: dict[str, Any],
                   flags: dict[str, bool]) -> str:
    """The ``[expect]`` (fast loop) and ``[expect.sitl]`` tables of scenario ``name`` from its summaries,
    each bound with its measured worst / median as a comment. ``flags``: the boolean keys to keep."""
    date = (meta.get("started_utc") or "")[:10]
    lines = []
    for loop, header in (("fast", "[expect]"), ("sitl", "[expect.sitl]")):
        commit = run_commit(meta, name, loop)
        s = table.get(loop)
        if s is None:
            continue
        if s["n_valid"] == 0:
            outcomes = ", ".join(sorted({str(r["outcome"]) for r in s["invalid"]}))
            lines += ["", f"# no [expect.{loop}]: in all {s['n']} {loop} runs ({date}, commit {commit}) a companion "
                      f"failed (outcomes: {outcomes}); {loop} flights are checked against [expect]"]
            continue
        what = "fast loop" if loop == "fast" else f"SITL at {meta.get('speedup', {}).get('sitl', 1.0):g}x real time"
        skipped = f"; {s['n'] - s['n_valid']} run(s) left out: a companion failed" if s["n"] > s["n_valid"] else ""
        lines += ["", header] if lines else [header]
        if loop == "fast":
            lines.append("# bounds of the fast loop; [expect.sitl] below replaces the keys it names in SITL")
        lines.append(f"# derived by ./scripts/bounds_runs: worst of the runs x {MARGIN}, rounded up to {STEP_M} m;")
        lines.append(f"# {what}, {s['n_valid']} runs{skipped}, {date}, commit {commit}; comments: worst / median")
        if s.get("runs_with_leader_lost_holds"):
            q = s.get("quiet_runs")
            rest = (f"; the other {q['n']}: RMS worst {q['formation_error_rms_m']['worst']:.2f}, max worst "
                    f"{q['formation_error_max_m']['worst']:.2f} m" if q else "")
            lines.append(f"# in {s['runs_with_leader_lost_holds']} of them followers held on a stale leader plan "
                         f"(leader solves slowed by the machine's load){rest}")
        for metric, key in UPPER.items():
            if metric in s:
                v = s[metric]
                lines.append(f"{key} = {v['bound']:.2f}".ljust(34) + f"# {v['worst']:.2f} / {v['median']:.2f} m")
        g = s.get("follower_surface_gap_m")
        if g and "surface_margin_m" in g:
            track = f"; tracking error RMS {g['tracking_m']:.2f} m" if g.get("tracking_m") else ""
            lines.append(f"surface_margin_m = {g['surface_margin_m']:.2f}".ljust(34)
                         + f"# follower surface gap {g['worst']:.2f} / {g['median']:.2f} m{track}")
        if loop == "fast":
            lines += [f"{k} = {'true' if v else 'false'}" for k, v in flags.items()]
    return "\n".join(lines) + "\n"


def cmd_annotate(args) -> int:
    """Rewrite the ``[expect]`` tables (the last tables of each file) from the runs under ``out``."""
    import tomllib

    out, meta = Path(args.out), _meta(Path(args.out))
    table = tables(out)
    for sc in _scenarios(args.scenarios):
        if sc not in table:
            continue
        path = ROOT / "config" / "scenarios" / f"{sc}.toml"
        text = path.read_text()
        i = text.find("\n[expect]")
        if i < 0:
            print(f"{path}: no [expect] table, skipped")
            continue
        old = tomllib.loads(text).get("expect", {})
        flags = {k: v for k, v in old.items() if isinstance(v, bool)}
        path.write_text(text[:i + 1] + expect_section(sc, table[sc], meta, flags))
        print(f"rewrote {path}")
    return 0


def markdown_table(table: dict[str, dict[str, dict[str, Any]]], loaded: dict[str, Any],
                   meta: dict[str, Any] | None = None) -> str:
    """The README's bound table: per scenario and loop the bounds in force (``loaded``: scenario name ->
    ``Scenario``) and the measured worst / median."""
    meta = meta or {}
    rows = ["| scenario | loop | commit | runs | bound RMS / max [m] | measured RMS worst / median [m] "
            "| measured max worst / median [m] | follower gap worst [m] (bound r_a - margin) | contacts "
            "| reached goal |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for sc in sorted(table):
        for loop in ("fast", "sitl"):
            s = table[sc].get(loop)
            if not s:
                continue
            if not s["n_valid"]:
                rows.append(f"| `{sc}` | {loop} | {run_commit(meta, sc, loop)} | 0 (+{s['n']} failed) | no `[expect.{loop}]` | - | - | - | - | - |")
                continue
            e = loaded[sc].expect_for(loop)
            r_a = loaded[sc].follower_settings().r_a_m
            rms, mx, g = s["formation_error_rms_m"], s["formation_error_max_m"], s.get("follower_surface_gap_m")
            runs = f"{s['n_valid']}" + (f" (+{s['n'] - s['n_valid']} failed)" if s["n"] > s["n_valid"] else "")
            gb = f"{r_a - e.surface_margin_m:.2f}" if math.isfinite(e.surface_margin_m) else "-"
            rows.append(f"| `{sc}` | {loop} | {run_commit(meta, sc, loop)} | {runs} | {e.formation_error_rms_max_m:.2f} / "
                        f"{e.formation_error_max_max_m:.2f} | {rms['worst']:.2f} / {rms['median']:.2f} | "
                        f"{mx['worst']:.2f} / {mx['median']:.2f} | "
                        f"{g['worst']:.2f} ({gb}) | {s['collisions']} | "
                        f"{s['reached']} / {s['n_valid']} |" if g else "")
    return "\n".join(rows) + "\n"


def cmd_table(args) -> int:
    from companion import scenario as scenario_mod

    table = tables(Path(args.out))
    print(markdown_table(table, {sc: scenario_mod.load(sc) for sc in table}, _meta(Path(args.out))), end="")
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
    r = sub.add_parser("results", help="write docs/results/<scenario>-<loop>.json")
    r.add_argument("out")
    r.add_argument("--dest", default=str(ROOT / "docs" / "results"))
    a = sub.add_parser("annotate", help="rewrite the scenarios' [expect] tables from the runs")
    a.add_argument("out")
    a.add_argument("scenarios", nargs="*")
    t = sub.add_parser("table", help="print the README's markdown bound table")
    t.add_argument("out")
    args = p.parse_args(argv)
    return {"fly": cmd_fly, "summary": cmd_summary, "results": cmd_results, "annotate": cmd_annotate,
            "table": cmd_table}[args.cmd](args)


if __name__ == "__main__":
    raise SystemExit(main())
