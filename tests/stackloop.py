"""The rig the flight-stack tests share: one emulated flight stack (``sim.flightstack`` / ``sim.arducopter``),
the simulator's inner attitude loop and the plant, stepped together in sim time, without sockets."""
from __future__ import annotations

import numpy as np

from sim.autopilot import attitude_control
from sim.physics import Plant, quat_to_rotmat_batch

DT = 0.004


class StackLoop:
    """``fs`` (a flight stack) flying a ``Plant`` of ``params`` from ``start`` with the attitude ``gains``."""

    def __init__(self, fs, params, gains, start=(0.0, 0.0, 0.0), dt: float = DT):
        self.fs, self.P, self.gains, self.dt = fs, params, gains, dt
        self.plant = Plant(params, Plant.at_rest([start]))
        self.t = 0.0

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            X = self.plant.X
            c = self.fs.update(self.t, self.dt, X[0, 0:3], X[0, 3:6], X[0, 6:10], bool(self.plant.on_ground[0]))
            R = quat_to_rotmat_batch(X[:, 6:10])
            M = attitude_control(R, X[:, 10:13], c.R_des[None], c.rates_des[None], np.array([c.use_rates]),
                                 self.plant.inertia, self.gains)
            if not self.fs.armed:
                M[:] = 0.0
            self.plant.step(self.dt, np.array([c.thrust]), M)
            self.t += self.dt

    def run_for(self, seconds: float, each=None) -> None:
        """Step for ``seconds``; ``each(self)`` before every step, if given."""
        for _ in range(round(seconds / self.dt)):
            if each:
                each(self)
            self.step()

    def run_until(self, cond, limit_s: float) -> bool:
        """Step until ``cond()`` or ``limit_s`` of sim time have passed; returns ``cond()``."""
        end = self.t + limit_s
        while not cond() and self.t < end:
            self.step()
        return cond()

    @property
    def pos(self) -> np.ndarray:
        return self.plant.X[0, 0:3].copy()

    @property
    def vel(self) -> np.ndarray:
        return self.plant.X[0, 3:6].copy()
