"""Delay-aware state estimator: per axis the servo (angle, rate) and the base disturbance (d, ḋ),
from delayed AHRS angles and gyro rates with the servo command as a known input.

Model per axis: θ̈_s = ωn²(u − θ_s) − 2ζωn θ̇_s (the servo), d̈ = w (the base, a double integrator
driven by acceleration noise of density `disturbance_accel`), measured y = [θ_s + d, θ̇_s + ḋ]
delayed by N = round(delay/T) ticks. Where the config names the base's sway frequency on an axis
(`estimator.sway_<axis>_hz`: a vehicle's or a ship's dominant mode), the base is d + h with h a
resonator at that frequency, ḧ = −ω0² h + w_h (w_h `sway_noise` times the base's density): the
estimator then carries the sway's internal model, and the MPC predicts it over its horizon as the
oscillation it is (`sway`, the [h, ḣ] part of d, ḋ), not as a ramp. Gains come from `gspd.design.delay_filter` (the delay-augmented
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
    """Finite Euler angles, pitch and roll within ±π (yaw is continuous: gspd.control.euler.ContinuousYaw),
    and rates within the widest gyro range."""
    for i in range(3):
        a, r = angles[i], rates[i]
        if not (math.isfinite(a) and math.isfinite(r)) or (i != 1 and abs(a) > math.pi * 1.0001) or abs(r) > MAX_RATE:
            return False
    return True


def angle_gap(a: float, b: float) -> float:
    """|a − b| on the circle (yaw crosses ±π without a jump)."""
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def axis_model(natural_freq_hz: float, damping: float, sway_hz: float = 0.0, sway_noise: float = 0.0) -> TargetModel:
    """[θ_s, ω_s, d, ḋ], and with `sway_hz` > 0 the resonator [h, ḣ] after them (the base is d + h)."""
    wn = 2 * math.pi * natural_freq_hz
    n = 6 if sway_hz > 0 else 4
    A, B, C, Bu = np.zeros((n, n)), np.zeros((n, n // 2 - 1)), np.zeros((2, n)), np.zeros((n, 1))
    A[0, 1], A[1, 0], A[1, 1], A[2, 3] = 1.0, -wn * wn, -2 * damping * wn, 1.0
    B[3, 0] = 1.0
    C[0, 0::2] = C[1, 1::2] = 1.0  # angle θ_s + d (+ h), rate ω_s + ḋ (+ ḣ)
    Bu[1, 0] = wn * wn
    if n == 6:
        w0 = 2 * math.pi * sway_hz
        A[4, 5], A[5, 4] = 1.0, -w0 * w0
        B[5, 1] = sway_noise
    return TargetModel(A, B, C, Bu)


@functools.lru_cache(maxsize=64)
def _axis_filter(delay: float, rho: tuple[float, float], dt: float, natural_freq_hz: float, damping: float, kappa: float,
                 sway_hz: float = 0.0, sway_noise: float = 0.0):
    """One axis's gains (kappa = inf: the Kalman filter), computed once per set of parameters: the
    Riccati recursions are most of a pipeline's start-up, and a campaign builds one per run. The
    DelayFilter is read, never written."""
    kw = {"gamma": math.inf} if math.isinf(kappa) else {"kappa": kappa}
    return hinf_delay_filter(delay, rho, dt, axis_model(natural_freq_hz, damping, sway_hz, sway_noise), estimate="state", **kw)


def sway_hz(cfg: Config) -> tuple[float, float, float]:
    """The base's sway frequency per axis the estimator models (Hz; 0: none)."""
    e = cfg["estimator"]
    return tuple(e[f"sway_{a}_hz"] for a in AXES)


def axis_filter(cfg: Config, i: int):
    """Axis `i`'s DelayFilter from the config (the estimator's and the whole-loop model's one source)."""
    e, a = cfg["estimator"], AXES[i]
    dt = 1.0 / cfg["loop"]["rate_hz"]
    delay = max(e["delay_s"] or loop_delay(cfg).transport, dt)  # at least one sample: the frame read this tick was sampled before it
    # Scale to the noise-to-disturbance ratio the filter is normalized by (gspd.design.delay_filter).
    q = e["disturbance_accel"]
    rho = (e["angle_noise"] / q, e["gyro_noise"] / q)
    kappa = math.inf if e["kind"] == "kalman" else e["kappa"]
    f = sway_hz(cfg)[i]
    return _axis_filter(delay, rho, dt, cfg["servos"][a]["natural_freq_hz"], cfg["servos"][a]["damping"], kappa,
                        f, e["sway_noise"] if f > 0 else 0.0)


@dataclass
class EstimatorStats:
    updates: int = 0
    rejected: int = 0  # samples not finite, out of range, or jumping impossibly
    predictions: int = 0  # ticks with no usable sample
    resyncs: int = 0  # restarts from the sample after every sample for RESYNC_S disagreed with the estimate


def axis_start(xi: np.ndarray, angle: float, rate: float, servo: float = 0.0, n: int = 4) -> None:
    """One axis's filter state (in place; `n` model states before the delay line) started from a
    measurement: the servo at rest where it was commanded, the rest of the angle read as base
    attitude (none of it as sway), the base's rate ḋ at zero, the delay line full of the sample (the
    whole-loop model starts the same way: gspd.design.wholeloop.response).

    ḋ is the slow drift the base model tracks (a double integrator on a small acceleration density),
    not the rate the gyro reads this instant: on a swaying base that is the sway's (20 °/s at the
    compare scenario's start), and started there the filter carried it as a ramp for about 2 s
    (ID-MPC/H2-H∞ on the compare scenario: 0.91° RMS from 1 s to 3 s against 0.69° after; from zero,
    0.64°). A base that does turn steadily is learnt in about 2 s (7.5 °/s of yaw: 0.5° of error
    at 1 s, within 0.1° from 2.2 s on; the PID lags it by 0.3°). With a sway modelled, zero too (the
    rate given to ḣ instead, 0.66° from 1 s to 10 s against 0.61°): docs/control.md § The start on
    a swaying base."""
    xi[:] = 0.0
    xi[0] = servo
    xi[2] = angle - servo
    xi[n::2] = angle
    xi[n + 1::2] = rate


RESYNC_S = 0.1  # every sample this long more than estimator.max_jump_deg from the estimate: restart from the sample


class Estimator:
    """All three axes; `x` holds [θ_s, ω_s, d, ḋ] per axis after each `step` (rad, rad/s)."""

    def __init__(self, cfg: Config):
        e = cfg["estimator"]
        blocks = [axis_filter(cfg, i) for i in range(3)]
        # The disturbance enters scaled by q: Riccati gains are scale-free, the known input is not.
        self.filters = blocks
        self.F = scipy.linalg.block_diag(*[f.F for f in blocks])
        self.Fu = scipy.linalg.block_diag(*[f.Fu for f in blocks])
        self.H = scipy.linalg.block_diag(*[f.H for f in blocks])
        self.K = scipy.linalg.block_diag(*[f.K for f in blocks])
        # x = [θ_s, ω_s, d, ḋ] per axis with d the whole base (d + h where a sway is modelled); sway = [h, ḣ].
        total, part = [], []
        for f in blocks:
            n = f.L.shape[0]
            T, S = np.zeros((4, n)), np.zeros((2, n))
            T[:, :4] = np.eye(4)
            if n == 6:
                T[2, 4] = T[3, 5] = 1.0
                S[:, 4:] = np.eye(2)
            total.append(T)
            part.append(S)
        T, S = scipy.linalg.block_diag(*total), scipy.linalg.block_diag(*part)
        L = scipy.linalg.block_diag(*[f.L for f in blocks])
        M = scipy.linalg.block_diag(*[f.M for f in blocks])
        self.L, self.M = T @ L, T @ M
        self.has_sway = any(f.L.shape[0] == 6 for f in blocks)
        self.Ls, self.Ms = S @ L, S @ M
        self.sway = np.zeros((3, 2))  # [h, ḣ] per axis after each `step` (zero on an axis without one)
        self._sway = self.sway.reshape(6)
        self._starts = np.cumsum([0] + [f.F.shape[0] for f in blocks])
        self.N = blocks[0].N
        self.gamma = [f.gamma for f in blocks]
        self.max_jump = math.radians(e["max_jump_deg"])
        self._resync_after = max(1, int(math.ceil(RESYNC_S * cfg["loop"]["rate_hz"])))
        self._disagreed = 0  # consecutive fresh, sound samples more than max_jump from the estimate
        self.resync_gap = [0.0, 0.0, 0.0]  # per axis, how far the sample was from the estimate at the last resync (rad)
        self.resynced = False  # the last step restarted the estimate from its sample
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
        for i, f in enumerate(self.filters):
            axis_start(self.xi[self._starts[i]:self._starts[i + 1]], angles[i], rates[i], servo[i], f.L.shape[0])
        self.x[:] = self.L @ self.xi
        self.sway[:] = 0.0
        self.ready = True

    def take_state(self, other: "Estimator") -> bool:
        """Continue from `other`'s estimate, an estimator of the same delay with another sway model:
        per axis the servo, the base and the delay line carry over, the sway's states where both
        model one (else they start at zero, the base carrying all of it). False, and nothing taken,
        when the delays differ or `other` has no estimate yet."""
        if other.N != self.N or not other.ready:
            return False
        for i, f in enumerate(self.filters):
            n, m = f.L.shape[0], other.filters[i].L.shape[0]
            new, old = self.xi[self._starts[i]:self._starts[i + 1]], other.xi[other._starts[i]:other._starts[i + 1]]
            if len(new) - n != len(old) - m:
                return False
        for i, f in enumerate(self.filters):
            n, m = f.L.shape[0], other.filters[i].L.shape[0]
            new, old = self.xi[self._starts[i]:self._starts[i + 1]], other.xi[other._starts[i]:other._starts[i + 1]]
            new[:] = 0.0
            new[:4] = old[:4]
            if n == 6 and m == 6:
                new[4:6] = old[4:6]
            elif m == 6:  # the sway folded into the base it is a part of
                new[2:4] += old[4:6]
            new[n:] = old[m:]
        self.x[:] = self.L @ self.xi
        self._sway[:] = self.Ls @ self.xi
        self.ready = True
        return True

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

    def predicted_sway(self) -> np.ndarray:
        """[h, ḣ] per axis (3, 2) of `predicted`."""
        return (self.Ls @ self.xi).reshape(3, 2)

    def step(self, angles, rates, u, fresh: bool) -> np.ndarray:
        """One tick: `angles`/`rates` the newest sample (used when `fresh` and plausible), `u` the
        servo commands sent this tick (rad). Returns x = [θ_s, ω_s, d, ḋ] × 3."""
        use = fresh and self.plausible(angles, rates)
        self.resynced = False
        if fresh and not use:
            self.stats.rejected += 1
            # A sample sound in itself that disagrees with the estimate, again and again: the estimate
            # is what went wrong (a servo that did not move as commanded: its supply off, jammed), not
            # the sensor, whose jumps the daemon's frame guard judges against the frames before. Left
            # to predict alone, the estimate would never come back within max_jump of the samples.
            self._disagreed = self._disagreed + 1 if in_range(angles, rates) else 0
            if self._disagreed >= self._resync_after:
                self.resync_gap = [angle_gap(angles[i], self.x[4 * i] + self.x[4 * i + 2]) for i in range(3)]
                self.reset(angles, rates, u)
                self.stats.resyncs += 1
                self.resynced = use = True
        if use:
            self._disagreed = 0
        self.used = use
        if use and not self.ready:
            self.reset(angles, rates, u)
        y = self.y
        if use:
            for i in range(3):
                y[2 * i], y[2 * i + 1] = angles[i], rates[i]
            np.subtract(y, self.H @ self.xi, out=self._innov)
            self.x[:] = self.L @ self.xi + self.M @ self._innov
            if self.has_sway:
                self._sway[:] = self.Ls @ self.xi + self.Ms @ self._innov
            self.xi[:] = self.F @ self.xi + self.Fu @ u + self.K @ self._innov
            self.stats.updates += 1
        else:
            self.x[:] = self.L @ self.xi
            if self.has_sway:
                self._sway[:] = self.Ls @ self.xi
            self.xi[:] = self.F @ self.xi + self.Fu @ u
            self.stats.predictions += 1
        return self.x
