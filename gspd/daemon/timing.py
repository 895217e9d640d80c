"""Loop timing statistics in O(1) a tick and fixed memory."""

from __future__ import annotations

import numpy as np


class Timing:
    """Start jitter, compute time and frame-to-servo latency (µs) of every tick, in O(1) a tick and
    fixed memory: the last `window` ticks in ring buffers (the status's percentiles, cheap to take
    once a second in the loop) and the whole run in 10 µs histograms (the run summary, however
    long the run; a percentile over 65 k raw samples cost 5–10 ms, an overrun every second)."""

    BIN_US = 10.0
    BINS = 5000  # up to 50 ms; the last bin holds everything beyond
    KINDS = ("jitter", "compute", "latency")

    def __init__(self, window: int = 2000):
        self.n = window
        self.recent = {k: np.full(window, np.nan) for k in self.KINDS}
        self.hist = {k: np.zeros(self.BINS, dtype=np.int64) for k in self.KINDS}
        self.peak = dict.fromkeys(self.KINDS, 0.0)
        self.k = 0
        self.overruns = 0
        self.missed = 0

    def add(self, jitter_us: float, compute_us: float, latency_us: float) -> None:
        i = self.k % self.n
        for kind, v in (("jitter", jitter_us), ("compute", compute_us), ("latency", latency_us)):
            self.recent[kind][i] = v
            if v == v:  # not NaN: a tick with no fresh frame has no latency
                self.hist[kind][min(int(v / self.BIN_US), self.BINS - 1)] += 1
                if v > self.peak[kind]:
                    self.peak[kind] = v
        self.k += 1

    def _percentiles(self, kind: str, whole: bool) -> dict | None:
        if whole:
            h = self.hist[kind]
            total = int(h.sum())
            if not total:
                return None
            c = np.cumsum(h)
            at = lambda q: float((np.searchsorted(c, q * total) + 1) * self.BIN_US)  # bin's upper edge
            return {"p50": at(0.5), "p99": at(0.99), "max": float(self.peak[kind])}
        v = self.recent[kind][: min(self.k, self.n)]
        v = v[np.isfinite(v)]
        if not v.size:
            return None
        return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}

    def summary(self, whole: bool = False) -> dict:
        """p50/p99/max of the last `window` ticks, or (`whole`) of the run, to 10 µs."""
        if not self.k:
            return {}
        out = {"overruns": self.overruns, "missed_deadlines": self.missed, "ticks": self.k,
               "window": "run" if whole else min(self.k, self.n)}
        for kind in self.KINDS:
            p = self._percentiles(kind, whole)
            if p is not None:
                out[f"{kind}_us"] = p
        return out
