"""The run-time guard of the closed loop: catch a double loop that starts to swing, before it swings far.

A rig whose delay or servos are outside what the controller was designed for oscillates near the
inner loop's crossover (5–6 Hz on the lockstep rig at 12 ms of AHRS latency). The guard high-passes
the measured attitude error per axis (first order, `guard.highpass_hz`: reference moves and base
sway are slower) and trips when its RMS over the last `guard.window_s` exceeds
`guard.oscillation_deg`, or at once when any |error| exceeds `guard.max_error_deg`. The
oscillation check counts from `guard.arm_s` after a (re)start: the loop's first pull-in of the
base's offset (5° in 0.1 s on the compare scenario) high-passes to ≈ 1.5° RMS by itself. On the compare
scenario the nominal double loops stay at ≤ 0.84° of that RMS (0.98° at 8 ms latency); rigs that go
on to swing past 10° cross 1.5° 0.4–4 s before they do (docs/daemon.md). O(1) a tick, no allocation.
"""

from __future__ import annotations

import math

from ..config import AXES


class LoopGuard:
    def __init__(self, guard: dict, dt: float):
        self.n = max(2, int(round(guard["window_s"] / dt)))
        self.alpha = 1.0 / (1.0 + 2.0 * math.pi * guard["highpass_hz"] * dt)
        self.limit_sq = math.radians(guard["oscillation_deg"]) ** 2
        self.max_error = math.radians(guard["max_error_deg"])
        self.arm = int(round(guard["arm_s"] / dt))  # ticks after a (re)start before the oscillation check counts
        self._hp = [0.0, 0.0, 0.0]
        self._prev = [0.0, 0.0, 0.0]
        self._ring = [[0.0] * self.n for _ in range(3)]
        self._sum = [0.0, 0.0, 0.0]
        self._k = 0

    def reset(self) -> None:
        """A (re)started loop: the window starts empty."""
        self._hp[:] = self._prev[:] = self._sum[:] = [0.0, 0.0, 0.0]
        for r in self._ring:
            r[:] = [0.0] * self.n
        self._k = 0

    def update(self, error) -> str | None:
        """This tick's attitude error (rad, measured − reference); a reason when the loop must be taken over."""
        j = self._k % self.n
        for i in range(3):
            e = float(error[i])
            if abs(e) > self.max_error:
                return f"{AXES[i]} error {math.degrees(e):+.1f}° beyond guard.max_error_deg"
            hp = self.alpha * (self._hp[i] + e - self._prev[i]) if self._k else 0.0
            self._hp[i], self._prev[i] = hp, e
            sq = hp * hp if self._k >= self.arm else 0.0  # the start-up pull-in is a step, not a swing
            self._sum[i] += sq - self._ring[i][j]
            self._ring[i][j] = sq
        self._k += 1
        for i in range(3):  # a window not yet full counts its missing ticks as quiet: it can only trip later
            if self._sum[i] / self.n > self.limit_sq:
                rms = math.degrees(math.sqrt(max(self._sum[i], 0.0) / self.n))
                return f"{AXES[i]} oscillating: high-passed error {rms:.2f}° RMS over guard.window_s"
        return None
