"""The reference generator between the commands and the pipeline: where the camera should point.

Per axis a mode and a target, with the semantics of the MAVLink gimbal protocol v2
(GIMBAL_DEVICE_SET_ATTITUDE) and the STorM32 / SimpleBGC follow modes:

- lock: hold an earth-frame angle (ROLL_LOCK, PITCH_LOCK, YAW_LOCK / YAW_IN_EARTH_FRAME);
- follow: an angle relative to the vehicle, the base attitude as the estimator sees it
  (YAW_IN_VEHICLE_FRAME), through a dead band, a low-pass filter and at a bounded follow speed
  (STorM32 / SimpleBGC's dead band, follow LPF and follow speed): the camera follows the vehicle's
  turns and not its vibration;
- rate: move at a commanded rate until the travel limit, and hold where it is when the rate
  commands stop for `rate_timeout_s`.

Targets are clamped to the travel limits (a lock's earth angle, a follow's offset from the
vehicle: a vehicle that turns past the limit is still followed; a yaw lock's heading, which has no
level, its pan from the vehicle's nose), and the goal to within the servo's reach of the
base (what the pulse range lets the servo turn: a goal past it is held at the edge as the base
moves). The reference moves to them on a time-optimal profile
with bounded rate and acceleration (an analytic trapezoid, re-planned when the target moves), so
the MPC always sees a smooth, feasible horizon. A follow's profile is of its offset, on top of the
follow centre (the filtered vehicle angle, itself bounded in rate and acceleration), so a vehicle's
small motions never re-plan it: `__call__(t)` and `horizon(ts)` evaluate that
profile, at any time, with no allocation per call beyond the result. Sans-I/O: no clock, no zenoh;
the daemon calls `update(t, base)` once a tick. Radians and seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LOCK, FOLLOW, RATE = "lock", "follow", "rate"
YAW = 1  # the axes in AXES order (pitch, yaw, roll)


@dataclass
class Profile:
    """Time-optimal move of one axis from (p0, v0) at t0 to rest at p1: accelerate, cruise, brake."""

    t0: float = 0.0
    p0: float = 0.0
    v0: float = 0.0
    p1: float = 0.0
    s: float = 1.0
    a1: float = 0.0  # signed acceleration of the first phase (along s)
    vp: float = 0.0  # peak speed along s
    t1: float = 0.0
    t2: float = 0.0
    t3: float = 0.0
    amax: float = 1.0

    @classmethod
    def plan(cls, t0: float, p0: float, v0: float, p1: float, vmax: float, amax: float) -> "Profile":
        stop = p0 + v0 * abs(v0) / (2 * amax)  # where braking now ends
        s = 1.0 if p1 >= stop else -1.0
        d, u0 = s * (p1 - p0), s * v0
        vp = min(vmax, math.sqrt(max(amax * d + 0.5 * u0 * u0, 0.0)))
        a1 = amax if vp >= u0 else -amax
        t1 = abs(vp - u0) / amax
        d1 = (vp * vp - u0 * u0) / (2 * a1)
        t3 = vp / amax
        d3 = vp * vp / (2 * amax)
        t2 = max(0.0, (d - d1 - d3) / vp) if vp > 0 else 0.0
        return cls(t0, p0, v0, p1, s, a1, vp, t1, t2, t3, amax)

    @property
    def duration(self) -> float:
        """From t0 to rest at p1, s."""
        return self.t1 + self.t2 + self.t3

    def at(self, t: float) -> tuple[float, float]:
        tau = t - self.t0
        s, u0 = self.s, self.s * self.v0
        if tau <= 0:
            return self.p0, self.v0
        if tau < self.t1:
            return self.p0 + s * (u0 * tau + 0.5 * self.a1 * tau * tau), s * (u0 + self.a1 * tau)
        p = self.p0 + s * (u0 * self.t1 + 0.5 * self.a1 * self.t1 * self.t1)
        tau -= self.t1
        if tau < self.t2:
            return p + s * self.vp * tau, s * self.vp
        p += s * self.vp * self.t2
        tau -= self.t2
        if tau < self.t3:
            return p + s * (self.vp * tau - 0.5 * self.amax * tau * tau), s * (self.vp - self.amax * tau)
        return self.p1, 0.0


@dataclass(frozen=True)
class Limits:
    travel: tuple[float, float, float]  # |target| per axis, rad
    vmax: float  # rad/s
    amax: float  # rad/s²
    rate_timeout_s: float
    reach: tuple[float, float, float] = (math.inf, math.inf, math.inf)  # |goal − base| per axis, rad: the servo's
    follow_hz: float = 2.0  # the follow filter's corner (commands.follow_lpf_hz), Hz


class ReferenceGenerator:
    """The commanded target per axis and the smooth reference that reaches it."""

    def __init__(self, limits: Limits):
        self.lim = limits
        self.mode = [LOCK, FOLLOW, LOCK]  # level, yaw with the vehicle (MAVLink's default gimbal)
        self.target = np.zeros(3)  # the target as commanded: earth frame (lock), offset from the vehicle (follow)
        self.goal = np.zeros(3)  # the earth-frame angle the reference settles at
        self.deadband = np.zeros(3)
        self.follow_speed = np.full(3, math.inf)
        self.follow_hz = np.full(3, limits.follow_hz)
        self.center = np.zeros(3)  # follow: the vehicle angle the camera follows (dead band applied)
        self.rate = np.zeros(3)
        self._rate_until = np.zeros(3)
        self._vmax = np.full(3, limits.vmax)
        self._prof = [Profile() for _ in range(3)]  # earth frame; a follow's: its offset from the centre
        self._c, self._cd = np.zeros(3), np.zeros(3)  # follow: the filtered centre and its rate (0 otherwise)
        self._off = np.zeros(3)  # follow: the offset the profile goes to
        self._base = np.zeros(3)
        self._t = 0.0
        self._started = False
        self._r, self._rd = np.zeros(3), np.zeros(3)  # __call__'s result, reused

    # ---- commands (control thread) ------------------------------------------------------------
    def clamp(self, i: int, angle: float, earth: bool = True) -> float:
        """A goal within the travel limit (`earth`: an earth-frame angle; a follow's goal has its
        offset clamped instead) and within the servo's reach of the base. A yaw is a heading: taken
        on the vehicle's turn (its yaw is continuous, ContinuousYaw), and its limit is the pan from
        the vehicle's heading (an earth-frame ±limit would keep a rig facing south from pointing ahead)."""
        lim, reach, base = self.lim.travel[i], self.lim.reach[i], self._base[i]
        if earth:
            angle = base + min(max(self.pan(angle), -lim), lim) if i == YAW else min(max(angle, -lim), lim)
        return min(max(angle, base - reach), base + reach)

    def pan(self, heading: float) -> float:
        """A heading's turn from the vehicle's, within ±π (rad)."""
        return (heading - self._base[YAW] + math.pi) % (2.0 * math.pi) - math.pi

    def past_travel(self, i: int, angle: float, earth: bool) -> bool:
        """Whether `angle` (an earth-frame one, or an offset from the vehicle) is past the travel limit."""
        return abs(self.pan(angle) if earth and i == YAW else angle) > self.lim.travel[i]

    def _rate_edge(self, i: int) -> float:
        """Where a rate command runs to: the travel limit its way (yaw's: from the vehicle's heading)."""
        edge = math.copysign(self.lim.travel[i], self.rate[i])
        return self._base[i] + edge if i == YAW else edge

    def follow_goal(self, i: int, offset: float, center: float | None = None) -> float:
        """Where a follow at `offset` from the vehicle settles (earth frame): the offset within the
        travel limit, the angle within the servo's reach of the base."""
        lim = self.lim.travel[i]
        c = self.center[i] if center is None else center
        return self.clamp(i, c + min(max(offset, -lim), lim), earth=False)

    @property
    def base(self) -> np.ndarray:
        """The vehicle's attitude as of the last `update` (rad)."""
        return self._base

    def reach_taken(self, i: int) -> float:
        """On a locked axis whose base is itself beyond the servo's reach, how far the goal held at the
        reach's edge is from the (travel-clamped) target, rad; 0 otherwise. A target an operator put out
        of reach of a base within it is not counted: that is the edge doing its job; nor is yaw, which
        has no level (a heading out of reach is the operator's)."""
        if i == YAW or self.mode[i] != LOCK or abs(self._base[i]) <= self.lim.reach[i]:
            return 0.0
        lim = self.lim.travel[i]
        return abs(min(max(self.target[i], -lim), lim) - self.goal[i])

    def reachable(self, i: int, angle: float) -> bool:
        """Whether an earth-frame goal of `angle` is within the servo's reach from the base now (a yaw:
        on the vehicle's turn)."""
        return abs(self.pan(angle) if i == YAW else angle - self._base[i]) <= self.lim.reach[i]

    def set_axis(self, i: int, mode: str, angle: float = 0.0, *, deadband: float = 0.0, speed: float = math.inf,
                 lpf_hz: float | None = None) -> None:
        """Lock axis i at an earth angle, or follow the vehicle at an offset (dead band, follow speed,
        follow filter corner; None: commands.follow_lpf_hz). The reference goes on from where it is."""
        p, v = self._now(i)
        if mode == FOLLOW:
            self.deadband[i], self.follow_speed[i] = deadband, speed
            self.follow_hz[i] = self.lim.follow_hz if lpf_hz is None else lpf_hz
            if self.mode[i] != FOLLOW:  # follow the vehicle from where it is now, the offset's profile from here
                self.center[i] = self._c[i] = self._base[i]
                self._cd[i] = 0.0
        else:
            self._c[i] = self._cd[i] = 0.0
        self.mode[i] = mode
        self.target[i] = angle
        self._vmax[i] = self.lim.vmax
        self._plan(i, p, v)

    def set_rate(self, i: int, rate: float) -> None:
        """Move axis i at `rate` (rad/s, bounded by vmax) toward its travel limit; a rate of 0 holds."""
        p, v = self._now(i)
        self._c[i] = self._cd[i] = 0.0
        self.mode[i] = RATE
        self.rate[i] = max(-self.lim.vmax, min(self.lim.vmax, rate))
        self._rate_until[i] = self._t + self.lim.rate_timeout_s
        self._plan(i, p, v)

    def hold(self, i: int) -> None:
        """Lock axis i where its reference is now (a follow switched off: the camera stays put)."""
        self.set_axis(i, LOCK, self._now(i)[0])

    # ---- per tick -----------------------------------------------------------------------------
    def update(self, t: float, base: np.ndarray) -> None:
        """Once a tick: the vehicle's attitude (the estimator's base), the follow centres, rate timeouts."""
        dt = t - self._t if self._started else 0.0
        self._t = t
        self._base[:] = base
        if not self._started:
            self.center[:] = base
            for i in range(3):
                if self.mode[i] == FOLLOW:
                    self._c[i] = base[i]
            self._started = True
        for i in range(3):
            if self.mode[i] == FOLLOW:
                self._follow(i, dt)
                off = self.follow_goal(i, self.target[i], self._c[i]) - self._c[i]
                self.goal[i] = self.follow_goal(i, self.target[i])
                if abs(off - self._off[i]) > 1e-9:  # at the servo's edge: the offset moves with the base
                    self._replan(i)
            elif self.mode[i] == RATE and self.rate[i] != 0.0 and t >= self._rate_until[i]:
                self.rate[i] = 0.0  # the rate commands stopped: hold
                self._replan(i)
            elif self.lim.reach[i] < math.inf or i == YAW:  # a goal at the servo's (or the pan's) edge moves with the base
                want = self.target[i] if self.mode[i] == LOCK else (self._rate_edge(i) if self.rate[i] else self.goal[i])
                goal = self.clamp(i, want, earth=self.mode[i] == LOCK or not self.rate[i])
                if abs(goal - self.goal[i]) > 1e-9:
                    self._replan(i, goal)

    def _follow(self, i: int, dt: float) -> None:
        """The follow centre: the vehicle angle through the dead band, then a critically damped
        second-order low-pass at follow_hz, its rate within the follow speed and vmax and slow
        enough to stop at the centre, its acceleration within amax (no overshoot, whatever the
        parameters did mid-move). Its lag behind a vehicle turning at w is 2w / (2π follow_hz)."""
        err = self._base[i] - self.center[i]
        db = self.deadband[i]
        if abs(err) > db:
            self.center[i] += err - math.copysign(db, err)
        w = 2.0 * math.pi * self.follow_hz[i]
        amax, vmax = self.lim.amax, min(self.follow_speed[i], self.lim.vmax)
        acc = w * w * (self.center[i] - self._c[i]) - 2.0 * w * self._cd[i]
        cd = self._cd[i] + max(-amax, min(amax, acc)) * dt
        e = self.center[i] - self._c[i]
        ad = amax * dt  # the fastest rate from which braking at amax, one tick at a time, ends at the centre:
        stop = math.sqrt(ad * ad + 2.0 * amax * abs(e)) - ad if cd * e > 0 else math.inf  # v·dt + v²/(2·amax) = |e|
        top = min(vmax, stop)
        if abs(cd) > top:  # past the follow speed, or too fast to stop (a lowered speed or corner): down, at amax
            cd = math.copysign(max(top, abs(self._cd[i]) - amax * dt), cd)
        self._cd[i] = cd
        self._c[i] += cd * dt

    def _now(self, i: int) -> tuple[float, float]:
        """The reference of axis i now (earth frame): angle, rate."""
        p, v = self._prof[i].at(self._t)
        return p + self._c[i], v + self._cd[i]

    def _replan(self, i: int, goal: float | None = None) -> None:
        self._plan(i, *self._now(i), goal)

    def _plan(self, i: int, p: float, v: float, goal: float | None = None) -> None:
        """Re-plan axis i's profile from the reference (p, v) now, earth frame (a follow's: to its offset)."""
        if self.mode[i] == FOLLOW:
            c = self._c[i]
            self.goal[i] = self.follow_goal(i, self.target[i])
            self._off[i] = off = self.follow_goal(i, self.target[i], c) - c
            self._prof[i] = Profile.plan(self._t, p - c, v - self._cd[i], off, self._vmax[i], self.lim.amax)
            return
        if self.mode[i] == RATE:
            if self.rate[i] == 0.0:
                goal = p + v * abs(v) / (2 * self.lim.amax)  # brake and hold where that ends
                self._vmax[i] = self.lim.vmax
            else:
                goal = self._rate_edge(i)
                self._vmax[i] = abs(self.rate[i])
        elif goal is None:
            goal = self.target[i]
        self.goal[i] = goal = self.clamp(i, goal, earth=self.mode[i] != RATE or self.rate[i] == 0.0)
        self._prof[i] = Profile.plan(self._t, p, v, goal, self._vmax[i], self.lim.amax)

    # ---- the pipeline's Reference -------------------------------------------------------------
    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(r, ṙ) at `t`, in two arrays the next call reuses (the hot path allocates nothing; copy to keep)."""
        r, rd = self._r, self._rd
        for i in range(3):
            p, v = self._prof[i].at(t)
            cd = self._cd[i]
            r[i], rd[i] = p + self._c[i] + cd * (t - self._t), v + cd
        return r, rd

    def horizon(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reference at the times `ts` (3 × len(ts)): the profile, the target held, a follow's
        centre going on at its rate."""
        r, rd = np.empty((3, len(ts))), np.empty((3, len(ts)))
        for i in range(3):
            at, c, cd = self._prof[i].at, self._c[i], self._cd[i]
            for k, t in enumerate(ts):
                p, v = at(t)
                r[i, k], rd[i, k] = p + c + cd * (t - self._t), v + cd
        return r, rd

    def state(self) -> dict:
        """For the telemetry: per axis the mode and the commanded goal (earth frame, rad)."""
        return {"modes": list(self.mode), "target": [float(g) for g in self.goal]}
