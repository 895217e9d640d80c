"""The inner loop: the designed controller artifact run as a discrete state-space system.

x⁺ = A x + B y, v = C x + D y, with y = [e, ė, ξ] per axis against the outer loop's predicted
trajectory. Anti-windup, while the command the limits let through differs from the one asked for
(the cut), in one of two forms (`controller.antiwindup`):

- observer (the default): the observer form for state-space controllers (Åström & Wittenmark,
  Computer-Controlled Systems, "windup" of a controller with state): each tick the states are
  corrected by L·(realized − asked), L the steady Kalman gain of (A, C), so K's output tracks the
  command the servo actually took and the loop comes off a stop as soon as its error turns. A − LC
  is stable by construction, whatever K the design made.
- conditional: the states that feed an axis's output are not advanced in the direction that deepens
  its cut. They then hold the output where it was when the cut began: the pure H∞ K, whose slow
  modes carry its output, stayed wound past a travel stop ≈ 0.2 s after its error had turned and
  overshot 5–6° leaving it (1.16× the PID at −40° of operating pitch).

In both, an axis's ξ stops integrating while it is cut, and the other axes' states run on (with the
decoupler K is block-diagonal: a pitch servo at its stop froze yaw's and roll's loops too, and at
54° of pitch they erred 2× the PID's). Bumpless start: the correction fades in over `fade_s`.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are

from ..config import ANTIWINDUP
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


def observer_gain(A: np.ndarray, C: np.ndarray, r: float) -> np.ndarray:
    """The anti-windup observer's L: the steady Kalman gain of x⁺ = A x, v = C x with unit state and
    `r` output weights, so that A − L C is stable (scipy's DARE; block-diagonal when K is)."""
    n, m = A.shape[0], C.shape[0]
    P = solve_discrete_are(A.T, C.T, np.eye(n), r * np.eye(m))
    return A @ P @ C.T @ np.linalg.inv(C @ P @ C.T + r * np.eye(m))


class InnerLoop:
    def __init__(self, art: Artifact, fade_s: float = 0.2, antiwindup: str = "observer", antiwindup_r: float = 0.01):
        if antiwindup not in ANTIWINDUP:
            raise ValueError(f"antiwindup {antiwindup!r}: one of {', '.join(ANTIWINDUP)}")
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
        self.observer = antiwindup == "observer"
        self.L = observer_gain(self.A, self.C, antiwindup_r) if self.observer else None
        if self.observer:
            for i in range(3):  # K block-diagonal: so is L, but for the DARE's rounding (1e-15), zeroed
                self.L[~self._feeds[i], i] = 0.0
        self._cut = np.zeros(3)
        self._dx = np.zeros(art.order)

    def reset(self) -> None:
        """Bumpless (re)start: zero state and integral, and fade the correction in again."""
        self.x[:] = 0.0
        self.xi[:] = 0.0
        self._k = 0

    def take_state(self, other: "InnerLoop") -> None:
        """Continue where `other` (the same K) is: its state, its integral, its fade-in done."""
        self.x[:] = other.x
        self.xi[:] = other.xi
        self._k = other._k

    def step(self, e: np.ndarray, edot: np.ndarray, saturated: np.ndarray, cut: np.ndarray | None = None) -> np.ndarray:
        """Correction v (rad) for this tick. `saturated[i]` is +1/−1 when the previous command on axis i
        was cut by the limits in that direction, 0 when it went through; `cut` (observer anti-windup)
        is that command less what the limits let through, rad, on the axes of v."""
        any_cut = bool(saturated.any())
        if self.observer and any_cut:
            if cut is None:
                raise ValueError("observer anti-windup needs the cut (the command less what the limits let through)")
            # x(k) = A x(k−1) + B y(k−1) + L (realized − asked)(k−1): the term the last step could not know
            for i in range(3):  # the 1 µs rounding of an uncut axis is no cut
                self._cut[i] = cut[i] if saturated[i] else 0.0
            np.dot(self.L, self._cut, out=self._dx)
            self.x -= self._dx
        for i in range(3):
            if not saturated[i]:  # conditional integration: K's sign on ξ is the design's, not ours
                self.xi[i] += self.dt * e[i]
        y = self.y
        y[0:3], y[3:6], y[6:9] = e, edot, self.xi
        np.dot(self.C, self.x, out=self.v)
        self.v += self.D @ y
        np.dot(self.A, self.x, out=self._xn)
        self._xn += self.B @ y
        if any_cut:
            self.saturated_ticks += 1
        if any_cut and not self.observer:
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
