"""Whether the AHRS's heading moves with the yaw servo, watched while the daemon runs.

With `ahrs.compass` on, the filter takes its heading from the magnetometer, and a magnet near the
sensor (a servo motor's, the bench's steel) pulls it as the yaw servo turns the sensor past it. The
loop then holds the wrong heading: a pointing error that no error, rate or fault shows. The gyro is
not pulled, so over a window in which the yaw servo turned, the heading's change must be the gyro's
integrated yaw rate; what differs (beyond the gyro's noise and bias, a few tenths of a degree in
`WINDOW_S`) is the compass. Said once a run, as a `heading` event with the line to set.

Per fresh frame the heading's step less the gyro's Euler yaw rate (the pipeline's,
`Pipeline.euler_rates`) times the step's time adds to the current block's gap; each status (1 Hz)
closes a block. A time gap (the AHRS lost, SAFE) starts the window again.
"""

from __future__ import annotations

import math
from collections import deque

WINDOW_S = 10.0
GAP_S = 0.5  # frames further apart than this start the window again
LIMIT_DEG = 2.0  # heading less gyro over the window: the gyro's noise and bias stay under 0.3° in 10 s
MIN_TURN_DEG = 5.0  # the yaw servo's travel in the window for the difference to be the servo's magnet


class HeadingWatch:
    def __init__(self) -> None:
        self._last_t = -math.inf
        self._last_yaw = 0.0
        self._gap = 0.0  # rad, this block
        self._lo, self._hi = math.inf, -math.inf  # the yaw servo's range this block, rad
        self._t0 = math.inf  # when this block's first frame came
        self.blocks: deque[tuple[float, float, float, float]] = deque()  # (start t, gap, servo lo, servo hi)
        self.told = False

    def add(self, t: float, yaw: float, yaw_rate: float, servo_yaw: float) -> None:
        """One fresh frame at loop time `t` (s): the heading `yaw` (continuous, rad), the gyro's Euler
        yaw rate (rad/s) and the yaw servo's angle (rad). Allocation-free."""
        if not (math.isfinite(yaw) and math.isfinite(yaw_rate)):
            return
        dt = t - self._last_t
        if dt > GAP_S:
            self.blocks.clear()
            self._gap, self._lo, self._hi = 0.0, math.inf, -math.inf
        else:
            self._gap += (yaw - self._last_yaw) - yaw_rate * dt
        if self._t0 == math.inf or dt > GAP_S:
            self._t0 = t
        self._last_t, self._last_yaw = t, yaw
        self._lo, self._hi = min(self._lo, servo_yaw), max(self._hi, servo_yaw)

    def update(self) -> list[dict]:
        """Close the block (at the status); the `heading` event's fields, once a run, when the
        window's heading moved more than its gyro while the yaw servo turned."""
        if self._t0 == math.inf:
            return []
        self.blocks.append((self._t0, self._gap, self._lo, self._hi))
        self._gap, self._lo, self._hi, self._t0 = 0.0, math.inf, -math.inf, math.inf
        while self.blocks and self.blocks[-1][0] - self.blocks[0][0] >= WINDOW_S:
            self.blocks.popleft()
        if self.told or len(self.blocks) < 2:
            return []
        gap = math.degrees(sum(b[1] for b in self.blocks))
        turn = math.degrees(max(b[3] for b in self.blocks) - min(b[2] for b in self.blocks))
        span = self._last_t - self.blocks[0][0]
        if abs(gap) <= LIMIT_DEG or turn < MIN_TURN_DEG:
            return []
        self.told = True
        return [{"heading_less_gyro_deg": round(gap, 2), "yaw_servo_turn_deg": round(turn, 1), "seconds": round(span, 1),
                 "advice": f"the AHRS's heading moved {gap:+.1f}° more than its gyro turned in the last {span:.0f} s, "
                           f"while the yaw servo turned through {turn:.0f}°: a magnet near the sensor (a servo motor's, "
                           "steel) pulls its compass, and the loop holds the heading it pulls: set ahrs.compass = false "
                           "(the heading is then the gyro's, drifting by its bias)"}]
