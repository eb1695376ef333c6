"""The multi-vehicle SITL loop: one world, one physics step for all vehicles, one MAVLink endpoint each.

Sim time advances in fixed steps of ``dt_s``; wall time follows at ``speedup`` times real time on
deadlines (``next += period``), with overruns counted. All MAVLink time fields are sim time. This is
the only module of the simulator that reads a clock or sleeps.
"""
from __future__ import annotations

import json
import logging
import math
import select
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .autopilot import ATTITUDE_PRESETS, ATTITUDE_RESPONSE_DEFAULT, AttitudeGains, attitude_control
from .estimator import EstimatorError, EstimatorErrorConfig, origin_offset_ned_m
from .mavlink_vehicle import Link, MavlinkVehicle, TelemetryState
from .personality import personality
from .physics import Disturbances, Plant, QuadParams, quat_to_rotmat_batch
from .world import GroundTruth, World

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimConfig:
    """Everything the runner needs besides the world. Defaults follow PX4 SITL."""

    autopilot: str = "px4"                 # personality: "px4" or "ardupilot" (sim/personality.py)

    port_base: int = 14540                 # vehicle i sends its API link to target_host:(port_base + i)
    target_host: str = "127.0.0.1"
    bind_host: str = "127.0.0.1"
    local_port_base: int = 0               # 0: ephemeral local ports; PX4 uses 14580 + i
    gcs_port: int = 0                      # 0: no GCS link; QGroundControl listens on 14550
    speedup: float = 1.0
    dt_s: float = 0.004                    # physics and inner-loop step (250 Hz)
    home_delay_s: float | None = None      # sim time until home (and the EKF origin) is valid; None: per autopilot
    ready_delay_s: float | None = None     # sim time until the position estimate / prearm is ok; None: per autopilot
    params: QuadParams = field(default_factory=QuadParams)
    attitude_gains: AttitudeGains = ATTITUDE_PRESETS[ATTITUDE_RESPONSE_DEFAULT]  # frozen, so a safe default
    noise_pos_std_m: float = 0.0           # telemetry noise, off by default
    noise_vel_std_mps: float = 0.0
    noise_att_std_rad: float = 0.0
    wind_mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0
    seed: int = 0
    truth_path: Path | None = None
    duration_s: float = math.inf           # stop after this much sim time
    thr_hover_param: float | None = None   # reported MPC_THR_HOVER; None: the physics' true hover fraction
    double_mode_ack: bool = True           # DO_SET_MODE acked twice (ACCEPTED, then the verdict), as PX4
    estimator_error: EstimatorErrorConfig | None = None   # reported state = truth + error; None: truth
    origin_offset: bool = False            # PX4: EKF origin 0.07-0.75 m from the start (per vehicle)

    def __post_init__(self):
        if not (self.speedup > 0 and math.isfinite(self.speedup)):
            raise ValueError("--speedup: must be a positive finite number")
        if not 1 <= self.port_base <= 65535 - 1:
            raise ValueError("--port-base: must be a UDP port number")
        if not 0.0005 <= self.dt_s <= 0.02:
            raise ValueError("--dt: must be between 0.0005 and 0.02 s")
        personality(self.autopilot)   # raises on an unknown name
        for name in ("home_delay_s", "ready_delay_s"):
            v = getattr(self, name)
            if v is not None and not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"--{name[:-2].replace('_', '-')}: must be a finite number >= 0, got {v}")
        self.timing_s  # noqa: B018  (validates the combination)

    @property
    def timing_s(self) -> tuple[float, float]:
        """(home delay, ready delay) after the personality's defaults; ready is never before home."""
        pers = personality(self.autopilot)
        home = pers.default_home_delay_s if self.home_delay_s is None else self.home_delay_s
        ready = self.ready_delay_s
        if ready is None:
            ready = home if pers.default_ready_delay_s is None else max(home, pers.default_ready_delay_s)
        elif self.home_delay_s is None:
            home = min(home, ready)
        if ready < home:
            raise ValueError(f"--ready-delay {ready}: must not be before --home-delay {home}; fix: raise it")
        return home, ready


class Simulation:
    """Owns the plant, the flight stacks and the MAVLink vehicles of one world."""

    def __init__(self, world: World, cfg: SimConfig, epoch_unix_s: float | None = None):
        self.world, self.cfg = world, cfg
        n = len(world.vehicles)
        starts = np.array([v.start_ned_m for v in world.vehicles])
        yaws = np.array([v.yaw_rad for v in world.vehicles])
        self.plant = Plant(cfg.params, Plant.at_rest(starts, yaws),
                           Disturbances(cfg.wind_mean_ned_mps, cfg.gust_std_mps, seed=cfg.seed))
        self.truth = GroundTruth(world)
        self.rng = np.random.default_rng(cfg.seed + 1)
        self.personality = pers = personality(cfg.autopilot)
        home_delay, ready_delay = cfg.timing_s
        hover_param = cfg.thr_hover_param
        if hover_param is None:
            hover_param = pers.default_hover_param or cfg.params.hover_thrust_fraction
        # per-vehicle seeds: independent between vehicles, reproducible with --seed
        self.est_errors = [EstimatorError(cfg.estimator_error, (cfg.seed, 1, i)) if cfg.estimator_error else None
                           for i in range(n)]
        offsets = [origin_offset_ned_m((cfg.seed, 2, i)) if cfg.origin_offset else np.zeros(3) for i in range(n)]
        self.t_s = 0.0
        self.steps = 0
        epoch = time.time() if epoch_unix_s is None else epoch_unix_s
        self.vehicles: list[MavlinkVehicle] = []
        if cfg.port_base + n - 1 > 65535:
            raise ValueError(f"--port-base {cfg.port_base} leaves no room for {n} vehicles")
        try:
            for i, spec in enumerate(world.vehicles):
                sysid = i + 1
                local = cfg.local_port_base + i if cfg.local_port_base else 0
                kw = {"dialect": pers.dialect, "not_streamed": pers.not_streamed}
                links = [Link("api", sysid, (cfg.bind_host, local), (cfg.target_host, cfg.port_base + i), **kw)]
                if cfg.gcs_port:
                    links.append(Link("gcs", sysid, (cfg.bind_host, 0), (cfg.target_host, cfg.gcs_port), **kw))
                stack = pers.make_stack(sysid, np.array(spec.start_ned_m), hover_param, home_delay, ready_delay,
                                        offsets[i])
                self.vehicles.append(MavlinkVehicle(i, sysid, stack, world, links, epoch, cfg.double_mode_ack,
                                                    personality=pers))
        except OSError:
            self.close()
            raise
        self._update_telemetry(advance_s=0.0)

    def close(self) -> None:
        for v in self.vehicles:
            for link in v.links:
                link.close()

    def sockets(self):
        return [link.sock for v in self.vehicles for link in v.links]

    def _update_telemetry(self, advance_s: float) -> None:
        """Build each vehicle's reported state from the truth (plus estimator error and noise)."""
        X = self.plant.X
        cfg = self.cfg
        for i, v in enumerate(self.vehicles):
            pos, vel, q, om = X[i, 0:3].copy(), X[i, 3:6].copy(), X[i, 6:10].copy(), X[i, 10:13].copy()
            err = self.est_errors[i]
            if err is not None:
                if advance_s > 0:
                    dp, dv = err.step(advance_s)
                else:
                    dp, dv = err.pos_bias_m, err.vel_bias_mps
                pos += dp
                vel += dv
            if cfg.noise_pos_std_m > 0:
                pos += self.rng.normal(0, cfg.noise_pos_std_m, 3)
            if cfg.noise_vel_std_mps > 0:
                vel += self.rng.normal(0, cfg.noise_vel_std_mps, 3)
            if cfg.noise_att_std_rad > 0:
                dq = np.concatenate([[1.0], 0.5 * self.rng.normal(0, cfg.noise_att_std_rad, 3)])
                q = _qmul(q, dq / np.linalg.norm(dq))
            v.telemetry = TelemetryState(self.t_s, pos, vel, q, om,
                                         float(self.plant.thrust_act_n[i] / cfg.params.max_thrust_n))

    def step(self) -> None:
        """One control + physics step for every vehicle (I/O: receive before, telemetry after)."""
        cfg, dt, n = self.cfg, self.cfg.dt_s, len(self.vehicles)
        for v in self.vehicles:
            v.poll(self.t_s)
        X = self.plant.X
        R_des = np.empty((n, 3, 3))
        rates = np.zeros((n, 3))
        use_rates = np.zeros(n, bool)
        thrust = np.zeros(n)
        for i, v in enumerate(self.vehicles):
            tel = v.telemetry
            c = v.stack.update(self.t_s, dt, tel.pos_ned_m, tel.vel_ned_mps, tel.quat_wxyz,
                               bool(self.plant.on_ground[i]))
            if not (np.isfinite(c.R_des).all() and np.isfinite(c.rates_des).all() and math.isfinite(c.thrust)):
                # defensive: a non-finite command never reaches the physics; hold level at hover
                v.stats["nonfinite_command"] += 1
                c.R_des, c.rates_des, c.thrust = np.eye(3), np.zeros(3), cfg.params.hover_thrust_fraction
            R_des[i], rates[i], use_rates[i], thrust[i] = c.R_des, c.rates_des, c.use_rates, c.thrust
        R = quat_to_rotmat_batch(X[:, 6:10])
        M = attitude_control(R, X[:, 10:13], R_des, rates, use_rates, self.plant.inertia, cfg.attitude_gains)
        armed = np.array([v.stack.armed for v in self.vehicles])
        M[~armed] = 0.0
        self.plant.step(dt, thrust, M)
        self.steps += 1
        self.t_s = self.steps * dt
        self.truth.update(self.t_s, self.plant.X[:, 0:3], ~self.plant.on_ground)
        self._update_telemetry(advance_s=dt)
        for v in self.vehicles:
            v.send_telemetry(self.t_s)

    def summary(self) -> dict:
        out = self.truth.summary()
        out["vehicles_detail"] = [{
            "name": spec.name, "sysid": v.sysid, "api_local_port": v.links[0].local_port,
            "api_remote_port": v.links[0].remote[1], "final_mode": v.stack.mode.name,
            "autopilot": self.personality.name,
            "origin_ned_m": [round(float(x), 4) for x in v.stack.origin_ned_m],
            "armed": v.stack.armed, "max_touchdown_speed_mps": round(float(self.plant.max_touchdown_speed_mps[i]), 3),
            "stats": dict(v.stats), "sent": sum(link.sent for link in v.links),
        } for i, (spec, v) in enumerate(zip(self.world.vehicles, self.vehicles))]
        return out


def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


@dataclass
class RunStats:
    wall_s: float = 0.0
    sim_s: float = 0.0
    cpu_s: float = 0.0
    overruns: int = 0
    slips: int = 0

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def cpu_fraction(self) -> float:
        return self.cpu_s / self.wall_s if self.wall_s > 0 else 0.0


class Runner:
    """Runs a :class:`Simulation` against the wall clock until stopped (signal or duration)."""

    def __init__(self, sim: Simulation):
        self.sim = sim
        self.stop_requested = False
        self.stats = RunStats()

    def request_stop(self, *_):
        self.stop_requested = True

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGINT, self.request_stop)
        signal.signal(signal.SIGTERM, self.request_stop)

    def run(self) -> RunStats:
        sim, cfg = self.sim, self.sim.cfg
        period = cfg.dt_s / cfg.speedup
        socks = sim.sockets()
        wall0, cpu0 = time.perf_counter(), time.process_time()
        t0_sim = sim.t_s
        next_deadline = wall0
        while not self.stop_requested and sim.t_s < cfg.duration_s:
            sim.step()
            next_deadline += period
            now = time.perf_counter()
            if now > next_deadline + period:
                self.stats.overruns += 1
                if now > next_deadline + 0.25:
                    self.stats.slips += 1          # far behind: drop the backlog rather than burst
                    next_deadline = now
            # wait for the deadline; packets that arrive meanwhile are handled at once (low latency)
            while not self.stop_requested:
                remaining = next_deadline - time.perf_counter()
                if remaining <= 0:
                    break
                ready, _, _ = select.select(socks, [], [], remaining)
                if ready:
                    for v in sim.vehicles:
                        v.poll(sim.t_s)
        self.stats.wall_s = time.perf_counter() - wall0
        self.stats.cpu_s = time.process_time() - cpu0
        self.stats.sim_s = sim.t_s - t0_sim
        return self.stats

    def write_truth(self, path: Path) -> None:
        out = self.sim.summary()
        out["run"] = {"wall_s": round(self.stats.wall_s, 3), "sim_s": round(self.stats.sim_s, 3),
                      "real_time_factor": round(self.stats.real_time_factor, 3),
                      "cpu_fraction": round(self.stats.cpu_fraction, 4), "overruns": self.stats.overruns,
                      "slips": self.stats.slips, "speedup": self.sim.cfg.speedup}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
