"""Fault injection inside the daemon ([[inject]]): the faults no byte on a wire can cause, through
the real paths (PX4's failure-injection precedent). Empty on a rig; announced when it is not."""

from __future__ import annotations

import time


class Injector:
    def __init__(self, schedule: list[dict]):
        self.schedule = list(schedule)
        self._starved = False

    def __bool__(self) -> bool:
        return bool(self.schedule)

    def active(self, kind: str, t: float) -> dict | None:
        for f in self.schedule:
            if f["kind"] == kind and f["at"] <= t < f["at"] + f["duration"]:
                return f
        return None

    def apply(self, pipeline, t: float) -> None:
        """A starved solver (one OSQP iteration a solve), a tick stretched by `overrun_ms`."""
        starve = self.active("solver", t) is not None and pipeline.double
        if starve != self._starved:
            pipeline.mpc.starve(starve)
            self._starved = starve
        f = self.active("overrun", t)
        if f is not None:
            end = time.perf_counter() + f["overrun_ms"] * 1e-3
            while time.perf_counter() < end:
                pass
