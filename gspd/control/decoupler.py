"""The gimbal's kinematics between the controllers and the servos: the pitch schedule's law.

The gimbal stacks yaw → roll → pitch (R = Ry(ψ)·Rz(φ)·Rx(θ)) on a base that pitches by β, and the
AHRS reports YXZ Euler angles. At a pitch servo angle θ (platform pitch P = θ + β), a yaw or roll
servo move turns the platform's Euler (yaw, roll) by

    J = (1 / cos P) · [[cos θ, sin θ], [sin β, cos β]]      (yaw servo, roll servo columns)

which is `gspd.model.coupling` when β = 0: roll by 1/cos θ, yaw by tan θ. Unmapped, the roll loop's
gain would double at 60° of pitch and yaw would see every roll move. The controllers command in
platform coordinates (what the platform should do); the servos get J⁻¹ of that,

    servo_yaw = cos β · u_yaw − sin θ · u_roll,   servo_roll = −sin β · u_yaw + cos θ · u_roll,

and the estimator and the controllers' memories get J of what the limits let through. θ is the pitch
servo's last commanded angle (known exactly, never a measurement), β the estimator's base-pitch
estimate (its pitch disturbance state: filtered, delay-compensated). With it the coupled loop the
controllers see is the level one at every pitch: this closed form is the inner loop's gain schedule
on pitch, exact where interpolated point designs would approximate it (docs/control.md §
"Gains scheduled on pitch"; `gspd.design.schedule` verifies the frozen loops on a pitch grid).
Closed form on the hot path; tests hold it to the plant's kinematics.
"""

from __future__ import annotations

import math

MAX_PITCH = math.radians(80.0)  # the Jacobian is singular at 90°; beyond 80° it is held there


def _clamp(p: float) -> float:
    return min(max(p, -MAX_PITCH), MAX_PITCH)


class Decoupler:
    def __init__(self, enabled: bool = True):
        self.enabled = enabled

    @staticmethod
    def _trig(pitch: float, base_pitch: float) -> tuple[float, float, float, float]:
        p = _clamp(pitch)
        b = _clamp(p + base_pitch) - p  # the platform's pitch held within ±MAX_PITCH too
        return math.cos(p), math.sin(p), math.cos(b), math.sin(b)

    def to_servo(self, u, pitch: float, out, base_pitch: float = 0.0) -> None:
        """Servo angles for the platform-coordinate command `u` (pitch, yaw, roll), rad, at the pitch
        servo angle `pitch` and the base pitch `base_pitch`."""
        if not self.enabled:
            out[0], out[1], out[2] = u[0], u[1], u[2]
            return
        c, s, cb, sb = self._trig(pitch, base_pitch)
        out[0], out[1], out[2] = u[0], cb * u[1] - s * u[2], -sb * u[1] + c * u[2]

    def to_platform(self, servo, pitch: float, out, base_pitch: float = 0.0) -> None:
        """The platform-coordinate command the servo angles `servo` stand for (the inverse map)."""
        if not self.enabled:
            out[0], out[1], out[2] = servo[0], servo[1], servo[2]
            return
        c, s, cb, sb = self._trig(pitch, base_pitch)
        det = c * cb - s * sb  # cos(θ + β) = cos P > 0
        out[0], out[1], out[2] = servo[0], (c * servo[1] + s * servo[2]) / det, (sb * servo[1] + cb * servo[2]) / det
