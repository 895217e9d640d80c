"""Effort that means what seed 003 means: the moment each servo produces, and the power it draws.

A position servo is a loop around a geared motor. The moment it applies to its load is
τ = J·α + b·θ̇ + c·sgn(θ̇): J·α accelerates the load, whose inertial angular acceleration α is
the platform's about that joint's axis; b·θ̇ and c·sgn(θ̇) are the gear train's viscous and
Coulomb friction at the joint rate θ̇ (the servo angle's rate against the base). A gimbal that holds
the platform still in space spends only the friction, however far its joints move to cancel the
base. The position effort (servo angle about its mean) is fixed by the base motion; this moment is
what a controller can save, by keeping noise and vibration out of the platform's acceleration.

Electrical power proxy: copper loss P_stall·(τ/τ_stall)² (P_stall = supply V × stall current)
plus the mechanical power τ·θ̇ when positive (a servo does not regenerate).

The same functions serve the lockstep rig (true rates) and `gspd report` (the AHRS's gyro rates
and the commanded servo angles' rate). Approximation: α is taken about the platform's own axes
(the joints' axes at small gimbal angles).
"""

from __future__ import annotations

import numpy as np

from .tomlschema import Field, Table

AXES = ("pitch", "yaw", "roll")
# seed 003 Table 2: a 250 g platform; the pitch servo (Hitec, 25 g) 0.471 N·m at 6 V, the yaw and roll
# servos (50.3 g) 1.18 N·m at 6 V. Load inertias, friction and stall currents are assumptions (not in
# the paper): pitch carries the camera and AHRS, roll carries pitch, yaw carries everything.
_DEFAULTS = {  # inertia kg·m², viscous N·m·s/rad, Coulomb N·m, stall torque N·m, stall current A
    "pitch": (2.5e-4, 1e-3, 5e-3, 0.471, 1.5),
    "yaw": (1.2e-3, 1e-3, 1e-2, 1.18, 2.5),
    "roll": (6.0e-4, 1e-3, 1e-2, 1.18, 2.5),
}


def _axis(a: str) -> Table:
    J, b, c, ts, ist = _DEFAULTS[a]
    return Table({
        "inertia_kgm2": Field(float, J, 1e-7, 1.0, doc=f"{a}: inertia of what the servo turns, about its axis (assumed from the 250 g platform of seed 003 Table 2)"),
        "viscous_Nms": Field(float, b, 0.0, 10.0, doc="gear train viscous friction, N·m per rad/s (assumed)"),
        "coulomb_Nm": Field(float, c, 0.0, 10.0, doc="gear train Coulomb friction (assumed ≈ 1 % of stall)"),
        "stall_torque_Nm": Field(float, ts, 1e-3, 100.0, doc="stall torque at the supply voltage (seed 003 Table 2, 6 V)"),
        "stall_current_A": Field(float, ist, 1e-3, 100.0, doc="stall current at the supply voltage (assumed: not in Table 2)"),
    })


LOAD = Table({"supply_V": Field(float, 6.0, 1.0, 48.0, doc="servo supply voltage (seed 003 Table 2's figures are at 6 V)"),
              **{a: _axis(a) for a in AXES}},
             doc="what the servos carry and what they draw: the control moment and power figures (gspd.effort)")


def moments(t: np.ndarray, platform_rate: np.ndarray, joint_rate: np.ndarray, load: dict) -> np.ndarray:
    """τ per axis (N·m, columns in AXES order) from the platform's body rate and the joint rates (rad/s)."""
    alpha = np.gradient(platform_rate, t, axis=0)
    J, b, c = (np.array([load[a][k] for a in AXES]) for k in ("inertia_kgm2", "viscous_Nms", "coulomb_Nm"))
    return J * alpha + b * joint_rate + c * np.tanh(joint_rate / 1e-2)  # sgn smoothed below 0.01 rad/s


def power(tau: np.ndarray, joint_rate: np.ndarray, load: dict) -> np.ndarray:
    """Electrical power proxy per sample (W, summed over the servos)."""
    ts = np.array([load[a]["stall_torque_Nm"] for a in AXES])
    p_stall = load["supply_V"] * np.array([load[a]["stall_current_A"] for a in AXES])
    return np.sum(p_stall * (tau / ts) ** 2 + np.maximum(tau * joint_rate, 0.0), axis=1)


def figures(t: np.ndarray, platform_rate: np.ndarray, joint_rate: np.ndarray, load: dict, keep: np.ndarray) -> dict:
    """control_moment_rms (mN·m, over the axes), per-axis moment RMS, power_mean (W), for the samples in `keep`."""
    tau = moments(t, platform_rate, joint_rate, load)[keep]
    return {"control_moment_rms": float(np.sqrt(np.mean(tau ** 2)) * 1e3),
            "per_axis_moment_rms": {a: float(np.sqrt(np.mean(tau[:, i] ** 2)) * 1e3) for i, a in enumerate(AXES)},
            "power_mean": float(np.mean(power(tau, joint_rate[keep], load)))}
