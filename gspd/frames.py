"""The rig's 3-D frames from one telemetry record, for Foxglove's 3-D panel (live and recorded).

world (z up, Foxglove's convention) → rig (the AHRS's y-up frame: yaw about y) → base (the
vehicle, as the estimator sees it) → platform (the camera, as the AHRS measures it); and
rig → target, the attitude the controller is asked to hold (a ghost frame beside the platform).
Attitudes are the telemetry's [pitch, yaw, roll] in rad, YXZ Euler angles (R = Ry·Rx·Rz, as the
AHRS decomposes them). Rotations only: the gimbal's frames share one origin.
"""

from __future__ import annotations

import math

from scipy.spatial.transform import Rotation

FRAMES = ("world", "rig", "base", "platform", "target")
_Y_UP = Rotation.from_euler("x", math.pi / 2)  # rig y (up) onto world z


def _att(v) -> Rotation:
    pitch, yaw, roll = (float(x) for x in v)
    return Rotation.from_euler("YXZ", [yaw, pitch, roll])


def transforms(tel: dict) -> list[tuple[str, str, tuple[float, float, float, float]]]:
    """(parent, child, quaternion x, y, z, w) for each frame of one telemetry record."""
    base = _att(tel["base"]) if tel.get("base") is not None else Rotation.identity()
    platform = _att(tel["attitude"])
    target = _att(tel["reference"])
    out = [("world", "rig", _Y_UP), ("rig", "base", base), ("base", "platform", base.inv() * platform), ("rig", "target", target)]
    return [(p, c, tuple(float(q) for q in r.as_quat())) for p, c, r in out]


def foxglove_message(tel: dict, t_ns: int):
    """The frames as a `foxglove.messages.FrameTransforms` (needs the optional foxglove-sdk)."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3

    ts = Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
    zero = Vector3(x=0.0, y=0.0, z=0.0)
    return FrameTransforms(transforms=[
        FrameTransform(timestamp=ts, parent_frame_id=p, child_frame_id=c, translation=zero,
                       rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
        for p, c, q in transforms(tel)])
