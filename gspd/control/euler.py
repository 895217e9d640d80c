"""Euler-angle rates from the gyro's body rates: what the controllers' rate inputs must be.

The AHRS reports its attitude as YXZ Euler angles (R = Ry(ψ)·Rx(θ)·Rz(φ), protocols.md §1.7) and its
rates as the gyro's body-frame angular velocity ω (x, y, z). The controllers model each axis's angle
and its derivative, so they need (θ̇, ψ̇, φ̇), not ω. Level, the two agree; at pitch θ they do not:
ω_y = ψ̇·cos θ (ψ̇ read off ω_y alone is short by 1/cos θ: half at 60°) and ω_z = φ̇ − ψ̇·sin θ (roll
sees yaw's rate). Inverting ω = Rz(φ)ᵀ·(Rx(θ)ᵀ·ψ̇·ŷ + θ̇·x̂) + φ̇·ẑ:

    w = Rz(φ)·ω;  θ̇ = w_x;  ψ̇ = w_y / cos θ;  φ̇ = w_z + ψ̇·sin θ

singular at θ = ±90° (gimbal lock), so θ is held within ±MAX_PITCH, as the decoupler holds it. Closed
form and allocation-free (it runs every tick); a test holds it to `sim.plant.euler_body_rates`.
"""

from __future__ import annotations

import math

from .decoupler import MAX_PITCH


def rates_from_gyro(angles, gyro, out) -> None:
    """Write (pitch, yaw, roll) angle rates, rad/s, into `out` from the YXZ Euler `angles` (pitch,
    yaw, roll), rad, and the gyro's body rates `gyro` (x, y, z), rad/s."""
    p = min(max(angles[0], -MAX_PITCH), MAX_PITCH)
    cp, sp = math.cos(p), math.sin(p)
    cr, sr = math.cos(angles[2]), math.sin(angles[2])
    wx = cr * gyro[0] - sr * gyro[1]
    wy = sr * gyro[0] + cr * gyro[1]
    yaw_rate = wy / cp
    out[0], out[1], out[2] = wx, yaw_rate, gyro[2] + yaw_rate * sp


def matrix_yxz(y: float, x: float, z: float) -> list[list[float]]:
    """Ry(y)·Rx(x)·Rz(z) in closed form: the AHRS's YXZ decomposition (and the virtual base's), as rows."""
    cy, sy, cx, sx, cz, sz = math.cos(y), math.sin(y), math.cos(x), math.sin(x), math.cos(z), math.sin(z)
    return [[cy * cz + sy * sx * sz, sy * sx * cz - cy * sz, sy * cx],
            [cx * sz, cx * cz, -sx],
            [cy * sx * sz - sy * cz, sy * sz + cy * sx * cz, cy * cx]]


def euler_yxz(m) -> tuple[float, float, float]:
    """(yaw, pitch, roll) of R = Ry(yaw)·Rx(pitch)·Rz(roll): scipy's as_euler("YXZ") in closed form,
    for the lockstep loop and the AHRS mount's per-frame turn, where Rotation's per-call cost (≈ 50 µs)
    was 15 % of a run. From
    R[1, 2] = −sin p, (R[0, 2], R[2, 2]) = cos p·(sin y, cos y), (R[1, 0], R[1, 1]) = cos p·(sin r,
    cos r); pitch by atan2, accurate up to ±90°; at gimbal lock (cos p < 1e-8) yaw takes the whole
    rotation about the vertical and roll is 0, scipy's convention (within 1e-7 of the rotation there)."""
    sp, cp = -m[1][2], math.hypot(m[0][2], m[2][2])
    pitch = math.atan2(sp, cp)
    if cp > 1e-8:  # below, yaw and roll from entries of size cos p would carry rounding of 1e-16 / cos p
        return math.atan2(m[0][2], m[2][2]), pitch, math.atan2(m[1][0], m[1][1])
    return math.atan2(-m[2][0], m[0][0]), pitch, 0.0


class ContinuousYaw:
    """The AHRS's yaw made continuous. Its yaw is the sensor's heading in (−π, π] (magnetic north,
    unless tared): a rig facing south reads ±π, and every crossing was a 2π jump to the estimator,
    which resynced and took the loop to SAFE as a servo that did not move. Each reading is taken on
    the turn nearest the last one, for the daemon's whole life (a reconnected sensor too), so a
    vehicle that turns twice reads 4π: what the loop follows is the angle, not the heading."""

    def __init__(self) -> None:
        self.last: float | None = None

    def __call__(self, yaw: float, trusted: bool = True) -> float:
        """`yaw` on the turn nearest the last trusted reading; an untrusted one (a glitch the frame
        guard refused) is mapped the same way but does not move the turn."""
        if self.last is None or not math.isfinite(yaw):
            if math.isfinite(yaw) and trusted:
                self.last = yaw
            return yaw
        near = self.last + (yaw - self.last + math.pi) % (2.0 * math.pi) - math.pi
        if trusted:
            self.last = near
        return near
