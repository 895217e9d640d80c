"""Fault detection, pure: what the links, the frame guard and the loop report → fault bits.

Bits: MAVLink GIMBAL_DEVICE_ERROR_FLAGS where they fit (low 16 bits), gspd's own above 1 << 16, so a
MAVLink bridge can pass the low bits on as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

MAV_AT_ROLL_LIMIT, MAV_AT_PITCH_LIMIT, MAV_AT_YAW_LIMIT = 1, 2, 4
MAV_ENCODER_ERROR, MAV_MOTOR_ERROR, MAV_SOFTWARE_ERROR, MAV_COMMS_ERROR = 8, 32, 64, 128
FAULTS = {
    "ahrs_stale": (1 << 16) | MAV_COMMS_ERROR,
    "ahrs_lost": (1 << 17) | MAV_COMMS_ERROR,
    "ahrs_corrupt": (1 << 18) | MAV_COMMS_ERROR,
    "ahrs_implausible": (1 << 19) | MAV_ENCODER_ERROR,
    "servo_lost": (1 << 20) | MAV_COMMS_ERROR,
    "solver": (1 << 21) | MAV_SOFTWARE_ERROR,
    "overrun": (1 << 22) | MAV_SOFTWARE_ERROR,
    "degraded": (1 << 23) | MAV_SOFTWARE_ERROR,  # the guard handed the gimbal to the fallback (not detected: latched)
    "servo_unresponsive": (1 << 24) | MAV_MOTOR_ERROR,  # the platform did not move as the servos were commanded
}
UNRESPONSIVE_WINDOW_S = 5.0  # safe.unresponsive_resyncs estimator resyncs within this: servo_unresponsive
LIMIT_BITS = (MAV_AT_PITCH_LIMIT, MAV_AT_YAW_LIMIT, MAV_AT_ROLL_LIMIT)  # in AXES order


def fault_names(bits: int) -> list[str]:
    return [n for n, b in FAULTS.items() if bits & (b & ~0xFFFF)]


@dataclass
class Observations:
    """One tick's view of the rig, as the fault rules read it."""

    ahrs_ready: bool = False
    stale_ticks: int = 0
    corrupt_last_s: int = 0  # framing errors and resyncs in the last second
    implausible_last_s: int = 0  # decoder-rejected values in the last second
    frame_rejected: bool = False  # this tick's fresh frame failed the guard (a jump)
    servo_ready: bool = False
    running: bool = False
    solver_fail_streak: int = 0
    overrun_streak: int = 0
    resyncs_recent: int = 0  # the running pipeline's estimator resyncs in the last UNRESPONSIVE_WINDOW_S
    unheld_s: float = 0.0  # how long the attitude error has been beyond guard.max_error_deg (safe.unheld_s)


def detect(o: Observations, safe: dict) -> int:
    """The fault bits of one tick under the `[safe]` thresholds. The loop's own faults (solver,
    overrun, servo_unresponsive) exist only while it runs: SAFE retries after `recover_s`."""
    bits = 0
    if not o.ahrs_ready:
        bits |= FAULTS["ahrs_lost"]
    elif o.stale_ticks >= safe["stale_ticks"]:
        bits |= FAULTS["ahrs_stale"]
    if o.corrupt_last_s > safe["corrupt_per_s"]:
        bits |= FAULTS["ahrs_corrupt"]
    if o.implausible_last_s or o.frame_rejected:
        bits |= FAULTS["ahrs_implausible"]
    if not o.servo_ready:
        bits |= FAULTS["servo_lost"]
    if o.running:
        if o.solver_fail_streak >= safe["solver_fail_streak"]:
            bits |= FAULTS["solver"]
        if o.overrun_streak >= safe["overrun_streak"]:
            bits |= FAULTS["overrun"]
        if o.resyncs_recent >= safe["unresponsive_resyncs"] or o.unheld_s >= safe["unheld_s"]:
            bits |= FAULTS["servo_unresponsive"]
    return bits
