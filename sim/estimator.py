"""Estimator error and local-origin offsets (pure code): what makes reported state differ from the truth.

A real autopilot reports its EKF's estimate, not the truth. :class:`EstimatorError` models the
difference for one vehicle as a first-order Gauss-Markov (exponentially correlated) bias plus white
noise, on position and on velocity, vertical worse than horizontal. The REPORTED state is
``truth + error``; the flight stack controls on it (as a real one does) and the ground truth
(``--truth``) stays the true state. :func:`origin_offset_ned_m` draws the PX4 EKF origin's offset from
the vehicle's start. Both are seeded per vehicle and independent between vehicles; magnitudes and the
measurements they are sized on are in docs/SIMULATOR.md.

Usage::

    err = EstimatorError(EstimatorErrorConfig(), seed=(run_seed, vehicle_index))
    pos_err_m, vel_err_mps = err.step(dt_s)      # once per physics step
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: the defaults of ``python -m sim --estimator-error`` / ``--origin-offset``; flip to True once the
#: companion copes with estimation error and per-vehicle local origins
ESTIMATOR_ERROR_DEFAULT_ON = False
ORIGIN_OFFSET_DEFAULT_ON = False


@dataclass(frozen=True)
class EstimatorErrorConfig:
    """Standard deviations (stationary) and correlation times of the error terms.

    The defaults give a position error of about 0.37 m RMS in 3D (horizontal 0.15 m per axis, vertical
    0.30 m), rarely above 1 m, wandering over tens of seconds: the size PX4 SIH showed against its
    ground truth (0.25-0.43 m RMS, up to about 1 m, mostly vertical).
    """

    pos_bias_std_h_m: float = 0.15
    pos_bias_std_v_m: float = 0.30
    pos_bias_tau_s: float = 30.0
    pos_noise_std_h_m: float = 0.02
    pos_noise_std_v_m: float = 0.04
    vel_bias_std_h_mps: float = 0.04
    vel_bias_std_v_mps: float = 0.06
    vel_bias_tau_s: float = 5.0
    vel_noise_std_h_mps: float = 0.02
    vel_noise_std_v_mps: float = 0.03

    def __post_init__(self):
        for name, v in self.__dict__.items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"estimator error {name}: must be a finite number >= 0, got {v}")
        if self.pos_bias_tau_s <= 0 or self.vel_bias_tau_s <= 0:
            raise ValueError("estimator error time constants must be > 0")

    @property
    def pos_rms_3d_m(self) -> float:
        """Expected RMS of the 3D position error (bias and noise together)."""
        return math.sqrt(2 * self.pos_bias_std_h_m ** 2 + self.pos_bias_std_v_m ** 2
                         + 2 * self.pos_noise_std_h_m ** 2 + self.pos_noise_std_v_m ** 2)


class EstimatorError:
    """One vehicle's estimation error; :meth:`step` advances it by ``dt_s`` and returns it."""

    def __init__(self, cfg: EstimatorErrorConfig, seed):
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.pos_bias_std = np.array([cfg.pos_bias_std_h_m, cfg.pos_bias_std_h_m, cfg.pos_bias_std_v_m])
        self.vel_bias_std = np.array([cfg.vel_bias_std_h_mps, cfg.vel_bias_std_h_mps, cfg.vel_bias_std_v_mps])
        self.pos_noise_std = np.array([cfg.pos_noise_std_h_m, cfg.pos_noise_std_h_m, cfg.pos_noise_std_v_m])
        self.vel_noise_std = np.array([cfg.vel_noise_std_h_mps, cfg.vel_noise_std_h_mps, cfg.vel_noise_std_v_mps])
        # start in the stationary distribution
        self.pos_bias_m = self.pos_bias_std * self.rng.standard_normal(3)
        self.vel_bias_mps = self.vel_bias_std * self.rng.standard_normal(3)
        self._dt = None

    def step(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance the biases by ``dt_s``; return ``(pos_error_ned_m, vel_error_ned_mps)`` for this step."""
        if dt_s != self._dt:
            self._dt = dt_s
            self._ap = math.exp(-dt_s / self.cfg.pos_bias_tau_s)
            self._av = math.exp(-dt_s / self.cfg.vel_bias_tau_s)
            self._sp = self.pos_bias_std * math.sqrt(1 - self._ap ** 2)
            self._sv = self.vel_bias_std * math.sqrt(1 - self._av ** 2)
        z = self.rng.standard_normal(12)
        self.pos_bias_m = self._ap * self.pos_bias_m + self._sp * z[0:3]
        self.vel_bias_mps = self._av * self.vel_bias_mps + self._sv * z[3:6]
        return self.pos_bias_m + self.pos_noise_std * z[6:9], self.vel_bias_mps + self.vel_noise_std * z[9:12]


#: PX4 EKF origin offsets seen on the ground: 0.07-0.75 m, mostly vertical
ORIGIN_OFFSET_MIN_M, ORIGIN_OFFSET_MAX_M = 0.07, 0.75


def origin_offset_ned_m(seed) -> np.ndarray:
    """A PX4-like EKF origin offset (origin minus start, NED metres), mostly vertical, 0.07-0.75 m long."""
    rng = np.random.default_rng(seed)
    vertical = rng.choice([-1.0, 1.0]) * rng.uniform(0.06, 0.70)
    off = np.array([rng.normal(0.0, 0.08), rng.normal(0.0, 0.08), vertical])
    n = float(np.linalg.norm(off))
    return off * (np.clip(n, ORIGIN_OFFSET_MIN_M, ORIGIN_OFFSET_MAX_M) / n)
