"""Simulator benchmarks (sections for ./scripts/bench): integrator accuracy/cost, real-time factors.

- ``integrator``: thesis Table 4.1 redone on the accelerate-then-turn manoeuvre (§4.3.1). Explicit Euler on
  (x, v, R, Omega), the thesis' method, against our RK4 with quaternion renormalisation, both in the same
  numpy style, each timed on the very same input schedule; the error is the final-position distance to
  scipy ``solve_ivp`` (DOP853, rtol = atol = 1e-12) integrated segment by segment.
- ``physics``: physics + attitude loop only, real-time factor for 1, 4, 10, 25 vehicles.
- ``sitl``: the whole simulator (flight stacks, MAVLink telemetry at nominal rates on real UDP sockets,
  ground truth) with every vehicle airborne in AUTO.LOITER: maximum real-time factor, and CPU share of one
  core when running at real time.
"""
from __future__ import annotations

import socket
import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp

from .autopilot import AttitudeGains, attitude_control
from .maneuver import accelerate_then_turn
from .physics import Plant, QuadParams, derivatives, euler_step_rotmat, quat_to_rotmat_batch, rk4_step

P = QuadParams()
INERTIA = np.array(P.inertia_kg_m2)


def _reference_end() -> np.ndarray:
    X = Plant.at_rest([[0.0, 0.0, 0.0]])[0]
    for s in accelerate_then_turn():
        f, M = np.array([s.thrust_n]), np.array([s.moment_nm])

        def rhs(t, x, f=f, M=M):
            return derivatives(x[None, :], f, M, np.zeros((1, 3)), P.mass_kg, INERTIA)[0]

        X = solve_ivp(rhs, (s.t0_s, s.t1_s), X, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    return X[:3]


def _run_rk4(dt: float) -> np.ndarray:
    X = Plant.at_rest([[0.0, 0.0, 0.0]])
    zero = np.zeros((1, 3))
    for s in accelerate_then_turn():
        f, M = np.array([s.thrust_n]), np.array([s.moment_nm])
        for _ in range(round((s.t1_s - s.t0_s) / dt)):
            X = rk4_step(X, dt, f, M, zero, P.mass_kg, INERTIA)
    return X[0, :3]


def _run_euler(dt: float) -> np.ndarray:
    pos, vel, R, om = np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3)
    for s in accelerate_then_turn():
        M = np.array(s.moment_nm)
        for _ in range(round((s.t1_s - s.t0_s) / dt)):
            pos, vel, R, om = euler_step_rotmat(pos, vel, R, om, dt, s.thrust_n, M, P.mass_kg, INERTIA)
    return pos


def _timed(fn, dt, repeats):
    walls, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(dt)
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls) * 1e3, out


def integrator_section(quick: bool) -> dict:
    ref = _reference_end()
    rows = []
    euler_dts = [5e-3, 1e-3, 5e-4, 1e-4, 5e-5] + ([] if quick else [1e-5, 5e-6])
    for dt in euler_dts:
        wall, end = _timed(_run_euler, dt, 1 if dt < 1e-4 else 3)
        rows.append({"method": "euler", "dt_s": dt, "wall_ms": round(wall, 2),
                     "error_m": float(np.linalg.norm(end - ref))})
    for dt in [5e-3, 2.5e-3, 1e-3, 5e-4]:
        wall, end = _timed(_run_rk4, dt, 3)
        rows.append({"method": "rk4", "dt_s": dt, "wall_ms": round(wall, 2),
                     "error_m": float(np.linalg.norm(end - ref))})
    print(f"{'method':8} {'dt [s]':>9} {'wall [ms]':>10} {'error [m]':>11}   (manoeuvre {accelerate_then_turn()[-1].t1_s:.2f} s)")
    for r in rows:
        print(f"{r['method']:8} {r['dt_s']:9.0e} {r['wall_ms']:10.1f} {r['error_m']:11.2e}")
    euler_5e4 = next(r for r in rows if r["method"] == "euler" and r["dt_s"] == 5e-4)
    best = min((r for r in rows if r["method"] == "rk4" and r["error_m"] <= 1e-6), key=lambda r: r["wall_ms"],
               default=None)
    out = {"integrator": rows, "integrator_reference": "scipy solve_ivp DOP853 rtol=atol=1e-12",
           "thesis_table_4_1_ms": {"5e-6": 3150, "1e-5": 1564, "5e-5": 308, "1e-4": 146, "5e-4": 28,
                                   "1e-3": 14, "5e-3": 3}}
    if best:
        ratio = euler_5e4["wall_ms"] / best["wall_ms"]
        print(f"RK4 at dt={best['dt_s']:.0e} s reaches {best['error_m']:.1e} m in {best['wall_ms']:.1f} ms: "
              f"{ratio:.1f}x cheaper than Euler at 5e-4 s ({euler_5e4['error_m']:.1e} m)")
        out["rk4_vs_euler5e-4_speed_ratio"] = round(ratio, 2)
    return out


def physics_section(quick: bool) -> dict:
    sim_s = 2.0 if quick else 5.0
    dt = 0.004
    out = {}
    print(f"{'vehicles':>8} {'RTF':>8}   (plant + attitude loop, dt = {dt} s)")
    gains = AttitudeGains()
    for n in (1, 4, 10, 25):
        pos = np.stack([np.zeros(n), 3.0 * np.arange(n), -5.0 * np.ones(n)], axis=1)
        plant = Plant(P, Plant.at_rest(pos))
        R_des = np.repeat(np.eye(3)[None], n, axis=0)
        zeros = np.zeros((n, 3))
        use_rates = np.zeros(n, bool)
        thrust = np.full(n, P.hover_thrust_fraction)
        steps = round(sim_s / dt)
        t0 = time.perf_counter()
        for _ in range(steps):
            X = plant.X
            M = attitude_control(quat_to_rotmat_batch(X[:, 6:10]), X[:, 10:13], R_des, zeros, use_rates,
                                 plant.inertia, gains)
            plant.step(dt, thrust, M)
        rtf = sim_s / (time.perf_counter() - t0)
        out[str(n)] = round(rtf, 2)
        print(f"{n:8d} {rtf:8.1f}")
    return {"physics_rtf": out}


def _airborne_sim(n: int, speedup: float):
    from .runner import Runner, SimConfig, Simulation
    from .world import World

    sinks = []
    for _ in range(100):  # a block of n free ports with a bound (never read) socket on each
        s0 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s0.bind(("127.0.0.1", 0))
        base = s0.getsockname()[1]
        sinks = [s0]
        try:
            for i in range(1, n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", base + i))
                sinks.append(s)
            break
        except OSError:
            for s in sinks:
                s.close()
    sim = Simulation(World.default(n), SimConfig(port_base=base, speedup=speedup, home_delay_s=0.1))
    for _ in range(50):
        sim.step()
    for v in sim.vehicles:
        assert v.stack.request_arm(True, False, sim.t_s).name == "ACCEPTED"
        v.stack.request_takeoff(3.0, v.telemetry.pos_ned_m, 0.0, sim.t_s)
    while any(v.stack.mode.name != "LOITER" for v in sim.vehicles) and sim.t_s < 15:
        sim.step()
    return sim, Runner(sim), sinks


def sitl_section(quick: bool) -> dict:
    run_s = 4.0 if quick else 10.0
    rtf, cpu = {}, {}
    print(f"{'vehicles':>8} {'max RTF':>8} {'CPU at 1x':>10} {'msgs/s/vehicle':>15}")
    for n in (1, 4, 10):
        sim, runner, sinks = _airborne_sim(n, speedup=1000.0)
        try:
            sent0 = sum(link.sent for v in sim.vehicles for link in v.links)
            sim.cfg.__dict__  # noqa: B018 (frozen config; a new runner per measurement below)
            from dataclasses import replace
            sim.cfg = replace(sim.cfg, duration_s=sim.t_s + run_s * 4)
            st = runner.run()
            rtf[str(n)] = round(st.real_time_factor, 2)
            sim.cfg = replace(sim.cfg, speedup=1.0, duration_s=sim.t_s + run_s)
            runner2 = type(runner)(sim)
            sent1 = sum(link.sent for v in sim.vehicles for link in v.links)
            st2 = runner2.run()
            sent2 = sum(link.sent for v in sim.vehicles for link in v.links)
            cpu[str(n)] = round(st2.cpu_fraction, 3)
            rate = (sent2 - sent1) / st2.sim_s / n
            print(f"{n:8d} {st.real_time_factor:8.1f} {100 * st2.cpu_fraction:9.1f}% {rate:15.0f}")
            assert all(v.stack.mode.name == "LOITER" for v in sim.vehicles)
            del sent0
        finally:
            sim.close()
            for s in sinks:
                s.close()
    return {"sitl_rtf": rtf, "sitl_cpu_fraction": cpu}


SECTIONS = {"integrator": integrator_section, "physics": physics_section, "sitl": sitl_section}
