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

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..config import Config
from ..design.artifact import Artifact
from .baselines import PID
from .decoupler import Decoupler
from .estimator import Estimator, in_range
from .euler import rates_from_gyro
from .inner import InnerLoop
from .limits import Limits
from .mpc import EPS, IDMPC, ND, NX

CONFIGURATIONS = ("nlpid", "pid", "mpc/hinf", "idmpc/hinf", "mpc/mixed", "idmpc/mixed")
STAGES = ("estimate", "outer", "inner", "limits", "total", "ahead")  # "ahead": after the write, off the command path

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
    coasted: int = 0  # periods the daemon's loop missed, which the estimator and the clock went through (`coast`)
    stage_ns: dict = field(default_factory=lambda: {s: 0 for s in STAGES})  # last tick's stage times


COAST_MAX = 200  # periods (1 s at 200 Hz): the work after a long stall stays bounded


def guard_fallback(cfg: Config, reference: Reference = hold_zero) -> "Pipeline":
    """The baseline the loop guard hands the gimbal to: guard.fallback on guard.fallback_* gains, which
    hold rigs far outside the set; [pid]'s are the comparison's best on the set (docs/control.md)."""
    g = cfg["guard"]
    return Pipeline(cfg, g["fallback"], reference=reference, gains=(g["fallback_kp"], g["fallback_ki"], g["fallback_kd"]))


class Pipeline:
    def __init__(self, cfg: Config, configuration: str, artifact: Artifact | None = None, reference: Reference = hold_zero,
                 profile: bool = False, gains: tuple[float, float, float] | None = None):
        if configuration not in CONFIGURATIONS:
            raise ValueError(f"configuration {configuration!r}: one of {', '.join(CONFIGURATIONS)}")
        self.cfg = cfg
        self.configuration = configuration
        self.dt = 1.0 / cfg["loop"]["rate_hz"]
        self.every = cfg["loop"]["outer_every"]
        self.ahead = cfg["mpc"]["solve_ahead"]
        self.reference = reference
        self.limits = Limits(cfg)
        self.estimator = Estimator(cfg)
        self.double = "/" in configuration
        if self.double:
            if artifact is None:
                raise ValueError(f"configuration {configuration!r} needs a designed controller artifact")
            self.mpc = IDMPC(cfg, self.limits, id_weights=configuration.startswith("idmpc"))
            c = cfg["controller"]
            self.inner = InnerLoop(artifact, antiwindup=c["antiwindup"], antiwindup_r=c["antiwindup_r"])
            N = self.mpc.N
            self._rh = np.zeros((3, N + 1))
            self._rrh = np.zeros((3, N + 1))
            self._x0 = np.zeros((3, 3))
            self._dist = np.zeros((3, ND))  # [d, ḋ, h, ḣ]: the base without its modelled sway, and the sway
            self._xi_outer = np.zeros(3)
            self._xi_live = np.ones(3)  # 1 where the last plan integrated its error, 0 where the anti-windup held it
            self._steps = np.arange(N + 1)
            self._x_pred = np.zeros(12)
            self._sway_pred = np.zeros((3, 2))
            self._z = np.zeros((3, NX + ND))  # innovation of the plan's parameters [θ_s, ω_s, ξ, d, ḋ, h, ḣ]
            self._corr = np.zeros((3, 2))
            self._sens = None
            self._sens_at = -1  # mpc.stats.weight_updates the sensitivity was computed at
            self._u_prev_plan = np.zeros(3)
            self._e_w, self._edot_w = np.zeros(3), np.zeros(3)  # the errors the T_i weights are taken at
            self._weights_for = -1  # the outer tick whose weights were refreshed ahead
        else:
            self.pid = PID(cfg, nonlinear=configuration == "nlpid", gains=gains)
        self.profile = profile
        self.stats = TickStats()
        self.decoupler = Decoupler(cfg["controller"]["decouple"])
        self.u = np.zeros(3)  # the controllers' command before limits, platform coordinates (gspd.control.decoupler)
        self.u_real = np.zeros(3)  # what the pulses command, in the same coordinates
        self.cut = np.zeros(3)  # u − u_real: what the limits took off the command (the inner loop's anti-windup)
        self.servo = np.zeros(3)  # the servo angles the pulses command, rad
        self._us = np.zeros(3)  # the servo angles asked for
        self.pulses = [0, 0, 0]
        self.sat = np.zeros(3)
        self.error = np.zeros(3)  # attitude − reference, rad
        self.correction = np.zeros(3)  # u_real − reference, rad: the command without the pointing (a pan leaves it)
        self.ref_rate = np.zeros(3)  # the reference's rate this tick, rad/s (the loop guard's move check)
        self._ref = np.zeros(3)
        self.t = 0.0
        self._k = 0
        self._planned = -1  # the tick whose outer solve ran ahead (after the previous tick's write)
        self._u0 = np.zeros(3)
        self._plan_t = 0.0
        self._d_plan = np.zeros((3, 2))
        self._e_in = np.zeros(3)
        self._edot_in = np.zeros(3)
        self._angles = np.zeros(3)
        self._rates = np.zeros(3)
        self.euler_rates = np.zeros(3)  # this tick's sample's gyro rates as Euler-angle rates (gspd.control.euler), rad/s
        self._base_obs = np.zeros(3)

    def start(self, pulses_now: list[int], angles=None, rates=None) -> None:
        """Bumpless start from the pulses the servos hold now (the safe pose, or a previous mode),
        the estimator restarted from the newest sample (`angles`, `rates`), or from the first
        usable frame when none is given: an estimate from before a fault is stale."""
        lim = self.limits
        lim.last[:] = list(pulses_now)
        self.servo[:] = [lim.realized(i) for i in range(3)]
        beta = 0.0 if angles is None else angles[0] - self.servo[0]  # the base pitch, until estimated
        self.decoupler.to_platform(self.servo, self.servo[0], self.u_real, beta)
        self.u[:] = self.u_real
        self.cut[:] = 0.0
        if angles is not None:
            rates_from_gyro(angles, rates, self.euler_rates)
            self.estimator.reset(angles, self.euler_rates, self.u_real)
            self._angles[:] = angles  # the sample a status shows until the first tick (`base_observed`)
            self._rates[:] = self.euler_rates
        else:
            self.estimator.ready = False
        if self.double:
            self.inner.reset()
            self._xi_outer[:] = 0.0
            self._k = 0
            self._planned = -1
            self._weights_for = -1
        else:
            self.pid.reset(self.u_real)

    def take_over(self, other: "Pipeline", pulses_now: list[int], angles, rates) -> None:
        """Take the gimbal from `other` bumplessly: its clock (the reference goes on where it was),
        the pulses the servos hold, the newest sample (the loop guard's hand-over to a baseline).
        From a pipeline of the same configuration and inner loop (the daemon's adoption of a measured
        sway: another estimator model), its state carries over too: the estimate
        (`Estimator.take_state`), the inner loop's and the MPC's integral. Restarted from the sample,
        the base estimate would take the gyro's vibration for the base's rate, and the command jumped
        by up to 2° at the hand-over on `make run`'s walker."""
        self.t = other.t
        self.start(pulses_now, angles, rates)
        if (self.double and other.double and other.configuration == self.configuration
                and other.inner.x.shape == self.inner.x.shape and self.estimator.take_state(other.estimator)):
            self.inner.take_state(other.inner)
            self._xi_outer[:] = other._xi_outer
            self._xi_live[:] = other._xi_live

    def tick(self, angles, rates, fresh: bool) -> list[int]:
        """One control period. `angles` (pitch, yaw, roll) and `rates` (gyro x, y, z: body rates) are
        the newest AHRS sample (rad, rad/s); the controllers get them as Euler-angle rates, `fresh` whether it arrived since the last tick."""
        prof = self.profile
        t0 = time.perf_counter_ns() if prof else 0
        st = self.stats
        st.ticks += 1
        if fresh:
            st.fresh += 1
        else:
            st.stale += 1
        rates_from_gyro(angles, rates, self.euler_rates)
        x = self.estimator.step(angles, self.euler_rates, self.u_real, fresh)
        # a sound sample the estimator's gate kept from its state is still what the controllers act on:
        # the estimate may be what went wrong (the daemon's frame guard judges jumps, frame to frame)
        if self.estimator.used or (fresh and in_range(angles, self.euler_rates)):
            self._angles[:] = angles
            self._rates[:] = self.euler_rates
        else:  # no usable sample: the estimate stands in (delay-compensated, noise-free)
            for i in range(3):
                self._angles[i] = x[4 * i] + x[4 * i + 2]
                self._rates[i] = x[4 * i + 1] + x[4 * i + 3]
        r, rdot = self.reference(self.t)
        np.subtract(self._angles, r, out=self.error)
        self._ref[:] = r
        self.ref_rate[:] = rdot
        t1 = time.perf_counter_ns() if prof else 0
        if self.double:
            if self._k % self.every == 0:
                if self._planned == self._k:
                    self._feedback(x, self.estimator.sway)
                else:
                    self._outer(x, self.estimator.sway, r)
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
            v = self.inner.step(self._e_in, self._edot_in, self.sat, self.cut)
            np.add(self._u0, v, out=self.u)
        else:
            t2 = t1
            self.u[:] = self.pid.step(self.error, self._rates - rdot, self.sat)
        t3 = time.perf_counter_ns() if prof else 0
        # One Jacobian both ways (u_real is u wherever the limits let it through): at the pitch servo's
        # angle and the estimated base pitch (gspd.control.decoupler).
        pitch, beta = self.servo[0], (self.estimator.x[2] if self.estimator.ready else 0.0)
        self.decoupler.to_servo(self.u, pitch, self._us, beta)
        self.limits.apply(self._us, self.pulses, self.t)
        for i in range(3):
            self.servo[i] = self.limits.realized(i)
            self.sat[i] = self.limits.cut[i]  # slew or range; the 1 µs rounding is no saturation
        self.decoupler.to_platform(self.servo, pitch, self.u_real, beta)
        np.subtract(self.u, self.u_real, out=self.cut)
        np.subtract(self.u_real, self._ref, out=self.correction)
        self._k += 1
        self.t += self.dt
        if prof:
            t4 = time.perf_counter_ns()
            sn = st.stage_ns
            sn["estimate"], sn["outer"], sn["inner"], sn["limits"], sn["total"] = t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0
            sn["ahead"] = 0
        return self.pulses

    def coast(self, periods: int) -> None:
        """`periods` control periods went by without a tick (the daemon's loop overran its deadline):
        the servos held the last command. The estimator predicts through them on that command and
        the clock (the reference, the plan's progress) moves on, so the model stays in step with the
        rig; otherwise each missed period leaves the model's servo a period behind the real one,
        and the estimator reads the difference as base motion (on slow servos, in a fast pointing
        move with tens of overruns a second, 10° of it). The controllers' own states wait."""
        if not self.estimator.ready:
            return
        n = min(periods, COAST_MAX)
        for _ in range(n):
            self.estimator.step(self._angles, self.euler_rates, self.u_real, False)
            self.t += self.dt
        self.stats.coasted += n

    @property
    def reference_now(self) -> np.ndarray:
        """The reference the last tick controlled to (rad; held while the pipeline does not tick)."""
        return self._ref

    def base_estimate(self) -> np.ndarray:
        """The base's attitude per axis as the estimator sees it (rad): its disturbance states d."""
        return self.estimator.x[2::4]

    def base_observed(self) -> np.ndarray:
        """The base's attitude per axis as the newest sample shows it (rad): the measured attitude less
        the servo angle the estimator's model has the servo at. d (`base_estimate`) is the smooth part
        the controllers act on (the estimator trusts its model: a slow base estimate) and leaves out
        the tremor; this one, what a status's error/base ratio is taken against, does not (on the
        demo scenario, pitch: 1.62° RMS against the true 1.49°, d 0.88°)."""
        np.subtract(self._angles, self.estimator.x[0::4], out=self._base_obs)
        return self._base_obs

    def after_send(self) -> None:
        """Call once the tick's pulses are on the wire: the outer loop's work for the coming outer
        tick, off the frame-to-servo path and spread over the ticks before it (`mpc.solve_ahead`).
        One tick ahead the T_i weights (a P refactorization when they move) and their sensitivity,
        and after the last write before the outer tick its QP, from x̂(k+1|k), the
        estimator's prediction with the command just sent. The plan is the one that tick would
        compute, less its frame's innovation, which the tick adds by the sensitivity (`_feedback`)."""
        if not (self.double and self.ahead and self.estimator.ready):
            return
        t0 = time.perf_counter_ns() if self.profile else 0
        mpc, phase = self.mpc, self._k % self.every  # phase of the coming tick; 0: an outer one
        early = phase == (self.every - 1) % self.every  # one write before the QP's (which precedes the outer tick)
        if early and mpc.weights_due():
            until = (self.every - phase) % self.every  # ticks from the coming one to the outer tick
            self._x_pred[:] = self.estimator.predicted()
            r, rdot = self.reference(self.t + until * self.dt)
            x, lead = self._x_pred, mpc.lead
            for i in range(3):
                self._e_w[i] = x[4 * i] + x[4 * i + 2] + x[4 * i + 3] * lead - r[i]
                self._edot_w[i] = x[4 * i + 1] + x[4 * i + 3] - rdot[i]
            mpc.refresh_weights(self._e_w, self._edot_w)
            self._weights_for = self._k + until
        if self._sens_at != mpc.stats.weight_updates and (early or phase == 0):
            self._sens = mpc.sensitivity()
            self._sens_at = mpc.stats.weight_updates
        if phase == 0:
            self._x_pred[:] = self.estimator.predicted()
            self._sway_pred[:] = self.estimator.predicted_sway()
            r, _ = self.reference(self.t)
            self._outer(self._x_pred, self._sway_pred, r, weights=self._weights_for != self._k)
            self._planned = self._k
            if self._sens_at != mpc.stats.weight_updates:  # weights moved in this very solve
                self._sens = mpc.sensitivity()
                self._sens_at = mpc.stats.weight_updates
        if self.profile:
            self.stats.stage_ns["ahead"] = time.perf_counter_ns() - t0

    def _feedback(self, x: np.ndarray, sway: np.ndarray) -> None:
        """The feedback phase of a plan solved ahead: move its first command, its first predicted
        angle and its disturbance by the sensitivity times this frame's innovation."""
        mpc, z, d, hp = self.mpc, self._z, self._x_pred, self._sway_pred
        Ts = mpc.Ts
        for i in range(3):
            b = 4 * i
            dth, dd, ddot = x[b] - d[b], x[b + 2] - d[b + 2], x[b + 3] - d[b + 3]
            dh, dhdot = sway[i, 0] - hp[i, 0], sway[i, 1] - hp[i, 1]
            z[i, 0], z[i, 1], z[i, 3], z[i, 4], z[i, 5], z[i, 6] = dth, x[b + 1] - d[b + 1], dd - dh, ddot - dhdot, dh, dhdot
            z[i, 2] = Ts * (dth + dd) * self._xi_live[i]  # the plan's integral step, as it was taken
        np.einsum("ajk,ak->aj", self._sens, z, out=self._corr)
        for i in range(3):
            lo = max(mpc.umin[i], self._u_prev_plan[i] - mpc.du[i])
            hi = min(mpc.umax[i], self._u_prev_plan[i] + mpc.du[i])
            self._u0[i] = min(max(self._u0[i] + self._corr[i, 0], lo), hi)
            mpc.theta_plan[i, 0] += z[i, 0]
            mpc.theta_plan[i, 1] += self._corr[i, 1]
            self._d_plan[i, 0] += z[i, 3] + z[i, 5]
            self._d_plan[i, 1] += z[i, 4] + z[i, 6]
            self._xi_outer[i] += z[i, 2]

    def _outer(self, x: np.ndarray, sway: np.ndarray, r: np.ndarray, weights: bool = True) -> None:
        mpc = self.mpc
        Ts = mpc.Ts
        for i in range(3):
            e = x[4 * i] + x[4 * i + 2] - r[i]
            # Anti-windup: not while the limits cut the command, or the last plan's first move sat at
            # its travel bound, the way the integral would push it further (e > 0 pushes down: a
            # target past the servo's reach, a servo at its travel or slew). The MPC's integral grew
            # there without bound and held the loop 1–2° off its next target for seconds after.
            tol = 2 * EPS  # the QP's solution meets its bounds to its tolerance
            stop = (self._u0[i] <= mpc.umin[i] + tol and e > 0.0) or (self._u0[i] >= mpc.umax[i] - tol and e < 0.0)
            self._xi_live[i] = 0.0 if stop or self.sat[i] * e < 0.0 else 1.0
            self._xi_outer[i] += Ts * e * self._xi_live[i]
            self._x0[i, 0], self._x0[i, 1], self._x0[i, 2] = x[4 * i], x[4 * i + 1], self._xi_outer[i]
            h, hdot = sway[i]
            self._dist[i, 0], self._dist[i, 1], self._dist[i, 2], self._dist[i, 3] = x[4 * i + 2] - h, x[4 * i + 3] - hdot, h, hdot
        horizon = getattr(self.reference, "horizon", None)
        if horizon is not None:
            self._rh[:], self._rrh[:] = horizon(self.t + self._steps * Ts)
        else:
            for k in range(mpc.N + 1):
                self._rh[:, k], self._rrh[:, k] = self.reference(self.t + k * Ts)
        self._u0[:] = mpc.solve(self._x0, self._dist, self._rh, self._rrh, self.u_real, weights=weights)
        self._u_prev_plan[:] = self.u_real
        self._plan_t = self.t
        self._d_plan[:, 0] = self._dist[:, 0] + self._dist[:, 2]  # the whole base, for the inner loop's plan
        self._d_plan[:, 1] = self._dist[:, 1] + self._dist[:, 3]
