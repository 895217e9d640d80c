"""The tick schedule: absolute deadlines (no drift), phase-locked to the AHRS frames, overruns
skipped (never burst through) and counted. Pure arithmetic on times the loop measures."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class TickOutcome:
    missed: int  # deadlines skipped because the tick ran past them (0: on time)


class TickScheduler:
    LOCK_GAIN, LOCK_STEP, MARGIN = 0.05, 5e-5, 3e-4  # ticks start ~0.3 ms after a frame lands

    def __init__(self, period: float, start: float):
        self.period = period
        self.deadline = start

    def finished(self, end: float, arrival: float | None, locked: bool) -> TickOutcome:
        """The tick that started at `deadline` ended at `end`; a frame landed at `arrival`. Moves the
        deadline on: one period, nudged toward frame arrival + margin (the AHRS clock sets the rhythm)
        when `locked`, and past every deadline the tick overran."""
        period = self.period
        this = self.deadline
        self.deadline += period
        if arrival is not None and locked:
            err = (arrival + self.MARGIN) - this
            err -= period * round(err / period)
            nudged = self.deadline + max(-self.LOCK_STEP, min(self.LOCK_STEP, self.LOCK_GAIN * err))
            if nudged > end:  # never pull the next deadline into this tick: that would hide an overrun
                self.deadline = nudged
        if end > self.deadline:
            missed = math.ceil((end - self.deadline) / period)
            self.deadline += missed * period
            return TickOutcome(missed)
        return TickOutcome(0)
