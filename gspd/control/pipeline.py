"""One tick of the controller: measurement guard → estimator → outer loop (every k-th tick) → inner
loop → limits → pulses. One call over preallocated arrays; the run path imports neither cvxpy nor
matplotlib.

Configurations (the paper's Table 1 plus the classic gimbal PID):
`nlpid`, `pid` (single loop), and `mpc/hinf`, `idmpc/hinf`, `mpc/mixed`, `idmpc/mixed` (double loop:
plain or ID-MPC outer loop, pure H∞ or mixed H2/H∞ inner loop from a designed artifact).
The double loop's command is U = U0 + v: U0 the MPC's first move, v the inner correction computed
on the deviation of the measured attitude from the MPC's predicted one (the paper's U = U0 − Uc,
with the sign folded into K).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..config import Config
from ..design.artifact import Artifact
from .baselines import PID
from .estimator import Estimator
from .inner import InnerLoop
from .limits import Limits
from .mpc import IDMPC

CONFIGURATIONS = ("nlpid", "pid", "mpc/hinf", "idmpc/hinf", "mpc/mixed", "idmpc/mixed")
STAGES = ("estimate", "outer", "inner", "limits", "total")

Reference = Callable[[float], tuple[np.ndarray, np.ndarray]]  # t -> (r (3), ṙ (3)), rad


class HoldZero:
    """Hold the platform level: r = 0."""

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(3), np.zeros(3)

    def horizon(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((3,) + np.shape(t)), np.zeros((3,) + np.shape(t))


hold_zero = HoldZero()


@dataclass
class TickStats:
    ticks: int = 0
    fresh: int = 0
    stale: int = 0
    stage_ns: dict = field(default_factory=lambda: {s: 0 for s in STAGES})  # last tick's stage times


class Pipeline:
    def __init__(self, cfg: Config, configuration: str, artifact: Artifact | None = None, reference: Reference = hold_zero,
                 profile: bool = False):
        if configuration not in CONFIGURATIONS:
            raise ValueError(f"configuration {configuration!r}: one of {', '.join(CONFIGURATIONS)}")
        self.cfg = cfg
        self.configuration = configuration
        self.dt = 1.0 / cfg["loop"]["rate_hz"]
        self.every = cfg["loop"]["outer_every"]
        self.reference = reference
        self.limits = Limits(cfg)
        self.estimator = Estimator(cfg)
        self.double = "/" in configuration
        if self.double:
            if artifact is None:
                raise ValueError(f"configuration {configuration!r} needs a designed controller artifact")
            self.mpc = IDMPC(cfg, self.limits, id_weights=configuration.startswith("idmpc"))
            self.inner = InnerLoop(artifact)
            N = self.mpc.N
            self._rh = np.zeros((3, N + 1))
            self._rrh = np.zeros((3, N + 1))
            self._x0 = np.zeros((3, 3))
            self._dist = np.zeros((3, 2))
            self._xi_outer = np.zeros(3)
            self._steps = np.arange(N + 1)
        else:
            self.pid = PID(cfg, nonlinear=configuration == "nlpid")
        self.profile = profile
        self.stats = TickStats()
        self.u = np.zeros(3)  # commanded servo angles before limits
        self.u_real = np.zeros(3)  # what the pulses command
        self.pulses = [0, 0, 0]
        self.sat = np.zeros(3)
        self.error = np.zeros(3)  # attitude − reference, rad
        self.t = 0.0
        self._k = 0
        self._u0 = np.zeros(3)
        self._plan_t = 0.0
        self._d_plan = np.zeros((3, 2))
        self._e_in = np.zeros(3)
        self._edot_in = np.zeros(3)
        self._angles = np.zeros(3)
        self._rates = np.zeros(3)

    def start(self, pulses_now: list[int]) -> None:
        """Bumpless start from the pulses the servos hold now (the safe pose, or a previous mode)."""
        lim = self.limits
        lim.last[:] = list(pulses_now)
        self.u_real[:] = [lim.realized(i) for i in range(3)]
        self.u[:] = self.u_real
        if self.double:
            self.inner.reset()
            self._xi_outer[:] = 0.0
            self._k = 0
        else:
            self.pid.reset(self.u_real)

    def tick(self, angles, rates, fresh: bool) -> list[int]:
        """One control period. `angles` (pitch, yaw, roll) and `rates` (gyro x, y, z) are the newest
        AHRS sample (rad, rad/s), `fresh` whether it arrived since the last tick."""
        prof = self.profile
        t0 = time.perf_counter_ns() if prof else 0
        st = self.stats
        st.ticks += 1
        if fresh:
            st.fresh += 1
        else:
            st.stale += 1
        x = self.estimator.step(angles, rates, self.u_real, fresh)
        if self.estimator.used:
            self._angles[:] = angles
            self._rates[:] = rates
        else:  # no usable sample: the estimate stands in (delay-compensated, noise-free)
            for i in range(3):
                self._angles[i] = x[4 * i] + x[4 * i + 2]
                self._rates[i] = x[4 * i + 1] + x[4 * i + 3]
        r, rdot = self.reference(self.t)
        np.subtract(self._angles, r, out=self.error)
        t1 = time.perf_counter_ns() if prof else 0
        if self.double:
            if self._k % self.every == 0:
                self._outer(x, r)
            t2 = time.perf_counter_ns() if prof else 0
            tau = self.t - self._plan_t
            Ts = self.mpc.Ts
            for i in range(3):
                plan = self.mpc.theta_plan[i]
                frac = min(tau / Ts, 1.0)
                th = plan[0] + (plan[1] - plan[0]) * frac
                d = self._d_plan[i, 0] + self._d_plan[i, 1] * tau
                self._e_in[i] = self._angles[i] - (th + d)
                self._edot_in[i] = self._rates[i] - ((plan[1] - plan[0]) / Ts + self._d_plan[i, 1])
            v = self.inner.step(self._e_in, self._edot_in, self.sat)
            np.add(self._u0, v, out=self.u)
        else:
            t2 = t1
            self.u[:] = self.pid.step(self.error, self._rates - rdot, self.sat)
        t3 = time.perf_counter_ns() if prof else 0
        self.limits.apply(self.u, self.pulses)
        for i in range(3):
            self.u_real[i] = self.limits.realized(i)
            diff = self.u[i] - self.u_real[i]
            self.sat[i] = 0.0 if abs(diff) < 1e-9 or not math.isfinite(self.u[i]) else math.copysign(1.0, diff)
        self._k += 1
        self.t += self.dt
        if prof:
            t4 = time.perf_counter_ns()
            sn = st.stage_ns
            sn["estimate"], sn["outer"], sn["inner"], sn["limits"], sn["total"] = t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0
        return self.pulses

    def _outer(self, x: np.ndarray, r: np.ndarray) -> None:
        mpc = self.mpc
        Ts = mpc.Ts
        for i in range(3):
            e = x[4 * i] + x[4 * i + 2] - r[i]
            self._xi_outer[i] += Ts * e
            self._x0[i, 0], self._x0[i, 1], self._x0[i, 2] = x[4 * i], x[4 * i + 1], self._xi_outer[i]
            self._dist[i, 0], self._dist[i, 1] = x[4 * i + 2], x[4 * i + 3]
        horizon = getattr(self.reference, "horizon", None)
        if horizon is not None:
            self._rh[:], self._rrh[:] = horizon(self.t + self._steps * Ts)
        else:
            for k in range(mpc.N + 1):
                self._rh[:, k], self._rrh[:, k] = self.reference(self.t + k * Ts)
        self._u0[:] = mpc.solve(self._x0, self._dist, self._rh, self._rrh, self.u_real)
        self._plan_t = self.t
        self._d_plan[:] = self._dist
