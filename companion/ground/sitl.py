"""The SITL loop (``./scripts/fly SCENARIO --loop sitl``): the simulator plus one companion process per vehicle.

``run(scenario, out_dir)``:

1. picks a free block of UDP ports (one per vehicle) and a free TCP port for the Zenoh rendezvous, and
   (``secure``, the default) creates a fleet CA and one certificate per vehicle plus the monitor's in
   ``<out>/certs/`` (``companion.ground.certs``), so that the fleet speaks mutual TLS with access control;
2. starts ``python -m sim --world <scenario> --port-base P --truth <out>/truth.json --speedup K`` (with
   ``--autopilot ardupilot`` for that personality), or with ``SitlSettings.launcher`` one real autopilot
   instance per vehicle and a ground-truth recorder (``real_sitl``), then sets every autopilot's failsafe
   parameters as a careful operator would (``configure_sim_autopilots``, ``autopilot_setup``; over the
   signed link, through the MAVLink proxy or from the vehicle's host when those are in use);
3. writes the fleet configs with ``config.fleet_configs_for_scenario`` into ``<out>/fleet/`` (re-plan
   periods appended as ``[mpc] replan_period_s`` when overridden);
4. starts ``python -m companion --config <out>/fleet/<v>.toml --log-dir <out>/logs/<v> --inject-faults`` per vehicle
   (the generated fleet is ``simulated``, so the scenario's ``[[fault]]`` tables are executed)
   (stdout/stderr in ``<out>/logs/<v>.out``), follows their JSONL event logs for progress, and waits for
   all of them to exit (they land and disarm by themselves) or for the wall-clock limit;
5. stops everything it started, in every case (normal end, error, Ctrl-C): companions SIGTERM then
   SIGKILL, the sim SIGINT (it writes the ground truth) then SIGKILL; if the driver itself is killed
   (SIGKILL), the kernel kills every child with it (``companion/ground/lifetime.py``);
6. builds a ``FlightRecord`` from the sim's ground-truth track (10 Hz, true positions) and the companions'
   JSONL (plans, solves, the leader's initial plan, faults), on the formation's flight-time axis (0 = the
   leader's initial plan start; the record ends when the leader starts landing).

``sitl_metrics`` adds the SITL-only metrics to ``report.compute_metrics``' dictionary: ``collisions``,
``min_separation_m``, ``min_obstacle_clearance_m`` and ``min_obstacle_centre_distance_m`` recomputed from the sim's ground truth (every
physics tick of the whole run, take-off and landing included; same definitions as the report: surface
gap between vehicles, centre-to-box distance), ``setpoint_rate_min_hz`` (the lowest 1-second setpoint
rate of any vehicle while it streamed), jitter, offboard rejections and the companions' exit codes.
Ground contacts (``min_ground_clearance_m``, ``collisions`` of kind ``"ground"``) come from the 10 Hz
ground-truth track of the formation flight, where no vehicle may touch the ground.
"""
from __future__ import annotations

import dataclasses

import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from companion.ground import autopilot_setup
from companion.ground.certs import make_fleet_certs
from companion.ground.lifetime import die_with_parent
from companion.onboard.config import fleet_configs_for_scenario, load_vehicle_config, sitl_fleet_name
from companion.ground.fastloop import (FastLoopSettings, FlightRecord, LoopOutcome, PlanRecord, SolveRecord,
                                VehicleTrack)
from companion.core.results import SolveStatus
from companion.scenario import Role, Scenario
from companion.onboard.events import restamp, traj_from_b64

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]    # the repository


class SitlError(RuntimeError):
    """The SITL loop could not run (the sim or a companion failed to start, no flight happened)."""


@dataclass(frozen=True)
class SitlSettings:
    """Attributes
    ----------
    speedup : float
        Simulator speed-up (``--speedup``); the companions follow vehicle time.
    stream_rate_hz : float
        Setpoint rate of every companion, Hz.
    leader_period_s, follower_period_s : float or None
        Re-plan periods (None: the scenario's).
    setup_timeout_s : float
        Wall seconds allowed before the formation starts (solver builds, take-off, offboard).
    landing_margin_s : float
        Wall seconds allowed after the flight-time limit for the landing.
    sim_args : tuple of str
        Extra simulator arguments (e.g. ``("--noise", "0.02")``).
    mavlink_signing : bool
        Sign the MAVLink links (default): a fresh key per vehicle in ``<out>/keys/<sysid>.key``, given to
        the simulator (``--signing-key-dir``) and to each companion (``mavlink.signing_key_file``).
    lease_ms : int
        Zenoh lease of every vehicle.
    placement : HostPlacement or None
        Run the simulator and every companion in hosts of their own (``companion.ground.multihost``):
        vehicles then talk only over the lab network's links.
    wait_landed_s : float
        After every companion has exited, how long (wall s, at speedup 1) the simulator keeps running
        until every vehicle is disarmed (a vehicle whose companion died flies its autopilot's failsafe
        home); watched on the simulator's GCS link (``companion.ground.gcswatch``); with real autopilots
        (a launcher), until each vehicle's ground truth stands still on the ground
        (``real_sitl.TruthRecorder.landed``). 0: do not wait.
    mavlink_proxy : bool or tuple of str
        Put an impairing UDP proxy (``companion.ground.netem``) between the simulator and each companion
        (True) or the named vehicles' companions, so a fault injector can drop, delay, duplicate or black
        out that vehicle's MAVLink traffic.
    secure : bool
        Mutual TLS with per-vehicle certificates and Zenoh access control (default true); false: plain
        TCP, anyone on the host can join (for comparisons only).
    vehicle_config_append : str
        TOML appended to every generated vehicle file (e.g. a ``[failsafe]`` table for a test).
    kill_at_flight_s : tuple of (vehicle, flight time s)
        Fault injection from outside: the vehicle's companion process is killed (SIGKILL, no clean-up)
        at that flight time; its autopilot's offboard-loss failsafe then flies it. With real autopilots
        the kill times go into ``truth.json`` (``kills``, on its time axis) and ``sitl_metrics`` adds
        ``killed_companions``: what the failsafe did by the ground truth (``real_sitl.kill_response``).
    autopilot : str
        ``"px4"`` (default) or ``"ardupilot"``: the simulator's personality (``python -m sim --autopilot``)
        and every companion's ``mavlink.autopilot``.
    configure_autopilots : bool
        Set each simulated autopilot's failsafe (and ArduPilot's thrust option) as a careful operator
        would (``autopilot_setup.operator_params``) before its companion starts (default true; false
        leaves the simulator's defaults, which the companions' pre-flight audit refuses).
    launcher : real_sitl.AutopilotLauncher or None
        None (default): the built-in simulator. Otherwise real autopilot software, one instance per
        vehicle (``companion/ground/real_sitl.py``); ``autopilot`` is then the launcher's. Real autopilots
        run unsigned (no ``mavlink_signing``), without ``placement`` and without the GCS watch.
    """

    speedup: float = 1.0
    stream_rate_hz: float = 60.0
    leader_period_s: float | None = None
    follower_period_s: float | None = None
    setup_timeout_s: float = 240.0
    landing_margin_s: float = 90.0
    sim_args: tuple[str, ...] = ()
    lease_ms: int = 1000
    mavlink_proxy: bool | tuple[str, ...] = False
    placement: object = None     # companion.ground.multihost.HostPlacement: one network namespace per host
    wait_landed_s: float = 90.0
    mavlink_signing: bool = True
    secure: bool = True
    vehicle_config_append: str = ""
    kill_at_flight_s: tuple[tuple[str, float], ...] = ()
    autopilot: str = "px4"
    configure_autopilots: bool = True
    launcher: object | None = None


@dataclass
class SitlContext:
    """What a fault injector (``run``'s ``hook``) can reach while the loop runs.

    ``companions`` maps each vehicle to its current process (``restart`` replaces it); ``proxies`` holds
    each vehicle's MAVLink proxy when ``SitlSettings.mavlink_proxy`` is set; ``extra`` is the injector's.
    """

    scenario: Scenario
    out_dir: Path
    sim: subprocess.Popen
    companions: dict
    configs: dict
    proxies: dict
    restart: Callable[..., subprocess.Popen]
    start_aux: Callable[..., subprocess.Popen]
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SitlProgress:
    """What the loop reports while it runs."""

    wall_s: float
    flight_t_s: float | None
    time_limit_s: float
    phases: dict
    leader_goal_distance_m: float | None
    n_solves: int
    n_failed: int
    monitor_cmd: str = ""          # how to watch this run live with swarm-monitor


@dataclass(frozen=True)
class SitlRun:
    """The result of ``run``: the record plus what only SITL knows."""

    record: FlightRecord
    truth: dict
    exit_codes: dict
    events: dict = field(repr=False)
    out_dir: Path = Path(".")


def free_udp_block(n: int) -> int:
    """First port of ``n`` consecutive free UDP ports on 127.0.0.1."""
    for _ in range(200):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + n > 65535:
            continue
        held = []
        try:
            for i in range(n):
                t = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                held.append(t)
                t.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for t in held:
                t.close()
    raise SitlError("no block of free UDP ports")


def _udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process(p: subprocess.Popen, sig: int, timeout_s: float) -> int | None:
    """Send ``sig`` to the process group of ``p``; SIGKILL it after ``timeout_s``. Returns the exit code."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(5.0)
    return p.returncode


class _Procs:
    """Processes started in their own sessions; ``stop_all`` ends every one of them, and each one is
    killed by the kernel if this process dies first (``lifetime.die_with_parent``)."""

    def __init__(self, placement=None):
        self.items: list[tuple[str, subprocess.Popen]] = []
        self.placement = placement

    def start(self, name: str, args: list[str], out_path: Path) -> subprocess.Popen:
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PYTHONUNBUFFERED="1")
        f = open(out_path, "wb")
        try:
            prefix = self.placement.prefix(name) if self.placement is not None else []
            p = subprocess.Popen([*prefix, sys.executable, *args], stdout=f, stderr=subprocess.STDOUT, cwd=ROOT,
                                 env=env, start_new_session=True, preexec_fn=die_with_parent())
        finally:
            f.close()
        self.items.append((name, p))
        return p

    stop = staticmethod(stop_process)

    def stop_all(self, sim_name: str = "sim") -> None:
        # companions (and helpers) first: they leave control through HOLD, over the MAVLink relays, which
        # therefore stop last, after the simulator (SIGINT: it writes the ground truth)
        relays = [p for name, p in self.items if name.startswith("relay-")]
        for name, p in reversed(self.items):
            if name != sim_name and not name.startswith("relay-"):
                self.stop(p, signal.SIGTERM, 10.0)
        for name, p in self.items:
            if name == sim_name:
                self.stop(p, signal.SIGINT, 15.0)
        for p in relays:
            self.stop(p, signal.SIGTERM, 5.0)


class _Tail:
    """Follows a JSONL file that another process appends to."""

    def __init__(self, path: Path):
        self.path, self.pos, self.buf = path, 0, ""
        self.events: list[dict] = []

    def poll(self) -> list[dict]:
        if not self.path.exists():
            return []
        with open(self.path, encoding="utf-8") as f:
            f.seek(self.pos)
            chunk = f.read()
            self.pos = f.tell()
        self.buf += chunk
        lines = self.buf.split("\n")
        self.buf = lines[-1]
        new = []
        for line in lines[:-1]:
            if line.strip():
                try:
                    new.append(json.loads(line))
                except json.JSONDecodeError:
                    log.warning("bad JSONL line in %s", self.path)
        self.events.extend(new)
        return new


def _append_period(path: Path, period_s: float) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(f"\n[mpc]\nreplan_period_s = {float(period_s)!r}\n[timeouts]\nmax_solve_s = {min(0.4, period_s)!r}\n")


def run(sc: Scenario, out_dir: str | Path, settings: SitlSettings = SitlSettings(),
        progress: Callable[[SitlProgress], None] | None = None,
        hook: Callable[[SitlContext, SitlProgress], None] | None = None) -> SitlRun:
    """Fly ``sc`` in SITL; every process started is stopped before this returns or raises.

    ``hook(ctx, progress)`` is called every loop tick (0.5 s) with the running processes: fault
    injectors freeze, kill or restart companions, impair links, or start extra processes through it.
    """
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    if sc.path is None:
        raise SitlError("the scenario must come from a file (the simulator reads it)")
    n = len(sc.vehicles)
    launcher = settings.launcher
    autopilot = settings.autopilot if launcher is None else launcher.autopilot
    if launcher is None:
        port_base = free_udp_block(n)          # where the simulator sends vehicle i's link
    else:
        from companion.ground import real_sitl

        if settings.placement is not None:
            raise SitlError("real autopilots (a launcher) cannot run in a host placement")
        port_base = launcher.port_base(n)
        busy = real_sitl.free_port_check(range(port_base, port_base + n))
        if busy:
            raise SitlError(f"UDP ports {busy} are taken: another {autopilot} SITL run? (fly runs real loops in a "
                            "private network namespace when unshare is available)")
    comp_base = free_udp_block(n) if settings.mavlink_proxy else port_base   # where companion i listens
    zport = free_tcp_port()
    key_dir = None
    sign_args: tuple[str, ...] = ()
    if settings.mavlink_signing and launcher is None:     # real autopilot SITLs boot without keys
        from mavsign import key_path_for, write_key
        key_dir = out / "keys"
        key_dir.mkdir(mode=0o700, exist_ok=True)
        for v in sc.vehicles:
            write_key(key_path_for(key_dir, v.sysid), overwrite=True)
        sign_args = ("--signing-key-dir", str(key_dir))
    certs = None
    if settings.secure:
        # across hosts, each vehicle's certificate also names its lab address (peers verify the name)
        hosts = ({v.name: [settings.placement.lab.addr(v.name)] for v in sc.vehicles}
                 if settings.placement is not None else None)
        certs = make_fleet_certs(out / "certs", sitl_fleet_name(sc), [v.name for v in sc.vehicles], monitor=True,
                                 days=7, force=True, hosts=hosts)
    proto = "tls" if certs is not None else "tcp"
    cfgs = fleet_configs_for_scenario(sc, out / "fleet", port_base=comp_base,
                                      zenoh_endpoint=f"{proto}/127.0.0.1:{zport}", lease_ms=settings.lease_ms,
                                      run_dir=logs, stream_rate_hz=settings.stream_rate_hz,
                                      signing_key_dir=key_dir, certs_dir=out / "certs" if certs is not None else None,
                                      autopilot=autopilot)
    for v in sc.vehicles:
        per = settings.leader_period_s if v.role is Role.LEADER else settings.follower_period_s
        if per is not None:
            _append_period(cfgs[v.name], per)
        if settings.vehicle_config_append:
            with open(cfgs[v.name], "a", encoding="utf-8") as f:
                f.write("\n" + settings.vehicle_config_append + "\n")
    proxied = ({v.name for v in sc.vehicles} if settings.mavlink_proxy is True
               else set(settings.mavlink_proxy or ()))
    for i, v in enumerate(sc.vehicles):
        if settings.mavlink_proxy and v.name not in proxied:   # straight to the simulator, no proxy
            text = cfgs[v.name].read_text()
            cfgs[v.name].write_text(text.replace(f"udpin:127.0.0.1:{comp_base + i}\"",
                                                 f"udpin:127.0.0.1:{port_base + i}\""))
    placement = settings.placement
    if placement is not None:
        for v in sc.vehicles:
            placement.rewrite_config(cfgs[v.name], v.name)
    fleet_name = load_vehicle_config(cfgs[sc.leader.name], check_scenario=False).fleet
    monitor_cmd = f"swarm-monitor --fleet {fleet_name} --connect {proto}/127.0.0.1:{zport} --scenario {sc.path}"
    if certs is not None:
        monitor_cmd += (f" --tls-ca {certs.ca} --tls-cert {certs.monitor.cert} --tls-key {certs.monitor.key}")
    (out / "monitor.txt").write_text(monitor_cmd + "   # add --web 8080 for the live web view\n")
    log.info("watch live: %s", monitor_cmd)
    truth_path = out / "truth.json"
    procs = _Procs(placement)
    tails = {v.name: _Tail(logs / v.name / f"{v.name}.jsonl") for v in sc.vehicles}
    exit_codes: dict[str, int | None] = {}
    proxies: dict = {}
    gcs = None
    comp: dict[str, subprocess.Popen] = {}
    kills: list[tuple[str, float]] = []       # (vehicle, host unix time) of each companion killed
    wall0 = time.monotonic()
    recorder = None
    try:
        if settings.mavlink_proxy:
            from companion.ground.netem import UdpProxy
            for i, v in enumerate(sc.vehicles):
                if v.name in proxied:
                    proxies[v.name] = UdpProxy(("127.0.0.1", port_base + i), ("127.0.0.1", comp_base + i),
                                               seed=i).start()
        if placement is not None:
            for name, args in placement.relays(port_base):
                procs.start(name, args, logs / f"{name}.out")
        if launcher is None:
            gcs_args: list[str] = []
            if settings.wait_landed_s > 0:
                from companion.ground.gcswatch import GcsWatch
                gsock = placement.lab.udp_socket(placement.sim_host) if placement is not None else _udp_socket()
                gcs = GcsWatch(gsock).start()
                gcs_args = ["--gcs-port", str(gcs.port)]
            ap_args = [] if autopilot == "px4" else ["--autopilot", autopilot]
            sim = procs.start("sim", ["-m", "sim", "--world", str(sc.path), "--port-base", str(port_base), *gcs_args,
                                      "--truth", str(truth_path), "--speedup", str(settings.speedup),
                                      *ap_args, *sign_args, *settings.sim_args], out / "sim.log")
            sims = [sim]
        else:
            sims = []
            for i, v in enumerate(sc.vehicles):
                p = launcher.start(i, v.start_ned_m, out / "autopilots" / v.name)
                procs.items.append(("sim", p))      # stopped after the companions, like the simulator
                sims.append(p)
            sim = sims[0]
            recorder = real_sitl.TruthRecorder(sc, launcher).start()
        if settings.configure_autopilots:
            # where each companion will listen: behind the proxy, or in its own host (placement)
            urls = {v.name: load_vehicle_config(cfgs[v.name], check_scenario=False).mavlink.url for v in sc.vehicles}
            configure_sim_autopilots(sc, comp_base, autopilot, signing_key_dir=key_dir, urls=urls,
                                     prefix=placement.prefix if placement is not None else None,
                                     extra_params=getattr(launcher, "extra_params", None))
        comp.update({v.name: procs.start(v.name, ["-m", "companion", "--config", str(cfgs[v.name]), "--log-dir",
                                             str(logs / v.name), "--inject-faults"], logs / f"{v.name}.out")
                     for v in sc.vehicles})
        restarts = {v.name: 0 for v in sc.vehicles}

        def restart(name: str, *extra_args: str) -> subprocess.Popen:
            """Start vehicle ``name``'s companion again (same config and log folder)."""
            restarts[name] += 1
            comp[name] = procs.start(f"{name}#{restarts[name]}", ["-m", "companion", "--config", str(cfgs[name]),
                                     "--log-dir", str(logs / name), "--inject-faults", *extra_args],
                                     logs / f"{name}.restart{restarts[name]}.out")
            return comp[name]

        def start_aux(name: str, args: list[str]) -> subprocess.Popen:
            """Start a helper process (stopped with everything else); ``args`` follow ``python``."""
            return procs.start(name, args, out / f"{name}.log")

        ctx = SitlContext(sc, out, sim, comp, cfgs, proxies, restart, start_aux)
        t_formation0_wall = None
        limit_wall = settings.setup_timeout_s
        while True:
            time.sleep(0.5)
            for t in tails.values():
                t.poll()
            dead = [p for p in sims if p.poll() is not None]
            if dead:
                raise SitlError(f"the simulator / an autopilot exited with {dead[0].returncode}: see "
                                f"{out / 'sim.log' if launcher is None else out / 'autopilots'}")
            done = {name: p.poll() for name, p in comp.items()}
            snap = dataclasses.replace(_progress(sc, tails, time.monotonic() - wall0, settings),
                                       monitor_cmd=monitor_cmd)
            if t_formation0_wall is None and snap.flight_t_s is not None:
                t_formation0_wall = time.monotonic()
                limit_wall = (time.monotonic() - wall0 + sc.goal.time_limit_s / settings.speedup
                              + settings.landing_margin_s)
            for name, at_s in settings.kill_at_flight_s:
                if snap.flight_t_s is not None and snap.flight_t_s >= at_s and comp[name].poll() is None:
                    log.warning("killing %s's companion at flight time %.1f s", name, snap.flight_t_s)
                    comp[name].kill()
                    kills.append((name, time.time()))
            if progress is not None:
                progress(snap)
            if hook is not None:
                hook(ctx, snap)
                done = {name: p.poll() for name, p in comp.items()}
            if all(rc is not None for rc in done.values()):
                if gcs is not None:
                    sysids = list(range(1, n + 1))
                    if not gcs.all_disarmed(sysids):
                        log.info("every companion exited: waiting up to %.0f s for every vehicle to be disarmed",
                                 settings.wait_landed_s / settings.speedup)
                        if not gcs.wait_all_disarmed(sysids, settings.wait_landed_s / settings.speedup):
                            log.warning("not every vehicle was disarmed: %s", gcs.views)
                elif recorder is not None and settings.wait_landed_s > 0:
                    # a vehicle whose companion died flies its autopilot's failsafe: judged by the truth
                    if not recorder.wait_all_landed(settings.wait_landed_s):
                        log.warning("not every vehicle stood on the ground after %.0f s", settings.wait_landed_s)
                break
            if t_formation0_wall is None and any(rc is not None and rc != 0 for rc in done.values()):
                bad = {k: v for k, v in done.items() if v is not None}
                raise SitlError(f"companion(s) exited before the formation started: {bad}; see {logs}")
            if time.monotonic() - wall0 > limit_wall:
                log.error("wall-clock limit reached: stopping the companions")
                break
    finally:
        if recorder is not None:
            recorder.stop()       # before the autopilots go: their truth ends with the companions
        procs.stop_all()
        for px in proxies.values():
            px.close()
        if gcs is not None:
            gcs.close()
        for name, p in comp.items():          # each vehicle's last companion process
            exit_codes[name] = p.returncode
        for t in tails.values():
            t.poll()
    if recorder is not None:
        events_ = {n_: t.events for n_, t in tails.items()}
        epochs = {n_: next(e["boot_epoch_unix_s"] for e in ev if e["ev"] == "clock")
                  for n_, ev in events_.items() if any(e["ev"] == "clock" for e in ev)}
        if not epochs:
            raise SitlError(f"no companion reached its autopilot's clock; see {logs}")
        epoch0 = epochs[next(n_ for n_ in events_ if n_ in epochs)]
        try:
            tr_ = recorder.truth(epochs, epoch0)
            tr_["kills"] = [{"vehicle": k_, "t_s": round(recorder.vehicle_time(k_, h_) - epoch0, 3)}
                            for k_, h_ in kills]
            truth_path.write_text(json.dumps(tr_))
        except ValueError as exc:
            raise SitlError(f"ground truth: {exc}") from exc
    if not truth_path.exists():
        raise SitlError(f"the simulator wrote no ground truth ({truth_path}); see {out / 'sim.log'}")
    truth = json.loads(truth_path.read_text())
    events = {n_: t.events for n_, t in tails.items()}
    rec = build_record(sc, truth, events, time.monotonic() - wall0,
                       loop="sitl" if launcher is None else launcher.loop)
    return SitlRun(rec, truth, exit_codes, events, out)


def configure_sim_autopilots(sc: Scenario, port_base: int, autopilot: str = "px4",
                             signing_key_dir: str | Path | None = None, urls: dict | None = None,
                             prefix: Callable[[str], list[str]] | None = None,
                             extra_params: dict | None = None) -> None:
    """Set every simulated vehicle's failsafe as a careful operator would, before its companion binds the
    vehicle's API port: vehicle ``i`` (system id ``i + 1``) is reached at ``udpin:127.0.0.1:<port_base + i>``
    or at ``urls[name]`` (e.g. behind a MAVLink proxy).

    ``signing_key_dir`` (``<sysid>.key`` per vehicle): sign the parameter writes, for a simulator that drops
    unsigned frames. ``prefix(name)``: run the setup as ``python -m companion.ground.autopilot_setup``
    under that command prefix (the vehicle's network namespace in the multi-host SITL). ``extra_params``:
    set these too (a real autopilot's parameters the simulator does not have, ``launcher.extra_params``).
    """
    from mavsign import key_path_for, read_key

    for i, v in enumerate(sc.vehicles):
        url = (urls or {}).get(v.name, f"udpin:127.0.0.1:{port_base + i}")
        key_file = key_path_for(signing_key_dir, v.sysid) if signing_key_dir is not None else None
        if prefix is not None:
            cmd = [*prefix(v.name), sys.executable, "-m", "companion.ground.autopilot_setup", "--url", url,
                   "--sysid", str(v.sysid), "--autopilot", autopilot,
                   *(["--signing-key", str(key_file)] if key_file is not None else [])]
            env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120,
                               preexec_fn=die_with_parent())
            if r.returncode != 0:
                raise SitlError(f"cannot configure {v.name}'s autopilot: {r.stderr.strip()[-500:]}")
            continue
        try:
            params = {**autopilot_setup.operator_params(autopilot, v.sysid), **(extra_params or {})}
            autopilot_setup.configure(url, v.sysid, params, autopilot,
                                      signing_key=read_key(key_file) if key_file is not None else None)
        except autopilot_setup.SetupError as exc:
            raise SitlError(f"cannot configure {v.name}'s autopilot: {exc}") from exc


def _progress(sc: Scenario, tails: dict, wall_s: float, settings: SitlSettings) -> SitlProgress:
    phases, n_solves, n_failed = {}, 0, 0
    flight_t = None
    d_goal = None
    for name, t in tails.items():
        ph = next((e["phase"] for e in reversed(t.events) if e["ev"] == "phase"), "starting")
        phases[name] = ph
        for e in t.events:
            if e["ev"] == "solve":
                n_solves += 1
                n_failed += not e["used"]
    lead = tails[sc.leader.name].events
    t0 = next((e["t0_v"] for e in lead if e["ev"] == "formation_start"), None)
    last = next((e for e in reversed(lead) if e["ev"] == "status" and e.get("t_v") is not None), None)
    if t0 is not None and last is not None:
        flight_t = last["t_v"] - t0
        if last.get("pos") is not None:
            d_goal = float(np.linalg.norm(np.asarray(last["pos"], float) - np.asarray(sc.goal.pos_ned_m)))
    return SitlProgress(wall_s, flight_t, sc.goal.time_limit_s, phases, d_goal, n_solves, n_failed)


# ----------------------------------------------------------------------------------------------------
# the record


def _first(evts, ev):
    return next((e for e in evts if e["ev"] == ev), None)


def build_record(sc: Scenario, truth: dict, events: dict, wall_s: float, loop: str = "sitl") -> FlightRecord:
    """FlightRecord on the formation's flight-time axis from the ground truth and the companions' JSONL."""
    lead = events[sc.leader.name]
    clock = next((_first(e, "clock") for e in events.values() if _first(e, "clock")), None)
    start = _first(lead, "formation_start")
    if clock is None or start is None:
        raise SitlError("the formation never started (no leader formation_start event); see the companion logs")
    epoch = clock["boot_epoch_unix_s"]
    t0_v = start["t0_v"]
    t0_sim = t0_v - epoch
    landing = _first(lead, "landing")
    end_v = landing["t_v"] if landing is not None and landing.get("t_v") is not None else None
    track = np.asarray(truth["track"], float)
    if end_v is None:
        end_sim = float(track[-1, 0])
    else:
        end_sim = end_v - epoch
    keep = (track[:, 0] >= t0_sim - 1e-6) & (track[:, 0] <= end_sim + 1e-6)
    tr = track[keep]
    if len(tr) < 2:
        raise SitlError("the ground-truth track does not cover the formation flight")
    names = [c[:-2] for c in truth["track_columns"][1::3]]
    t = tr[:, 0] - t0_sim
    tracks = []
    for i, v in enumerate(sc.vehicles):
        k = names.index(v.name)
        pos = tr[:, 1 + 3 * k: 4 + 3 * k]
        vel = np.gradient(pos, t, axis=0)
        yaw = np.empty(len(t))
        last = sc.start_yaw_rad
        for j in range(len(t)):
            if math.hypot(vel[j, 0], vel[j, 1]) > 0.2:
                last = math.atan2(vel[j, 1], vel[j, 0])
            yaw[j] = last
        yaw = np.unwrap(yaw)
        tracks.append(VehicleTrack(v.name, t.copy(), pos.copy(), vel, yaw))

    plans, solves, stops = [], [], {}
    for name, evts in events.items():
        for e in evts:
            if e["ev"] == "plan":
                tr_ = traj_from_b64(e["traj"])
                plans.append(PlanRecord(name, e["t_plan"] - t0_v, restamp(tr_, tr_.t0_s - t0_v)))
            elif e["ev"] == "solve" and e.get("t_v") is not None:
                ts = e["t_v"] - t0_v if e["t_v"] > 1e6 else 0.0   # the leader's initial plan is solved at 0
                solves.append(SolveRecord(name, ts, SolveStatus(e["status"]), e["solve_ms"] / 1e3, e["iterations"],
                                          math.nan if e.get("min_clearance_m") is None else e["min_clearance_m"],
                                          e.get("message", ""), e.get("kind", "replan"),
                                          math.nan if e.get("wall_ms") is None else e["wall_ms"] / 1e3,
                                          math.nan if e.get("cpu_ms") is None else e["cpu_ms"] / 1e3))
            elif e["ev"] == "fault":
                stops[name] = e["t_v"] - t0_v
    plans.sort(key=lambda p: p.t_s)
    solves.sort(key=lambda s: s.t_s)
    li = _first(lead, "leader_initial")
    initial = path = None
    if li is not None:
        if li.get("initial"):
            x = traj_from_b64(li["initial"])
            initial = restamp(x, x.t0_s - t0_v)
        path = np.asarray(li.get("path_ned_m") or np.zeros((0, 3)), float)
    fin = _first(lead, "finish")
    outcome = LoopOutcome.REACHED if fin is not None and fin.get("reason") == "reached" else LoopOutcome.TIME_LIMIT
    duration = float(t[-1])
    rtf = float(truth.get("run", {}).get("real_time_factor") or 1.0)
    setup = (start["t_wall"] - next(e["t_wall"] for e in lead if e["ev"] == "start"))
    if any(b.moving for b in sc.obstacles):   # on the flight-time axis: at their corners at motion_start_s
        sc = sc.with_overrides(obstacles=tuple(b.retimed(sc.motion_start_s - t0_sim) if b.moving else b
                                               for b in sc.obstacles))
    return FlightRecord(sc, loop, outcome, tuple(tracks), tuple(plans), tuple(solves), initial, path, stops,
                        duration, duration / rtf if rtf > 0 else wall_s, FastLoopSettings(reproducible=False), setup)


def sitl_metrics(run_: SitlRun, metrics: dict) -> dict:
    """``metrics`` (from ``report.compute_metrics``) with the ground-truth and setpoint-stream metrics."""
    sc, truth = run_.record.scenario, run_.truth
    m = dict(metrics)
    t0_v = _first(run_.events[sc.leader.name], "formation_start")["t0_v"]
    epoch = next(_first(e, "clock") for e in run_.events.values() if _first(e, "clock"))["boot_epoch_unix_s"]
    t0_sim = t0_v - epoch
    radius = {v.name: v.radius_m for v in sc.vehicles}
    role = {v.name: v.role for v in sc.vehicles}
    m["collisions_track_10hz"] = m["collisions"]
    coll = []
    for c in truth.get("contacts", []):
        item = {"kind": c["kind"], "a": c["a"], "b": c["b"], "t_s": round(c["t_start_s"] - t0_sim, 3),
                "duration_s": round(c["t_end_s"] - c["t_start_s"], 3)}
        if c["kind"] == "vehicle":
            item["worst_gap_m"] = c["min_distance_m"] - radius[c["a"]] - radius[c["b"]]
        else:
            item["worst_clearance_m"] = c["min_distance_m"]
        coll.append(item)
    # ground contacts during the formation flight (the truth's whole run has take-off and touch-down)
    coll += [c for c in m["collisions_track_10hz"] if c.get("kind") == "ground"]
    m["collisions"] = coll
    best, pair = math.inf, None
    for key, d in truth.get("min_separation_by_pair_m", {}).items():
        a, b = _split_pair(key, radius)
        gap = d - radius[a] - radius[b]
        if gap < best:
            best, pair = gap, [a, b]
    m["min_separation_m"] = best if math.isfinite(best) else None
    m["min_separation_pair"] = pair
    clear: dict[str, float] = {n: math.inf for n in radius}
    for key, c in truth.get("min_obstacle_clearance_by_pair_m", {}).items():
        name = next(n for n in sorted(radius, key=len, reverse=True) if key.startswith(n + "-"))
        clear[name] = min(clear[name], c + radius[name])   # the sim reports the surface gap
    fin = [v for v in clear.values() if math.isfinite(v)]
    m["min_obstacle_centre_distance_m"] = min(fin) if fin else None
    gaps = [clear[n] - radius[n] for n in clear if math.isfinite(clear[n])]
    m["min_obstacle_clearance_m"] = min(gaps) if gaps else None   # the surface gap, as in truth.json
    lc = [clear[n] for n in clear if role[n] is Role.LEADER and math.isfinite(clear[n])]
    fc = [clear[n] for n in clear if role[n] is Role.FOLLOWER and math.isfinite(clear[n])]
    m["min_leader_obstacle_centre_distance_m"] = min(lc) if lc else None
    m["min_follower_obstacle_centre_distance_m"] = min(fc) if fc else None
    m["obstacle_centre_distance_by_vehicle_m"] = {k: (v if math.isfinite(v) else None) for k, v in clear.items()}
    m["ground_truth_scope"] = "whole run (take-off to landing), every physics tick"
    # setpoint stream
    rates, per = [], {}
    for name, evts in run_.events.items():
        r = [e["sp_rate_hz"] for e in evts if e["ev"] == "status" and e.get("sp_window_full")
             and e.get("phase") in ("hover_start", "formation")]
        st = next((e for e in reversed(evts) if e["ev"] == "stream"), None)
        # the streamer's own count of sends in every trailing 1 s window (exact); the status samples (r)
        # are only a fallback for logs written before the streamer counted windows
        rmin = st.get("rate_min_1s_hz") if st else None
        per[name] = {"rate_min_hz": rmin if rmin is not None else (min(r) if r else None), "windows": len(r),
                     "max_gap_ms": st.get("max_gap_ms") if st else None,
                     "rate_hz": st.get("rate_hz") if st else None,
                     "jitter_p50_ms": st.get("jitter_p50_ms") if st else None,
                     "jitter_p99_ms": st.get("jitter_p99_ms") if st else None,
                     "jitter_max_ms": st.get("jitter_max_ms") if st else None,
                     "overruns": st.get("overruns") if st else None,
                     "track_err_rms_m": st.get("track_err_rms_m") if st else None,
                     "track_err_max_m": st.get("track_err_max_m") if st else None,
                     "hover_thrust": st.get("hover_thrust") if st else None}
        if per[name]["rate_min_hz"] is not None:
            rates.append(per[name]["rate_min_hz"])
    m["setpoint_rate_min_hz"] = min(rates) if rates else None
    m["setpoint_jitter_p99_ms_max"] = max((p["jitter_p99_ms"] for p in per.values()
                                           if p["jitter_p99_ms"] is not None), default=None)
    m["setpoint_by_vehicle"] = per
    det = truth.get("vehicles_detail", [])
    m["offboard_rejected"] = {d["name"]: d["stats"].get("cmd_176_temporarily_rejected", 0) for d in det}
    m["final_modes"] = {d["name"]: {"mode": d["final_mode"], "armed": d["armed"]} for d in det}
    m["companion_exit_codes"] = dict(run_.exit_codes)
    if truth.get("kills"):      # real autopilots: what each failsafe did after its companion was killed
        from companion.ground.real_sitl import kill_response

        starts = {v.name: float(v.start_ned_m[2]) for v in sc.vehicles}
        out_ = []
        for k in truth["kills"]:
            try:
                r = kill_response(truth, k["vehicle"], k["t_s"], starts[k["vehicle"]]).as_dict()
            except ValueError as exc:
                r = {"vehicle": k["vehicle"], "error": str(exc)}
            r["t_kill_flight_s"] = round(k["t_s"] - t0_sim, 3)
            out_.append(r)
        m["killed_companions"] = out_
    m["sim_run"] = truth.get("run", {})
    return m


def _split_pair(key: str, radius: dict) -> tuple[str, str]:
    for a in sorted(radius, key=len, reverse=True):
        if key.startswith(a + "-") and key[len(a) + 1:] in radius:
            return a, key[len(a) + 1:]
    raise ValueError(f"cannot split the pair {key!r}")
