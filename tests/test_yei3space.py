"""YEI 3-Space codec: every byte example of protocols.md §1.4/§1.5/§1.10, and hypothesis properties."""

import math
import struct

import pytest
from hypothesis import given, settings, strategies as st

from firmware_protocol import yei3space as y
from firmware_protocol.errors import LocalProtocolError, RemoteProtocolError

H = bytes.fromhex

# (command, args, expected bytes) from protocols.md §1.10 "Host → sensor".
HOST_EXAMPLES = [
    (0x00, (), "F7 00 00"),
    (0x01, (), "F7 01 01"),
    (0x02, (), "F7 02 02"),
    (0x03, (), "F7 03 03"),
    (0x06, (), "F7 06 06"),
    (0x07, (), "F7 07 07"),
    (0x21, (), "F7 21 21"),
    (0x26, (), "F7 26 26"),
    (0x27, (), "F7 27 27"),
    (0x28, (), "F7 28 28"),
    (0x25, (), "F7 25 25"),
    (0x40, (), "F7 40 40"),
    (0x60, (), "F7 60 60"),
    (0x61, (0.0, 0.0, 0.0, 1.0), "F7 61 00 00 00 00 00 00 00 00 00 00 00 00 3F 80 00 00 20"),
    (0x50, (0x01, 0x26, 255, 255, 255, 255, 255, 255), "F7 50 01 26 FF FF FF FF FF FF 71"),
    (0x50, (0x01, 255, 255, 255, 255, 255, 255, 255), "F7 50 01 FF FF FF FF FF FF FF 4A"),
    (0x52, (10000, 0xFFFFFFFF, 0), "F7 52 00 00 27 10 FF FF FF FF 00 00 00 00 85"),
    (0x55, (), "F7 55 55"),
    (0x56, (), "F7 56 56"),
    (0xDD, (0x42,), "F7 DD 00 00 00 42 1F"),
    (0xDD, (0x47,), "F7 DD 00 00 00 47 24"),
    (0xDE, (), "F7 DE DE"),
    (0xDF, (), "F7 DF DF"),
    (0xE6, (), "F7 E6 E6"),
    (0xED, (), "F7 ED ED"),
    (0xE7, (115200,), "F7 E7 00 01 C2 00 AA"),
    (0xE7, (921600,), "F7 E7 00 0E 10 00 05"),
    (0xE8, (), "F7 E8 E8"),
    (0xE1, (), "F7 E1 E1"),
    (0xE2, (), "F7 E2 E2"),
    (0x10, (5,), "F7 10 05 15"),
]


@pytest.mark.parametrize("cmd,args,expected", HOST_EXAMPLES)
def test_host_examples_encode_and_parse(cmd, args, expected):
    wire = y.encode_command(cmd, *args)
    assert wire == H(expected)
    parser = y.DeviceParser()
    parser.receive_data(wire)
    req = parser.next_event()
    assert req.command.number == cmd and not req.header and not req.ascii
    assert req.args == pytest.approx(args)


def test_headed_start_is_f9():
    assert y.encode_command(0x55, header=True) == H("F9 55 55")
    assert y.encode_command(0x42, header=True) == H("F9 42 42")


def test_reply_examples():
    identity = H("00 00 00 00 00 00 00 00 00 00 00 00 3F 80 00 00")
    assert y.ReplyDecoder(0x00) and _decode(0x00, identity).values == (0.0, 0.0, 0.0, 1.0)
    euler = H("3D CC CC CD BE 4C CC CD 3E 99 99 9A")
    assert _decode(0x01, euler).values == pytest.approx((0.1, -0.2, 0.3), abs=1e-7)
    req = y.Request(y.command(0x01), (), False, False)
    assert y.encode_reply(req, (0.1, -0.2, 0.3), 0) == euler
    assert _decode(0xDE, H("00 00 00 00")).values == (0,)
    assert _decode(0xE8, H("00 01 C2 00")).values == (115200,)


def _decode(cmd, data, flags=0, ascii=False):
    d = y.ReplyDecoder(cmd, flags, ascii=ascii)
    d.receive_data(data)
    return d.next_event()


def test_manual_header_example_binary():
    """Manual §4.4.1: header 0x42, `F9 42 42` → timestamp 389617043, length 12, (−1072, −3392, 16176)."""
    reply = H("17 39 15 93 0C C4 86 00 00 C5 54 00 00 46 7C C0 00")
    r = _decode(0x42, reply, 0x42)
    assert r.header.timestamp_us == 389617043 and r.header.length == 12
    assert r.values == (-1072.0, -3392.0, 16176.0)
    req = y.Request(y.command(0x42), (), True, False)
    assert y.encode_reply(req, r.values, 0x42, timestamp_us=389617043) == reply


def test_manual_header_example_ascii():
    """Manual §4.4.1: `;66\\n` → `389617043,37,-1072.00000,-3392.00000,16176.00000\\r\\n` (37 counts CRLF)."""
    assert y.encode_ascii_command(66, header=True) == b";66\n"
    line = b"389617043,37,-1072.00000,-3392.00000,16176.00000\r\n"
    req = y.Request(y.command(66), (), True, True)
    assert y.encode_reply(req, (-1072.0, -3392.0, 16176.0), 0x42, timestamp_us=389617043) == line
    r = _decode(66, line, 0x42, ascii=True)
    assert r.header.length == 37 and r.values == (-1072.0, -3392.0, 16176.0)


def test_paper_ascii_euler_example():
    """protocols.md §1.5: `:1\\n` at (0.1, −0.2, 0.3) → 26 bytes."""
    assert y.encode_ascii_command(1) == H("3A 31 0A")
    req = y.Request(y.command(1), (), False, True)
    wire = y.encode_reply(req, (0.1, -0.2, 0.3), 0)
    assert wire == H("30 2E 31 30 30 30 30 2C 2D 30 2E 32 30 30 30 30 2C 30 2E 33 30 30 30 30 0D 0A")
    assert _decode(1, wire, ascii=True).values == (0.1, -0.2, 0.3)


def test_ascii_parse_tolerates_spaces_and_negative_zero():
    assert _decode(1, b" -0.00000, 0.5 ,1\r\n", ascii=True).values == (-0.0, 0.5, 1.0)
    with pytest.raises(RemoteProtocolError):
        _decode(1, b"0.1,0.2\r\n", ascii=True)


def test_start_stream_with_header_0x47_and_headed_packet():
    """§1.8/§1.10: header 0x47: `F9 55 55` → `00 00 01 E0 78 55 00`; packets `00 ts FF 18 + 24 bytes`."""
    req = y.Request(y.command(0x55), (), True, False)
    assert y.encode_reply(req, (), 0x47, timestamp_us=0x0001E078) == H("00 00 01 E0 78 55 00")
    values = [(0.1, -0.2, 0.3), (0.01, 0.02, -0.03)]
    packet = y.encode_stream_packet([0x01, 0x26], values, 0x47, timestamp_us=0x0001E240)
    assert packet[:7] == H("00 00 01 E2 40 FF 18") and len(packet) == 31
    (frame,) = y.StreamDecoder([0x01, 0x26], 0x47).feed(packet)
    assert frame.timestamp_us == 0x0001E240
    assert frame.slots[0] == pytest.approx(values[0]) and frame.slots[1] == pytest.approx(values[1])


def test_header_codec_all_fields():
    hdr = y.ResponseHeader(success=0, timestamp_us=123456, echo=0x26, checksum=0x11, logical_id=0xFE, serial=0xDEADBEEF, length=12)
    wire = y.encode_header(y.HEADER_ALL, hdr)
    assert len(wire) == 1 + 4 + 1 + 1 + 1 + 4 + 1
    assert y.decode_header(y.HEADER_ALL, wire) == hdr
    assert y.encode_header_ascii(y.HEADER_ALL, hdr) == "0,123456,38,17,254,3735928559,12"
    with pytest.raises(LocalProtocolError):
        y.encode_header(y.HeaderFlags.TIMESTAMP, y.ResponseHeader())


def test_command_table_lengths_match_manual():
    lengths = {0x00: (0, 16), 0x01: (0, 12), 0x02: (0, 36), 0x20: (0, 36), 0x25: (0, 36), 0x40: (0, 36),
               0x50: (8, 0), 0x52: (12, 0), 0x53: (0, 12), 0x61: (16, 0), 0x62: (36, 0), 0xDD: (4, 0),
               0xDF: (0, 12), 0xE6: (0, 32), 0xED: (0, 4), 0x5F: (4, 0), 0x30: (12, 12)}
    for n, (i, o) in lengths.items():
        assert (y.BY_NUMBER[n].in_len, y.BY_NUMBER[n].out_len) == (i, o), hex(n)
    assert len(y.BY_NUMBER) == len(y.COMMANDS)


def test_device_parser_ignores_bad_checksum_and_wrong_ascii_count():
    p = y.DeviceParser()
    p.receive_data(H("F7 01 02") + b":106\n" + b":1,2\n" + b"garbage" + H("F7 01 01"))
    req = p.next_event()
    assert req.command.number == 1
    assert p.next_event() is y.NEED_DATA
    assert p.stats.checksum_errors == 1 and p.stats.bad_arguments == 2 and p.stats.stray_bytes == 7


def test_device_parser_backspace_edits_line():
    p = y.DeviceParser()
    p.receive_data(b":106,9\b2\n")
    req = p.next_event()
    assert req.command.number == 106 and req.args == (2,)


def test_validate_slots_rejects_unstreamable_and_oversize():
    with pytest.raises(RemoteProtocolError):
        y.validate_slots([0x50] + [255] * 7)
    with pytest.raises(RemoteProtocolError):
        y.validate_slots([0x02] * 8)  # 8 × 36 bytes > 256


# ---------------------------------------------------------------- hypothesis properties

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
commands = st.sampled_from(y.COMMANDS)


def _args_for(cmd: y.Command):
    strategies = []
    for code in cmd.in_fields:
        if code == "f":
            strategies.append(f32)
        elif code == "B":
            strategies.append(st.integers(0, 255))
        elif code == "I":
            strategies.append(st.integers(0, 2**32 - 1))
        else:
            strategies.append(st.binary(min_size=int(code[:-1]), max_size=int(code[:-1])))
    return st.tuples(*strategies)


@given(st.data(), st.booleans())
def test_binary_command_round_trip(data, header):
    cmd = data.draw(commands)
    args = data.draw(_args_for(cmd))
    p = y.DeviceParser()
    p.receive_data(y.encode_command(cmd, *args, header=header))
    req = p.next_event()
    assert req.command == cmd and req.header == header
    assert req.args == args


@given(st.data(), st.booleans())
def test_ascii_command_round_trip(data, header):
    cmd = data.draw(commands)
    args = data.draw(_args_for(cmd).filter(lambda a: all(not isinstance(v, bytes) for v in a)))
    p = y.DeviceParser()
    p.receive_data(y.encode_ascii_command(cmd, *args, header=header))
    req = p.next_event()
    assert req.command == cmd and req.ascii and req.header == header
    assert req.args == pytest.approx(args)


@given(st.integers(0, 0x7F), st.integers(0, 2**32 - 1), st.integers(0, 255), st.integers(0, 2**32 - 1), st.binary(max_size=40))
def test_header_round_trip(flags, ts, echo, serial, payload):
    hdr = y.make_header(flags, payload, timestamp_us=ts, echo=echo, serial=serial)
    wire = y.encode_header(flags, hdr)
    assert len(wire) == y.header_size(flags)
    assert y.decode_header(flags, wire) == hdr


slot_sets = st.lists(st.sampled_from([0x00, 0x01, 0x06, 0x07, 0x21, 0x26, 0x27, 0x2D]), min_size=1, max_size=3)


def _packets(slots, flags, n, start_ts=1000):
    packets, truth = [], []
    for k in range(n):
        vals = []
        for s in slots:
            width = y.BY_NUMBER[s].out_len // 4
            vals.append(tuple(((k * 7 + i) % 13) / 20.0 - 0.3 for i in range(width)))
        ts = start_ts + 5000 * k
        packets.append(y.encode_stream_packet(y.pad_slots(slots), vals, flags, timestamp_us=ts))
        truth.append((ts, vals))
    return packets, truth


@given(slot_sets, st.lists(st.integers(1, 40), min_size=1, max_size=30))
def test_stream_decoder_is_chunking_invariant(slots, cuts):
    packets, truth = _packets(slots, y.HEADER_GSPD, 8)
    wire = b"".join(packets)
    dec = y.StreamDecoder(slots, y.HEADER_GSPD)
    frames, pos = [], 0
    for c in cuts * 10:
        if pos >= len(wire):
            break
        frames += dec.feed(wire[pos : pos + c])
        pos += c
    frames += dec.feed(wire[pos:])
    assert [f.timestamp_us for f in frames] == [t for t, _ in truth]
    assert dec.stats.errors == 0 and dec.stats.skipped_bytes == 0


@settings(max_examples=300)
@given(slot_sets, st.binary(min_size=1, max_size=200), st.integers(0, 4))
def test_stream_decoder_resyncs_after_garbage(slots, garbage, n_before):
    """After arbitrary garbage it loses at most the first packet that follows, never crashes."""
    flags = y.HEADER_GSPD
    packets, truth = _packets(slots, flags, n_before + 6)
    wire = b"".join(packets[:n_before]) + garbage + b"".join(packets[n_before:])
    dec = y.StreamDecoder(slots, flags)
    frames = dec.feed(wire)
    got = [f.timestamp_us for f in frames]
    want = [t for t, _ in truth]
    assert got[:n_before] == want[:n_before]
    assert got[-5:] == want[-5:]
    assert dec.stats.bytes_in == len(wire)
    accounted = dec.stats.frames * dec.packet_size + dec.stats.skipped_bytes + dec.pending()
    assert accounted == len(wire)


@given(st.integers(0, 5), st.integers(1, 30))
def test_stream_decoder_counts_dropped_bytes_as_lost_packet(k, n_drop):
    slots = [0x01, 0x26]
    packets, truth = _packets(slots, y.HEADER_GSPD, 10)
    cut = packets[k + 2][: max(1, len(packets[k + 2]) - n_drop)]
    wire = b"".join(packets[: k + 2]) + cut + b"".join(packets[k + 3 :])
    dec = y.StreamDecoder(slots, y.HEADER_GSPD)
    frames = dec.feed(wire)
    assert len(frames) == 9
    assert dec.stats.lost_packets == 1 and dec.stats.resyncs == 1


def test_stream_decoder_bitflip_is_caught_by_checksum():
    slots = [0x01]
    packets, _ = _packets(slots, y.HEADER_GSPD, 5)
    bad = bytearray(packets[2])
    bad[-1] ^= 0x10
    dec = y.StreamDecoder(slots, y.HEADER_GSPD)
    frames = dec.feed(b"".join(packets[:2]) + bytes(bad) + b"".join(packets[3:]))
    assert len(frames) == 4 and dec.stats.checksum_errors == 1


def test_stream_decoder_headerless_rejects_implausible():
    slots = [0x01]
    good = y.encode_stream_packet(y.pad_slots(slots), [(0.1, 0.2, 0.3)], 0)
    nan = struct.pack(">3f", math.nan, 0.0, 0.0)
    dec = y.StreamDecoder(slots, 0)
    frames = dec.feed(good + nan + good)
    assert len(frames) == 2 and dec.stats.implausible == 1


@given(st.binary(max_size=600))
def test_device_parser_never_crashes_on_garbage(data):
    p = y.DeviceParser()
    p.receive_data(data)
    while p.next_event() is not y.NEED_DATA:
        pass
