"""The reference generator (gspd.control.reference): profiles that stay inside their rate and
acceleration bounds and reach their targets; lock, follow with a dead band, rate with a timeout."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from gspd.control.reference import FOLLOW, LOCK, Limits, Profile, ReferenceGenerator

VMAX, AMAX = 1.0, 5.0


def sample(prof: Profile, t_end: float, dt: float = 1e-3):
    t = np.arange(0.0, t_end, dt)
    pv = np.array([prof.at(x) for x in t])
    return t, pv[:, 0], pv[:, 1]


@settings(max_examples=200, deadline=None)
@given(st.floats(-2, 2), st.floats(-1.5, 1.5), st.floats(-2, 2))
def test_profile_is_bounded_continuous_and_arrives(p0, v0, p1):
    prof = Profile.plan(0.0, p0, v0, p1, VMAX, AMAX)
    total = prof.t1 + prof.t2 + prof.t3
    t, p, v = sample(prof, total + 0.05)
    assert p[0] == pytest.approx(p0) and v[0] == pytest.approx(v0)
    assert np.all(np.abs(np.diff(p)) <= max(abs(v0), VMAX) * 1e-3 + 1e-9)  # continuous position
    acc = np.diff(v) / 1e-3
    assert np.all(np.abs(acc) <= AMAX * 1.001 + 1e-6)  # continuous rate, bounded acceleration
    if abs(v0) <= VMAX:
        assert np.all(np.abs(v) <= VMAX + 1e-9)
    assert prof.at(total + 1.0) == (p1, 0.0)
    end_p, end_v = prof.at(total - 1e-9)
    assert end_p == pytest.approx(p1, abs=1e-6) and abs(end_v) < 1e-6


def gen(**kw) -> ReferenceGenerator:
    return ReferenceGenerator(Limits(travel=(math.radians(60), math.radians(90), math.radians(30)), vmax=math.radians(60),
                                     amax=math.radians(300), rate_timeout_s=0.5, **kw))


def run(g: ReferenceGenerator, base_of_t, t_end: float, dt: float = 0.005):
    out = []
    for k in range(int(t_end / dt)):
        t = k * dt
        g.update(t, base_of_t(t))
        out.append(g(t)[0].copy())
    return np.array(out)


def test_a_yaw_lock_is_a_heading_on_the_vehicles_turn():
    """The loop's yaw is continuous (gspd.control.euler.ContinuousYaw): after the vehicle turned once,
    its yaw reads 370°, and a lock at 20° is the heading 20°, at 380°, not 350° away at the reach's edge."""
    g = gen(reach=(math.radians(54), math.radians(54), math.radians(54)))
    base = np.array([0.0, math.radians(370.0), 0.0])
    g.update(0.0, base)
    assert g.reachable(1, math.radians(20.0)) and not g.reachable(1, math.radians(-80.0))
    g.set_axis(1, LOCK, math.radians(20.0))
    r = run(g, lambda t: base, 3.0)
    assert math.degrees(r[-1, 1]) == pytest.approx(380.0, abs=1e-6) and g.reach_taken(1) == 0.0


@pytest.mark.parametrize("heading", [180.0, -150.0, 540.0])
def test_a_rig_facing_south_points_ahead_and_pans_within_its_limit_from_the_nose(heading):
    """An untared YEI reads its heading: a rig facing south reads yaw 180° (or -150°, or 540° after a
    turn and a half). Yaw's limit (90°) is the camera's pan from the vehicle's nose, for a lock's
    heading as for a follow's offset; before, it was an earth-frame ±90°, and a lock straight ahead
    went to the servo's reach edge 54° off the nose, a rate command ran to it too."""
    base = np.array([0.0, math.radians(heading), 0.0])
    ahead = math.radians(heading)

    def locked(target, **kw):
        g = gen(**kw)
        g.update(0.0, base)
        g.set_axis(1, LOCK, target)
        return math.degrees(run(g, lambda t: base, 4.0)[-1, 1])

    reach = {"reach": (math.radians(54),) * 3}
    assert locked(ahead, **reach) == pytest.approx(heading, abs=1e-6)
    assert locked(ahead + math.radians(20), **reach) == pytest.approx(heading + 20.0, abs=1e-6)
    # the same heading a turn away, 30° left of the nose: on the vehicle's turn
    assert locked(ahead + 2 * math.pi - math.radians(30), **reach) == pytest.approx(heading - 30.0, abs=1e-6)
    assert locked(ahead - math.radians(120)) == pytest.approx(heading - 90.0, abs=1e-6)  # no reach: the 90° alone
    g = gen(**reach)
    g.update(0.0, base)
    assert not g.past_travel(1, ahead, earth=True) and g.past_travel(1, ahead + math.radians(95), earth=True)
    g.set_rate(1, math.radians(40))  # a pan right runs to the edge from the nose (the reach's 54°, inside the 90°)
    for k in range(200):
        g.update(k * 0.005, base)
        g._rate_until[1] = math.inf  # the rate renewed, as a stick held over
    assert math.degrees(g.goal[1]) == pytest.approx(heading + 54.0, abs=1e-6)


def test_a_goal_past_the_servo_reach_is_held_at_the_edge_as_the_base_moves():
    """Pitch's travel is 60°, its servo turns ±54°: a 60° lock is held at base + 54°, following the base."""
    g = gen(reach=(math.radians(54), math.radians(54), math.radians(54)))
    base = lambda t: np.array([math.radians(3.0 * math.sin(2 * math.pi * 0.5 * t)), 0.0, 0.0])  # noqa: E731
    g.update(0.0, base(0.0))
    g.set_axis(0, LOCK, math.radians(60))
    g.set_axis(2, LOCK, math.radians(20))  # inside both: untouched
    assert not g.reachable(0, math.radians(60)) and g.reachable(2, math.radians(20))
    r = run(g, base, 6.0)
    t = np.arange(len(r)) * 0.005
    late = t >= 3.0
    want = np.degrees([base(x)[0] for x in t[late]]) + 54.0
    assert np.max(np.abs(np.degrees(r[late, 0]) - want)) < 0.5  # the profile's rate and acceleration bounds lag a little
    assert np.max(np.degrees(r[:, 0])) <= 57.0 + 1e-6 and math.degrees(r[-1, 2]) == pytest.approx(20, abs=1e-6)
    g2 = gen()  # no reach given: the travel limit alone, as before
    g2.update(0.0, np.zeros(3))
    g2.set_axis(0, LOCK, math.radians(60))
    assert math.degrees(run(g2, lambda t: np.zeros(3), 3.0)[-1, 0]) == pytest.approx(60, abs=1e-6)


def test_follow_keeps_following_a_vehicle_that_turns_past_the_travel_limit():
    """Yaw's limit is 90°: for a follow it bounds the offset from the vehicle, not the earth angle,
    so a vehicle that turns 120° is followed all the way (it stopped at 90° before)."""
    g = gen(reach=(math.radians(54),) * 3)
    g.update(0.0, np.zeros(3))
    g.set_axis(1, FOLLOW, math.radians(10))
    g.set_axis(0, FOLLOW, math.radians(80))  # past pitch's 60°: the offset is clamped
    turn = lambda t: np.array([0.0, math.radians(120.0) * min(t / 4.0, 1.0), 0.0])  # noqa: E731
    r = run(g, turn, 8.0)
    assert math.degrees(r[-1, 1]) == pytest.approx(130.0, abs=1e-3)
    assert math.degrees(r[-1, 0]) == pytest.approx(54.0, abs=1e-3)  # 60° offset, then the servo's reach


def test_lock_reaches_the_target_within_the_bounds_and_clamps_to_travel():
    g = gen()
    g.update(0.0, np.zeros(3))
    g.set_axis(0, LOCK, math.radians(-20))
    g.set_axis(2, LOCK, math.radians(50))  # beyond roll's 30° travel
    r = run(g, lambda t: np.zeros(3), 2.0)
    assert math.degrees(r[-1, 0]) == pytest.approx(-20, abs=1e-6)
    assert math.degrees(r[-1, 2]) == pytest.approx(30, abs=1e-6)
    rate = np.degrees(np.abs(np.diff(r, axis=0))) / 0.005
    assert rate.max() <= 60 + 1e-6


def test_yaw_follow_tracks_a_pan_outside_the_dead_band_only():
    g = gen()
    g.set_axis(1, FOLLOW, 0.0, deadband=math.radians(5), speed=math.radians(30))
    small = run(g, lambda t: np.array([0, math.radians(3) * math.sin(2 * t), 0]), 3.0)
    assert np.degrees(np.abs(small[:, 1])).max() < 1e-6  # a 3° wobble stays inside the 5° band
    g2 = gen()
    g2.set_axis(1, FOLLOW, 0.0, deadband=math.radians(5), speed=math.radians(30))
    pan = run(g2, lambda t: np.array([0, math.radians(min(40.0, 20 * t)), 0]), 6.0)
    assert math.degrees(pan[-1, 1]) == pytest.approx(35.0, abs=0.5)  # 40° pan less the band
    assert np.degrees(np.abs(np.diff(pan[:, 1]))).max() / 0.005 <= 30.0 + 1e-6  # the follow speed


def test_rate_moves_then_holds_when_the_commands_stop():
    g = gen()
    g.update(0.0, np.zeros(3))
    g.set_rate(0, math.radians(20))
    r = run(g, lambda t: np.zeros(3), 3.0)
    end = math.degrees(r[-1, 0])
    assert 8.0 < end < 12.0  # ≈ 20°/s for the 0.5 s timeout, then braking
    assert np.degrees(np.abs(r[-100:, 0] - r[-1, 0])).max() < 1e-9  # held


def test_horizon_is_the_profile(case=None):
    g = gen()
    g.update(0.0, np.zeros(3))
    g.set_axis(0, LOCK, math.radians(10))
    ts = np.linspace(0, 0.5, 26)
    r, rd = g.horizon(ts)
    for k, t in enumerate(ts):
        a, b = g(t)
        assert np.allclose(r[:, k], a) and np.allclose(rd[:, k], b)


def test_follow_filters_the_vehicles_vibration_and_lags_a_turn_by_its_corner():
    """The follow centre is a critically damped low-pass at lpf_hz: an 8 Hz, 0.5° yaw vibration
    reaches the reference at |H| = 1/(1 + (8/2)²) ≈ 0.06 (before the filter the profile was
    re-planned to the base every tick and passed what the acceleration bound let through), and a steady 20 °/s turn is followed 2·20/(2π·2) =
    3.2° behind (less one tick)."""
    vib = lambda t: np.array([0.0, math.radians(0.5) * math.sin(2 * math.pi * 8.0 * t), 0.0])  # noqa: E731
    peak = {}
    for hz in (2.0, 20.0):
        g = gen()
        g.set_axis(1, FOLLOW, 0.0, lpf_hz=hz)
        peak[hz] = np.max(np.abs(np.degrees(run(g, vib, 4.0)[400:, 1])))
    assert peak[2.0] < 0.04 and peak[20.0] > 0.15, peak  # at 20 Hz the 300 °/s² bound alone cuts it
    g = gen()
    g.set_axis(1, FOLLOW, 0.0, lpf_hz=2.0)
    turn = lambda t: np.array([0.0, math.radians(20.0) * t, 0.0])  # noqa: E731
    r = run(g, turn, 3.0)
    t = np.arange(len(r)) * 0.005
    lag = 20.0 * t[-1] - math.degrees(r[-1, 1])
    assert lag == pytest.approx(2 * 20.0 / (2 * math.pi * 2.0), rel=0.05), lag


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 3.0), st.floats(-60, 60)), min_size=1, max_size=4),
       st.floats(0, 10), st.one_of(st.just(math.inf), st.floats(5, 200)), st.floats(0.05, 20), st.floats(-30, 30))
def test_follow_is_continuous_bounded_and_switches_without_a_jump(steps, deadband, speed, lpf_hz, offset):
    """Whatever the vehicle does (steps up to 60°), a follow's reference stays continuous, its rate
    within the follow speed and vmax once the offset's profile is at rest, and it goes on from
    where it is when the axis is switched to follow (here from the default follow, to new
    parameters) and back to lock."""
    steps = sorted(steps)
    base = lambda t: np.array([0.0, math.radians(sum(a for at, a in steps if t >= at)), 0.0])  # noqa: E731
    g = gen()
    dt, out = 0.005, []
    g.update(0.0, base(0.0))
    for k in range(int(9.0 / dt)):
        t = k * dt
        if k == 100:
            g.set_axis(1, FOLLOW, math.radians(offset), deadband=math.radians(deadband),
                       speed=math.radians(speed) if math.isfinite(speed) else speed, lpf_hz=lpf_hz)
        if k == 1000:
            g.hold(1)
        g.update(t, base(t))
        r, rd = g(t)
        out.append((r[1], rd[1]))
    r, rd = np.degrees(np.array(out)).T
    vmax, amax = 60.0, 300.0
    assert np.all(np.abs(np.diff(r)) <= 2 * vmax * dt + 1e-6)  # no jump: the offset's profile and the centre, each ≤ vmax
    assert np.all(np.abs(np.diff(rd)) <= 2 * amax * dt + 1e-6)  # no step in rate
    rest = slice(500, 1000)  # the 30° offset's profile and a lowered speed's braking are done 1 s after the switch
    assert np.all(np.abs(rd[rest]) <= min(speed, vmax) + 1e-6)
    held = r[1700]  # locked where it was (within yaw's 90° pan from the vehicle: an offset's limit, as a follow's)
    b = math.degrees(base(5.0)[1])
    assert np.all(np.abs(r[1700:] - held) < 1e-9) and abs(held - (b + np.clip(r[999] - b, -90, 90))) < 2 * vmax * dt
