"""The daemon's watch on a compass the servos' magnets pull (gspd.daemon.headingwatch)."""
import math

import numpy as np
import pytest

from gspd.control.euler import rates_from_gyro
from gspd.daemon.headingwatch import HeadingWatch

RATE_HZ = 200.0


def watched(magnet_deg: float, seed: int = 1, pitch_deg: float = 0.0, lost: tuple[float, float] | None = None) -> list[dict]:
    """20 s of a yaw-locked platform swaying 3° at 0.8 Hz in yaw while the yaw servo turns 34° back
    (2-4 s) against a vehicle's turn, with the AHRS's noise (0.08° on the angles, 0.03 °/s/√Hz on
    the gyro, a bias of 11 °/h: seed 003 Table 3) and a heading pulled by `magnet_deg`·sin(servo)."""
    rng = np.random.default_rng(seed)
    w, told, euler = HeadingWatch(), [], np.zeros(3)
    pitch = math.radians(pitch_deg)
    sigma_rate = math.radians(0.03) * math.sqrt(RATE_HZ / 2)
    bias = math.radians(11.0 / 3600.0)
    for k in range(int(20 * RATE_HZ)):
        t = k / RATE_HZ
        if lost is not None and lost[0] <= t < lost[1]:  # no frames: the link lost
            continue
        q = -math.radians(34.0) * min(1.0, max(0.0, (t - 2.0) / 2.0))
        yaw = math.radians(3.0) * math.sin(2 * math.pi * 0.8 * t)
        yaw_rate = math.radians(3.0) * 2 * math.pi * 0.8 * math.cos(2 * math.pi * 0.8 * t)
        heading = yaw + math.radians(magnet_deg) * math.sin(q) + rng.normal(0.0, math.radians(0.08))
        # body rates of a platform pitched by `pitch` turning about the vertical: (0, cos p, -sin p)·ψ̇
        r = yaw_rate + bias + rng.normal(0.0, sigma_rate)
        rates_from_gyro((pitch, heading, 0.0), (0.0, r * math.cos(pitch), -r * math.sin(pitch)), euler)  # as the pipeline does
        w.add(t, heading, float(euler[1]), q)
        if k % int(RATE_HZ) == int(RATE_HZ) - 1:
            told += w.update()
    return told


@pytest.mark.parametrize("pitch_deg", [0.0, 40.0])
def test_a_heading_the_yaw_servo_pulls_is_told_once_with_the_line_to_set(pitch_deg):
    """Told as soon as the window holds 2° of it (half-way through the turn), and never again."""
    told = watched(10.0, pitch_deg=pitch_deg)
    assert len(told) == 1, told
    e = told[0]
    assert -5.6 < e["heading_less_gyro_deg"] < -2.0 and e["yaw_servo_turn_deg"] >= 5.0, e
    assert abs(e["heading_less_gyro_deg"] - 10.0 * math.sin(math.radians(-e["yaw_servo_turn_deg"]))) < 0.3, e
    assert "ahrs.compass = false" in e["advice"] and e["seconds"] <= 10.0


@pytest.mark.parametrize("seed", range(5))
def test_a_heading_the_gyro_agrees_with_is_quiet(seed):
    """The gyro's noise and bias, the angles' noise and the sway alone: never told."""
    assert watched(0.0, seed=seed) == [] and watched(0.0, seed=seed, pitch_deg=40.0) == []


def test_a_pull_smaller_than_the_limit_or_split_by_a_gap_is_not_told():
    assert watched(3.0) == []  # 1.7°: within what the gyro's drift could be over a long window
    assert watched(10.0, lost=(1.9, 4.1)) == []  # the servo turned while the link was lost: the jump is not the gyro's to judge
