"""``python -m companion --config FILE [--log-dir DIR] [--inject-faults] [--rejoin]`` (console script ``formation-companion``).

Runs one vehicle's companion service (``companion/onboard/service.py``). The config is loaded and validated
before anything opens a socket: a bad file prints one message naming the file, the key and the fix and
exits 2.

``--inject-faults`` lets the service execute the scenario's ``[[fault]]`` tables (e.g. stop at 6 s). It is
for SITL runs only: a scenario with faults is refused without it, and the flag is refused unless the
fleet file says ``[fleet] simulated = true`` (``companion/onboard/fault_gate.py`` has the exact rule).

Exit codes
----------
0  flew its part and landed (or executed the scenario's stop fault and landed with the fleet)
1  the flight ended in a failsafe: link lost (commanding stopped, the autopilot's failsafe flies), mode
   taken by someone else, landed by a failsafe, or landing failed
2  usage or configuration error (nothing flew): a bad config file, or the autopilot's settings disagree
   with it (``mavlink.autopilot`` vs the heartbeat, the failsafe audit, ArduPilot's thrust option)
3  the vehicle could not be made ready (no autopilot, fleet incomplete, arming/takeoff/offboard refused)
130 interrupted (SIGINT/SIGTERM: left control through HOLD)

A companion that finds its vehicle already armed, in the air or in RTL/LAND never takes it over: it
publishes the vehicle's state and waits (exit 1 when the vehicle has landed). ``--rejoin`` is the
operator's explicit order to take control of such a vehicle (logged).
"""
from __future__ import annotations

from companion.threads import single_threaded_numerics

single_threaded_numerics()   # before anything imports numpy (companion/threads.py says why)

import argparse  # noqa: E402
import logging  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

EXIT_OK, EXIT_FAILSAFE, EXIT_CONFIG, EXIT_STARTUP, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation-companion", description="Formation companion service of one "
                                "vehicle: MAVLink to its autopilot, Zenoh to the other vehicles.")
    p.add_argument("--config", type=Path, required=True, help="the vehicle's deployment TOML file")
    p.add_argument("--log-dir", type=Path, default=None,
                   help="directory for <name>.log and <name>.jsonl (default: the config's logging.run_dir)")
    p.add_argument("--inject-faults", action="store_true",
                   help="execute the scenario's [[fault]] tables (simulated fleets only; refused otherwise)")
    p.add_argument("--rejoin", action="store_true",
                   help="take control of a vehicle that is already flying (operator's decision; logged). Without "
                        "it a companion that finds its vehicle armed, airborne or in a failsafe stays passive")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from companion.onboard.config import ConfigError, load_vehicle_config
    from companion.onboard.fault_gate import check_fault_injection
    from companion.scenario import ScenarioError

    try:
        cfg = load_vehicle_config(args.config)
        sc = cfg.load_scenario()
        check_fault_injection(cfg, sc, args.inject_faults)
    except (ConfigError, ScenarioError) as exc:
        print(f"formation-companion: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    from companion.onboard.endpoint import local_address_problem, parse_url
    kind, host, _ = parse_url(cfg.mavlink.url, cfg.mavlink.baud)
    problem = local_address_problem(kind, host)
    if problem:
        print(f"formation-companion: config error: {cfg.files[0]}: mavlink.url: {problem}; fix: listen on an "
              "address of the interface the autopilot is on (e.g. udpin:127.0.0.1:PORT in SITL)", file=sys.stderr)
        return EXIT_CONFIG
    log_dir = args.log_dir if args.log_dir is not None else cfg.logging.run_dir
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"formation-companion: cannot create the log directory {log_dir}: {exc}; fix: pass a writable "
              "--log-dir", file=sys.stderr)
        return EXIT_CONFIG

    root = logging.getLogger()
    root.setLevel(getattr(logging, cfg.logging.level))
    fh = logging.FileHandler(log_dir / f"{cfg.name}.log")
    fh.setFormatter(logging.Formatter(f"%(asctime)s {cfg.name} %(threadName)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(fh)
    sh = logging.StreamHandler(sys.stderr)
    sh.setLevel(logging.WARNING)
    sh.setFormatter(logging.Formatter(f"{cfg.name}: %(levelname)s %(message)s"))
    root.addHandler(sh)

    from companion.onboard.bus import BusError
    from companion.onboard.mavlink_link import LinkError
    from companion.onboard.service import CompanionService, Outcome, ServiceOptions, StartupError
    from companion.onboard.startup import PreflightRefused

    # the setpoint streamer shares the interpreter with the planner: hand the GIL over every 1 ms
    # (default 5 ms) so that a planner thread busy in Python delays a 50 Hz tick by at most that
    sys.setswitchinterval(0.001)
    if args.rejoin:
        logging.getLogger("companion").warning("--rejoin: the operator allows this companion to take control of "
                                               "a vehicle that is already flying")
    service = CompanionService(cfg, sc, ServiceOptions(log_dir=log_dir, inject_faults=args.inject_faults,
                                                       rejoin=args.rejoin))

    def on_signal(signum, _frame):
        logging.getLogger("companion").warning("signal %d: stopping", signum)
        service.request_stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        outcome = service.run()
    except PreflightRefused as exc:
        logging.getLogger("companion").error("refused before taking control: %s", exc)
        print(f"formation-companion: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except (StartupError, LinkError, BusError) as exc:
        logging.getLogger("companion").error("not ready to fly: %s", exc)
        return EXIT_STARTUP
    logging.getLogger("companion").info("outcome: %s", outcome.value)
    if outcome.ok:
        return EXIT_OK
    return EXIT_INTERRUPTED if outcome is Outcome.INTERRUPTED else EXIT_FAILSAFE


if __name__ == "__main__":
    sys.exit(main())
