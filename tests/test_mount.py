"""`ahrs.mount`: the platform's attitude and rates from a sensor mounted turned on it, against scipy,
untared and tared; an aligned sensor's frames are the decoder's own."""

import math

import numpy as np
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from firmware_protocol import yei3space as yei
from gspd.control.euler import euler_yxz
from gspd.io.mount import ALIGNED, Mount, MountedDecoder, mount_matrix, platform_decoder

angle = st.floats(-180.0, 180.0)
mounts = st.builds(lambda y, p, r: {"yaw_deg": y, "pitch_deg": p, "roll_deg": r}, angle, angle, angle)
quats = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


def euler(m) -> tuple[float, float, float]:
    """(pitch, yaw, roll) as the AHRS reports them (at gimbal lock too, within 1e-7)."""
    yaw, pitch, roll = euler_yxz(m)
    return pitch, yaw, roll


@settings(max_examples=300, deadline=None)
@given(mounts, quats, quats, st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3), st.booleans())
def test_the_platform_is_read_through_the_mount(mount, q_platform, q_rest, w, tared):
    """R_sensor = R_platform·M, ω_sensor = Mᵀ·ω_platform; the tare (taken at start-up) is R_rest·M.
    Away from pitch ±89°, where Euler angles lose a degree of freedom."""
    M = np.array(mount_matrix(mount))
    rp = Rotation.from_quat(q_platform).as_matrix()
    rs = rp @ M
    if tared:
        r0 = Rotation.from_quat(q_rest).as_matrix()
        reading, want = (r0 @ M).T @ rs, r0.T @ rp
    else:
        reading, want = rs, rp
    got_angles = Mount(mount, tared).angles(*euler(reading))
    if abs(euler(want)[0]) < math.radians(89.0):
        got = Rotation.from_euler("YXZ", [got_angles[1], got_angles[0], got_angles[2]]).as_matrix()
        assert np.allclose(got, want, atol=1e-6)
    assert np.allclose(Mount(mount, tared).rates(*(M.T @ np.array(w))), w, atol=1e-9)


def test_an_aligned_sensor_is_read_as_it_reports():
    dec = yei.StreamDecoder((0x01, 0x26), yei.HEADER_GSPD)
    assert platform_decoder(dec, ALIGNED, False) is dec  # no wrapper, no per-frame cost
    wrapped = platform_decoder(dec, {**ALIGNED, "yaw_deg": 90.0}, False)
    assert isinstance(wrapped, MountedDecoder) and wrapped.stats is dec.stats


def test_a_sensor_turned_a_quarter_reads_roll_as_roll():
    """Turned 90° about the up axis, the sensor's X points backward: a platform roll is
    the sensor's pitch, and the mount gives it back as roll."""
    mount = {**ALIGNED, "yaw_deg": 90.0}
    rs = Rotation.from_euler("Z", 10.0, degrees=True).as_matrix() @ np.array(mount_matrix(mount))
    raw = euler(rs)
    assert abs(math.degrees(raw[2])) < 1e-9 and abs(abs(math.degrees(raw[0])) - 10.0) < 1e-9  # read as it is: pitch
    pitch, yaw, roll = Mount(mount, False).angles(*raw)
    assert np.allclose(np.degrees([pitch, yaw, roll]), [0.0, 0.0, 10.0], atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(mounts, st.floats(-60.0, 60.0), st.floats(-180.0, 180.0), st.floats(-60.0, 60.0))
def test_the_tilt_before_a_tare_is_the_platforms_through_the_mount(mount, pitch, yaw, roll):
    """The sensor reads R_s = R_p·M; the platform's tilt from level (+Y up) is what a tare would take
    for level. Refused past ahrs.tare_max_tilt_deg, with the platform's pitch and roll named; a
    heading is no tilt."""
    from gspd.io.mount import tilt_problem

    R_p = Rotation.from_euler("YXZ", [yaw, pitch, roll], degrees=True).as_matrix()
    q = Rotation.from_matrix(R_p @ np.array(mount_matrix(mount))).as_quat()
    tilt = math.degrees(math.acos(math.cos(math.radians(pitch)) * math.cos(math.radians(roll))))
    if abs(tilt - 5.0) < 1e-6:
        return
    why = tilt_problem(tuple(q), mount, 5.0)
    assert (why == "") == (tilt < 5.0)
    if why:
        import re

        m = re.match(r"the platform is ([-+0-9.]+)° from level \(pitch ([-+0-9.]+)°, roll ([-+0-9.]+)°\)", why)
        assert m and "ahrs.tare" in why, why
        assert np.allclose([float(g) for g in m.groups()], [tilt, pitch, roll], atol=0.051), (why, tilt, pitch, roll)
    assert tilt_problem((0.0, 0.0, 0.0, 0.0), mount, 5.0).startswith("the untared orientation read back is no rotation")
