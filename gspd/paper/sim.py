"""Closed-loop simulation of the paper's gyro platform (eqs. 2–16) in simulated time.

The true plant is gyro_gsp (three channels coupled through the outputs, no leak), discretized
exactly (zero-order hold) at the controller rate; the known disturbance torque and the reference are
sampled per tick, the AHRS noise is one seeded realization shared by every controller. A command
computed from the sample at tick k acts over [k, k+1).

Controllers see what the rig's see: measured angles and rates, never the plant's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from ..model import GyroParams, gyro_gsp
from .model import MNM


@dataclass
class Signals:
    """A run's inputs: the reference (rad, rad/s), the disturbance torque (N·m), the noise."""

    t: np.ndarray
    r: np.ndarray  # (n, 3)
    rdot: np.ndarray
    Td: np.ndarray  # (n, 3)
    noise: np.ndarray  # (n, 6): angle, rate


def _raised_cosine(t: np.ndarray, at: float, length: float) -> tuple[np.ndarray, np.ndarray]:
    x = np.clip((t - at) / length, 0.0, 1.0)
    inside = (t > at) & (t < at + length)
    return 0.5 * (1 - np.cos(math.pi * x)), np.where(inside, 0.5 * math.pi / length * np.sin(math.pi * x), 0.0)


def signals(case: dict, *, disturbance: bool = True) -> Signals:
    run = case["run"]
    dt = 1.0 / run["rate_hz"]
    t = np.arange(int(round(run["duration_s"] / dt))) * dt
    r, rdot, Td = (np.zeros((len(t), 3)) for _ in range(3))
    for i, c in enumerate(("x", "y", "z")):
        tr = case["trajectory"][c]
        s, sd = _raised_cosine(t, tr["step_at_s"], tr["step_len_s"])
        w = 2 * math.pi * tr["sine_hz"]
        a = math.radians(tr["sine_deg"])
        r[:, i] = math.radians(tr["step_deg"]) * s + a * np.sin(w * t)
        rdot[:, i] = math.radians(tr["step_deg"]) * sd + a * w * np.cos(w * t)
        if disturbance:
            dd, dc = case["disturbance"], case["disturbance"][c]
            pulse = (t >= dd["pulse_at_s"]) & (t < dd["pulse_at_s"] + dd["pulse_len_s"])
            Td[:, i] = MNM * (dc["sine_mNm"] * np.sin(2 * math.pi * dc["sine_hz"] * t) + dc["pulse_mNm"] * pulse)
    rng = np.random.default_rng(run["seed"])
    noise = rng.standard_normal((len(t), 6)) * np.repeat([math.radians(run["noise_deg"]), math.radians(run["gyro_noise_dps"])], 3)
    return Signals(t, r, rdot, Td, noise)


@dataclass
class DiscretePlant:
    A: np.ndarray
    Bu: np.ndarray  # per N·m of precession torque
    Bd: np.ndarray  # per N·m of disturbance torque
    C: np.ndarray  # (6, 12): s, ṡ
    dt: float


def discrete_plant(p: GyroParams, dt: float) -> DiscretePlant:
    Gd = control.c2d(gyro_gsp(p), dt, "zoh")
    B = np.asarray(Gd.B)
    return DiscretePlant(np.asarray(Gd.A), B[:, :3], B[:, 3:], np.asarray(Gd.C), dt)


@dataclass
class Run:
    name: str
    t: np.ndarray
    s: np.ndarray  # true outputs, rad
    r: np.ndarray
    U: np.ndarray  # applied control moment, N·m
    settle_s: float

    def _after(self, x: np.ndarray) -> np.ndarray:
        return x[self.t >= self.settle_s]

    @property
    def effort_rms_mNm(self) -> float:
        """Control-moment RMS over the three channels (Table 1's metric), mN·m."""
        return float(np.sqrt(np.mean(self._after(self.U) ** 2)) / MNM)

    @property
    def effort_rate_rms(self) -> float:
        """RMS of the control moment's rate, mN·m/s."""
        dU = np.diff(self.U, axis=0) / (self.t[1] - self.t[0])
        return float(np.sqrt(np.mean(dU[self.t[1:] >= self.settle_s] ** 2)) / MNM)

    @property
    def tracking_rms_deg(self) -> float:
        return float(np.degrees(np.sqrt(np.mean(self._after(self.s - self.r) ** 2))))

    @property
    def tracking_max_deg(self) -> float:
        return float(np.degrees(np.max(np.abs(self._after(self.s - self.r)))))

    def metrics(self) -> dict:
        return {"effort_rms_mNm": self.effort_rms_mNm, "effort_rate_rms_mNm_s": self.effort_rate_rms,
                "tracking_rms_deg": self.tracking_rms_deg, "tracking_max_deg": self.tracking_max_deg,
                "finite": bool(np.all(np.isfinite(self.s)))}


def simulate(name: str, plant: DiscretePlant, sig: Signals, controller, *, limit: float, settle_s: float) -> Run:
    """Close `controller` (reset(), step(k, y, r, ṙ, saturated) → U in N·m) around the plant."""
    n = len(sig.t)
    x = np.zeros(plant.A.shape[0])
    S, U = np.zeros((n, 3)), np.zeros((n, 3))
    sat = np.zeros(3)
    controller.reset()
    for k in range(n):
        y = plant.C @ x
        S[k] = y[:3]
        u = controller.step(k, y + sig.noise[k], sig.r[k], sig.rdot[k], sat)
        U[k] = np.clip(u, -limit, limit)
        sat = np.sign(u - U[k])
        x = plant.A @ x + plant.Bu @ U[k] + plant.Bd @ sig.Td[k]
        if not np.all(np.abs(x) < 1e6):  # diverged: the rest of the run is lost, say so in the metrics
            S[k:] = np.nan
            break
    return Run(name, sig.t, S, sig.r, U, settle_s)
