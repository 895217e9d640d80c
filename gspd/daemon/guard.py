"""The frame guard: which AHRS frames the loop may act on.

A frame is taken when its timestamp follows the previous one (a gap over 2 s is a flipped bit, not
time), its values are in range, and it moved no more than `estimator.max_jump_deg` a tick from the
last trusted frame — scaled up over a gap that follows a trusted frame (the platform may have moved
meanwhile), never over a gap inside a run of rejected frames: a sustained jump stays implausible
until the data comes back or the link is re-made, so a glitching AHRS never becomes the attitude the
servos chase. (A 12 ms frame gap inside a 45° jump once granted 2.4 × 20° and let the jump in.)
Every frame of a tick is judged in order: after a host stall they are the sensor's own, a stream
period apart, and a jump among them is judged over that period, not over the stall.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from firmware_protocol import yei3space as yei

from ..control.estimator import angle_gap, in_range
from ..control.euler import ContinuousYaw

MAX_TIMESTAMP_GAP_S = 2.0


class EventWindow:
    """How many events of a kind fell in the last `span` seconds, from a monotonically growing counter."""

    def __init__(self, span: float = 1.0):
        self.span = span
        self.times: collections.deque = collections.deque()
        self.seen = 0

    def update(self, total: int, now: float) -> int:
        for _ in range(total - self.seen):
            self.times.append(now)
        self.seen = max(self.seen, total)
        while self.times and self.times[0] < now - self.span:
            self.times.popleft()
        return len(self.times)

    def reset(self, total: int) -> None:
        """A new decoder: its counters start again from `total`."""
        self.seen = total

    def __len__(self) -> int:
        return len(self.times)


def framing_errors(st: yei.StreamStats) -> int:
    """What `ahrs_corrupt` counts: packets in sync whose header or checksum fails, and resyncs
    (values that are not physical count as `ahrs_implausible` instead)."""
    return st.checksum_errors + st.header_errors + st.resyncs


class FrameGuard:
    def __init__(self, dt: float, max_jump_deg: float):
        self.dt = dt
        self.max_jump = math.radians(max_jump_deg)
        self.angles, self.rates = np.zeros(3), np.zeros(3)
        self.stale = 0
        self.frame_ok = False
        self.corrupt = EventWindow()
        self.implausible = EventWindow()
        self.timestamp_jumps = 0
        self.implausible_frames = 0
        self._last_ts: int | None = None
        self._trusted = np.zeros(3)
        self._trusted_valid = False
        self._last_trusted = False  # the previous fresh frame was trusted
        self._yaw = ContinuousYaw()  # not reset with a link: the loop's yaw goes on where it was

    def new_link(self, stats: yei.StreamStats) -> None:
        """A (re)made link: a new decoder, and the sensor may come back tared differently."""
        self.stale = 0
        self._last_ts = None
        self._trusted_valid = False
        self._last_trusted = False
        self.corrupt.reset(framing_errors(stats))
        self.implausible.reset(stats.implausible)

    def update(self, frames: list[yei.Frame], stats: yei.StreamStats, now: float) -> bool:
        """This tick's frames; True when a fresh one (the newest) is to be used."""
        self.corrupt.update(framing_errors(stats), now)
        self.implausible.update(stats.implausible, now)
        if not frames:
            self.stale += 1
            return False
        self.stale = 0
        # Every frame in order, not only the newest: after a host stall the frames in between are
        # the sensor's own, one stream period apart, so a jump among them is judged over that
        # period; judged over the stall, a 45° glitch 15 ms after the last trusted frame got in.
        for f in frames:
            ts = f.timestamp_us
            gap = math.inf
            if self._last_ts is not None:
                gap = ((ts - self._last_ts) % yei.TIMESTAMP_MODULUS) * 1e-6
                if gap > MAX_TIMESTAMP_GAP_S:
                    self.timestamp_jumps += 1
                    self._last_ts = ts
                    fresh = False
                    continue
            self._last_ts = ts
            self.angles[:] = f.slots[0]
            self.rates[:] = f.slots[1]
            self.frame_ok = self._plausible(gap)
            self.angles[1] = self._yaw(self.angles[1], trusted=self.frame_ok)
            fresh = True
        return fresh

    def _plausible(self, gap: float) -> bool:
        if not in_range(self.angles, self.rates) or abs(self.angles[1]) > math.pi * 1.0001:  # the AHRS's yaw: ±π
            return False
        if self._trusted_valid:
            # after a gap the platform may have moved: but only a gap right after a trusted frame
            allowed = self.max_jump * (max(1.0, gap / self.dt) if self._last_trusted else 1.0)
            if any(angle_gap(self.angles[i], self._trusted[i]) > allowed for i in range(3)):
                self.implausible_frames += 1
                self._last_trusted = False
                return False
        self._trusted[:] = self.angles
        self._trusted_valid = self._last_trusted = True
        return True
