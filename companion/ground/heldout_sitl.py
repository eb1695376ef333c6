"""Held-out scenarios flown in SITL: ``./scripts/heldout-sitl --seeds 0,1,2,3,7 [--out FILE] [--runs-dir DIR]``.

Each seed's scenario (``companion/ground/scenario_gen.py``, the planners' defaults, nobody tuned it) is
written to ``<runs-dir>/gen<seed>.toml`` and flown as ``./scripts/fly FILE --loop sitl`` flies it
(``companion.ground.sitl.run``: the simulator and one ``python -m companion`` per vehicle over real UDP
MAVLink and real Zenoh), into ``<runs-dir>/gen<seed>/``. Every flight is judged (``judge``, pure) on:

- ``collisions``: the simulator's ground-truth contacts over the whole run, every physics tick (vehicles,
  boxes), plus ground contacts during the formation flight: none allowed;
- ``takeoff_landing_contacts``: the ground-truth contacts before the formation starts or after the leader
  starts landing (part of ``collisions``, listed apart): none allowed;
- ``all_reached_goal``: every vehicle within the goal radius of its goal slot;
- ``landed``: every vehicle within ``landed_alt_m`` of the ground at the end of the run and every
  companion exited 0;
- ``min_separation_m`` (smallest surface gap between two vehicles, ground truth, whole run) at least the
  followers' ``r_a`` less ``separation_margin_m`` (the SITL tracking margin);
- the formation error (cruise phase, ``report.compute_metrics``) within ``rms_bound_m`` / ``max_bound_m``,
  the bounds the fast-loop held-out test asks for.

A failed flight is flown once more (on a shared machine a starved flight fails for want of CPU: the row
says whether the simulator ran slower than ``starved_rtf`` times real time, ``starved``); both attempts are
kept (``attempts``, ``first_attempt``) and the second one judges the seed.
The JSON written (``--out``, default ``docs/results/generated-sitl.json``) holds the commit, the date, the
criteria, one row per seed (``row_from_run_dir``) and the summary. ``--from-runs DIR`` rebuilds it from
run directories already flown (``DIR/gen<seed>/`` as ``./scripts/fly`` writes them) without flying;
``--merge A.json B.json`` joins sessions (the last row of each seed wins).

``--speedup K`` runs the simulator at K times real time (``./scripts/fly --speedup``): below 1 a loaded
machine's companions get more CPU per simulated second (every row records its ``speedup``).

Exit codes: 0 every seed passed, 1 a seed failed, 2 usage error, 130 stopped (Ctrl-C, SIGTERM, SIGHUP).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = ROOT / "docs" / "results" / "generated-sitl.json"
DEFAULT_SEEDS = (0, 1, 2, 3, 7)


@dataclass(frozen=True)
class Criteria:
    """What a held-out SITL flight must meet (module docstring).

    Attributes
    ----------
    rms_bound_m, max_bound_m : float
        Formation error bounds, cruise phase, m (the fast-loop held-out bounds).
    separation_margin_m : float
        How far the smallest vehicle-vehicle surface gap may fall short of the followers' ``r_a``, m.
    landed_alt_m : float
        Highest altitude above the ground that counts as landed at the end of the run, m.
    starved_rtf : float
        A flight whose simulator ran slower than this (times real time) is marked ``starved``.
    """

    rms_bound_m: float = 1.5
    max_bound_m: float = 4.0
    separation_margin_m: float = 0.05
    landed_alt_m: float = 0.15
    starved_rtf: float = 0.95


def split_contacts(collisions: list[dict], duration_s: float) -> tuple[list[dict], list[dict]]:
    """``collisions`` (``sitl_metrics``: ``t_s`` on the formation's flight-time axis) split into those of
    the formation flight and those of take-off (``t_s < 0``) or landing (``t_s > duration_s``)."""
    flight, edges = [], []
    for c in collisions:
        (edges if c["t_s"] < 0.0 or c["t_s"] > duration_s else flight).append(c)
    return flight, edges


def judge(row: dict[str, Any], crit: Criteria) -> list[str]:
    """The criteria ``row`` (``row_from_run_dir``) misses, as sentences; empty: the flight passed."""
    bad = []
    if row["collisions"]:
        bad.append(f"{row['collisions']} ground-truth contacts: {row['contacts']}")
    if row["takeoff_landing_contacts"]:
        bad.append(f"{row['takeoff_landing_contacts']} contacts at take-off or landing")
    if not row["all_reached_goal"]:
        bad.append(f"not every vehicle at the goal ({row['outcome']}): {row['reached_goal']}")
    high = {k: v for k, v in row["final_alt_m"].items() if v is None or v > crit.landed_alt_m}
    if not row["final_alt_m"] or high:
        bad.append(f"not every vehicle landed (altitude at the end, m: {high})")
    codes = {k: v for k, v in row["companion_exit_codes"].items() if v != 0}
    if codes:
        bad.append(f"companion exit codes {codes}")
    sep = row["min_separation_m"]
    if sep is not None and sep < row["r_a_m"] - crit.separation_margin_m:
        bad.append(f"separation {sep:.3f} m < r_a {row['r_a_m']} - {crit.separation_margin_m} m")
    rms, mx = row["formation_error_rms_m"], row["formation_error_max_m"]
    if rms is None or mx is None or not (rms <= crit.rms_bound_m and mx <= crit.max_bound_m):
        bad.append(f"formation error {rms} RMS / {mx} max > {crit.rms_bound_m} / {crit.max_bound_m} m")
    return bad


def row_from_run_dir(run_dir: Path, seed: int) -> dict[str, Any]:
    """One seed's row from a SITL run directory (``metrics.json`` and ``truth.json`` of ``fly --loop sitl``)."""
    from companion import scenario
    from companion.ground.scenario_gen import kind_of

    run_dir = Path(run_dir)
    m = json.loads((run_dir / "metrics.json").read_text())
    truth = json.loads((run_dir / "truth.json").read_text())
    sc = scenario.load(str(run_dir / "scenario.toml"))
    _, edges = split_contacts(m["collisions"], float(m["duration_s"]))
    cols = truth["track_columns"]
    last = truth["track"][-1] if truth.get("track") else None
    final_alt = {v.name: (round(float(v.start_ned_m[2]) - float(last[cols.index(f"{v.name}_d")]), 3)
                          if last is not None else None) for v in sc.vehicles}
    touch = {d["name"]: d.get("max_touchdown_speed_mps") for d in truth.get("vehicles_detail", [])}
    per = m.get("setpoint_by_vehicle", {})
    trk = [p.get("track_err_rms_m") for p in per.values() if p.get("track_err_rms_m") is not None]
    return {
        "seed": seed, "kind": kind_of(seed), "vehicles": len(sc.vehicles), "obstacles": len(sc.obstacles),
        "outcome": m["outcome"], "run_dir": str(run_dir),
        "collisions": len(m["collisions"]), "contacts": m["collisions"],
        "takeoff_landing_contacts": len(edges),
        "all_reached_goal": bool(m["all_reached_goal"]), "reached_goal": m["reached_goal"],
        "min_separation_m": m["min_separation_m"], "min_separation_pair": m.get("min_separation_pair"),
        "r_a_m": sc.follower_settings().r_a_m,
        "min_obstacle_clearance_m": m["min_obstacle_clearance_m"],
        "formation_error_rms_m": m["formation_error_rms_m"], "formation_error_max_m": m["formation_error_max_m"],
        "follower_track_err_rms_m_max": max(trk) if trk else None,
        "final_alt_m": final_alt, "max_touchdown_speed_mps": touch,
        "companion_exit_codes": m.get("companion_exit_codes", {}),
        "setpoint_rate_min_hz": m.get("setpoint_rate_min_hz"),
        "duration_s": m["duration_s"],
        "sim_real_time_factor": (m.get("sim_run") or {}).get("real_time_factor"),
        "sim_wall_s": (m.get("sim_run") or {}).get("wall_s"),
        "speedup": (m.get("sim_run") or {}).get("speedup") or 1.0,
    }


def _sim_rtf(run_dir: Path) -> float | None:
    """The simulator's speed against real time from its ``truth.json`` (None when it wrote none)."""
    try:
        return json.loads((Path(run_dir) / "truth.json").read_text()).get("run", {}).get("real_time_factor")
    except (OSError, ValueError):
        return None


def starved(row: dict[str, Any], crit: Criteria) -> bool:
    """The simulator of this flight ran slower than ``crit.starved_rtf`` times the speed asked for (real time
    times ``speedup``)."""
    rtf = row.get("sim_real_time_factor")
    return rtf is not None and rtf < crit.starved_rtf * float(row.get("speedup") or 1.0)


def fly_seed(seed: int, runs_dir: Path, crit: Criteria, attempt: int = 1, speedup: float = 1.0) -> dict[str, Any]:
    """Write seed ``seed``'s scenario, fly it in SITL into ``runs_dir/gen<seed>[-<attempt>]/`` and return its
    judged row (``problems``, ``passed``). A flight the SITL driver aborts is a failed row, not an exception."""
    from companion import scenario
    from companion.ground import report, sitl
    from companion.ground.scenario_gen import generate, kind_of

    runs_dir.mkdir(parents=True, exist_ok=True)
    path = runs_dir / f"gen{seed}.toml"
    path.write_text(generate(seed))
    sc = scenario.load(str(path))
    out = runs_dir / (f"gen{seed}" if attempt == 1 else f"gen{seed}-{attempt}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(path.read_text())
    try:
        run = sitl.run(sc, out, sitl.SitlSettings(speedup=speedup))
    except sitl.SitlError as exc:
        return {"seed": seed, "kind": kind_of(seed), "run_dir": str(out), "passed": False, "speedup": speedup,
                "problems": [f"the SITL flight failed: {exc}"], "sim_real_time_factor": _sim_rtf(out)}
    m = sitl.sitl_metrics(run, report.compute_metrics(run.record))
    report.write_metrics(m, out / "metrics.json")
    row = row_from_run_dir(out, seed)
    row["speedup"] = speedup
    row["problems"] = judge(row, crit)
    row["passed"] = not row["problems"]
    return row


def fly_seed_with_rerun(seed: int, runs_dir: Path, crit: Criteria, speedup: float = 1.0) -> dict[str, Any]:
    """``fly_seed``, flown once more when it failed; both attempts kept."""
    row = fly_seed(seed, runs_dir, crit, speedup=speedup)
    row["starved"] = starved(row, crit)
    if row["passed"]:
        row["attempts"] = 1
        return row
    again = fly_seed(seed, runs_dir, crit, attempt=2, speedup=speedup)
    again["starved"] = starved(again, crit)
    again["attempts"] = 2
    again["first_attempt"] = {k: row.get(k) for k in ("problems", "sim_real_time_factor", "starved", "run_dir")}
    return again


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts and ranges over the rows (every row already judged)."""
    ok = [r for r in rows if "formation_error_rms_m" in r]

    def rng(key):
        v = [r[key] for r in ok if r.get(key) is not None]
        return [min(v), max(v)] if v else None

    return {"seeds": len(rows), "passed": sum(r["passed"] for r in rows),
            "collisions": sum(r.get("collisions", 0) for r in ok),
            "takeoff_landing_contacts": sum(r.get("takeoff_landing_contacts", 0) for r in ok),
            "all_reached_goal": sum(bool(r.get("all_reached_goal")) for r in ok),
            "formation_error_rms_m_range": rng("formation_error_rms_m"),
            "formation_error_max_m_range": rng("formation_error_max_m"),
            "min_separation_m_min": min((r["min_separation_m"] for r in ok if r.get("min_separation_m") is not None),
                                        default=None),
            "reruns": sum(r.get("attempts", 1) > 1 for r in rows)}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def document(rows: list[dict[str, Any]], crit: Criteria, commit: str | None = None) -> dict[str, Any]:
    """The JSON written to ``--out`` (``commit``: the code flown, default the current HEAD)."""
    return {"what": "held-out scenarios (companion/ground/scenario_gen.py) flown in SITL with the planners' "
                    "defaults (companion/ground/heldout_sitl.py)",
            "commit": commit or _commit(), "measured_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M"),
            "criteria": asdict(crit), "summary": summarise(rows), "runs": rows}


def merge(docs: list[dict[str, Any]]) -> dict[str, Any]:
    """Documents of several sessions as one: the last row of every seed (in the order given), the summary
    over those, every commit and date measured (``commit`` is one hash when all agree)."""
    def many(x) -> list:           # a merged document holds lists already
        return list(x) if isinstance(x, (list, tuple)) else [x]

    rows: dict[int, dict[str, Any]] = {}
    for d in docs:
        for r in d["runs"]:
            # a row merged before keeps the commit and time it was flown at
            keep = "commit" in r and not isinstance(d["commit"], str)
            rows[int(r["seed"])] = r if keep else dict(r, commit=d["commit"], measured_utc=d["measured_utc"])
    commits = sorted({c for d in docs for c in many(d["commit"])})
    out = dict(docs[-1])
    out.update(commit=commits[0] if len(commits) == 1 else commits,
               measured_utc=sorted({t for d in docs for t in many(d["measured_utc"])}), runs=list(rows.values()),
               summary=summarise(list(rows.values())))
    return out


def _seeds(text: str) -> tuple[int, ...]:
    out = []
    for part in text.split(","):
        a, sep, b = part.partition("-")
        out.extend(range(int(a), int(b) + 1) if sep else [int(a)])
    if not out or any(s < 0 for s in out):
        raise ValueError(text)
    return tuple(out)


def print_table(rows: list[dict[str, Any]]) -> None:
    print("seed kind   n  passed collisions t/o+land at-goal sep[m](r_a) rms/max[m]  rtf")
    for r in rows:
        if "formation_error_rms_m" not in r:
            print(f"{r['seed']:4d} {r['kind']:6s} -  NO     {'; '.join(r['problems'])}")
            continue
        sep = "-" if r["min_separation_m"] is None else f"{r['min_separation_m']:.2f}"
        print(f"{r['seed']:4d} {r['kind']:6s} {r['vehicles']}  {'yes' if r['passed'] else 'NO ':3s}    "
              f"{r['collisions']:<10d} {r['takeoff_landing_contacts']:<8d} {'yes' if r['all_reached_goal'] else 'NO ':7s} "
              f"{sep}({r['r_a_m']})   {r['formation_error_rms_m']:.2f}/{r['formation_error_max_m']:.2f}  "
              f"{r['sim_real_time_factor']}" + ("" if r["passed"] else "  " + "; ".join(r["problems"])))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="heldout-sitl", description="Fly generated scenarios nobody tuned in SITL "
                                "and write the per-seed results as JSON.")
    p.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)),
                   help="seeds, e.g. 0,1,2,3,7 or 0-7 (default %(default)s)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON file to write (default %(default)s)")
    p.add_argument("--runs-dir", type=Path, default=None,
                   help="where the scenarios and run directories go (default runs/heldout-sitl-<timestamp>)")
    p.add_argument("--speedup", type=float, default=1.0, metavar="K",
                   help="the simulator at K times real time (default 1; below 1 gives a loaded machine's "
                        "companions more CPU per simulated second, as ./scripts/fly --speedup)")
    p.add_argument("--merge", type=Path, nargs="+", default=None, metavar="JSON",
                   help="do not fly: merge documents written before (the last row of each seed wins) into --out")
    p.add_argument("--from-runs", type=Path, default=None, metavar="DIR",
                   help="do not fly: judge DIR/gen<seed>/ (run directories of ./scripts/fly --loop sitl)")
    args = p.parse_args(argv)
    try:
        seeds = _seeds(args.seeds)
    except ValueError:
        print(f"heldout-sitl: --seeds {args.seeds!r}: expected seeds >= 0 like 0,1,2,3,7 or 0-7", file=sys.stderr)
        return 2
    base = Path(os.environ.get("FLY_CWD", os.getcwd()))     # relative paths as typed (the script changes dir)
    args.out = args.out if args.out.is_absolute() else base / args.out
    if args.runs_dir is not None and not args.runs_dir.is_absolute():
        args.runs_dir = base / args.runs_dir
    if args.from_runs is not None and not args.from_runs.is_absolute():
        args.from_runs = base / args.from_runs
    if args.merge:
        docs = [json.loads((p_ if p_.is_absolute() else base / p_).read_text()) for p_ in args.merge]
        doc = merge(docs)
        print_table(doc["runs"])
        args.out.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.out}")
        return 0 if all(r["passed"] for r in doc["runs"]) else 1
    if not 0 < args.speedup <= 10:
        print(f"heldout-sitl: --speedup must be in (0, 10], got {args.speedup}", file=sys.stderr)
        return 2
    crit = Criteria()
    commit = _commit()        # the code that flies (read before: the tree may move on during the flights)
    rows = []
    if args.from_runs is not None:
        for s in seeds:
            d = args.from_runs / f"gen{s}"
            if not (d / "metrics.json").is_file():
                print(f"heldout-sitl: {d} has no metrics.json; fix: fly it (./scripts/fly FILE --loop sitl "
                      f"--out {d}) or drop seed {s}", file=sys.stderr)
                return 2
            row = row_from_run_dir(d, s)
            row["problems"] = judge(row, crit)
            row["passed"] = not row["problems"]
            rows.append(row)
    else:
        from companion.ground.lifetime import stop_on_signals

        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        runs_dir = args.runs_dir or ROOT / "runs" / f"heldout-sitl-{stamp}"
        try:
            with stop_on_signals():     # SIGTERM/SIGHUP stop the flight like Ctrl-C: every process is stopped
                for s in seeds:
                    rows.append(fly_seed_with_rerun(s, runs_dir.resolve(), crit, args.speedup))
                    print_table(rows[-1:])
        except KeyboardInterrupt:
            print("heldout-sitl: interrupted; every process was stopped", file=sys.stderr)
            return 130
    print_table(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document(rows, crit, commit), indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0 if all(r["passed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
