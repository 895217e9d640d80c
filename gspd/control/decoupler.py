"""The gimbal's kinematics between the controllers and the servos.

The gimbal stacks yaw → roll → pitch (R = Ry(ψ)·Rz(φ)·Rx(θ)) and the AHRS reports YXZ Euler angles,
so at a pitch servo angle θ a roll servo move turns the platform's roll by 1/cos θ and its yaw by
tan θ (`gspd.model.coupling`, the Jacobian J(θ) = [[1, 0, 0], [0, 1, tan θ], [0, 0, 1/cos θ]]).
Unmapped, the roll loop's gain would grow by 41 % at 45° of pitch and yaw would see every roll
move. The controllers command in platform coordinates (what the platform should do); the servos
get J(θ)⁻¹ of that, and the estimator and the controllers' memories get J(θ) of what the limits
let through, with θ the pitch servo's last commanded angle: known exactly, never a measurement.
Closed form on the hot path; a test holds it to `gspd.model.coupling`.
"""

from __future__ import annotations

import math

MAX_PITCH = math.radians(80.0)  # the Jacobian is singular at 90°; beyond 80° it is held there


class Decoupler:
    def __init__(self, enabled: bool = True):
        self.enabled = enabled

    @staticmethod
    def _trig(pitch: float) -> tuple[float, float]:
        p = min(max(pitch, -MAX_PITCH), MAX_PITCH)
        return math.cos(p), math.sin(p)

    def to_servo(self, u, pitch: float, out) -> None:
        """Servo angles for the platform-coordinate command `u` (pitch, yaw, roll), rad."""
        if not self.enabled:
            out[0], out[1], out[2] = u[0], u[1], u[2]
            return
        c, s = self._trig(pitch)
        out[0], out[1], out[2] = u[0], u[1] - s * u[2], c * u[2]

    def to_platform(self, servo, pitch: float, out) -> None:
        """The platform-coordinate command the servo angles `servo` stand for (the inverse map)."""
        if not self.enabled:
            out[0], out[1], out[2] = servo[0], servo[1], servo[2]
            return
        c, s = self._trig(pitch)
        out[0], out[1], out[2] = servo[0], servo[1] + s / c * servo[2], servo[2] / c
