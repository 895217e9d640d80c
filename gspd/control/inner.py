"""The inner loop: the designed controller artifact run as a discrete state-space system.

x⁺ = A x + B y, v = C x + D y, with y = [e, ė, ξ] per axis against the outer loop's predicted
trajectory. Anti-windup: while the command the limits let through differs from the one asked for,
the states that feed that axis's output are not advanced in the direction that deepens the
saturation (conditional update) and its ξ stops integrating; the other axes' states run on (with
the decoupler K is block-diagonal: a pitch servo at its stop froze yaw's and roll's loops too, and
at 54° of pitch they erred 2× the PID's). Bumpless start: the correction fades in over `fade_s`.
"""

from __future__ import annotations

import numpy as np

from ..design.artifact import Artifact


def reachable_states(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """States reachable from B's columns through A's pattern: one axis's part of a block-diagonal K
    (with A.T and C's rows: the states that feed those outputs)."""
    seen = np.any(B != 0, axis=1)
    while True:
        new = seen | np.any(A[:, seen] != 0, axis=1)
        if (new == seen).all():
            return seen
        seen = new


class InnerLoop:
    def __init__(self, art: Artifact, fade_s: float = 0.2):
        self.A, self.B, self.C, self.D = art.A, art.B, art.C, art.D
        self.dt = art.dt
        self.x = np.zeros(art.order)
        self._xn = np.zeros(art.order)
        self.y = np.zeros(9)
        self.v = np.zeros(3)
        self.xi = np.zeros(3)
        self.fade_steps = max(1, int(round(fade_s / art.dt)))
        self._k = 0
        self.saturated_ticks = 0
        self._feeds = [reachable_states(self.A.T, self.C[i:i + 1].T) for i in range(3)]  # per output, the states it reads

    def reset(self) -> None:
        """Bumpless (re)start: zero state and integral, and fade the correction in again."""
        self.x[:] = 0.0
        self.xi[:] = 0.0
        self._k = 0

    def step(self, e: np.ndarray, edot: np.ndarray, saturated: np.ndarray) -> np.ndarray:
        """Correction v (rad) for this tick. `saturated[i]` is +1/−1 when the previous command on axis i
        was cut by the limits in that direction, 0 when it went through."""
        for i in range(3):
            if not saturated[i]:  # conditional integration: K's sign on ξ is the design's, not ours
                self.xi[i] += self.dt * e[i]
        y = self.y
        y[0:3], y[3:6], y[6:9] = e, edot, self.xi
        np.dot(self.C, self.x, out=self.v)
        self.v += self.D @ y
        np.dot(self.A, self.x, out=self._xn)
        self._xn += self.B @ y
        if saturated.any():
            self.saturated_ticks += 1
            # conditional update: keep the old states of an output the new ones would push further past its cut
            push = self.C @ (self._xn - self.x)
            for i in range(3):
                if saturated[i] * push[i] > 0:
                    np.copyto(self._xn, self.x, where=self._feeds[i])
        self.x, self._xn = self._xn, self.x
        self._k += 1
        if self._k < self.fade_steps:
            self.v *= self._k / self.fade_steps
        return self.v
