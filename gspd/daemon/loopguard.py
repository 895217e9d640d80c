"""The run-time guard of the closed loop: catch a double loop that starts to swing, before it swings far.

A rig whose delay or servos are outside what the controller was designed for oscillates near the
inner loop's crossover (5–6 Hz on the lockstep rig at 12 ms of AHRS latency). Per axis the guard
band-passes two signals (first order each way, `guard.highpass_hz` to `guard.lowpass_hz`: reference
moves and base sway are slower, the outer plan's 50 Hz steps and the 1 µs rounding faster): the
measured attitude error and the rate of the command's correction (what the pulses command minus
the reference, platform coordinates: a pan, however fast, leaves it). It trips when either's RMS over the last `guard.window_s` exceeds that axis's bound,
or at once when any |error| exceeds `guard.max_error_deg`. The bounds (`GuardBounds`) come from the
design by default (gspd.design.guardbounds: the worst the loop does inside the uncertainty set, times
`guard.margin`) or from the config (`guard.bounds = "config"`). While an axis's reference moves
faster than `guard.move_dps` (a pointing command, at up to the generator's rate and acceleration),
and for that axis's `settle_s` after, its correction rate is judged on its move bound: a move
drives the correction as the base motion does, and a guard that took a 45° move on a slow servo
for a swing would hand a rig inside the set to the fallback. The error's bound does not move: with
the MPC's preview of the reference a move leaves the error at its held level, and a swing shows in
it whether the reference moves or not. The window checks count from
`guard.arm_s` after a (re)start: the loop's first pull-in of the base's offset is a step, not a
swing. `update` is O(1) a tick, no allocation; `peak_levels` is the same statistic over a whole
recorded or simulated run, for the design.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import AXES


Triple = tuple[float, float, float]


@dataclass(frozen=True)
class GuardBounds:
    """Per axis (pitch, yaw, roll): the RMS over a window of the band-passed error (rad) and of the
    band-passed rate of the command's correction (rad/s) that trips the guard, the rate's while the
    reference moves (`move_rate`: by default `rate`) and how long after a move it still holds
    (`settle_s`); `source` says where they come from."""

    error: Triple
    rate: Triple
    source: str
    move_rate: Triple | None = None
    settle_s: Triple = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.move_rate is None:
            object.__setattr__(self, "move_rate", self.rate)

    def describe(self) -> str:
        deg = lambda xs, f: "/".join(f.format(math.degrees(x)) for x in xs)  # noqa: E731
        out = f"band-passed error {deg(self.error, '{:.2f}')}° RMS, correction rate {deg(self.rate, '{:.0f}')} °/s RMS"
        if self.move_rate != self.rate:
            out += f" ({deg(self.move_rate, '{:.0f}')} °/s moving, until " + "/".join(f"{x:.2f}" for x in self.settle_s) + " s after)"
        return f"{out} (pitch/yaw/roll; {self.source})"

    def as_dict(self) -> dict:
        deg = lambda xs: [math.degrees(x) for x in xs]  # noqa: E731
        return {"error_deg": deg(self.error), "rate_dps": deg(self.rate), "move_rate_dps": deg(self.move_rate),
                "settle_s": list(self.settle_s), "source": self.source}


def config_bounds(guard: dict) -> GuardBounds:
    """`guard.oscillation_deg` and `guard.rate_dps` on every axis, moving or not."""
    e, r = math.radians(guard["oscillation_deg"]), math.radians(guard["rate_dps"])
    return GuardBounds((e, e, e), (r, r, r), "guard.oscillation_deg and guard.rate_dps")


def _constants(guard: dict, dt: float) -> tuple[float, float, int, int]:
    """The high-pass's and the low-pass's coefficients, the window in ticks, the arming in ticks."""
    return (1.0 / (1.0 + 2.0 * math.pi * guard["highpass_hz"] * dt), 1.0 - math.exp(-2.0 * math.pi * guard["lowpass_hz"] * dt),
            max(2, int(round(guard["window_s"] / dt))), int(round(guard["arm_s"] / dt)))


def window_levels(x: np.ndarray, guard: dict, dt: float) -> np.ndarray:
    """Per tick (ticks × channels): the windowed RMS of the band-passed `x` a guard started at its
    first tick sees, as `LoopGuard.update` computes it."""
    from scipy.signal import lfilter

    alpha, beta, n, arm = _constants(guard, dt)
    x = np.asarray(x, float)
    x = x.reshape(len(x), -1)
    hp = lfilter([alpha, -alpha], [1.0, -alpha], x - x[:1], axis=0)
    bp = lfilter([beta], [1.0, beta - 1.0], hp, axis=0)
    sq = bp * bp
    sq[:arm] = 0.0
    c = np.vstack([np.zeros((1, sq.shape[1])), np.cumsum(sq, axis=0)])
    window = c[1:] - c[np.maximum(0, np.arange(1, len(c)) - n)]
    return np.sqrt(np.maximum(window, 0.0) / n)


def peak_levels(x: np.ndarray, guard: dict, dt: float) -> np.ndarray:
    """The highest of `window_levels` over a whole run, per channel: what the bounds are taken from."""
    return window_levels(x, guard, dt).max(axis=0)


def rates(correction: np.ndarray, dt: float) -> np.ndarray:
    """The correction's rate a tick (ticks × axes) as `LoopGuard.update` takes it: zero at the first tick."""
    correction = np.asarray(correction, float)
    return np.diff(correction, axis=0, prepend=correction[:1]) / dt


class LoopGuard:
    def __init__(self, guard: dict, dt: float, bounds: GuardBounds | None = None):
        self.dt = dt
        self.alpha, self.beta, self.n, self.arm = _constants(guard, dt)
        self.max_error = math.radians(guard["max_error_deg"])
        self.move_rate = math.radians(guard["move_dps"])
        self.bounds = bounds if bounds is not None else config_bounds(guard)
        self._ring = [[0.0] * self.n for _ in range(6)]
        self._since = [1 << 40] * 3  # per axis: ticks since the reference last moved faster than move_dps
        self._hp, self._bp, self._prev, self._sum = [0.0] * 6, [0.0] * 6, [0.0] * 6, [0.0] * 6
        self._cmd = [0.0, 0.0, 0.0]
        self._k = 0
        self._peak = 0.0  # the highest (level / bound)² since the (re)start

    @property
    def bounds(self) -> GuardBounds:
        return self._bounds

    @bounds.setter
    def bounds(self, b: GuardBounds) -> None:
        """Another loop is watched (a configuration switch): its bounds, squared for the check."""
        self._bounds = b
        self._held_sq = [x * x for x in b.error] + [x * x for x in b.rate]
        self._move_rate_sq = [x * x for x in b.move_rate]  # the error's bound does not move
        self._settle = [int(round(s / self.dt)) for s in b.settle_s]
        self._limit_sq = list(self._held_sq)  # this tick's, per check

    def reset(self) -> None:
        """A (re)started loop: the window starts empty."""
        self._hp[:] = self._bp[:] = self._prev[:] = self._sum[:] = [0.0] * 6
        for r in self._ring:
            r[:] = [0.0] * self.n
        self._k = 0
        self._peak = 0.0
        self._since[:] = [1 << 40] * 3
        self._limit_sq[:] = self._held_sq

    def levels(self) -> list[float]:
        """The windowed RMS now: error per axis (rad), then the correction's rate per axis (rad/s)."""
        return [math.sqrt(max(s, 0.0) / self.n) for s in self._sum]

    def status(self) -> dict:
        """For the status: how close the loop is to a trip, now and at worst since it (re)started
        (the highest level ÷ its bound over the six checks; 1 trips), the axes whose correction
        rate it judges on the move bound, and the bounds."""
        now = max(max(s, 0.0) / (self.n * lim) for s, lim in zip(self._sum, self._limit_sq))
        return {"level": math.sqrt(now), "peak": math.sqrt(self._peak), "moving": [self.moving(i) for i in range(3)],
                "bounds": self._bounds.as_dict()}

    def moving(self, i: int) -> bool:
        """Whether axis `i`'s correction rate is judged on its move bound now."""
        return self._since[i] <= self._settle[i]

    def update(self, error, correction, ref_rate=(0.0, 0.0, 0.0)) -> str | None:
        """This tick's attitude error (rad, measured − reference), correction (rad, what the pulses
        command − reference, platform coordinates) and reference rate (rad/s); a reason when the loop
        must be taken over."""
        for i in range(3):
            self._since[i] = 0 if abs(float(ref_rate[i])) > self.move_rate else self._since[i] + 1
            self._limit_sq[i + 3] = self._move_rate_sq[i] if self._since[i] <= self._settle[i] else self._held_sq[i + 3]
        j = self._k % self.n
        first = self._k == 0
        counts = self._k >= self.arm  # the start-up pull-in is a step, not a swing
        for i in range(6):
            if i < 3:
                x = float(error[i])
                if abs(x) > self.max_error:
                    return f"{AXES[i]} error {math.degrees(x):+.1f}° beyond guard.max_error_deg"
            else:
                u = float(correction[i - 3])
                x = 0.0 if first else (u - self._cmd[i - 3]) / self.dt
                self._cmd[i - 3] = u
            hp = 0.0 if first else self.alpha * (self._hp[i] + x - self._prev[i])
            bp = self._bp[i] + self.beta * (hp - self._bp[i])
            self._hp[i], self._bp[i], self._prev[i] = hp, bp, x
            sq = bp * bp if counts else 0.0
            self._sum[i] += sq - self._ring[i][j]
            self._ring[i][j] = sq
        self._k += 1
        for i in range(6):  # a window not yet full counts its missing ticks as quiet: it can only trip later
            r = self._sum[i] / (self.n * self._limit_sq[i])
            if r > self._peak:
                self._peak = r
            if r > 1.0:
                rms = math.degrees(math.sqrt(max(self._sum[i], 0.0) / self.n))
                b = math.sqrt(self._limit_sq[i])
                what = (f"band-passed error {rms:.2f}° RMS" if i < 3 else f"band-passed correction rate {rms:.0f} °/s RMS")
                bound = f"{math.degrees(b):.2f}°" if i < 3 else f"{math.degrees(b):.0f} °/s"
                when = ", moving" if i >= 3 and self.moving(i - 3) else ""
                return f"{AXES[i % 3]} oscillating: {what} over guard.window_s, bound {bound}{when} ({self._bounds.source})"
        return None
