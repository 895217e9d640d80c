"""Delay-aware state estimator: per axis the servo (angle, rate) and the base disturbance (d, ḋ),
from delayed AHRS angles and gyro rates with the servo command as a known input.

Model per axis: θ̈_s = ωn²(u − θ_s) − 2ζωn θ̇_s (the servo), d̈ = w (the base, a double integrator
driven by acceleration noise of density `disturbance_accel`), measured y = [θ_s + d, θ̇_s + ḋ]
delayed by N = round(delay/T) ticks. Gains come from `gspd.design.delay_filter` (the delay-augmented
Kalman filter, or the H∞ filter at κ·γ_min), computed at start-up from numpy/scipy only. A
measurement that is non-finite or physically impossible is never fed to the filter: the filter then
predicts only, and the rejection is counted.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..config import AXES, Config
from ..delays import loop_delay
from ..design.delay_filter import TargetModel, hinf_delay_filter

MAX_RATE = math.radians(2000.0) * 1.25  # beyond the widest gyro range (±2000 °/s): impossible


def in_range(angles, rates) -> bool:
    """Finite Euler angles within ±π and rates within the widest gyro range."""
    for i in range(3):
        a, r = angles[i], rates[i]
        if not (math.isfinite(a) and math.isfinite(r)) or abs(a) > math.pi * 1.0001 or abs(r) > MAX_RATE:
            return False
    return True


def angle_gap(a: float, b: float) -> float:
    """|a − b| on the circle (yaw crosses ±π without a jump)."""
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def axis_model(natural_freq_hz: float, damping: float) -> TargetModel:
    wn = 2 * math.pi * natural_freq_hz
    A = np.array([[0, 1, 0, 0], [-wn * wn, -2 * damping * wn, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]], dtype=float)
    return TargetModel(A, np.array([[0.0], [0.0], [0.0], [1.0]]), np.array([[1.0, 0, 1, 0], [0, 1.0, 0, 1]]),
                       np.array([[0.0], [wn * wn], [0.0], [0.0]]))


@functools.lru_cache(maxsize=64)
def _axis_filter(delay: float, rho: tuple[float, float], dt: float, natural_freq_hz: float, damping: float, kappa: float):
    """One axis's gains (kappa = inf: the Kalman filter), computed once per set of parameters: the
    Riccati recursions are most of a pipeline's start-up, and a campaign builds one per run. The
    DelayFilter is read, never written."""
    kw = {"gamma": math.inf} if math.isinf(kappa) else {"kappa": kappa}
    return hinf_delay_filter(delay, rho, dt, axis_model(natural_freq_hz, damping), estimate="state", **kw)


@dataclass
class EstimatorStats:
    updates: int = 0
    rejected: int = 0  # samples not finite, out of range, or jumping impossibly
    predictions: int = 0  # ticks with no usable sample


def axis_start(xi: np.ndarray, angle: float, rate: float, servo: float = 0.0) -> None:
    """One axis's filter state (in place) started from a measurement: the servo at rest where it
    was commanded, the rest of the angle read as base attitude, the delay line full of the sample
    (the whole-loop model starts the same way: gspd.design.wholeloop.response)."""
    xi[:] = 0.0
    xi[0] = servo
    xi[2] = angle - servo
    xi[3] = rate
    xi[4::2] = angle
    xi[5::2] = rate


class Estimator:
    """All three axes; `x` holds [θ_s, ω_s, d, ḋ] per axis after each `step` (rad, rad/s)."""

    def __init__(self, cfg: Config):
        e = cfg["estimator"]
        dt = 1.0 / cfg["loop"]["rate_hz"]
        delay = e["delay_s"] or loop_delay(cfg).transport
        delay = max(delay, dt)  # at least one sample: the frame read this tick was sampled before it
        # Scale to the noise-to-disturbance ratio the filter is normalized by (seed000.md §5.1).
        q = e["disturbance_accel"]
        rho = [e["angle_noise"] / q, e["gyro_noise"] / q]
        kappa = math.inf if e["kind"] == "kalman" else e["kappa"]
        blocks = [_axis_filter(delay, tuple(rho), dt, cfg["servos"][a]["natural_freq_hz"], cfg["servos"][a]["damping"], kappa)
                  for a in AXES]
        # The disturbance enters scaled by q: Riccati gains are scale-free, the known input is not.
        self.filters = blocks
        self.F = scipy.linalg.block_diag(*[f.F for f in blocks])
        self.Fu = scipy.linalg.block_diag(*[f.Fu for f in blocks])
        self.H = scipy.linalg.block_diag(*[f.H for f in blocks])
        self.K = scipy.linalg.block_diag(*[f.K for f in blocks])
        self.L = scipy.linalg.block_diag(*[f.L for f in blocks])
        self.M = scipy.linalg.block_diag(*[f.M for f in blocks])
        self.N = blocks[0].N
        self.gamma = [f.gamma for f in blocks]
        self.max_jump = math.radians(e["max_jump_deg"])
        self.xi = np.zeros(self.F.shape[0])  # augmented state
        self.x = np.zeros(12)
        self.y = np.zeros(6)  # [angle, rate] per axis, interleaved as the blocks expect
        self._innov = np.zeros(6)
        self.stats = EstimatorStats()
        self.ready = False
        self.used = False

    def reset(self, angles, rates, servo=(0.0, 0.0, 0.0)) -> None:
        """Start from a measurement: the servo at rest where it was commanded, the rest of the angle
        read as base attitude."""
        n = self.filters[0].F.shape[0]
        for i in range(3):
            axis_start(self.xi[i * n:(i + 1) * n], angles[i], rates[i], servo[i])
        self.x[:] = self.L @ self.xi
        self.ready = True

    def plausible(self, angles, rates) -> bool:
        """In range, and within `max_jump_deg` of the estimate."""
        if not in_range(angles, rates):
            return False
        if self.ready:
            for i in range(3):
                if angle_gap(angles[i], self.x[4 * i] + self.x[4 * i + 2]) > self.max_jump:
                    return False
        return True

    def predicted(self) -> np.ndarray:
        """x̂(k+1|k): the next tick's state from everything up to this tick's command (no new frame)."""
        return self.L @ self.xi

    def step(self, angles, rates, u, fresh: bool) -> np.ndarray:
        """One tick: `angles`/`rates` the newest sample (used when `fresh` and plausible), `u` the
        servo commands sent this tick (rad). Returns x = [θ_s, ω_s, d, ḋ] × 3."""
        use = fresh and self.plausible(angles, rates)
        self.used = use
        if fresh and not use:
            self.stats.rejected += 1
        if use and not self.ready:
            self.reset(angles, rates, u)
        y = self.y
        if use:
            for i in range(3):
                y[2 * i], y[2 * i + 1] = angles[i], rates[i]
            np.subtract(y, self.H @ self.xi, out=self._innov)
            self.x[:] = self.L @ self.xi + self.M @ self._innov
            self.xi[:] = self.F @ self.xi + self.Fu @ u + self.K @ self._innov
            self.stats.updates += 1
        else:
            self.x[:] = self.L @ self.xi
            self.xi[:] = self.F @ self.xi + self.Fu @ u
            self.stats.predictions += 1
        return self.x
