"""The last gate before bytes: servo angle → pulse width, clamped to the channel's range, slew-limited
per tick, and never non-finite. Nothing reaches the SSC-32 without passing here."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import AXES, Config


@dataclass
class LimitStats:
    clamped: int = 0
    slewed: int = 0
    non_finite: int = 0


def servo_reach(cfg: Config) -> tuple[float, float, float]:
    """Per axis the largest servo angle either way the pulse range allows (rad): 900–2100 µs about
    1500 µs at 1000 µs per 90° is ±54°."""
    out = []
    for a in AXES:
        s = cfg["servos"][a]
        out.append(min(s["pulse_max_us"] - s["center_us"], s["center_us"] - s["pulse_min_us"]) / s["us_per_rad"])
    return tuple(out)


class Limits:
    def __init__(self, cfg: Config):
        dt = 1.0 / cfg["loop"]["rate_hz"]
        sv = [cfg["servos"][a] for a in AXES]
        self.channels = [s["channel"] for s in sv]
        self.center = [s["center_us"] for s in sv]
        self.scale = [s["direction"] * s["us_per_rad"] for s in sv]
        self.lo = [s["pulse_min_us"] for s in sv]
        self.hi = [s["pulse_max_us"] for s in sv]
        # The servo cannot follow faster than its slew (seed 003 Table 2): bound the command's rate too.
        self.step = [math.radians(s["slew_deg_s"]) * s["us_per_rad"] * dt for s in sv]
        # Dither (controller.dither): a servo ignores a pulse change within its dead band, so a loop
        # with integral action hunts around the position it cannot reach (a 3 Hz limit cycle of ±4 µs
        # at a 4 µs dead band). Alternating ±a each SSC-32 frame, 2a above the dead band, moves the
        # servo every frame; its mechanics average the frame-rate square wave (25 Hz) to the command.
        on = cfg["controller"]["dither"]
        self.dither = [math.floor(s["deadband_us"] / 2) + 1 if on and s["deadband_us"] > 0 else 0 for s in sv]
        self.frame_s = cfg["servo"]["frame_ms"] * 1e-3
        self.last = list(self.center)  # the pulses last commanded (undithered); the safe pose sets it before the first tick
        self.cut = [0, 0, 0]  # per axis: +1 / −1 when the slew or the range cut the last command down / up, else 0
        self.stats = LimitStats()

    def pulse_of(self, axis: int, angle: float) -> float:
        return self.center[axis] + self.scale[axis] * angle

    def angle_of(self, axis: int, pulse: float) -> float:
        return (pulse - self.center[axis]) / self.scale[axis]

    def apply(self, angles, out: list[int], t: float | None = None) -> list[int]:
        """Servo angles (rad) → integer pulses (µs) into `out`; the realized angles are `realized()`,
        and `cut` says on which axes the slew or the range (not the rounding to 1 µs) cut the command:
        what the controllers' anti-windup must see. With the loop's time `t` (s) the pulses carry the
        dither, within the range too; `last` and `realized()` stay the undithered command."""
        st = self.stats
        sign = 0 if t is None else (1 if math.floor(t / self.frame_s) % 2 else -1)
        for i in range(3):
            a = angles[i]
            last = self.last[i]
            if not math.isfinite(a):
                st.non_finite += 1
                pw = last
            else:
                pw = self.pulse_of(i, a)
            want = pw
            if pw > last + self.step[i]:
                pw, st.slewed = last + self.step[i], st.slewed + 1
            elif pw < last - self.step[i]:
                pw, st.slewed = last - self.step[i], st.slewed + 1
            if pw > self.hi[i]:
                pw, st.clamped = self.hi[i], st.clamped + 1
            elif pw < self.lo[i]:
                pw, st.clamped = self.lo[i], st.clamped + 1
            # the sign in angle terms: the pulse scale may be negative (servos.<axis>.direction = -1)
            self.cut[i] = 0 if pw == want else (1 if (want - pw) * self.scale[i] > 0 else -1)
            p = int(round(pw))
            p = min(max(p, int(math.ceil(self.lo[i]))), int(math.floor(self.hi[i])))
            self.last[i] = p
            if sign and self.dither[i]:
                p = min(max(p + sign * self.dither[i], int(math.ceil(self.lo[i]))), int(math.floor(self.hi[i])))
            out[i] = p
        return out

    def realized(self, axis: int) -> float:
        """The angle the last pulse commands (what the plant actually receives), rad."""
        return self.angle_of(axis, self.last[axis])
