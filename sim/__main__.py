"""``python -m sim --vehicles N --port-base P [--autopilot px4|ardupilot]``: fly N vehicles in one world.

Each vehicle behaves on the wire like PX4 (default) or like ArduCopter (docs/SIMULATOR.md).

Vehicle i (0-based) has MAVLink system id i+1 and sends its API link to 127.0.0.1:(P+i) from its own
socket (MAVSDK: ``udpin://0.0.0.0:P+i``; pymavlink/MAVProxy: ``udpin:127.0.0.1:P+i``). SIGINT/SIGTERM
stop it cleanly and write the ground truth (``--truth FILE``).
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from .autopilot import ATTITUDE_PRESETS, ATTITUDE_RESPONSE_DEFAULT
from .estimator import ESTIMATOR_ERROR_DEFAULT_ON, ORIGIN_OFFSET_DEFAULT_ON, EstimatorErrorConfig
from .personality import PERSONALITIES, personality
from .physics import G_MPS2, QuadParams
from .runner import Runner, SimConfig, Simulation
from .world import World, WorldError, load_world


def _positive(kind):
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (v > 0 and math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"must be positive and finite, got {text!r}")
        return v
    return parse


def _port(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {v}")
    return v


def _on_off(text):
    if text not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return text == "on"


def _onoff_text(flag: bool) -> str:
    return "on" if flag else "off"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--autopilot", choices=sorted(PERSONALITIES), default="px4",
                    help="wire personality of every vehicle (default px4)")
    ap.add_argument("--vehicles", type=_positive(int), help="number of vehicles (default: all in --world, else 1)")
    ap.add_argument("--port-base", type=_port, default=14540, help="API link of vehicle i goes to PORT_BASE+i")
    ap.add_argument("--world", type=Path, help="world/scenario TOML (start positions, sizes, box obstacles)")
    ap.add_argument("--speedup", type=_positive(float), default=1.0, help="run K times faster than real time")
    ap.add_argument("--gcs-port", type=_port, default=0, help="also send a GCS link to this port (QGC: 14550)")
    ap.add_argument("--local-port-base", type=_port, default=0, help="bind vehicle i to this+i (PX4: 14580)")
    ap.add_argument("--target-host", default="127.0.0.1", help="where the links are sent")
    ap.add_argument("--bind", default="127.0.0.1", help="local address to bind")
    ap.add_argument("--max-thrust", type=_positive(float), help="collective thrust at 1.0 [N] (hover = m g / this)")
    ap.add_argument("--motor-tau", type=float, default=0.0, help="first-order motor lag [s] (0: off)")
    ap.add_argument("--wind", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("N", "E", "D"),
                    help="mean wind NED [m/s] (acts through --drag)")
    ap.add_argument("--gust", type=float, default=0.0, help="gust standard deviation [m/s]")
    ap.add_argument("--drag", type=float, default=None, help="linear drag [N/(m/s)] (default 0, or 0.3 with wind)")
    ap.add_argument("--noise", type=float, default=0.0, help="telemetry position noise std [m] (velocity/attitude scaled)")
    ap.add_argument("--seed", type=int, default=0, help="seed for wind and noise")
    ap.add_argument("--home-delay", type=float, default=None,
                    help="sim seconds until home (and the EKF origin) is valid (default: px4 2, ardupilot 20)")
    ap.add_argument("--ready-delay", type=float, default=None,
                    help="sim seconds until the position estimate is usable: prearm ok, ArduPilot's "
                         "LOCAL_POSITION_NED (default: px4 = --home-delay, ardupilot 40)")
    ap.add_argument("--estimator-error", type=_on_off, default=ESTIMATOR_ERROR_DEFAULT_ON, metavar="on|off",
                    help="reported state = truth + wandering bias + noise, ~0.37 m RMS, mostly vertical "
                         f"(default {_onoff_text(ESTIMATOR_ERROR_DEFAULT_ON)})")
    ap.add_argument("--origin-offset", type=_on_off, default=ORIGIN_OFFSET_DEFAULT_ON, metavar="on|off",
                    help="px4: LOCAL_POSITION_NED origin 0.07-0.75 m from the start, per vehicle "
                         f"(default {_onoff_text(ORIGIN_OFFSET_DEFAULT_ON)})")
    ap.add_argument("--attitude-response", choices=sorted(ATTITUDE_PRESETS), default=ATTITUDE_RESPONSE_DEFAULT,
                    help="inner-loop preset (default %(default)s); 5 deg roll step, 90 %% time / peak: realistic "
                         "0.41 s / 5.34 deg like PX4 SITL, smooth 0.42 s / 5.07 deg")
    ap.add_argument("--thr-hover-param", type=float, default=None,
                    help="report this hover throttle (MPC_THR_HOVER / MOT_THST_HOVER) instead of the default "
                         "(px4: the true hover fraction; ardupilot: 0.39 while the physics hovers at 0.37)")
    ap.add_argument("--single-mode-ack", action="store_true",
                    help="answer DO_SET_MODE with one ack (PX4 sends ACCEPTED, then the verdict)")
    ap.add_argument("--signing-key-dir", type=Path,
                    help="MAVLink 2 signing: vehicle with sysid N uses DIR/N.key (python -m mavsign create-dir); "
                         "unsigned or badly signed frames are dropped and counted")
    ap.add_argument("--accept-setup-signing", action="store_true",
                    help="let SETUP_SIGNING (256) install a vehicle's key (signed with the old key once one is set)")
    ap.add_argument("--duration", type=_positive(float), default=math.inf, help="stop after this many sim seconds")
    ap.add_argument("--truth", type=Path, help="write the ground truth JSON here on exit")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s sim %(levelname)s %(message)s")
    try:
        if args.world:
            world = load_world(args.world)
            if args.vehicles is not None and args.vehicles != len(world.vehicles):
                raise WorldError(f"--vehicles {args.vehicles} disagrees with {args.world}, which has "
                                 f"{len(world.vehicles)} vehicles; fix: drop --vehicles or edit the file")
        else:
            world = World.default(args.vehicles or 1)
        if args.thr_hover_param is not None and not 0.05 <= args.thr_hover_param <= 0.95:
            raise ValueError("--thr-hover-param: must be within 0.05..0.95")
        windy = args.gust > 0 or any(args.wind)
        drag = args.drag if args.drag is not None else (0.3 if windy else 0.0)
        pers = personality(args.autopilot)
        max_thrust = args.max_thrust
        if max_thrust is None and pers.default_physics_hover:
            max_thrust = QuadParams().mass_kg * G_MPS2 / pers.default_physics_hover
        params = QuadParams(**({"max_thrust_n": max_thrust} if max_thrust else {}),
                            motor_tau_s=args.motor_tau, drag_nspm=drag)
        if args.port_base + len(world.vehicles) - 1 > 65535:
            raise ValueError(f"--port-base {args.port_base}: no room for {len(world.vehicles)} vehicles")
        cfg = SimConfig(autopilot=args.autopilot, ready_delay_s=args.ready_delay,
                        estimator_error=EstimatorErrorConfig() if args.estimator_error else None,
                        origin_offset=args.origin_offset, attitude_gains=ATTITUDE_PRESETS[args.attitude_response],
                        port_base=args.port_base, target_host=args.target_host, bind_host=args.bind,
                        local_port_base=args.local_port_base, gcs_port=args.gcs_port, speedup=args.speedup,
                        home_delay_s=args.home_delay, params=params, noise_pos_std_m=args.noise,
                        noise_vel_std_mps=args.noise * 0.5, noise_att_std_rad=args.noise * 0.02,
                        wind_mean_ned_mps=tuple(args.wind), gust_std_mps=args.gust, seed=args.seed,
                        truth_path=args.truth, duration_s=args.duration, thr_hover_param=args.thr_hover_param,
                        double_mode_ack=not args.single_mode_ack)
        keys = {}
        if args.signing_key_dir is not None:
            import mavsign
            for i in range(len(world.vehicles)):
                keys[i + 1] = mavsign.read_key(mavsign.key_path_for(args.signing_key_dir, i + 1))
        sim = Simulation(world, cfg)
        for v in sim.vehicles:
            v.accept_setup_signing = args.accept_setup_signing
            for k, link in enumerate(v.links):
                link.link_id = k
                if v.sysid in keys:
                    link.set_signing_key(keys[v.sysid])
    except (WorldError, ValueError) as exc:
        print(f"sim: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"sim: error: cannot open the MAVLink sockets: {exc}", file=sys.stderr)
        return 2
    runner = Runner(sim)
    runner.install_signal_handlers()
    log = logging.getLogger("sim")
    for spec, v in zip(world.vehicles, sim.vehicles):
        log.info("vehicle %s sysid %d: API link %s:%d -> %s:%d", spec.name, v.sysid, cfg.bind_host,
                 v.links[0].local_port, *v.links[0].remote)
    log.info("running %d %s vehicle(s) at %.3gx real time, hover thrust %.3f, estimator error %s, origin "
             "offset %s, attitude response %s", len(world.vehicles), args.autopilot, cfg.speedup,
             params.hover_thrust_fraction, _onoff_text(args.estimator_error), _onoff_text(args.origin_offset),
             args.attitude_response)
    try:
        stats = runner.run()
    finally:
        if args.truth:
            runner.write_truth(args.truth)
        sim.close()
    summary = sim.truth.summary()
    log.info("stopped after %.1f s sim (%.2fx real time, %.1f %% CPU, %d overruns); contacts: %d, "
             "min separation %s m", stats.sim_s, stats.real_time_factor, 100 * stats.cpu_fraction,
             stats.overruns, summary["collisions"], summary["min_separation_m"])
    if args.truth:
        log.info("ground truth written to %s", args.truth)
    return 0


if __name__ == "__main__":
    sys.exit(main())
