"""The base's sway in a recorded run: per axis, the dominant frequency of the base motion, when it has
one, for `estimator.sway_<axis>_hz` (docs/control.md § A known sway).

The base is read as the platform's measured attitude less the commanded servo angle (what the
status's stabilization ratio is taken against; the servo's lag behind its command shifts the phase,
not the frequency). A Hann-windowed, zero-padded periodogram of it over `BAND`, its peak refined by
a parabola through the log power of the three bins around it. An axis has a sway when that peak's
line (the window's main lobe, ±2 bins) holds at least `SHARE` of the band's power and swings at
least `MIN_AMPLITUDE_DEG`, and that peak is one of the whole spectrum (a turn of the vehicle, a
step in yaw, spreads its power as 1/f: its strongest bin in the band is the band's edge, with more
below it; on the demo walker's 15° turn, 30 s read as a 0.204 Hz "line" with 59 % of the band); broadband motion (vibration, a walker's steps of varying pace) has none,
and then no frequency is suggested. (The amplitude floor: a base swaying on pitch and roll moves the
Euler yaw at their sum and difference frequencies, 0.18° at 2.0 Hz on 4° and 5° at 1.2 and 0.8 Hz,
half the band's power, not worth a model.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft

BAND = (0.2, 3.0)  # Hz: below, the base's ramp model predicts it well over the MPC's horizon; above, the config's bound
SHARE = 0.5  # of the band's power in the line, for a sway
MIN_AMPLITUDE_DEG = 0.5  # a line this small is not worth its model: the loops' error is larger
MIN_S = 10.0  # a recording shorter than this has too few periods of the band's slow end to tell
PAD = 16  # zero padding: the periodogram on a 16× finer grid than its resolution


@dataclass(frozen=True)
class Sway:
    """One axis: the dominant line in BAND (Hz), its amplitude (rad) and share of the band's power."""

    frequency_hz: float
    amplitude: float
    share: float
    resolution_hz: float  # 1 / duration: two lines closer than this are one
    peak: bool = True  # a maximum of the whole spectrum, not the band's edge on a slower motion's skirt

    @property
    def dominant(self) -> bool:
        return self.peak and self.share >= SHARE and self.amplitude >= math.radians(MIN_AMPLITUDE_DEG)


def uniform(t: np.ndarray, x: np.ndarray) -> tuple[float, np.ndarray]:
    """`x` resampled on a uniform grid at the median step of `t` (telemetry can miss ticks)."""
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1], dt)
    return dt, np.interp(grid, t, x)


def line(t: np.ndarray, x: np.ndarray) -> Sway:
    """The strongest line of `x` (sampled at times `t`, s) in BAND."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    duration = float(t[-1] - t[0])
    if duration < MIN_S:
        raise ValueError(f"{duration:.1f} s of base motion: a sway needs at least {MIN_S:g} s to tell")
    dt, y = uniform(t, x)
    n = len(y)
    k = np.arange(n)
    y = y - np.polyval(np.polyfit(k, y, 1), k)  # a drift or a slow turn is no sway
    win = np.hanning(n)
    m = scipy.fft.next_fast_len(PAD * n, real=True)  # 16 × a prime length took 1.2 ms, a fast one 0.05 ms
    spec = np.fft.rfft(y * win, m)
    freq = np.fft.rfftfreq(m, dt)
    power = np.abs(spec) ** 2
    band = (freq >= BAND[0]) & (freq <= min(BAND[1], 0.5 / dt))
    total = float(power[band].sum())
    if total <= 0.0:
        return Sway(0.0, 0.0, 0.0, 1.0 / duration)
    idx = np.flatnonzero(band)
    j = int(idx[np.argmax(power[band])])
    peak = bool(power[j] >= power[j - 1] and (j + 1 == len(power) or power[j] >= power[j + 1]))
    a, b, c = np.log(power[j - 1:j + 2] + 1e-300)
    shift = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) < 0 else 0.0
    f = float(freq[j] + shift * (freq[1] - freq[0]))
    lobe = band & (np.abs(freq - f) <= 2.0 / (n * dt))
    amp = 2.0 * math.sqrt(float(power[j])) / float(win.sum())
    return Sway(f, amp, float(power[lobe].sum()) / total, 1.0 / duration, peak)
