"""The base's sway, watched while the daemon runs: what `gspd report`'s "Base sway" section finds in a
recording (`gspd.sway.line`), on the last `WINDOW_S` of the base the loop sees, so the lab learns
live the frequency `estimator.sway_<axis>_hz` would model, and is told when the one the config
models is not the base's (a resonator 5 % off gains nothing: docs/control.md § A known sway).

The base (`Pipeline.base_observed`, each fresh frame while the loop controls) is averaged to
`RATE_HZ` (a boxcar: the anti-alias filter of the decimation; the band ends at 3 Hz) into a ring.
One axis is analysed per status (1 Hz; 0.2 ms an axis), so each is fresh every 3 s. A time gap
(the AHRS lost, SAFE) starts the window again: a periodogram across it would read the jump.
"""

from __future__ import annotations

import math

import numpy as np

from ..config import AXES
from ..sway import MIN_S, Sway, line

WINDOW_S = 30.0  # resolution 1/30 Hz; a clean line is found to a few mHz
RATE_HZ = 20.0
GAP_S = 0.5
MOVED = 0.05  # an announced line is announced again when it moves this much (relative)
GONE = 0.35  # share below which an announced sway is over (SHARE, 0.5, announces it: hysteresis)


def advice(axis: str, s: Sway, modelled_hz: float) -> str:
    """What the config should say about this axis's dominant line."""
    key = f"estimator.sway_{axis}_hz"
    if modelled_hz <= 0:
        return f"{key} = {s.frequency_hz:.3f} would model it (then `gspd design`)"
    off = abs(s.frequency_hz - modelled_hz) / modelled_hz
    if off > MOVED:
        return (f"{key} = {modelled_hz:g} is {100 * off:.0f} % off: a model more than 5 % off gains nothing; "
                f"{s.frequency_hz:.3f} would model it (then `gspd design`)")
    return f"modelled ({key} = {modelled_hz:g}, {100 * off:.1f} % off)"


class SwayWatch:
    def __init__(self, rate_hz: float, modelled_hz: tuple[float, float, float]):
        self.every = max(1, int(round(rate_hz / RATE_HZ)))
        self.n = int(round(WINDOW_S * rate_hz / self.every))
        self.t = np.zeros(self.n)
        self.x = np.zeros((self.n, 3))
        self.k = 0  # samples kept since the window started
        self._sum = np.zeros(3)
        self._sum_t = 0.0
        self._m = 0
        self._last_t = -math.inf
        self.modelled = tuple(float(f) for f in modelled_hz)
        self.lines: list[Sway | None] = [None, None, None]
        self.announced = [0.0, 0.0, 0.0]  # the frequency last announced per axis (0: none)
        self.absent_told = [False, False, False]  # a modelled sway not seen in a whole window, said once
        self._next_axis = 0

    def add(self, t: float, base: np.ndarray) -> None:
        """One fresh sample of the base (rad) at loop time `t` (s). Allocation-free; a non-finite
        sample is left out (the frame guard should never pass one; the periodogram must not see it)."""
        if not (math.isfinite(base[0]) and math.isfinite(base[1]) and math.isfinite(base[2])):
            return
        if t - self._last_t > GAP_S:
            self.k = self._m = 0
            self._sum[:] = 0.0
            self._sum_t = 0.0
        self._last_t = t
        self._sum += base
        self._sum_t += t
        self._m += 1
        if self._m == self.every:
            i = self.k % self.n
            self.t[i] = self._sum_t / self.every
            np.multiply(self._sum, 1.0 / self.every, out=self.x[i])
            self._sum[:] = 0.0
            self._sum_t = 0.0
            self._m = 0
            self.k += 1

    def span(self) -> float:
        """Seconds of base in the window."""
        m = min(self.k, self.n)
        return 0.0 if m < 2 else float(self.t[(self.k - 1) % self.n] - self.t[(self.k - m) % self.n])

    def update(self) -> list[dict]:
        """Analyse the next axis (once the window holds `MIN_S`); the events for what changed on it:
        a sway found, moved by more than `MOVED`, or gone; or, once, a modelled sway not seen in a
        whole window."""
        if self.span() < MIN_S:
            self.lines = [None, None, None]
            return []
        i = self._next_axis
        self._next_axis = (i + 1) % 3
        m = min(self.k, self.n)
        idx = np.arange(self.k - m, self.k) % self.n
        s = line(self.t[idx], self.x[idx, i])
        self.lines[i] = s
        axis, was = AXES[i], self.announced[i]
        if s.dominant and (was == 0 or abs(s.frequency_hz - was) > MOVED * was):
            self.announced[i] = s.frequency_hz
            self.absent_told[i] = False
            fields = self._fields(i)
            del fields["dominant"]  # an announced line is one
            return [{"axis": axis, **fields, "advice": advice(axis, s, self.modelled[i])}]
        if was and s.share < GONE:
            self.announced[i] = 0.0
            return [{"axis": axis, "frequency_hz": None, "share": round(s.share, 3), "modelled_hz": self.modelled[i],
                     "advice": f"the sway at {was:.3f} Hz is over"}]
        if not was and not s.dominant and self.modelled[i] > 0 and not self.absent_told[i] and self.k >= self.n:
            self.absent_told[i] = True
            return [{"axis": axis, "frequency_hz": None, "share": round(s.share, 3), "modelled_hz": self.modelled[i],
                     "advice": f"estimator.sway_{axis}_hz = {self.modelled[i]:g} is modelled, but the base has shown no sway on "
                               f"{axis} in the last {WINDOW_S:g} s"}]
        return []

    def _fields(self, i: int) -> dict:
        """Axis `i`'s latest line as the status and the events carry it."""
        s = self.lines[i]
        return {"frequency_hz": round(s.frequency_hz, 4), "amplitude_deg": round(math.degrees(s.amplitude), 3),
                "share": round(s.share, 3), "dominant": s.dominant, "modelled_hz": self.modelled[i]}

    def status(self) -> dict:
        """Per axis the latest line (null before `MIN_S` of base), for the 1 Hz status."""
        return {"window_s": round(self.span(), 1),
                **{a: None if self.lines[i] is None else self._fields(i) for i, a in enumerate(AXES)}}
