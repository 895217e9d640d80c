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
