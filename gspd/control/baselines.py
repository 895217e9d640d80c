"""Baselines: the NLPID of seed 003 eqs. (26)–(28) and a classic per-axis PID (what gimbal boards run).

Both command the servo angle u = −(k_p·e + k_i·ξ + k_d·ė_f) per axis against the reference, with
ė low-pass filtered and a clamping anti-windup on ξ; the NLPID scales the three terms by the
nonlinear weights t1, t2, t3 (shaping.py).
"""

from __future__ import annotations

import math

import numpy as np

from ..config import Config
from . import shaping


class PID:
    def __init__(self, cfg: Config, nonlinear: bool = False, gains: tuple[float, float, float] | None = None):
        """`gains` (kp, ki, kd): other than [pid]'s (the loop guard's fallback has its own)."""
        p = cfg["pid"]
        self.kp, self.ki, self.kd = gains if gains is not None else (p["kp"], p["ki"], p["kd"])
        self.dt = 1.0 / cfg["loop"]["rate_hz"]
        self.a = math.exp(-2 * math.pi * p["d_filter_hz"] * self.dt)
        self.nonlinear = nonlinear
        self.shaping = cfg["shaping"]
        self.xi = np.zeros(3)
        self.edot = np.zeros(3)
        self.u = np.zeros(3)

    def reset(self, u_now=None) -> None:
        """Bumpless start: the integral takes over the present command."""
        self.edot[:] = 0.0
        u0 = np.zeros(3) if u_now is None else np.asarray(u_now, dtype=float)
        self.xi[:] = -u0 / self.ki if self.ki else 0.0

    def step(self, e: np.ndarray, rate_err: np.ndarray, saturated: np.ndarray) -> np.ndarray:
        self.edot[:] = self.a * self.edot + (1 - self.a) * rate_err
        for i in range(3):
            t1 = t2 = t3 = 1.0
            if self.nonlinear:
                t1, t2, t3 = shaping.weights(e[i], self.edot[i], self.shaping)
            if not (saturated[i] and saturated[i] * e[i] < 0):
                self.xi[i] += self.dt * e[i] * t3
            self.u[i] = -(t1 * self.kp * e[i] + self.ki * self.xi[i] + t2 * self.kd * self.edot[i])
        return self.u
