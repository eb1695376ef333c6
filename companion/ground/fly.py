"""``./scripts/fly``: fly a scenario and write ``flight.png`` and ``metrics.json``.

Usage::

    ./scripts/fly [SCENARIO] [--loop sitl|fast|px4-sitl|ardupilot-sitl] [--autopilot px4|ardupilot]
                  [--px4 DIR] [--ardupilot DIR] [--out DIR] [--time-limit S] [--leader-period S]
                  [--follower-period S] [--noise M] [--seed N] [--speedup K]
                  [--estimator-error on|off] [--origin-offset on|off] [--kill-companion VEHICLE:S]
                  [--quiet]

``SCENARIO`` is a name from ``config/scenarios`` (default ``leader_avoidance``) or a path to a TOML file.
The default output directory is ``runs/<scenario>-<YYYYmmdd-HHMMSS>/`` in the repository.

Loops: ``sitl`` (default, ``companion/ground/sitl.py``): the simulator and one ``python -m companion`` process
per vehicle over real UDP MAVLink and Zenoh; the run directory also holds ``truth.json`` (the sim's
ground truth), ``fleet/`` (the generated configs), ``logs/`` (per-vehicle logs and JSONL) and
``metrics.json`` gets the ground-truth collisions/separations/clearances and ``setpoint_rate_min_hz``.
``--noise``/``--seed`` become the simulator's sensor noise there, ``--time-limit`` is not used (the
scenario's ``goal.time_limit_s`` is); ``--estimator-error on|off`` and ``--origin-offset on|off`` are
passed to the simulator (``python -m sim``; default: its own defaults, ``sim/estimator.py``; other
loops refuse them, exit 2). ``fast`` (``companion/ground/fastloop.py``): the closed loop without MAVLink,
faster than real time. ``--autopilot px4|ardupilot`` picks the built-in simulator's personality
(passed as ``python -m sim --autopilot``) and every companion's ``mavlink.autopilot``. ``px4-sitl`` /
``ardupilot-sitl`` (``companion/ground/real_sitl.py``): real PX4 SIH / ArduCopter SITL builds (``--px4 DIR``,
``--ardupilot DIR`` or ``FORMATION_PX4_DIR`` / ``FORMATION_ARDUPILOT_DIR``), one instance per vehicle, run
in a private network namespace when ``unshare -rn`` is allowed; exit 2 when the build is missing.
``--kill-companion VEHICLE:S`` (SITL loops) kills that companion (SIGKILL) at flight time S; on real
autopilots ``metrics.json`` then says what the autopilot's failsafe did (``killed_companions``: time to
the failsafe's descent, distance flown on, landing point, from the ground truth).

Exit codes: 0 the flight reached the goal and met the scenario's bounds for its loop
(``[expect]``, with ``[expect.sitl]`` in SITL); 1 it did not;
2 usage error or the requested loop is not available; 3 the scenario file is invalid; 130 stopped by
Ctrl-C, SIGTERM or SIGHUP (every process of the run stopped first).

Nothing is left behind: a stopped run stops the simulator and the companions before it exits, and a
killed one (SIGKILL) takes them with it (``companion/ground/lifetime.py``).

This is the only module of the flight path that prints; the library modules log.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import logging
import math
import os
import shutil
import sys
from pathlib import Path

from companion import scenario as scenario_mod

ROOT = Path(__file__).resolve().parents[2]    # the repository

DEFAULT_SCENARIO = "leader_avoidance"
#: The one place that picks the default loop.
DEFAULT_LOOP = "sitl"
LOOPS = ("sitl", "fast", "px4-sitl", "ardupilot-sitl")

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_BAD_SCENARIO = 0, 1, 2, 3


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fly", description="Fly a formation scenario and report it "
                                "(thesis-style figure flight.png and metrics.json).")
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                   help=f"scenario name ({', '.join(scenario_mod.available()) or 'none found'}) or a path "
                        f"to a .toml file (default: {DEFAULT_SCENARIO})")
    p.add_argument("--loop", choices=LOOPS, default=DEFAULT_LOOP,
                   help=f"closed loop to fly in (default: {DEFAULT_LOOP})")
    p.add_argument("--out", type=Path, default=None,
                   help="output directory (default: runs/<scenario>-<timestamp>/)")
    p.add_argument("--time-limit", type=float, default=None, metavar="S",
                   help="simulated flight-time limit, s (default: the scenario's goal.time_limit_s)")
    p.add_argument("--leader-period", type=float, default=None, metavar="S", help="leader re-plan period, s")
    p.add_argument("--follower-period", type=float, default=None, metavar="S", help="follower MPC period, s")
    p.add_argument("--noise", type=float, default=0.0, metavar="M",
                   help="fast loop: std of the tracking error injected at each re-plan, m (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the injected noise")
    p.add_argument("--speedup", type=float, default=1.0, metavar="K",
                   help="sitl loop: run the simulator K times faster than real time (default 1; 2 works on 2 cores)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="sitl loop: the built-in simulator's autopilot personality (default px4)")
    p.add_argument("--estimator-error", choices=("on", "off"), default=None,
                   help="sitl loop: the simulator's estimator error (python -m sim --estimator-error; "
                        "default: the simulator's default)")
    p.add_argument("--origin-offset", choices=("on", "off"), default=None,
                   help="sitl loop: the simulator's local-origin offset (python -m sim --origin-offset; "
                        "default: the simulator's default)")
    p.add_argument("--kill-companion", action="append", default=[], metavar="VEHICLE:S",
                   help="SITL loops: SIGKILL that vehicle's companion at flight time S (repeatable); its "
                        "autopilot's failsafe then flies it (metrics: killed_companions on real autopilots)")
    p.add_argument("--px4", type=Path, default=None, metavar="DIR",
                   help="px4-sitl loop: PX4 SIH build directory (build/px4_sitl_sih); or FORMATION_PX4_DIR")
    p.add_argument("--ardupilot", type=Path, default=None, metavar="DIR",
                   help="ardupilot-sitl loop: ArduPilot tree with a built SITL copter; or FORMATION_ARDUPILOT_DIR")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from rich.console import Console
    from rich.markup import escape

    console = Console(stderr=False)
    err = Console(stderr=True)
    base = Path(os.environ.get("FLY_CWD", os.getcwd()))

    try:
        sc = scenario_mod.load(args.scenario, base_dir=base)
    except scenario_mod.ScenarioError as exc:
        err.print(f"[bold red]fly: bad scenario:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return EXIT_BAD_SCENARIO

    for name in ("time_limit", "leader_period", "follower_period"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            err.print(f"[bold red]fly: --{name.replace('_', '-')} must be > 0, got {v}[/]")
            return EXIT_USAGE
    if not (args.speedup > 0 and args.speedup <= 10):
        err.print(f"[bold red]fly: --speedup must be in (0, 10], got {args.speedup}[/]")
        return EXIT_USAGE
    if args.noise < 0:
        err.print(f"[bold red]fly: --noise must be >= 0, got {args.noise}[/]")
        return EXIT_USAGE
    if args.loop not in ("fast", "sitl") and any(b.moving for b in sc.obstacles):
        err.print(f"[bold red]fly: {escape(sc.name)} has moving boxes:[/] only this project's simulator moves "
                  "them (its time is every simulated autopilot's time_boot, [world].motion_start_s); fix: use "
                  "--loop sitl or --loop fast", highlight=False)
        return EXIT_USAGE
    try:
        kills = parse_kills(args.kill_companion, [v.name for v in sc.vehicles])
    except ValueError as exc:
        err.print(f"[bold red]fly: --kill-companion: {escape(str(exc))}[/]")
        return EXIT_USAGE
    if kills and args.loop == "fast":
        err.print("[bold red]fly: --kill-companion needs a SITL loop (the fast loop has no companions)[/]")
        return EXIT_USAGE
    if args.loop != "sitl" and (args.estimator_error or args.origin_offset):
        err.print(f"[bold red]fly: --estimator-error / --origin-offset are options of the built-in simulator: "
                  f"use them with --loop sitl, not --loop {args.loop}[/]")
        return EXIT_USAGE

    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = args.out if args.out is not None else ROOT / "runs" / f"{sc.name}-{stamp}"
    if not out.is_absolute():
        out = base / out
    out.mkdir(parents=True, exist_ok=True)
    if sc.path is not None:
        shutil.copyfile(sc.path, out / "scenario.toml")
    _log_to(out / "fly.log")

    from companion.ground import fastloop
    from companion.ground import report

    launcher = None
    if args.loop in ("px4-sitl", "ardupilot-sitl"):
        from companion.ground import real_sitl

        try:
            launcher = real_sitl.launcher_for(args.loop, args.px4 if args.loop == "px4-sitl" else args.ardupilot)
        except real_sitl.LoopUnavailable as exc:
            err.print(f"[bold red]fly: loop not available:[/] {escape(str(exc))}", highlight=False)
            return EXIT_USAGE
        if not real_sitl.in_private_netns():
            prefix = real_sitl.netns_prefix()
            if prefix is not None:   # the instances bind fixed ports on every interface: isolate them
                import subprocess

                argv_ = list(argv) if argv is not None else sys.argv[1:]
                if args.out is None:
                    argv_ += ["--out", str(out)]
                env = dict(os.environ, FORMATION_NETNS="1")
                return subprocess.call([*prefix, sys.executable, "-m", "companion.ground.fly", *argv_],
                                       env=env, cwd=base)
            err.print("[yellow]fly: no private network namespace (unshare -rn not allowed): the autopilots use "
                      "the host's loopback ports[/]")
    settings = fastloop.FastLoopSettings(leader_period_s=args.leader_period,
                                         follower_period_s=args.follower_period,
                                         tracking_noise_m=args.noise, seed=args.seed,
                                         time_limit_s=args.time_limit)
    console.print(f"[bold]fly[/] {sc.name} ({args.loop} loop): {sc.description}", highlight=False)
    fs = sc.follower_settings()
    safety = getattr(fs, "r_a_m", 0.0) + max(v.radius_m for v in sc.vehicles)
    if args.loop != "fast":
        from companion.ground import sitl
        from companion.ground.lifetime import stop_on_signals

        extra = ("--noise", str(args.noise), "--seed", str(args.seed)) if args.noise > 0 else ()
        extra += sim_realism_args(args.estimator_error, args.origin_offset)
        st = sitl.SitlSettings(speedup=args.speedup if launcher is None else 1.0, leader_period_s=args.leader_period,
                               follower_period_s=args.follower_period, sim_args=extra if launcher is None else (),
                               autopilot=args.autopilot, launcher=launcher, kill_at_flight_s=kills)
        try:
            with stop_on_signals():   # SIGTERM/SIGHUP stop the run like Ctrl-C: every process is stopped
                run = _fly_sitl(sc, out, st, console, quiet=args.quiet)
        except sitl.SitlError as exc:
            err.print(f"[bold red]fly: the SITL flight failed:[/] {escape(str(exc))}", highlight=False)
            return EXIT_FAILED
        except KeyboardInterrupt:   # sitl.run has stopped every process it started
            err.print("[bold red]fly: interrupted[/]; every process was stopped", highlight=False)
            return 130
        rec = run.record
        m = report.write_report(rec, out, safety_radius_m=safety)
        m = sitl.sitl_metrics(run, m)
        report.write_metrics(m, out / "metrics.json")
    else:
        rec = _fly_fast(sc, settings, console, quiet=args.quiet)
        m = report.write_report(rec, out, safety_radius_m=safety)
    # real autopilots are judged by the scenario's own [expect] (issue-8 targets), the built-in loops by theirs
    expect = sc.expect_for(args.loop) if args.loop in ("fast", "sitl") else sc.expect
    problems = report.check_expectations(rec, m, unseen_margin_m=sc.formation_radius_m, expect=expect)
    _summary(console, m, problems, out)
    ok = rec.outcome is fastloop.LoopOutcome.REACHED and not problems
    return EXIT_OK if ok else EXIT_FAILED


def parse_kills(items: list[str], vehicles: list[str]) -> tuple[tuple[str, float], ...]:
    """``["f1:8", ...]`` -> ``(("f1", 8.0), ...)``; ValueError naming the bad item and the fix."""
    out = []
    for it in items:
        name, sep, t = it.rpartition(":")
        try:
            t_s = float(t)
        except ValueError:
            t_s = math.nan
        if not sep or name not in vehicles or not (math.isfinite(t_s) and t_s >= 0):
            raise ValueError(f"{it!r}: expected VEHICLE:FLIGHT_S with VEHICLE one of {', '.join(vehicles)} and "
                             "FLIGHT_S >= 0 (e.g. leader:8)")
        out.append((name, t_s))
    return tuple(out)


def sim_realism_args(estimator_error: str | None, origin_offset: str | None) -> tuple[str, ...]:
    """The simulator options for ``--estimator-error`` / ``--origin-offset`` (None: the simulator's default)."""
    out: tuple[str, ...] = ()
    if estimator_error is not None:
        out += ("--estimator-error", estimator_error)
    if origin_offset is not None:
        out += ("--origin-offset", origin_offset)
    return out


def _log_to(path: Path) -> None:
    """Library logs (solver fallbacks...) go to the run's log file, only errors to the terminal."""
    root = logging.getLogger()
    root.setLevel(logging.INFO)
    fh = logging.FileHandler(path)
    fh.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root.addHandler(fh)
    sh = logging.StreamHandler(sys.stderr)
    sh.setLevel(logging.ERROR)
    root.addHandler(sh)


def _fly_fast(sc, settings, console, quiet: bool):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from companion.ground import fastloop

    if quiet:
        return fastloop.run(sc, settings)
    with Progress(TextColumn("[bold blue]{task.description}"), BarColumn(),
                  TextColumn("t = {task.completed:5.1f} / {task.total:.0f} s"),
                  TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console,
                  transient=False) as bar:
        task = bar.add_task("setting up", total=settings.time_limit_s or sc.goal.time_limit_s, info="")

        def on_progress(p: "fastloop.Progress"):
            bar.update(task, completed=p.t_s, total=p.time_limit_s, description="flying",
                       info=f"leader {p.leader_goal_distance_m:5.1f} m from goal, {p.n_solves} solves, "
                            f"{p.n_failed} failed")

        rec = fastloop.run(sc, settings, progress=on_progress)
        bar.update(task, description=rec.outcome.value)
    return rec


def _fly_sitl(sc, out: Path, st, console, quiet: bool):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from companion.ground import sitl

    if quiet:
        return sitl.run(sc, out, st)
    with Progress(TextColumn("[bold blue]{task.description}"), BarColumn(),
                  TextColumn("t = {task.completed:5.1f} / {task.total:.0f} s"),
                  TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console,
                  transient=False) as bar:
        task = bar.add_task("starting", total=sc.goal.time_limit_s, info="")

        shown = []

        def on_progress(p: "sitl.SitlProgress"):
            if p.monitor_cmd and not shown:
                shown.append(True)
                console.print(f"watch live in another terminal: [bold]{p.monitor_cmd}[/] (add --web 8080)")
            phases = " ".join(f"{k}:{v}" for k, v in p.phases.items())
            d = "-" if p.leader_goal_distance_m is None else f"{p.leader_goal_distance_m:4.1f} m"
            bar.update(task, completed=max(0.0, p.flight_t_s or 0.0),
                       description="flying" if p.flight_t_s is not None else "setting up",
                       info=f"goal {d}, {p.n_solves} solves ({p.n_failed} not used) | {phases}")

        run = sitl.run(sc, out, st, progress=on_progress)
        bar.update(task, description=run.record.outcome.value)
    return run


def _fmt(v, unit="", digits=2):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def _summary(console, m: dict, problems: list[str], out: Path) -> None:
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=f"{m['scenario']} ({m['loop']} loop): {m['outcome']}", show_header=True)
    t.add_column("metric")
    t.add_column("value", justify="right")
    rows = [
        ("collisions", str(len(m["collisions"]))),
        ("all reached goal", _fmt(m["all_reached_goal"])),
        ("min separation (surface gap)", _fmt(m["min_separation_m"], " m")),
        ("min obstacle clearance (surface gap)", _fmt(m["min_obstacle_clearance_m"], " m")),
        ("formation error RMS (cruise)", _fmt(m["formation_error_rms_m"], " m")),
        ("formation error max (cruise)", _fmt(m["formation_error_max_m"], " m")),
        ("duration (simulated)", _fmt(m["duration_s"], " s", 1)),
        ("real-time factor", _fmt(m["real_time_factor"], "x", 1)),
        ("solve p50 / p99", f"{_fmt(m['solve_ms_p50'], '', 1)} / {_fmt(m['solve_ms_p99'], ' ms', 1)}"),
        ("solves (status counts)", ", ".join(f"{k} {v}" for k, v in m["solve_status_counts"].items())),
    ]
    if m.get("setpoint_rate_min_hz") is not None:
        rows.append(("setpoint rate min (1 s windows)", _fmt(m["setpoint_rate_min_hz"], " Hz", 1)))
        rows.append(("setpoint jitter p99 (worst vehicle)", _fmt(m["setpoint_jitter_p99_ms_max"], " ms", 1)))
        rows.append(("companion exit codes", ", ".join(f"{k} {v}" for k, v in m["companion_exit_codes"].items())))
    if m["stopped"]:
        rows.append(("stopped (fault)", ", ".join(f"{k} at {v:.1f} s" for k, v in m["stopped"].items())))
    for r in rows:
        t.add_row(*r)
    console.print(t)
    if problems:
        for p in problems:
            console.print(f"[bold red]expectation not met:[/] {escape(p)}", highlight=False)
    else:
        console.print("[green]all scenario expectations met[/]")
    console.print(f"wrote {out / 'flight.png'} and {out / 'metrics.json'}", highlight=False)


if __name__ == "__main__":
    sys.exit(main())
