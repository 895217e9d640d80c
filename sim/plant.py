"""The virtual platform: base motion, three position servos, and the gimbal's kinematics.

Axes are the AHRS's (protocols.md §1.7): +X right, +Y up, +Z forward; pitch about X, yaw about Y,
roll about Z. The gimbal stacks yaw → roll → pitch (design.md): R_gimbal = Ry(ψ)·Rz(φ)·Rx(θ). The
base carries it: R_platform = R_base·R_gimbal, R_base = Ry(yaw)·Rx(pitch)·Rz(roll) (the YEI's YXZ
decomposition, so a still gimbal reads the base's own Euler angles). Radians and seconds throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from gspd.control.euler import euler_yxz, matrix_yxz

from .scenario import AXES, Scenario

AXIS_LETTER = {"pitch": "X", "yaw": "Y", "roll": "Z"}
BASE_SEQ = "YXZ"  # base angles (yaw, pitch, roll)
GIMBAL_SEQ = "YZX"  # gimbal joints (yaw, roll, pitch)


def _rt(axis: str, angle: float, v) -> tuple[float, float, float]:
    """R_axis(angle)ᵀ·v, in floats (the lockstep loop's hot path: no array per call)."""
    c, s = math.cos(angle), math.sin(angle)
    if axis == "X":
        return (v[0], c * v[1] + s * v[2], c * v[2] - s * v[1])
    if axis == "Y":
        return (c * v[0] - s * v[2], v[1], s * v[0] + c * v[2])
    return (c * v[0] + s * v[1], c * v[1] - s * v[0], v[2])


_E = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


def _body_rates(seq: str, angles, rates) -> tuple[float, float, float]:
    a, b, c = seq
    t1 = _rt(c, angles[2], _rt(b, angles[1], _E[a]))
    t2 = _rt(c, angles[2], _E[b])
    e3 = _E[c]
    ra, rb, rc = rates
    return (t1[0] * ra + t2[0] * rb + e3[0] * rc, t1[1] * ra + t2[1] * rb + e3[1] * rc, t1[2] * ra + t2[2] * rb + e3[2] * rc)


def euler_body_rates(seq: str, angles: tuple[float, float, float], rates: tuple[float, float, float]) -> np.ndarray:
    """Body angular velocity of R = R_a(α)·R_b(β)·R_c(γ) (intrinsic `seq`) from the angle rates:
    R_cᵀ·R_bᵀ·e_a·α̇ + R_cᵀ·e_b·β̇ + e_c·γ̇."""
    return np.array(_body_rates(seq, angles, rates))


def _matrix_yzx(y: float, z: float, x: float) -> list[list[float]]:
    """Ry(y)·Rz(z)·Rx(x) in closed form (the gimbal's sequence)."""
    cy, sy, cz, sz, cx, sx = math.cos(y), math.sin(y), math.cos(z), math.sin(z), math.cos(x), math.sin(x)
    return [[cy * cz, sy * sx - cy * sz * cx, cy * sz * sx + sy * cx],
            [sz, cz * cx, -cz * sx],
            [-sy * cz, sy * sz * cx + cy * sx, cy * cx - sy * sz * sx]]


class BaseMotion:
    """The disturbance: base rotation per axis from sinusoids, filtered noise and smooth steps."""

    def __init__(self, base: dict, rng: np.random.Generator):
        self._sin = [(AXES.index(s["axis"]), math.radians(s["amplitude_deg"]), 2 * math.pi * s["frequency_hz"], math.radians(s["phase_deg"])) for s in base["sinusoid"]]
        self._steps = [(AXES.index(s["axis"]), s["at"], math.radians(s["amplitude_deg"]), s["rise_s"]) for s in base["step"]]
        # Noise: an Ornstein–Uhlenbeck state x1 low-passed once more into x2, so the angle has a rate.
        # Two equal first-order poles halve the variance, hence the √2 on x1 (stationary std of x2 = std).
        self._noise = [(AXES.index(n["axis"]), math.radians(n["std_deg"]) * math.sqrt(2.0), 2 * math.pi * n["cutoff_hz"]) for n in base.get("noise", [])]
        self._x1 = [0.0] * len(self._noise)
        self._x2 = [0.0] * len(self._noise)
        self._rng = rng
        self._draws: list = []
        self._coef_dt = 0.0
        self._coef: list[tuple[float, float]] = []
        self._k = 0
        self._at: tuple | None = None  # (t, angles, rates): the last `state`, until the noise steps

    def step(self, dt: float) -> None:
        if not self._noise:
            return
        self._at = None
        if self._k >= len(self._draws):  # draw noise in blocks: one rng call per 1024 steps
            self._draws, self._k = self._rng.standard_normal((1024, len(self._noise))).tolist(), 0
        w = self._draws[self._k]
        self._k += 1
        if self._coef_dt != dt:
            self._coef_dt = dt
            self._coef = [(math.exp(-wc * dt), s1 * math.sqrt(1.0 - math.exp(-2 * wc * dt))) for _, s1, wc in self._noise]
        x1, x2 = self._x1, self._x2
        for i, (a, b) in enumerate(self._coef):
            x1[i] = a * x1[i] + b * w[i]
            x2[i] += (1.0 - a) * (x1[i] - x2[i])

    def state(self, t: float) -> tuple[list[float], list[float]]:
        """(angles, angle rates) in AXES order (pitch, yaw, roll), rad and rad/s. Asked again at the
        same time (the AHRS filter, the rig's true attitude and its base, each step), the same
        lists: callers read them, never write."""
        at = self._at
        if at is not None and at[0] == t:
            return at[1], at[2]
        ang = [0.0, 0.0, 0.0]
        rate = [0.0, 0.0, 0.0]
        for k, amp, w, ph in self._sin:
            ang[k] += amp * math.sin(w * t + ph)
            rate[k] += amp * w * math.cos(w * t + ph)
        for k, at, amp, rise in self._steps:
            if t >= at + rise:
                ang[k] += amp
            elif t > at:
                x = (t - at) / rise
                ang[k] += amp * 0.5 * (1.0 - math.cos(math.pi * x))
                rate[k] += amp * 0.5 * math.pi / rise * math.sin(math.pi * x)
        for i, (k, _, wc) in enumerate(self._noise):
            ang[k] += self._x2[i]
            rate[k] += wc * (self._x1[i] - self._x2[i])
        self._at = (t, ang, rate)
        return ang, rate


@dataclass
class ServoParams:
    channel: int
    slew: float  # rad/s
    wn: float  # rad/s
    zeta: float
    deadband_us: float
    center_us: float
    us_per_rad: float
    direction: int
    travel: float  # rad

    @classmethod
    def from_table(cls, t: dict) -> "ServoParams":
        return cls(
            channel=t["channel"],
            slew=math.radians(t["slew_deg_s"]),
            wn=2 * math.pi * t["natural_freq_hz"],
            zeta=t["damping"],
            deadband_us=t["deadband_us"],
            center_us=t["center_us"],
            us_per_rad=t["us_per_rad"],
            direction=t["direction"],
            travel=math.radians(t["travel_deg"]),
        )

    def angle_of(self, pulse_us: float) -> float:
        return self.direction * (pulse_us - self.center_us) / self.us_per_rad

    def pulse_of(self, angle: float) -> float:
        return self.center_us + self.direction * angle * self.us_per_rad


class Plant:
    """Three servos on a moving base; stepped at a fixed rate by the rig."""

    def __init__(self, scenario: Scenario, rng: np.random.Generator):
        self.dt = 1.0 / scenario["plant"]["rate_hz"]
        self.params = [ServoParams.from_table(scenario["servos"][a]) for a in AXES]
        # per servo (ωn², 2ζωn, slew, travel): `step`'s constants, grouped as it evaluates them
        self._coef = [(p.wn * p.wn, 2.0 * p.zeta * p.wn, p.slew, p.travel) for p in self.params]
        self.base = BaseMotion(scenario["base"], rng)
        self.t = 0.0
        self.angle = [0.0, 0.0, 0.0]  # servo angles in AXES order, rad
        self.rate = [0.0, 0.0, 0.0]
        self.target = [0.0, 0.0, 0.0]
        self.powered = [False, False, False]  # no pulses yet: the servo is limp
        self.pulse_in = [0.0, 0.0, 0.0]  # last pulse width seen per axis, µs (0 = off)
        self.vs_off = False  # the servos' own supply (the SSC-32's VS) is off: every servo limp, pulses or not

    def set_pulse(self, axis: int, pulse_us: float) -> None:
        """A pulse reached servo `axis` (the SSC-32 frame); 0 means no pulses: the servo goes limp."""
        self.pulse_in[axis] = pulse_us
        if pulse_us <= 0:
            self.powered[axis] = False
            return
        p = self.params[axis]
        goal = max(-p.travel, min(p.travel, p.angle_of(pulse_us)))
        if not self.powered[axis] or abs(goal - self.target[axis]) * p.us_per_rad > p.deadband_us:
            self.target[axis] = goal
        self.powered[axis] = True

    def step(self) -> None:
        """One integration step: θ̈ = ωn²(u − θ) − 2ζωn θ̇, |θ̇| ≤ slew (semi-implicit Euler)."""
        dt = self.dt
        angle, rate, target, powered = self.angle, self.rate, self.target, self.powered
        for i, (wn2, damp, slew, travel) in enumerate(self._coef):
            if not powered[i] or self.vs_off:  # a limp servo's gear train holds where it is
                rate[i] = 0.0
                continue
            r = rate[i] + (wn2 * (target[i] - angle[i]) - damp * rate[i]) * dt
            if r > slew:
                r = slew
            elif r < -slew:
                r = -slew
            a = angle[i] + r * dt
            if a > travel or a < -travel:
                a, r = max(-travel, min(travel, a)), 0.0
            angle[i], rate[i] = a, r
        self.base.step(dt)
        self.t += dt

    def base_state(self) -> tuple[list[float], list[float]]:
        return self.base.state(self.t)

    def platform_matrix(self) -> tuple[np.ndarray, np.ndarray]:
        """True platform attitude as a rotation matrix (world from body) and body rate, rad/s.

        Matrices rather than Rotation objects here: this runs at the AHRS filter rate inside the
        lockstep loop, where scipy's per-call overhead would dominate.
        """
        (bp, by, br), (dbp, dby, dbr) = self.base_state()
        (gp, gy, gr), (dgp, dgy, dgr) = self.angle, self.rate
        base = matrix_yxz(by, bp, br)
        gimbal = _matrix_yzx(gy, gr, gp)
        w_base = _body_rates(BASE_SEQ, (by, bp, br), (dby, dbp, dbr))
        w_gimbal = _body_rates(GIMBAL_SEQ, (gy, gr, gp), (dgy, dgr, dgp))
        (b0, b1, b2), g = base, gimbal
        m = [[r[0] * g[0][j] + r[1] * g[1][j] + r[2] * g[2][j] for j in range(3)] for r in (b0, b1, b2)]
        w = [g[0][i] * w_base[0] + g[1][i] * w_base[1] + g[2][i] * w_base[2] + w_gimbal[i] for i in range(3)]
        return np.array(m), np.array(w)

    def platform(self) -> tuple[Rotation, np.ndarray]:
        """True platform attitude (world from body) and body angular rate, rad/s."""
        m, w = self.platform_matrix()
        return Rotation.from_matrix(m, assume_valid=True), w

    def platform_euler(self) -> np.ndarray:
        """True platform Euler angles (pitch, yaw, roll) by the YXZ decomposition, rad."""
        return self.platform_state()[0]

    def platform_state(self) -> tuple[np.ndarray, np.ndarray]:
        """True platform Euler angles (pitch, yaw, roll; YXZ decomposition) and body rate (about the
        platform's X, Y, Z: pitch, yaw, roll), rad and rad/s."""
        m, w = self.platform_matrix()
        yaw, pitch, roll = euler_yxz(m)
        return np.array([pitch, yaw, roll]), w
