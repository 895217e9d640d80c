"""The virtual rig in simulated time: plant physics, device behaviour, pacing, faults, determinism."""

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st
from scipy.spatial.transform import Rotation

from firmware_protocol import ssc32, yei3space as y
from gspd.tomlschema import ConfigError
from sim.lockstep import Lockstep
from sim.link import LinkDown
from sim.plant import BaseMotion, Plant, euler_body_rates, euler_yxz
from sim.scenario import load_scenario, scenario_from_dict


def rig(**tables) -> Lockstep:
    return Lockstep(scenario_from_dict(tables))


def ask(r: Lockstep, cmd, *args, flags=0, ascii=False, wait=0.02):
    """Poll one command and decode its reply."""
    r.write("ahrs", (y.encode_ascii_command if ascii else y.encode_command)(cmd, *args, header=bool(flags)))
    r.advance(wait)
    dec = y.ReplyDecoder(cmd, flags, ascii=ascii)
    dec.receive_data(r.read("ahrs"))
    return dec.next_event()


def start_stream(r: Lockstep, slots, interval_us=5000, flags=y.HEADER_GSPD):
    r.write("ahrs", y.encode_command(0xDD, flags))
    r.write("ahrs", y.encode_command(0x50, *y.pad_slots(slots)))
    r.write("ahrs", y.encode_command(0x52, interval_us, 0xFFFFFFFF, 0))
    r.write("ahrs", y.encode_command(0x55, header=True))
    r.advance(0.02)
    data = r.read("ahrs")
    hs = y.header_size(flags)
    dec = y.StreamDecoder(slots, flags)
    start = y.ReplyDecoder(0x55, flags)
    start.receive_data(data[:hs])
    assert start.next_event().header.echo == 0x55
    dec.feed(data[hs:])
    return dec


# ------------------------------------------------------------------------------------ plant


def test_gimbal_kinematics_match_scipy():
    """The closed forms of the hot path against scipy's Rotation: base (YXZ) times gimbal (yaw →
    roll → pitch, intrinsic YZX), the body rate, and the YXZ Euler angles the AHRS reports."""
    p = Plant(load_scenario().with_overrides(base={"sinusoid": [{"axis": a, "amplitude_deg": 20.0, "frequency_hz": 0.7, "phase_deg": 30.0 * i}
                                                                 for i, a in enumerate(("pitch", "yaw", "roll"))]}),
              np.random.default_rng(0))
    p.t = 0.4
    p.angle, p.rate = [0.3, -0.4, 0.2], [0.5, -1.0, 2.0]  # pitch, yaw, roll
    m, w = p.platform_matrix()
    (bp, by, br), (dbp, dby, dbr) = p.base_state()
    base, gimbal = Rotation.from_euler("YXZ", [by, bp, br]), Rotation.from_euler("YZX", [-0.4, 0.2, 0.3])
    assert np.allclose(m, (base * gimbal).as_matrix(), atol=1e-14)
    wb = euler_body_rates("YXZ", (by, bp, br), (dby, dbp, dbr))
    assert np.allclose(w, gimbal.inv().apply(wb) + euler_body_rates("YZX", (-0.4, 0.2, 0.3), (-1.0, 2.0, 0.5)), atol=1e-13)
    yaw, pitch, roll = (base * gimbal).as_euler("YXZ")
    assert np.allclose(p.platform_euler(), [pitch, yaw, roll], atol=1e-13)


@given(st.floats(-3.1, 3.1), st.floats(-math.pi / 2, math.pi / 2), st.floats(-3.1, 3.1))
def test_euler_yxz_is_scipys_decomposition(yaw, pitch, roll):
    """The same rotation back everywhere, gimbal lock included; the same angles away from it."""
    m = Rotation.from_euler("YXZ", [yaw, pitch, roll]).as_matrix()
    got = np.array(euler_yxz(m))
    assert np.allclose(Rotation.from_euler("YXZ", got).as_matrix(), m, rtol=0.0, atol=1e-7)  # as euler_yxz promises, lock included
    if abs(pitch) < 1.5:  # away from gimbal lock the angles themselves agree
        assert np.allclose(got, Rotation.from_matrix(m).as_euler("YXZ"), atol=1e-9)


def test_body_rates_match_finite_difference():
    rng = np.random.default_rng(1)
    for seq in ("YXZ", "YZX"):
        a = rng.uniform(-1, 1, 3)
        da = rng.uniform(-2, 2, 3)
        h = 1e-6
        r0 = Rotation.from_euler(seq, a - da * h)
        r1 = Rotation.from_euler(seq, a + da * h)
        w_fd = (r0.inv() * r1).as_rotvec() / (2 * h)
        assert np.allclose(euler_body_rates(seq, tuple(a), tuple(da)), w_fd, atol=1e-5)


def test_servo_respects_slew_limit_and_settles():
    p = Plant(load_scenario(), np.random.default_rng(0))
    pitch = p.params[0]
    p.set_pulse(0, pitch.center_us)
    p.set_pulse(0, pitch.pulse_of(math.radians(60)))
    peak = 0.0
    for _ in range(500):
        p.step()
        peak = max(peak, abs(p.rate[0]))
    assert peak <= pitch.slew + 1e-9
    assert peak > 0.9 * pitch.slew  # a 60° step is slew-limited (Table 2: 857°/s)
    assert p.angle[0] == pytest.approx(math.radians(60), abs=math.radians(0.2))


def test_servo_dead_band_ignores_tiny_changes():
    p = Plant(load_scenario(), np.random.default_rng(0))
    p.set_pulse(1, 1500)
    p.set_pulse(1, 1502)  # inside the 4 µs dead band
    assert p.target[1] == 0.0
    p.set_pulse(1, 1510)
    assert p.target[1] == pytest.approx(10 / p.params[1].us_per_rad)


def test_base_noise_has_the_configured_std():
    base = BaseMotion({"sinusoid": [], "step": [], "noise": [{"axis": "roll", "std_deg": 2.0, "cutoff_hz": 5.0}]},
                      np.random.default_rng(3))
    xs = []
    for _ in range(200_000):
        base.step(1e-3)
        xs.append(base.state(0.0)[0][2])
    assert np.degrees(np.std(xs)) == pytest.approx(2.0, rel=0.15)


# ------------------------------------------------------------------------------------ AHRS


def test_tared_euler_reads_zero_then_follows_base():
    r = rig(base={"step": [{"axis": "pitch", "at": 0.0, "amplitude_deg": 10.0, "rise_s": 0.01}]},
            ahrs={"euler_noise_deg": 0.0, "gyro_noise_dps_rthz": 0.0, "gyro_bias_dph": 0.0})
    r.advance(0.1)
    untared = ask(r, 0x07).values
    assert untared == pytest.approx((math.radians(10), 0.0, 0.0), abs=1e-6)
    r.write("ahrs", y.encode_command(0x60))  # tare: no reply
    r.advance(0.05)
    assert r.read("ahrs") == b""
    assert ask(r, 0x01).values == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    assert ask(r, 0x01, ascii=True).values == pytest.approx((0.0, 0.0, 0.0), abs=1e-5)
    q = ask(r, 0x80).values
    assert Rotation.from_quat(q).magnitude() == pytest.approx(math.radians(10), abs=1e-6)


def test_the_gyro_reads_its_rates_within_the_range_set_and_the_committed_one_clips_them():
    """Command 125's range: a ±250 °/s committed by other software clips a fast base's yaw rate
    (peak 565 °/s here) where gspd's ±2000 °/s does not; command 154 reads the code back."""
    r = rig(ahrs={"committed_gyro_range": 0, "gyro_noise_dps_rthz": 0.0, "gyro_bias_dph": 0.0},
            base={"sinusoid": [{"axis": "yaw", "amplitude_deg": 60.0, "frequency_hz": 1.5, "phase_deg": 0.0}]})

    def peak_dps():
        return math.degrees(max(max(abs(v) for v in ask(r, 0x26, wait=0.013).values) for _ in range(60)))

    assert ask(r, 0x9A).values == (0,)
    assert peak_dps() == pytest.approx(250.0, abs=1e-3)
    r.write("ahrs", y.encode_command(0x7D, 2))
    assert ask(r, 0x9A).values == (2,)
    assert 500.0 < peak_dps() < 570.0


def test_euler_order_is_yxz_pitch_yaw_roll():
    r = rig(ahrs={"euler_noise_deg": 0.0},
            base={"step": [{"axis": "yaw", "at": 0.0, "amplitude_deg": 20.0, "rise_s": 0.01},
                           {"axis": "roll", "at": 0.0, "amplitude_deg": -5.0, "rise_s": 0.01}]})
    r.advance(0.1)
    pitch, yaw, roll = ask(r, 0x07).values
    assert (pitch, yaw, roll) == pytest.approx((0.0, math.radians(20), math.radians(-5)), abs=1e-6)
    assert ask(r, 0x9C).values == (5,)


def test_streaming_interval_slots_and_quantized_timestamps():
    r = rig()
    dec = start_stream(r, [0x01, 0x26], interval_us=5000)
    r.advance(1.0)
    frames = dec.feed(r.read("ahrs"))
    assert len(frames) == pytest.approx(200, abs=1)
    ts = np.array([f.timestamp_us for f in frames])
    assert np.all(ts % 4000 == 0)  # 250 Hz filter: sample times are multiples of 4 ms
    assert set(np.diff(ts)) <= {4000, 8000}
    assert all(len(f.slots) == 2 and len(f.slots[1]) == 3 for f in frames)
    assert dec.stats.errors == 0


def test_interval_clamps_and_zero_means_every_filter_tick():
    r = rig()
    r.write("ahrs", y.encode_command(0x52, 500, 0xFFFFFFFF, 0))
    r.advance(0.01)
    assert ask(r, 0x53).values == (1000, 0xFFFFFFFF, 0)
    dec = start_stream(r, [0x01], interval_us=0)
    r.advance(1.0)
    assert len(dec.feed(r.read("ahrs"))) == pytest.approx(250, abs=1)


def test_invalid_slots_reset_all_and_report_failure():
    r = rig()
    r.write("ahrs", y.encode_command(0x50, 0x01, 255, 255, 255, 255, 255, 255, 255))
    r.advance(0.01)
    assert ask(r, 0x51).values == (0x01,) + (255,) * 7
    r.write("ahrs", y.encode_command(0x50, 0x50, 255, 255, 255, 255, 255, 255, 255))  # 0x50 is not streamable
    r.advance(0.01)
    assert r.read("ahrs") == b""  # F7: no reply, failure or not
    assert ask(r, 0x51).values == (255,) * 8
    r.write("ahrs", y.encode_command(0xDD, 0x01))
    r.advance(0.01)
    r.write("ahrs", y.encode_command(0x50, *([0x02] * 8), header=True))
    r.advance(0.01)
    assert r.read("ahrs") == b"\x01"  # success byte non-zero


def test_committed_header_leftover_shows_in_replies():
    r = rig(ahrs={"committed_header": 0x47})
    reply = ask(r, 0xDE, flags=0x47)
    assert reply.values == (0x47,) and reply.header.echo == 0xDE and reply.header.length == 4


def test_streaming_at_connect_until_stopped():
    r = rig(ahrs={"streaming_at_connect": True, "committed_slots": "1", "committed_header": 0x47})
    r.advance(0.5)
    data = r.read("ahrs")
    assert len(data) >= 40 * (7 + 12)
    r.write("ahrs", y.encode_command(0x56))
    r.advance(0.05)
    r.read("ahrs")
    r.advance(0.5)
    assert r.read("ahrs") == b""


def test_timestamp_wraps_and_can_be_set():
    r = rig(ahrs={"timestamp_start_us": 2**32 - 300_000})
    dec = start_stream(r, [0x01])
    r.advance(0.6)
    ts = [f.timestamp_us for f in dec.feed(r.read("ahrs"))]
    assert max(ts) > 2**32 - 300_000 and min(ts) < 300_000  # wrapped
    assert dec.stats.errors == 0


def test_overflow_stops_the_stream():
    r = rig(ahrs={"overflow_bytes": 2000})
    start_stream(r, [0x01, 0x26], interval_us=1000)
    r.advance(1.0)  # host never reads
    assert r.ahrs.overflow_stops == 1 and not r.ahrs.streaming


def test_every_data_command_replies_with_its_table_length():
    r = rig()
    for n in sorted(y.STREAMABLE):
        reply = ask(r, n, wait=0.01)
        assert len(reply.values) == len(y.BY_NUMBER[n].out_fields), hex(n)
        assert all(math.isfinite(v) for v in reply.values)


def test_identification_commands():
    r = rig()
    assert ask(r, 0xDF).values == (b"21Aug2014A00",)  # a firmware date the vendor API accepts (≥ 08Aug2013)
    hw = ask(r, 0xE6).values[0]
    assert len(hw) == 32 and hw.startswith(b"TSS-") and hw[4:-8].strip() == b"USB"  # the vendor API's reading
    assert ask(r, 0xED).values == (0x12345678,)
    assert ask(r, 0xE8).values == (115200,)


def test_commit_survives_power_cycle_and_volatile_settings_do_not():
    r = rig()
    r.write("ahrs", y.encode_command(0xDD, 0x47))
    r.write("ahrs", y.encode_command(0xE1))
    r.write("ahrs", y.encode_command(0x10, 2))
    r.advance(0.02)
    r.ahrs.power_cycle(r.t)
    assert ask(r, 0xDE, flags=0x47).values == (0x47,)
    assert ask(r, 0x9C, flags=0x47).values == (5,)


# ------------------------------------------------------------------------------------ SSC-32


def qp(r: Lockstep, chans=(0, 1, 2)):
    r.write("servo", ssc32.encode_query_pulses(chans))
    r.advance(0.005)
    return ssc32.decode_pulses(r.read("servo"))


def test_first_move_jumps_then_group_move_interpolates():
    r = rig()
    r.write("servo", ssc32.encode_pulses([1500, 1500, 1500], time_ms=500))  # first move: T ignored
    r.advance(0.03)
    assert qp(r) == [1500, 1500, 1500]
    r.write("servo", ssc32.encode_pulses([1700, 1500, 1300], time_ms=500))
    r.advance(0.25)
    mid = qp(r)
    assert 1580 <= mid[0] <= 1620 and 1380 <= mid[2] <= 1420
    r.write("servo", ssc32.encode_query_motion())
    r.advance(0.005)
    assert r.read("servo") == b"+"
    r.advance(0.3)
    assert qp(r) == [1700, 1500, 1300]
    r.write("servo", ssc32.encode_query_motion())
    r.advance(0.005)
    assert r.read("servo") == b"."


def test_speed_limit_lengthens_the_group():
    r = rig()
    r.write("servo", ssc32.encode_pulses({0: 1000}))
    r.advance(0.05)
    r.write("servo", ssc32.encode_group_move([ssc32.Move(0, 2000, 500)], time_ms=1000))  # 1000 µs at 500 µs/s = 2 s
    r.advance(1.0)
    assert 1440 <= qp(r, [0])[0] <= 1520
    r.advance(1.1)
    assert qp(r, [0]) == [2000]


def test_stop_freezes_but_q_reports_moving_until_original_time():
    r = rig()
    r.write("servo", ssc32.encode_pulses({0: 1000}))
    r.advance(0.05)
    r.write("servo", ssc32.encode_pulses({0: 2000}, time_ms=1000))
    r.advance(0.3)
    r.write("servo", ssc32.encode_stop(0))
    r.advance(0.05)
    frozen = qp(r, [0])[0]
    r.advance(0.3)
    assert qp(r, [0])[0] == frozen
    r.write("servo", ssc32.encode_query_motion())
    r.advance(0.005)
    assert r.read("servo") == b"+"


def test_pulses_drive_the_plant_each_frame_with_offsets():
    r = rig()
    r.write("servo", ssc32.encode_pulses([1500, 1500, 1600]))
    r.write("servo", ssc32.encode_offsets({2: -50}))
    r.advance(0.5)
    assert r.plant.pulse_in == [1500, 1500, 1550]
    assert r.plant.angle[2] == pytest.approx(50 / r.plant.params[2].us_per_rad, abs=2e-3)
    assert r.ssc.frames == 25  # 20 ms frame


def test_version_reply_timing_includes_tx_delay_and_pacing():
    r = rig()
    r.write("servo", ssc32.encode_version())
    t_write = r.t
    got = b""
    while not got.endswith(b"\r"):
        r.step()
        got += r.read("servo")
    elapsed = r.t - t_write
    # 4 bytes in at 115200 (0.35 ms) + 600 µs delay + 15 bytes paced by 70 µs / 87 µs a byte.
    assert 0.0015 < elapsed < 0.004
    assert got == b"SSC32-V2.50USB\r"


def test_baud_pacing_34_bytes_at_9600_takes_35_ms():
    r = rig(servo={"baud": 9600})
    line = b"#0P1500T500#1P1500T500#2P1500T500\r"
    r.write("servo", line)
    while r.ssc.parser.stats.lines == 0:
        r.step()
    assert r.t == pytest.approx(34 * 10 / 9600, abs=0.0011)  # 35.4 ms, to the plant step


# ------------------------------------------------------------------------------------ faults


def faulty(kind, device="ahrs", **extra):
    return rig(faults=[{"at": 0.5, "duration": 0.5, "device": device, "kind": kind, **extra}])


def test_unplug_raises_then_replug_resets_the_ahrs():
    r = faulty("unplug")
    start_stream(r, [0x01])
    r.advance(0.45)
    assert len(r.read("ahrs")) > 0
    r.advance(0.1)
    with pytest.raises(LinkDown):
        r.read("ahrs")
    with pytest.raises(LinkDown):
        r.write("ahrs", y.encode_command(0x01))
    r.advance(0.6)
    assert r.connected("ahrs")
    assert r.read("ahrs") == b""  # replugged sensor came up not streaming, header back to 0
    assert ask(r, 0xDE).values == (0,)


def test_servo_unplug_keeps_its_state():
    r = faulty("unplug", device="servo")
    r.write("servo", ssc32.encode_pulses([1600, 1500, 1500]))
    r.advance(1.1)
    assert qp(r) == [1600, 1500, 1500]


def test_stall_silences_the_stream():
    r = faulty("stall")
    dec = start_stream(r, [0x01])
    r.advance(0.47)
    n0 = len(dec.feed(r.read("ahrs")))
    r.advance(0.1)
    dec.feed(r.read("ahrs"))  # packets already on the wire when the firmware hung
    r.advance(0.4)
    assert dec.feed(r.read("ahrs")) == []
    r.advance(0.5)
    assert len(dec.feed(r.read("ahrs"))) > 50 and n0 > 50


@pytest.mark.parametrize("kind,counter", [("garbage", "skipped_bytes"), ("bitflip", "checksum_errors"), ("drop", "lost_packets")])
def test_corrupting_faults_are_seen_by_the_decoder(kind, counter):
    r = faulty(kind, probability=0.02, bytes_per_s=2000.0)
    dec = start_stream(r, [0x01, 0x26])
    r.advance(0.45)
    dec.feed(r.read("ahrs"))
    assert getattr(dec.stats, counter) == 0
    r.advance(0.6)
    dec.feed(r.read("ahrs"))
    assert getattr(dec.stats, counter) > 0
    before = dec.stats.frames
    errors = dec.stats.errors
    r.advance(0.5)
    frames = dec.feed(r.read("ahrs"))
    assert len(frames) >= 99 and dec.stats.errors == errors and dec.stats.frames == before + len(frames)


def test_value_faults_send_sound_packets_with_impossible_values():
    r = faulty("implausible", offset_deg=45.0)
    dec = start_stream(r, [0x01, 0x26])
    r.advance(0.45)
    before = dec.feed(r.read("ahrs"))
    r.advance(0.3)
    during = dec.feed(r.read("ahrs"))
    assert abs(math.degrees(before[-1].slots[0][0])) < 1.0
    assert abs(math.degrees(during[-1].slots[0][0]) - 45.0) < 1.0  # pitch jumped, checksums sound
    assert dec.stats.errors == 0 and len(during) >= 55
    r = faulty("nonfinite")
    dec = start_stream(r, [0x01, 0x26])
    r.advance(0.45)
    dec.feed(r.read("ahrs"))
    r.advance(0.6)
    dec.feed(r.read("ahrs"))
    assert dec.stats.implausible >= 1 and dec.stats.checksum_errors == 0  # framed well, values not finite
    r.advance(0.5)
    assert len(dec.feed(r.read("ahrs"))) >= 90  # back once the fault is over


def test_value_faults_act_on_the_ahrs_only():
    with pytest.raises(ConfigError, match=r"faults\[0\]\.device"):
        scenario_from_dict({"faults": [{"at": 0.0, "duration": 1.0, "device": "servo", "kind": "nonfinite"}]})


def test_reset_fault_power_cycles_the_servo_board():
    r = faulty("reset", device="servo")
    r.write("servo", ssc32.encode_pulses([1600, 1500, 1500]))
    r.advance(0.6)
    assert qp(r) == [0, 0, 0]


def test_same_seed_same_bytes_other_seed_other_bytes():
    def run(seed):
        r = Lockstep(scenario_from_dict({"base": {"noise": [{"axis": "roll", "std_deg": 1.0}]}}), seed=seed)
        start_stream(r, [0x01, 0x26])
        r.write("servo", ssc32.encode_pulses([1500, 1500, 1500]))
        r.advance(0.5)
        return r.read("ahrs")

    assert run(7) == run(7)
    assert run(7) != run(8)


# ------------------------------------------------------------------------------------ scenario files


@pytest.mark.parametrize("data,key", [
    ({"plant": {"rate_hz": 10.0}}, "plant.rate_hz"),
    ({"ahrs": {"baud": 12345}}, "ahrs.baud"),
    ({"ahrs": {"bogus": 1}}, "ahrs.bogus"),
    ({"faults": [{"at": 1.0, "duration": 1.0, "device": "ahrs", "kind": "melt"}]}, "faults[0].kind"),
    ({"faults": [{"at": 1.0, "device": "ahrs", "kind": "stall"}]}, "faults[0].duration"),
    ({"base": {"sinusoid": [{"axis": "tilt", "amplitude_deg": 1.0, "frequency_hz": 1.0}]}}, "base.sinusoid[0].axis"),
    ({"servos": {"yaw": {"channel": 0}}}, "servos"),
    ({"ahrs": {"streaming_at_connect": True}}, "ahrs.committed_slots"),
])
def test_bad_scenarios_name_the_key(data, key):
    with pytest.raises(ConfigError) as exc:
        scenario_from_dict(data, "x.toml")
    assert exc.value.key == key and exc.value.file == "x.toml" and exc.value.reason


def test_bad_toml_file_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[ahrs\nbaud = 1")
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    assert exc.value.file == str(p) and exc.value.key == "<syntax>"
    p.write_text("[ahrs]\nlatency_s = 4 ms\n")  # the line it names is quoted: the unit is seen at once
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    assert "(at line 2, column" in exc.value.reason and exc.value.reason.endswith(": 'latency_s = 4 ms'")


def test_shipped_scenarios_load():
    from sim.scenario import SCENARIO_DIR

    files = sorted(SCENARIO_DIR.glob("*.toml"))
    assert files
    for f in files:
        Lockstep(load_scenario(f)).advance(0.05)
