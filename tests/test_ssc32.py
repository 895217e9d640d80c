"""SSC-32 codec: every byte example of protocols.md §2, the documented parser semantics, properties."""

import pytest
from hypothesis import given, strategies as st

from firmware_protocol import ssc32 as s
from firmware_protocol.errors import LocalProtocolError

H = bytes.fromhex


def parse(data: bytes, **opts):
    p = s.DeviceParser(s.DeviceParserOptions(**opts))
    p.receive_data(data)
    return p.events(), p.stats


def test_centre_servo_example():
    assert s.encode_pulses({0: 1500}) == H("23 30 50 31 35 30 30 0D")


def test_paper_three_servo_timed_group():
    """§2.3: `#0P1500T500#1P1500T500#2P1500T500\\r` is 34 bytes; several T: last wins."""
    wire = b"#0P1500T500#1P1500T500#2P1500T500\r"
    assert len(wire) == 34
    assert wire == H("23 30 50 31 35 30 30 54 35 30 30 23 31 50 31 35 30 30 54 35 30 30 23 32 50 31 35 30 30 54 35 30 30 0D")
    (ev,), _ = parse(wire)
    assert [m.channel for m in ev.moves] == [0, 1, 2] and ev.time_ms == 500


def test_documented_group_form():
    assert s.encode_pulses([1500, 1500, 1500], time_ms=500) == b"#0P1500#1P1500#2P1500T500\r"


def test_speed_offset_levels_byte_stop():
    assert s.encode_group_move([s.Move(5, 1500, 750)]) == b"#5P1500S750\r"
    assert s.encode_offsets({5: -50}) == b"#5PO-50\r"
    assert s.encode_levels({3: True, 4: False}) == b"#3H#4L\r"
    assert s.encode_byte_output(3, 123) == b"#3:123\r"
    assert s.encode_stop(5) == b"STOP 5\r"
    evs, _ = parse(b"#5P1500S750\r#5PO-50\r#3H #4L\r#3:123\rSTOP 5\r")
    assert evs == [
        s.GroupMove((s.ChannelMove(5, 1500, 750),), None),
        s.SetOffsets(((5, -50),)),
        s.SetLevels(((3, True), (4, False))),
        s.SetByteOutput(3, 123),
        s.Stop(5),
    ]


def test_queries_and_replies():
    assert s.encode_query_motion() == H("51 0D")
    assert s.encode_query_pulses([0, 1, 2]) == b"QP0QP1QP2\r"
    assert s.encode_read_digital("ABCD") == b"A B C D\r"
    assert s.encode_read_analog("AB") == b"VA VB\r"
    assert s.encode_version() == b"VER\r"
    assert s.decode_motion(H("2E")) is False and s.decode_motion(H("2B")) is True
    assert s.decode_pulses(H("96 96 96")) == [1500, 1500, 1500]
    assert s.encode_pulse_reply([1500, 1500, 1500]) == H("96 96 96")
    assert s.decode_digital(H("31 30 31 31")) == [True, False, True, True]
    assert s.encode_analog_reply([2.0, 3.5]) == H("66 B3")
    assert s.decode_analog(H("66 B3")) == pytest.approx([102 * 5 / 256, 179 * 5 / 256])
    ver = H("53 53 43 33 32 2D 56 32 2E 35 30 55 53 42 0D")
    assert s.decode_version(ver) == "SSC32-V2.50USB" and s.encode_version_reply("SSC32-V2.50USB") == ver
    evs, _ = parse(b"Q\rQP0QP1QP2\rA B C D\rVA VB\rVER\rR4\rRDFLT\rAL BL\rR4=960\r")
    assert evs == [
        s.QueryMotion(), s.QueryPulses((0, 1, 2)),
        s.ReadDigital((("A", False), ("B", False), ("C", False), ("D", False))),
        s.ReadAnalog("AB"), s.QueryVersion(), s.ReadRegister(4), s.RestoreDefaults(),
        s.ReadDigital((("A", True), ("B", True))), s.WriteRegister(4, 960),
    ]


def test_escape_cancels_the_line():
    evs, st_ = parse(b"#7P1500" + bytes([0x1B]) + b"\r")
    assert evs == [] and st_.cancelled == 1
    assert s.encode_cancel() == b"\x1b \r"


def test_lf_does_not_end_a_command_and_case_spaces_are_ignored():
    evs, _ = parse(b"#0P1500\n")
    assert evs == []
    evs, _ = parse(b"# 0 p 1 5 0 0\t t100 \n\r")
    assert evs == [s.GroupMove((s.ChannelMove(0, 1500, None),), 100)]
    evs, _ = parse(b"#00P1580\r")  # leading zeros work (forum post)
    assert evs[0].moves[0].channel == 0


def test_pulse_zero_off_and_clamping():
    evs, st_ = parse(b"#0P0#1P100#2P3000#3P2500\r")
    assert [m.pulse_us for m in evs[0].moves] == [0, 500, 2500, 2500]
    assert st_.clamped == 2


def test_high_channels_alias_or_ignore():
    evs, _ = parse(b"#70P1500\r")
    assert evs[0].moves[0].channel == 70 % 32
    evs, st_ = parse(b"#70P1500\r", high_channels="ignore")
    assert evs == [] and st_.ignored == 1


def test_mixed_groups_knob():
    evs, st_ = parse(b"#0P1500#1PO5\r")
    assert evs == [] and st_.ignored == 1
    evs, _ = parse(b"#0P1500#1PO5\r", mixed_groups="first")
    assert evs == [s.GroupMove((s.ChannelMove(0, 1500, None),), None)]


def test_unknown_commands_are_ignored_and_counted():
    evs, st_ = parse(b"XYZZY\r#0Q\r")
    assert evs == [] and st_.ignored == 2


def test_host_encoders_refuse_what_the_board_would_misread():
    for bad in (lambda: s.encode_pulses({32: 1500}), lambda: s.encode_pulses({0: 2600}),
                lambda: s.encode_pulses({0: 400}), lambda: s.encode_offsets({0: 101}),
                lambda: s.encode_pulses({0: 1500}, time_ms=70000), lambda: s.encode_query_pulses([])):
        with pytest.raises(LocalProtocolError):
            bad()


moves = st.lists(
    st.builds(s.Move, st.integers(0, 31), st.integers(500, 2500), st.one_of(st.none(), st.integers(1, 10000))),
    min_size=1, max_size=8,
)


@given(moves, st.one_of(st.none(), st.integers(1, 65535)))
def test_group_move_round_trip(ms, t):
    (ev,), _ = parse(s.encode_group_move(ms, t))
    assert ev == s.GroupMove(tuple(s.ChannelMove(m.channel, m.pulse_us, m.speed_us_per_s) for m in ms), t)


@given(st.integers(0, 99999))
def test_device_clamp_output_is_always_off_or_in_range(pw):
    (ev,), _ = parse(f"#0P{pw}\r".encode())
    out = ev.moves[0].pulse_us
    assert out == 0 or 500 <= out <= 2500
    assert (out == 0) == (pw == 0)


@given(st.binary(max_size=400))
def test_device_parser_never_crashes(data):
    p = s.DeviceParser()
    p.receive_data(data)
    for ev in p.events():
        if isinstance(ev, s.GroupMove):
            assert all(0 <= m.channel < 32 and (m.pulse_us == 0 or 500 <= m.pulse_us <= 2500) for m in ev.moves)


def _bytewise(data: bytes, max_line: int):
    """The firmware's reading, one byte at a time (Guide p.24): the lines it runs, the ones ESC and
    overflow discard."""
    lines, line, cancelled, overflows = [], bytearray(), 0, 0
    for b in data:
        if b == 0x0D:
            lines.append(bytes(line))
            line.clear()
        elif b == s.ESC:
            cancelled += 1
            line.clear()
        elif b in b" \t\n":
            continue
        elif len(line) >= max_line:
            overflows += 1
            line.clear()
        else:
            line.append(b)
    return lines, cancelled, overflows, bytes(line)


_line_bytes = st.lists(st.sampled_from(b"#0123P5S7T\r\x1b \t\nQVERx\xff"), max_size=300).map(bytes)


@given(_line_bytes | st.binary(max_size=300), st.integers(0, 40), st.lists(st.integers(1, 50), max_size=20))
def test_device_parser_reads_byte_by_byte_however_the_bytes_arrive(data, max_line, cuts):
    """The parser takes runs of bytes at once; what it runs, cancels and drops is the byte-at-a-time
    reading's, wherever the line's chunks split it."""
    lines, cancelled, overflows, pending = _bytewise(data, max_line)
    p = s.DeviceParser(s.DeviceParserOptions(max_line=max_line))
    pos = 0
    for c in cuts + [len(data)]:
        p.receive_data(data[pos:pos + c])
        pos += c
    ref = s.DeviceParser(s.DeviceParserOptions(max_line=max_line))
    assert (p.stats.lines, p.stats.cancelled, p.stats.overflows) == (len(lines), cancelled, overflows)
    assert bytes(p._line) == pending
    expected = []
    for line in lines:
        ev = ref._parse(line.decode("ascii", "replace").upper())
        if ev is not None:
            expected.append(ev)
    assert p.events() == expected


@given(st.lists(st.integers(0, 2550), min_size=1, max_size=32))
def test_pulse_reply_round_trip_to_10us(pulses):
    assert s.decode_pulses(s.encode_pulse_reply(pulses)) == [p // 10 * 10 if p < 2560 else 2550 for p in pulses]


def test_register_read_example():
    """Guide p.37: `R32\\r` -> `-50\\r` (a start-up pulse offset), `R0\\r` -> `1023\\r`."""
    assert s.encode_read_register(32) == b"R32\r" and parse(b"R32\r")[0] == [s.ReadRegister(32)]
    assert s.decode_register(b"-50\r") == -50 and s.decode_register(b"1023\r") == 1023
    with pytest.raises(LocalProtocolError):
        s.encode_read_register(256)


@given(st.integers(0, 255), st.integers(-99999, 999999))
def test_a_register_read_round_trips_through_the_device_parser(register, value):
    evs, _ = parse(s.encode_read_register(register) + f"R{register}={value}\r".encode())
    assert evs == [s.ReadRegister(register), s.WriteRegister(register, value)]
    assert s.decode_register(f"{value}\r".encode()) == value


@given(st.binary(max_size=24))
def test_a_register_reply_is_a_number_or_a_value_error(reply):
    try:
        v = s.decode_register(reply)
    except ValueError:
        return
    assert isinstance(v, int) and str(v) in reply.decode("ascii", "replace")
