"""The platform's attitude from an AHRS mounted turned on it (`ahrs.mount`).

A lab mounts the sensor where its cable fits: turned a quarter about the up axis, on its side,
upside down. The YEI then reports its own axes: a roll of the platform reads as its pitch, and the
loop would turn the wrong servo. With M the sensor's orientation on the platform (sensor-frame
vectors to platform-frame ones, `ahrs.mount` as YXZ Euler angles), the sensor's attitude is
R_s = R_p·M and its gyro ω_s = Mᵀ·ω_p, so the platform's is

    untared:  R_p = R_s·Mᵀ                    tared:  R_p0ᵀ·R_p = M·(tare⁻¹·R_s)·Mᵀ
    ω_p = M·ω_s

(the tare, taken at start-up, is R_s0 = R_p0·M, 3-Space Manual §3.1.8). Done here on the host,
not with the sensor's offset orientation (commands 19-22): that turns the attitude but not the
gyro, so the two would disagree (firmware_protocol.sessions resets it), and the same code serves the daemon, the
lockstep rig and `gspd identify`. A mount of 0, 0, 0 is no wrapper at all.
"""

from __future__ import annotations

import math

from firmware_protocol import yei3space as yei

from ..control.euler import euler_yxz, matrix_yxz


ALIGNED = {"yaw_deg": 0.0, "pitch_deg": 0.0, "roll_deg": 0.0}  # the sensor's axes are the platform's


def mount_matrix(mount: dict) -> list[list[float]]:
    """M, sensor-frame vectors to platform-frame ones, from an `ahrs.mount` table (degrees)."""
    return matrix_yxz(math.radians(mount["yaw_deg"]), math.radians(mount["pitch_deg"]), math.radians(mount["roll_deg"]))


def is_aligned(mount: dict) -> bool:
    return mount["yaw_deg"] == mount["pitch_deg"] == mount["roll_deg"] == 0.0


class Mount:
    """Turns one frame's tared Euler angles (pitch, yaw, roll) and gyro (x, y, z) into the platform's."""

    def __init__(self, mount: dict, tared: bool):
        self.m = mount_matrix(mount)
        self.tared = tared

    def angles(self, pitch: float, yaw: float, roll: float) -> tuple[float, float, float]:
        a, m = matrix_yxz(yaw, pitch, roll), self.m
        # A·Mᵀ: row i of A against row j of M
        p = [[a[i][0] * m[j][0] + a[i][1] * m[j][1] + a[i][2] * m[j][2] for j in range(3)] for i in range(3)]
        if self.tared:  # M·(A·Mᵀ)
            p = [[m[i][0] * p[0][j] + m[i][1] * p[1][j] + m[i][2] * p[2][j] for j in range(3)] for i in range(3)]
        y, x, z = euler_yxz(p)
        return (x, y, z)

    def rates(self, gx: float, gy: float, gz: float) -> tuple[float, float, float]:
        m = self.m
        return tuple(m[i][0] * gx + m[i][1] * gy + m[i][2] * gz for i in range(3))

    def frame(self, f: yei.Frame) -> yei.Frame:
        angles, gyro = f.slots[0], f.slots[1]
        return yei.Frame(f.timestamp_us, (self.angles(*angles), self.rates(*gyro)) + tuple(f.slots[2:]), f.header)


class MountedDecoder:
    """A `StreamDecoder` whose frames are the platform's: the decoder's own counters stay readable."""

    def __init__(self, decoder: yei.StreamDecoder, mount: Mount):
        self.decoder, self.mount = decoder, mount

    @property
    def stats(self) -> yei.StreamStats:
        return self.decoder.stats

    def feed(self, data: bytes) -> list[yei.Frame]:
        return [self.mount.frame(f) for f in self.decoder.feed(data)]


def tilt_problem(quat: tuple[float, ...], mount: dict, max_tilt_deg: float) -> str:
    """Why a tare now would be wrong ("" when it would not): the platform, its untared attitude
    (the sensor's quaternion x, y, z, w read through `mount`), tilted more than `max_tilt_deg` from
    level. Up is +Y (protocols.md §1.7); for R = Ry·Rx(pitch)·Rz(roll), cos(tilt) = cos(pitch)·cos(roll)."""
    import numpy as np  # start-up only: never on the tick's path
    from scipy.spatial.transform import Rotation

    if not all(math.isfinite(v) for v in quat) or not any(quat):
        return f"the untared orientation read back is no rotation ({', '.join(f'{v:g}' for v in quat)})"
    p = Rotation.from_quat(quat).as_matrix() @ np.array(mount_matrix(mount)).T  # R_p = R_s·Mᵀ
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, p[1][1]))))
    if tilt <= max_tilt_deg:
        return ""
    _, pitch, roll = euler_yxz(p)
    return (f"the platform is {tilt:.1f}° from level (pitch {math.degrees(pitch):+.1f}°, roll {math.degrees(roll):+.1f}°) at "
            f"start-up, more than ahrs.tare_max_tilt_deg = {max_tilt_deg:g}: ahrs.tare would take that for level and the loop "
            f"hold it for the whole run; level the platform (the servos hold safe.pitch_deg / roll_deg while the daemon "
            f"starts), or set ahrs.tare = false")


def platform_decoder(decoder: yei.StreamDecoder, mount: dict, tared: bool) -> yei.StreamDecoder | MountedDecoder:
    """The decoder the loop reads: `decoder` itself for a sensor whose axes are the platform's."""
    return decoder if is_aligned(mount) else MountedDecoder(decoder, Mount(mount, tared))
